"""Ctrl-C and SIGTERM: how a long run stops promptly and keeps what finished.

Two parts, used by every long-running command:

* **Prompt delivery.** Python runs a signal handler (Ctrl-C's ``KeyboardInterrupt``,
  the command line's SIGTERM handler) only between two bytecodes, never inside a
  compiled numba or C call. So long compiled loops are called in blocks sized to take
  milliseconds (:data:`cbfverify.montecarlo.simulate._CALL_BUDGET`), and the stop is
  seen within one block. The blocks never change a result: each trial or state is
  computed by the same operations in the same order, whatever the blocks.
* **Partial results.** A library function whose finished work is meaningful on its own
  (the Monte Carlo rows and readings, the benchmark's methods) raises
  :class:`Interrupted`, a ``KeyboardInterrupt`` that carries that work in ``partial``
  (marked ``interrupted=True``). A caller that does not look for it stops as on any
  Ctrl-C; the command line catches it and writes the partial report, marked
  ``"interrupted": true``, to the requested outputs (atomically), then exits 130.

:func:`deferred_interrupts` holds the two signals over a step that must not be split (a
command putting its several output files in place), and delivers them after it.
"""

from __future__ import annotations

import contextlib
import signal
from collections.abc import Iterator
from typing import Any

__all__ = ["Interrupted", "deferred_interrupts"]


class Interrupted(KeyboardInterrupt):
    """Ctrl-C or SIGTERM stopped a run; ``partial`` holds the work that finished.

    Parameters
    ----------
    partial
        What finished, in the function's own result type (documented by each function
        that raises this), marked ``interrupted=True``.
    message
        What finished, in words (``"interrupted after 1 of 2 rows"``).
    """

    def __init__(self, partial: Any, message: str = "interrupted") -> None:
        super().__init__(message)
        self.partial = partial


@contextlib.contextmanager
def deferred_interrupts() -> Iterator[None]:
    """Hold Ctrl-C (SIGINT) and SIGTERM for the duration of the block, then deliver them.

    For a step that must not be split, such as putting several finished files in place
    (:func:`cbfverify.output.staged_dir`): a signal that arrives inside the block is
    recorded, and raised again with :func:`signal.raise_signal` once the previous handlers are
    restored, so it has its usual effect (``KeyboardInterrupt``, the command line's SIGTERM
    handler) right after the block. The block must be short: it cannot be interrupted.
    Outside the main thread, where Python cannot install handlers, the block runs unprotected.
    """
    pending: list[int] = []

    def hold(signum: int, frame: Any) -> None:
        pending.append(signum)

    previous: dict[int, Any] = {}
    try:
        for sig in (signal.SIGINT, signal.SIGTERM):
            old = signal.getsignal(sig)
            if old is None:  # a handler installed from C: it could not be put back, so it is left alone
                continue
            signal.signal(sig, hold)
            previous[sig] = old
    except ValueError:  # not the main thread
        for held, handler in previous.items():
            signal.signal(held, handler)
        yield
        return
    try:
        yield
    finally:
        for held, handler in previous.items():
            signal.signal(held, handler)
        for signum in dict.fromkeys(pending):
            signal.raise_signal(signum)
