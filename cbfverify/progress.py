"""Progress bars (tqdm): on stderr in a terminal, as widgets in a Jupyter notebook, silent otherwise.

``tqdm.auto`` picks the notebook widget when running under an IPython kernel (and
falls back to the text bar when ipywidgets is missing), so that ``verify.run(...)``,
the Monte Carlo and the maps show progress from Python as they do from the shell.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

from tqdm.auto import tqdm

__all__ = ["Bar", "Progress", "in_notebook"]


class Bar:
    """One stage's bar; a no-op when progress is disabled."""

    def __init__(self, bar: tqdm | None) -> None:
        self._bar = bar

    def advance(self, n: int = 1) -> None:
        """Advance by ``n`` units."""
        if self._bar is not None:
            self._bar.update(n)

    def describe(self, text: str) -> None:
        """Show ``text`` after the bar (the item being worked on)."""
        if self._bar is not None:
            self._bar.set_postfix_str(text, refresh=False)


def in_notebook() -> bool:
    """Whether the code runs under a Jupyter (IPython) kernel, where stderr is no terminal but bars show."""
    shell = sys.modules.get("IPython")
    if shell is None:
        return False
    try:
        ip = shell.get_ipython()  # type: ignore[attr-defined]
    except Exception:  # noqa: BLE001 -- any failure means: not a kernel we can draw in
        return False
    return ip is not None and "IPKernelApp" in getattr(ip, "config", {})


@dataclass(frozen=True, slots=True)
class Progress:
    """Factory of per-stage bars. ``enabled=None`` means: if stderr is a terminal or in a notebook."""

    enabled: bool | None = None

    @property
    def active(self) -> bool:
        """Whether bars are drawn."""
        if self.enabled is not None:
            return self.enabled
        isatty = getattr(sys.stderr, "isatty", None)
        return bool(isatty and isatty()) or in_notebook()

    @contextmanager
    def stage(self, name: str, total: int | None = None, unit: str = "it") -> Iterator[Bar]:
        """A bar for one stage of work."""
        if not self.active:
            yield Bar(None)
            return
        bar = tqdm(total=total, desc=name, unit=unit, unit_scale=True, file=sys.stderr, leave=False, dynamic_ncols=True)
        try:
            yield Bar(bar)
        finally:
            bar.close()
