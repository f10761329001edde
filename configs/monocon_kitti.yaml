# MonoCon (Liu, Xue, Wu, AAAI 2022) as a host of this code base: Car, KITTI train/val (Chen et al.), the recipe
# of its public release (mmdetection3d-0.14.0 configs: models/monocon_dla34.py, schedules/cyclic_200e_monocon.py,
# datasets/kitti-mono3d-car-monocon.py). Where the release and the paper differ we follow the release.
# Deviations, all stated:
# - neck: our DLAUp + IDAUp with plain 3x3 convs (neck: plain), the release's DLAUp has no deformable conv either;
# - heads: 3x3 conv + attentive BN (10 affine transforms, momentum 0.03, eps 1e-3) + ReLU + 1x1, as released;
#   plain BatchNorm instead: MonoCD(host="monocon", host_options={"norm": "bn"}) (no config field);
# - dims loss: dimension-aware L1 divided by the target dims (MonoDLE's definition); the release divides by its
#   own detached prediction;
# - 2D-centre target: the centre of our `box2d` target (the projected box when it lies inside the image, else
#   the label box); the release uses the label box;
# - augmentation: only the horizontal flip (p 0.5) exists in our pipeline. Missing from the release's train
#   pipeline: PhotoMetricDistortion (brightness +-32, contrast and saturation 0.5-1.5, hue +-18) and
#   RandomShift (p 0.5, up to 32 px);
# - optimizer: the release exempts norm and bias parameters from weight decay; ours decays all of them.
base: monocd_kitti.yaml
data:
  # the release's filters: 2D height >= 25 px, depth 2-65 m, truncation <= 0.5, occlusion <= 2
  filters: {max_occlusion: 2, max_truncation: 0.5, min_box_height: 25, min_depth: 2, max_depth: 65}
  flip_prob: 0.5
model:
  host: monocon
  complementary: false
  backbone: dla34
  pretrained: true
  neck: plain
  head_conv: 64
decode:
  max_detections: 30         # the release's topk 30, threshold 0.4 on heat * exp(-depth log sigma)
  score_threshold: 0.4
  uncertainty_as_confidence: true
solver:
  lr: 2.25e-4
  betas: [0.95, 0.99]
  weight_decay: 1.0e-5
  bias_lr_factor: 2.0
  batch_size: 8
  epochs: 200
  decay_epochs: []
  lr_schedule: onecycle      # mmcv "cyclic" policy, one cycle: lr x10 at 40 % of the run, then to lr x 1e-4
  onecycle_peak: 10.0
  onecycle_final: 1.0e-4
  onecycle_pct_up: 0.4
  onecycle_momentum: [0.85, 0.95]   # beta1 0.95 -> 0.85 at the LR peak -> 0.95
  grad_clip: 35.0
