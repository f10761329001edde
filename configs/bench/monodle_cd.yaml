# The monodle host of the synthetic Table 2 with MonoCD's complementary branch (benchmarks/table2.py).
base: monodle.yaml
model:
  complementary: true
