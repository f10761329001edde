# The synthetic complementary-depth benchmarks (benchmarks/complementary.py, benchmarks/table2.py): MonoCD,
# `paper` profile, CPU-sized: 416x128 synthetic car scenes, resnet18 features, plain neck, narrow heads. The
# benchmarks size the training length to their time budget with a probe (solver.epochs below is only a default).
# The baseline config differs only in model.complementary.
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
  synthetic_profile: kitti   # KITTI-like roads, mostly hidden horizon (docs/reference/synthetic.md); `stress` = the old scenes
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
