# MonoCD as released (spec Appendix A): one-conv horizon head, horizon ground truth from planes files.
# Use with `monocd convert-official` weights. Training reproduces the release's behaviours (spec §9.2
# bugs 1 and 2) and decoding its post-processor (spec §6): switch them off to train / decode with the
# fixed formulas (DESIGN §3), e.g. --set released_bugs.comp_loss_sum=false.
base: monocd_kitti.yaml
data:
  horizon_source: planes
model:
  horizon_profile: released
released_bugs:
  y_glo_doubled_center: true   # training y_glo at (2 center + kp8) * 4 - pad (bug 1)
  comp_loss_sum: true          # invalid compensated-depth term summed, not averaged (bug 2)
decode:
  released_semantics: true     # horizon argmax over clamped probabilities on the release's columns,
                               # y_glo / 3D centre without P2's translation terms, kp depth fu H / (h + 1e-3),
                               # 2D boxes clamped to the padded canvas
