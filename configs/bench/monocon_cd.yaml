# The monocon host of the synthetic Table 2 with MonoCD's complementary branch (benchmarks/table2.py).
base: monocon.yaml
model:
  complementary: true
