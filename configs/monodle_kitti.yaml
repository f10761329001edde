# MonoDLE (Ma et al., CVPR 2021) as a host, without the complementary depth: KITTI train/val (Chen et al.),
# the recipe of MonoDLE's paper and public release. Where they differ we follow the release (noted below).
base: monocd_kitti.yaml
data:
  classes: [Car]             # the release's example config trains Car (writelist); its heads have 3 classes
  # the release drops KITTI's "unknown" difficulty (box < 25 px, occlusion > 2, truncation > 0.5) and
  # depths outside [2, 65] m
  filters: {max_occlusion: 2, max_truncation: 0.5, min_box_height: 25, min_depth: 2, max_depth: 65}
  flip_prob: 0.5             # the release also crops / rescales (p 0.5) and masks the 3D losses there;
                             # our pipeline has flip only
model:
  host: monodle
  complementary: false
  backbone: dla34
  pretrained: true           # ImageNet DLA-34 (the release loads it too)
  neck: plain                # DLAUp with plain 3x3 convs (+ BN + ReLU), no DCN, as released
  head_conv: 256             # every head: 3x3 conv (64 -> 256) + ReLU + 1x1
  host_options:
    # size_3d regresses (h, w, l) directly: the release's default (meanshape: False); true: its paper's
    # residual to the class mean
    size_residual: false
decode:
  max_detections: 50
  score_threshold: 0.2       # on the heatmap score; the reported score is heat * exp(-log sigma)
solver:
  optimizer: adam            # Adam with L2 weight decay (not AdamW), biases undecayed, betas (0.9, 0.999)
  lr: 1.25e-3
  weight_decay: 1.0e-5
  bias_lr_factor: 1.0
  bias_weight_decay: false
  betas: [0.9, 0.999]
  batch_size: 16             # the paper's batch (the release's example config uses 32)
  epochs: 140
  warmup_epochs: 5           # cosine warm-up from 1e-5, one LR per epoch, as released
  warmup_init_lr: 1.0e-5
  # x0.1 at epochs 90 and 120 as configured in the release (its step scheduler does not count the 5 warm-up
  # epochs, so there the decays land at epochs 95 and 125)
  decay_epochs: [90, 120]
  decay_factor: 0.1
