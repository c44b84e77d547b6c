"""Calling the filter under test: in this process, or isolated in a child process with a timeout.

The isolated caller runs the user's function in a child process started with
:mod:`multiprocessing`'s ``spawn`` method (a fresh interpreter: nothing of this process's state,
FTZ/DAZ included, leaks into it or back). Batches go through a pipe; the parent waits at most
``timeout`` seconds for each. ``SystemExit``, ``os._exit``, a crash (SIGSEGV, SIGABRT) or a hang in
the user's code end or stall only the child, and the parent raises
:class:`~cbfverify.errors.FilterUnderTestError`, never a verdict. After every call the child tests
whether its arithmetic flushes subnormals to zero (JAX's CPU backend and ``-ffast-math`` libraries
switch it on when first used, not when imported) and reports it.
"""

from __future__ import annotations

import importlib
import multiprocessing
import os
import pickle
import reprlib
import signal
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cbfverify.conformance.cfilter import CContractViolation, c_filter, flushes_subnormals
from cbfverify.errors import FilterUnderTestError, InvalidArgument, InvalidShape, InvalidType
from cbfverify.output import counted
from cbfverify.params import FilterParams

FloatArray = NDArray[np.float64]

#: Seconds the child may take to start and import the filter's module, on top of ``timeout``.
STARTUP_SECONDS = 120.0

#: The exit status of a spawned child that was itself about to start a checker: the script that
#: called ``check_filter(isolate=True)`` did so at its top level, and spawn re-imports the main
#: module in the child (multiprocessing's "bootstrapping phase" error, which the parent would
#: otherwise report as the filter crashing while starting).
_MAIN_GUARD_EXIT = 86
_MAIN_GUARD = ("check_filter(isolate=True) runs the filter in a child process started "
               "with multiprocessing's spawn method, which imports your script's main module again in the child; "
               "the script calls the check at its top level, so the child tried to start one more. Put the call "
               "under `if __name__ == \"__main__\":`, or pass isolate=False")


class _BadOutput(Exception):
    """The implementation returned complex or non-float values: every state of the batch fails."""


def load_target(spec: str) -> Callable[..., Any]:
    """Import ``MODULE:FUNCTION`` (``FUNCTION`` may be dotted), the current directory first on the path.

    Raises
    ------
    InvalidArgument
        Malformed spec, missing module or attribute, import failure, or not callable.
    """
    module_name, sep, attr = spec.partition(":")
    if not sep or not module_name or not attr:
        raise InvalidArgument(f"target {spec!r} must have the form MODULE:FUNCTION, e.g. my_filters:safe_u")
    if module_name.endswith(".py") or "/" in module_name or os.sep in module_name:
        # A file path: importlib's own message ("the 'package' argument is required to perform a
        # relative import", "no module named 'my_filter.py'") does not say what to give instead.
        path = Path(module_name)
        stem = path.stem if path.suffix == ".py" else path.name
        where = str(path.parent) if str(path.parent) not in ("", ".") else ""
        raise InvalidArgument(
            f"target {spec!r}: MODULE is a module name, not a file path: give {stem}:{attr}"
            + (f" and run from {where!r} (or put it on PYTHONPATH)" if where else "")
            + " (the current directory is searched first)")
    # Users expect `cbfverify check mymod:f` to find mymod.py in the directory they are in,
    # as `python -m` does; the console script does not put it on sys.path by itself.
    cwd = os.getcwd()
    if cwd not in sys.path:
        sys.path.insert(0, cwd)
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        if err.name is not None and module_name.startswith(err.name):
            raise InvalidArgument(f"no module named {module_name!r} on the Python path (nor in {cwd})") from None
        raise InvalidArgument(f"importing {module_name!r} failed: {type(err).__name__}: {err}") from None
    except Exception as err:  # noqa: BLE001 -- the user's module failed to import: say so in one line
        raise InvalidArgument(f"importing {module_name!r} failed: {type(err).__name__}: {err}") from None
    obj: Any = module
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise InvalidArgument(f"module {module_name!r} has no attribute {attr!r}") from None
    if not callable(obj):
        kind = type(obj).__name__
        raise InvalidArgument(f"{spec} is {'an' if kind[:1].lower() in 'aeiou' else 'a'} {kind}, not a callable")
    return obj  # type: ignore[no-any-return]


def _as_float_pair(r: Any, name: str) -> tuple[float, float]:
    try:
        a, b = r
    except (TypeError, ValueError) as err:
        raise InvalidShape(f"{name} returned {r!r}; a scalar filter must return a pair (ux, uy)") from err
    for x in (a, b):
        if isinstance(x, (complex, np.complexfloating)):
            raise _BadOutput(f"returned a complex value {x!r}")
        if isinstance(x, bool) or not isinstance(x, (float, np.floating)) and not (
                isinstance(x, np.ndarray) and x.shape == () and x.dtype.kind == "f"):
            raise _BadOutput(f"returned {type(x).__name__} {x!r}, not a float")
    return float(a), float(b)


def _terminated(err: SystemExit, during: str = "") -> FilterUnderTestError:
    """The error for a filter that raised ``SystemExit`` (``during``: where, e.g. " on the probe batch")."""
    return FilterUnderTestError(f"the filter under test terminated: it raised SystemExit({err.code!r}){during}",
                                kind="terminated")


#: The names of a several-obstacle filter's arguments after ``p, v, u_nom`` (fn(p, v, u_nom, centers, radii)).
_EXTRA_NAMES = ("centers", "radii")


class Runner:
    """Calls the implementation on ``(n, 2)`` arrays, isolating states on which it raises."""

    def __init__(self, fn: Callable[..., Any], scalar: bool, name: str | None = None) -> None:
        if not callable(fn):
            raise InvalidType(f"fn={fn!r} is not callable")
        self.fn = fn
        self.scalar = scalar
        self.name = name or getattr(fn, "__qualname__", None) or repr(fn)
        #: The dtype of an output narrower than float64 (``"float32"``), once one was seen: its own
        #: rounding (relative 6e-8 for float32) is then the likely cause of noise-level failures.
        self.narrow_output: str | None = None
        #: The arguments the filter was found to change in place (``"p"``, ``"u_nom"``), once seen: the
        #: check passes copies, so its verdict is unaffected, but a control loop's state would not be.
        self.mutates_inputs: tuple[str, ...] = ()

    def _batch(self, p: FloatArray, v: FloatArray, u: FloatArray, extra: tuple[Any, ...]) -> FloatArray:
        n = p.shape[0]
        if self.scalar:
            out = np.empty((n, 2))
            fn = self.fn
            for i in range(n):
                r = fn(float(p[i, 0]), float(p[i, 1]), float(v[i, 0]), float(v[i, 1]), float(u[i, 0]), float(u[i, 1]))
                out[i] = _as_float_pair(r, self.name)
                if self.narrow_output is None:
                    x = r[0]
                    if isinstance(x, np.floating | np.ndarray) and x.dtype.itemsize < 8:
                        self.narrow_output = str(x.dtype)
            return out
        # Copies: the implementation must not be able to change our states (or the scene's arrays).
        extras = tuple(np.array(x, copy=True) for x in extra)
        args = (p.copy(), v.copy(), u.copy(), *extras)
        res = self.fn(*args)
        if not self.mutates_inputs:
            # Compared bitwise (NaN-safe): any write into an argument, whatever its value.
            names = ("p", "v", "u_nom", *(_EXTRA_NAMES[i] if i < len(_EXTRA_NAMES) else f"argument {i + 4}"
                                          for i in range(len(extra))))
            originals = (p, v, u, *(np.asarray(x) for x in extra))
            changed = tuple(name for name, a, b in zip(names, args, originals, strict=True)
                            if a.tobytes() != b.tobytes())
            if changed:
                self.mutates_inputs = changed
        try:
            out = np.asarray(res)
        except (TypeError, ValueError) as err:
            raise InvalidShape(f"{self.name} returned {type(res).__name__}, "
                               f"not a float array of shape ({n}, 2)") from err
        if out.shape != (n, 2):
            # A non-array (None, a string, a generator) becomes a 0-d object array: name what it is.
            what = (f"{type(res).__name__}" + ("" if res is None else f" {reprlib.repr(res)}") if out.ndim == 0
                    else f"shape {out.shape}")
            raise InvalidShape(f"{self.name} returned {what} for inputs of shape ({n}, 2); expected an array of "
                               f"shape ({n}, 2)")
        if out.dtype.kind == "c":
            raise _BadOutput(f"returned complex values (dtype {out.dtype})")
        if out.dtype.kind != "f":
            raise _BadOutput(f"returned dtype {out.dtype}, not a real floating-point array")
        if out.dtype.itemsize < 8:
            self.narrow_output = str(out.dtype)
        return np.asarray(out, dtype=np.float64)

    def probe(self, p: FloatArray, v: FloatArray, u: FloatArray, extra: tuple[Any, ...] = ()) -> None:
        """Fail early with a usage error when ``fn`` cannot even run on ordinary states."""
        try:
            self._batch(p, v, u, extra)
        except InvalidShape:
            raise
        except _BadOutput:
            pass  # complex or non-float values are failures of the sweep, not usage errors
        except SystemExit as err:
            raise _terminated(err, " on the probe batch") from None
        except Exception as err:  # noqa: BLE001 -- any failure here is a usage error, reported as such
            kind = ("fn(px, py, vx, vy, ux, uy) -> (ux, uy)" if self.scalar else
                    "fn(p, v, u_nom, centers, radii) -> u" if extra else "fn(p, v, u_nom) -> u, arrays (N, 2)")
            # A C function that broke its memory contract has the right signature: no hint about it.
            hint = "" if isinstance(err, CContractViolation) else f"; expected the signature {kind}"
            raise InvalidArgument(f"{self.name} raised {type(err).__name__}: {err} on {p.shape[0]} ordinary "
                                  f"states{hint}") from err

    def __call__(self, p: FloatArray, v: FloatArray, u: FloatArray, extra: tuple[Any, ...] = (),
                 on_isolate: Callable[[str], None] | None = None) -> tuple[FloatArray, list[str | None]]:
        """Outputs ``(n, 2)`` (NaN where it raised) and the exception per state (``None`` where none).

        Where the batch raises, each state is run alone to find the ones it raises on (a
        vectorised filter raises for a whole batch because of one bad state). A state that
        passes alone is still a failure if the batch's exception is not explained by the states
        that raise alone: when none of them does, or the batch of the states that passed alone
        raises too, those states fail with the batch's exception (``"raised in a batch of N
        states, not alone: ..."``): a filter that cannot answer the batches it is given does not
        conform, and the classification re-runs them alone (``batch-dependent``).
        ``on_isolate`` (the isolated child's note to its parent) is called with the batch's
        exception before the states are run one at a time.
        """
        n = p.shape[0]
        raised: list[str | None] = [None] * n
        try:
            with np.errstate(all="ignore"):
                return self._batch(p, v, u, extra), raised
        except InvalidShape as err:
            # The probe batch ran with the right shape: a wrong shape now (on a one-state call,
            # say) is the filter failing on these states, not a usage error.
            return np.full((n, 2), np.nan), [str(err)] * n
        except _BadOutput as err:
            return np.full((n, 2), np.nan), [f"{self.name} {err}"] * n
        except SystemExit as err:
            raise _terminated(err) from None
        except Exception as err:  # noqa: BLE001 -- isolate the states on which the implementation raises
            batch_error = f"{type(err).__name__}: {err}"
        if on_isolate is not None:
            on_isolate(batch_error)
        out = np.full((n, 2), np.nan)
        for i in range(n):
            try:
                with np.errstate(all="ignore"):
                    out[i] = self._batch(p[i:i + 1], v[i:i + 1], u[i:i + 1], extra)[0]
            except InvalidShape as err:
                raised[i] = str(err)
            except _BadOutput as err:
                raised[i] = f"{self.name} {err}"
            except SystemExit as err:
                raise _terminated(err) from None
            except Exception as err:  # noqa: BLE001
                raised[i] = f"{type(err).__name__}: {err}"
        alone = [i for i in range(n) if raised[i] is None]
        n_batch = n
        if alone and len(alone) < n and self.scalar:
            # A scalar filter's batch is this module's loop over its states, one call each: a state
            # that raises alone explains the loop's exception, and the others are judged on their
            # own answers (they were all failed as "raised in a batch", batch-dependent: a review,
            # 993 of 1,000 states failed for the 65 at the obstacle's centre).
            alone = []
        elif alone and len(alone) < n:
            # Some states raise alone: does the batch of the others answer? (Then the batch's
            # exception was theirs.)
            idx = np.array(alone)
            try:
                with np.errstate(all="ignore"):
                    self._batch(p[idx], v[idx], u[idx], extra)
                alone = []
            except (InvalidShape, _BadOutput):
                alone = []  # judged on the one-state answers (a shape or dtype failure is per call)
            except SystemExit as err:
                raise _terminated(err) from None
            except Exception as err:  # noqa: BLE001
                batch_error = f"{type(err).__name__}: {err}"
                n_batch = len(alone)
        for i in alone:
            out[i] = np.nan
            raised[i] = f"raised in a batch of {counted(n_batch, 'state')}, not alone: {batch_error}"
        return out, raised


class InProcessCaller:
    """The implementation called in this process (``isolate=False``): fast, but not protected."""

    isolated = False

    def __init__(self, fn: Callable[..., Any], scalar: bool) -> None:
        self.runner = Runner(fn, scalar)
        self.name = self.runner.name
        self.flush_to_zero = False

    @property
    def narrow_output(self) -> str | None:
        """:attr:`Runner.narrow_output`."""
        return self.runner.narrow_output

    @property
    def mutates_inputs(self) -> tuple[str, ...]:
        """:attr:`Runner.mutates_inputs`."""
        return self.runner.mutates_inputs

    def probe(self, p: FloatArray, v: FloatArray, u: FloatArray, extra: tuple[Any, ...] = ()) -> None:
        """Fail early with a usage error when ``fn`` cannot even run on ordinary states."""
        self.runner.probe(p, v, u, extra)

    def __call__(self, p: FloatArray, v: FloatArray, u: FloatArray,
                 extra: tuple[Any, ...] = ()) -> tuple[FloatArray, list[str | None]]:
        """Outputs ``(n, 2)`` (NaN where it raised) and the exception per state (``None`` where none)."""
        out = self.runner(p, v, u, extra)
        if flushes_subnormals():
            # Checked after the user's code ran: JAX and -ffast-math code set FTZ/DAZ when used.
            from cbfverify.conformance.cfilter import check_ieee

            check_ieee(f"after calling {self.name}")
        return out

    def close(self) -> None:
        """Nothing to release in this process."""


# ---- the child process ----------------------------------------------------------------------------


def _build(spec: tuple[Any, ...]) -> tuple[Callable[..., Any], str]:
    kind = spec[0]
    if kind == "import":
        return load_target(spec[1]), spec[1]
    if kind == "c":
        _, path, symbol, prm = spec
        fn = c_filter(path, symbol, prm, refuse_flush_to_zero=False)
        return fn, fn.__qualname__
    fn = pickle.loads(spec[1])
    return fn, getattr(fn, "__qualname__", None) or repr(fn)


def _child_main(conn: Any, spec: tuple[Any, ...], scalar: bool) -> None:  # pragma: no cover -- runs in the child
    # Ctrl-C goes to the whole process group; the parent handles it and stops the child.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # The filter's own output (prints, a C solver's messages on fd 1) goes to stderr, so that the
    # report on stdout stays clean.
    sys.stdout.flush()
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    try:
        fn, name = _build(spec)
        runner = Runner(fn, scalar, name)
    except Exception as err:  # noqa: BLE001 -- reported to the parent as a usage error
        conn.send(("usage", str(err) if isinstance(err, InvalidArgument) else f"{type(err).__name__}: {err}"))
        return
    conn.send(("ready", name, flushes_subnormals()))
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            return
        if msg[0] == "stop":
            return
        try:
            if msg[0] == "probe":
                runner.probe(*msg[1:])
                conn.send(("ok", None, None, flushes_subnormals()))
            else:
                _, pc, vc, uc, extra = msg
                out, raised = runner(pc, vc, uc, extra, on_isolate=lambda e: conn.send(("isolating", e)))
                conn.send(("ok", out, raised, flushes_subnormals(), runner.narrow_output, runner.mutates_inputs))
        except FilterUnderTestError as err:
            # Runner turns SystemExit into this error; in the child the faithful behaviour is to end
            # the process as the user's code asked, after telling the parent why.
            conn.send(("terminated", str(err)))
            os._exit(0)
        except KeyboardInterrupt:
            # The child ignores SIGINT (above), so this KeyboardInterrupt is the filter's own code
            # raising it: the filter ends the check, as SystemExit does, named, without a traceback.
            conn.send(("terminated", "the filter under test terminated: it raised KeyboardInterrupt itself (the "
                                     "isolated child ignores Ctrl-C, which only the parent receives)"))
            os._exit(0)
        except InvalidShape as err:
            conn.send(("shape", str(err)))
        except InvalidArgument as err:
            conn.send(("usage", str(err)))


def _signal_name(code: int) -> str:
    try:
        return signal.Signals(-code).name
    except ValueError:
        return f"signal {-code}"


class IsolatedCaller:
    """The implementation run in a spawned child process, ``timeout`` seconds per batch."""

    isolated = True

    def __init__(self, spec: tuple[Any, ...], scalar: bool, timeout: float) -> None:
        self.timeout = float(timeout)
        self.flush_to_zero = False
        self.narrow_output: str | None = None  # the child's Runner.narrow_output, as it reports it
        self.mutates_inputs: tuple[str, ...] = ()  # and its Runner.mutates_inputs
        if getattr(multiprocessing.current_process(), "_inheriting", False):
            # In the child, importing the main module (see _MAIN_GUARD): a distinct status for the parent.
            print(f"cbfverify: {_MAIN_GUARD}", file=sys.stderr)
            sys.exit(_MAIN_GUARD_EXIT)
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_child_main, args=(child, spec, scalar), daemon=True,
                                 name="cbfverify-check-filter")
        self._proc.start()
        child.close()
        msg = self._recv(self.timeout + STARTUP_SECONDS, "while starting (importing the filter)")
        if msg[0] == "usage":
            self.close()
            raise InvalidArgument(msg[1])
        self.name = str(msg[1])

    def _recv(self, timeout: float, during: str) -> tuple[Any, ...]:
        try:
            ready = self._conn.poll(timeout)
            if not ready:
                self._kill()
                raise FilterUnderTestError(
                    f"the filter under test timed out: no answer within {timeout:g} s {during} (--timeout)",
                    kind="timed out")
            msg = self._conn.recv()
        except (EOFError, ConnectionResetError, BrokenPipeError):
            self._proc.join(5)
            code = self._proc.exitcode
            if code == _MAIN_GUARD_EXIT and during.startswith("while starting"):
                raise InvalidArgument(_MAIN_GUARD) from None
            how = (f"killed by {_signal_name(code)}" if code is not None and code < 0 else
                   f"exited with status {code}")
            raise FilterUnderTestError(f"the filter under test terminated its process {during}: {how} "
                                       "(SystemExit, os._exit or a crash in its code)", kind="terminated") from None
        if msg[0] == "ok" and msg[3]:
            self.flush_to_zero = True
        if msg[0] == "ok" and len(msg) > 4 and msg[4]:
            self.narrow_output = str(msg[4])
        if msg[0] == "ok" and len(msg) > 5 and msg[5]:
            self.mutates_inputs = tuple(msg[5])
        return msg  # type: ignore[no-any-return]

    def _ask(self, msg: tuple[Any, ...], during: str) -> tuple[Any, ...]:
        try:
            self._conn.send(msg)
        except (BrokenPipeError, ConnectionResetError, OSError):
            return self._recv(0.0, during)
        reply = self._recv(self.timeout, during)
        while reply[0] == "isolating":
            # The batch raised and the child runs its states one at a time: a new phase, with its
            # own --timeout, named in a timeout's message.
            during = f"{during} (re-running them one at a time after the batch raised {reply[1]})"
            reply = self._recv(self.timeout, during)
        if reply[0] == "terminated":
            self._kill()
            raise FilterUnderTestError(reply[1], kind="terminated")
        if reply[0] == "shape":
            raise InvalidShape(reply[1])
        if reply[0] == "usage":
            raise InvalidArgument(reply[1])
        return reply

    def probe(self, p: FloatArray, v: FloatArray, u: FloatArray, extra: tuple[Any, ...] = ()) -> None:
        """The probe batch, in the child."""
        self._ask(("probe", p, v, u, extra), "on the probe batch")

    def __call__(self, p: FloatArray, v: FloatArray, u: FloatArray,
                 extra: tuple[Any, ...] = ()) -> tuple[FloatArray, list[str | None]]:
        """Outputs ``(n, 2)`` (NaN where it raised) and the exception per state (``None`` where none)."""
        reply = self._ask(("call", p, v, u, extra), f"on a batch of {counted(p.shape[0], 'state')}")
        return reply[1], reply[2]

    def _kill(self) -> None:
        if self._proc.is_alive():
            self._proc.kill()
        self._proc.join(5)

    def close(self) -> None:
        """Stop the child (politely, then by force)."""
        try:
            if self._proc.is_alive():
                self._conn.send(("stop",))
                self._proc.join(2)
        except (BrokenPipeError, OSError):
            pass
        self._kill()
        self._conn.close()


def make_caller(fn: Callable[..., Any] | str | None, *, scalar: bool, isolate: bool, timeout: float,
                c_library: tuple[str, str, FilterParams] | None = None) -> InProcessCaller | IsolatedCaller:
    """The caller for ``fn`` (a callable or ``"MODULE:FUNCTION"``) or a C library ``(path, symbol, params)``."""
    if c_library is not None:
        if isolate:
            return IsolatedCaller(("c", *c_library), scalar, timeout)
        return InProcessCaller(c_filter(*c_library), scalar)
    if isinstance(fn, str):
        if isolate:
            return IsolatedCaller(("import", fn), scalar, timeout)
        return InProcessCaller(load_target(fn), scalar)
    if not callable(fn):
        raise InvalidType(f"fn={fn!r} is not callable (nor a 'MODULE:FUNCTION' string)")
    if not isolate:
        return InProcessCaller(fn, scalar)
    try:
        blob = pickle.dumps(fn)
    except Exception as err:  # noqa: BLE001 -- pickling errors vary by object
        raise InvalidArgument(f"fn={fn!r} cannot be sent to a child process ({type(err).__name__}: {err}); pass "
                              "'MODULE:FUNCTION' instead, or isolate=False") from None
    return IsolatedCaller(("pickle", blob), scalar, timeout)
