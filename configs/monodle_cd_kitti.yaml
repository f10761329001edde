# MonoDLE + MonoCD's complementary depth (paper Table 2): the MonoDLE recipe (monodle_kitti.yaml) with the
# branch attached. MonoDLE has no keypoints, so the branch adds ONE complementary depth: Eq. 14 at the
# projected 3D centre, y_glo at the bottom-face centre, merged with the direct depth by uncertainty (Eq. 2).
base: monodle_kitti.yaml
model:
  complementary: true
  horizon_profile: paper     # 2 x (3x3 dilated conv + BN + ReLU) + 1x1 horizon head, with its own stems
loss:
  compensated_depth: 0.1     # MonoCD's weights for the branch's two terms
  horizon_hm: 1.0
