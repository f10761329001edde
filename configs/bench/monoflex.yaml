# The MonoFlex baseline of the synthetic benchmark: identical to bench/monocd.yaml but for the global branch.
base: monocd.yaml
model:
  complementary: false
