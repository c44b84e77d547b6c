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
"""

from __future__ import annotations

from typing import Any

__all__ = ["Interrupted"]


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
