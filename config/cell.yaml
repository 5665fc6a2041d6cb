# The cell, in ROS 2 params YAML (the project's one config format).
# `/**` holds what every node shares; each node's own section follows. Frames per REP 103: metres, radians,
# `world` at the table-top centre, z up.
/**:
  ros__parameters:
    cell:
      seed: 7
      table:
        size: [1.2, 0.8, 0.05]          # x, y, thickness; top surface at z = 0 (the assembly table)
      parts_table:
        # a parts area beside the assembly table, behind it (y 0.40 .. 0.58), top flush with it: it carries the
        # board racks. Static like the table (simulator, planner, perception); parts are never laid out on it.
        centre: [0.0, 0.49]
        size: [1.2, 0.18, 0.05]
      layout:
        # loose parts (sticks, blocks) and the base go here (the table less 5 cm, as before); each part must also
        # lie within an arm's reach (layout.py)
        loose_area: [-0.55, -0.35, 0.55, 0.35]   # xmin, ymin, xmax, ymax
      fixtures:
        # Staging racks (the paper's fixture for flat, thin parts): boards stand on their long edge between two
        # fins and are taken from above along the thin top edge. Static, like the table: the simulator builds
        # them, the planner collides with them, perception removes them. Slots 7 cm apart: the open gripper
        # (85 mm) straddles one board without touching the next. Centres within 0.60 m of the nearer arm base.
        # An end stop at each rack's outer end (stop: -1 / 1, the -x / +x end): boards stand against it, so the
        # rack fixes where a board is along its slot too (the built item in the middle hides the boards' inner
        # ends from the camera, and registration slid a box slat 45 mm along its slot).
        rack_left:
          centre: [-0.33, 0.47]
          yaw: 0.0
          length: 0.50
          plate: 0.01
          slot_widths: [0.024, 0.024, 0.045]   # wide slots take the chair's 29-35 mm side frames and backrest
          pitch: 0.07
          fin_thickness: 0.008
          fin_height: 0.04
          margin: 0.01
          stop: -1
          stop_thickness: 0.008
        rack_right:
          centre: [0.33, 0.47]
          yaw: 0.0
          length: 0.50
          plate: 0.01
          slot_widths: [0.024, 0.024, 0.045]   # two narrow slots a side: a 12 mm slat leans ~20 deg in a 45 mm one
          pitch: 0.07
          fin_thickness: 0.008
          fin_height: 0.04
          margin: 0.01
          stop: 1
          stop_thickness: 0.008
      arms:
        names: [left_arm, right_arm]
        left_arm:
          base_xyz: [-0.55, 0.0, 0.0]
          base_rpy: [0.0, 0.0, 0.0]       # faces +x, across the table
          home: [0.0, -0.6, -0.6, 0.0, 1.2, 0.0]
          clear: [3.141592653589793, -0.6, -0.6, 0.0, 1.2, 0.0]  # turned away: out of the camera's view
        right_arm:
          base_xyz: [0.55, 0.0, 0.0]
          base_rpy: [0.0, 0.0, 3.141592653589793]
          home: [0.0, -0.6, -0.6, 0.0, 1.2, 0.0]
          clear: [3.141592653589793, -0.6, -0.6, 0.0, 1.2, 0.0]
        tool_offset: 0.172                # tool point past the gripper base
      camera:
        width: 640
        height: 480
        fx: 615.0                          # RealSense D435 colour at 640x480
        fy: 615.0
        cx: 320.0
        cy: 240.0
        near: 0.1
        far: 3.0
        eye: [0.0, -0.95, 1.25]
        target: [0.0, 0.0, 0.05]
        up: [0.0, 0.0, 1.0]
        rate_hz: 2.0
        depth_noise: true
      parts:
        mass: 0.3
        lateral_friction: 0.8
      limits:
        # xArm6 (xarm_ros2 joint limits): rad, rad/s, rad/s^2, rad/s^3
        lower: [-6.283185307, -2.059, -3.927, -6.283185307, -1.69297, -6.283185307]
        upper: [6.283185307, 2.0944, 0.19198, 6.283185307, 3.141592654, 6.283185307]
        velocity: [3.14, 3.14, 3.14, 3.14, 3.14, 3.14]
        acceleration: [10.0, 10.0, 10.0, 10.0, 10.0, 10.0]
        jerk: [100.0, 100.0, 100.0, 100.0, 100.0, 100.0]
        gripper_open: 0.0
        gripper_closed: 0.85

# cell_sim: declared with its defaults in nodes/cell_sim.py PARAMS (physics 240 Hz in real time, camera on, no GUI;
# `m2s param describe cell_sim NAME`); a cell_sim section here would only override them.

left_arm_driver:
  ros__parameters:                        # declared: nodes/arm_driver.py PARAMS (control_hz 100, state_hz 60,
    arm: left_arm                         # xarm_retry_initial_s 0.5 doubling up to xarm_retry_max_s 10, ...)
    backend: sim                          # sim | xarm
    xarm_ip: 192.168.1.200

right_arm_driver:
  ros__parameters:                        # declared: nodes/arm_driver.py PARAMS
    arm: right_arm
    backend: sim
    xarm_ip: 192.168.1.201

motion_planner:
  ros__parameters:                        # declared: nodes/motion_planner.py PARAMS, `m2s param describe`
    marker_frame: world
    motion_expiry_s: 1.0                  # a planned motion stays an obstacle this long after its expected end
    planning:
      checker: coal                       # coal (pinocchio + coal) | pybullet (comparison)
      rrt:
        range: 0.6                        # rad, RRT-Connect step
        resolution: 0.01                  # rad between validity checks along an edge
        verify_resolution: 0.004          # rad, re-check of every returned path
        time_limit: 1.0                   # s
        simplify: true
        simplify_time: 0.02               # s of OMPL simplification after the greedy shortcut
      grasps:
        stick_ratio: 3.0                  # longest / middle extent above this: a stick
        board_thickness: 0.05             # thinnest extent below this: a board
        edge_depth: 0.03                  # m, tool point inside a board's edge
        max_width: 0.080                  # m, the gripper opens to ~85 mm
        approach_distance: 0.10           # m, pre-grasp back along the approach
        lift_distance: 0.10               # m
        table_clearance: 0.004            # m
        edge_tilts: [0.0]                 # rad; add e.g. 0.6 to also take overhanging board edges from above
      trajectory_dt: 0.02                 # s between trajectory points
      speed_scale: 0.7                    # fraction of the velocity limits (accelerations scale with its square); below 1: the sim arm trailed full-speed trajectories into parts
                                          # live: `m2s param set motion_planner planning.speed_scale 0.5` (0.05-1)
      cartesian_step: 0.005               # m between IK points on straight tool motions
      max_joint_jump: 0.2                 # rad, largest joint step allowed on a straight tool motion
      free_padding: 0.02                  # m kept from parts and the other arm on free motions (else planned without)
      preplace_distance: 0.08             # m before the target, against the insertion direction
      beside_bias: 0.003                  # m a part that goes in beside its mates (1 mm apart by design) is aimed wide of them
      insert_speed: 0.0                   # m/s peak tool speed cap of insertions (0: none); set it (e.g. 0.03) with the executive's guarded_insertion
      max_grasp_candidates: 4            # feasible grasps ranked (IK + collision-free at grasp and pre-grasp)
      max_grasp_attempts: 24             # candidates tried at most (bounds the time to say no_grasp)
      ik_seeds: 8

# pose_estimator: declared with its defaults in nodes/pose_estimator.py PARAMS (method ours, the shipped checkpoint
# pose_ours.pt, cpu, 1 thread, 2048 mesh points); -p checkpoint:=<file> or a section here overrides them.
# scene_perception: declared in nodes/scene_perception.py PARAMS (no section: its defaults).
# assembly_executive and manual_planner: declared with their defaults in code (PARAMS in nodes/assembly_executive.py
# and nodes/manual_planner.py; `m2s param describe NODE NAME`); a section here only overrides them. The executive's
# job (stool) and run_root (runs/jobs) are set with -p or at run time with `m2s param set` (kept across a restart);
# cell_backend (sim | hardware) with -p. Not listed here: a node section in this file would win over -p.
