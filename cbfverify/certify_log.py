r"""Is it safe at my dt? Certify every sampling interval of a recorded trajectory.

A log is a table with the columns :data:`COLUMNS` (``t, px, py, vx, vy, ux, uy``), one
row per sample: the time, the state (p, v) measured at that time and the input
applied from then on. Under a zero-order hold the robot moves on the parabola
:math:`p + v\tau + u\tau^2/2` until the next sample, so each interval
:math:`[t_i, t_{i+1}]` is certified from its own row by
:func:`cbfverify.intersample.enclose_min_h` over its exact length :math:`\Delta t = t_{i+1} - t_i`: a
rigorous enclosure :math:`[lo, hi]` of :math:`\min_\tau h`. An interval is *certified safe* where
``lo >= 0``; the interval is *unsafe* (listed in :attr:`LogCertificate.unsafe`) where the
enclosure does not certify that (``lo < 0``; ``hi < 0`` means h certainly dips below 0).

The length :math:`t_{i+1} - t_i` of two float64 times need not be a float64 (it is exact when
:math:`t_i \ge t_{i+1}/2`, Sterbenz's lemma, but ``t = 5.6e-17, 0.7500000000000001`` rounds it
down, and an enclosure over the rounded length would leave the last sliver of the interval
unchecked). So the length is bracketed by two adjacent floats :math:`\Delta t^- \le \Delta t \le
\Delta t^+` (equal where it is exact; :func:`_interval_lengths`), and since the minimum over
:math:`[0, \Delta t]` is non-increasing in :math:`\Delta t`, ``lo`` is the enclosure's lower bound over
:math:`[0, \Delta t^+]` and ``hi`` its upper bound over :math:`[0, \Delta t^-]`: both verdicts, certified
safe and certainly unsafe, hold for the exact interval. Where the two disagree (``lo < 0 <= hi``: a dip
may lie in the sliver between them), the exact rational length decides: the enclosure's exact path and
the exact sign of the minimum (:func:`cbfverify.intersample.exact_min_sign`) on it.
The next row's recorded state is not assumed to equal the hold's prediction (a real
log has measurement noise): every interval starts from what was recorded.

Membership of each interval's first sample in the second-order safe set
:math:`S_2 = \{h \ge 0, \dot h + \lambda h \ge 0\}` is decided exactly
(:func:`cbfverify.sampled_data.in_second_order_set`).

CSV (with a header line naming the columns, in any order; other columns are ignored; a
UTF-8 byte-order mark is skipped; every row has as many fields as the header; each number in
decimal or exponent notation, such as ``-1.5``, ``2e-3``: not ``1_000``, which Python's
``float`` would take) or Parquet (``.parquet``/``.pq``, needs ``pyarrow``: ``pip install 'cbfverify[parquet]'``;
each log column floating-point of any width, or integer with every value exactly representable in float64,
``|x| <= 2**53``; every other pyarrow type is refused, a timestamp or duration among them: convert it to seconds
as float first; a null cell is refused as a missing value). Rows are numbered from 1 over the data rows only (the
header and blank lines are not counted; a CSV message also gives the line), so row k is the same row in every
message. Malformed input raises :class:`cbfverify.errors.InvalidArgument` naming the row and column.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cbfverify._arrays import real_array
from cbfverify.errors import InvalidArgument
from cbfverify.params import FilterParams, resolve_params

__all__ = ["COLUMNS", "LogCertificate", "TrajectoryLog", "certify_log", "plot_certificate", "read_log"]

FloatArray = NDArray[np.float64]

#: The required columns, in this order in :attr:`TrajectoryLog.table`.
COLUMNS: tuple[str, ...] = ("t", "px", "py", "vx", "vy", "ux", "uy")
_PARQUET = (".parquet", ".pq")
# A number as a CSV log writes it (and as Python's float also reads it, without the underscores,
# "infinity" and surrounding text float accepts): NaN and inf pass, to be refused as not finite.
_NUMBER = re.compile(r"[+-]?(?:(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|inf|nan)", re.IGNORECASE)


@dataclass(frozen=True, slots=True)
class TrajectoryLog:
    """A validated log: ``table`` of shape ``(n, 7)`` in :data:`COLUMNS` order, strictly increasing t, all finite."""

    table: FloatArray
    source: str = "<array>"

    def __post_init__(self) -> None:
        a = real_array("table", self.table)
        if a.ndim != 2 or a.shape[1] != len(COLUMNS):
            raise InvalidArgument(f"table must have shape (n, {len(COLUMNS)}) (columns {COLUMNS}), got {a.shape}")
        if a.shape[0] < 2:
            raise InvalidArgument(f"{self.source}: a log needs at least two rows (one interval), got {a.shape[0]}")
        bad = ~np.isfinite(a)
        if bad.any():
            i, j = np.argwhere(bad)[0]
            raise InvalidArgument(f"{self.source}: row {i + 1}, column {COLUMNS[j]!r}: {float(a[i, j])!r} is not "
                                  "finite")
        # Finite t can still differ by more than float64 holds (t=-1e308, then 1e308): that difference is
        # refused below with its row, so numpy's overflow warning would only be noise ahead of the message.
        # The test is on the exact length (its upper float bound): one just above the largest float can
        # round down to it.
        with np.errstate(over="ignore"):
            dt = np.diff(a[:, 0])
        increasing = dt > 0
        _, dt_up = _interval_lengths(a[:, 0], increasing)
        bad_dt = ~(increasing & np.isfinite(dt_up))
        if bad_dt.any():
            i = int(np.flatnonzero(bad_dt)[0]) + 1  # the later row of the first bad interval, 0-based
            if dt[i - 1] <= 0:
                raise InvalidArgument(f"{self.source}: row {i + 1}, column 't': t={float(a[i, 0])!r} is not greater "
                                      f"than the previous row's t={float(a[i - 1, 0])!r} (t must be strictly "
                                      "increasing)")
            raise InvalidArgument(f"{self.source}: row {i + 1}, column 't': the interval from the previous row's "
                                  f"t={float(a[i - 1, 0])!r} to t={float(a[i, 0])!r} has a length beyond the float64 "
                                  "range")
        object.__setattr__(self, "table", np.ascontiguousarray(a))

    @property
    def t(self) -> FloatArray:
        """Sample times, shape ``(n,)``."""
        return self.table[:, 0]

    @property
    def p(self) -> FloatArray:
        """Positions, shape ``(n, 2)``."""
        return self.table[:, 1:3]

    @property
    def v(self) -> FloatArray:
        """Velocities, shape ``(n, 2)``."""
        return self.table[:, 3:5]

    @property
    def u(self) -> FloatArray:
        """Inputs held from each sample to the next, shape ``(n, 2)`` (the last row's is unused)."""
        return self.table[:, 5:7]


def _interval_lengths(t: FloatArray, valid: NDArray[np.bool_] | None = None) -> tuple[FloatArray, FloatArray]:
    r"""Adjacent float64 bounds ``(lo, hi)`` of the exact lengths :math:`t_{i+1} - t_i`, shape ``(n - 1,)``.

    Parameters
    ----------
    t : ndarray, shape ``(n,)``
        Finite times.
    valid : ndarray of bool, shape ``(n - 1,)``, optional
        The intervals to bound (the others get ``nan``); all when omitted.

    Returns
    -------
    lo, hi : ndarray
        ``lo <= t[i+1] - t[i] <= hi`` exactly, ``lo == hi`` where the length is a float64, else the two
        floats around it; ``hi`` is ``inf`` where the exact length exceeds the largest float.

    Notes
    -----
    The rounding error of ``s = fl(a + b)`` is recovered exactly by Knuth's TwoSum
    (``e = (a - (s - b')) + (b - b')``, ``b' = s - (s - b)``; Higham, *Accuracy and Stability*,
    sec. 4.3), barring overflow, and also under gradual underflow (a sum that lands among the
    subnormals is exact). Its sign says on which side of ``s`` the exact length lies. Where a
    time or the sum reaches 2**1021, an intermediate could overflow: those lengths are
    taken in rationals instead.
    """
    a, b = t[1:], -t[:-1]
    with np.errstate(over="ignore", invalid="ignore"):
        s = a + b
        a1 = s - b
        b1 = s - a1
        e = (a - a1) + (b - b1)
        lo = np.where(e < 0, np.nextafter(s, -np.inf), s)
        hi = np.where(e > 0, np.nextafter(s, np.inf), s)
    big = ~((np.abs(a) < 2.0**1021) & (np.abs(b) < 2.0**1021) & (np.abs(s) < 2.0**1021))
    if valid is not None:
        big &= valid
    if big.any():
        from cbfverify.intersample import _float_down, _float_up  # imported where used, as certify_log() does

        for i in np.flatnonzero(big):
            exact = Fraction(float(a[i])) + Fraction(float(b[i]))
            lo[i] = _float_down(exact)
            hi[i] = _float_up(exact)
    if valid is not None:
        lo[~valid] = np.nan
        hi[~valid] = np.nan
    return lo, hi


def _missing(found: Sequence[str], source: str) -> None:
    missing = [c for c in COLUMNS if c not in found]
    if missing:
        raise InvalidArgument(f"{source}: missing column(s) {missing}; a log needs the columns {list(COLUMNS)} "
                              f"(found {list(found)})")
    twice = [c for c in COLUMNS if list(found).count(c) > 1]
    if twice:  # which of the two is the state? Not ours to guess.
        raise InvalidArgument(f"{source}: column(s) {twice} appear more than once in the header")


def _read_csv(path: Path) -> TrajectoryLog:
    try:
        with path.open(newline="", encoding="utf-8-sig") as fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            if header is None:
                raise InvalidArgument(f"{path}: empty file (expected a header line with {list(COLUMNS)})")
            names = [h.strip() for h in header]
            _missing(names, str(path))
            idx = [names.index(c) for c in COLUMNS]
            rows: list[list[float]] = []
            k = 0  # data rows only: row k here is row k of TrajectoryLog's messages (the line number is separate)
            for rec in reader:
                if not rec or all(not x.strip() for x in rec):
                    continue  # blank line
                k += 1
                if len(rec) != len(names):  # a shifted or truncated row: its columns are not the header's
                    raise InvalidArgument(f"{path}: row {k} (line {reader.line_num}) has {len(rec)} field(s), "
                                          f"the header {len(names)}")
                vals = []
                for c, j in zip(COLUMNS, idx, strict=True):
                    text = rec[j].strip()
                    if not _NUMBER.fullmatch(text):
                        raise InvalidArgument(f"{path}: row {k} (line {reader.line_num}), column {c!r}: "
                                              f"{text!r} is not a number")
                    x = float(text)
                    if not math.isfinite(x):
                        raise InvalidArgument(f"{path}: row {k} (line {reader.line_num}), column {c!r}: "
                                              f"{text!r} is not finite")
                    vals.append(x)
                rows.append(vals)
    except OSError as err:
        raise InvalidArgument(f"cannot read {path}: {err.strerror or err}") from err
    except UnicodeDecodeError as err:
        raise InvalidArgument(f"{path}: not a text (CSV) file: {err}") from err
    return TrajectoryLog(np.array(rows, dtype=np.float64).reshape(-1, len(COLUMNS)), str(path))


def _parquet_type_error(path: Path, name: str, typ: Any) -> str | None:
    """Why a Parquet column of pyarrow type ``typ`` cannot be a log column, or ``None`` if it can.

    Parameters
    ----------
    path : Path
        The file, for the message.
    name : str
        The column.
    typ : pyarrow.DataType
        Its type in the file's schema.

    Returns
    -------
    str or None
        The one-line message, or ``None`` for a floating-point or integer column (and for the
        null type, a column of nulls only, which the caller reports as missing values row by row).

    Notes
    -----
    Only a float or an integer is the number itself: a timestamp or duration is a count of its unit
    (ns, ms, ...), taken for seconds it is off by that factor; a bool is no measurement; a string or
    binary cell would be parsed by numpy's rules, not the CSV reader's (``"1_000"``); a decimal would
    be rounded. Integers are checked against 2**53 by the caller, on the values.
    """
    import pyarrow.types as pat

    if pat.is_floating(typ) or pat.is_integer(typ) or pat.is_null(typ):  # null: all missing, reported per row
        return None
    msg = f"{path}: column {name!r} has pyarrow type {typ}; a log column must be floating-point or integer"
    if pat.is_timestamp(typ) or pat.is_duration(typ):
        msg += " (convert it to seconds as float, e.g. elapsed time since the first sample)"
    return msg


def _read_parquet(path: Path) -> TrajectoryLog:
    try:
        import pyarrow.parquet as pq
    except ImportError as err:
        raise InvalidArgument(f"{path}: reading Parquet needs pyarrow (pip install 'cbfverify[parquet]')") from err
    try:
        # The header first (a column twice is our message, not pyarrow's; a column of the wrong type is refused
        # before any data is read), then only the log's columns.
        schema = pq.read_schema(path)
        _missing(schema.names, str(path))
        for c in COLUMNS:
            why = _parquet_type_error(path, c, schema.field(c).type)
            if why is not None:
                raise InvalidArgument(why)
        tab = pq.read_table(path, columns=list(COLUMNS))
    except OSError as err:
        raise InvalidArgument(f"cannot read {path}: {err}") from err
    except InvalidArgument:
        raise
    except Exception as err:  # pyarrow's own ArrowInvalid etc.: a malformed file, not our bug
        raise InvalidArgument(f"{path}: not a readable Parquet file: {err}") from err
    # A null would become NaN and be reported as "nan is not finite": say what it is, at the first null
    # in row-major order, as the CSV reader would meet it.
    nulls = np.stack([tab.column(c).is_null().to_numpy(zero_copy_only=False) for c in COLUMNS], axis=1)
    if nulls.any():
        i, j = np.argwhere(nulls)[0]
        raise InvalidArgument(f"{path}: row {i + 1}, column {COLUMNS[j]!r}: missing value (null)")
    raw = [tab.column(c).to_numpy(zero_copy_only=False) for c in COLUMNS]  # float or integer of its width, no nulls
    # Beyond 2**53 not every integer is a float64: the value would be rounded silently. (Row-major, as above.)
    big = np.zeros((tab.num_rows, len(COLUMNS)), dtype=bool)
    for j, col in enumerate(raw):
        if col.dtype.kind in "iu":
            big[:, j] = col > 2**53
            if col.dtype.kind == "i":
                big[:, j] |= col < -(2**53)
    if big.any():
        i, j = np.argwhere(big)[0]
        raise InvalidArgument(f"{path}: row {i + 1}, column {COLUMNS[j]!r}: the integer {int(raw[j][i])} is not "
                              "exactly representable as a float64 (|x| > 2**53)")
    cols = [np.asarray(col, dtype=np.float64) for col in raw]
    return TrajectoryLog(np.stack(cols, axis=1).reshape(-1, len(COLUMNS)), str(path))


def read_log(path: str | os.PathLike[str]) -> TrajectoryLog:
    """Read a CSV or Parquet log (by suffix) and validate it; errors name the row and column."""
    p = Path(path)
    return _read_parquet(p) if p.suffix.lower() in _PARQUET else _read_csv(p)


@dataclass(frozen=True, slots=True)
class LogCertificate:
    """Per interval i (samples i -> i+1): ``t0, t1``, the enclosure ``[lo, hi]`` of min h, ``in_s2`` of sample i."""

    t0: FloatArray
    t1: FloatArray
    lo: FloatArray
    hi: FloatArray
    in_s2: NDArray[np.bool_]

    @property
    def unsafe(self) -> list[int]:
        """Indices of the intervals whose enclosure does not certify h >= 0 (``lo < 0``)."""
        return [int(i) for i in np.flatnonzero(self.lo < 0)]

    @property
    def passed(self) -> bool:
        """Every interval certified safe."""
        return not self.unsafe

    @property
    def min_h_lo(self) -> float:
        """The certified minimum of h over the whole log (the smallest lower bound)."""
        return float(self.lo.min())

    def recheck(self, log: TrajectoryLog, params: FilterParams | None = None) -> bool:
        """Recompute the enclosures from ``log`` and compare (a certificate re-checks its own evidence)."""
        again = certify_log(log, params)
        return bool(np.array_equal(again.lo, self.lo) and np.array_equal(again.hi, self.hi))

    def to_dict(self) -> dict[str, Any]:
        """``{"intervals": [{"index", "t0", "t1", "min_h_lo", "min_h_hi", "in_s2"}], "unsafe": [...]}``."""
        return {
            "intervals": [{"index": i, "t0": float(self.t0[i]), "t1": float(self.t1[i]), "min_h_lo": float(self.lo[i]),
                           "min_h_hi": float(self.hi[i]), "in_s2": bool(self.in_s2[i])} for i in range(len(self.lo))],
            "unsafe": self.unsafe,
        }

    def write_json(self, path: str | os.PathLike[str]) -> None:
        """Write :meth:`to_dict` as JSON, atomically (:func:`cbfverify.output.write_text`; ``"-"``: stdout)."""
        from cbfverify.claims import jsonable
        from cbfverify.output import write_text

        # An infinite bound as "-inf" (JSON has no infinity; a strict parser refuses -Infinity).
        write_text(path, json.dumps(jsonable(self.to_dict()), indent=1, allow_nan=False) + "\n", option="json")


def certify_log(log: TrajectoryLog, params: FilterParams | None = None) -> LogCertificate:
    """Certify every interval of ``log`` with :func:`cbfverify.intersample.enclose_min_h` (module docstring).

    Intervals of equal length are enclosed in one batch (a regular log is one batch). The length of
    each is exact: ``lo`` is enclosed over the float64 length rounded up, ``hi`` over it rounded
    down (module docstring); where ``t1 - t0`` is exact in float64 (Sterbenz: ``t0 >= t1/2``) both are
    that float and one enclosure serves; where the two lengths' verdicts differ, the exact rational
    length decides (exact sign and exact bounds).
    """
    from cbfverify.intersample import _exact_inputs, _exact_min, _float_down, _float_up, enclose_min_h, exact_min_sign
    from cbfverify.sampled_data import in_second_order_set

    params = resolve_params(params)
    t, p, v, u = log.t, log.p, log.v, log.u
    dt_lo, dt_hi = _interval_lengths(t)  # dt_lo <= t[i+1] - t[i] <= dt_hi, exactly
    n = dt_lo.shape[0]
    lo = np.empty(n)
    hi = np.empty(n)
    # The minimum over [0, dt] only decreases as dt grows: a lower bound over [0, dt_hi] bounds the
    # exact interval's minimum below, an upper bound over [0, dt_lo] bounds it above.
    # Where the length is exact (dt_lo == dt_hi, the common case) one enclosure gives both bounds.
    exact = dt_lo == dt_hi
    for dt in np.unique(dt_hi[exact]):
        sel = np.flatnonzero(exact & (dt_hi == dt))
        lo[sel], hi[sel] = enclose_min_h(p[sel], v[sel], u[sel], float(dt), params)
    for dts, out, which in ((dt_hi, lo, 0), (dt_lo, hi, 1)):
        for dt in np.unique(dts[~exact]):
            sel = np.flatnonzero(~exact & (dts == dt))
            out[sel] = enclose_min_h(p[sel], v[sel], u[sel], float(dt), params)[which]
    # Where the two bracketing lengths disagree on the verdict (lo < 0 <= hi: the dip may lie in
    # the sliver between them), decide on the exact rational length: its exact sign, and the exact
    # branch and bound's bounds (rounded outward), as enclose_min_h's own exact path does.
    for i in np.flatnonzero(~exact & (lo < 0) & (hi >= 0)):
        d, vq, uq, r, _ = _exact_inputs(p[i], v[i], u[i], params, float(dt_hi[i]))
        length = Fraction(float(t[i + 1])) - Fraction(float(t[i]))
        qlo, qhi, _ = _exact_min(d, vq, uq, r, length, Fraction(1, 2**40))
        lo[i] = max(lo[i], _float_down(qlo))
        hi[i] = min(hi[i], _float_up(qhi))
        sign = exact_min_sign(d, vq, uq, r, length)
        if sign >= 0:
            lo[i] = max(lo[i], 0.0)
        if sign <= 0:
            hi[i] = min(hi[i], 0.0)
    in_s2 = np.asarray(in_second_order_set(p[:-1], v[:-1], params, exact=True))
    return LogCertificate(t0=t[:-1].copy(), t1=t[1:].copy(), lo=lo, hi=hi, in_s2=in_s2)


def plot_certificate(cert: LogCertificate, log: TrajectoryLog, params: FilterParams | None,
                     path: str | os.PathLike[str], *, points: int = 16) -> None:
    """h(t) along the held-input trajectory of each interval, with the certified band of its minimum.

    The band of interval i is the enclosure ``[lo, hi]`` drawn over ``[t0, t1]``; unsafe
    intervals are red. Written atomically and byte-reproducibly (:func:`cbfverify.output.save_figure`);
    PNG/SVG/PDF by suffix.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cbfverify.output import save_figure

    params = resolve_params(params)
    out = Path(path)
    n = len(cert.lo)
    s = np.linspace(0.0, 1.0, points)
    dt = (cert.t1 - cert.t0)[:, None]
    tau = dt * s[None, :]
    o = np.asarray(params.obstacle_center)
    tk = tau[..., None]
    q = (log.p[:-1, None, :] - o) + log.v[:-1, None, :] * tk + 0.5 * log.u[:-1, None, :] * tk**2
    h = np.sum(q * q, -1) - params.obstacle_radius**2
    fig, ax = plt.subplots(figsize=(9, 4))
    tt = cert.t0[:, None] + tau
    ax.plot(np.concatenate([tt, np.full((n, 1), np.nan)], 1).ravel(),
            np.concatenate([h, np.full((n, 1), np.nan)], 1).ravel(), color="C0", lw=1, label="h(t), held input")
    bad = cert.lo < 0
    for mask, color, label in ((~bad, "C2", "certified min h (enclosure)"), (bad, "C3", "not certified >= 0")):
        if mask.any():
            ax.fill_between(np.stack([cert.t0[mask], cert.t1[mask]], 1).ravel(),
                            np.repeat(cert.lo[mask], 2), np.repeat(cert.hi[mask], 2), step=None, color=color,
                            alpha=0.5, label=label)
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("h = ||p - p_o||^2 - r_o^2 [m^2]")
    ax.set_title(f"{log.source}: {n} intervals, {int(bad.sum())} not certified; "
                 f"lam={params.lam:g}, r_o={params.obstacle_radius:g}, p_o={tuple(params.obstacle_center)}",
                 fontsize=9)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    try:
        save_figure(fig, out, option="plot")
    except OSError as err:
        raise InvalidArgument(f"cannot write the plot {out}: {err}") from err
    finally:
        plt.close(fig)
