"""monocd.data.check / `monocd check-data`: every problem of a split at once, each naming file, line, field."""

import shutil

import numpy as np
import pytest

from monocd.cli import main
from monocd.data.check import check_split, image_size
from monocd.data.kitti import write_plane, write_split
from monocd.errors import FileFormatError
from tests.conftest import FIXTURE_IDS, KITTI_FIXTURE

GOOD = "Car 0.00 0 1.85 387.63 181.54 423.81 203.12 1.67 1.87 3.69 -16.53 2.39 58.49 1.57"


@pytest.fixture
def root(tmp_path):
    dst = tmp_path / "kitti"
    shutil.copytree(KITTI_FIXTURE / "training", dst / "training")
    (dst / "ImageSets").mkdir()
    write_split(dst / "ImageSets" / "train.txt", FIXTURE_IDS)
    return dst


def test_the_real_fixture_frames_are_clean(root):
    rep = check_split(root, "train")
    assert rep.ok, rep.format()
    assert rep.frames == 3 and rep.objects > 0
    assert image_size(root / "training" / "image_2" / "000001.png") == (1242, 375)


def test_every_problem_is_reported_with_file_line_and_field(root):
    label = root / "training" / "label_2" / "000001.txt"
    bad = [
        GOOD.replace(" 1.67 1.87 3.69 ", " -1.67 1.87 3.69 "),  # line 1: h < 0
        GOOD.replace(" 58.49 ", " -4.00 "),  # line 2: behind the camera
        GOOD.replace("Car 0.00 0 ", "Car 1.50 5 "),  # line 3: truncation and occlusion out of range
        GOOD.replace("387.63 181.54 423.81", "430.00 181.54 423.81"),  # line 4: x2 <= x1
        GOOD.replace("423.81 203.12", "1300.00 203.12"),  # line 5: outside the 1242 px wide image
        "Car 0.00 0 1.85 387.63",  # line 6: malformed
        GOOD,  # line 7: fine
        "DontCare -1 -1 -10 500.00 180.00 520.00 190.00 -1 -1 -1 -1000 -1000 -1000 -10",  # fine (placeholders)
    ]
    label.write_text("\n".join(bad) + "\n")
    (root / "training" / "calib" / "000002.txt").unlink()
    write_plane(root / "training" / "planes" / "000000.txt", (0.0, -0.5, 0.866, 1.65))  # 60 deg from vertical
    rep = check_split(root, "train")
    got = {(p.path.rsplit("/", 1)[-1], p.line, p.field) for p in rep.problems}
    assert got == {
        ("000001.txt", 1, "h"), ("000001.txt", 2, "z"), ("000001.txt", 3, "truncated"),
        ("000001.txt", 3, "occluded"), ("000001.txt", 4, "x2"), ("000001.txt", 5, "x2"), ("000001.txt", 6, None),
        ("000002.txt", None, None), ("000000.txt", 4, "a b c"),
    }, rep.format()
    msgs = {(p.line, p.field): p.message for p in rep.problems if p.path == str(label)}
    assert "must be positive" in msgs[(1, "h")] and "behind the camera" in msgs[(2, "z")]
    assert "expected 15 fields" in msgs[(6, None)] and "1242x375" in msgs[(5, "x2")]
    assert "calibration file not found" in rep.format() and "60 deg from vertical" in rep.format()


def test_the_command_lists_everything_and_exits_non_zero(root, capsys):
    assert main(["check-data", str(root), "--split", "train"]) == 0
    assert "no problems" in capsys.readouterr().out
    label = root / "training" / "label_2" / "000000.txt"
    label.write_text(GOOD.replace(" 1.67 ", " -1.67 ") + "\n" + GOOD.replace(" 58.49 ", " 0.00 ") + "\n")
    (root / "training" / "image_2" / "000002.png").write_bytes(b"\x89PNG broken")
    split_file = root / "ImageSets" / "train.txt"
    assert main(["check-data", str(root), "--split", str(split_file)]) == 1
    out = capsys.readouterr().out
    assert f"{label}:1: h: dimension h=-1.67 m must be positive" in out
    assert f"{label}:2: z: " in out and "000002.png: not a readable image" in out
    assert "3 problem(s) in 2 file(s)" in out


def test_an_empty_split_is_an_error_naming_the_file(root, capsys):
    empty = root / "ImageSets" / "empty.txt"
    empty.write_text("\n")
    with pytest.raises(FileFormatError, match="lists no frame ids"):
        check_split(root, "empty")
    assert main(["check-data", str(root), "--split", "empty"]) == 2
    assert f"{empty}: the split file lists no frame ids" in capsys.readouterr().err
    # folder-mode eval too
    assert main(["eval", "--gt-dir", str(root / "training" / "label_2"), "--pred-dir", str(root),
                 "--split", str(empty)]) == 2
    assert str(empty) in capsys.readouterr().err


def test_show_and_folder_eval_refuse_a_negative_dimension(root, tmp_path, capsys):
    label = root / "training" / "label_2" / "000001.txt"
    label.write_text(GOOD.replace(" 1.67 1.87 ", " -1.67 1.87 ") + "\n")
    assert main(["show", str(root), "--id", "1", "--out", str(tmp_path / "x.png")]) == 2
    assert f"{label}:1: h: dimension h=-1.67 m must be positive" in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()
    assert main(["eval", "--gt-dir", str(root / "training" / "label_2"), "--pred-dir", str(tmp_path)]) == 2
    assert f"{label}:1: h: " in capsys.readouterr().err


def _per_line_check(paths, sizes, known_types):
    """The label check as it was written before the bulk reader: each line parsed, then its values checked."""
    from monocd.data.check import Problem, object_problems
    from monocd.data.kitti import parse_label_line

    problems, objects = [], 0
    for path, size in zip(paths, sizes):
        if not path.is_file():
            problems.append(Problem(str(path), None, None, "label file not found"))
            continue
        for n, raw in enumerate(path.read_text().splitlines(), start=1):
            if not raw.strip():
                continue
            try:
                obj = parse_label_line(raw, path, n, known_types=known_types)
            except FileFormatError as err:
                problems.append(Problem(err.path, err.line, None, err.message))
                continue
            objects += obj.type != "DontCare"
            problems += [Problem(str(path), n, f, m) for f, m in object_problems(obj, size)]
    return problems, objects


def test_the_vectorised_label_check_reports_what_the_per_line_check_did(tmp_path):
    """Random objects on and around every bound (box edges and image borders with their 1 px slack, zero and
    negative sizes, z = 0, truncation 0 / 1, occlusion -1..4), every type, DontCare placeholders, malformed
    lines among them, images of two sizes or none: the same problems in the same order, the same count."""
    from monocd.data.check import check_label_files
    from monocd.data.kitti import KITTI_TYPES

    rng = np.random.default_rng(3)
    edge = {"x": [-1.01, -1.0, 0.0, 600.0, 1242.0, 1243.0, 1243.01],
            "y": [-1.01, -1.0, 0.0, 180.0, 375.0, 376.0, 376.5],
            "size": [-0.0, 0.0, -1.0, 0.01, 1.5], "z": [-1000.0, -0.0, 0.0, 0.01, 30.0],
            "t": [-0.01, -0.0, 0.0, 0.5, 1.0, 1.01, -1.0]}
    paths, sizes = [], []
    for f in range(40):
        lines = []
        for _ in range(rng.integers(0, 12)):
            if rng.uniform() < 0.08:
                lines.append(GOOD.replace("58.49", "zz") if rng.uniform() < 0.5 else "Car 1 2 3")
                continue
            def pick(key, good):  # mostly a good value, so that many objects have a single problem
                return rng.choice(edge[key]) if rng.uniform() < 0.2 else good

            x1, x2, y1, y2 = pick("x", 100.0), pick("x", 200.0), pick("y", 150.0), pick("y", 190.0)
            h, w, l = pick("size", 1.5), pick("size", 1.6), pick("size", 3.9)
            occ = rng.integers(-1, 5) if rng.uniform() < 0.2 else 1
            v = [pick("t", 0.5), occ, 0.3, x1, y1, x2, y2, h, w, l, 1.0, 1.6, pick("z", 30.0), 0.1]
            t = KITTI_TYPES[rng.integers(len(KITTI_TYPES))]
            lines.append(" ".join([t, *(f"{x:g}" for x in v)]))
        path = tmp_path / f"{f:06d}.txt"
        if f != 5:  # one missing file
            path.write_text("\n".join(lines) + "\n")
        paths.append(path)
        sizes.append([None, (1242, 375), (640, 480)][f % 3])
    for known_types in (KITTI_TYPES, None):
        for sz in (sizes, None):
            report = check_label_files(paths, sizes=sz, known_types=known_types)
            want, objects = _per_line_check(paths, sz or [None] * len(paths), known_types)
            assert report.problems == want and report.objects == objects
            fields = {"x1", "y2", "h", "z", "truncated", "occluded", None} if sz else {"x2", "z", "occluded", None}
            assert len(want) > 30 and {p.field for p in want} >= fields
