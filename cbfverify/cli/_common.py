"""Argument types, option groups and the exit statuses shared by every subcommand."""

from __future__ import annotations

import argparse
import enum
import math
import os
from collections.abc import Hashable, Sequence
from pathlib import Path
from typing import Any

from cbfverify.errors import InvalidArgument
from cbfverify.output import refuse_empty_path
from cbfverify.params import FilterParams


class ExitStatus(enum.IntEnum):
    """The exit status of every ``cbfverify`` subcommand (one mapping for all of them).

    ``OK``: the checked thing holds. ``FAILED``: it does not (a refuted claim with
    ``--fail-on-refuted``, a non-conforming filter, an uncertified interval). ``USAGE``:
    bad usage, bad input, or an I/O error on an input or output path. ``INTERNAL``: a
    bug in cbfverify (a toolkit self-check failed or a check crashed). ``UNDER_TEST``:
    ``check`` only, the filter under test terminated, crashed or timed out.
    ``INTERRUPTED``: Ctrl-C or SIGTERM (128 + SIGINT, the shells' convention).
    ``PIPE_CLOSED``: the reader of standard output went away (128 + SIGPIPE, what a
    process killed by SIGPIPE reports); the run ends quietly.
    """

    OK = 0
    FAILED = 1
    USAGE = 2
    INTERNAL = 3
    UNDER_TEST = 4
    INTERRUPTED = 130
    PIPE_CLOSED = 141


def user_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/cbfverify``, or ``~/.cache/cbfverify`` (the same as :func:`cbfverify.codegen.cache_dir`).

    A relative ``XDG_CACHE_HOME`` is ignored, as the XDG Base Directory spec says (and as
    :func:`cbfverify._cache.cache_root` ignores it).
    """
    base = os.environ.get("XDG_CACHE_HOME") or ""
    if not os.path.isabs(base):
        base = str(Path.home() / ".cache")
    return Path(base) / "cbfverify"


def whole_number(text: str, minimum: int, why: str = "") -> int:
    """``text`` as an integer >= ``minimum`` for an argparse type (1e7-style literals that are whole too).

    One message for every value below the minimum, ``why`` appended to it (`` (a grid needs ...)``).
    """
    try:
        value = float(text) if any(c in text for c in "eE.") else int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if not math.isfinite(value) or value != int(value) or value < minimum:  # 1e400 is inf: int() would raise
        raise argparse.ArgumentTypeError(f"{text!r} must be a whole number >= {minimum}{why}")
    return int(value)


def positive_int(text: str) -> int:
    """Argparse type: an integer >= 1 (accepts 1e7-style literals that are whole)."""
    return whole_number(text, 1)


def nonneg_int(text: str) -> int:
    """Argparse type: an integer >= 0 (accepts 1e3-style literals that are whole, as :func:`positive_int`)."""
    try:
        value = float(text) if any(c in text for c in "eE.") else int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if not math.isfinite(value) or value != int(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number")
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 0")
    return int(value)


def path_text(text: str) -> str:
    """Argparse type of every file and directory option (and of a FILE argument): the text as given.

    It marks the option for :func:`remember_path_options`; an empty value is refused after parsing by
    :func:`refuse_empty_paths`, not here: argparse would end ``main()`` with ``SystemExit``, where every
    other refused value is one line and the returned status 2. Not a :class:`~pathlib.Path`:
    ``Path('')`` is ``'.'``, and ``'-'`` (standard output) must reach the command as given.
    """
    return text


def remember_path_options(parser: argparse.ArgumentParser) -> None:
    """Keep the options of ``parser`` of type :func:`path_text` (dest -> the name to show) in the namespace.

    Run once per subcommand by :func:`cbfverify.cli.build_parser`, after every option is added.
    """
    # ``_actions``: argparse has no public list of a parser's options; read once, at build time.
    parser.set_defaults(path_options={a.dest: a.option_strings[0] if a.option_strings else str(a.metavar)
                                      for a in parser._actions if a.type is path_text})


def refuse_empty_paths(args: argparse.Namespace) -> None:
    """Raise :class:`~cbfverify.errors.OutputPathError` for a path option given as ``''``, naming it.

    The one check of every path option of every subcommand (:func:`remember_path_options`), before the
    command runs; an option not given (``None``) keeps its default.
    """
    for dest, name in getattr(args, "path_options", {}).items():
        value = getattr(args, dest, None)
        if value is not None:
            refuse_empty_path(value, name)


def finite_float(text: str) -> float:
    """Argparse type: a finite float."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} must be finite")
    return value


def add_params_options(parser: argparse.ArgumentParser) -> None:
    """``--lam --u-max --obstacle-center --obstacle-radius --eps`` (Table I defaults)."""
    d = FilterParams()
    g = parser.add_argument_group("filter parameters (Table I defaults)")
    g.add_argument("--lam", type=finite_float, default=d.lam, help=f"ECBF gain lambda (default {d.lam})")
    g.add_argument("--u-max", type=finite_float, default=d.u_max, help=f"actuation bound (default {d.u_max})")
    g.add_argument("--obstacle-center", type=finite_float, nargs=2, metavar=("OX", "OY"),
                   default=list(d.obstacle_center), help="obstacle centre (default 0 0)")
    g.add_argument("--obstacle-radius", type=finite_float, default=d.obstacle_radius,
                   help=f"obstacle radius (default {d.obstacle_radius})")
    g.add_argument("--eps", type=finite_float, default=d.eps, help=f"safeguard threshold (default {d.eps})")


def params_from(args: argparse.Namespace) -> FilterParams:
    """The :class:`FilterParams` named by :func:`add_params_options` (validated)."""
    return FilterParams(lam=args.lam, u_max=args.u_max, obstacle_center=tuple(args.obstacle_center),
                        obstacle_radius=args.obstacle_radius, eps=args.eps)


def remember_defaults(parser: argparse.ArgumentParser, dests: tuple[str, ...]) -> None:
    """Keep the parser's own defaults of ``dests`` in the parsed namespace, for :func:`changed_options`.

    A subcommand that ignores some options in one of its modes (``--scene``) refuses exactly the
    values the user changed; argparse does not tell an explicit default from none, and an explicit
    default is harmless.
    """
    parser.set_defaults(option_defaults={d: parser.get_default(d) for d in dests})


def changed_options(args: argparse.Namespace, dests: tuple[str, ...]) -> list[str]:
    """The ``dests`` (kept by :func:`remember_defaults`) whose value differs from the parser's default.

    ``nargs`` options compare by their items (a list against a list or a tuple default).
    """
    defaults = args.option_defaults

    def norm(x: object) -> object:
        return list(x) if isinstance(x, (list, tuple)) else x

    return [d for d in dests if norm(getattr(args, d)) != norm(defaults[d])]


def refuse_repeated(option: str, values: Sequence[Hashable]) -> None:
    """Raise :class:`InvalidArgument` when ``values`` (of ``option``, in one list or repeated) lists one twice.

    It would be run (or sampled) and reported twice, as a second row of the same name. The message:
    ``"--obstacles 1 8 1 lists a value twice: 1"``, the same for every option that takes a list.
    """
    twice = dict.fromkeys(v for v in values if values.count(v) > 1)  # in the order given
    if twice:
        raise InvalidArgument(f"{option} {' '.join(map(str, values))} lists a value twice: "
                              f"{', '.join(map(str, twice))}")


class _StoreOnce(argparse._StoreAction):
    """argparse's ``store``, keeping every value of an option given more than once (:func:`single_valued`)."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        given = getattr(namespace, "given_values", None)
        if given is None:  # not a parser default: a fresh dict per parse
            given = {}
            namespace.given_values = given
        given.setdefault(self.dest, (option_string or self.dest, []))[1].append(values)
        super().__call__(parser, namespace, values, option_string)


def single_valued(parser: argparse.ArgumentParser) -> None:
    """Make every option of ``parser`` added afterwards with argparse's default action refusable when repeated.

    argparse keeps the last of ``--scene a.json --scene b.json`` silently; with this, the values are
    kept and :func:`refuse_given_twice` refuses the repetition after parsing (one line, status 2, as a
    value an ``append`` option lists twice: :func:`refuse_repeated`). Run right after the parser is
    made, before its options are added (argument groups share the parser's registry).
    """
    parser.register("action", None, _StoreOnce)
    parser.register("action", "store", _StoreOnce)


def refuse_given_twice(args: argparse.Namespace) -> None:
    """Raise :class:`InvalidArgument` for a single-valued option (:func:`single_valued`) given more than once.

    The message: ``"--scene a.json --scene b.json: --scene is given twice, give it once (...)"`` (the first
    such option, in the order of the command line's first occurrences).
    """
    for option, values in (getattr(args, "given_values", None) or {}).values():
        if len(values) > 1:
            shown = " ".join(f"{option} {' '.join(map(str, v)) if isinstance(v, list) else v}" for v in values)
            times = "twice" if len(values) == 2 else f"{len(values)} times"
            raise InvalidArgument(f"{shown}: {option} is given {times}, give it once (the last would replace "
                                  "the others)")


def refuse_changed(args: argparse.Namespace, dests: tuple[str, ...], mode: str,
                   error: type[Exception] = InvalidArgument) -> None:
    """Raise ``error`` naming the ``dests`` the user changed (:func:`changed_options`), which ``mode`` ignores.

    The message: ``"<mode>; --a and --b would be ignored: drop them"``.
    """
    given = ["--" + d.replace("_", "-") for d in changed_options(args, dests)]
    if given:
        raise error(f"{mode}; {' and '.join(given)} would be ignored: drop {'it' if len(given) == 1 else 'them'}")
