# The demo stool with ground-truth step poses and the simulator's part poses (an oracle run for checking the
# cell's motion and fastening without the learned model or perception in the loop).
assembly_executive:
  ros__parameters:
    job:
      name: stool_gt
      item: generated:demo_stool
      manual: render
      planner: annotated
      pose_source: ground_truth
      perception: oracle
      layout_seed: 3
      arms: [left_arm, right_arm]
      # capture range of the self-aligning insertion (sim): closer than this, the part is pulled in and fastened
      position_tolerance: 0.03
      angle_tolerance: 0.3
