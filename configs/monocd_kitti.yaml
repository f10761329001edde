# MonoCD, `paper` profile (DESIGN §3): Car, KITTI train/val (Chen et al.), the released schedule (spec §7).
data:
  root: data/kitti
  train_split: train
  val_split: val
  classes: [Car]
  canvas: [1280, 384]
  down_ratio: 4
  max_objects: 40
  horizon_source: auto       # planes files when present, else a plane fitted through object bottoms
  horizon_radius: 2
  flip_prob: 0.5
  camera_height: 1.65
  filters: {max_occlusion: 2, max_truncation: 0.5, min_box_height: 25, min_depth: 2, max_depth: 65}
  num_workers: 4
model:
  complementary: true
  horizon_profile: paper     # 2 x (3x3 dilated conv + BN + ReLU) + 1x1
  backbone: dla34
  pretrained: true           # ImageNet DLA-34 through timm (or model.pretrained_path=FILE offline)
  neck: dcn
  head_conv: 256
decode:
  max_detections: 50
  score_threshold: 0.2
  horizon_fit: ls
  camera_height: 1.65
solver:
  lr: 3.0e-4
  weight_decay: 1.0e-5
  bias_lr_factor: 2.0
  batch_size: 8
  epochs: 100
  decay_epochs: [80, 90]
  decay_factor: 0.1
eval:
  interval: 1
  select_metric: Car/strict/3d/R40/moderate
seed: 107801
