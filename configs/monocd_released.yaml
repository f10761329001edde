# MonoCD as released (spec Appendix A): one-conv horizon head, horizon ground truth from planes files.
# Our fixes of the release's bugs stay on (DESIGN §3). Use with `monocd convert-official` weights.
base: monocd_kitti.yaml
data:
  horizon_source: planes
model:
  horizon_profile: released
