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


#: The order in which :func:`deferred_interrupts` delivers the signals it held: the terminating
#: one first. Ctrl-C's ``KeyboardInterrupt`` raised first would propagate out of the loop of
#: deliveries, and a SIGTERM held with it would never be delivered (a review saw the process carry
#: on, exit status 0, after a SIGTERM whose disposition was the default, to terminate).
_DELIVERY_ORDER: tuple[signal.Signals, ...] = (signal.SIGTERM, signal.SIGINT)


@contextlib.contextmanager
def deferred_interrupts() -> Iterator[None]:
    """Hold Ctrl-C (SIGINT) and SIGTERM for the duration of the block, then deliver them.

    For a step that must not be split, such as putting several finished files in place
    (:func:`cbfverify.output.staged_dir`): a signal that arrives inside the block is
    recorded, and raised again with :func:`signal.raise_signal` once the previous handlers are
    restored, so it has its usual effect (``KeyboardInterrupt``, the command line's SIGTERM
    handler, or the default: termination) right after the block. The block must be short: it
    cannot be interrupted. Outside the main thread, where Python cannot install handlers, the
    block runs unprotected.

    Every signal held is delivered, each once, SIGTERM before SIGINT (:data:`_DELIVERY_ORDER`),
    whatever the order they arrived in: a SIGTERM at its default disposition ends the process, and
    a handler that raises does not keep the other signal from being delivered. When handlers of
    both raise, the first exception (SIGTERM's) propagates and the second is dropped, as one
    exception can propagate; both handlers have run.

    Whatever must happen before the process may end (removing a temporary directory) belongs
    inside the block: a default-disposition SIGTERM held by it ends the process at the end of
    the block, before any ``finally`` around it.
    """
    pending: list[int] = []

    def hold(signum: int, frame: Any) -> None:
        pending.append(signum)

    previous: dict[int, Any] = {}
    try:
        for sig in _DELIVERY_ORDER:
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
        first: BaseException | None = None
        for signum in (s for s in _DELIVERY_ORDER if s in pending):
            try:
                signal.raise_signal(signum)
            except BaseException as exc:  # noqa: BLE001 -- re-raised below, after the other signal
                if first is None:
                    first = exc
        if first is not None:
            raise first
