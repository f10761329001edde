# The synthetic complementary-depth benchmark (benchmarks/complementary.py): MonoCD, `paper` profile.
# CPU-sized: 416x128 synthetic frames, resnet18 features, plain neck, narrow heads. The baseline config
# differs only in model.complementary.
base: ../monocd_kitti.yaml
data:
  root: runs/bench/data
  synthetic: true
  synthetic_frames: 3000
  synthetic_val_fraction: 0.1667   # 2500 train, 500 val
  synthetic_size: [416, 128]
  synthetic_seed: 2024
  canvas: [416, 128]
  classes: [Car]
  filters: {min_box_height: 8, max_depth: 65}   # KITTI's 25 px filter, scaled to the 1/3-size images
  num_workers: 1
model:
  backbone: resnet18
  pretrained: false
  neck: plain
  head_conv: 32
solver:
  lr: 1.0e-3
  batch_size: 8
  epochs: 3
  decay_epochs: [2]
eval:
  interval: 0
  sampling: devkit
log_interval: 20
