"""Benchmark scripts are files, not modules of the package: load one by name."""

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def load_benchmark(name: str):
    """The module ``benchmarks/<name>.py``, freshly executed (registered under ``name``, as the scripts import
    each other, and as dataclasses and pickle need)."""
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod
