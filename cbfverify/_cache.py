"""The one owner of cbfverify's compiled artefacts on disk: content-keyed, private, verified.

Two kinds of compiled code are cached between processes: numba's kernels (the
batch and scalar paths, Monte Carlo, intersample, several obstacles, the sweeps)
and the casadi-generated C library of :mod:`cbfverify.codegen`. Both live under
one *cache root*, ``$XDG_CACHE_HOME/cbfverify`` (``~/.cache/cbfverify`` when the
variable is unset, empty or relative: the XDG Base Directory specification says a
relative path is to be ignored), in one directory per *content key*::

    <root>/<key>/numba/cbfverify/...   numba's index and data files
    <root>/<key>/c/cbf_filter_*.so     the C library, with its SHA-256 sidecar

**The content key** (:func:`content_key`) is a SHA-256 of the package version,
the numba, llvmlite and numpy versions, the interpreter and machine, and the bytes
of every *kernel source* (:func:`kernel_sources`): each ``.py`` file of the
package that imports numba, discovered at run time (so a module split or a new
kernel module is covered without a list to maintain), and every cbfverify module
those import, transitively. A function numba compiles is either a dispatcher of
such a module or a plain function that such a module hands to ``numba.njit``
(``_kernels._jit(formulas.ecbf_coefficients)``): both are in files of that set,
and so are the globals they read. numba's own ``cache=True`` keys an entry to the
source file of the function only, not to the files of the functions it inlines:
editing :mod:`cbfverify.formulas` left the batch kernels of ``_kernels.py`` in
place (issue 20). Here any edit to any kernel source gives another key, hence
another, empty directory; an old key's directory is never read. When a new key's
directory is created, key directories unused for :data:`PRUNE_AFTER_DAYS` days are
removed (each use touches its directory).

**Security model** (issue 14 item 2). numba's cache files are pickles and the C
library runs its constructors when loaded: whoever can write the cache can run
code as the user. So every ancestor of the root, up to ``/`` (the root's path is
made absolute and its symbolic links resolved first, and that resolved path is the
one used from then on), must be owned by the user or by root and not be writable by
group or others unless its sticky bit is set (``/tmp``: others cannot rename what is
ours in it), OpenSSH's ``StrictModes`` rule (:func:`check_ancestors`), since whoever
can write an ancestor can rename the root away and put a tree of their own in its
place. Every directory from the root down (root, key directory, the numba
and C directories) is created mode 0700 (missing ancestors too) and must be a real
directory (not a symbolic link), owned by the current user and not writable by
group or others (one of ours that others can merely read is closed to 0700); every
file in the key directory must be owned by the user (one of ours that others could
write, as numba leaves them under umask 000, has those bits removed: the 0700 key
directory never let anyone reach it); the C library's SHA-256 is recorded when it
is built and verified before it is loaded. A root that fails these checks, or cannot be created or
written (read-only HOME), is not used: a :class:`~cbfverify.errors.CacheWarning`
says why, once, and this process uses a private directory made by
:func:`tempfile.mkdtemp` (mode 0700, removed at exit) instead. If even that
fails, numba runs without a disk cache for cbfverify's kernels.

``NUMBA_CACHE_DIR``, if set, moves the root to ``$NUMBA_CACHE_DIR/cbfverify``
(the content key still applies; numba's other users keep their own layout). A
relative ``NUMBA_CACHE_DIR`` means what it means to numba, a directory relative to
the current one, taken once, when the layout is computed (at import): a later
``os.chdir`` does not move this process's cache, as it would move numba's. The
key is installed through numba's cache-locator API (a locator class put first in
numba's list, used for files of this package only), so the import order of numba
does not matter and other packages' numba caches are untouched.

:func:`build_info` is the summary that ``cbfverify verify`` puts into every
report (``meta["kernel_cache"]``): the key, the directories, whether the canary
(:mod:`cbfverify._canary`) passed, the numba version.
"""

from __future__ import annotations

import atexit
import contextlib
import functools
import hashlib
import os
import platform
import re
import shutil
import stat
import sys
import tempfile
import threading
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import llvmlite
import numba
import numpy as np
from numba.core import caching as _nb_caching

from cbfverify._version import __version__
from cbfverify.errors import CacheWarning

__all__ = [
    "CacheLayout",
    "build_info",
    "cache_root",
    "check_ancestors",
    "check_directory",
    "check_file",
    "content_key",
    "ensure_private_directory",
    "kernel_sources",
    "layout",
    "source_digests",
]

#: The package directory whose ``.py`` files the key covers.
PACKAGE_DIR = Path(__file__).resolve().parent

# Bump when the layout under a key changes, so that an older layout is never read.
_LAYOUT_VERSION = "1"

# Import statements are found line by line (a regex over whole files took ~10 ms, and the
# key is computed at every import); an example in a docstring that looks like an import
# statement counts too, which can only add a file to the key: the safe side.
_FROM = re.compile(r"from\s+cbfverify((?:\.\w+)*)\s+import\s+(.*)", re.S)
_IMPORT = re.compile(r"import\s+cbfverify((?:\.\w+)+)")


def _import_statements(text: str) -> tuple[str, ...]:
    out = []
    # Only the lines that hold "import", found with str.find (in C): splitting every file into
    # lines and looping over all of them in Python cost ~8 ms of the key at every import.
    n = len(text)
    i = text.find("import")
    while i >= 0:
        start = text.rfind("\n", 0, i) + 1
        end = text.find("\n", i)
        end = n if end < 0 else end
        stmt = text[start:end].strip()
        if stmt.startswith(("from ", "import ")):
            if "(" in stmt and ")" not in stmt:  # a parenthesised import over several lines
                close = text.find(")", end)
                stop = n if close < 0 else text.find("\n", close)
                rest = text[end + 1:n if stop < 0 else stop].split("\n") if end < n else []
                stmt = " ".join([stmt, *rest])
            out.append(stmt)
        i = text.find("import", end)
    return tuple(out)


def _imports_numba(statements: tuple[str, ...]) -> bool:
    return any(s.startswith(("import numba", "from numba")) for s in statements)


def _imported_modules(modules: dict[str, Path], statements: tuple[str, ...]) -> set[Path]:
    """The package's modules that ``statements`` import; ``modules`` maps dotted names (``checks.sweeps``) to files."""
    out: set[Path] = set()
    for stmt in statements:
        if "cbfverify" not in stmt:
            continue
        m = _IMPORT.match(stmt)
        if m is not None:
            found = modules.get(m.group(1).strip("."))
            if found is not None:
                out.add(found)
            continue
        m = _FROM.match(stmt)
        if m is None:
            continue
        base = m.group(1).strip(".")
        found = modules.get(base)
        if found is not None:
            out.add(found)
        # `from cbfverify import formulas`: the imported names may be modules themselves.
        names = re.sub(r"#[^\n]*", "", m.group(2)).replace("(", " ").replace(")", " ")
        for name in re.findall(r"\w+", names):
            sub = modules.get(f"{base}.{name}" if base else name)
            if sub is not None:
                out.add(sub)
    return out


def kernel_sources(package_dir: Path | None = None) -> tuple[Path, ...]:
    """Every source file a compiled kernel can depend on, discovered from the files themselves.

    The ``.py`` files of the package (subpackages included) that import numba, and
    the cbfverify modules they import, transitively (``formulas.py``, whose
    functions ``_kernels.py`` compiles, is one of them; so is ``rounding.py``).
    """
    return tuple(_kernel_source_bytes(package_dir))


def _kernel_source_bytes(package_dir: Path | None = None) -> dict[Path, bytes]:
    """:func:`kernel_sources` with each file's bytes, sorted by path: every file is read once for the key."""
    root = PACKAGE_DIR if package_dir is None else Path(package_dir)
    raw: dict[Path, bytes] = {}
    # Each file's import statements, found once (the discovery asks whether it imports numba,
    # then what it imports); () for a file that names neither numba nor cbfverify.
    statements: dict[Path, tuple[str, ...]] = {}
    modules: dict[str, Path] = {}
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root).parts
        if "__pycache__" in rel:
            continue
        try:
            data = path.read_bytes()
            # read_text's decoding and universal newlines, on the bytes the digest hashes.
            text = data.decode("utf-8")
        except (OSError, UnicodeDecodeError):
            continue
        if "\r" in text:
            text = text.replace("\r\n", "\n").replace("\r", "\n")
        raw[path] = data
        statements[path] = _import_statements(text) if ("numba" in text or "cbfverify" in text) else ()
        dotted = rel[:-1] if rel[-1] == "__init__.py" else (*rel[:-1], rel[-1][:-3])
        modules[".".join(dotted)] = path
    todo = [p for p, st in statements.items() if _imports_numba(st)]
    seen = set(todo)
    while todo:
        path = todo.pop()
        for dep in _imported_modules(modules, statements[path]):
            if dep not in seen:
                seen.add(dep)
                todo.append(dep)
    return {p: raw[p] for p in sorted(seen)}


def source_digests(package_dir: Path | None = None) -> dict[str, str]:
    """SHA-256 (hex) of each kernel source, by path relative to the package's parent."""
    root = PACKAGE_DIR if package_dir is None else Path(package_dir)
    return {path.relative_to(root.parent).as_posix(): hashlib.sha256(data).hexdigest()
            for path, data in _kernel_source_bytes(root).items()}


def _environment() -> list[str]:
    # Everything besides our sources that decides what numba and the compiler emit.
    return [
        f"layout={_LAYOUT_VERSION}",
        f"cbfverify={__version__}",
        f"numba={numba.__version__}",
        f"llvmlite={llvmlite.__version__}",
        f"numpy={np.__version__}",
        f"python={sys.implementation.cache_tag}:{sys.version}",
        f"machine={platform.machine()}:{sys.platform}",
    ]


def content_key(package_dir: Path | None = None) -> str:
    """The content key: 32 hex digits (128 bits) of the SHA-256 described in the module docstring.

    ``package_dir`` (tests) computes it for another copy of the package.
    """
    h = hashlib.sha256()
    for item in _environment():
        h.update(item.encode() + b"\0")
    for rel, digest in sorted(source_digests(package_dir).items()):
        h.update(f"{rel}\0{digest}\0".encode())
    return h.hexdigest()[:32]


def _resolved(path: Path) -> Path:
    """``path`` made absolute, with its symbolic links (and ``..``) resolved as far as it exists."""
    try:
        return path.resolve()
    except (OSError, RuntimeError):  # a symlink loop (RuntimeError before Python 3.13)
        # Left as named: the ancestor check then fails on the looping component, with its reason.
        return path.absolute()


def cache_root() -> Path:
    """The cache root (not checked): ``$NUMBA_CACHE_DIR/cbfverify`` if set, else ``$XDG_CACHE_HOME/cbfverify``.

    ``~/.cache/cbfverify`` when ``XDG_CACHE_HOME`` is unset, empty or relative (the
    XDG Base Directory specification: "If an implementation encounters a relative path
    in any of these variables it should consider the path invalid and ignore it").
    A relative ``NUMBA_CACHE_DIR`` is relative to the current directory, as numba reads it.

    The path returned is absolute and its parent is resolved (:meth:`pathlib.Path.resolve`);
    the last component, ``cbfverify``, is left as named, so that a symbolic link there is
    still refused by :func:`check_directory`. The directories :func:`check_ancestors`
    inspects are thus the very ones every later access goes through: a symbolic link on
    the way, which another user might re-point after the check, is never followed again.
    """
    numba_dir = os.environ.get("NUMBA_CACHE_DIR")
    if numba_dir:
        base = Path(numba_dir)
    else:
        xdg = os.environ.get("XDG_CACHE_HOME", "")
        base = Path(xdg) if os.path.isabs(xdg) else Path.home() / ".cache"
    return _resolved(base) / "cbfverify"


def check_directory(path: Path) -> str | None:
    """Why ``path`` may not hold compiled code, or ``None`` when it may.

    It must exist as a real directory (``lstat``: a symbolic link is refused), be
    owned by the current user, and not be writable by group or others.
    """
    try:
        st = os.lstat(path)
    except OSError as err:
        return f"{path} cannot be inspected ({err.strerror})"
    if stat.S_ISLNK(st.st_mode):
        return f"{path} is a symbolic link"
    if not stat.S_ISDIR(st.st_mode):
        return f"{path} is not a directory"
    return _owner_problem(path, st)


def check_file(path: Path) -> str | None:
    """Why the file ``path`` may not be loaded, or ``None``: a regular file of ours, not group/other-writable."""
    try:
        st = os.lstat(path)
    except OSError as err:
        return f"{path} cannot be inspected ({err.strerror})"
    if not stat.S_ISREG(st.st_mode):
        return f"{path} is not a regular file"
    return _owner_problem(path, st)


def _owner_problem(path: Path, st: os.stat_result) -> str | None:
    if not hasattr(os, "geteuid"):  # pragma: no cover - Windows: ownership is an ACL matter there
        return None
    uid = os.geteuid()
    if st.st_uid != uid:
        return f"{path} is owned by uid {st.st_uid}, not by the current user (uid {uid})"
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        return f"{path} is writable by group or others (mode {stat.S_IMODE(st.st_mode):04o})"
    return None


def check_ancestors(path: Path) -> str | None:
    """Why another user could swap ``path`` for a tree of theirs through one of its ancestors, or ``None``.

    Every existing ancestor of ``path`` (its parent, resolved, up to ``/``) must be a
    directory owned by the current user or by root, and not be writable by group or
    others unless its sticky bit is set: OpenSSH's ``StrictModes`` rule. Whoever can
    write a directory can rename any entry of it and put another in its place (a
    symbolic link to a tree they own) however private the entry itself is; in a sticky
    directory (``/tmp``) only the entry's owner, the directory's owner and root can,
    hence the owner rule. Root is trusted: it can run code as the user anyway.

    Ancestors that do not exist (yet) are skipped, and so is one that is not a
    directory: :func:`ensure_private_directory` creates the missing ones mode 0700,
    or fails to, and checks again once they exist.
    """
    if not hasattr(os, "geteuid"):  # pragma: no cover - Windows: ownership is an ACL matter there
        return None
    uid = os.geteuid()
    parent = _resolved(Path(path).parent)
    for d in (parent, *parent.parents):
        try:
            st = os.lstat(d)
        except (FileNotFoundError, NotADirectoryError):
            continue
        except OSError as err:
            return f"{d}, an ancestor of {path}, cannot be inspected ({err.strerror})"
        if stat.S_ISLNK(st.st_mode):
            # Resolved a moment ago: the link was put there since (or it loops).
            return f"{d}, an ancestor of {path}, is a symbolic link"
        if not stat.S_ISDIR(st.st_mode):
            continue
        if st.st_uid not in (uid, 0):
            return (f"{d}, an ancestor of {path}, is owned by uid {st.st_uid}, neither the current user "
                    f"(uid {uid}) nor root: its owner could replace what it holds")
        if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH) and not st.st_mode & stat.S_ISVTX:
            return (f"{d}, an ancestor of {path}, is writable by group or others without the sticky bit "
                    f"(mode {stat.S_IMODE(st.st_mode):04o}): they could rename what it holds and put their own "
                    "in its place")
    return None


def ensure_private_directory(path: Path, *, ancestors: bool = True) -> str | None:
    """Create ``path`` (mode 0700, parents too) if absent, then :func:`check_directory` it and test a write.

    With ``ancestors`` (the default), :func:`check_ancestors` too, before anything is
    created (nothing is made in a directory others could rename it out of) and after
    (a missing ancestor in a sticky directory may have been made by someone else first).
    ``ancestors=False`` is for a path below a root already checked (see
    :meth:`_KeyedLocator.ensure_cache_path`).

    Returns the reason it cannot be used, or ``None``.
    """
    if ancestors:
        problem = check_ancestors(path)
        if problem is not None:
            return problem
    try:
        # Missing ancestors too are created 0700 one by one (Path.mkdir(parents=True) gives
        # them the umask's mode: under umask 000, a world-writable ~/.cache).
        missing = [p for p in (path, *path.parents) if not p.exists()]
        for p in reversed(missing):
            try:
                p.mkdir(mode=0o700)
            except FileExistsError:
                pass
    except OSError as err:
        return f"{path} cannot be created ({err.strerror})"
    problem = check_ancestors(path) if ancestors else None
    if problem is None:
        problem = check_directory(path)
    if problem is not None:
        return problem
    try:
        mode = stat.S_IMODE(os.lstat(path).st_mode)
        if mode & 0o077:
            # Ours and not writable by others, but readable or searchable by them (an older
            # root made under umask 022): closed, so that no file below is reachable by anyone else.
            os.chmod(path, mode & 0o700)
        tempfile.TemporaryFile(dir=path).close()
    except OSError as err:
        return f"{path} is not writable ({err.strerror})"
    return None


def _foreign_files(key_dir: Path) -> str | None:
    """Why an entry under ``key_dir`` must not be trusted, or ``None``; tightens entries of ours.

    A planted pickle or library would run code as the user when loaded, so every
    directory and file must be the user's. Directories must also not be writable by
    group or others. A *file* of ours that is (numba writes its files with the
    umask's mode: 0666 under umask 000) has its group/other write bits removed
    instead of being refused: the key directory has been 0700 since it was created
    (:func:`ensure_private_directory`, checked before this), so no one else could
    ever reach the file.
    """
    try:
        for dirpath, dirnames, filenames in os.walk(key_dir):
            for name in dirnames:
                problem = check_directory(Path(dirpath) / name)
                if problem is not None:
                    return problem
            for name in filenames:
                path = Path(dirpath) / name
                problem = check_file(path)
                if problem is not None and "writable by group or others" in problem:
                    try:
                        os.chmod(path, stat.S_IMODE(os.lstat(path).st_mode) & ~0o022)
                    except OSError as err:
                        return f"{problem}, and cannot be made private ({err.strerror})"
                    problem = check_file(path)
                if problem is not None:
                    return problem
    except OSError as err:  # pragma: no cover - os.walk swallows most errors itself
        return f"{key_dir} cannot be listed ({err.strerror})"
    return None


@dataclass(frozen=True, slots=True)
class CacheLayout:
    """Where this process keeps its compiled artefacts.

    Attributes
    ----------
    key
        The content key (:func:`content_key`).
    root
        The cache root in use: :func:`cache_root`, or a private temporary directory.
    key_dir
        ``root / key``; ``None`` when no directory could be used at all.
    private
        ``True`` when the root is a private temporary directory of this process.
    problem
        Why the default root was refused (``None`` when it is used).
    """

    key: str
    root: Path | None
    key_dir: Path | None
    private: bool
    problem: str | None

    @property
    def numba_dir(self) -> Path | None:
        """The numba part of the key directory."""
        return None if self.key_dir is None else self.key_dir / "numba"

    @property
    def c_dir(self) -> Path | None:
        """The C library's part of the key directory."""
        return None if self.key_dir is None else self.key_dir / "c"


_LOCK = threading.Lock()
_LAYOUT: CacheLayout | None = None
_WARNED: set[str] = set()


def warn_once(message: str) -> None:
    """Issue ``message`` as a :class:`CacheWarning` once per process."""
    if message in _WARNED:
        return
    _WARNED.add(message)
    warnings.warn(message, CacheWarning, stacklevel=3)


#: A key directory unused for this long is removed when a new key's directory is created
#: (every edit of a kernel source makes a new key; the old ones are never read again).
PRUNE_AFTER_DAYS = 14.0
_KEY_NAME = re.compile(r"[0-9a-f]{32}")


def _prune(root: Path, keep: str) -> None:
    # Only directories named like a key, owned by us, untouched for PRUNE_AFTER_DAYS;
    # every failure is ignored (another process may be pruning the same root).
    cutoff = time.time() - PRUNE_AFTER_DAYS * 86400.0
    try:
        entries = list(os.scandir(root))
    except OSError:
        return
    for entry in entries:
        if entry.name == keep or not _KEY_NAME.fullmatch(entry.name):
            continue
        try:
            st = entry.stat(follow_symlinks=False)
            if stat.S_ISDIR(st.st_mode) and st.st_uid == os.geteuid() and st.st_mtime < cutoff:
                shutil.rmtree(entry.path, ignore_errors=True)
        except OSError:
            continue


def _usable_key_dir(root: Path, key: str) -> str | None:
    # Once this passes, no other user can swap anything on the way to a kernel file for the
    # rest of the process (numba opens each kernel's index and pickles lazily, long after):
    # replacing or renaming an entry of a directory needs write permission on it, and, in a
    # sticky one, ownership of the entry or of the directory. Every ancestor of the root
    # grants that to the user and root only (check_ancestors: owned by one of them, and not
    # writable by group or others unless sticky, where the entry on our way is the user's or
    # root's); ``root`` is resolved (cache_root, _private_root), so no symbolic link is
    # followed again; and the root, the key directory and its numba and C directories are the
    # user's and 0700, so no one else can even look a name up below the root. Root can swap
    # things, but root can run code as the user anyway.
    problem = ensure_private_directory(root)
    if problem is None:
        key_dir = root / key
        created = not key_dir.exists()
        problem = ensure_private_directory(key_dir)
        if problem is None:
            if created:
                _prune(root, key)
            else:
                with contextlib.suppress(OSError):
                    os.utime(key_dir)  # in use: kept by _prune
        if problem is None:
            for sub in ("numba", "c"):
                problem = ensure_private_directory(key_dir / sub)
                if problem is not None:
                    break
        if problem is None:
            problem = _foreign_files(key_dir)
    return problem


def _private_root() -> Path | None:
    try:
        # Resolved, as cache_root is: the path checked is the path used (TMPDIR may name a link).
        tmp = _resolved(Path(tempfile.mkdtemp(prefix="cbfverify-cache-")))
    except OSError:
        return None
    atexit.register(shutil.rmtree, tmp, ignore_errors=True)
    return tmp


def _compute_layout() -> CacheLayout:
    key = content_key()
    root = cache_root()
    problem = _usable_key_dir(root, key)
    if problem is None:
        return CacheLayout(key, root, root / key, False, None)
    tmp = _private_root()
    if tmp is not None and _usable_key_dir(tmp, key) is None:
        warn_once(f"cbfverify: not using the kernel cache {root}: {problem}; this process compiles into "
                  f"the private temporary directory {tmp} instead (nothing is reused between processes)")
        return CacheLayout(key, tmp, tmp / key, True, problem)
    warn_once(f"cbfverify: not using the kernel cache {root}: {problem}, and no private temporary directory "
              "could be made: numba kernels are compiled without a disk cache")
    return CacheLayout(key, None, None, True, problem)


def layout() -> CacheLayout:
    """The layout of this process, computed (and its directories created) on first call."""
    global _LAYOUT
    with _LOCK:
        if _LAYOUT is None:
            _LAYOUT = _compute_layout()
        return _LAYOUT


def _reset_for_tests() -> None:
    """Forget the layout (tests change the environment and recompute it)."""
    global _LAYOUT
    with _LOCK:
        _LAYOUT = None
        _WARNED.clear()


# ---- numba: a cache locator for this package's files -------------------------------------------------------

# numba >= 0.61 calls it CacheImpl, earlier versions _CacheImpl.
_CacheImpl: Any = getattr(_nb_caching, "CacheImpl", None) or getattr(_nb_caching, "_CacheImpl")  # noqa: B009


def _is_ours(py_file: str) -> bool:
    try:
        Path(py_file).resolve().relative_to(PACKAGE_DIR)
    except (ValueError, OSError):
        return False
    return True


class _KeyedLocator(_nb_caching._CacheLocator):  # type: ignore[misc,name-defined]
    """numba cache locator: this package's functions go to ``<root>/<key>/numba/<subpackage>``."""

    def __init__(self, py_func: Any, py_file: str, directory: Path) -> None:
        self._py_file = py_file
        self._lineno = py_func.__code__.co_firstlineno
        rel = Path(py_file).resolve().parent.relative_to(PACKAGE_DIR.parent)
        self._cache_path = str(directory.joinpath(*rel.parts))

    def ensure_cache_path(self) -> None:
        # Created 0700 with its missing parents. Its ancestors are not inspected again (numba
        # asks once per function): they are the numba directory, checked with the root's
        # ancestors by layout(), and directories of ours inside it, which no other user can
        # swap afterwards (see _usable_key_dir).
        problem = ensure_private_directory(Path(self._cache_path), ancestors=False)
        if problem is not None:
            raise OSError(problem)

    def get_cache_path(self) -> str:
        return self._cache_path

    def get_source_stamp(self) -> str:
        # The function's own file, by content (as numba >= 0.61 does): the directory
        # already encodes every dependency through the key, so this only separates
        # functions of different files that share a directory.
        return _file_digest(self._py_file)

    def get_disambiguator(self) -> str:
        return str(self._lineno)

    @classmethod
    def from_function(cls, py_func: Any, py_file: str) -> _KeyedLocator | None:
        if not _is_ours(py_file):
            return None  # not ours: numba's own locators decide
        where = layout().numba_dir
        if where is None:
            return None  # handled by the NullCache in _enable_caching below
        self = cls(py_func, py_file, where)
        try:
            self.ensure_cache_path()
        except OSError:
            return None
        return self


@functools.cache
def _file_digest(path: str) -> str:
    # Once per file and process: numba asks for the stamp of every decorated function.
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


_DAMAGE_SEEN: list[str] = []  # the first damaged cache file of the process (one warning)


def _tolerate_damage(cache_file: Any) -> None:
    """Make a damaged entry of one of our dispatchers' caches a cache miss, with one ``CacheWarning``.

    numba reads an index (``.nbi``) when a dispatcher first compiles and a data file (``.nbc``)
    when a call needs its signature; a file that cannot be unpickled (a truncated write, a disk
    error: our directories are private, so not another user) raised ``UnpicklingError`` or
    ``EOFError`` from that call, in every process, until the cache was deleted (a review). Here
    such an entry is a miss: numba compiles the function again and its ``save`` writes a fresh
    index and data file over the damaged ones. ``OSError`` keeps numba's own handling (a file
    removed meanwhile), ``MemoryError`` is not a property of the file. Per instance, for our
    dispatchers only: numba's class is not patched for anyone else.
    """
    load_index, load = cache_file._load_index, cache_file.load

    def damaged(what: str, err: BaseException) -> None:
        # Once per process, naming the first file: a damaged directory holds several.
        if not _DAMAGE_SEEN:
            _DAMAGE_SEEN.append(what)
            warn_once(f"cbfverify: a compiled-code cache file is damaged ({what}: {type(err).__name__}: {err}); "
                      "it is compiled again and rewritten (any other damaged file of the cache too, silently)")

    def _load_index() -> dict[Any, Any]:
        try:
            return load_index()  # type: ignore[no-any-return]
        except (OSError, MemoryError):
            raise
        except Exception as err:  # noqa: BLE001 -- a damaged pickle can raise almost anything
            damaged(str(cache_file._index_path), err)
            return {}

    def _load(key: Any) -> Any:
        try:
            return load(key)
        except (OSError, MemoryError):
            raise
        except Exception as err:  # noqa: BLE001 -- as above, for a data file
            damaged(f"a data file of {cache_file._index_name}", err)
            return None

    cache_file._load_index = _load_index
    cache_file.load = _load


def _install_locator() -> None:
    classes = _CacheImpl._locator_classes
    if _KeyedLocator not in classes:
        classes.insert(0, _KeyedLocator)
    if os.environ.get("NUMBA_CACHE_LOCATOR_CLASSES"):
        warn_once("cbfverify: NUMBA_CACHE_LOCATOR_CLASSES is set, so numba ignores cbfverify's content-keyed "
                  "cache locator: stale compiled kernels are then possible (the canary still checks them)")
    # Without any usable directory, numba would look for one elsewhere (the package's
    # __pycache__, keyed by file only: the stale-kernel bug) or fail to import. Our
    # functions then get no disk cache at all.
    from numba.core.dispatcher import Dispatcher

    original = Dispatcher.enable_caching
    if getattr(original, "_cbfverify", False):
        return

    def enable_caching(self: Any) -> None:
        ours = _is_ours(getattr(self.py_func.__code__, "co_filename", ""))
        if ours and layout().numba_dir is None:
            self._cache = _nb_caching.NullCache()
            return
        try:
            original(self)
        except RuntimeError:  # numba found no locator at all (read-only everything)
            if not ours:
                raise
            self._cache = _nb_caching.NullCache()
            return
        # One of ours that our locator could not serve (its directory failed) must not fall
        # through to numba's __pycache__ locator, which keys by the function's file only.
        if ours and not isinstance(getattr(getattr(self._cache, "_impl", None), "locator", None), _KeyedLocator):
            self._cache = _nb_caching.NullCache()
        elif ours:
            _tolerate_damage(self._cache._cache_file)

    enable_caching._cbfverify = True  # type: ignore[attr-defined]
    Dispatcher.enable_caching = enable_caching  # type: ignore[method-assign]


_install_locator()


# ---- the report header ------------------------------------------------------------------------------------


def build_info() -> dict[str, Any]:
    """Which compiled code this process runs: the summary put into every ``cbfverify verify`` report.

    Returns
    -------
    dict
        ``key`` (content key), ``cache_dir`` (the key directory, or ``None``),
        ``private`` (a temporary directory of this process), ``problem`` (why the
        default root was refused), ``canary_passed`` (``True`` when every canary
        that ran passed, ``None`` when none ran), ``canary`` (entry point ->
        ``"passed"``/``"recompiled"``), ``numba``, ``sources`` (files in the key).
    """
    from cbfverify import _canary

    lay = layout()
    status = _canary.status()
    return {
        "key": lay.key,
        "cache_dir": None if lay.key_dir is None else str(lay.key_dir),
        "private": lay.private,
        "problem": lay.problem,
        "canary_passed": (all(s in ("passed", "recompiled") for s in status.values()) if status else None),
        "canary": dict(sorted(status.items())),
        "numba": numba.__version__,
        "sources": len(kernel_sources()),
    }
