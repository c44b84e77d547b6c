"""Statistics of the table: collision rates with Wilson intervals and the mean intervention."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import stats

from cbfverify.errors import InvalidArgument
from cbfverify.montecarlo.simulate import RowResult

__all__ = ["INTERVENTION_READINGS", "MeanSummary", "RateSummary", "mean_intervention", "rate", "wilson_interval"]


#: Mean-intervention readings: (reference command, steps averaged over).
#: ``nominal``: :math:`\\|u - u_{nom}\\|`; ``saturated``: :math:`\\|u - \\tilde u\\|`. ``all``: every step of
#: every successful (non-colliding) trial; ``active``: only the steps where the filter changed
#: :math:`\\tilde u` (pooled over successful trials).
INTERVENTION_READINGS: tuple[tuple[str, str], ...] = (
    ("nominal", "all"), ("nominal", "active"), ("saturated", "all"), ("saturated", "active"),
)


@dataclass(frozen=True, slots=True)
class RateSummary:
    """A collision count with its 95% Wilson interval."""

    collisions: int
    trials: int
    rate: float
    ci95: tuple[float, float]

    def contains(self, value: float, decimals: int | None = None) -> bool:
        """Whether ``value`` (printed with ``decimals`` decimals, i.e. +-0.5 10^-decimals) meets the interval."""
        half = 0.0 if decimals is None else 0.5 * 10.0 ** (-decimals)
        return self.ci95[0] <= value + half and value - half <= self.ci95[1]

    def to_dict(self) -> dict[str, Any]:
        """``{"collisions", "rate", "ci95", "trials"}``."""
        return {"collisions": self.collisions, "rate": self.rate, "ci95": list(self.ci95), "trials": self.trials}


def wilson_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    r"""Wilson score interval for a binomial proportion ``k / n`` (no continuity correction).

    .. math::
        \frac{\hat p + z^2/2n \pm z\sqrt{\hat p(1-\hat p)/n + z^2/4n^2}}{1 + z^2/n}

    Computed by ``scipy.stats.binomtest(k, n).proportion_ci(method="wilson")``.
    """
    if n < 1 or not 0 <= k <= n:
        raise InvalidArgument(f"need 0 <= k <= n and n >= 1, got k={k!r}, n={n!r}")
    ci = stats.binomtest(int(k), int(n)).proportion_ci(confidence_level=confidence, method="wilson")
    return (float(ci.low), float(ci.high))


def rate(result: RowResult) -> RateSummary:
    """Collision count, rate and 95% Wilson interval of one row."""
    k = int(np.count_nonzero(result.collided))
    n = len(result)
    return RateSummary(k, n, k / n, wilson_interval(k, n))


@dataclass(frozen=True, slots=True)
class MeanSummary:
    """A mean with a 95% interval (Student t over trials, or the delta method for a ratio)."""

    reading: str
    mean: float
    ci95: tuple[float, float]
    trials: int
    steps: int

    def contains(self, value: float, decimals: int | None = None) -> bool:
        """Whether ``value`` printed with ``decimals`` decimals is compatible with the interval."""
        half = 0.0 if decimals is None else 0.5 * 10.0 ** (-decimals)
        return self.ci95[0] <= value + half and value - half <= self.ci95[1]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary."""
        return {"reading": self.reading, "mean": self.mean, "ci95": list(self.ci95), "trials": self.trials,
                "steps": self.steps}


def mean_intervention(result: RowResult, reference: str = "nominal", steps: str = "all",
                      n_steps: int | None = None) -> MeanSummary:
    r"""Mean intervention magnitude over the successful (non-colliding) trials of one row.

    ``reference``: ``nominal`` for :math:`\|u - u_{nom}\|`, ``saturated`` for :math:`\|u - \tilde u\|`.
    ``steps``: ``all`` averages over every step of every successful trial (all trials have the
    same number of steps, so this is the mean of the per-trial means; 95% Student t interval
    over trials, which are independent); ``active`` pools the steps where the filter changed
    :math:`\tilde u` (a ratio of two trial-level sums; 95% interval by the delta method).
    """
    if reference not in ("nominal", "saturated") or steps not in ("all", "active"):
        raise InvalidArgument(f"reading ({reference!r}, {steps!r}) must be in {INTERVENTION_READINGS}")
    ok = ~result.collided
    m = int(np.count_nonzero(ok))
    name = f"{reference}/{steps}"
    if m < 2:
        return MeanSummary(name, math.nan, (math.nan, math.nan), m, 0)
    z975 = float(stats.norm.ppf(0.975))
    if steps == "all":
        x = (result.int_nominal if reference == "nominal" else result.int_saturated)[ok]
        mean = float(x.mean())
        se = float(x.std(ddof=1)) / math.sqrt(m)
        t = float(stats.t.ppf(0.975, m - 1))
        nst = m * (n_steps or 0)
        return MeanSummary(name, mean, (mean - t * se, mean + t * se), m, nst)
    s = (result.active_nominal if reference == "nominal" else result.active_saturated)[ok]
    c = result.active_steps[ok].astype(np.float64)
    if c.sum() == 0:
        return MeanSummary(name, math.nan, (math.nan, math.nan), m, 0)
    ratio = float(s.sum() / c.sum())
    # Delta method for a ratio of means: Var(R) ~ Var(s - R c) / (m cbar^2).
    resid = s - ratio * c
    se = float(resid.std(ddof=1)) / (math.sqrt(m) * float(c.mean()))
    return MeanSummary(name, ratio, (ratio - z975 * se, ratio + z975 * se), m, int(c.sum()))
