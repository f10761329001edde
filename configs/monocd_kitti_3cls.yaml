# MonoCD on Car, Pedestrian and Cyclist.
base: monocd_kitti.yaml
data:
  classes: [Car, Pedestrian, Cyclist]
eval:
  select_metric: Car/strict/3d/R40/moderate
