"""The rows of the table: controllers ``(p, v, u_nom, params) -> u`` (Section V-C)."""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cbfverify.errors import InvalidArgument
from cbfverify.filters import safety_filter, saturate
from cbfverify.params import FilterParams, resolve_params

__all__ = ["Row", "default_rows", "sampled_data_row", "saturated_pd"]


Filter = Callable[..., NDArray[np.float64]]


def saturated_pd(p: Any, v: Any, u_nom: Any, params: FilterParams | None = None) -> NDArray[np.float64]:
    """The paper's baseline row "Saturated PD (No CBF)": saturation (13) only.

    Has the call signature of :func:`cbfverify.safety_filter` so that it is one more row.
    """
    params = resolve_params(params)
    return saturate(u_nom, params.u_max)


@dataclass(frozen=True, slots=True)
class Row:
    """A row of the table: a name and a controller ``(p, v, u_nom, params) -> u``.

    ``attribute``: run the failure attribution on this row's collisions (meaningful for
    controllers with a continuous-time counterpart, i.e. the paper's filter).
    """

    name: str
    fn: Filter
    attribute: bool = False

    def __post_init__(self) -> None:
        if not self.name or not callable(self.fn):
            raise InvalidArgument(f"Row needs a non-empty name and a callable, got {self.name!r}, {self.fn!r}")


# Kernel mode of the built-in rows (bit-identical to calling them on batches).
_MODES: dict[Any, int] = {saturated_pd: 0, safety_filter: 1}


def default_rows() -> tuple[Row, ...]:
    """The paper's two rows: ``nominal`` (saturated PD, no CBF) and ``filter`` (saturate + CBF)."""
    return (Row("nominal", saturated_pd), Row("filter", safety_filter, attribute=True))


def sampled_data_row(dt: float, method: str = "exact") -> Row | None:
    """The sampled-data-safe filter of :mod:`cbfverify.sampled_data` at period ``dt`` as a row, or ``None`` if absent.

    ``method`` is the filter's margin method (:data:`cbfverify.sampled_data.MARGINS`; default
    ``"exact"``, the exact ECBF margin). The row's function is a partial naming ``dt`` and
    ``method``, so both are part of a checkpoint's key (:func:`cbfverify.chunks.callable_key`).

    Raises
    ------
    cbfverify.errors.InvalidArgument
        For a method :func:`cbfverify.sampled_data.sampled_data_filter` does not know.
    """
    try:
        from cbfverify.sampled_data import (  # type: ignore[import-not-found,unused-ignore]
            check_method,
            sampled_data_filter,
        )
    except ImportError:
        return None
    return Row("sampled-data", functools.partial(sampled_data_filter, dt=dt, method=check_method(method)))
