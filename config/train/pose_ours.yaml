# Per-step pose estimator, the paper's architecture in the CPU-sized configuration (docs/pose_model.md):
# 128x128 grey drawings + x/y channels, 512 points per component, a light PointNet++ (64x16 / 16x16 groups),
# batches of whole divisions (20 = 4 x 5 views).
# Train: m2s-train --config config/train/pose_ours.yaml   (or python -m m2s_ros.core.model.train --config ...)
name: ours
seed: 0
data:
  root: data/pose_v1          # m2s-dataset generate ... --out data/pose_v1 (train/ and test/ split by item)
  split: train
  val_items_fraction: 0.05    # whole training items held out for the validation log (never the test split)
  max_val_samples: 256
model:
  variant: ours
  image_size: 128
  n_points: 512
  width_mult: 0.5             # MobileNetV2 at half width: the CPU-sized configuration
  aspp_channels: 128
  d_model: 256
  n_layers: 3
  n_heads: 8
  coord_channels: true        # x, y input channels (CoordConv): where a line is drawn survives the pooling
loss: {rot: 1.0, trans: 1.0, chamfer: 1.0, point_mse: 20.0, equiv: 0.1, chamfer_points: 128, permute: true}
train:
  batch_size: 20              # whole divisions: 4 x 5 views of the same clouds (group_views)
  group_views: true
  snapshots_min: [25]         # a copy at the ablations' budget, for the equal-time comparison
  lr: 3.0e-4                   # measured best of 1e-3 / 3e-4 on a 200-step fit (ours and mean_max alike)
  weight_decay: 1.0e-4
  warmup_steps: 150
  time_budget_min: 78          # minutes on one core; the cosine follows this clock (shipped: --resume to 148)
  max_steps: null
  grad_clip: 1.0
  log_every: 20
  val_every: 500
  checkpoint_every: 250
  threads: 1                  # one core each: ours and the ablations train side by side on the 2 cores
out:
  dir: runs/train/ours
  export: m2s_ros/assets/models/pose_ours.pt
  export_fp16: true
