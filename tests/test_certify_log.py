"""Tests of cbfverify.certify_log and ``cbfverify certify-log``: certified intervals, exact JSON, bad input."""

from __future__ import annotations

import datetime
import decimal
import functools
import json
import math
import sys
import warnings
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

from cbfverify import FilterParams
from cbfverify.certify_log import COLUMNS, TrajectoryLog, _interval_lengths, certify_log, read_log
from cbfverify.cli import main
from cbfverify.errors import InvalidArgument
from cbfverify.intersample import enclose_min_h
from cbfverify.nominal import nominal_pd
from cbfverify.sampled_data import sampled_data_filter

PRM = FilterParams()
# The Remark IV.2 counterexample (docs/sampled_data.md): both samples safe, h < 0 in between.
GAP = ((-0.20026056449010027, 0.9797426735180712), (1.334608197535528, 0.27279549848645807),
       (0.36954646925823836, -1.818427316212288), 0.01)


def _closed_loop_log(dt: float, steps: int, method: str = "one-step") -> np.ndarray:
    # A trajectory of the sampled-data filter under the exact hold: every interval is safe by Theorem O.
    f = functools.partial(sampled_data_filter, dt=dt, method=method)
    p, v, goal = np.array([-3.0, 0.05]), np.array([0.5, 0.0]), np.array([4.0, 0.0])
    rows = []
    for k in range(steps):
        u = f(p, v, nominal_pd(p, v, goal), PRM)
        rows.append([k * dt, *p, *v, *u])
        p, v = p + v * dt + 0.5 * u * dt * dt, v + u * dt
    rows.append([steps * dt, *p, *v, 0.0, 0.0])
    return np.array(rows)


def _write_csv(path: Path, table: np.ndarray, header: tuple[str, ...] = COLUMNS) -> Path:
    lines = [",".join(header)] + [",".join(repr(float(x)) for x in row) for row in table]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_safe_log_exits_0_with_the_exact_json(tmp_path: Path) -> None:
    f = _write_csv(tmp_path / "log.csv", _closed_loop_log(0.05, 120))
    out = tmp_path / "cert.json"
    assert main(["certify-log", str(f), "--json", str(out), "--plot", str(tmp_path / "h.png")]) == 0
    doc = json.loads(out.read_text())
    assert set(doc) == {"intervals", "unsafe"} and doc["unsafe"] == []
    assert len(doc["intervals"]) == 120
    assert set(doc["intervals"][0]) == {"index", "t0", "t1", "min_h_lo", "min_h_hi", "in_s2"}
    assert all(r["min_h_lo"] >= 0 and r["in_s2"] for r in doc["intervals"])
    assert (tmp_path / "h.png").stat().st_size > 0


def test_the_remark_gap_is_reported_unsafe(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (p, v, u, dt) = GAP
    table = np.array([[0.0, *p, *v, *u], [dt, p[0] + v[0] * dt + u[0] * dt * dt / 2,
                                          p[1] + v[1] * dt + u[1] * dt * dt / 2, v[0] + u[0] * dt,
                                          v[1] + u[1] * dt, 0.0, 0.0]])
    f = _write_csv(tmp_path / "gap.csv", table)
    out = tmp_path / "cert.json"
    assert main(["certify-log", str(f), "--json", str(out)]) == 1
    doc = json.loads(out.read_text())
    assert doc["unsafe"] == [0]
    lo, hi = enclose_min_h(np.array(p), np.array(v), np.array(u), dt, PRM)
    assert doc["intervals"][0]["min_h_lo"] == float(lo) and doc["intervals"][0]["min_h_hi"] == float(hi) < 0
    assert "dips below 0 (certain)" in capsys.readouterr().out


def test_irregular_sampling_is_certified_per_interval() -> None:
    table = _closed_loop_log(0.05, 10)
    table[:, 0] = np.cumsum([0.0, 0.05, 0.07, 0.05, 0.03, 0.05, 0.05, 0.02, 0.05, 0.05, 0.04])
    cert = certify_log(TrajectoryLog(table), PRM)
    for i, dt in enumerate(np.diff(table[:, 0])):
        lo, hi = enclose_min_h(table[i, 1:3], table[i, 3:5], table[i, 5:7], float(dt), PRM)
        assert (cert.lo[i], cert.hi[i]) == (float(lo), float(hi))
    assert cert.recheck(TrajectoryLog(table), PRM)


@pytest.mark.parametrize(("header", "cell", "message"), [
    (("t", "px", "py", "vx", "vy", "ux"), None, "missing column(s) ['uy']"),
    (COLUMNS, (3, "vx", "nan"), "row 3 (line 4), column 'vx'"),
    (COLUMNS, (2, "ux", "abc"), "row 2 (line 3), column 'ux': 'abc' is not a number"),
    (COLUMNS, (4, "t", "0.1"), "row 4, column 't'"),
    (COLUMNS, (2, "py", "inf"), "row 2 (line 3), column 'py'"),
])
def test_malformed_logs_name_the_row_and_column(tmp_path: Path, header: tuple[str, ...],
                                                cell: tuple[int, str, str] | None, message: str,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    table = _closed_loop_log(0.05, 6)
    lines = [",".join(header)] + [",".join(repr(float(x)) for x in row[: len(header)]) for row in table]
    if cell is not None:
        row, col, text = cell
        vals = lines[row].split(",")
        vals[COLUMNS.index(col)] = text
        lines[row] = ",".join(vals)
    f = tmp_path / "bad.csv"
    f.write_text("\n".join(lines) + "\n")
    with pytest.raises(InvalidArgument, match=None) as err:
        read_log(f)
    assert message in str(err.value)
    assert main(["certify-log", str(f)]) == 2
    assert message in capsys.readouterr().err


def test_io_errors_and_tiny_logs_exit_2(tmp_path: Path) -> None:
    assert main(["certify-log", str(tmp_path / "nope.csv")]) == 2
    one = _write_csv(tmp_path / "one.csv", _closed_loop_log(0.05, 1)[:1])
    assert main(["certify-log", str(one)]) == 2
    ok = _write_csv(tmp_path / "ok.csv", _closed_loop_log(0.05, 3))
    assert main(["certify-log", str(ok), "--json", str(tmp_path / "no" / "such" / "dir.json")]) == 2
    (tmp_path / "empty.csv").write_text("")
    assert main(["certify-log", str(tmp_path / "empty.csv")]) == 2


def test_columns_in_any_order_and_extra_columns(tmp_path: Path) -> None:
    table = _closed_loop_log(0.05, 5)
    order = ("uy", "t", "extra", "px", "vy", "py", "vx", "ux")
    cols = {c: table[:, COLUMNS.index(c)] for c in COLUMNS} | {"extra": np.zeros(len(table))}
    f = _write_csv(tmp_path / "shuffled.csv", np.stack([cols[c] for c in order], 1), order)
    assert np.array_equal(read_log(f).table, table)


def test_parquet(tmp_path: Path) -> None:
    pa = pytest.importorskip("pyarrow")
    pq = pytest.importorskip("pyarrow.parquet")
    table = _closed_loop_log(0.05, 8)
    f = tmp_path / "log.parquet"
    pq.write_table(pa.table({c: table[:, j] for j, c in enumerate(COLUMNS)}), f)
    assert np.array_equal(read_log(f).table, table)
    assert main(["certify-log", str(f)]) == 0
    bad = table.copy()
    bad[5, 3] = np.nan
    pq.write_table(pa.table({c: bad[:, j] for j, c in enumerate(COLUMNS)}), f)
    with pytest.raises(InvalidArgument, match="row 6, column 'vx'"):
        read_log(f)
    (tmp_path / "junk.parquet").write_bytes(b"not parquet")
    assert main(["certify-log", str(tmp_path / "junk.parquet")]) == 2


def test_json_to_stdout_and_output_paths_checked_before_work(tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    f = _write_csv(tmp_path / "log.csv", _closed_loop_log(0.05, 4))
    assert main(["certify-log", str(f), "--json", "-"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert set(doc) == {"intervals", "unsafe"} and len(doc["intervals"]) == 4
    # A plot into a missing folder is refused before the log is even read (a missing log would also be 2).
    assert main(["certify-log", str(tmp_path / "missing.csv"), "--plot", str(tmp_path / "no" / "h.png")]) == 2
    assert "--plot" in capsys.readouterr().err


def test_output_paths_that_would_lose_data_are_refused_before_any_work(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    f = _write_csv(tmp_path / "log.csv", _closed_loop_log(0.05, 20))
    before = f.read_text()
    # a figure format matplotlib cannot write: refused before the run, not an internal error after it
    assert main(["certify-log", str(f), "--json", str(tmp_path / "c.json"), "--plot", str(tmp_path / "h.txt")]) == 2
    assert not (tmp_path / "c.json").exists() and "--plot" in capsys.readouterr().err
    # the report over its own input log
    assert main(["certify-log", str(f), "--json", str(f)]) == 2
    assert "is the input FILE" in capsys.readouterr().err and f.read_text() == before
    with pytest.raises(SystemExit) as e:
        main(["certify-log", str(f), "--max-listed", "-1"])
    assert e.value.code == 2


def test_a_byte_order_mark_is_skipped(tmp_path: Path) -> None:
    table = _closed_loop_log(0.05, 4)
    f = _write_csv(tmp_path / "bom.csv", table)
    f.write_bytes(b"\xef\xbb\xbf" + f.read_bytes())  # as spreadsheet programs save "CSV UTF-8"
    assert np.array_equal(read_log(f).table, table)


@pytest.mark.parametrize(("edit", "message"), [
    (lambda lines: lines.__setitem__(2, lines[2] + ",7.0"), "row 2 (line 3) has 8 field(s), the header 7"),
    (lambda lines: lines.__setitem__(3, lines[3].rsplit(",", 1)[0]), "row 3 (line 4) has 6 field(s), the header 7"),
    (lambda lines: lines.__setitem__(0, lines[0] + ",px"), "column(s) ['px'] appear more than once"),
    (lambda lines: lines.__setitem__(2, "1_000" + lines[2][lines[2].index(","):]), "'1_000' is not a number"),
    (lambda lines: lines.__setitem__(2, " 0.1x" + lines[2][lines[2].index(","):]), "'0.1x' is not a number"),
])
def test_rows_that_do_not_fit_the_header_are_refused(tmp_path: Path, edit, message: str) -> None:  # type: ignore[no-untyped-def]
    f = _write_csv(tmp_path / "log.csv", _closed_loop_log(0.05, 5))
    lines = f.read_text().splitlines()
    if "px" in message:  # a duplicated column needs a value in every row too
        lines = [lines[0]] + [ln + ",0.0" for ln in lines[1:]]
    edit(lines)
    f.write_text("\n".join(lines) + "\n")
    with pytest.raises(InvalidArgument) as err:
        read_log(f)
    assert message in str(err.value)


def test_parquet_with_a_column_twice_is_refused(tmp_path: Path) -> None:
    pa = pytest.importorskip("pyarrow")
    pq = pytest.importorskip("pyarrow.parquet")
    table = _closed_loop_log(0.05, 4)
    arrays = [pa.array(table[:, j]) for j in range(len(COLUMNS))] + [pa.array(table[:, 0] + 1.0)]
    f = tmp_path / "twice.parquet"
    pq.write_table(pa.Table.from_arrays(arrays, names=[*COLUMNS, "t"]), f)
    with pytest.raises(InvalidArgument, match=r"column\(s\) \['t'\] appear more than once"):
        read_log(f)


def _write_parquet_with(path: Path, column: str, array) -> Path:  # type: ignore[no-untyped-def]
    # A safe, regular 1 s log with `column` replaced by `array` (a pyarrow array of 3 values).
    pa = pytest.importorskip("pyarrow")
    pq = pytest.importorskip("pyarrow.parquet")
    table = _closed_loop_log(1.0, 2)
    cols = {c: pa.array(table[:, j]) for j, c in enumerate(COLUMNS)} | {column: array}
    pq.write_table(pa.table(cols), path)
    return path


def test_parquet_timestamp_and_duration_t_is_refused_not_read_as_seconds(tmp_path: Path,
                                                                        capsys: pytest.CaptureFixture[str]) -> None:
    pa = pytest.importorskip("pyarrow")
    # 1 s apart; as raw counts of ms or ns these were 1000 s or 1e9 s intervals, certified as such.
    for unit in ("ms", "ns"):
        for array in (pa.array(np.array([0, 1, 2], "datetime64[s]").astype(f"datetime64[{unit}]")),
                      pa.array(np.array([0, 1, 2], "timedelta64[s]").astype(f"timedelta64[{unit}]"))):
            f = _write_parquet_with(tmp_path / "ts.parquet", "t", array)
            with pytest.raises(InvalidArgument) as err:
                read_log(f)
            msg = str(err.value)
            assert "column 't'" in msg and f"[{unit}]" in msg and str(array.type) in msg
            assert "convert it to seconds as float" in msg and "\n" not in msg
            assert main(["certify-log", str(f)]) == 2
            assert "convert it to seconds as float" in capsys.readouterr().err


@pytest.mark.parametrize("kind", ["bool", "string", "large_string", "binary", "decimal", "date", "time", "list",
                                  "struct", "dictionary"])
def test_parquet_columns_that_are_not_numbers_are_refused_with_their_type(tmp_path: Path, kind: str) -> None:
    pa = pytest.importorskip("pyarrow")
    arrays = {
        "bool": pa.array([True, False, True]),
        "string": pa.array(["-2.99", "-2.98", "1_000"]),  # numpy would have taken every one of them
        "large_string": pa.array(["-2.99", "-2.98", "-2.97"], pa.large_string()),
        "binary": pa.array([b"-2.99", b"-2.98", b"-2.97"]),
        "decimal": pa.array([decimal.Decimal("-2.99"), decimal.Decimal("-2.98"), decimal.Decimal("-2.97")]),
        "date": pa.array([datetime.date(2024, 1, d) for d in (1, 2, 3)]),
        "time": pa.array([datetime.time(0, 0, s) for s in (0, 1, 2)]),
        "list": pa.array([[-2.99], [-2.98], [-2.97]]),
        "struct": pa.array([{"x": -2.99}, {"x": -2.98}, {"x": -2.97}]),
        "dictionary": pa.array(["-2.99", "-2.98", "-2.97"]).dictionary_encode(),
    }
    f = _write_parquet_with(tmp_path / "typed.parquet", "px", arrays[kind])
    with pytest.raises(InvalidArgument) as err:
        read_log(f)
    msg = str(err.value)
    stored = pytest.importorskip("pyarrow.parquet").read_schema(f).field("px").type  # list<item> comes back <element>
    assert f"column 'px' has pyarrow type {stored}" in msg, msg
    assert "floating-point or integer" in msg and "seconds" not in msg


def test_parquet_float_of_any_width_and_exact_integers_are_read(tmp_path: Path) -> None:
    pa = pytest.importorskip("pyarrow")
    table = _closed_loop_log(1.0, 2)
    for t in (np.array([0, 1, 2], np.float16), np.array([0, 1, 2], np.float32), np.array([0, 1, 2], np.int8),
              np.array([0, 1, 2], np.uint64)):
        f = _write_parquet_with(tmp_path / "ok.parquet", "t", pa.array(t))
        assert np.array_equal(read_log(f).table, table)
    # 2**53 and -2**53 are exact in float64 (and their rows keep px finite and the log valid)
    f = _write_parquet_with(tmp_path / "edge.parquet", "px", pa.array(np.array([-(2**53), 0, 2**53], np.int64)))
    assert read_log(f).table[:, 1].tolist() == [-(2.0**53), 0.0, 2.0**53]


@pytest.mark.parametrize(("values", "dtype", "row"), [
    ([0, 1, 2**53 + 1], np.int64, 3),
    ([-(2**53) - 1, 1, 2], np.int64, 1),
    ([0, 2**63, 2], np.uint64, 2),
])
def test_parquet_integers_beyond_2_53_are_refused_not_rounded(tmp_path: Path, values: list[int], dtype: type,
                                                              row: int) -> None:
    pa = pytest.importorskip("pyarrow")
    f = _write_parquet_with(tmp_path / "big.parquet", "ux", pa.array(np.array(values, dtype)))
    with pytest.raises(InvalidArgument, match=rf"row {row}, column 'ux': the integer {values[row - 1]} is not exactly "
                                              r"representable as a float64"):
        read_log(f)
    # two columns out of range: the first in row order is reported, as for nulls and non-finite cells
    big = pa.array(np.array([0, 2**60, 2**60], np.int64))
    f = _write_parquet_with(tmp_path / "big2.parquet", "px", pa.array(np.array([0, 1, 2**60], np.int64)))
    pq = pytest.importorskip("pyarrow.parquet")
    pq.write_table(pq.read_table(f).set_column(COLUMNS.index("vy"), "vy", big), f)
    with pytest.raises(InvalidArgument, match=rf"row 2, column 'vy': the integer {2**60} is not exactly"):
        read_log(f)


def test_parquet_null_is_reported_as_missing_not_as_nan(tmp_path: Path) -> None:
    pa = pytest.importorskip("pyarrow")
    pq = pytest.importorskip("pyarrow.parquet")
    f = _write_parquet_with(tmp_path / "null.parquet", "vy", pa.array([0.0, None, 0.0], pa.float64()))
    with pytest.raises(InvalidArgument, match=r"null\.parquet: row 2, column 'vy': missing value \(null\)$"):
        read_log(f)
    f = _write_parquet_with(tmp_path / "nulli.parquet", "t", pa.array([0, 1, None], pa.int32()))
    with pytest.raises(InvalidArgument, match=r"row 3, column 't': missing value \(null\)$"):
        read_log(f)
    f = _write_parquet_with(tmp_path / "nulls.parquet", "uy", pa.nulls(3))  # pyarrow type null: no value at all
    with pytest.raises(InvalidArgument, match=r"row 1, column 'uy': missing value \(null\)$"):
        read_log(f)
    # over row groups, the first null in row order (as the CSV reader meets cells), not in column order
    table = _closed_loop_log(0.05, 9)
    cols = {c: pa.array(table[:, j]) for j, c in enumerate(COLUMNS)}
    cols["px"] = pa.array([*table[:8, 1], None, table[9, 1]], pa.float64())
    cols["vy"] = pa.array([*table[:7, 4], None, *table[8:, 4]], pa.float64())
    pq.write_table(pa.table(cols), f, row_group_size=3)
    with pytest.raises(InvalidArgument, match=r"row 8, column 'vy': missing value \(null\)$"):
        read_log(f)


def test_an_overflowing_interval_names_its_row_without_a_warning(tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    table = _closed_loop_log(0.05, 3)
    table[2, 0], table[3, 0] = -1e308, 1e308  # t also decreases into row 3: that comes first and is reported
    with pytest.raises(InvalidArgument, match=r"row 3, column 't': t=-1e\+308 is not greater"):
        TrajectoryLog(table)
    table[:2, 0] = [-1.5e308, -1.2e308]  # now strictly increasing, but t[3] - t[2] = 2e308 > float64's maximum
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy's "overflow encountered in subtract" would be noise before the message
        with pytest.raises(InvalidArgument) as err:
            TrajectoryLog(table, "x.csv")
    assert str(err.value) == ("x.csv: row 4, column 't': the interval from the previous row's t=-1e+308 to t=1e+308 "
                              "has a length beyond the float64 range")
    f = tmp_path / "overflow.csv"
    f.write_text("t,px,py,vx,vy,ux,uy\n-1e308,-3,0.5,1,0,0,0\n1e308,-2.99,0.5,1,0,0,0\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert main(["certify-log", str(f)]) == 2
    err_text = capsys.readouterr().err
    assert "row 2, column 't'" in err_text and "beyond the float64 range" in err_text and "dt=inf" not in err_text


@pytest.mark.parametrize(("text", "message"), [
    ("t,px,py,vx,vy,ux,uy\n\n0,-3,0.5,1,0,0,0\n\n0.01,xx,0.5,1,0,0,0\n",
     "row 2 (line 5), column 'px': 'xx' is not a number"),
    ("t,px,py,vx,vy,ux,uy\n\n\n0,-3,0.5,1,0,0,0\n\n0.01,-2.99,0.5,1,0,0,0\n0.005,-2.99,0.5,1,0,0,0\n",
     "row 3, column 't': t=0.005 is not greater than the previous row's t=0.01"),
    ("t,px,py,vx,vy,ux,uy\n\n0,-3,0.5,1,0,0,0\n\n\n0.01,-2.99,0.5,1,0,0\n",
     "row 2 (line 6) has 6 field(s), the header 7"),
    ("t,px,py,vx,vy,ux,uy\n\n0,-3,0.5,1,0,0,0\n\n0.01,-2.99,0.5,1,0,0,inf\n",
     "row 2 (line 5), column 'uy': 'inf' is not finite"),
], ids=["not-a-number", "t-not-increasing", "short-row", "not-finite"])
def test_csv_rows_are_counted_over_data_rows_only(tmp_path: Path, text: str, message: str) -> None:
    # Blank lines are skipped and not counted: "row k" is the k-th data row in the CSV reader's messages and in
    # TrajectoryLog's (the line number is given beside it).
    f = tmp_path / "blank.csv"
    f.write_text(text)
    with pytest.raises(InvalidArgument) as err:
        read_log(f)
    assert message in str(err.value)


def test_a_table_of_strings_booleans_or_masked_entries_is_refused_not_converted() -> None:
    # np.asarray(table, float) would read "1.5" as 1.5 and True as 1.0, and drop a mask: a log
    # from Python is validated like a state (cbfverify._arrays.real_array).
    from cbfverify.errors import InvalidType

    table = _closed_loop_log(0.05, 3)
    TrajectoryLog(table.tolist())  # plain lists of numbers are a table
    with pytest.raises(InvalidType, match="table must be an array of real numbers"):
        TrajectoryLog(table.astype(str).tolist())
    with pytest.raises(InvalidType, match="got booleans"):
        TrajectoryLog(np.ones(table.shape, bool))
    with pytest.raises(InvalidType, match="masked entries"):
        TrajectoryLog(np.ma.masked_array(table, mask=table > table.mean()))


def test_an_interval_whose_length_rounds_down_is_certified_over_its_exact_length(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # t1 - t0 = 0.75000000000000005... rounds down to 0.75 (t0 < t1/2: no Sterbenz); at 0.75 the robot is
    # exactly on the circle (h = 0), in the last 5.5e-17 s it is inside: the exact minimum is -1.09e-16.
    # Certified over the rounded length, the log passed ("every interval certified safe", exit 0).
    t0, t1 = 5.637851296924623e-17, 0.7500000000000001
    length = Fraction(t1) - Fraction(t0)
    assert Fraction(t1 - t0) < length
    truth = (Fraction(1.75) - length) ** 2 - 1  # p(tau) = 1.75 - tau on the x-axis, h minimal at the end
    assert truth < 0
    f = tmp_path / "gap.csv"
    f.write_text(f"t,px,py,vx,vy,ux,uy\n{t0!r},1.75,0,-1,0,0,0\n{t1!r},0.9,0,-1,0,0,0\n")
    assert main(["certify-log", str(f)]) == 1
    assert "dips below 0 (certain)" in capsys.readouterr().out
    cert = certify_log(read_log(f), PRM)
    assert cert.unsafe == [0] and Fraction(float(cert.lo[0])) <= truth <= Fraction(float(cert.hi[0])) < 0
    # lo over the length rounded up, hi over it rounded down (both verdicts hold for the exact interval);
    # they disagree here (0 is the minimum over [0, 0.75]), so the exact rational length decided.
    up, down = math.nextafter(t1 - t0, math.inf), t1 - t0
    lo_up = enclose_min_h((1.75, 0.0), (-1.0, 0.0), (0.0, 0.0), up, PRM)[0]
    hi_down = enclose_min_h((1.75, 0.0), (-1.0, 0.0), (0.0, 0.0), down, PRM)[1]
    assert lo_up < 0 <= hi_down and lo_up <= cert.lo[0] and cert.hi[0] <= hi_down
    assert float(cert.hi[0]) - float(cert.lo[0]) <= 4 * 2.0**-53 * 1.1e-16


def test_interval_lengths_bracket_the_exact_difference() -> None:
    # Adjacent floats around t1 - t0, exact where it is a float; for every exponent range, with the
    # rational path where a time reaches 2**1021 (TwoSum could overflow) and an infinite upper bound
    # where the exact length passes the largest float.
    rng = np.random.default_rng(12)
    t = np.sort(np.concatenate([rng.uniform(0, 1, 300) * 2.0 ** rng.integers(-80, 80, 300),
                                -rng.uniform(0, 1, 50) * 2.0 ** rng.integers(-80, 80, 50), [0.0, 5e-324, 1e-310]]))
    t = np.unique(t)
    for tt in (t, np.array([-1.2e308, 1.7e308]), np.array([-2.0**1021, 2.0**1022, 1.79e308]),
               np.array([-(2.0**1021 + 2.0**969), sys.float_info.max - 2.0**1021])):
        lo, hi = _interval_lengths(tt)
        for i in range(len(tt) - 1):
            exact = Fraction(float(tt[i + 1])) - Fraction(float(tt[i]))
            if exact > Fraction(sys.float_info.max):
                assert hi[i] == math.inf and lo[i] == sys.float_info.max
                continue
            assert Fraction(float(lo[i])) <= exact <= Fraction(float(hi[i]))
            assert lo[i] == hi[i] if Fraction(float(lo[i])) == exact else math.nextafter(lo[i], math.inf) == hi[i]
    # A length just above the largest float rounds down to it: refused, not certified as the largest float.
    table = _closed_loop_log(0.05, 1)
    table[:, 0] = [-(2.0**1021 + 2.0**969), sys.float_info.max - 2.0**1021]  # length: the largest float + 2**969
    assert float(table[1, 0] - table[0, 0]) == sys.float_info.max
    with pytest.raises(InvalidArgument, match="beyond the float64 range"):
        TrajectoryLog(table)


def test_the_library_json_is_strict_json_and_one_interval_is_singular(tmp_path: Path,
                                                                        capsys: pytest.CaptureFixture[str]) -> None:
    # Through the centre of an obstacle of radius 1e200: the lower bound is -inf. write_json wrote
    # -Infinity (not JSON); the CLI said "1 intervals".
    from cbfverify.certify_log import certify_log as certify
    from cbfverify.cli import main as cli_main
    from cbfverify.params import FilterParams

    log = tmp_path / "huge.csv"
    log.write_text("t,px,py,vx,vy,ux,uy\n0,2e200,0,-2e200,0,0,0\n1,0,0,0,0,0,0\n")
    cert = certify(read_log(log), FilterParams(obstacle_radius=1e200))
    cert.write_json(tmp_path / "c.json")

    def refuse(const: str) -> None:
        raise ValueError(const)

    doc = json.loads((tmp_path / "c.json").read_text(), parse_constant=refuse)
    assert doc["intervals"][0]["min_h_lo"] == "-inf"
    cli_main(["certify-log", str(log), "--obstacle-radius", "1e200"])
    assert ": 1 interval, t in" in capsys.readouterr().out
