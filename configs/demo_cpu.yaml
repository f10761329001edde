# `monocd demo` (= `make demo`): MonoCD trained from scratch on a CPU in minutes, on synthetic KITTI-format
# scenes rendered at 640x192 (about half KITTI's resolution). A reduced network (resnet18 features in place of
# DLA-34, plain-conv neck, narrow heads) so that a 2-core machine trains it in a few minutes; the detector,
# targets, losses and decoder are the paper's.
base: monocd_kitti.yaml
data:
  root: runs/demo/data
  synthetic: true
  synthetic_frames: 1200
  synthetic_size: [640, 192]
  synthetic_seed: 2024
  canvas: [640, 192]
  classes: [Car]
  # the synthetic scenes are half-size: KITTI's 25 px box-height filter becomes 12 px
  filters: {min_box_height: 12, max_depth: 65}
  num_workers: 1
model:
  backbone: resnet18
  pretrained: false
  neck: plain
  head_conv: 64
solver:
  lr: 1.0e-3
  batch_size: 8
  epochs: 4
  decay_epochs: [3]
eval:
  interval: 0
  sampling: devkit
log_interval: 10
seed: 7
