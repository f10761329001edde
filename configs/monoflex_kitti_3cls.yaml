# MonoFlex (Zhang et al., CVPR 2021) following its released 3-class recipe as far as the MonoCD release
# documents the differences (spec §1.2, §9.1, Appendix A): Car, Pedestrian and Cyclist, no strict filter
# (only z > 0 and the [0.9, 20] annotation filter), no complementary depth (the corner and soft-depth
# losses then combine the 4 MonoFlex depths, MonoFlex's 'soft_combine'), AdamW 3e-4, weight decay 1e-5,
# batch 8, 100 epochs with x0.1 at 80 and 90 (the schedule MonoCD kept from MonoFlex).
base: monocd_kitti.yaml
data:
  classes: [Car, Pedestrian, Cyclist]
  filters: {max_occlusion: null, max_truncation: null, min_box_height: 0, min_depth: 0, max_depth: .inf}
model:
  host: monoflex
  complementary: false
eval:
  select_metric: Car/strict/3d/R40/moderate
