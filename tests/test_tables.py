"""Generic numeric-table reading and timestamp checks (``dvi_common.data.tables``), on small files in tmp_path."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from dvi_common.data.tables import check_increasing, find_gaps, ns_to_s, read_table
from dvi_common.errors import DataError


def _write(tmp_path: Path, text: str, name: str = "t.csv") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


# ------------------------------------------------------------------ read_table
def test_csv_skips_comments_blanks_and_keeps_line_numbers(tmp_path):
    p = _write(tmp_path, "#timestamp [ns],a,b\n"
                         "\n"
                         "100,1.5,2\n"
                         "% opencv style comment\n"
                         "   \n"
                         "200,-3,4e-1\n"
                         "# trailing comment\n")
    tab = read_table(p, n_numeric=3, sep=",")
    assert tab.path == p
    np.testing.assert_array_equal(tab.values, [[100, 1.5, 2], [200, -3, 0.4]])
    assert tab.values.dtype == np.float64
    assert tab.first == ["100", "200"]
    np.testing.assert_array_equal(tab.lines, [3, 6])


def test_whitespace_table_tabs_and_multiple_spaces(tmp_path):
    p = _write(tmp_path, "# t x y\n1.0   2.0\t3.0\n  4.0 5.0 6.0  \n", "t.txt")
    tab = read_table(p)
    np.testing.assert_array_equal(tab.values, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(tab.lines, [2, 3])


def test_first_column_kept_as_exact_text(tmp_path):
    # 19-digit EuRoC nanosecond stamps do not survive float64; the raw text must be kept
    p = _write(tmp_path, "1403715273262142976,1\n1403715273262142977,2\n")
    tab = read_table(p, n_numeric=2, sep=",")
    assert tab.first == ["1403715273262142976", "1403715273262142977"]
    assert [int(s) for s in tab.first] == [1403715273262142976, 1403715273262142977]


def test_text_columns(tmp_path):
    p = _write(tmp_path, "#timestamp [ns],filename\n10, a.png \n20,b.png\n")
    tab = read_table(p, n_numeric=1, text_cols=1, sep=",")
    np.testing.assert_array_equal(tab.values, [[10], [20]])
    assert tab.extra == [["a.png"], ["b.png"]]
    assert tab.first == ["10", "20"]


def test_text_column_whitespace_separated(tmp_path):
    p = _write(tmp_path, "# timestamp filename\n1.5 rgb/1.5.png\n2.5 rgb/2.5.png\n", "rgb.txt")
    tab = read_table(p, n_numeric=1, text_cols=1)
    assert tab.extra == [["rgb/1.5.png"], ["rgb/2.5.png"]]


def test_extra_columns_beyond_n_numeric_are_ignored(tmp_path):
    p = _write(tmp_path, "1,2,3,4\n5,6,7,8\n")
    tab = read_table(p, n_numeric=2, sep=",")
    np.testing.assert_array_equal(tab.values, [[1, 2], [5, 6]])


def test_missing_file(tmp_path):
    with pytest.raises(DataError, match="file not found") as ei:
        read_table(tmp_path / "nope.csv")
    assert ei.value.path == tmp_path / "nope.csv"
    assert ei.value.line is None


@pytest.mark.parametrize("text", ["", "# only a header\n\n", "% x\n   \n"])
def test_no_data_rows(tmp_path, text):
    p = _write(tmp_path, text)
    with pytest.raises(DataError, match="no data rows") as ei:
        read_table(p, sep=",")
    assert str(p) in str(ei.value)


@pytest.mark.parametrize(
    "bad_row, match",
    [
        ("300,1", "expected 3 columns, found 2"),
        ("300,abc,2", "non-numeric"),
        ("300,,2", "non-numeric"),  # empty CSV field
        ("300,nan,2", "NaN or infinite"),
        ("300,1,inf", "NaN or infinite"),
        ("300,-Infinity,1", "NaN or infinite"),
    ],
)
def test_bad_row_names_file_and_line(tmp_path, bad_row, match):
    p = _write(tmp_path, f"#h\n100,1,2\n200,1,2\n{bad_row}\n400,1,2\n")
    with pytest.raises(DataError, match=match) as ei:
        read_table(p, n_numeric=3, sep=",")
    assert ei.value.path == p
    assert ei.value.line == 4
    assert f"{p}:4: " in str(ei.value)


def test_non_numeric_timestamp_column(tmp_path):
    p = _write(tmp_path, "100,1\n1x0,2\n")
    with pytest.raises(DataError, match="non-numeric") as ei:
        read_table(p, n_numeric=2, sep=",")
    assert ei.value.line == 2


def test_missing_text_column(tmp_path):
    p = _write(tmp_path, "10,a.png\n20\n")
    with pytest.raises(DataError, match="expected 2 columns, found 1") as ei:
        read_table(p, n_numeric=1, text_cols=1, sep=",")
    assert ei.value.line == 2


def test_ragged_rows_without_n_numeric_name_the_line(tmp_path):
    # n_numeric=None takes every column; a row of a different width is an error at that row
    p = _write(tmp_path, "#h\n1,2,3\n4,5,6\n7,8\n9,10,11\n")
    with pytest.raises(DataError, match="columns") as ei:
        read_table(p, sep=",")
    assert ei.value.path == p
    assert ei.value.line == 4
    p2 = _write(tmp_path, "1,2,3\n4,5,6,7\n", "t2.csv")
    with pytest.raises(DataError, match="columns") as ei:
        read_table(p2, sep=",")
    assert ei.value.line == 2


# ------------------------------------------------------------------ check_increasing
def test_check_increasing_all_good():
    t = np.array([0.0, 0.1, 0.2, 1.0])
    keep = check_increasing(t, Path("x.csv"), np.arange(4) + 1)
    assert keep.dtype == bool
    assert keep.all()


def test_check_increasing_drops_duplicates_with_warning(caplog):
    t = np.array([1.0, 2.0, 2.0, 2.0, 3.0, 3.0, 4.0])
    with caplog.at_level(logging.WARNING, logger="dvi_common.data.tables"):
        keep = check_increasing(t, Path("imu.csv"), np.arange(7) + 2)
    np.testing.assert_array_equal(keep, [True, True, False, False, True, False, True])
    msgs = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(msgs) == 1
    assert "imu.csv" in msgs[0] and "3 row(s)" in msgs[0] and "duplicate" in msgs[0]


def test_check_increasing_no_warning_without_duplicates(caplog):
    with caplog.at_level(logging.WARNING, logger="dvi_common.data.tables"):
        check_increasing(np.array([1.0, 2.0]), Path("x"), np.array([1, 2]))
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]


def test_check_increasing_decrease_is_error_at_that_line():
    t = np.array([1.0, 2.0, 3.0, 2.5, 4.0])
    lines = np.array([2, 3, 5, 8, 9])  # source lines (comments in between)
    with pytest.raises(DataError, match="earlier than the previous") as ei:
        check_increasing(t, Path("/d/imu0/data.csv"), lines)
    assert ei.value.line == 8
    assert str(ei.value).startswith("/d/imu0/data.csv:8: ")


def test_check_increasing_decrease_after_duplicate():
    # a decrease is measured against the last kept stamp
    with pytest.raises(DataError) as ei:
        check_increasing(np.array([1.0, 2.0, 2.0, 1.5]), Path("x"), np.array([1, 2, 3, 4]))
    assert ei.value.line == 4


def test_check_increasing_custom_name():
    with pytest.raises(DataError, match="frame time"):
        check_increasing(np.array([2.0, 1.0]), Path("x"), np.array([1, 2]), what="frame time")


def test_check_increasing_empty():
    assert check_increasing(np.zeros(0), Path("x"), np.zeros(0, int)).shape == (0,)


# ------------------------------------------------------------------ ns_to_s
def test_ns_to_s_integer_nanoseconds():
    stamps = ["1403715273262142976", "1403715273312143104", "0", "5000000"]
    t = ns_to_s(stamps, Path("x"), np.arange(4))
    assert t.dtype == np.float64
    # within one float64 ulp of the exact value (ulp at 1.4e9 s is ~2.4e-7 s)
    for s, ti in zip(stamps, t):
        exact = int(s) / 10**9  # Python int / int is correctly rounded
        assert abs(ti - exact) <= np.spacing(exact) + 1e-300
    assert t[2] == 0.0 and t[3] == 0.005
    # 50 ms spacing of EuRoC cam0 survives the conversion (real stamps alternate ...976 / ...104)
    assert abs((t[1] - t[0]) - 0.050000128) < 5e-7


def test_ns_to_s_distinct_stamps_stay_ordered():
    ns = 1403715273262142976 + np.arange(0, 5_000_000 * 50, 5_000_000)
    t = ns_to_s([str(int(v)) for v in ns], Path("x"), np.arange(len(ns)))
    assert np.all(np.diff(t) > 0)
    np.testing.assert_allclose(np.diff(t), 0.005, atol=5e-7)


def test_ns_to_s_accepts_float_text():
    t = ns_to_s(["1.5e9", "2500000000.0"], Path("x"), np.array([1, 2]))
    np.testing.assert_allclose(t, [1.5, 2.5])


def test_ns_to_s_bad_stamp_names_line():
    with pytest.raises(DataError, match="bad nanosecond timestamp 'abc'") as ei:
        ns_to_s(["100", "abc"], Path("cam0/data.csv"), np.array([2, 7]))
    assert ei.value.line == 7
    assert "cam0/data.csv:7" in str(ei.value)


# ------------------------------------------------------------------ find_gaps
def test_find_gaps_none_at_nominal_rate():
    t = np.arange(1000) * 0.005 + 1403715273.0
    assert find_gaps(t, 200.0) == []


def test_find_gaps_reports_interval():
    t = np.r_[np.arange(100) * 0.005, 0.595 + np.arange(50) * 0.005]  # 100 ms hole after t=0.495
    gaps = find_gaps(t, 200.0)
    assert len(gaps) == 1
    g0, g1 = gaps[0]
    assert isinstance(g0, float) and isinstance(g1, float)
    assert g0 == pytest.approx(0.495) and g1 == pytest.approx(0.595)
    assert g1 - g0 == pytest.approx(0.1)


def test_find_gaps_threshold_is_factor_periods():
    dt = 1 / 200.0
    t_small = np.array([0.0, dt, dt + 2.4 * dt])  # 2.4 periods: jitter, not a gap
    t_big = np.array([0.0, dt, dt + 2.6 * dt])
    assert find_gaps(t_small, 200.0) == []
    assert len(find_gaps(t_big, 200.0)) == 1
    assert find_gaps(t_big, 200.0, factor=3.0) == []


def test_find_gaps_several_and_degenerate_inputs():
    t = np.array([0.0, 0.01, 0.5, 0.51, 2.0])
    assert [(a, b) for a, b in find_gaps(t, 100.0)] == [(0.01, 0.5), (0.51, 2.0)]
    assert find_gaps(np.zeros(0), 200.0) == []
    assert find_gaps(np.array([1.0]), 200.0) == []
    assert find_gaps(t, 0.0) == []
