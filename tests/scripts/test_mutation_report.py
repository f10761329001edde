"""scripts/mutation_report.py reading mutmut's final listings: later logs override, equivalents set apart."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def report(tmp_path: Path, *logs: str, equivalent: str = "", names: str | None = None) -> list[str]:
    paths = []
    for i, text in enumerate(logs):
        paths.append(tmp_path / f"{i}.log")
        paths[-1].write_text(text, encoding="utf-8")
    eq = tmp_path / "equivalent.txt"
    eq.write_text(equivalent, encoding="utf-8")
    extra = []
    if names is not None:
        (tmp_path / "names.results").write_text(names, encoding="utf-8")
        extra = ["--names", str(tmp_path / "names.results")]
    out = subprocess.run([sys.executable, str(ROOT / "scripts" / "mutation_report.py"), "--equivalent", str(eq),
                          "--survivors", *extra, "--logs", *map(str, paths)], capture_output=True, text=True,
                         check=True)
    return out.stdout.splitlines()


def row(lines: list[str], module: str) -> list[str]:
    return next(line for line in lines if line.startswith(f"| {module} |")).strip("| ").split(" | ")


def test_a_rerun_replaces_the_first_result_and_equivalents_are_set_apart(tmp_path):
    run = ("🎉 monocd.eval.iou.x_a__mutmut_1\n🙁 monocd.eval.iou.x_a__mutmut_2\n🙁 monocd.eval.iou.x_a__mutmut_3\n"
           "🫥 monocd.eval.iou.xǁBoxǁarea__mutmut_1\n⏰ monocd.eval.iou.x_a__mutmut_4\nprogress 4/5 noise\n")
    rerun = "🎉 monocd.eval.iou.x_a__mutmut_2\n"
    lines = report(tmp_path, run, rerun, equivalent="monocd.eval.iou.x_a__mutmut_3  # same numbers\n")
    # 5 mutants: killed 1, 2 (re-run), 4 (timeout); 3 equivalent; the method's mutant has no tests
    assert row(lines, "monocd/eval/iou.py") == ["monocd/eval/iou.py", "5", "3", "0", "1", "0", "1", "0", "75.0 %"]
    assert "no tests: monocd.eval.iou.xǁBoxǁarea__mutmut_1" in lines
    # the order matters: the first run read last wins
    lines = report(tmp_path, rerun, run, equivalent="monocd.eval.iou.x_a__mutmut_3  # same numbers\n")
    assert row(lines, "monocd/eval/iou.py")[2:4] == ["2", "1"]
    assert "survived: monocd.eval.iou.x_a__mutmut_2" in lines


def test_names_keep_only_the_mutants_of_the_commit_the_figure_is_for(tmp_path):
    old = "🎉 monocd.eval.iou.x_a__mutmut_1\n🙁 monocd.eval.iou.x_a__mutmut_2\n🎉 monocd.eval.iou.x_gone__mutmut_1\n"
    new = "🎉 monocd.eval.iou.x_a__mutmut_2\n🙁 monocd.eval.iou.x_a__mutmut_3\n"
    names = ("monocd.eval.iou.x_a__mutmut_1: killed\nmonocd.eval.iou.x_a__mutmut_2: killed\n"
             "monocd.eval.iou.x_a__mutmut_3: survived\n")
    lines = report(tmp_path, old, new, names=names)
    # x_gone no longer exists: 3 mutants, 2 killed (1 from the old run, 2 re-run), 3 survived
    assert row(lines, "monocd/eval/iou.py") == ["monocd/eval/iou.py", "3", "2", "1", "0", "0", "0", "0", "66.7 %"]
    (tmp_path / "bad.results").write_text("not a listing\n", encoding="utf-8")
    bad = subprocess.run([sys.executable, str(ROOT / "scripts" / "mutation_report.py"), "--names",
                          str(tmp_path / "bad.results"), "--logs", str(tmp_path / "0.log")], capture_output=True,
                         text=True)
    assert bad.returncode != 0 and "bad.results:1: expected '<mutant name>: <status>'" in bad.stderr
