# `monocd demo` (= `make demo`): MonoCD trained from scratch on the CPU in about 2 minutes on a quiet 2-core
# machine (sized so that `make demo` stays under 10 minutes on a machine 3x slower), on synthetic KITTI-format
# scenes rendered at 416x128 (a third of KITTI's resolution). The network is reduced so that a CPU can train
# it (resnet18 features in place of DLA-34, plain-conv neck, narrow heads); the detector, its targets, losses
# and decoder are the paper's. `monocd demo --long` (configs/demo_cpu_long.yaml) trains longer and better.
base: monocd_kitti.yaml
data:
  root: runs/demo/data
  synthetic: true
  synthetic_frames: 360
  synthetic_val_fraction: 0.2      # 288 train, 72 val: 2 epochs = 144 iterations at batch 4
  synthetic_size: [416, 128]
  synthetic_seed: 2024
  # KITTI-like scenes (the generator's default profile, docs/reference/synthetic.md): road tilt, depth histogram,
  # label offsets from the plane and a mostly hidden horizon as on KITTI
  synthetic_profile: kitti
  synthetic_classes: [Car]         # car-only scenes: more positives per step
  synthetic_max_objects: 10
  canvas: [416, 128]
  classes: [Car]
  # the images are a third of KITTI's size: its 25 px box-height training filter becomes 8 px
  filters: {min_box_height: 8, max_depth: 65}
  num_workers: 1
model:
  backbone: resnet18
  pretrained: false
  neck: plain
  head_conv: 32
decode:
  # a few minutes of training leave the depth sigmas above 1 m, where the release's score
  # heat * (1 - clamp(sigma, 0.01, 1)) is 0 for every box: rank by the heatmap instead
  uncertainty_as_confidence: false
  score_threshold: 0.1
solver:
  lr: 1.0e-3
  batch_size: 4              # more updates in the same time: what a short from-scratch run needs
  epochs: 2
  decay_epochs: []
eval:
  interval: 0
  sampling: devkit
log_interval: 10
seed: 7
