# SMOKE + MonoCD's complementary depth: the SMOKE recipe (smoke_kitti.yaml) with the branch attached. SMOKE
# has no keypoints, so the branch adds ONE complementary depth: Eq. 14 at the projected 3D centre, y_glo at
# the bottom-face centre, merged with the direct depth by uncertainty (Eq. 2). SMOKE's direct depth has no
# uncertainty of its own: with the branch the host learns one (depth_log_sigma, trained on the detached
# direct depth; monocd/models/hosts/smoke.py). The MonoCD paper has no SMOKE row (its Table 2: MonoDLE,
# MonoFlex, MonoCon).
base: smoke_kitti.yaml
model:
  complementary: true
  horizon_profile: paper     # 2 x (3x3 dilated conv + BN + ReLU) + 1x1 horizon head, with its own stems
loss:
  compensated_depth: 0.1     # MonoCD's weights for the branch's two terms
  horizon_hm: 1.0
