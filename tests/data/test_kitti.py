import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from monocd.data.kitti import (
    KittiObject,
    objects_to_arrays,
    parse_label_line,
    read_calib,
    read_label,
    read_p2,
    read_plane,
    read_split,
    write_calib,
    write_label,
    write_plane,
    write_split,
)
from monocd.errors import FileFormatError
from tests.conftest import FIXTURE_IDS, KITTI_FIXTURE

TRAIN = KITTI_FIXTURE / "training"


@pytest.mark.parametrize("frame", FIXTURE_IDS)
def test_read_real_fixtures(frame):
    objs = read_label(TRAIN / "label_2" / f"{frame}.txt")
    assert objs and all(o.score is None for o in objs)
    p2 = read_p2(TRAIN / "calib" / f"{frame}.txt")
    assert p2.shape == (3, 4) and p2[0, 0] > 700
    calib = read_calib(TRAIN / "calib" / f"{frame}.txt")
    assert calib["R0_rect"].shape == (3, 3) and calib["Tr_velo_to_cam"].shape == (3, 4)
    plane = read_plane(TRAIN / "planes" / f"{frame}.txt")
    assert plane[1] < 0 and np.linalg.norm(plane[:3]) == pytest.approx(1.0)


def test_first_fixture_object():
    o = read_label(TRAIN / "label_2" / "000000.txt")[0]
    assert o.type == "Pedestrian" and o.occluded == 0
    assert o.box2d == (712.40, 143.00, 810.73, 307.92)
    assert o.dims == (1.89, 0.48, 1.20) and o.location == (1.84, 1.47, 8.41) and o.ry == 0.01


@pytest.mark.parametrize("frame", FIXTURE_IDS)
def test_label_round_trip(tmp_path, frame):
    objs = read_label(TRAIN / "label_2" / f"{frame}.txt")
    write_label(tmp_path / "a.txt", objs)
    assert read_label(tmp_path / "a.txt") == objs
    scored = [KittiObject(**{**o.__dict__, "score": 0.5 + i / 100}) for i, o in enumerate(objs)]
    write_label(tmp_path / "b.txt", scored)
    back = read_label(tmp_path / "b.txt", require_score=True)
    assert [o.score for o in back] == pytest.approx([o.score for o in scored])


finite = st.floats(-100, 100, allow_nan=False)


@settings(max_examples=100, deadline=None)
@given(vals=st.lists(finite, min_size=13, max_size=13), occ=st.integers(0, 3),
       score=st.one_of(st.none(), st.floats(0, 1)))
def test_label_line_round_trip_property(vals, occ, score):
    o = KittiObject("Car", round(abs(vals[0]) / 100, 2), occ, *([round(v, 2) for v in vals[1:2]]),
                    box2d=tuple(round(v, 2) for v in vals[2:6]), dims=tuple(round(v, 2) for v in vals[6:9]),
                    location=tuple(round(v, 2) for v in vals[9:12]), ry=round(vals[12], 2),
                    score=None if score is None else round(score, 4))
    back = parse_label_line(o.to_line())
    assert back.to_line() == o.to_line()
    np.testing.assert_allclose(back.location, o.location, atol=0.006)


def test_objects_to_arrays_shapes():
    arr = objects_to_arrays(read_label(TRAIN / "label_2" / "000001.txt"))
    assert len(arr) == 7 and arr.box2d.shape == (7, 4) and arr.location.shape == (7, 3)
    assert (arr.score == 1).all()
    empty = objects_to_arrays([])
    assert len(empty) == 0 and empty.dims.shape == (0, 3)


GOOD = "Car 0.00 0 1.85 387.63 181.54 423.81 203.12 1.67 1.87 3.69 -16.53 2.39 58.49 1.57"


@pytest.mark.parametrize("line, match", [
    ("Car 0.00 0 1.85 387.63 181.54", "expected 15 fields"),
    (GOOD + " 0.5 7", "expected 15 fields"),
    (GOOD.replace("58.49", "abc"), "field 'z' must be a number"),
    (GOOD.replace("1.85", "nan"), "field 'alpha' must be finite"),
    (GOOD.replace(" 0 1.85", " 0.5 1.85"), "'occluded' must be an integer"),
    (GOOD.replace("Car", "Bus"), "unknown object type 'Bus'"),
])
def test_malformed_label_lines_name_file_and_line(tmp_path, line, match):
    path = tmp_path / "000007.txt"
    path.write_text(GOOD + "\n\n" + line + "\n")
    with pytest.raises(FileFormatError, match=match) as info:
        read_label(path)
    assert info.value.line == 3 and str(path) in str(info.value)
    assert f"{path}:3:" in str(info.value)


def test_unknown_types_can_be_accepted_explicitly(tmp_path):
    path = tmp_path / "x.txt"
    path.write_text(GOOD.replace("Car", "Bus") + "\n")
    assert read_label(path, known_types=None)[0].type == "Bus"


def test_result_files_need_a_score(tmp_path):
    path = tmp_path / "r.txt"
    path.write_text(GOOD + "\n")
    with pytest.raises(FileFormatError, match="score"):
        read_label(path, require_score=True)
    path.write_text(GOOD + " x\n")
    with pytest.raises(FileFormatError, match="'score' must be a number"):
        read_label(path, require_score=True)


def test_missing_files_are_named(tmp_path):
    for reader in (read_label, read_calib, read_plane, read_split):
        with pytest.raises(FileFormatError, match="not found") as info:
            reader(tmp_path / "nope.txt")
        assert "nope.txt" in str(info.value)


@pytest.mark.parametrize("text, match, line", [
    ("R0_rect: 1 0 0 0 1 0 0 0 1\n", "no 'P2:' line", None),
    ("P2: 1 0 0 0 0 1 0 0 0 0 1\n", "P2 must have 12 numbers", 1),
    ("P1: 1 0 0 0 0 1 0 0 0 0 1 0\nP2: 1 0 0 0 0 1 0 0 0 0 x 0\n", "must be a number", 2),
    ("P2 1 0 0 0 0 1 0 0 0 0 1 0\n", "expected 'KEY: numbers'", 1),
    ("P2: 0 0 0 0 0 1 0 0 0 0 1 0\n", "degenerate", None),
])
def test_malformed_calib(tmp_path, text, match, line):
    path = tmp_path / "c.txt"
    path.write_text(text)
    with pytest.raises(FileFormatError, match=match) as info:
        read_calib(path)
    assert info.value.line == line and "c.txt" in str(info.value)


@pytest.mark.parametrize("text, match", [
    ("# Matrix\nWIDTH 4\nHEIGHT 1\n", "expected 4 lines"),
    ("# Matrix\nWIDTH 4\nHEIGHT 1\n0 -1 0\n", "expected 4 numbers"),
    ("# Matrix\nWIDTH 4\nHEIGHT 1\n0 -1 zz 1.6\n", "field 'c' must be a number"),
    ("# Matrix\nWIDTH 4\nHEIGHT 1\n0 0 0 1.6\n", "normal"),
])
def test_malformed_plane(tmp_path, text, match):
    path = tmp_path / "p.txt"
    path.write_text(text)
    with pytest.raises(FileFormatError, match=match):
        read_plane(path)


def test_plane_is_normalised_and_points_up(tmp_path):
    path = tmp_path / "p.txt"
    write_plane(path, [0.0, 2.0, 0.0, -3.3])
    np.testing.assert_allclose(read_plane(path), [0, -1, 0, 1.65])


def test_calib_and_split_writers(tmp_path):
    p2 = read_p2(TRAIN / "calib" / "000000.txt")
    write_calib(tmp_path / "c.txt", p2)
    np.testing.assert_allclose(read_p2(tmp_path / "c.txt"), p2, rtol=1e-12)
    write_split(tmp_path / "s.txt", ["000001", "000003"])
    assert read_split(tmp_path / "s.txt") == ["000001", "000003"]
    (tmp_path / "bad.txt").write_text("000001\n000002 x\n")
    with pytest.raises(FileFormatError, match="one frame id per line") as info:
        read_split(tmp_path / "bad.txt")
    assert info.value.line == 2
