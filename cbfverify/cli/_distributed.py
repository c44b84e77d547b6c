"""``--scheduler``, ``--workers``, ``--checkpoint``: the options of every command that runs chunked work."""

from __future__ import annotations

import argparse
import contextlib
import logging
import sys
from collections.abc import Callable

from cbfverify.chunks import Executor, check_executor_options, make_executor
from cbfverify.cli._common import path_text, positive_int
from cbfverify.verify import debug_requested


def add_distributed_options(parser: argparse.ArgumentParser) -> None:
    """The option group of :mod:`cbfverify.chunks` (results never depend on it)."""
    g = parser.add_argument_group("distributed execution (the results are identical whatever runs them)")
    g.add_argument("--scheduler", metavar="WHERE", default=None,
                   help="run the chunks on Dask: 'dask-local' starts a LocalCluster on this machine, "
                   "tcp://HOST:PORT connects to a running `dask scheduler` (default: in process; "
                   "needs pip install -e '.[dask]')")
    g.add_argument("--workers", type=positive_int, default=None,
                   help="worker processes of dask-local (default 2); with tcp://, wait for this many workers")
    g.add_argument("--checkpoint", metavar="DIR", type=path_text, default=None,
                   help="store every finished chunk in DIR and reuse the ones already there (resume)")


def check_distributed_options(args: argparse.Namespace) -> None:
    """The options' own errors (exit 2), before a command creates its outputs (``chunks.check_executor_options``)."""
    check_executor_options(args.scheduler, args.workers, args.checkpoint)


def quiet_dask_logs() -> Callable[[], None]:
    """Set Dask's loggers to CRITICAL; return the function that puts their levels back.

    Every ``distributed`` logger with a level of its own is set, not only the parent: Dask's
    configuration gives ``distributed.client`` (and others) their own levels, so setting the parent
    alone left the client's ~30-line ERROR traceback of a lost scheduler in front of our one line.
    ``distributed`` is imported first (if installed), since its import configures those loggers.
    """
    with contextlib.suppress(ImportError):
        import distributed  # noqa: F401
    loggers = [logging.getLogger("distributed")]
    loggers += [lg for name, lg in logging.root.manager.loggerDict.items()
                if name.startswith("distributed.") and isinstance(lg, logging.Logger) and lg.level != logging.NOTSET]
    saved = [(lg, lg.level) for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.CRITICAL)

    def restore() -> None:
        for lg, level in saved:
            lg.setLevel(level)

    return restore


def executor_from(args: argparse.Namespace) -> Executor:
    """The executor the options name (raises :class:`cbfverify.errors.DistributedError` -> exit 2)."""
    restore = None
    if args.scheduler is not None and not debug_requested():
        # A scheduler lost mid-run is one line of ours (exit 2); Dask's client would log its own
        # traceback of the lost connection first. With --debug it does. Restored when the run's
        # `with` block ends (Executor.on_exit), after the client is closed.
        restore = quiet_dask_logs()
    try:
        ex = make_executor(args.scheduler, args.workers, checkpoint=args.checkpoint)
    except BaseException:
        if restore is not None:
            restore()
        raise
    if restore is not None:
        ex.on_exit.append(restore)
    if args.scheduler is not None:
        print(f"running chunks on {ex.describe()}", file=sys.stderr)
    return ex


def report_reuse(ex: Executor, command: str) -> int | None:
    """Say on stderr how many chunks a resumed run took from its checkpoint (or that it is new); 2 if refused.

    A refused checkpoint or an unusable scheduler inside a check is the user's to fix (exit 2),
    not a crash of the check, though ``verify.run`` records it as one.
    """
    for msg in dict.fromkeys(ex.failures):
        print(f"cbfverify {command}: error: {msg}", file=sys.stderr)
    status = 2 if ex.failures else None
    ck = ex.checkpoint
    if ck is None or not ck.reused:
        return status
    reused = sum(r for r, _ in ck.reused.values())
    total = sum(t for _, t in ck.reused.values())
    if not reused:  # "reused 0 of 12" read as a resume
        print(f"checkpoint {ck.root}: new, {total} chunk{'s' if total != 1 else ''}", file=sys.stderr)
        return status
    parts = ", ".join(f"{k} {r}/{t}" for k, (r, t) in ck.reused.items() if r)
    print(f"checkpoint {ck.root}: reused {reused} of {total} chunks" + (f" ({parts})" if parts else ""),
          file=sys.stderr)
    return status
