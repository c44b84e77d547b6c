"""``--scheduler``, ``--workers``, ``--checkpoint``: the options of every command that runs chunked work."""

from __future__ import annotations

import argparse
import logging
import sys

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


def executor_from(args: argparse.Namespace) -> Executor:
    """The executor the options name (raises :class:`cbfverify.errors.DistributedError` -> exit 2)."""
    if args.scheduler is not None and not debug_requested():
        # A scheduler lost mid-run is one line of ours (exit 2); Dask's client would log its own
        # traceback of the lost connection first. With --debug it does.
        logging.getLogger("distributed").setLevel(logging.CRITICAL)
    ex = make_executor(args.scheduler, args.workers, checkpoint=args.checkpoint)
    if args.scheduler is not None:
        print(f"running chunks on {ex.describe()}", file=sys.stderr)
    return ex


def report_reuse(ex: Executor, command: str) -> int | None:
    """Say on stderr how many chunks a resumed run took from its checkpoint; 2 if a run was refused.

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
    parts = ", ".join(f"{k} {r}/{t}" for k, (r, t) in ck.reused.items() if r)
    print(f"checkpoint {ck.root}: reused {reused} of {total} chunks" + (f" ({parts})" if parts else ""),
          file=sys.stderr)
    return status
