"""Validation and broadcasting of the ``(..., 2)`` float arrays every API function takes."""

from __future__ import annotations

import math
import numbers
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cbfverify.errors import InvalidArgument, InvalidShape, InvalidType, NonFiniteInput

FloatArray = NDArray[np.float64]


def as_vectors(name: str, value: Any, *, check_finite: bool = True) -> FloatArray:
    """``value`` as a float64 array whose last axis has length 2, all finite.

    Raises
    ------
    InvalidType
        If the value is complex (numpy would silently drop the imaginary part), a
        string, or another non-real type (a ``TypeError``).
    InvalidArgument
        If an entry (a Python integer) is beyond the float64 range.
    InvalidShape
        If the last axis does not have length 2 (or the value is not an array of numbers).
    NonFiniteInput
        If any entry is NaN or infinite.
    """
    if type(value) is np.ndarray and value.dtype == np.float64:
        # The common case: no conversion, no dtype inspection. Exactly ndarray: a subclass (a
        # masked array, np.matrix) is converted below, or the kernels would get the subclass.
        arr = value
    else:
        arr = _as_float_array(name, value)
    if arr.ndim == 0 or arr.shape[-1] != 2:
        raise InvalidShape(f"{name} must have a last axis of length 2, got shape {arr.shape}")
    if check_finite and not np.isfinite(arr).all():
        raise NonFiniteInput(f"{name} contains NaN or infinite values")
    return arr


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def real_array(name: str, value: Any) -> FloatArray:
    """``value`` as a float64 array of any shape, or an error naming ``name``.

    Booleans, strings, complex numbers, dates and masked entries are refused, where
    ``np.asarray(value, float)`` would convert some of them silently (True as 1.0, "1.5" as 1.5)
    or drop the mask.
    """
    return _as_float_array(name, value)


def _holds_bool(value: Any) -> bool:
    """Whether a (nested) list, tuple or object array holds a ``bool`` or ``numpy.bool_`` (a scan of its entries)."""
    if isinstance(value, bool | np.bool_):
        return True
    if isinstance(value, np.ndarray):
        return value.dtype.kind == "b" or (value.dtype.kind == "O" and any(_holds_bool(x) for x in value.flat))
    if isinstance(value, list | tuple):
        return any(_holds_bool(x) for x in value)
    return False


def _as_float_array(name: str, value: Any) -> FloatArray:
    if isinstance(value, np.ma.MaskedArray) and np.ma.getmaskarray(value).any():
        # np.asarray drops the mask: the hidden data would be filtered as if it were the state.
        raise InvalidType(f"{name} is a masked array with masked entries; fill them first (np.ma.filled)")
    try:
        raw = np.asarray(value)
    except (TypeError, ValueError) as err:  # ragged nesting, for example
        raise InvalidShape(f"{name} must be a float array with last axis of length 2, got {_short(value)}") from err
    kind = raw.dtype.kind
    if kind == "c" or (kind == "O" and any(isinstance(x, complex | np.complexfloating) for x in raw.flat)):
        raise InvalidType(f"{name} must be real, got a complex value: {_short(value)}")
    # True as 1.0 is never what a state means (FilterParams refuses a bool too): a bool array, and
    # a bool inside a list or an object array, which numpy would silently convert with the floats.
    if kind == "b" or ((kind == "O" or not isinstance(value, np.ndarray)) and _holds_bool(value)):
        raise InvalidType(f"{name} must be an array of real numbers, got booleans: {_short(value)}")
    if kind in "USVMm" or (kind == "O" and not all(isinstance(x, numbers.Real) for x in raw.flat)):
        raise InvalidType(f"{name} must be an array of real numbers, got {_short(value)}")
    try:
        with np.errstate(over="ignore"):
            out = np.asarray(raw, dtype=np.float64)
    except OverflowError as err:  # a Python int beyond 2**1024
        raise InvalidArgument(f"{name} has an entry beyond the float64 range: {_short(value)}") from err
    if kind == "f" and raw.dtype.itemsize > 8 and np.isinf(out).any() and np.isfinite(raw[np.isinf(out)]).any():
        # A finite long double beyond float64 became inf in the cast (with a RuntimeWarning), and
        # was then called "NaN or infinite": named as what it is, as an int beyond 2**1024 is (a review).
        raise InvalidArgument(f"{name} has an entry beyond the float64 range: {_short(value)}")
    return out


def real_scalar(name: str, value: object, *, error: type[InvalidArgument] = InvalidArgument,
                type_error: type[Exception] = InvalidType, positive: bool = True) -> float:
    """``value`` as a finite (and, with ``positive``, positive) float; errors name ``name`` and the value.

    Python and numpy reals are accepted; ``bool``, complex, strings and other types raise
    ``type_error``; a value that is not finite, not positive, or an integer beyond the
    float64 range raises ``error``.
    """
    what = "a positive finite number" if positive else "a finite number"
    if isinstance(value, bool | np.bool_):
        # Named: "lam=True must be a positive finite number" read as if True were out of range.
        raise type_error(f"{name}={_short(value)} is a boolean; it must be {what}")
    if not isinstance(value, numbers.Real):
        raise type_error(f"{name}={_short(value)} must be {what}")
    try:
        x = float(value)
    except OverflowError:
        raise error(f"{name}={_short(value)} must be {what} (beyond the float64 range)") from None
    if not (math.isfinite(x) and (x > 0.0 or not positive)):
        raise error(f"{name}={_short(value)} must be {what}")
    return x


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
