"""benchmarks/eval_speed.py: its set scored from files equals its set scored in memory, and the script runs."""

from __future__ import annotations

import json
import os
import sys
import tempfile

import numpy as np

from monocd.data.kitti import objects_to_arrays, read_label
from monocd.eval.kitti import evaluate, evaluate_folders
from tests.benchmarks.helpers import ROOT, load_benchmark


def _same(a, b) -> bool:
    """Nested dicts of arrays equal, bit for bit."""
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    return np.array_equal(a, b)


def _bench(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))  # the script imports benchmarks/machine.py
    return load_benchmark("eval_speed")


def test_scoring_from_files_equals_scoring_the_per_line_parse(monkeypatch, tmp_path):
    """evaluate_folders (bulk parse, flattened directly) gives every AP, recall and count of evaluate() on
    the frames read by the per-line parser: 120 frames of the benchmark's generator, DontCare included."""
    bench = _bench(monkeypatch)
    gt, dt = bench.make_set(120, seed=1)
    del dt["000007"]  # a frame without a result file
    bench.write_folder(tmp_path / "label_2", gt, with_score=False)
    bench.write_folder(tmp_path / "pred", dt, with_score=True)
    ids = sorted(gt)
    gt_read = {i: objects_to_arrays(read_label(tmp_path / "label_2" / f"{i}.txt")) for i in ids}
    dt_read = {i: objects_to_arrays(read_label(tmp_path / "pred" / f"{i}.txt", require_score=True))
               for i in ids if i != "000007"}
    want = evaluate(gt_read, dt_read, sampling="recall")
    got = evaluate_folders(tmp_path / "label_2", tmp_path / "pred", sampling="recall")
    assert got.ap == want.ap and got.num_gt == want.num_gt
    assert _same(got.recall, want.recall)
    assert got.flags[:len(want.flags)] == want.flags and "1 of 120 frames have no result file" in got.flags[-1]
    assert want.ap["Car"]["strict"]["bbox"]["R40"]["moderate"] > 10  # a real curve, not all zeros


def test_the_benchmark_prints_process_and_in_process_times(monkeypatch, tmp_path, capsys):
    bench = _bench(monkeypatch)
    monkeypatch.setenv("PYTHONPATH", str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # the script's temporary folder goes here
    monkeypatch.setattr(sys, "argv", ["eval_speed.py", "--frames", "20", "--repeat", "1", "--process-repeat", "1"])
    bench.main()
    out = json.loads(capsys.readouterr().out)
    assert out["frames"] == 20 and len(out["process"]["seconds"]) == 1 and out["process"]["startup_s"] > 0
    assert out["process_over_scoring"] > 0 and out["process"]["reported"][0].startswith("scored 20 frames")
    assert {"cpu", "cores", "numpy"} <= set(out["machine"])
    assert not list(tmp_path.iterdir())  # and is removed at the end
