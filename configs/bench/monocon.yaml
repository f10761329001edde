# The monocon host of the synthetic Table 2 (benchmarks/table2.py): the benchmark's data, backbone, neck and solver
# (configs/bench/monocd.yaml), the host's own heads, losses and decoder; without the complementary depths.
base: monocd.yaml
model:
  host: monocon
  complementary: false
