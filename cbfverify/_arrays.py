"""Validation and broadcasting of the ``(..., 2)`` float arrays every API function takes."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from cbfverify.errors import InvalidShape, NonFiniteInput

FloatArray = NDArray[np.float64]


def as_vectors(name: str, value: Any, *, check_finite: bool = True) -> FloatArray:
    """``value`` as a float64 array whose last axis has length 2, all finite.

    Raises
    ------
    InvalidShape
        If the last axis does not have length 2 (or the value is not numeric).
    NonFiniteInput
        If any entry is NaN or infinite.
    """
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise InvalidShape(f"{name} must be a float array with last axis of length 2, got {value!r}") from err
    if arr.ndim == 0 or arr.shape[-1] != 2:
        raise InvalidShape(f"{name} must have a last axis of length 2, got shape {arr.shape}")
    if check_finite and not np.isfinite(arr).all():
        raise NonFiniteInput(f"{name} contains NaN or infinite values")
    return arr


def broadcast_vectors(*, check_finite: bool = True, **named: Any) -> tuple[tuple[int, ...], list[FloatArray]]:
    """Validate each argument and broadcast them over their leading axes.

    Returns the common leading shape and each argument as a C-contiguous
    ``(N, 2)`` array (a copy only where broadcasting or layout demands one).
    With ``check_finite=False`` the caller promises to call :func:`require_finite`
    on every state its kernel flagged (the kernels flag every non-finite input),
    which moves an O(N) pass over the inputs out of the hot path.
    """
    arrays = [as_vectors(k, v, check_finite=check_finite) for k, v in named.items()]
    shape = arrays[0].shape
    if all(a.shape == shape and a.flags.c_contiguous for a in arrays):
        # Fast path, the common case of same-shape contiguous batches: the general
        # path below returns the same read-only views, at ~15 us more per call
        # (np.broadcast_shapes and np.broadcast_to), which is 15 ns/state at N = 1000.
        flat = [a.reshape(-1, 2) for a in arrays]
        for a in flat:
            a.setflags(write=False)
        return shape[:-1], flat
    try:
        lead = np.broadcast_shapes(*(a.shape[:-1] for a in arrays))
    except ValueError as err:
        shapes = ", ".join(f"{k}{a.shape}" for k, a in zip(named, arrays, strict=True))
        raise InvalidShape(f"leading axes do not broadcast: {shapes}") from err
    flat = [np.ascontiguousarray(np.broadcast_to(a, (*lead, 2))).reshape(-1, 2) for a in arrays]
    return lead, flat


def require_finite(rows: NDArray[np.intp], **named: FloatArray) -> None:
    """Raise :class:`NonFiniteInput` naming the first argument non-finite in ``rows``.

    Called with the states a kernel flagged; every state with a NaN or infinite input
    is among them, so this decides finiteness for the whole batch.
    """
    for name, arr in named.items():
        if not np.isfinite(arr[rows]).all():
            raise NonFiniteInput(f"{name} contains NaN or infinite values")
