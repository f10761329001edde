# The synthetic complementary-depth benchmark (benchmarks/complementary.py): MonoCD, `paper` profile.
# CPU-sized (the whole benchmark, 2 models x 2 seeds: 97.6 min measured on a 2-core CPU, docs/complementary.md):
# 416x128 synthetic car scenes, resnet18 features, plain neck, narrow heads. The baseline config differs only
# in model.complementary.
base: ../monocd_kitti.yaml
data:
  root: runs/bench/data
  synthetic: true
  synthetic_frames: 3000
  synthetic_val_fraction: 0.1667   # 2500 train, 500 val
  synthetic_size: [416, 128]
  synthetic_seed: 2024
  synthetic_classes: [Car]
  synthetic_max_objects: 10
  # pinned: docs/complementary.md was measured on the former default scenes (pitch / roll uniform +-3 / +-2 deg,
  # visible horizon); issue #12's new run will use the kitti profile
  synthetic_profile: stress
  canvas: [416, 128]
  classes: [Car]
  filters: {min_box_height: 8, max_depth: 65}   # KITTI's 25 px filter, scaled to the 1/3-size images
  num_workers: 1
model:
  backbone: resnet18
  pretrained: false
  neck: plain
  head_conv: 32
decode:
  uncertainty_as_confidence: false   # as in the demo: sigmas of short runs are >= 1 m, which zeroes every score
  score_threshold: 0.1
solver:
  lr: 1.0e-3
  batch_size: 4
  epochs: 2
  decay_epochs: []
eval:
  interval: 0
  sampling: devkit
log_interval: 20
