# SMOKE (Liu, Wu and Toth, CVPR Workshops 2020) as a host, without the complementary depth: KITTI train/val
# (Chen et al.), the recipe of SMOKE's public release (configs/smoke_gn_vector.yaml over its defaults.py).
# Where paper and release differ we follow the release (noted below).
base: monocd_kitti.yaml
data:
  classes: [Car, Pedestrian, Cyclist]  # the release's DETECT_CLASSES (one heatmap channel each)
  max_objects: 40            # the release's MAX_OBJECTS is 30; its loss divides by 10 x the slots (ours: 40)
  # the release filters nothing but the class and drops objects whose projected 3D centre leaves the map
  filters: {max_occlusion: null, max_truncation: null, min_box_height: 0, min_depth: 0, max_depth: .inf,
            anno_truncation: null, consider_outside: false}
  flip_prob: 0.5             # the release also shifts / rescales (p 0.3, +-0.2 / +-0.4) and then drops the
                             # regression targets of that image; our pipeline has flip only
model:
  host: smoke
  complementary: false
  backbone: dla34
  pretrained: true           # ImageNet DLA-34 (the release loads it too)
  neck: dcn                  # DLA-34 + DLAUp with deformable convs (the release's DLA-34-DCN; it also swaps
                             # the backbone's BatchNorm for GroupNorm, we keep the shared BN backbone)
  head_conv: 256             # both heads: 3x3 conv (64 -> 256) + GroupNorm (32) + ReLU + 1x1
  # the loss: the release's normalisation (each corner group / (10 x the object slots)); four groups (depth,
  # offset, dimension, orientation) as issue #19 specifies (the SMOKE paper is not in this repository), where
  # the release joins depth and offset into one location group: joint_location: true
  host_options:
    joint_location: false
decode:
  max_detections: 50         # DETECTIONS_PER_IMG
  score_threshold: 0.25      # DETECTIONS_THRESHOLD, on the heatmap score (SMOKE's score is the heat)
solver:
  optimizer: adam            # plain Adam, no weight decay, biases at 2 x the LR, as released
  lr: 2.5e-4
  weight_decay: 0.0
  bias_lr_factor: 2.0
  betas: [0.9, 0.999]
  batch_size: 32
  # the release's shipped config runs 25000 iterations of 32 images with x0.1 at iterations 10000 and 18000;
  # on the 3712 train images that is 216 epochs, decays at 86 and 155 (its defaults.py, which the paper's
  # ~60 trainval epochs with decays at 25 and 40 match, is 14500 iterations with decays at 5850 and 9350)
  epochs: 216
  decay_epochs: [86, 155]
  decay_factor: 0.1
eval:
  select_metric: Car/strict/3d/R40/moderate
