# The MonoFlex baseline from the same code: no horizon head, no complementary depths (4 depths).
# It uses MonoCD's Car-only recipe (strict filter, the MonoCD schedule of monocd_kitti.yaml), i.e. the
# baseline of MonoCD's ablations, not MonoFlex's released 3-class recipe (monoflex_kitti_3cls.yaml).
base: monocd_kitti.yaml
model:
  host: monoflex
  complementary: false
