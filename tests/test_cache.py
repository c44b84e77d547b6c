"""The compiled-code cache: content keys, permissions, hashes, the canary, and stale kernels (issues 20, 14)."""

from __future__ import annotations

import ctypes
import hashlib
import json
import os
import shutil
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import numpy as np
import pytest

import cbfverify as cv
from cbfverify import FilterParams, _cache, _canary, _kernels, codegen, safety_filter
from cbfverify.errors import CacheWarning, SolverError, VerificationError

PACKAGE = Path(cv.__file__).resolve().parent
HAS_CC = codegen.find_compiler() is not None
MUTATION = ("4 * lam * (dx * vx + dy * vy)", "3 * lam * (dx * vx + dy * vy)")  # 4 lambda -> 3 lambda in (12)


# ---- the content key -----------------------------------------------------------------------------------------


def test_key_covers_every_module_that_compiles_and_what_it_imports():
    names = {p.relative_to(PACKAGE).as_posix() for p in _cache.kernel_sources()}
    assert {"formulas.py", "_kernels.py", "rounding.py", "filters.py", "intersample.py", "multi.py",
            "checks/sweeps.py", "codegen.py"} <= names
    for path in PACKAGE.rglob("*.py"):
        if "import numba" in path.read_text() or "from numba" in path.read_text():
            assert path.relative_to(PACKAGE).as_posix() in names, path
    # Not a kernel source: the CLI (editing it must not recompile anything).
    assert "cli/verify.py" not in names


def test_compiled_code_comes_only_from_keyed_files():
    from cbfverify.checks import cache as cache_check

    cv.safety_filter([1.0, 2.0], [0.1, 0.0], [0.0, 0.0])
    used = cache_check.compiled_files()
    assert PACKAGE / "formulas.py" in used and PACKAGE / "_kernels.py" in used
    assert used <= set(_cache.kernel_sources())


def _copy_package(dst: Path) -> Path:
    pkg = dst / "cbfverify"
    shutil.copytree(PACKAGE, pkg, ignore=shutil.ignore_patterns("__pycache__"))
    return pkg


def test_key_changes_with_a_dependency_and_returns_with_it(tmp_path):
    pkg = _copy_package(tmp_path)
    assert _cache.content_key(pkg) == _cache.content_key()  # same bytes, same key, wherever the copy is
    formulas = pkg / "formulas.py"
    original = formulas.read_bytes()
    formulas.write_bytes(original.replace(MUTATION[0].encode(), MUTATION[1].encode()))
    assert _cache.content_key(pkg) != _cache.content_key()
    formulas.write_bytes(original)
    assert _cache.content_key(pkg) == _cache.content_key()
    (pkg / "cli" / "verify.py").write_text("# edited\n")  # not a kernel source
    assert _cache.content_key(pkg) == _cache.content_key()


# ---- directories and files ----------------------------------------------------------------------------------


def test_directories_are_created_private_even_under_umask_000(tmp_path):
    old = os.umask(0)
    try:
        assert _cache.ensure_private_directory(tmp_path / "a" / "b") is None
    finally:
        os.umask(old)
    assert (tmp_path / "a" / "b").stat().st_mode & 0o777 == 0o700
    assert (tmp_path / "a").stat().st_mode & 0o777 == 0o700  # the missing parent too
    # An existing directory of ours that others can read (an older root, umask 022) is closed.
    (tmp_path / "old").mkdir(mode=0o755)
    (tmp_path / "old").chmod(0o755)
    assert _cache.ensure_private_directory(tmp_path / "old") is None
    assert (tmp_path / "old").stat().st_mode & 0o777 == 0o700


def test_a_process_under_umask_000_leaves_a_cache_the_next_one_accepts(tmp_path):
    # numba writes its files 0666 under umask 000; the next process must still use the cache.
    code = "import os\nos.umask(0)\n" + ECBF
    first = _run(PACKAGE.parent, tmp_path, code)
    second = _run(PACKAGE.parent, tmp_path, ECBF)
    assert not first["info"]["private"] and not second["info"]["private"]
    assert "CacheWarning" not in second["stderr"]


def test_writable_by_others_foreign_and_symlinked_directories_are_refused(tmp_path, monkeypatch):
    d = tmp_path / "d"
    d.mkdir(mode=0o700)
    assert _cache.check_directory(d) is None
    d.chmod(0o777)
    assert "writable by group or others" in _cache.check_directory(d)
    d.chmod(0o700)
    link = tmp_path / "link"
    link.symlink_to(d)
    assert "symbolic link" in _cache.check_directory(link)
    f = d / "f"
    f.write_text("x")
    f.chmod(0o600)
    assert _cache.check_file(f) is None
    f.chmod(0o620)
    assert "writable by group" in _cache.check_file(f)
    real = os.geteuid()
    monkeypatch.setattr(_cache.os, "geteuid", lambda: real + 4242)  # every file now belongs to someone else
    assert "not by the current user" in _cache.check_directory(d)
    assert "not by the current user" in _cache.check_file(f)


def test_old_key_directories_are_pruned_when_a_new_key_starts(tmp_path):
    root = tmp_path / "root"
    old, recent, other = root / ("a" * 32), root / ("b" * 32), root / "hypothesis"
    for d in (old, recent, other):
        d.mkdir(parents=True, mode=0o700)
    root.chmod(0o700)
    long_ago = _cache.time.time() - (_cache.PRUNE_AFTER_DAYS + 1) * 86400
    os.utime(old, (long_ago, long_ago))
    os.utime(other, (long_ago, long_ago))
    assert _cache._usable_key_dir(root, "c" * 32) is None
    assert not old.exists() and recent.is_dir() and other.is_dir() and (root / ("c" * 32) / "numba").is_dir()


def test_our_kernels_never_fall_back_to_numbas_pycache_locator(monkeypatch):
    import numba

    monkeypatch.setattr(_cache._KeyedLocator, "from_function", classmethod(lambda cls, f, path: None))
    fn = numba.njit(cache=True)(_kernels._margin.py_func)  # a function of formulas.py, not located by us
    assert type(fn._cache).__name__ == "NullCache" and fn(2.0, 1.0, 3.0) == 5.0


@pytest.fixture
def fresh_layout():
    """Recompute the layout under a test's environment, and restore this process's afterwards."""
    _cache._reset_for_tests()
    yield
    _cache._reset_for_tests()


def test_a_planted_file_sends_the_process_to_a_private_directory(tmp_path, monkeypatch, fresh_layout):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    lay = _cache.layout()
    assert not lay.private and lay.key_dir == tmp_path / "cbfverify" / _cache.content_key()
    # A file of ours that others could write, in the 0700 key directory: made private, not refused.
    ours = lay.numba_dir / "cbfverify" / "ours.nbi"
    ours.parent.mkdir(parents=True, exist_ok=True)
    ours.write_bytes(b"ours")
    ours.chmod(0o666)
    _cache._reset_for_tests()
    assert not _cache.layout().private and ours.stat().st_mode & 0o777 == 0o644
    # A directory others can write (they could have planted anything in it): refused.
    planted = lay.numba_dir / "cbfverify" / "open"
    planted.mkdir()
    planted.chmod(0o777)
    _cache._reset_for_tests()
    with pytest.warns(CacheWarning, match="writable by group or others"):
        lay = _cache.layout()
    assert lay.private and lay.problem and lay.key_dir is not None
    assert tmp_path not in lay.key_dir.parents
    assert lay.key_dir.parent.stat().st_mode & 0o777 == 0o700


@pytest.mark.skipif(os.geteuid() != 0, reason="giving a file to another user needs root")
def test_a_file_of_another_user_is_refused(tmp_path, monkeypatch, fresh_layout):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    lay = _cache.layout()
    planted = lay.c_dir / "cbf_filter_planted.so"
    planted.write_bytes(b"\x7fELF")
    planted.chmod(0o600)
    os.chown(planted, 65534, 65534)  # nobody
    _cache._reset_for_tests()
    with pytest.warns(CacheWarning, match="owned by uid 65534"):
        assert _cache.layout().private


def test_an_unusable_root_warns_once(tmp_path, monkeypatch, fresh_layout):
    blocker = tmp_path / "file"
    blocker.write_text("a file where the cache root should be")
    monkeypatch.setenv("XDG_CACHE_HOME", str(blocker))
    with pytest.warns(CacheWarning) as rec:
        lay = _cache.layout()
        assert _cache.layout() is lay
        _cache.warn_once(str(rec[0].message))  # a second report of the same is silent
    assert lay.private and "cannot be created" in lay.problem
    assert len([w for w in rec if issubclass(w.category, CacheWarning)]) == 1


# ---- the ancestors of the root, and where the root is ---------------------------------------------------------


def _isolated_env(monkeypatch, **env: str) -> None:
    for name in ("NUMBA_CACHE_DIR", "XDG_CACHE_HOME"):
        monkeypatch.delenv(name, raising=False)
    for name, value in env.items():
        monkeypatch.setenv(name, value)


def _cache_warnings(rec) -> list[str]:
    return [str(w.message) for w in rec if issubclass(w.category, CacheWarning)]


@pytest.mark.parametrize("below", ["", "deep/er"], ids=["parent", "grandparent"])
def test_an_ancestor_others_can_write_sends_the_process_to_a_private_directory(tmp_path, monkeypatch,
                                                                               fresh_layout, below):
    # The review's reproduction: XDG_CACHE_HOME in a world-writable, non-sticky directory, where
    # another user can rename cbfverify/ away after import and put a link to a tree of theirs in
    # its place, read when numba next loads a kernel. Refused before anything is created there.
    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(0o777)
    _isolated_env(monkeypatch, XDG_CACHE_HOME=str(shared / below))
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        lay = _cache.layout()
    [message] = _cache_warnings(rec)
    assert f"{shared}, an ancestor of" in message and "without the sticky bit (mode 0777)" in message
    assert lay.private and lay.key_dir is not None and lay.key_dir.is_dir() and shared not in lay.key_dir.parents
    assert lay.problem is not None and str(shared) in lay.problem
    assert list(shared.iterdir()) == []


def test_a_sticky_ancestor_is_accepted_and_the_usual_test_setup_too(tmp_path, monkeypatch, fresh_layout):
    # pytest's tmp_path lives under /tmp (root's, 1777) in directories of ours, 0700: accepted.
    assert _cache.check_ancestors(tmp_path / "cbfverify") is None
    sticky = tmp_path / "sticky"
    sticky.mkdir()
    sticky.chmod(0o1777)  # like /tmp: others cannot rename what is ours in it
    _isolated_env(monkeypatch, XDG_CACHE_HOME=str(sticky))
    with warnings.catch_warnings():
        warnings.simplefilter("error", CacheWarning)
        lay = _cache.layout()
    assert not lay.private and lay.root == sticky / "cbfverify" and lay.numba_dir.is_dir()


def test_check_ancestors_is_the_strict_modes_rule(tmp_path, monkeypatch):
    a = tmp_path / "a"
    (a / "b").mkdir(parents=True)
    target = a / "b" / "cbfverify"
    assert _cache.check_ancestors(target) is None
    for mode in (0o777, 0o775, 0o757):
        a.chmod(mode)
        assert f"{a}, an ancestor of {target}, is writable by group or others without the sticky bit" in (
            _cache.check_ancestors(target) or "")
    a.chmod(0o1777)
    assert _cache.check_ancestors(target) is None
    assert _cache.check_ancestors(a / "missing" / "cbfverify") is None  # created 0700 by ensure_private_directory
    a.chmod(0o755)
    # Root's directories are trusted whoever runs: seen by another user, a chain of root's is
    # accepted (every directory here is root's when the tests run as root), one of ours is not.
    real = os.geteuid()
    monkeypatch.setattr(_cache.os, "geteuid", lambda: real + 4242)
    problem = _cache.check_ancestors(target)
    assert problem is None if real == 0 else f"is owned by uid {real}, neither the current user" in problem


@pytest.mark.skipif(os.geteuid() != 0, reason="giving a directory to another user needs root")
@pytest.mark.parametrize("mode", [0o755, 0o1777], ids=["private", "sticky"])
def test_an_ancestor_of_another_user_is_refused(tmp_path, monkeypatch, fresh_layout, mode):
    theirs = tmp_path / "theirs"
    theirs.mkdir()
    theirs.chmod(mode)
    os.chown(theirs, 65534, 65534)  # nobody: it can rename what it holds, sticky or not
    _isolated_env(monkeypatch, XDG_CACHE_HOME=str(theirs))
    with pytest.warns(CacheWarning, match=f"{theirs}, an ancestor of .* is owned by uid 65534"):
        assert _cache.layout().private


@pytest.mark.skipif(os.geteuid() != 0, reason="giving a directory to another user needs root")
def test_an_ancestor_made_by_another_user_meanwhile_is_refused(tmp_path, monkeypatch):
    # XDG_CACHE_HOME pointing at a missing folder of a sticky world-writable directory: another user may make it between
    # the check and our mkdir (which then finds it there): the ancestors are checked again.
    sticky = tmp_path / "sticky"
    sticky.mkdir()
    sticky.chmod(0o1777)
    real_check = _cache.check_ancestors

    def check_then_race(path):
        problem = real_check(path)
        if not (sticky / "x").exists():
            (sticky / "x").mkdir(mode=0o755)
            os.chown(sticky / "x", 65534, 65534)
        return problem

    monkeypatch.setattr(_cache, "check_ancestors", check_then_race)
    problem = _cache.ensure_private_directory(sticky / "x" / "cbfverify")
    assert problem is not None and f"{sticky / 'x'}, an ancestor of" in problem and "owned by uid 65534" in problem


def test_the_root_is_resolved_so_a_link_on_the_way_is_never_followed_again(tmp_path, monkeypatch, fresh_layout):
    # A link in a directory others can write, to a directory of ours: what is checked is the
    # resolved path, and that path is what numba is given. Re-pointing the link after the
    # check (to a tree of theirs) changes nothing for this process.
    ours = tmp_path / "ours"
    ours.mkdir(mode=0o700)
    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(0o777)
    (shared / "link").symlink_to(ours)
    _isolated_env(monkeypatch, XDG_CACHE_HOME=str(shared / "link"))
    lay = _cache.layout()
    assert not lay.private and lay.root == ours / "cbfverify"
    theirs = tmp_path / "theirs"
    theirs.mkdir()
    (shared / "link").unlink()
    (shared / "link").symlink_to(theirs)
    fn = _kernels._margin.py_func
    loc = _cache._KeyedLocator.from_function(fn, fn.__code__.co_filename)
    assert Path(loc.get_cache_path()).is_relative_to(ours / "cbfverify") and list(theirs.iterdir()) == []


def test_a_relative_xdg_cache_home_is_ignored(tmp_path, monkeypatch, fresh_layout):
    # XDG Base Directory specification: a relative path in XDG_CACHE_HOME is invalid and ignored.
    (tmp_path / "cwd").mkdir()
    monkeypatch.chdir(tmp_path / "cwd")
    _isolated_env(monkeypatch, XDG_CACHE_HOME="relxdg", HOME=str(tmp_path / "home"))
    assert _cache.cache_root() == tmp_path / "home" / ".cache" / "cbfverify"
    lay = _cache.layout()
    assert not lay.private and lay.root == tmp_path / "home" / ".cache" / "cbfverify"
    assert not (tmp_path / "cwd" / "relxdg").exists()
    # The CLI's hypothesis directory follows the same rule.
    from cbfverify.cli._common import user_cache_dir

    assert user_cache_dir() == tmp_path / "home" / ".cache" / "cbfverify"


def test_a_relative_numba_cache_dir_is_taken_from_the_current_directory_once(tmp_path, monkeypatch,
                                                                              fresh_layout):
    # numba reads a relative NUMBA_CACHE_DIR against the current directory; ours is made
    # absolute when the layout is computed, so a later chdir does not move it (where nothing
    # was checked).
    for d in ("cwd", "elsewhere"):
        (tmp_path / d).mkdir()
    monkeypatch.chdir(tmp_path / "cwd")
    _isolated_env(monkeypatch, NUMBA_CACHE_DIR="relnumba")
    assert _cache.cache_root() == tmp_path / "cwd" / "relnumba" / "cbfverify"
    lay = _cache.layout()
    assert not lay.private and lay.key_dir == tmp_path / "cwd" / "relnumba" / "cbfverify" / lay.key
    monkeypatch.chdir(tmp_path / "elsewhere")
    fn = _kernels._margin.py_func
    loc = _cache._KeyedLocator.from_function(fn, fn.__code__.co_filename)
    assert Path(loc.get_cache_path()).is_relative_to(lay.numba_dir)
    assert list((tmp_path / "elsewhere").iterdir()) == []


def test_build_info_names_the_key_and_the_canary():
    cv.ecbf_constraint([1.5, 0.2], [1.0, 0.0])
    info = _cache.build_info()
    assert info["key"] == _cache.layout().key and len(info["key"]) == 32
    assert info["canary"]["ecbf_batch"] == "passed" and info["canary_passed"] is True
    assert info["numba"] and info["sources"] >= 20
    json.dumps(info)


def test_verify_report_header_carries_the_cache(monkeypatch):
    from cbfverify import verify

    rep = verify.run(verify.CheckContext(seed=0, quick=True), select=["cache"])
    meta = rep.meta["kernel_cache"]
    assert meta["key"] == _cache.layout().key and meta["canary_passed"] is True
    header = rep.table().split("\n\n")[0].splitlines()
    assert any(line.startswith("kernel_cache: key=" + meta["key"]) for line in header[:3])
    assert "kernel_cache: key=" in rep.markdown()
    assert rep.to_dict()["meta"]["kernel_cache"]["key"] == meta["key"]
    assert rep.claim("cache-integrity").verdict == "confirmed"
    assert rep.claim("kernel-canary").verdict == "confirmed"


# ---- the canary -----------------------------------------------------------------------------------------------


def test_canary_states_cover_every_branch():
    p, v, u = _canary.filter_arrays(1.0, 2.0, 0.0, 0.0, 1.0)
    n = len(p)
    strict = (np.zeros((n, 2)), np.zeros(n, dtype=np.bool_))
    moderate = (np.zeros((n, 2)), np.zeros(n, dtype=np.bool_))
    _kernels._filter_batch_strict_nb(p, v, u, *strict, 1.0, 2.0, 0.0, 0.0, 1.0, 1e-10)
    _kernels._filter_batch_moderate_nb(p, v, u, *moderate, 1.0, 2.0, 0.0, 0.0, 1.0, 1e-10)
    with np.errstate(all="ignore"):
        norm = np.hypot(u[:, 0], u[:, 1])
        d2 = 4 * np.einsum("ij,ij->i", p, p)
        sat = np.where(norm[:, None] > 2, u * (2 / norm[:, None]), u)
    ok = ~moderate[1]
    assert (norm[ok] > 2.0).any() and (norm[ok] <= 2.0).any()                      # saturation, both sides
    assert (d2[ok] < 1e-10).any()                                                   # the safeguard fires
    moved = np.any(moderate[0] != sat, axis=1)
    assert (moved & ok).any() and (~moved & ok & (d2 >= 1e-10)).any()               # projection on and off
    assert moderate[1].any() and (strict[1] & ~moderate[1]).any()                   # fallback; strict-only flags
    assert np.signbit(p).any()                                                      # signed zeros


def test_canary_protocol_recompiles_once_then_refuses():
    calls = {"recompile": 0}
    outcomes = iter([None])

    def recompile():
        calls["recompile"] += 1

    with pytest.warns(CacheWarning, match="was recompiled, which agrees"):
        _canary.first_use("test-ok-after-recompile", lambda: next(outcomes, "still wrong") if calls["recompile"]
                          else "wrong", recompile)
    assert _canary.status()["test-ok-after-recompile"] == "recompiled" and calls["recompile"] == 1
    with pytest.raises(VerificationError, match="after its cache was discarded and it was recompiled"):
        _canary.first_use("test-always-wrong", lambda: "state 0 differs", recompile)
    with pytest.raises(VerificationError):  # and on every later call, without re-running
        _canary.first_use("test-always-wrong", lambda: None, recompile)
    assert calls["recompile"] == 2
    for name in ("test-ok-after-recompile", "test-always-wrong"):
        _canary._reset_for_tests(name)


def _broken_ecbf(dx, dy, vx, vy, lam, r):
    # eq. (12) with 3 lambda for 4 lambda: what formulas.py said when the stale kernel was compiled.
    b = -(2 * (vx * vx + vy * vy) + 3 * lam * (dx * vx + dy * vy) + lam * lam * (dx * dx + dy * dy - r * r))
    return 2 * dx, 2 * dy, b


def test_canary_catches_compiled_code_that_disagrees_with_its_source(monkeypatch):
    # Make the Python source of _ecbf say something the compiled kernels do not: exactly the
    # situation of a stale cached kernel. The canary must find it, recompile, and refuse.
    monkeypatch.setattr(_canary, "_INTERPRETED", {id(_kernels._ecbf): (_kernels._ecbf, _broken_ecbf)})
    for name in ("ecbf_batch", "filter_batch(moderate)", "filter_batch(strict)"):
        _canary._reset_for_tests(name)
        monkeypatch.setattr(_kernels, "_PENDING", _kernels._PENDING | {name})
        recompiled: list = []
        monkeypatch.setattr(_canary, "discard_and_recompile", recompiled.append)
        with pytest.raises(VerificationError, match="disagrees with its own Python source"):
            _canary.kernel_first_use(name)
        assert recompiled, name
        _canary._reset_for_tests(name)


def test_kernel_canary_row_fails_on_a_wrong_kernel(monkeypatch):
    from cbfverify.checks import cache as cache_check

    monkeypatch.setattr(_canary, "_INTERPRETED", {id(_kernels._ecbf): (_kernels._ecbf, _broken_ecbf)})
    monkeypatch.setattr(_canary, "discard_and_recompile", lambda d: None)
    for name in _canary.kernel_names():
        _canary._reset_for_tests(name)
    claim = cache_check.canary_claim()
    assert claim.verdict == "refuted" and "disagrees with its own Python source" in claim.evidence
    assert claim.subject == "toolkit" and claim.counterexample["failure"]
    for name in _canary.kernel_names():
        _canary._reset_for_tests(name)
    monkeypatch.undo()
    assert cache_check.canary_claim().verdict == "confirmed"


def test_scalar_canary_compares_with_the_interpreted_kernel(monkeypatch):
    params = cv.FilterParams(lam=0.7, u_max=1.5, obstacle_center=(0.3, -0.2), obstacle_radius=1.3)
    f = cv.scalar_filter(params)
    assert _canary.scalar_problem(f, params) is None
    # Against a source that says otherwise (a stale kernel's situation) it reports the state.
    monkeypatch.setattr(_canary, "_INTERPRETED", {id(_kernels._ecbf): (_kernels._ecbf, _broken_ecbf)})
    assert "scalar filter on state" in _canary.scalar_problem(f, params)


def test_cache_integrity_row_fails_on_broken_inputs(tmp_path):
    from cbfverify.checks import cache as cache_check

    lay = _cache.layout()
    assert cache_check.integrity_claim(lay).verdict == "confirmed"
    # A key that leaves out formulas.py, which the kernels compile.
    partial = [p for p in _cache.kernel_sources() if p.name != "formulas.py"]
    cv.safety_filter([1.0, 2.0], [0.0, 0.0], [0.0, 0.0])
    bad = cache_check.integrity_claim(lay, sources=partial)
    assert bad.verdict == "refuted" and "formulas.py" in bad.evidence
    # A key directory holding a file others can write, and a library whose hash is not the recorded one.
    key_dir = tmp_path / "root" / "k"
    for sub in ("numba", "c"):
        (key_dir / sub).mkdir(parents=True, mode=0o700)
    (tmp_path / "root").chmod(0o700)
    key_dir.chmod(0o700)
    fake = _cache.CacheLayout("k", tmp_path / "root", key_dir, False, None)
    assert cache_check.integrity_claim(fake).verdict == "confirmed"
    lib = key_dir / "c" / f"cbf_filter_{'a' * 24}-{'0' * 16}.so"
    lib.write_bytes(b"\x7fELF...")
    (key_dir / "c" / f"cbf_filter_{'a' * 24}.sha256").write_text("0" * 64 + "\n")
    bad = cache_check.integrity_claim(fake)
    assert bad.verdict == "refuted" and "SHA-256" in bad.evidence
    lib.unlink()
    (key_dir / "numba" / "x").mkdir()
    (key_dir / "numba" / "x").chmod(0o757)
    assert "writable by group or others" in cache_check.integrity_claim(fake).evidence


# ---- the C library cache --------------------------------------------------------------------------------------

needs_cc = pytest.mark.skipif(not HAS_CC, reason="no C compiler")


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    """One compiled library, copied instead of recompiled by the tests below (compiling takes seconds)."""
    if not HAS_CC:
        pytest.skip("no C compiler")
    d = tmp_path_factory.mktemp("pristine")
    d.chmod(0o700)
    cf = codegen.c_filter(directory=d)
    return cf


@pytest.fixture
def fast_compile(pristine, monkeypatch):
    builds = []

    def copy(source, compiler, target):
        builds.append(target)
        shutil.copyfile(pristine.library, target)

    monkeypatch.setattr(codegen, "_compile", copy)
    return builds


def _fresh_dir(tmp_path: Path, pristine) -> Path:
    d = tmp_path / "c"
    d.mkdir(mode=0o700)
    shutil.copyfile(pristine.library, d / pristine.library.name)
    (d / pristine.library.name).chmod(0o600)
    sidecar = d / f"cbf_filter_{pristine.key[:24]}.sha256"
    sidecar.write_text(pristine.sha256 + "\n")
    sidecar.chmod(0o600)
    return d


def _truncate(b: bytes) -> bytes:
    return b[: len(b) // 3]


def _flip(b: bytes) -> bytes:
    i = len(b) // 2
    return b[:i] + bytes([b[i] ^ 0x40]) + b[i + 1:]


@needs_cc
@pytest.mark.parametrize("corrupt", [_truncate, _flip, lambda b: b"", lambda b: os.urandom(4096)],
                         ids=["truncated", "flipped", "empty", "garbage"])
def test_a_corrupted_library_is_never_loaded_but_rebuilt(tmp_path, pristine, fast_compile, monkeypatch, corrupt):
    d = _fresh_dir(tmp_path, pristine)
    lib = d / pristine.library.name
    lib.write_bytes(corrupt(lib.read_bytes()))
    loaded = []
    real_load = codegen._load
    monkeypatch.setattr(codegen, "_load", lambda path: (loaded.append(path.read_bytes()), real_load(path))[1])
    cf = codegen.c_filter(directory=d)
    assert cf.compiled and len(fast_compile) == 1
    assert all(codegen.hashlib.sha256(b).hexdigest() == pristine.sha256 for b in loaded)
    p = np.array([[1.5, 0.2]])
    assert np.array_equal(cf(p, [[1.0, 0.0]], [[0.0, 0.0]]), cv.safety_filter(p, [[1.0, 0.0]], [[0.0, 0.0]]))


@needs_cc
@pytest.mark.parametrize("sidecar", ["", "not a hash", "f" * 64], ids=["empty", "garbage", "other-hash"])
def test_a_bad_sidecar_means_a_rebuild(tmp_path, pristine, fast_compile, sidecar):
    d = _fresh_dir(tmp_path, pristine)
    (d / f"cbf_filter_{pristine.key[:24]}.sha256").write_text(sidecar)
    cf = codegen.c_filter(directory=d)
    assert cf.compiled and cf.sha256 == pristine.sha256


@needs_cc
def test_an_intact_library_is_loaded_after_its_hash_is_checked(tmp_path, pristine, fast_compile):
    d = _fresh_dir(tmp_path, pristine)
    cf = codegen.c_filter(directory=d)
    assert not cf.compiled and not fast_compile and cf.sha256 == pristine.sha256


@needs_cc
@pytest.mark.parametrize("how", ["group-writable", "foreign-owner"])
def test_a_planted_library_is_refused(tmp_path, pristine, fast_compile, monkeypatch, how):
    d = _fresh_dir(tmp_path, pristine)
    lib = d / pristine.library.name
    if how == "group-writable":
        lib.chmod(0o664)
    else:
        real = os.geteuid()
        monkeypatch.setattr(_cache, "check_file", lambda path: (
            f"{path} is owned by uid {real + 1}, not by the current user (uid {real})" if path == lib else None))
    monkeypatch.setattr(codegen, "_PRIVATE", [])
    loaded = []
    real_load = codegen._load
    monkeypatch.setattr(codegen, "_load", lambda path: (loaded.append(path), real_load(path))[1])
    with pytest.warns(CacheWarning, match="not using the C library cache"):
        cf = codegen.c_filter(directory=d)
    assert lib not in loaded and cf.library.parent != d and cf.compiled


@needs_cc
def test_a_library_failing_its_self_check_is_rebuilt_once_then_refused(tmp_path, pristine, fast_compile,
                                                                        monkeypatch):
    d = _fresh_dir(tmp_path, pristine)
    verdicts = iter(["state 3 differs"])
    monkeypatch.setattr(codegen._canary, "c_library_problem", lambda raw, prm: next(verdicts, None))
    cf = codegen.c_filter(directory=d)
    assert cf.compiled and len(fast_compile) == 1  # rebuilt once, then accepted
    (tmp_path / "again").mkdir()
    d2 = _fresh_dir(tmp_path / "again", pristine)
    monkeypatch.setattr(codegen._canary, "c_library_problem", lambda raw, prm: "state 3 differs")
    with pytest.raises(VerificationError, match="disagrees with the reference kernel"):
        codegen.c_filter(directory=d2)
    assert not list(d2.glob("*.so"))  # the refused library is not left to be loaded next time
    codegen._canary._STATUS.pop("c_library", None)
    codegen._canary.record("c_library", "passed")


@needs_cc
@pytest.mark.parametrize("other", [FilterParams(eps=1e-12), FilterParams(eps=1e-8)], ids=["eps=1e-12", "eps=1e-8"])
def test_a_valid_library_of_other_parameters_in_this_ones_place_is_rebuilt(tmp_path, pristine, other):
    # A review: a library built for eps = 1e-12, planted in Table I's place with a matching
    # sidecar, passed the 13 canary states (none of them tells the two safeguards apart) and
    # was used: at p = (3e-6, 0) it projected where the safeguard must fire.
    d = _fresh_dir(tmp_path, pristine)
    built = codegen.c_filter(other, directory=tmp_path / "other")
    assert codegen._self_check(codegen._load(built.library), built.library, FilterParams()) is not None
    for f in d.glob("*.so"):
        f.unlink()
    data = built.library.read_bytes()
    digest = hashlib.sha256(data).hexdigest()
    planted = d / f"cbf_filter_{pristine.key[:24]}-{digest[:16]}.so"
    planted.write_bytes(data)
    planted.chmod(0o700)
    (d / f"cbf_filter_{pristine.key[:24]}.sha256").write_text(digest + "\n")
    cf = codegen.c_filter(directory=d)
    assert cf.compiled and cf.sha256 == pristine.sha256
    p, v, u = [3e-6, 0.0], [0.0, 0.0], [0.0, 0.0]  # ||A||^2 = 3.6e-11 < eps = 1e-10: the safeguard fires
    assert np.array_equal(cf(p, v, u), safety_filter(p, v, u))


@needs_cc
def test_the_canary_tells_the_safeguard_of_another_eps_apart(pristine):
    # Without the parameter check, the canary's own states at this eps catch a library of another.
    other = codegen.c_filter(FilterParams(eps=1e-12), directory=pristine.library.parent.parent / "eps12")
    dll = codegen._load(other.library)
    fn = dll.cbfverify_filter_batch
    fn.restype = ctypes.c_longlong
    fn.argtypes = [ctypes.c_void_p] * 5 + [ctypes.c_longlong]

    def raw(p, v, u, out, flags):
        return int(fn(p.ctypes.data, v.ctypes.data, u.ctypes.data, out.ctypes.data, flags.ctypes.data, p.shape[0]))

    assert codegen._canary.c_library_problem(raw, FilterParams(eps=1e-12)) is None
    assert "state 13" in codegen._canary.c_library_problem(raw, FilterParams())


@needs_cc
def test_an_unwritable_cache_compiles_in_a_private_directory(tmp_path, pristine, fast_compile, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("")
    monkeypatch.setattr(codegen, "_PRIVATE", [])
    with pytest.warns(CacheWarning, match="private temporary directory"):
        cf = codegen.c_filter(directory=blocker / "c")
    assert cf.library.is_file() and blocker not in cf.library.parents
    # And with no temporary directory either: a SolverError, never a raw OSError.
    monkeypatch.setattr(codegen, "_PRIVATE", [])
    monkeypatch.setattr(codegen.tempfile, "mkdtemp", lambda **kw: (_ for _ in ()).throw(PermissionError(13, "ro")))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CacheWarning)
        with pytest.raises(SolverError, match="no private temporary directory"):
            codegen.c_filter(directory=blocker / "c")


@needs_cc
def test_the_private_directory_obeys_the_ancestor_rule(tmp_path, pristine, fast_compile, monkeypatch):
    # A review: with the cache refused, the library was compiled into, and loaded from, a
    # mkdtemp directory under a TMPDIR writable by others without the sticky bit, which they
    # could rename and replace. Now nothing is built there: a SolverError names both reasons.
    blocker = tmp_path / "file"
    blocker.write_text("")
    bad_tmp = tmp_path / "shared-tmp"
    bad_tmp.mkdir()
    bad_tmp.chmod(0o777)
    monkeypatch.setattr(codegen, "_PRIVATE", [])
    monkeypatch.setattr(codegen.tempfile, "tempdir", str(bad_tmp))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CacheWarning)
        with pytest.raises(SolverError, match="cannot be trusted either .*writable by group or others"):
            codegen.c_filter(directory=blocker / "c")
    assert not list(bad_tmp.rglob("*.so")) and not fast_compile
    # The same TMPDIR made private (sticky is enough, as /tmp): the library is built there.
    bad_tmp.chmod(0o1777)
    monkeypatch.setattr(codegen, "_PRIVATE", [])
    with pytest.warns(CacheWarning, match="private temporary directory"):
        cf = codegen.c_filter(directory=blocker / "c")
    assert bad_tmp in cf.library.parents


def test_bench_skips_closed_form_c_when_the_library_cannot_be_built(monkeypatch):
    from cbfverify import bench

    def fail(*args, **kwargs):
        raise SolverError("cannot write the compiled filter into /ro: read-only file system")

    monkeypatch.setattr(codegen, "c_filter", fail)
    monkeypatch.setattr(codegen, "find_compiler", lambda: "/usr/bin/cc")
    res = bench.run_bench(bench.BenchConfig(calls=10, batches=2, methods=("closed-form-python", "closed-form-c"),
                                            min_seconds=0.0))
    c = res.method("closed-form-c")
    assert c.skipped and "read-only" in c.skipped and c.mean_us is None


# ---- subprocesses: a copy of the package edited as a developer would --------------------------------------------


def _run(pkg_parent: Path, cache: Path, code: str, **env: str) -> dict:
    environ = {k: v for k, v in os.environ.items() if not k.startswith(("NUMBA_", "XDG_CACHE"))}
    environ.update({"PYTHONPATH": str(pkg_parent), "XDG_CACHE_HOME": str(cache), "PYTHONDONTWRITEBYTECODE": "1"},
                   **env)
    script = textwrap.dedent("""
        import json, warnings
        warnings.simplefilter("always")
        import cbfverify as cv
        from cbfverify import _cache
        out = {"file": cv.__file__}
    """) + textwrap.dedent(code) + "\nout['info'] = _cache.build_info()\nprint(json.dumps(out))\n"
    res = subprocess.run([sys.executable, "-c", script], env=environ, capture_output=True, text=True, timeout=600,
                         cwd=str(pkg_parent))
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert Path(out["file"]).resolve().parent == (pkg_parent / "cbfverify").resolve()
    out["stderr"] = res.stderr
    return out


ECBF = "out['b'] = float(cv.ecbf_constraint([1.5, 0.2], [1.0, 0.0])[1])\n"
C_B = ("from cbfverify import codegen\n"
       "out['u'] = codegen.c_filter()([-1.5, 0.2], [2.0, 0.0], [0.3, 0.0]).tolist()\n")


def test_a_restored_formula_gives_the_restored_value(tmp_path):
    # Issue 20's reproduction: 4 lambda -> 3 lambda in formulas.ecbf_coefficients, run, restore
    # the file byte for byte, run again in a fresh process: the restored value, not the stale one.
    pkg = _copy_package(tmp_path / "src")
    formulas = pkg / "formulas.py"
    original = formulas.read_bytes()
    code = ECBF + (C_B if HAS_CC else "")
    formulas.write_bytes(original.replace(MUTATION[0].encode(), MUTATION[1].encode()))
    mutated = _run(pkg.parent, tmp_path / "cache", code)
    formulas.write_bytes(original)
    restored = _run(pkg.parent, tmp_path / "cache", code)
    assert mutated["b"] == pytest.approx(-7.79, abs=1e-12) and restored["b"] == -9.29
    assert restored["b"] == float(cv.ecbf_constraint([1.5, 0.2], [1.0, 0.0])[1])
    assert mutated["info"]["key"] != restored["info"]["key"] == _cache.layout().key
    if HAS_CC:
        want = cv.safety_filter([-1.5, 0.2], [2.0, 0.0], [0.3, 0.0]).tolist()
        assert restored["u"] == want and mutated["u"] != want
    # Both keys' directories exist side by side; the restored run read only its own.
    assert sorted(p.name for p in (tmp_path / "cache" / "cbfverify").iterdir()) == sorted(
        [mutated["info"]["key"], restored["info"]["key"]])


@pytest.mark.slow  # two subprocesses compiling cold (~12 s); the in-process canary tests above are the fast ones
def test_the_canary_replaces_a_planted_stale_kernel(tmp_path):
    # A stale kernel put under the *current* key (the mutated run's directory renamed to the
    # restored key's name): numba loads it, the canary catches it, recompiles, and the
    # restored value comes out.
    pkg = _copy_package(tmp_path / "src")
    formulas = pkg / "formulas.py"
    original = formulas.read_bytes()
    formulas.write_bytes(original.replace(MUTATION[0].encode(), MUTATION[1].encode()))
    mutated = _run(pkg.parent, tmp_path / "cache", ECBF)
    formulas.write_bytes(original)
    root = tmp_path / "cache" / "cbfverify"
    (root / mutated["info"]["key"]).rename(root / _cache.content_key(pkg))
    restored = _run(pkg.parent, tmp_path / "cache", ECBF)
    assert restored["b"] == -9.29
    assert restored["info"]["canary"]["ecbf_batch"] == "recompiled"
    assert "disagreed with its own Python source" in restored["stderr"]
    # The recompiled kernel was written back: the next process passes without recompiling.
    again = _run(pkg.parent, tmp_path / "cache", ECBF)
    assert again["b"] == -9.29 and again["info"]["canary"]["ecbf_batch"] == "passed"


def test_import_works_without_a_writable_home_or_cache(tmp_path):
    # HOME and the cache root unusable (a file where a directory should be: read-only for
    # root too): cbfverify imports, computes, and says why once.
    blocker = tmp_path / "file"
    blocker.write_text("")
    out = _run(PACKAGE.parent, blocker, ECBF, HOME=str(blocker))
    assert out["b"] == -9.29 and out["info"]["private"] and out["info"]["cache_dir"]
    assert out["stderr"].count("CacheWarning") == 1 and "private temporary directory" in out["stderr"]
    assert not Path(out["info"]["cache_dir"]).exists()  # removed at exit


def test_no_directory_at_all_means_no_disk_cache(monkeypatch, fresh_layout):
    monkeypatch.setattr(_cache, "_usable_key_dir", lambda root, key: f"{root} is read-only")
    with pytest.warns(CacheWarning, match="private temporary directory"):
        assert _cache.layout().private
    _cache._reset_for_tests()
    monkeypatch.setattr(_cache, "_private_root", lambda: None)
    with pytest.warns(CacheWarning, match="without a disk cache"):
        lay = _cache.layout()
    assert lay.key_dir is None and lay.numba_dir is None
    # A function decorated now gets no disk cache, and works.
    import numba

    fn = numba.njit(cache=True)(_kernels._margin.py_func)
    assert fn(2.0, 1.0, 3.0) == 5.0
    assert type(fn._cache).__name__ == "NullCache"
