"""Self-checks of the compiled-code cache: its key, its permissions, its hashes, and the canaries.

``cache-integrity`` (subject: toolkit)
    The content key of :mod:`cbfverify._cache` covers the source file of every
    function numba compiled in this process and of every function those reach
    (found at run time from the dispatchers of the loaded cbfverify modules, not
    from the static discovery the key uses); the key still matches the files on
    disk; the cache directories and files are the user's and not writable by
    group or others; and every C library recorded in the key directory has the
    SHA-256 its sidecar records.
``kernel-canary`` (subject: toolkit)
    Every compiled entry point (:mod:`cbfverify._canary`: the batch kernels, the
    scalar filter, the Monte Carlo, intersample, several-obstacle, conformance and
    sweep kernels, the C library when a compiler exists) agrees bit for bit with its
    own Python source on its canary inputs; the row names each entry point and its
    outcome, and refutes if a module-level dispatcher of a loaded cbfverify module is
    neither canaried, compiled into a canaried one, nor exempted with a reason.
"""

from __future__ import annotations

import inspect
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from numba.core.dispatcher import Dispatcher

from cbfverify import _cache, _canary
from cbfverify.claims import Claim
from cbfverify.errors import CBFVerifyError, VerificationError
from cbfverify.verify import CheckContext, register_check

__all__ = ["canary_claim", "compiled_files", "integrity_claim", "integrity_problems", "loaded_dispatchers"]


def loaded_dispatchers() -> list[Any]:
    """Every module-level numba dispatcher of the loaded cbfverify modules."""
    found: dict[int, Any] = {}
    for name, mod in list(sys.modules.items()):
        if (name == "cbfverify" or name.startswith("cbfverify.")) and mod is not None:
            found.update((id(v), v) for v in list(vars(mod).values()) if isinstance(v, Dispatcher))
    return list(found.values())


def compiled_files() -> set[Path]:
    """Source files of every numba dispatcher in the loaded cbfverify modules, and of all they reach."""
    files: set[Path] = set()
    for name, mod in list(sys.modules.items()):
        if not (name == "cbfverify" or name.startswith("cbfverify.")) or mod is None:
            continue
        for val in list(vars(mod).values()):
            if isinstance(val, Dispatcher):
                for d in _canary._reachable(val):
                    try:
                        files.add(Path(inspect.getfile(d.py_func)).resolve())
                    except (TypeError, OSError):
                        continue
    return files


def _library_problems(c_dir: Path) -> tuple[int, list[str]]:
    from cbfverify import codegen

    checked, problems = 0, []
    for sidecar in sorted(c_dir.glob("cbf_filter_*.sha256")):
        key = sidecar.name[len("cbf_filter_"):-len(".sha256")]
        lib, _digest, problem = codegen._recorded(c_dir, key)
        checked += 1
        if problem is not None:
            problems.append(problem)
    return checked, problems


def integrity_problems(layout: _cache.CacheLayout, *, sources: Iterable[Path] | None = None,
                       compiled: Iterable[Path] | None = None) -> tuple[list[str], dict[str, Any]]:
    """Every integrity problem of ``layout`` (empty: intact), and the counts checked.

    ``sources`` (the key's files) and ``compiled`` (the files compiled code came from)
    default to :func:`cbfverify._cache.kernel_sources` and :func:`compiled_files`;
    tests pass other ones to show that a gap is reported.
    """
    problems: list[str] = []
    keyed = {Path(p).resolve() for p in (_cache.kernel_sources() if sources is None else sources)}
    used = compiled_files() if compiled is None else {Path(p).resolve() for p in compiled}
    for path in sorted(used - keyed):
        problems.append(f"compiled code comes from {path.name}, which the cache key does not cover")
    if layout == _cache.layout() and _cache.content_key() != layout.key:
        problems.append("the kernel sources changed on disk since this process computed its cache key")
    dirs = [] if layout.key_dir is None else [layout.key_dir, layout.numba_dir, layout.c_dir]
    if layout.root is not None:
        dirs.insert(0, layout.root)
    for d in dirs:
        assert d is not None
        problem = _cache.check_directory(d)
        if problem is not None:
            problems.append(problem)
    if layout.key_dir is not None:
        foreign = _cache._foreign_files(layout.key_dir)
        if foreign is not None:
            problems.append(foreign)
    libraries = 0
    if layout.c_dir is not None and layout.c_dir.is_dir():
        libraries, lib_problems = _library_problems(layout.c_dir)
        problems += lib_problems
    counts = {"sources": len(keyed), "compiled_files": len(used), "directories": len(dirs),
              "libraries": libraries}
    return problems, counts


def integrity_claim(layout: _cache.CacheLayout | None = None, **kwargs: Any) -> Claim:
    """The ``cache-integrity`` row for ``layout`` (this process's by default)."""
    lay = _cache.layout() if layout is None else layout
    problems, counts = integrity_problems(lay, **kwargs)
    where = "a private temporary directory" if lay.private else str(lay.root)
    note = f" (the default root was refused: {lay.problem})" if lay.problem else ""
    return Claim(
        id="cache-integrity", kind="universal",
        statement="compiled kernels are cached by the content of every source they depend on, in directories "
                  "only the user can write, and the C library's hash is verified before it is loaded",
        verdict="confirmed" if not problems else "refuted",
        method="run-time dispatcher walk against the key's file list; lstat owner/mode of every cache "
               "directory and file; SHA-256 of every recorded C library against its sidecar",
        states_checked=0, subject="toolkit",
        statistics=(f"a deterministic inspection of this process's cache ({counts['compiled_files']} compiled files, "
                    f"{counts['libraries']} C libraries): no sampling, no confidence level"),
        evidence=(f"key {lay.key} covers the {counts['compiled_files']} files compiled code came from "
                  f"({counts['sources']} keyed); cache in {where}{note}; {counts['libraries']} C libraries "
                  "match their recorded hashes") if not problems else "; ".join(problems[:3]),
        counterexample=None if not problems else {"problems": problems},
        details={**counts, "key": lay.key, "cache_dir": None if lay.key_dir is None else str(lay.key_dir),
                 "private": lay.private},
    )


def canary_claim(ctx: CheckContext | None = None) -> Claim:
    """The ``kernel-canary`` row: run every canary now (the C library's too, if a compiler exists)."""
    failure: str | None = None
    try:
        _canary.run_all()
    except VerificationError as err:
        failure = str(err)
    c_note = "no C compiler"
    from cbfverify import codegen

    if failure is None and codegen.find_compiler() is not None:
        try:
            codegen.c_filter(None if ctx is None else ctx.params)
            c_note = "C library self-checked"
        except VerificationError as err:
            failure = str(err)
        except CBFVerifyError as err:  # no directory, no working compiler: not the canary's verdict
            c_note = f"C library not built ({err})"
    status = _canary.status()
    bad = sorted(k for k, v in status.items() if v not in ("passed", "recompiled"))
    kinds = _canary.classify(loaded_dispatchers())
    ok = failure is None and not bad and not kinds["uncovered"]
    recompiled = sorted(k for k, v in status.items() if v == "recompiled")
    passed = sorted(k for k, v in status.items() if v == "passed")
    states = sum(_canary.states_checked(k) for k in status)
    if ok:
        evidence = (f"{len(status)} entry points agree ({', '.join(passed + recompiled)}); {c_note}; "
                    f"{len(kinds['callee'])} compiled callees covered through them, {len(kinds['exempt'])} exempt"
                    + (f"; recompiled after a mismatch: {', '.join(recompiled)}" if recompiled else ""))
    elif failure is not None or bad:
        evidence = failure or f"failed: {', '.join(bad)}"
    else:
        evidence = f"compiled kernels no canary checks: {', '.join(kinds['uncovered'])}"
    return Claim(
        id="kernel-canary", kind="universal",
        statement="every compiled entry point agrees bit for bit with its own Python source "
                  "(cbfverify.formulas and the kernels' own code) on its canary inputs",
        verdict="confirmed" if ok else "refuted",
        method="fixed inputs covering the branches of each kernel (the filter's on "
               f"{len(_canary.FILTER_STATES)} states), compiled vs interpreted with compiled callees interpreted too "
               "(numpy float64 scalars), exact rationals on the dyadic filter states; run-time walk of every "
               "dispatcher of the loaded modules against the canaried entry points and the exemption list",
        states_checked=states, subject="toolkit",
        evidence=evidence,
        counterexample=None if ok else {"failure": failure, "failed": bad, "uncovered": kinds["uncovered"]},
        details={"entry_points": dict(sorted(status.items())), "callees": kinds["callee"],
                 "exempt": {k: _canary.EXEMPT[k] for k in kinds["exempt"]}, "uncovered": kinds["uncovered"]},
    )


@register_check("cache", order=5)
def cache_check(ctx: CheckContext) -> list[Claim]:
    """The compiled-code cache: content key, permissions, hashes, and the canary of every compiled entry point."""
    return [canary_claim(ctx), integrity_claim()]
