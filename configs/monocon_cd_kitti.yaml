# MonoCon + MonoCD's complementary depth (paper Table 2): the MonoCon recipe of monocon_kitti.yaml with the
# horizon head, the ground plane and the complementary depths from MonoCon's corner keypoints (3 depths: the
# centre segment and the diagonal edge pairs 0-4 / 2-6 and 1-5 / 3-7, as MonoFlex's; y_glo at the mean of the
# 4 bottom corners), merged with MonoCon's direct depth by their uncertainties.
base: monocon_kitti.yaml
model:
  complementary: true
