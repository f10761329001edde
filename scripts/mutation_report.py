"""Per-module table of a mutmut 3 run (``make mutation``; docs/reference/testing.md).

Reads the ``*.meta`` result files mutmut writes under ``mutants/`` and the list of mutants judged
equivalent (``docs/results/mutation/equivalent.txt``: one ``name  # reason`` per line; a reason starting with
``device:`` marks a device move that a CPU-only run cannot observe), and prints a Markdown table: per module
the mutants generated, killed (a test failed, or the mutant timed out), survived, without covering tests,
not yet checked, equivalent, device-only, and the kill rate of the checked mutants that are neither.
``--survivors`` lists every survivor (and every mutant without tests) not marked equivalent.

``--logs`` reads the final listings of ``mutmut run`` instead (its last lines, one ``<emoji> <mutant>``
per mutant), in the order given: a later log's result for a mutant replaces an earlier one. That is how a
module's run and the re-run of its survivors by name (after tests were added for them) combine into one
figure; ``docs/results/mutation/logs/`` holds the logs behind docs/reference/testing.md's table.

    python scripts/mutation_report.py [--mutants mutants] [--survivors]
    python scripts/mutation_report.py --logs LOG [LOG ...] [--survivors]
    python scripts/mutation_report.py --logs LOG [LOG ...] --names RESULTS   # only the mutants RESULTS lists

``--names`` takes a ``mutmut results --all true`` listing (``name: status`` per line) of a run at the commit
the figure is for: logs of older commits then count only for the mutants that still exist under that name
(a run at an older commit whose changed functions were re-run whole, as in docs/reference/testing.md).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

#: The mutated modules (pyproject [tool.mutmut] only_mutate), as table rows: prefix of the file path.
MODULES = (
    "monocd/geometry/",
    "monocd/models/losses.py",
    "monocd/models/complementary.py",
    "monocd/models/terms.py",
    "monocd/models/decode.py",
    "monocd/models/horizon_fit.py",
    "monocd/eval/kitti.py",
    "monocd/eval/iou.py",
    "monocd/eval/complementarity.py",
    "monocd/data/augment.py",
    "monocd/data/targets.py",
    "monocd/engine/predictor.py",
    "monocd/deploy/onnx_runner.py",
    "monocd/models/peaks.py",
    "monocd/models/hosts/base.py",
    "monocd/models/hosts/monoflex.py",
    "monocd/models/hosts/monodle.py",
    "monocd/models/hosts/monocon.py",
    "monocd/models/hosts/smoke.py",
)
KILLED = {1, 3, 36, -24, 24, 152, 255}  # killed by a failing test, or a timeout (mutmut's exit codes)
SURVIVED = {0}
NO_TESTS = {5, 33}
#: mutmut 3's result symbols in its final listing -> an exit code of the classes above
LOG_CODES = {"🎉": 1, "⏰": -24, "🙁": 0, "🫥": 33, "🤔": 2, "🔇": 34, "🧙": 37}


def read_logs(paths: list[Path]) -> dict[str, dict[str, int]]:
    """``{source file: {mutant: exit code}}`` from mutmut listings; later files override earlier ones."""
    out: dict[str, dict[str, int]] = {}
    for path in paths:
        for n, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
            symbol, _, name = line.strip().partition(" ")
            if symbol not in LOG_CODES or "__mutmut_" not in name:
                continue
            module = name.split("__mutmut_")[0].rsplit(".x", 1)[0]
            if not module.startswith("monocd.") or not name.rsplit(".", 1)[-1].startswith("x"):
                sys.exit(f"{path}:{n}: expected '<symbol> monocd.<module>.x_<function>__mutmut_<n>', got {line!r}")
            out.setdefault(module.replace(".", "/") + ".py", {})[name] = LOG_CODES[symbol]
    return out


def read_names(path: Path) -> set[str]:
    """The mutant names of a ``mutmut results --all true`` listing (``name: status``)."""
    out = set()
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        name, sep, _ = line.strip().partition(":")
        if not line.strip():
            continue
        if not sep or "__mutmut_" not in name:
            sys.exit(f"{path}:{n}: expected '<mutant name>: <status>', got {line!r}")
        out.add(name.strip())
    return out


def read_equivalent(path: Path) -> dict[str, str]:
    out: dict[str, str] = {}
    if not path.exists():
        return out
    for n, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        name, _, reason = line.partition("#")
        if not reason.strip():
            sys.exit(f"{path}:{n}: expected 'mutant_name  # reason', got {line!r}")
        out[name.strip()] = reason.strip()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mutants", default="mutants")
    ap.add_argument("--equivalent", default="docs/results/mutation/equivalent.txt")
    ap.add_argument("--survivors", action="store_true")
    ap.add_argument("--logs", nargs="+", type=Path, help="final listings of mutmut run, oldest first")
    ap.add_argument("--names", type=Path, help="`mutmut results --all true` of the commit: count only these mutants")
    args = ap.parse_args()
    root = Path(args.mutants)
    if args.logs:
        results = read_logs(args.logs)
    else:
        results = {str(meta.relative_to(root))[: -len(".meta")]: json.loads(meta.read_text())["exit_code_by_key"]
                   for meta in root.rglob("*.meta")}
    if args.names:
        keep = read_names(args.names)
        results = {f: {k: v for k, v in r.items() if k in keep} for f, r in results.items()}
    equivalent = read_equivalent(Path(args.equivalent))
    rows, open_ = [], []
    for module in MODULES:
        files = sorted(f for f in results if (f.startswith(module) if module.endswith("/") else f == module))
        c: Counter = Counter()
        for f in files:
            for name, code in results[f].items():
                c["total"] += 1
                if name in equivalent and code not in KILLED:
                    c["device_only" if equivalent[name].startswith("device:") else "equivalent"] += 1
                elif code is None:
                    c["not_checked"] += 1
                elif code in KILLED:
                    c["killed"] += 1
                elif code in SURVIVED:
                    c["survived"] += 1
                    open_.append((name, "survived"))
                elif code in NO_TESTS:
                    c["no_tests"] += 1
                    open_.append((name, "no tests"))
                else:
                    c["other"] += 1
                    open_.append((name, f"exit code {code}"))
        checked = c["killed"] + c["survived"] + c["no_tests"] + c["other"]
        rate = f"{100.0 * c['killed'] / checked:.1f} %" if checked else "-"
        rows.append((module, c["total"], c["killed"], c["survived"], c["no_tests"], c["not_checked"],
                     c["equivalent"], c["device_only"], rate))
    print("| module | mutants | killed | survived | no tests | not checked | equivalent | device-only "
          "| kill rate (non-equiv.) |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print("| " + " | ".join(str(v) for v in r) + " |")
    if args.survivors:
        print()
        for name, why in open_:
            print(f"{why}: {name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
