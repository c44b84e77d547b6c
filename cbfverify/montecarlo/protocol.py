"""The protocol of Section V-C: its readings (:class:`Protocol`) and the trials drawn from it.

The Monte Carlo study draws its trials chunk by chunk (:class:`TrialPlan`): trial ``j`` belongs to
chunk ``j // TRIAL_CHUNK`` and is drawn, inside that chunk, from the chunk's own seed
``cbfverify.chunks.chunk_seed(seed, TRIALS_CHECK_ID, j // TRIAL_CHUNK)``; no process ever holds
every trial. :func:`draw_trials` is the older draw of ``n`` trials from the root seed alone, kept
for the callers that build a small trial set of their own (the sampled-data checks, the sweep).
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cbfverify.chunks import chunk_seed
from cbfverify.errors import InvalidArgument, InvalidParameter
from cbfverify.params import FilterParams, is_table_i

__all__ = [
    "COLLISIONS", "DEFAULT_TRIALS", "GOAL_READINGS", "INTEGRATORS", "MAX_STEPS", "MAX_TRIALS", "Protocol",
    "QUICK_TRIALS",
    "TRIALS_CHECK_ID", "TRIAL_CHUNK", "TrialPlan", "TrialSet", "draw_trials",
]


#: Trials of Section V-C.
DEFAULT_TRIALS = 10_000
#: The most trials a plan takes: 10^5 x Section V-C's, about 14 hours of Table I's protocol on two
#: cores (~4e7 trial-steps/s, 2,000 steps). ``--trials 1e300`` would plan 10^297 chunks.
MAX_TRIALS = 1_000_000_000
#: Trials under ``--quick`` (CI): Wilson half-width about 2 points on the 69% rate.
QUICK_TRIALS = 2_000

#: Readings of "goals from p_g in [3, 7]" (Section V-C): name -> (gx interval, gy interval).
#: ``gx-box-gy-box`` takes gy from the start box's py interval [-2, 2]: the goal region then
#: mirrors the start region across the obstacle, the reading closest to Table II.
GOAL_READINGS: dict[str, tuple[tuple[float, float], tuple[float, float]]] = {
    "gx-box-gy-box": ((3.0, 7.0), (-2.0, 2.0)),
    "gx-box-gy-zero": ((3.0, 7.0), (0.0, 0.0)),
    "both-box": ((3.0, 7.0), (3.0, 7.0)),
}
#: One step of the double integrator (1) under a command held over ``[t_k, t_k + dt]``:
#: ``euler`` p += v dt, v += u dt (old v); ``semi-implicit`` v += u dt, then p += v dt
#: (new v); ``zoh`` the exact flow p += v dt + u dt^2/2, v += u dt (Remark IV.2).
INTEGRATORS: tuple[str, ...] = ("euler", "semi-implicit", "zoh")
#: ``sample``: a trial collides if h < 0 at a sample time; ``intersample``: if h < 0 anywhere
#: on the zero-order-hold arcs from the samples (exact minimum by ``cbfverify.intersample.min_h``).
COLLISIONS: tuple[str, ...] = ("sample", "intersample")
#: The most control steps (``horizon / dt``) of one trial: 5,000 times Table I's 2,000 (dt = 1e-4 s over
#: 1,000 s). The compiled kernel runs ~4 10^7 trial-steps/s, so a trial this long is ~0.25 s of one core
#: and Section V-C's 10^4 of them most of an hour; ``simulate.trajectory`` (the figures, the attribution)
#: peaks at ~190 bytes per step of one trial, ~2 GB here. Far beyond it a run would not end or not fit in
#: memory (``dt = 1e-300`` asks for 10^301 steps), so the protocol refuses it up front.
MAX_STEPS = 10_000_000


def _interval(name: str, value: Any) -> tuple[float, float]:
    try:
        lo, hi = (float(x) for x in value)
    except (TypeError, ValueError):
        raise InvalidParameter(f"{name}={value!r} must be a pair (lo, hi) of finite numbers") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
        raise InvalidParameter(f"{name}={value!r} must be a pair (lo, hi) of finite numbers with lo <= hi")
    return (lo, hi)


def _box(name: str, value: Any) -> tuple[tuple[float, float], tuple[float, float]]:
    try:
        a, b = value
    except (TypeError, ValueError):
        raise InvalidParameter(f"{name}={value!r} must be two intervals ((xlo, xhi), (ylo, yhi))") from None
    return (_interval(name, a), _interval(name, b))


def _positive(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
        raise InvalidParameter(f"{name}={value!r} must be a positive finite number")
    return float(value)


@dataclass(frozen=True, slots=True)
class Protocol:
    r"""One reading of the Monte Carlo protocol of Section V (Table I defaults).

    Parameters
    ----------
    params
        Filter parameters (Table I).
    kp, kd
        PD gains of (6).
    dt, horizon
        Step and horizon (Table I: 0.01 s, 20 s); ``horizon / dt`` must be a whole number of steps,
        at most :data:`MAX_STEPS`.
    start_box, velocity_box
        Uniform boxes of the initial position and velocity, ``((xlo, xhi), (ylo, yhi))``.
    goal
        A key of :data:`GOAL_READINGS`.
    integrator
        A member of :data:`INTEGRATORS`.
    collision
        A member of :data:`COLLISIONS`.
    clip
        Apply :math:`\operatorname{sat}_{U_{\max}}(u^*)` instead of :math:`u^*`.
    """

    params: FilterParams = field(default_factory=FilterParams)
    kp: float = 1.0
    kd: float = 0.5
    dt: float = 0.01
    horizon: float = 20.0
    start_box: tuple[tuple[float, float], tuple[float, float]] = ((-6.0, -1.0), (-2.0, 2.0))
    velocity_box: tuple[tuple[float, float], tuple[float, float]] = ((-0.5, 0.5), (-0.5, 0.5))
    goal: str = "gx-box-gy-box"
    integrator: str = "euler"
    collision: str = "sample"
    clip: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.params, FilterParams):
            raise InvalidParameter(f"params={self.params!r} must be a FilterParams")
        for name in ("kp", "kd", "dt", "horizon"):
            object.__setattr__(self, name, _positive(name, getattr(self, name)))
        object.__setattr__(self, "start_box", _box("start_box", self.start_box))
        object.__setattr__(self, "velocity_box", _box("velocity_box", self.velocity_box))
        if self.goal not in GOAL_READINGS:
            raise InvalidParameter(f"goal={self.goal!r} must be one of {sorted(GOAL_READINGS)}")
        if self.integrator not in INTEGRATORS:
            raise InvalidParameter(f"integrator={self.integrator!r} must be one of {INTEGRATORS}")
        if self.collision not in COLLISIONS:
            raise InvalidParameter(f"collision={self.collision!r} must be one of {COLLISIONS}")
        if not isinstance(self.clip, bool):
            raise InvalidParameter(f"clip={self.clip!r} must be a bool")
        steps = self.horizon / self.dt
        # Before the whole-number test: an astronomic (or infinite) step count passes it, or crashes round().
        # "+ 0.5": the count is round(steps), so a ratio a few ulps above MAX_STEPS is MAX_STEPS steps.
        if not steps < MAX_STEPS + 0.5:
            raise InvalidParameter(f"dt={self.dt!r} and horizon={self.horizon!r} s give {steps:.4g} control steps per "
                                   f"trial, more than MAX_STEPS = {MAX_STEPS:,}: give a larger dt or a shorter horizon")
        # 1e-9 relative: horizon/dt is a ratio of two decimal literals (20 / 0.01 = 2000.0000000000002
        # is not exact in binary), so "whole" means within a few ulps of an integer.
        if abs(steps - round(steps)) > 1e-9 * steps or round(steps) < 1:
            near = [self.horizon / m for m in (math.floor(steps), math.ceil(steps)) if m >= 1]
            hint = f" (the nearest that do: dt = {', '.join(f'{x:.6g}' for x in near)})" if near else ""
            raise InvalidParameter(f"dt={self.dt!r} must divide the horizon {self.horizon!r} s into a whole number of "
                                   f"steps >= 1 (horizon/dt = {steps!r}){hint}")

    @property
    def n_steps(self) -> int:
        """Number of control steps, ``horizon / dt`` (Table I: 2000)."""
        return int(round(self.horizon / self.dt))

    @property
    def goal_box(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """The goal box of the ``goal`` reading."""
        return GOAL_READINGS[self.goal]

    def replace(self, **changes: Any) -> Protocol:
        """A copy with ``changes`` (validated)."""
        return dataclasses.replace(self, **changes)

    def unlike_the_paper(self) -> str | None:
        """Why the paper's Table II and 1.21 are not this setting's to compare with, or ``None``.

        The paper's figures are those of Table I's parameters under its protocol (Section V-C: PD
        gains 1 and 0.5, dt = 0.01 s, 20 s, its start and velocity boxes); the readings (goal box,
        integrator, collision test, clip) are interpretations of that protocol and are compared.
        Another setting is measured, not judged (``verify``'s ``table-II`` and ``intervention-1.21``
        rows and ``cbfverify montecarlo``'s ``table-II`` line alike).
        """
        paper = Protocol()
        moved = [name for name in ("kp", "kd", "dt", "horizon", "start_box", "velocity_box")
                 if getattr(self, name) != getattr(paper, name)]
        if not is_table_i(self.params):
            moved.insert(0, "filter parameters than Table I's")
        return None if not moved else "not the paper's setting: other " + ", ".join(moved)

    def label(self) -> str:
        """Short label: ``goal/integrator/collision[/clip]``."""
        return f"{self.goal}/{self.integrator}/{self.collision}" + ("/clip" if self.clip else "")

    def to_dict(self) -> dict[str, Any]:
        """The JSON ``"protocol"`` object of :func:`experiment_json`."""
        prm = self.params
        return {
            "integrator": self.integrator, "dt": self.dt, "horizon": self.horizon, "kp": self.kp, "kd": self.kd,
            "lam": prm.lam, "u_max": prm.u_max, "obstacle_center": list(prm.obstacle_center),
            "obstacle_radius": prm.obstacle_radius, "start_box": [list(x) for x in self.start_box],
            "velocity_box": [list(x) for x in self.velocity_box], "goal_box": [list(x) for x in self.goal_box],
            "collision": self.collision, "goal_reading": self.goal, "clip": self.clip, "eps": prm.eps,
            "n_steps": self.n_steps,
        }


@dataclass(frozen=True, slots=True)
class TrialSet:
    """Initial conditions of ``n`` trials: positions, velocities, goals, each ``(n, 2)``."""

    p0: NDArray[np.float64]
    v0: NDArray[np.float64]
    goal: NDArray[np.float64]
    seed: int | None = None

    def __post_init__(self) -> None:
        n = self.p0.shape[0] if self.p0.ndim == 2 else -1
        for name in ("p0", "v0", "goal"):
            a = getattr(self, name)
            if a.shape != (n, 2) or not np.isfinite(a).all():
                raise InvalidArgument(f"{name} must be a finite ({n}, 2) array, got shape {a.shape}")

    def __len__(self) -> int:
        return int(self.p0.shape[0])

    def subset(self, idx: Sequence[int] | NDArray[np.int64]) -> TrialSet:
        """The trials at ``idx``."""
        ix = np.asarray(idx, dtype=np.int64)
        return TrialSet(self.p0[ix].copy(), self.v0[ix].copy(), self.goal[ix].copy(), self.seed)


Box = tuple[tuple[float, float], tuple[float, float]]


def _uniform(rng: np.random.Generator, box: Box, n: int) -> NDArray[np.float64]:
    (xlo, xhi), (ylo, yhi) = box
    return np.stack([rng.uniform(xlo, xhi, n), rng.uniform(ylo, yhi, n)], axis=1)


def _streams(seed: int | np.random.SeedSequence) -> list[np.random.Generator]:
    """The three generators of a trial draw (starts, velocities, goals) of ``seed``.

    An integer ``seed`` gives ``default_rng([seed, 0|1|2])``; a ``SeedSequence`` (a chunk's,
    :func:`cbfverify.chunks.chunk_seed`) gives its children 0, 1, 2, the streams of
    ``seed.spawn(3)`` on a fresh sequence. They are built from the sequence's entropy and spawn key
    rather than by ``spawn``, which would advance the caller's sequence. A chunk passes its whole
    sequence: one 32-bit word of it (``generate_state(1)[0]``) as an integer seed made two of the
    ~10^6 blocks of a large run repeat each other's trials (a birthday collision among 2^32 values).

    Raises
    ------
    InvalidArgument
        ``seed`` is neither a non-negative integer nor a ``SeedSequence``.
    """
    if isinstance(seed, np.random.SeedSequence):
        return [np.random.default_rng(np.random.SeedSequence(seed.entropy, spawn_key=(*seed.spawn_key, j),
                                                             pool_size=seed.pool_size)) for j in range(3)]
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise InvalidArgument(f"seed={seed!r} must be a non-negative integer or a numpy SeedSequence")
    return [np.random.default_rng([seed, j]) for j in range(3)]


def draw_trials(n: int, seed: int | np.random.SeedSequence, protocol: Protocol | None = None) -> TrialSet:
    """Draw ``n`` trials uniformly from the protocol's boxes (Section V-C).

    Starts, velocities and goals come from three independent streams (``default_rng([seed, 0|1|2])``
    for an integer ``seed``; for a ``SeedSequence``, its children 0, 1, 2), so that two readings
    differing only in the goal box share their starts and velocities (common random numbers: their
    difference is the reading's effect, not sampling noise). The returned set's ``seed`` is the
    integer seed, ``None`` for a ``SeedSequence``.
    """
    protocol = Protocol() if protocol is None else protocol
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise InvalidArgument(f"n={n!r} must be a positive integer")
    rs = _streams(seed)
    p0 = _uniform(rs[0], protocol.start_box, n)
    v0 = _uniform(rs[1], protocol.velocity_box, n)
    goal = _uniform(rs[2], protocol.goal_box, n)
    return TrialSet(p0, v0, goal, None if isinstance(seed, np.random.SeedSequence) else seed)


#: Trials per chunk of the study. Part of the definition of the trials (trial ``j`` is drawn in chunk
#: ``j // TRIAL_CHUNK``), never of who runs them. 5,000 trials x 2,000 steps are ~0.3 s of one core for
#: a built-in row: long enough that a Dask task's ~ms of overhead is lost in it, and 10^9 trials are
#: 2 10^5 chunk results of a few hundred bytes each in the client.
TRIAL_CHUNK = 5_000
#: The check id of the trial draw in :func:`cbfverify.chunks.chunk_seed`. One id for every row and
#: every reading: the rows of a reading, and the readings that share a goal box, see the same trials.
TRIALS_CHECK_ID = "montecarlo/trials"
#: Version of the draw (part of every checkpoint key that depends on the trials).
TRIAL_SCHEME = "chunk-seed/1"


def _scaled(rng: np.random.Generator, box: Box, n: int) -> NDArray[np.float64]:
    # rng.random((n, 2)) fills row by row, one double per draw: the first k rows of a draw of n
    # are the draw of k, so a short last chunk (or a prefix of a chunk) is a prefix of the full one.
    (xlo, xhi), (ylo, yhi) = box
    lo = np.array([xlo, ylo])
    return lo + (np.array([xhi, yhi]) - lo) * rng.random((n, 2))


@dataclass(frozen=True, slots=True)
class TrialPlan:
    """The trials of a Monte Carlo study, defined chunk by chunk and drawn only where they are used.

    Chunk ``b`` holds trials ``b * chunk`` .. ``min(n, (b + 1) * chunk) - 1``. Its starts,
    velocities and goals come from three independent streams, the children ``0, 1, 2`` of
    ``chunk_seed(seed, TRIALS_CHECK_ID, b)`` (``SeedSequence.spawn``), so that two readings that
    differ only in the goal box share their starts and velocities (common random numbers: their
    difference is the reading's effect, not sampling noise); and the rows of a reading share
    every trial.

    Parameters
    ----------
    n
        Number of trials.
    seed
        The root seed (``--seed``).
    chunk
        Trials per chunk (:data:`TRIAL_CHUNK`; part of the trials' definition).
    given
        An explicit :class:`TrialSet` instead of the draw (small hand-made sets in tests and
        examples): its chunks are slices of it and the protocol's boxes are not used.
    """

    n: int
    seed: int = 0
    chunk: int = TRIAL_CHUNK
    given: TrialSet | None = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        if self.given is not None:
            if not isinstance(self.given, TrialSet):
                raise InvalidArgument(f"given={self.given!r} must be a TrialSet")
            object.__setattr__(self, "n", len(self.given))
            if self.given.seed is not None and self.seed == 0:
                object.__setattr__(self, "seed", int(self.given.seed))
        for name in ("n", "chunk"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise InvalidArgument(f"{name}={v!r} must be a positive integer")
        if self.n > MAX_TRIALS:
            raise InvalidArgument(f"n={float(self.n):.3g} trials is above MAX_TRIALS = {MAX_TRIALS:,}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise InvalidArgument(f"seed={self.seed!r} must be a non-negative integer")

    @classmethod
    def of(cls, trials: TrialSet, chunk: int = TRIAL_CHUNK) -> TrialPlan:
        """The plan over an explicit trial set."""
        return cls(len(trials), int(trials.seed or 0), chunk, given=trials)

    def __len__(self) -> int:
        return self.n

    @property
    def n_chunks(self) -> int:
        """Number of chunks, ``ceil(n / chunk)``."""
        return -(-self.n // self.chunk)

    def bounds(self, index: int) -> tuple[int, int]:
        """``(first trial, number of trials)`` of chunk ``index``."""
        if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < self.n_chunks:
            raise InvalidArgument(f"chunk index={index!r} must be in [0, {self.n_chunks})")
        start = index * self.chunk
        return start, min(self.chunk, self.n - start)

    def block(self, index: int, protocol: Protocol, size: int | None = None) -> TrialSet:
        """The trials of chunk ``index`` under ``protocol``'s boxes (the first ``size`` of them if given)."""
        start, m = self.bounds(index)
        m = m if size is None else min(m, int(size))
        if self.given is not None:
            return self.given.subset(np.arange(start, start + m))
        streams = chunk_seed(self.seed, TRIALS_CHECK_ID, index).spawn(3)
        p0, v0, goal = (_scaled(np.random.default_rng(s), box, m)
                        for s, box in zip(streams, (protocol.start_box, protocol.velocity_box, protocol.goal_box),
                                          strict=True))
        return TrialSet(p0, v0, goal, self.seed)

    def take(self, indices: Iterable[int], protocol: Protocol) -> TrialSet:
        """The trials at ``indices`` (any order, repeats allowed), redrawn from their chunks' seeds."""
        ix = np.asarray([int(i) for i in indices], dtype=np.int64)
        if ix.size and (ix.min() < 0 or ix.max() >= self.n):
            raise InvalidArgument(f"trial indices must be in [0, {self.n})")
        p0, v0, goal = (np.empty((ix.size, 2)) for _ in range(3))
        for b in np.unique(ix // self.chunk).tolist():
            sel = np.flatnonzero(ix // self.chunk == b)
            local = ix[sel] - b * self.chunk
            t = self.block(int(b), protocol, size=int(local.max()) + 1)
            p0[sel], v0[sel], goal[sel] = t.p0[local], t.v0[local], t.goal[local]
        return TrialSet(p0, v0, goal, self.seed)

    def draw(self, protocol: Protocol) -> TrialSet:
        """Every trial at once (small plans only: the study itself never calls this)."""
        parts = [self.block(b, protocol) for b in range(self.n_chunks)]
        p0, v0, goal = (np.concatenate([getattr(t, f) for t in parts]) for f in ("p0", "v0", "goal"))
        return TrialSet(p0, v0, goal, self.seed)

    def to_key(self) -> dict[str, Any]:
        """What the trials are, for checkpoint keys (a digest of the arrays for a ``given`` set)."""
        out: dict[str, Any] = {"n": self.n, "seed": self.seed, "chunk": self.chunk, "scheme": TRIAL_SCHEME}
        if self.given is not None:
            out["given_sha256"] = hashlib.sha256(b"".join(
                np.ascontiguousarray(a).tobytes() for a in (self.given.p0, self.given.v0, self.given.goal))
            ).hexdigest()
        return out
