"""The exception tree of cbfverify.

Every error the toolkit raises on purpose derives from :class:`CBFVerifyError`.
User-facing subclasses also inherit the builtin a caller would expect, so that
``except ValueError`` keeps working (the pattern of python-control's
``ControlDimension(ValueError)`` and hypothesis' ``InvalidArgument``).
"""

from __future__ import annotations

__all__ = [
    "CBFVerifyError",
    "CheckpointError",
    "DistributedError",
    "InvalidArgument",
    "InvalidParameter",
    "InvalidShape",
    "InvalidType",
    "NonFiniteInput",
    "SolverError",
    "VerificationError",
]


class CBFVerifyError(Exception):
    """Root of every exception raised by cbfverify."""


class InvalidArgument(CBFVerifyError, ValueError):
    """An argument has a value the function cannot accept."""


class CheckpointError(InvalidArgument):
    """A ``--checkpoint`` directory belongs to another run (other parameters or version) or is unusable."""


class DistributedError(InvalidArgument):
    """A ``--scheduler`` cannot be used: Dask is not installed, the scheduler is unreachable, no worker joined."""


class InvalidParameter(InvalidArgument):
    """A :class:`~cbfverify.params.FilterParams` field is invalid."""


class InvalidShape(InvalidArgument):
    """An array argument has the wrong shape (for example a last axis not of length 2)."""


class InvalidType(CBFVerifyError, TypeError):
    """An argument is of a type the function cannot accept."""


class NonFiniteInput(InvalidArgument):
    """An array argument contains NaN or infinity."""


class SolverError(CBFVerifyError, RuntimeError):
    """A numerical solver (OSQP, casadi, scipy) failed; the original error is chained."""


class VerificationError(CBFVerifyError, RuntimeError):
    """A verification check could not be carried out (not: a check that failed)."""
