"""The ``cbfverify`` command: argument parsing only; the work is in the library.

Each subcommand lives in its own module of this package and exposes
``add_parser(subparsers)``, which registers the subcommand and sets ``func`` to a
function ``(args) -> int`` returning an :class:`~cbfverify.cli._common.ExitStatus`.

:func:`main` maps every other outcome to a status in one place, the same for every
subcommand: an error on the user's input (:class:`~cbfverify.errors.CBFVerifyError`
that is a ``ValueError``/``TypeError``, or an ``OSError`` on a path) is one line and
status 2; a check that could not be carried out on what was given
(:class:`~cbfverify.errors.VerificationError`) is one line and status 1 (nothing is shown
to hold); any other exception is a bug in cbfverify, one line and status 3 (the
traceback with ``--debug`` or ``CBFVERIFY_DEBUG=1``); Ctrl-C and SIGTERM are one line
and status 130; a closed standard output ends quietly (status 141).
"""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import re
import signal
import sys
import traceback
import types
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any, NoReturn

from cbfverify._version import __version__
from cbfverify.cli._common import (
    ExitStatus,
    refuse_empty_paths,
    refuse_given_twice,
    remember_path_options,
    single_valued,
    user_cache_dir,
)
from cbfverify.errors import CBFVerifyError, VerificationError
from cbfverify.verify import DEBUG_ENV, debug_requested

__all__ = ["DEBUG_ENV", "build_parser", "main"]


# What argparse takes for a negative number rather than an option: its own pattern accepts only
# -2 and -2.5, so `--p -2e0 0` stopped with "expected 2 arguments". This one also takes an
# exponent and -inf / -nan (which the option's own type then refuses with a message naming it).
# No option of cbfverify looks like a negative number, so nothing else changes.
_NEGATIVE_NUMBER = re.compile(r"^-(?:(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|inf(?:inity)?|nan)$", re.IGNORECASE)


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with every subcommand module of this package."""
    parser = argparse.ArgumentParser(
        prog="cbfverify",
        description="Sampled-data safety verification of closed-form CBF safety filters. Exit status of every "
        "subcommand: 0 the checked thing holds, 1 it does not, 2 bad usage or an I/O error on a path, "
        "3 an internal error (a bug in cbfverify), 4 the filter under test crashed (check), 130 interrupted.",
    )
    parser.add_argument("--version", action="version", version=f"cbfverify {__version__}")
    parser.add_argument("--debug", action="store_true",
                        help=f"print the traceback of an internal error (or set {DEBUG_ENV}=1)")
    # Every subcommand's single-valued options refuse a repetition (`--scene a --scene b` ran on b).
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_SingleValuedParser)
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if not info.name.startswith("_"):
            importlib.import_module(f"{__name__}.{info.name}").add_parser(sub)
    # --debug after the subcommand too (`cbfverify verify --debug`); SUPPRESS keeps the
    # top-level value when it is not given there.
    for sp in sub.choices.values():
        sp.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                        help="print the traceback of an internal error")
        remember_path_options(sp)  # for refuse_empty_paths in _main: one check of '' for every path option
    for ps in (parser, *sub.choices.values()):
        ps._negative_number_matcher = _NEGATIVE_NUMBER  # private, but the one hook argparse has
        ps.error = types.MethodType(_one_line_error, ps)  # type: ignore[method-assign]
    return parser


class _SingleValuedParser(argparse.ArgumentParser):
    """A subcommand's parser whose options with argparse's default action keep every value given.

    :func:`cbfverify.cli._common.single_valued`; :func:`_main` refuses a repetition after parsing
    (:func:`~cbfverify.cli._common.refuse_given_twice`): argparse would keep the last silently.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        single_valued(self)


def _one_line_error(self: argparse.ArgumentParser, message: str) -> NoReturn:
    """``ArgumentParser.error`` as one line, status 2: argparse printed the whole usage block first.

    The README's exit table promises a one-line message for bad usage, as every error found after
    parsing is; the usage is one ``--help`` away.
    """
    self.exit(ExitStatus.USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _raise_interrupt(signum: int, frame: Any) -> None:
    # SIGTERM (a CI timeout, `kill`) stops a run the way Ctrl-C does: partial results kept.
    raise KeyboardInterrupt


@contextmanager
def _signals() -> Iterator[None]:
    """SIGTERM raises KeyboardInterrupt for the duration of a command (main thread only)."""
    try:
        previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    except (ValueError, OSError):  # not the main thread: leave the handlers alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextmanager
def _hypothesis_home() -> Iterator[None]:
    """Keep hypothesis' files (example database, constants cache) out of the user's working directory.

    Hypothesis writes ``./.hypothesis/`` by default; a command run from any folder
    must not leave clutter there. Its files go to the user cache directory instead,
    unless ``HYPOTHESIS_STORAGE_DIRECTORY`` says where. Restored afterwards, so that
    ``main()`` called in-process (tests, notebooks) leaves the caller's setting alone.
    """
    if os.environ.get("HYPOTHESIS_STORAGE_DIRECTORY"):
        yield
        return
    home = user_cache_dir() / "hypothesis"
    os.environ["HYPOTHESIS_STORAGE_DIRECTORY"] = str(home)
    try:  # hypothesis may already have been imported: tell it directly as well
        from hypothesis.configuration import set_hypothesis_home_dir
    except ImportError:  # pragma: no cover - older hypothesis reads the variable only
        set_hypothesis_home_dir = None  # type: ignore[assignment]
    if set_hypothesis_home_dir is not None:
        set_hypothesis_home_dir(home)
    try:
        yield
    finally:
        os.environ.pop("HYPOTHESIS_STORAGE_DIRECTORY", None)
        if set_hypothesis_home_dir is not None:
            set_hypothesis_home_dir(None)


def _pipe_closed() -> None:
    """The reader of stdout went away (``cbfverify verify | head``): end quietly.

    The recipe of the Python documentation (signal module, "Note on SIGPIPE"): point
    stdout at devnull so that the interpreter's final flush does not raise again.
    """
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):  # stdout replaced by a non-file object (tests)
        pass


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``cbfverify`` console script; returns the exit status (:class:`ExitStatus`).

    Run as the command (``argv`` not given), an interrupted run leaves through
    :func:`_exit_interrupted` once its files are written and its line printed.
    """
    status = _main(argv)
    if status == ExitStatus.INTERRUPTED and argv is None:
        _exit_interrupted(status)
    return status


def _exit_interrupted(status: int) -> None:
    """Exit at once after Ctrl-C or SIGTERM, without the interpreter's module teardown.

    With numba, sympy, casadi and ~1,900 modules loaded, finalizing the interpreter takes
    ~1 s on a loaded 2-core machine (measured: ``verify`` 20 ms from the signal to the end
    of :func:`main`, 1.1 s more to the process's exit), which is most of the stop the user
    waits for. Everything that matters is done first: the atexit handlers (multiprocessing's
    children, ``weakref.finalize`` and temporary folders, logging), then the standard streams
    are flushed; every file of cbfverify is already written, closed and renamed into place
    (:mod:`cbfverify.output`). Only the command line does this; ``main([...])`` called from
    Python returns normally.
    """
    import atexit

    try:
        atexit._run_exitfuncs()
    finally:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError, AttributeError):  # a closed pipe or a replaced stream
                pass
        os._exit(status)


def _main(argv: Sequence[str] | None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return ExitStatus.USAGE
    debug = bool(getattr(args, "debug", False)) or debug_requested()
    name = f"cbfverify {args.command}"
    # --debug reaches the library through the environment (verify prints a crashed check's
    # traceback with it), for this command only.
    previous_debug = os.environ.get(DEBUG_ENV)
    if debug:
        os.environ[DEBUG_ENV] = "1"
    try:
        with _signals(), _hypothesis_home():
            refuse_empty_paths(args)  # '' is never "no file" (output.refuse_empty_path), for every command
            refuse_given_twice(args)  # a single-valued option given twice (_SingleValuedParser), for every command
            status = int(args.func(args))
            sys.stdout.flush()  # a closed pipe shows here, inside the mapping, not at interpreter exit
            return status
    except KeyboardInterrupt:
        print(f"{name}: interrupted", file=sys.stderr)
        return ExitStatus.INTERRUPTED
    except BrokenPipeError:
        _pipe_closed()
        return ExitStatus.PIPE_CLOSED
    except CBFVerifyError as err:
        if isinstance(err, (ValueError, TypeError)):
            # An error on the user's input, of the toolkit's own making: a message, not a traceback.
            print(f"{name}: error: {err}", file=sys.stderr)
            return ExitStatus.USAGE
        if isinstance(err, VerificationError):
            # The check could not be carried out on what was given (e.g. a library that switches the
            # process to flush-to-zero): the checked thing is not shown to hold; as `check` reports it.
            print(f"{name}: error: {err}", file=sys.stderr)
            return ExitStatus.FAILED
        return _internal(name, err, debug)
    except OSError as err:
        if err.filename is not None:
            # An input or output path the system refused (missing input file, full disk, ...).
            print(f"{name}: error: {err.filename}: {err.strerror or err}", file=sys.stderr)
            return ExitStatus.USAGE
        return _internal(name, err, debug)
    except Exception as err:  # noqa: BLE001 -- the one place every other outcome is mapped to a status
        return _internal(name, err, debug)
    finally:
        if previous_debug is None:
            os.environ.pop(DEBUG_ENV, None)
        else:
            os.environ[DEBUG_ENV] = previous_debug


def _internal(name: str, err: BaseException, debug: bool) -> int:
    """A bug in cbfverify: one line (the traceback with --debug), exit status 3."""
    if debug:
        traceback.print_exception(err, file=sys.stderr)
    # The last line that says something (a SyntaxError's message is its last line; an exception
    # group or one with notes can end in blank or indented lines): never an empty message.
    lines = [ln.strip() for ln in traceback.format_exception_only(type(err), err) if ln.strip()]
    last = lines[-1] if lines else type(err).__name__
    hint = "" if debug else f" (rerun with --debug or {DEBUG_ENV}=1 for the traceback)"
    print(f"{name}: internal error, a bug in cbfverify: {last}{hint}", file=sys.stderr)
    return ExitStatus.INTERNAL


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
