# A tiny CPU configuration for the tests: small synthetic frames, resnet18 backbone, plain neck, narrow heads.
base: monocd_kitti.yaml
data:
  root: runs/data/tiny
  synthetic: true
  synthetic_frames: 16
  synthetic_size: [256, 96]
  synthetic_seed: 0
  canvas: [256, 96]
  filters: {min_box_height: 8, max_depth: 70}
  num_workers: 0
model:
  backbone: resnet18
  pretrained: false
  neck: plain
  head_conv: 16
solver:
  batch_size: 2
  epochs: 1
  decay_epochs: []
eval:
  interval: 0
log_interval: 1
