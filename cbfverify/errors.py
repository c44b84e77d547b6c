"""The exception tree of cbfverify.

Every error the toolkit raises on purpose derives from :class:`CBFVerifyError`.
User-facing subclasses also inherit the builtin a caller would expect, so that
``except ValueError`` keeps working (the pattern of python-control's
``ControlDimension(ValueError)`` and hypothesis' ``InvalidArgument``).
"""

from __future__ import annotations

__all__ = [
    "CBFVerifyError",
    "CacheWarning",
    "FilterUnderTestError",
    "CheckpointError",
    "DistributedError",
    "InvalidArgument",
    "InvalidParameter",
    "InvalidParameterType",
    "InvalidShape",
    "InvalidType",
    "NonFiniteInput",
    "OutputPathError",
    "SolverError",
    "VerificationError",
]


class CBFVerifyError(Exception):
    """Root of every exception raised by cbfverify."""


class CacheWarning(UserWarning):
    """The on-disk cache of compiled kernels cannot be used safely; this process works without it.

    Issued once per process, with the reason (a directory not owned by the user, writable
    by others, read-only; see :mod:`cbfverify._cache`). Results are unaffected.
    """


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


class InvalidParameterType(InvalidParameter, InvalidType):
    """A parameter of a type that is no real number: a complex number, a string.

    A :class:`~cbfverify.params.FilterParams` field, ``u_max``, ``kp``, an obstacle's radius. Both
    an :class:`InvalidParameter` (a ``ValueError``, as it was) and an :class:`InvalidType` (a
    ``TypeError``, as docs/numerics.md's table says of every non-real input: a review found
    ``except TypeError`` missing it).
    """


class NonFiniteInput(InvalidArgument):
    """An array argument contains NaN or infinity."""


class OutputPathError(InvalidArgument):
    """An output (or input) path cannot be used: missing folder, not writable, a directory, a device.

    Raised before any work starts (:func:`cbfverify.output.check_output_path`), or
    when an atomic write fails; the message names the option and the path.
    """


class SolverError(CBFVerifyError, RuntimeError):
    """A numerical solver (OSQP, casadi, scipy) failed; the original error is chained."""


class VerificationError(CBFVerifyError, RuntimeError):
    """A verification check could not be carried out (not: a check that failed)."""


class FilterUnderTestError(CBFVerifyError, RuntimeError):
    """The filter under test (``cbfverify check``) terminated the process it ran in, crashed or timed out.

    ``kind`` is ``"terminated"`` (``SystemExit``, ``os._exit``, a signal such as SIGSEGV) or ``"timed out"``.
    """

    def __init__(self, message: str, *, kind: str = "terminated") -> None:
        super().__init__(message)
        self.kind = kind
