"""Tests of cbfverify.certify_log and ``cbfverify certify-log``: certified intervals, exact JSON, bad input."""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np
import pytest

from cbfverify import FilterParams
from cbfverify.certify_log import COLUMNS, TrajectoryLog, certify_log, read_log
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
