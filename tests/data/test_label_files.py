"""monocd.data.label_files: the bulk, vectorised label reader gives exactly the per-line parser's values and
errors (file, line, field, what was expected) on the fixtures, on a synthetic set and on edge cases."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from monocd.data.kitti import KITTI_TYPES, objects_to_arrays, parse_label_line, read_label
from monocd.data.label_files import read_label_files
from monocd.errors import FileFormatError
from tests.conftest import FIXTURE_IDS, KITTI_FIXTURE

GOOD = "Car 0.00 0 1.85 387.63 181.54 423.81 203.12 1.67 1.87 3.69 -16.53 2.39 58.49 1.57"
DONTCARE = "DontCare -1 -1 -10 503.89 169.71 590.61 190.13 -1 -1 -1 -1000 -1000 -1000 -10"
FIELDS = ("truncated", "occluded", "alpha", "box2d", "dims", "location", "ry", "score")


def reference(path, *, require_score=False, known_types=KITTI_TYPES):
    """The per-line parser on one file: (objects as arrays, their lines, one error per bad line)."""
    objects, lines, errors = [], [], []
    for n, raw in enumerate(path.read_text().splitlines(), start=1):
        if not raw.strip():
            continue
        try:
            objects.append(parse_label_line(raw, path, n, require_score=require_score, known_types=known_types))
            lines.append(n)
        except FileFormatError as err:
            errors.append(err)
    return objects_to_arrays(objects), lines, errors


def assert_same_arrays(got, want):
    assert got.types == want.types
    for name in FIELDS:
        a, b = getattr(got, name), getattr(want, name)
        assert a.dtype == b.dtype and a.shape == b.shape, name
        assert a.tobytes() == b.tobytes(), (name, a, b)  # bit for bit: -0.0 and rounding included


def assert_same_as_reference(paths, **kw):
    files = read_label_files(paths, **kw)
    for i, path in enumerate(paths):
        arrays, lines, errors = reference(path, **kw)
        assert_same_arrays(files.frames[i], arrays)
        assert files.lines[i].tolist() == lines
        assert [str(e) for e in files.errors[i]] == [str(e) for e in errors]
        assert [(e.path, e.line, e.message) for e in files.errors[i]] == [(e.path, e.line, e.message) for e in errors]
    try:
        read_label(paths[0], **kw) if len(paths) == 1 else [read_label(p, **kw) for p in paths]
        expected = None
    except FileFormatError as err:
        expected = str(err)
    got = files.first_error()
    assert (None if got is None else str(got)) == expected
    return files


@pytest.mark.parametrize("require_score", [False, True])
def test_fixture_labels_parse_exactly_as_the_per_line_parser(require_score, tmp_path):
    paths = [KITTI_FIXTURE / "training" / "label_2" / f"{i}.txt" for i in FIXTURE_IDS]
    files = assert_same_as_reference(paths)
    assert all(len(a) for a in files.frames) and not any(files.errors)
    assert files.frames[0].box2d[0].tolist() == [712.40, 143.00, 810.73, 307.92]
    if require_score:  # the fixtures as result files: a score appended to every line
        scored = []
        for p in paths:
            q = tmp_path / p.name
            q.write_text("".join(f"{ln} 0.{k:04d}\n" for k, ln in enumerate(p.read_text().splitlines())))
            scored.append(q)
        files = assert_same_as_reference(scored, require_score=True)
        assert files.frames[1].score.tolist() == [k / 10000 for k in range(len(files.frames[1]))]


def _random_number(rng: np.random.Generator) -> str:
    v = rng.normal(0, 10.0 ** rng.integers(-3, 4))
    style = rng.integers(9)
    return [f"{v:.2f}", f"{v:.6f}", f"{v:g}", f"{v:e}", repr(float(v)), f"{v:+.3f}", str(int(v)),
            f"{v:.2f}".replace("0.", "."), f"{v:.0f}."][style]


def test_a_synthetic_set_parses_exactly_as_the_per_line_parser(tmp_path):
    """200 files of random lines: every number style (fixed, %g, %e, repr, +sign, '.5', '5.'), 15 and 16
    fields mixed, blank and whitespace-only lines, tabs and repeated spaces, CRLF files, no final newline."""
    rng = np.random.default_rng(0)
    paths = []
    for f in range(200):
        lines = []
        for _ in range(rng.integers(0, 25)):
            if rng.uniform() < 0.1:
                lines.append(" " * rng.integers(0, 3))
                continue
            t = KITTI_TYPES[rng.integers(len(KITTI_TYPES))]
            vals = [_random_number(rng) for _ in range(14)]
            vals[1] = str(rng.integers(-1, 4)) + (".0" if rng.uniform() < 0.2 else "")
            if rng.uniform() < 0.5:
                vals.append(_random_number(rng))
            sep = [" ", "  ", "\t"][rng.integers(3)]
            lines.append(sep.join([t, *vals]) + (" " if rng.uniform() < 0.2 else ""))
        text = "\n".join(lines) + ("\n" if rng.uniform() < 0.8 else "")
        path = tmp_path / f"{f:06d}.txt"
        path.write_bytes((text.replace("\n", "\r\n") if f % 7 == 0 else text).encode())
        paths.append(path)
    files = assert_same_as_reference(paths)
    assert sum(len(a) for a in files.frames) > 2000 and not any(files.errors)
    assert any(np.any(a.score != 1) for a in files.frames)  # the 16th field is read where present


@pytest.mark.parametrize("text", [
    "",  # empty file
    "\n\n   \n\t\n",  # blank and whitespace-only lines
    DONTCARE + "\n",
    GOOD,  # no final newline
    GOOD + "   \n" + GOOD + "\t\n",  # trailing spaces and tabs
    GOOD + "\r\n" + GOOD + "\r\n",  # CRLF
    GOOD + "\r" + GOOD + "\r",  # old Mac line ends (text mode reads them as line ends too)
    "\n\n" + GOOD + " 0.5\n\n" + GOOD + "\n",  # 16 then 15 fields in one file, blank lines first
    GOOD.replace("58.49", "5.849e1").replace("1.57", "1.57E+00").replace("0.00", "0e0"),  # scientific
    GOOD.replace("58.49", "+58.49").replace("1.85", ".5").replace("2.39", "2."),  # '+x', '.5', '2.'
    GOOD.replace("58.49", "-0.00").replace("1.85", "-0"),  # negative zeros stay negative
    GOOD.replace("58.49", "1_000.5"),  # float() accepts digit underscores, so does the reader
    GOOD.replace("58.49", "58.490000000000000000001"),  # more digits than a double holds
    GOOD.replace("58.49", "0.1234567890123456789"),
    GOOD.replace("58.49", "123456789012345.6"),  # 16 digits and a point: beyond the exact fast path
    GOOD.replace("58.49", "12345678901234.5"),  # 15 digits with the point: on it
    GOOD.replace(" 0 ", " 2.0 "),  # an integral occlusion written as a float
    GOOD.replace("Car", "Car\x0cVan"),  # a form feed: a line break for splitlines, not in the type
    GOOD + "\x1c" + GOOD,  # a file separator: a line break too
    GOOD.replace(" 1.85 ", "\x0b1.85\x1f"),  # vertical tab, unit separator: whitespace for str.split
    GOOD.replace("1.85", "1\u00a02"),  # a no-break space (not ASCII)
    GOOD.replace("58.49", "\u0665\u0668.49"),  # Arabic-Indic digits: float() reads them
    "\n".join([GOOD, DONTCARE] * 500),  # 85 kB: more than one read of the file
])
def test_edge_cases_parse_exactly_as_the_per_line_parser(tmp_path, text):
    path = tmp_path / "000042.txt"
    path.write_bytes(text.encode())
    assert_same_as_reference([path], known_types=None)
    assert_same_as_reference([path])


BAD_LINES = [
    ("Car 0.00 0 1.85 387.63 181.54", "expected 15 fields"),
    (GOOD + " 0.5 7", "expected 15 fields"),
    ("Car", "expected 15 fields"),
    (GOOD.replace("58.49", "abc"), "field 'z' must be a number, got 'abc'"),
    (GOOD.replace("58.49", "1e"), "field 'z' must be a number, got '1e'"),
    (GOOD.replace("58.49", "5.8.49"), "field 'z' must be a number"),
    (GOOD.replace("58.49", "--5"), "field 'z' must be a number"),
    (GOOD.replace("58.49", "5-"), "field 'z' must be a number"),
    (GOOD.replace("58.49", "."), "field 'z' must be a number"),
    (GOOD.replace("58.49", "-"), "field 'z' must be a number"),
    (GOOD.replace("1.85", "nan"), "field 'alpha' must be finite"),
    (GOOD.replace("1.85", "-inf"), "field 'alpha' must be finite"),
    (GOOD.replace("1.85", "Infinity"), "field 'alpha' must be finite"),
    (GOOD.replace("1.85", "1e999"), "field 'alpha' must be finite"),  # overflows to inf
    (GOOD.replace(" 0 1.85", " 0.5 1.85"), "'occluded' must be an integer"),
    (GOOD.replace(" 0 1.85", " 1e-300 1.85"), "'occluded' must be an integer"),
    (GOOD.replace("Car", "Bus"), "unknown object type 'Bus'"),
    (GOOD.replace("Car", "car"), "unknown object type 'car'"),
    (GOOD + " x", "field 'score' must be a number"),
    (GOOD + " nan", "field 'score' must be finite"),
]


@pytest.mark.parametrize("line, match", BAD_LINES)
def test_every_error_of_the_per_line_parser_is_kept(tmp_path, line, match):
    """Each malformed line gives the per-line parser's error (file, 1-based line, field, expected)."""
    path = tmp_path / "000007.txt"
    path.write_text(GOOD + "\n\n" + line + "\n" + GOOD + "\n")
    files = assert_same_as_reference([path])
    err = files.first_error()
    assert err is not None and err.line == 3 and err.path == str(path) and match in err.message
    assert len(files.frames[0]) == 2 and files.lines[0].tolist() == [1, 4]  # the good lines are kept


def test_result_files_need_the_score_field(tmp_path):
    path = tmp_path / "r.txt"
    path.write_text(GOOD + " 0.9\n" + GOOD + "\n")
    files = assert_same_as_reference([path], require_score=True)
    assert "expected a 16th field 'score'" in files.first_error().message and files.first_error().line == 2


def test_every_bad_line_of_every_file_is_collected_in_order(tmp_path):
    """The check reports all problems: one error per bad line, files in the order given, missing ones too."""
    a, b, c = tmp_path / "a.txt", tmp_path / "b.txt", tmp_path / "missing.txt"
    a.write_text(GOOD + "\n" + BAD_LINES[0][0] + "\n" + GOOD + "\n" + BAD_LINES[3][0] + "\n")
    b.write_text(GOOD.replace("Car", "Bus") + "\n" + BAD_LINES[10][0] + "\n")
    files = read_label_files([a, c, b])
    assert [[(e.line, e.message[:18]) for e in errs] for errs in files.errors] == [
        [(2, "expected 15 fields"), (4, "field 'z' must be ")],
        [(None, "label file not fou")],
        [(1, "unknown object typ"), (2, "field 'alpha' must")],
    ]
    assert files.found == [True, False, True] and files.lines[0].tolist() == [1, 3]
    assert str(files.first_error()) == f"{a}:2: " + files.errors[0][0].message
    assert files.first_error(missing_ok=True).path == str(a)
    only_missing = read_label_files([tmp_path / "ok.txt", c])
    assert str(only_missing.first_error()) == f"{tmp_path / 'ok.txt'}: label file not found"


def test_narrowing_the_types_gives_the_error_read_label_gives(tmp_path):
    """The evaluator parses ground truth with any type allowed (for the check), then scores KITTI types:
    the first offending line, an unknown type or a malformed line, is the one read_label names."""
    ok, a, b = tmp_path / "0.txt", tmp_path / "1.txt", tmp_path / "2.txt"
    ok.write_text(GOOD + "\n")
    a.write_text(GOOD + "\n" + GOOD.replace("Car", "Bus") + "\n" + BAD_LINES[3][0] + "\n")
    b.write_text(BAD_LINES[3][0] + "\n" + GOOD.replace("Car", "Bus") + "\n")
    files = read_label_files([ok, a, b], known_types=None)
    assert files.first_error() == files.errors[1][0] and files.errors[1][0].line == 3
    for path, line in ((a, 2), (b, 1)):
        one = read_label_files([ok, path], known_types=None)
        err = one.first_error(narrow_types=KITTI_TYPES)
        with pytest.raises(FileFormatError) as want:
            read_label(path)
        assert (str(err), err.line) == (str(want.value), line)
    assert read_label_files([ok], known_types=None).first_error(narrow_types=KITTI_TYPES) is None


def test_a_file_that_is_not_text_is_named(tmp_path):
    path = tmp_path / "bin.txt"
    path.write_bytes(b"Car \xff\xfe 0\n")
    err = read_label_files([path]).first_error()
    assert err.path == str(path) and err.line is None and "not a text file" in err.message


def test_the_table_holds_every_object_with_file_and_line(tmp_path):
    a, b = tmp_path / "a.txt", tmp_path / "b.txt"
    a.write_text(GOOD + "\n\n" + DONTCARE + "\n")
    b.write_text("\n" + GOOD.replace("Car", "Cyclist") + "\n")
    for files in (read_label_files([a, b]), read_label_files([a, tmp_path / "no.txt", b])):
        table, file_of, line_of = files.table()
        assert table.types == ["Car", "DontCare", "Cyclist"] and table.box2d.shape == (3, 4)
        assert file_of.tolist() == [0, 0, len(files.paths) - 1] and line_of.tolist() == [1, 3, 2]
    a.write_text(GOOD.replace("58.49", "x") + "\n" + GOOD + "\n")  # the exact parser's files are in it too
    table, file_of, line_of = read_label_files([a, b]).table()
    assert table.types == ["Car", "Cyclist"] and file_of.tolist() == [0, 1] and line_of.tolist() == [2, 2]
    assert read_label_files([]).first_error() is None


TOKEN = st.text(alphabet="0123456789.+-eE_", min_size=1, max_size=20)


@settings(max_examples=300, deadline=None)
@given(tokens=st.lists(TOKEN, min_size=3, max_size=3))
def test_number_tokens_read_as_float_reads_them(tmp_path_factory, tokens):
    """Any token of digits, points, signs, exponents and underscores: the value float() gives, or its error."""
    path = tmp_path_factory.mktemp("tok") / "t.txt"
    line = GOOD.split()
    line[3], line[12], line[14] = tokens
    path.write_text(" ".join(line) + "\n" + GOOD + "\n")
    assert_same_as_reference([path])


@settings(max_examples=200, deadline=None)
@given(values=st.lists(st.floats(allow_nan=False, allow_infinity=False, width=64), min_size=13, max_size=13),
       digits=st.integers(0, 17))
def test_fixed_point_numbers_are_bit_exact(tmp_path_factory, values, digits):
    path = tmp_path_factory.mktemp("fix") / "f.txt"
    nums = [f"{v:.{digits}f}" if abs(v) < 1e12 else repr(v) for v in values]
    path.write_text(" ".join(["Van", nums[0], "1", *nums[1:]]) + "\n")
    assert_same_as_reference([path])
