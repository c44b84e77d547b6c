r"""Obstacle fields for the several-obstacle closed loop: a seeded random field and trials drawn around it.

A *field* is a :class:`cbfverify.scene.Scene` (the ``--scene FILE.json`` format). The trials
are those of Section V-C (:func:`cbfverify.montecarlo.draw_trials`: starts, velocities and
goals from the protocol's boxes), except that a start or a goal inside an obstacle is not a
trial of a collision-avoidance task:

* :func:`draw_field_trials` *rejects* such draws: it draws from the same three streams in
  rounds and keeps, in order, the draws whose start and goal lie outside every obstacle
  (:math:`h_k > 0` for every k, eq. (3)); it raises
  :class:`~cbfverify.errors.InvalidArgument` when the boxes are so covered by obstacles that
  fewer than 1 draw in 100 is usable;
* :func:`check_field_trials` *refuses* a user-supplied :class:`~cbfverify.montecarlo.TrialSet`
  with such a trial: the error names the trial and the obstacle.

The study of ``cbfverify montecarlo --scene`` draws its trials in blocks of :data:`FIELD_CHUNK`
(:func:`draw_field_block`): block ``b`` of root seed ``s`` is :func:`draw_field_trials` seeded from
``SeedSequence([s, crc32("montecarlo-field/trials"), b])`` (:func:`cbfverify.chunks.chunk_seed`), so
each chunk of the study draws its own trials on its worker, and every row's chunk ``b`` sees the
same trials (common random numbers across the rows).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from cbfverify.chunks import chunk_seed
from cbfverify.errors import InvalidArgument
from cbfverify.montecarlo.protocol import Protocol, TrialSet, _streams, _uniform
from cbfverify.multi import Obstacle
from cbfverify.scene import Scene

__all__ = ["FIELD_CHUNK", "FIELD_REGION", "FIELD_RADII", "check_field_trials", "draw_chunked_field_trials",
           "draw_field_block", "draw_field_trials", "field_h", "random_field"]

#: Region of the random field's centres, ((xlo, xhi), (ylo, yhi)): between the start box
#: (px <= -1) and the goal box (px >= 3) of Section V-C, so that every trial crosses it.
FIELD_REGION: tuple[tuple[float, float], tuple[float, float]] = ((-1.0, 2.5), (-2.5, 2.5))
#: Radii of the random field's obstacles, uniform in this interval (Table I's obstacle has r = 1).
FIELD_RADII: tuple[float, float] = (0.3, 0.8)
# Smallest gap between two random obstacles (m): they may come close enough to squeeze the
# robot (the infeasibility the several-obstacle theorem is about) but do not overlap.
_FIELD_GAP = 0.05
#: Trials per chunk (and per block of draws) of the several-obstacle study. A step costs mostly
#: numpy call overhead, so small chunks multiply the in-process time (run_field_rows, squeeze scene,
#: 200 steps, the 4 default rows: 250 trials 0.77 s, 500 trials 0.83 s, 1,000 trials 1.30 s, on the
#: shared 2-core machine). With 1,000 a run of up to
#: 1,000 trials costs in process what one batch did; the rows are separate chunk groups, so
#: such a run still has one chunk per row to spread over the workers.
FIELD_CHUNK = 1000
#: Check id of the trial blocks (part of every block's seed).
_BLOCK_ID = "montecarlo-field/trials"
# Draws tried per obstacle before giving up on placing it without overlap.
_FIELD_TRIES = 1000
# A trial draw is refused when fewer than 1 in this many draws is usable.
_MAX_REJECT = 100


def _check_int(name: str, value: object, lo: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < lo:
        raise InvalidArgument(f"{name}={value!r} must be an integer >= {lo}")
    return value


def random_field(k: int, seed: int) -> Scene:
    """``k`` non-overlapping obstacles with centres uniform in :data:`FIELD_REGION`, radii in :data:`FIELD_RADII`.

    Seeded by ``default_rng([seed, 3])`` (a stream of its own, apart from the trials' streams
    0-2 of :func:`cbfverify.montecarlo.draw_trials`). Obstacles keep a gap of at least 0.05 m.

    Raises
    ------
    InvalidArgument
        ``k`` or ``seed`` not a non-negative integer (``k >= 1``), or no room for ``k`` obstacles.
    """
    _check_int("k", k, 1)
    _check_int("seed", seed, 0)
    rng = np.random.default_rng([seed, 3])
    (xlo, xhi), (ylo, yhi) = FIELD_REGION
    obs: list[Obstacle] = []
    for i in range(k):
        for _ in range(_FIELD_TRIES):
            c = (float(rng.uniform(xlo, xhi)), float(rng.uniform(ylo, yhi)))
            r = float(rng.uniform(*FIELD_RADII))
            if all(math.hypot(c[0] - o.center[0], c[1] - o.center[1]) >= r + o.radius + _FIELD_GAP for o in obs):
                obs.append(Obstacle(c, r))
                break
        else:
            raise InvalidArgument(f"random_field: no room for obstacle {i} of k={k} in {FIELD_REGION} "
                                  f"(radii {FIELD_RADII}, gap {_FIELD_GAP}); use fewer obstacles")
    return Scene(tuple(obs))


def field_h(p: NDArray[np.float64], scene: Scene) -> NDArray[np.float64]:
    r""":math:`h_k(p) = \|p - c_k\|^2 - r_k^2` (eq. (4)) for every obstacle, shape ``(n, K)``."""
    c = np.array([o.center for o in scene.obstacles])
    r = np.array([o.radius for o in scene.obstacles])
    dx = p[:, 0:1] - c[None, :, 0]
    dy = p[:, 1:2] - c[None, :, 1]
    return dx * dx + dy * dy - r[None, :] * r[None, :]


def check_field_trials(trials: TrialSet, scene: Scene) -> None:
    """Refuse trials whose start or goal lies inside or on an obstacle (h_k <= 0).

    Raises
    ------
    InvalidArgument
        Naming the first such trial, its position and the obstacle.
    """
    for name, pts in (("start", trials.p0), ("goal", trials.goal)):
        h = field_h(pts, scene)
        bad = np.argwhere(h <= 0.0)
        if bad.size:
            i, k = (int(x) for x in bad[0])
            o = scene.obstacles[k]
            raise InvalidArgument(f"trial {i}: {name} {pts[i].tolist()} lies inside obstacle {k} (center={o.center}, "
                                  f"radius={o.radius}); a trial must start and end outside every obstacle")


def draw_field_trials(n: int, seed: int | np.random.SeedSequence, protocol: Protocol, scene: Scene) -> TrialSet:
    """``n`` trials of the protocol's boxes whose start and goal lie outside every obstacle (rejection).

    The three streams of :func:`cbfverify.montecarlo.draw_trials` (of an integer ``seed`` or of a
    ``SeedSequence``) are drawn in rounds of ``n``; the usable draws are kept in draw order until
    there are ``n``. Deterministic in ``seed``.

    Raises
    ------
    InvalidArgument
        If fewer than 1 draw in 100 is usable (the boxes are covered by the obstacles).
    """
    _check_int("n", n, 1)
    rs = _streams(seed)
    keep: list[NDArray[np.float64]] = [np.empty((0, 2))] * 3
    drawn = 0
    while len(keep[0]) < n:
        if drawn >= _MAX_REJECT * n:
            raise InvalidArgument(f"draw_field_trials: only {len(keep[0])} of {drawn} draws start and end outside "
                                  f"every obstacle; the start or goal box is covered by the scene")
        p0 = _uniform(rs[0], protocol.start_box, n)
        v0 = _uniform(rs[1], protocol.velocity_box, n)
        g = _uniform(rs[2], protocol.goal_box, n)
        ok = (field_h(p0, scene) > 0.0).all(axis=1) & (field_h(g, scene) > 0.0).all(axis=1)
        keep = [np.vstack([keep[0], p0[ok]]), np.vstack([keep[1], v0[ok]]), np.vstack([keep[2], g[ok]])]
        drawn += n
    return TrialSet(keep[0][:n].copy(), keep[1][:n].copy(), keep[2][:n].copy(),
                    None if isinstance(seed, np.random.SeedSequence) else seed)


def draw_field_block(block: int, n: int, seed: int, protocol: Protocol, scene: Scene) -> TrialSet:
    """The ``n`` trials of block ``block`` of a run with root ``seed`` (module docstring).

    :func:`draw_field_trials` seeded by the whole ``chunk_seed(seed, "montecarlo-field/trials", block)``
    (its children 0, 1, 2); the returned set carries ``seed``.

    Raises
    ------
    InvalidArgument
        As :func:`draw_field_trials`.
    """
    _check_int("block", block, 0)
    _check_int("seed", seed, 0)
    t = draw_field_trials(n, chunk_seed(seed, _BLOCK_ID, block), protocol, scene)
    return TrialSet(t.p0, t.v0, t.goal, seed)


def draw_chunked_field_trials(n: int, seed: int, protocol: Protocol, scene: Scene, *,
                              chunk_size: int = FIELD_CHUNK) -> TrialSet:
    """All ``n`` trials of a chunked study, block by block (what its chunks draw, concatenated in order).

    The chunked study never calls this (each chunk draws its own block on its worker); it is the
    client-side statement of which trials a seed means, for tests and for rerunning one trial.
    ``chunk_size`` is the study's (the blocks are its chunks).
    """
    _check_int("n", n, 1)
    _check_int("chunk_size", chunk_size, 1)
    blocks = [draw_field_block(b, min(chunk_size, n - start), seed, protocol, scene)
              for b, start in enumerate(range(0, n, chunk_size))]
    return TrialSet(np.vstack([t.p0 for t in blocks]), np.vstack([t.v0 for t in blocks]),
                    np.vstack([t.goal for t in blocks]), seed)
