"""The whole study behind ``cbfverify montecarlo`` (:func:`run_study`)."""

from __future__ import annotations

from collections.abc import Sequence

from cbfverify.chunks import Executor
from cbfverify.errors import InvalidArgument
from cbfverify.montecarlo.experiment import Experiment, ReadingResult, protocol_variants, run_readings
from cbfverify.montecarlo.limits import check_protocol
from cbfverify.montecarlo.protocol import TRIAL_CHUNK, Protocol, TrialPlan
from cbfverify.montecarlo.rows import Row, default_rows
from cbfverify.montecarlo.simulate import _min_h
from cbfverify.progress import Progress

__all__ = ["run_study"]


def run_study(n: int, seed: int, protocol: Protocol | None = None, *, readings: str = "one",
              extra_rows: Sequence[Row] = (), attribution: bool = True,
              progress: Progress | None = None, executor: Executor | None = None, per_trial: bool = False,
              chunk: int = TRIAL_CHUNK) -> tuple[Experiment, list[ReadingResult]]:
    """The whole study behind ``cbfverify montecarlo``: the experiment under ``protocol`` and its readings.

    Parameters
    ----------
    n, seed
        Trials per reading and the root seed of the :class:`TrialPlan` (the same trials for every
        reading that shares a goal box, the same starts and velocities for all).
    protocol
        The reading whose experiment is returned in full (rates, attribution, CSV).
    readings
        ``"none"`` (only ``protocol``), ``"one"`` (each open choice changed one at a time) or
        ``"full"`` (every combination); see :func:`protocol_variants`.
    extra_rows
        Further rows (same signature as :func:`cbfverify.safety_filter`), run under ``protocol`` only.
    attribution
        Attribute the filter's collisions under ``protocol``.
    executor
        Where the rows' chunks of trials run (:mod:`cbfverify.chunks`); the results do not depend on it.
    per_trial
        Keep every trial's outcome under ``protocol`` (for :func:`write_csv`; memory O(n)).
    chunk
        Trials per chunk (:data:`TRIAL_CHUNK`): part of the trials' definition, as the seed is.

    Raises
    ------
    InvalidArgument
        Before any work, a protocol outside the simulation's range
        (:func:`cbfverify.montecarlo.limits.check_protocol`); after a row, one whose closed loop
        left float64 (:func:`~cbfverify.montecarlo.limits.check_finite_rows`).
    cbfverify.interrupts.Interrupted
        On Ctrl-C or SIGTERM; ``partial`` is ``(experiment, readings)`` with what finished
        (:func:`run_readings`), ``experiment.interrupted`` true.
    """
    protocol = Protocol() if protocol is None else protocol
    # Before any work: parameters outside the simulation's float64 range or the attribution's budget.
    check_protocol(protocol, attribution=attribution)
    if readings not in ("none", "one", "full"):
        raise InvalidArgument(f"readings={readings!r} must be 'none', 'one' or 'full'")
    try:
        _min_h()
        have_between = True
    except InvalidArgument:
        have_between = False
    if readings == "none":
        variants = [protocol]
    else:
        variants = protocol_variants(protocol, full=readings == "full", intersample=have_between)
    rows = (*default_rows(), *extra_rows)
    return run_readings(TrialPlan(n, seed, chunk), variants, rows=rows, progress=progress,
                        attribution_for_base=attribution, executor=executor, per_trial=per_trial)
