"""cbfverify: sampled-data safety verification of closed-form CBF safety filters.

The certified reference filter of "Closed-Form CBF Filtering with Input
Saturation for Safe Point Robot Navigation", and the machinery that checks it.
"""

from __future__ import annotations

from cbfverify._version import __version__

# First, before any module that compiles kernels: installs the content-keyed numba
# cache locator (cbfverify._cache), which numba consults when a kernel is decorated.
from cbfverify import _cache  # noqa: F401  isort: skip
from cbfverify.errors import (
    CacheWarning,
    CBFVerifyError,
    InvalidArgument,
    InvalidParameter,
    InvalidShape,
    InvalidType,
    NonFiniteInput,
    SolverError,
    VerificationError,
)
from cbfverify.feasibility import is_feasible
from cbfverify.filters import safety_filter, safety_filter_scalar, saturate, scalar_filter
from cbfverify.model import barrier, barrier_rate, ecbf_constraint
from cbfverify.nominal import nominal_pd
from cbfverify.params import FilterParams

__all__ = [
    "CBFVerifyError",
    "CacheWarning",
    "FilterParams",
    "InvalidArgument",
    "InvalidParameter",
    "InvalidShape",
    "InvalidType",
    "NonFiniteInput",
    "SolverError",
    "VerificationError",
    "__version__",
    "barrier",
    "barrier_rate",
    "ecbf_constraint",
    "is_feasible",
    "nominal_pd",
    "safety_filter",
    "safety_filter_scalar",
    "saturate",
    "scalar_filter",
]
