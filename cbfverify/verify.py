"""The verification suite: a registry of checks, each a function returning claim rows.

A check is one function registered in one place, its own module::

    from cbfverify.verify import CheckContext, register_check

    @register_check("my-check", order=300)
    def my_check(ctx: CheckContext) -> list[Claim]:
        rng = ctx.rng("my-check")
        ...

:func:`discover` imports every module of :mod:`cbfverify.checks` and of the
top-level :mod:`proofs` package, whose import registers their checks.
"""

from __future__ import annotations

import importlib
import pkgutil
import time
import traceback
import zlib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np

from cbfverify._version import __version__
from cbfverify.chunks import Executor
from cbfverify.claims import Claim, Report, merge
from cbfverify.errors import InvalidArgument
from cbfverify.params import FilterParams
from cbfverify.progress import Progress

__all__ = ["CheckContext", "CheckSpec", "discover", "register_check", "registered_checks", "run"]

#: Default number of states per large sweep (issue: >= 10^7 for thm-II.2 and prop-II.4).
DEFAULT_STATES = 10_000_000
#: The budget under ``--quick`` (CI): enough to exercise every stratum.
QUICK_STATES = 200_000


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


_REGISTRY: dict[str, CheckSpec] = {}


def register_check(name: str, *, order: int = 500) -> Callable[[CheckFn], CheckFn]:
    """Register ``fn`` as check ``name``; checks run by ascending ``order``, then name."""

    def deco(fn: CheckFn) -> CheckFn:
        if name in _REGISTRY and _REGISTRY[name].fn is not fn:
            existing = _REGISTRY[name].fn
            if (existing.__module__, existing.__qualname__) != (fn.__module__, fn.__qualname__):
                raise InvalidArgument(f"check {name!r} is registered twice")
        doc = (fn.__doc__ or "").strip().splitlines()
        _REGISTRY[name] = CheckSpec(name, fn, order, doc[0] if doc else "")
        return fn

    return deco


def _iter_modules(package: str) -> Iterator[str]:
    try:
        pkg = importlib.import_module(package)
    except ModuleNotFoundError as err:
        if err.name == package:
            return
        raise
    for info in sorted(pkgutil.iter_modules(pkg.__path__), key=lambda m: m.name):
        if not info.name.startswith("_"):
            yield f"{package}.{info.name}"


def discover() -> None:
    """Import every check module (idempotent)."""
    for package in ("cbfverify.checks", "proofs"):
        for mod in _iter_modules(package):
            importlib.import_module(mod)


def registered_checks() -> list[CheckSpec]:
    """Every registered check, in run order."""
    discover()
    return sorted(_REGISTRY.values(), key=lambda s: (s.order, s.name))


def run(ctx: CheckContext, *, select: Sequence[str] | None = None) -> Report:
    """Run the registered checks (or those named in ``select``) and collect a report.

    A check that raises is recorded in ``Report.errors`` (with its traceback's last
    line) rather than aborting the run; such a run is not ``toolkit_ok``.
    """
    specs = registered_checks()
    if select:
        names = {s.name for s in specs}
        unknown = [n for n in select if n not in names]
        if unknown:
            raise InvalidArgument(f"unknown checks {unknown}; known: {sorted(names)}")
        specs = [s for s in specs if s.name in select]
    groups: list[list[Claim]] = []
    errors: list[str] = []
    with ctx.progress.stage("checks", total=len(specs)) as bar:
        for spec in specs:
            bar.describe(spec.name)
            t0 = time.perf_counter()
            try:
                claims = list(spec.fn(ctx))
            except Exception as err:  # a crashed check is reported, not fatal
                last = traceback.format_exception_only(type(err), err)[-1].strip()
                errors.append(f"{spec.name}: {last}")
                claims = []
            dt = (time.perf_counter() - t0) / max(len(claims), 1)
            groups.append([c.with_seconds(round(dt, 3)) for c in claims])
            bar.advance()
    merged, problems = merge(groups)
    return Report(version=__version__, seed=ctx.seed, claims=merged, quick=ctx.quick,
                  errors=tuple(errors) + problems)
