"""Shrinking a failing state to a locally minimal counterexample (hypothesis, then a greedy pass)."""

from __future__ import annotations

import math
import random
from collections.abc import Callable, Sequence

__all__ = ["Shrinker"]


def candidates(x: float, anchor: float) -> list[float]:
    """Simpler replacements for ``x``, simplest first, ``x`` itself last.

    0, the obstacle's coordinate, then ``x`` rounded to 1, 2, ... 17 significant digits.
    """
    out: list[float] = []
    for c in (0.0, anchor):
        if c not in out:
            out.append(c)
    if x != 0.0 and math.isfinite(x):
        for k in range(1, 18):
            c = float(f"{x:.{k - 1}e}")
            if c not in out:
                out.append(c)
            if c == x:
                break
    if x in out:
        out.remove(x)
    out.append(x)
    return out


def complexity(state: Sequence[float]) -> tuple[int, float]:
    """Total significant digits of the shortest repr, then total log-magnitude: smaller is simpler."""
    digits = 0
    mag = 0.0
    for x in state:
        if x != 0.0:
            mant = repr(abs(x)).split("e")[0].replace(".", "").strip("0")
            digits += max(len(mant), 1)
            mag += abs(math.log10(abs(x)))
    return digits, mag


class Shrinker:
    """Shrinks a six-float state ``(px, py, vx, vy, ux, uy)`` on which ``fails`` is true."""

    def __init__(self, fails: Callable[[Sequence[float]], bool], anchor: Sequence[float]) -> None:
        self._fails = fails
        self.anchor = tuple(anchor)
        self.calls = 0

    def fails(self, st: Sequence[float]) -> bool:
        """Whether ``st`` fails (counted in ``calls``)."""
        self.calls += 1
        return self._fails(st)

    def greedy(self, st: Sequence[float]) -> list[float]:
        """Replace one coordinate at a time by its simplest candidate that still fails, to a fixpoint.

        The result is *locally minimal*: no single coordinate can be replaced by a
        simpler candidate of :func:`candidates` and still fail.
        """
        cur = list(st)
        for _ in range(8):  # each pass strictly simplifies or stops; 8 passes is ample
            changed = False
            for i in range(6):
                for c in candidates(cur[i], self.anchor[i])[:-1]:
                    trial = cur.copy()
                    trial[i] = c
                    if self.fails(trial):
                        cur = trial
                        changed = True
                        break
            if not changed:
                break
        return cur

    def hypothesis(self, st: Sequence[float], seed: int, max_examples: int) -> list[float] | None:
        """hypothesis.find over the candidate grid around ``st``: joint moves of several coordinates.

        None where hypothesis finds nothing, or where ``fails`` is not a function of the state
        (hypothesis' ``Flaky``: a filter that answers one state two ways).
        """
        from hypothesis import HealthCheck, Phase, Verbosity, find, settings
        from hypothesis import strategies as hst
        from hypothesis.errors import Flaky, NoSuchExample

        from cbfverify.strategies import pinned_constants

        strat = hst.tuples(*(hst.sampled_from(candidates(st[i], self.anchor[i])) for i in range(6)))
        cfg = settings(database=None, max_examples=max_examples, deadline=None, derandomize=False,
                       phases=[Phase.generate, Phase.shrink], report_multiple_bugs=False, verbosity=Verbosity.quiet,
                       suppress_health_check=list(HealthCheck))
        try:
            with pinned_constants():  # independent of the modules loaded (the user's among them)
                found = find(strat, self.fails, settings=cfg, random=random.Random(seed))
        except NoSuchExample:
            return None
        except Flaky:
            # The filter under test answered one state two ways (a nondeterministic filter):
            # hypothesis cannot shrink that; the greedy pass still can, and the sweep's own
            # recheck reports the filter as batch-dependent.
            return None
        return list(found)

    def shrink(self, st: Sequence[float], seed: int) -> list[float]:
        """Shrink a failing state: hypothesis first, then the greedy polish.

        hypothesis searches and shrinks jointly over the grid around ``st``; the greedy
        pass makes its result locally minimal. The greedy run from ``st`` itself is
        the fallback and the tie-breaker (the simpler of the two wins).
        """
        results = []
        hyp = self.hypothesis(st, seed, max_examples=300)
        if hyp is not None:
            results.append(self.greedy(hyp))
        results.append(self.greedy(st))
        return min(results, key=complexity)  # min is stable: hypothesis' result wins ties
