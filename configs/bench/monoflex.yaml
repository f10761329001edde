# The MonoFlex baseline of the synthetic benchmark: identical to bench/monocd.yaml but for the global branch.
base: monocd.yaml
model:
  complementary: false
data:
  synthetic_profile: stress   # pinned as in monocd.yaml (docs/complementary.md's scenes)
