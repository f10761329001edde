# The MonoFlex baseline from the same code: no horizon head, no complementary depths (4 depths).
base: monocd_kitti.yaml
model:
  complementary: false
