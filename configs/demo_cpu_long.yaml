# `monocd demo --long`: the longer, better demo run (about 7 minutes of a quiet 2-core CPU): 640 synthetic
# frames (540 train, 100 val), 3 epochs = 405 iterations at batch 4, LR x0.1 for the last epoch.
base: demo_cpu.yaml
data:
  synthetic_frames: 640
  synthetic_val_fraction: 0.157    # 540 train, 100 val
solver:
  epochs: 3
  decay_epochs: [2]
