"""The verification suite: a registry of checks, each a function returning claim rows.

A check is one function registered in one place, its own module::

    from cbfverify.verify import CheckContext, register_check

    @register_check("my-check", order=300)
    def my_check(ctx: CheckContext) -> list[Claim]:
        rng = ctx.rng("my-check")
        ...  # every row with a kind: Claim(..., kind="universal") (docs/verdicts.md)

:func:`discover` imports every module of :mod:`cbfverify.checks` and of
:mod:`cbfverify.proofs` (the repository's ``proofs/`` folder, installed under that
name), whose import registers their checks.
"""

from __future__ import annotations

import dataclasses
import importlib
import os
import pkgutil
import sys
import time
import traceback
import zlib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cbfverify._version import __version__
from cbfverify.chunks import Executor
from cbfverify.claims import REPORT_KINDS, Claim, Report, merge
from cbfverify.errors import CheckpointError, DistributedError, InvalidArgument, VerificationError
from cbfverify.params import FilterParams, is_table_i
from cbfverify.progress import Progress

__all__ = ["CheckContext", "CheckSpec", "discover", "register_check", "registered_checks", "run"]

#: Default number of states per large sweep (issue: >= 10^7 for thm-II.2 and prop-II.4).
DEFAULT_STATES = 10_000_000
#: The budget under ``--quick`` (CI): enough to exercise every stratum.
QUICK_STATES = 200_000
#: The most states per large sweep a run takes: 1000 x the default, about a day of the two-core
#: machine's sweeps (``--states 1e30`` was accepted and would never end).
MAX_STATES = 10_000_000_000
#: The environment variable that makes an internal error, and a crashed check, print its traceback
#: (``cbfverify --debug`` sets it for the command; re-exported as ``cbfverify.cli.DEBUG_ENV``).
DEBUG_ENV = "CBFVERIFY_DEBUG"
#: A crashed check's error line is cut to this many characters (the traceback has it all).
_ERROR_CHARS = 500


def debug_requested() -> bool:
    """Whether :data:`DEBUG_ENV` asks for tracebacks (set, and neither empty nor ``"0"``)."""
    return os.environ.get(DEBUG_ENV, "") not in ("", "0")


@dataclass(frozen=True, slots=True)
class CheckContext:
    """What every check receives.

    Parameters
    ----------
    seed
        Root seed; :meth:`rng` derives an independent stream per check name.
    states
        The state budget of a large sweep.
    quick
        ``True`` under ``--quick``: checks scale their work down, never skip a proof.
    params
        Filter parameters under test (Table I by default).
    progress
        Progress reporter (stderr bar, or silent).
    executor
        Where chunked checks run (:mod:`cbfverify.chunks`: in process, or on Dask) and where their
        chunks are checkpointed; ``None`` is in process without a checkpoint. Never changes a result.
    """

    seed: int = 0
    states: int = DEFAULT_STATES
    quick: bool = False
    params: FilterParams = field(default_factory=FilterParams)
    progress: Progress = field(default_factory=lambda: Progress(enabled=False))
    executor: Executor | None = None

    def __post_init__(self) -> None:
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise InvalidArgument(f"seed={self.seed!r} must be a non-negative integer")
        if isinstance(self.states, bool) or not isinstance(self.states, int) or self.states < 1:
            raise InvalidArgument(f"states={self.states!r} must be a positive integer")
        if self.states > MAX_STATES:
            raise InvalidArgument(f"states={float(self.states):.3g} is above MAX_STATES = {MAX_STATES:,} "
                                  "(about a day of sweeps on two cores)")

    def rng(self, name: str) -> np.random.Generator:
        """A generator seeded by ``(seed, crc32(name))``.

        The same for the same seed and check, independent of which other checks
        run and in which order.
        """
        return np.random.default_rng([self.seed, zlib.crc32(name.encode())])


CheckFn = Callable[[CheckContext], Sequence[Claim]]


@dataclass(frozen=True, slots=True)
class CheckSpec:
    """A registered check."""

    name: str
    fn: CheckFn
    order: int
    description: str
    needs: tuple[str, ...] = ()
    optional: bool = False


_REGISTRY: dict[str, CheckSpec] = {}


def register_check(name: str, *, order: int = 500, needs: Sequence[str] = (),
                   optional: bool = False) -> Callable[[CheckFn], CheckFn]:
    """Register ``fn`` as check ``name``; checks run by ascending ``order``, then name.

    ``needs`` names the checks whose rows complete some of this check's rows (rows that
    share an id are combined into one verdict, :func:`cbfverify.claims.merge`): selecting
    this check alone with ``--check`` runs them too (see :func:`run`), so that a verdict
    never depends silently on which checks ran.

    ``optional=True`` registers an opt-in check (e.g. the minutes-long ``stability``): it runs
    only when named in ``select``, and ``--list`` marks it.
    """
    if isinstance(needs, str):
        raise InvalidArgument(f"needs={needs!r} must be a sequence of check names, not a string")

    def deco(fn: CheckFn) -> CheckFn:
        if name in _REGISTRY and _REGISTRY[name].fn is not fn:
            existing = _REGISTRY[name].fn
            if (existing.__module__, existing.__qualname__) != (fn.__module__, fn.__qualname__):
                raise InvalidArgument(f"check {name!r} is registered twice")
        doc = (fn.__doc__ or "").strip().splitlines()
        desc = (doc[0] if doc else "")
        _REGISTRY[name] = CheckSpec(name, fn, order, ("(opt-in) " if optional else "") + desc, tuple(needs),
                                    optional)
        return fn

    return deco


def _iter_modules(package: str) -> Iterator[str]:
    try:
        pkg = importlib.import_module(package)
    except ModuleNotFoundError as err:
        if err.name == package:
            # Both packages ship with cbfverify: a missing one is a broken install, and a
            # suite that silently skipped the proofs would report too little.
            raise VerificationError(f"{package} is not importable: reinstall cbfverify "
                                    "(.venv/bin/pip install -e .)") from err
        raise
    for info in sorted(pkgutil.iter_modules(pkg.__path__), key=lambda m: m.name):
        if not info.name.startswith("_"):
            yield f"{package}.{info.name}"


def discover() -> None:
    """Import every check module (idempotent)."""
    for package in ("cbfverify.checks", "cbfverify.proofs"):
        for mod in _iter_modules(package):
            importlib.import_module(mod)


def registered_checks() -> list[CheckSpec]:
    """Every registered check, in run order."""
    discover()
    return sorted(_REGISTRY.values(), key=lambda s: (s.order, s.name))


def _with_needs(specs: Sequence[CheckSpec], selected: Sequence[CheckSpec]) -> tuple[list[CheckSpec], dict[str, str]]:
    """``selected`` closed under ``needs`` (in run order), and why each added check was added."""
    by_name = {s.name: s for s in specs}
    chosen = {s.name for s in selected}
    added: dict[str, str] = {}
    todo = list(selected)
    while todo:
        spec = todo.pop()
        for dep in spec.needs:
            if dep not in by_name:
                raise InvalidArgument(f"check {spec.name!r} needs {dep!r}, which is not registered")
            if dep not in chosen:
                chosen.add(dep)
                added[dep] = spec.name
                todo.append(by_name[dep])
    return [s for s in specs if s.name in chosen], added


def _build_info() -> dict[str, Any]:
    # Which compiled code produced this report (issue 20 item 4); called after the checks,
    # so that the canaries of every kernel they used have run.
    from cbfverify._cache import build_info

    return dict(build_info())


def run(ctx: CheckContext, *, select: Sequence[str] | None = None, dependencies: bool = True) -> Report:
    """Run the registered checks (or those named in ``select``) and collect a report.

    A check that raises is recorded in ``Report.errors`` (with its traceback's last
    line) rather than aborting the run; such a run is not ``toolkit_ok``. So is a check
    that returns a row without a kind (``kind=""``): every row of the report has one of
    :data:`cbfverify.claims.REPORT_KINDS`.

    With ``select``, the checks they need (:func:`register_check`'s ``needs``) run too
    (``dependencies=True``), and of those only the rows sharing an id with a selected
    check's row are kept: ``--check proofs-invariance`` gives ``remark-IV.2`` the verdict of
    the full run. ``meta["dependencies"]`` names them. ``dependencies=False`` skips them;
    each selected row whose id a skipped check would have completed then says so in its
    evidence and ``meta["waiting_for"]`` lists them (the verdict is partial, and marked).

    Ctrl-C (``KeyboardInterrupt``) stops the run after the current check: the report holds
    the rows that finished, with ``interrupted=True``.

    Raises
    ------
    InvalidArgument
        ``select`` names an unknown check, or one check more than once.
    """
    t_start = time.perf_counter()
    specs = registered_checks()
    added: dict[str, str] = {}
    skipped: dict[str, str] = {}
    if select:
        names = {s.name for s in specs}
        unknown = [n for n in select if n not in names]
        if unknown:
            raise InvalidArgument(f"unknown checks {unknown}; known: {sorted(names)}")
        twice = sorted({n for n in select if list(select).count(n) > 1})
        if twice:  # as the CLI refuses it: a name twice is a slip, not a request to run it twice
            raise InvalidArgument(f"select={list(select)!r} names {', '.join(twice)} more than once")
        chosen = [s for s in specs if s.name in select]
        if dependencies:
            run_specs, added = _with_needs(specs, chosen)
        else:
            run_specs = chosen
            skipped = {d: s.name for s in chosen for d in s.needs if d not in select}
    else:
        run_specs = [s for s in specs if not s.optional]
    groups: list[list[Claim]] = []
    dep_groups: list[list[Claim]] = []
    errors: list[str] = []
    finished: set[str] = set()
    interrupted = False
    # The KeyboardInterrupt handler spans the whole loop, not only the check: a signal arriving
    # between two checks (the bar's update, the bookkeeping) must keep the finished rows too.
    try:
        with ctx.progress.stage("checks", total=len(run_specs)) as bar:
            for spec in run_specs:
                bar.describe(spec.name)
                t0 = time.perf_counter()
                try:
                    claims = _with_kinds(spec.name, spec.fn(ctx))
                except (CheckpointError, DistributedError):
                    raise  # a refused checkpoint or an unreachable scheduler is the user's input: exit 2
                except Exception as err:  # a crashed check is reported, not fatal
                    last = traceback.format_exception_only(type(err), err)[-1].strip()
                    if len(last) > _ERROR_CHARS:  # a hypothesis strategy's repr can run to kilobytes
                        last = last[:_ERROR_CHARS] + "..."
                    errors.append(f"{spec.name}: {last}")
                    if debug_requested():
                        print(f"cbfverify verify: check {spec.name} crashed:", file=sys.stderr)
                        traceback.print_exception(err, file=sys.stderr)
                    claims = []
                dt = (time.perf_counter() - t0) / max(len(claims), 1)
                rows = [c.with_seconds(round(dt, 3)) for c in claims]
                (dep_groups if spec.name in added else groups).append(rows)
                finished.add(spec.name)
                bar.advance()
    except KeyboardInterrupt:
        interrupted = True
    # A dependency contributes only the rows it completes.
    ids = {c.id for g in groups for c in g}
    groups += [[c for c in g if c.id in ids] for g in dep_groups]
    merged, problems = merge(groups)
    meta: dict[str, Any] = {}
    if added:
        meta["dependencies"] = ", ".join(f"{d} (needed by {s})" for d, s in added.items())
    # Checks a row waits for: skipped by the selection (not run), or cut off by an interrupt (a
    # review: an interrupted run made remark-IV.2 inconclusive without saying it waited).
    missing = {d: "not run" for d in skipped}
    if interrupted:
        missing.update({sp.name: "interrupted before it finished" for sp in run_specs if sp.name not in finished})
    if missing:
        meta["waiting_for"] = ", ".join(
            f"{d} ({'needed by ' + skipped[d] + ', ' if d in skipped else ''}{why})" for d, why in missing.items())
        merged = tuple(_waiting(c, missing) for c in merged)
    # The parameters the rows were computed under (a review: the report never said), and a
    # warning where they are not Table I's, the setting of the paper's numeric claims.
    meta["params"] = ctx.params.to_dict()
    if not is_table_i(ctx.params):
        meta["not_table_i"] = ("these are not the paper's Table I parameters: table-II and intervention-1.21 are "
                               "not judged, fig-1 and fig-3 judge the filter's part alone where the PD run misses "
                               "the obstacle (docs/verdicts.md)")
    meta["kernel_cache"] = _build_info()
    return Report(version=__version__, seed=ctx.seed, claims=merged, quick=ctx.quick,
                  errors=tuple(errors) + problems, interrupted=interrupted, meta=meta,
                  seconds=round(time.perf_counter() - t_start, 3))


def _with_kinds(name: str, claims: Sequence[Claim]) -> list[Claim]:
    """``claims`` as a list, if every row has one of :data:`~cbfverify.claims.REPORT_KINDS`.

    The kind decides how a row is judged and combined (docs/verdicts.md: an ``existence``
    search is never negative evidence), so a row without one cannot be judged.

    Raises
    ------
    VerificationError
        A row's kind is ``""`` (unspecified): :func:`run` records it as the check's error,
        like a crash, and the report is not ``toolkit_ok``.
    """
    rows = list(claims)
    bare = [c.id for c in rows if c.kind not in REPORT_KINDS]
    if bare:
        raise VerificationError(f"check {name!r} returned rows without a kind ({', '.join(bare[:5])}"
                                f"{', ...' if len(bare) > 5 else ''}): every row of verify needs one of "
                                f"{', '.join(REPORT_KINDS)} (docs/verdicts.md)")
    return rows


def _waiting(c: Claim, missing: dict[str, str]) -> Claim:
    """Mark a row that a missing dependency would have completed (declared in its ``details["needs"]``).

    ``missing`` maps a check to why it is missing: ``"not run"`` (the selection skipped it) or
    ``"interrupted before it finished"``.
    """
    needs = [d for d in c.details.get("needs", ()) if d in missing]
    if not needs:
        return c
    why = "; ".join(f"{d}, {missing[d]}" for d in needs)
    return dataclasses.replace(c, evidence=c.evidence + f" (partial: waits for check {why})")
