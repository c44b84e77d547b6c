"""Filter parameters, validated on construction (Table I of the paper)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

from cbfverify._arrays import real_scalar
from cbfverify.errors import InvalidParameter, InvalidParameterType, InvalidType

__all__ = ["FilterParams", "is_table_i", "resolve_params"]


def _positive_finite(name: str, value: object) -> float:
    # Python and numpy reals; an int beyond the float64 range is an InvalidParameter too.
    return real_scalar(name, value, error=InvalidParameter, type_error=InvalidParameterType)


def _centre(value: object, name: str = "obstacle_center") -> tuple[float, float]:
    # ``name`` is the field the caller's user wrote: cbfverify.multi.Obstacle validates its
    # ``center`` here too, and a message naming obstacle_center sent its reader to the wrong field.
    try:
        items: tuple[Any, ...] = tuple(value)  # type: ignore[call-overload,arg-type]
    except TypeError:
        raise InvalidParameter(
            f"{name}={value!r} must be a pair of finite numbers"
        ) from None
    if len(items) != 2:
        raise InvalidParameter(f"{name}={value!r} must be a pair of finite numbers")
    try:
        cx, cy = (real_scalar(name, c, error=InvalidParameter, type_error=InvalidParameterType,
                              positive=False) for c in items)
    except InvalidParameter as err:  # the same class: InvalidParameterType for a non-real component
        raise type(err)(f"{name}={value!r} must be a pair of finite numbers") from None
    return (cx, cy)


@dataclass(frozen=True, slots=True)
class FilterParams:
    r"""Parameters of the saturate-then-project ECBF filter.

    Defaults are the paper's Table I.

    Parameters
    ----------
    lam
        ECBF gain :math:`\lambda > 0` of condition (7).
    u_max
        Actuation bound :math:`U_{\max} > 0` of (2).
    obstacle_center
        Obstacle centre :math:`p_o`, eq. (3).
    obstacle_radius
        Obstacle radius :math:`r_o > 0`, eq. (3).
    eps
        Safeguard threshold :math:`\epsilon > 0` on :math:`\|A\|_2^2`, eq. (16).

    Raises
    ------
    InvalidParameter
        If a field is non-finite or non-positive (a Python integer beyond the float64 range
        included), or the centre is not a pair of finite numbers. A ``ValueError``.
    InvalidParameterType
        If a field (or a component of the centre) is not a real number: a string, a complex
        number, a boolean. Both an :class:`InvalidParameter` and an
        :class:`~cbfverify.errors.InvalidType` (a ``TypeError``).
    """

    lam: float = 1.0
    u_max: float = 2.0
    obstacle_center: tuple[float, float] = field(default=(0.0, 0.0))
    obstacle_radius: float = 1.0
    eps: float = 1e-10

    def __post_init__(self) -> None:
        # object.__setattr__ because the dataclass is frozen; values are normalised
        # to plain floats so that equality and hashing do not depend on the caller's types.
        object.__setattr__(self, "lam", _positive_finite("lam", self.lam))
        object.__setattr__(self, "u_max", _positive_finite("u_max", self.u_max))
        object.__setattr__(
            self, "obstacle_radius", _positive_finite("obstacle_radius", self.obstacle_radius)
        )
        object.__setattr__(self, "eps", _positive_finite("eps", self.eps))
        object.__setattr__(self, "obstacle_center", _centre(self.obstacle_center))

    def to_dict(self) -> dict[str, Any]:
        """The fields as a JSON-ready dictionary (the report's ``"params"``)."""
        d = asdict(self)
        d["obstacle_center"] = list(self.obstacle_center)
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> FilterParams:
        """Inverse of :meth:`to_dict`.

        Raises
        ------
        InvalidType
            If ``data`` is not a mapping.
        InvalidParameter
            For an unknown key, or a field value :class:`FilterParams` refuses.
        InvalidParameterType
            For a field value that is not a real number (as :class:`FilterParams`).
        """
        if not isinstance(data, Mapping):
            raise InvalidType(f"FilterParams.from_dict takes a mapping of fields, got {data!r}")
        known = {"lam", "u_max", "obstacle_center", "obstacle_radius", "eps"}
        unknown = set(data) - known
        if unknown:
            raise InvalidParameter(f"unknown FilterParams fields: {sorted(unknown)!r}")
        # obstacle_center (a JSON list) is validated and made a tuple by __post_init__.
        return cls(**dict(data))


def resolve_params(params: object) -> FilterParams:
    """``params``, or Table I's :class:`FilterParams` for ``None``; anything else is an :class:`InvalidType`."""
    if params is None:
        return _TABLE_I
    if not isinstance(params, FilterParams):
        raise InvalidType(f"params={params!r} must be a FilterParams or None")
    return params


#: Table I's parameters, built once: ``FilterParams()`` validates its fields (~20 us), which was
#: most of the cost of a scalar call with ``params=None``; the instance is frozen, so one serves all.
_TABLE_I = FilterParams()


def is_table_i(params: FilterParams) -> bool:
    """Whether ``params`` are the paper's Table I (the setting its numeric claims are about)."""
    return params == _TABLE_I
