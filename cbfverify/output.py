"""Output files: every path checked before the work starts, every file written atomically.

A command that runs for minutes and then fails to write its report has wasted the
minutes, and a report half-written over a good one is worse than none. So every
writer of cbfverify goes through this module:

* :func:`check_output_path` / :func:`check_output_dir` are called by the command line
  *before* any computation: a missing or unwritable folder, a directory where a file
  is expected, or a device such as ``/dev/full`` raises :class:`OutputPathError`
  (exit status 2, a one-line message naming the option and the path).
* :func:`write_text`, :func:`write_bytes` and :func:`atomic_path` write to a temporary
  file in the destination's folder and rename it over the destination
  (:func:`os.replace`, atomic on POSIX and Windows within one file system), so a
  reader sees either the previous file or the complete new one -- never a truncated
  one, even on Ctrl-C or a full disk.
* ``"-"`` means standard output (:data:`STDOUT`) for the text formats.
* :func:`staged_dir` is for a command that writes several files into one directory: they
  are written into a staging directory first and put in place together, in one step that
  Ctrl-C and SIGTERM cannot split (:func:`cbfverify.interrupts.deferred_interrupts`); the
  command's own file names that the run did not write are removed in that step. A name that
  cannot be replaced (a directory, another user's file in a sticky folder) is refused before
  the first rename, and a rename the system refuses midway is undone, so the directory does not
  mix two runs' outputs (the one exception, an undoing that fails too, is stated in the error).
* :func:`save_figure` writes matplotlib figures byte-reproducibly (fixed
  ``svg.hashsalt``, no date or software metadata), atomically; :func:`save_npz`
  writes ``.npz`` archives atomically, every member with a fixed date.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import stat
import sys
import tempfile
import zipfile
from collections.abc import Collection, Iterator, Mapping
from pathlib import Path
from typing import Any

from cbfverify.errors import OutputPathError
from cbfverify.interrupts import deferred_interrupts

__all__ = [
    "FIGURE_RC",
    "counted",
    "STDOUT",
    "atomic_path",
    "FIGURE_SUFFIXES",
    "check_distinct_files",
    "check_figure_path",
    "check_output_dir",
    "discard_empty_dir",
    "check_output_path",
    "refuse_empty_path",
    "reproducible_figures",
    "save_figure",
    "save_npz",
    "staged_dir",
    "write_bytes",
    "write_stdout",
    "write_text",
]

#: The path that means standard output.
STDOUT = "-"

#: The figure formats every ``--plot`` / ``--figure`` file accepts (by its suffix).
FIGURE_SUFFIXES: tuple[str, ...] = (".png", ".svg", ".pdf")

#: rcParams that make matplotlib's output a function of the figure alone: SVG ids
#: (clip paths, glyphs) are hashes salted with ``svg.hashsalt``, random by default.
FIGURE_RC: dict[str, Any] = {"svg.hashsalt": "cbfverify"}

#: Per-format metadata that would otherwise carry the date or the matplotlib version.
_FIGURE_METADATA: dict[str, dict[str, Any]] = {
    "svg": {"Date": None, "Creator": None},
    "png": {"Software": None},
    "pdf": {"CreationDate": None, "ModDate": None, "Producer": None, "Creator": None},
}


def counted(n: int, noun: str) -> str:
    """``"1 obstacle"``, ``"2 obstacles"``, ``"12,000 states"``: a count and its noun, singular for one."""
    return f"{n:,} {noun}{'' if n == 1 else 's'}"


def _probe_writable(folder: Path, option: str, shown: str) -> None:
    """Create and remove a file in ``folder``: the only test that also catches read-only mounts and root."""
    try:
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".cbfverify-probe-")
    except OSError as err:
        raise OutputPathError(f"{option} {shown!r}: folder {str(folder)!r} is not writable "
                              f"({err.strerror or err})") from None
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(tmp)


def refuse_empty_path(path: str | os.PathLike[str], option: str) -> None:
    """Raise :class:`OutputPathError` for an empty ``path``, naming ``option`` (``"--json '': empty path"``).

    An empty path given explicitly is a mistake (an unset shell variable), never "no file": and
    :class:`~pathlib.Path` reads ``''`` as the current directory. Every path check of this module and
    every path option of the CLI (:func:`cbfverify.cli._common.refuse_empty_paths`) says it this way.
    """
    if not os.fspath(path):
        raise OutputPathError(f"{option} '': empty path")


def _through_links(path: str | os.PathLike[str]) -> Path:
    """The file ``path`` names, through symbolic links: what a write to ``path`` must replace.

    :func:`os.replace` on a link's own name replaces the link, not the file it points to (a
    review: ``--json link.json`` left the linked file as it was, and ``--json /dev/stdout`` as
    root replaced the system's ``/dev/stdout`` link with a regular file). A dangling link names
    the file it would create, as a shell's ``>`` does.
    """
    return Path(os.path.realpath(path))


def _link_chain(shown: str) -> list[Path]:
    """``shown`` and every name its chain of symbolic links passes through (absolute; at most 40 hops)."""
    chain = [Path(os.path.abspath(shown))]
    for _ in range(40):
        try:
            nxt = os.readlink(chain[-1])
        except OSError:  # not a link (or not there): the chain ends
            break
        chain.append(Path(os.path.abspath(os.path.join(chain[-1].parent, nxt))))
    return chain


def _refuse_special(shown: str, real: Path, option: str, stdout: bool) -> None:
    """Refuse a path into ``/dev`` (but ``/dev/shm``) or ``/proc`` at any link, or a link loop.

    ``--json /dev/stdout`` with standard output redirected to a file resolves to that file, whose
    replacement the shell's descriptor would not see: ``-`` is the way to standard output.
    """
    hint = " (use '-' for standard output)" if stdout else ""
    if real.is_symlink():  # realpath leaves a loop unresolved
        raise OutputPathError(f"{option} {shown!r} is a loop of symbolic links")
    for name in (*_link_chain(shown), real):
        # /dev/shm is a file system for ordinary files (tmpfs), not a device.
        if name.parts[:2] in (("/", "dev"), ("/", "proc")) and name.parts[:3] != ("/", "dev", "shm"):
            raise OutputPathError(f"{option} {shown!r} is (or links to) {str(name)!r}, a device or process file, "
                                  f"not a regular file{hint}")


def check_output_path(path: str | os.PathLike[str], option: str, *, stdout: bool = True,
                      create_parent: bool = False) -> Path | None:
    """Validate an output file path before any work; ``None`` for ``"-"`` (standard output).

    Parameters
    ----------
    path
        The path the user gave.
    option
        The option that named it (``"--json"``), for the message.
    stdout
        Whether ``"-"`` is accepted as standard output.
    create_parent
        Create a missing parent folder (where the documentation says so) instead of
        refusing it.

    Raises
    ------
    OutputPathError
        The path is a directory, an existing non-regular file (a device or a FIFO),
        or its folder is missing (and not to be created), not a folder, or not writable.
    """
    shown = os.fspath(path)
    if shown == STDOUT:
        if stdout:
            return None
        raise OutputPathError(f"{option} '-': standard output is not supported for this option; give a file path")
    refuse_empty_path(shown, option)
    # Through symbolic links: the file a write replaces (atomic_path writes to the same one).
    p = _through_links(shown)
    _refuse_special(shown, p, option, stdout)
    if p.is_dir():
        raise OutputPathError(f"{option} {shown!r} is a directory, not a file")
    if p.exists() and not p.is_file():
        # A device (/dev/full, /dev/null) or a FIFO: os.replace would swap the node itself.
        raise OutputPathError(f"{option} {shown!r} exists and is not a regular file"
                              + (" (use '-' for standard output)" if stdout else ""))
    parent = p.parent
    if not parent.exists():
        if not create_parent:
            raise OutputPathError(f"{option} {shown!r}: folder {str(parent)!r} does not exist")
        try:
            parent.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise OutputPathError(f"{option} {shown!r}: cannot create folder {str(parent)!r} "
                                  f"({err.strerror or err})") from None
    if not parent.is_dir():
        raise OutputPathError(f"{option} {shown!r}: {str(parent)!r} is not a folder")
    _probe_writable(parent, option, shown)
    return Path(shown)  # the user's name (messages say it); atomic_path writes through its links


def check_figure_path(path: str | os.PathLike[str], option: str) -> Path:
    """:func:`check_output_path` for a figure file, whose suffix must be one of :data:`FIGURE_SUFFIXES`.

    Checked before any work: matplotlib refuses another suffix only when the figure is saved,
    after the run.
    """
    checked = check_output_path(path, option, stdout=False)
    if checked is None:  # cannot happen: stdout=False refuses "-"
        raise OutputPathError(f"{option} '-': give a file path")
    p = checked
    if p.suffix.lower() not in FIGURE_SUFFIXES:
        raise OutputPathError(f"{option} {os.fspath(path)!r}: give a file ending in {', '.join(FIGURE_SUFFIXES)}")
    return p


def _same(a: Path, b: Path) -> bool:
    if a.resolve() == b.resolve():
        return True
    try:
        return a.exists() and b.exists() and a.samefile(b)  # hard links, case-insensitive file systems
    except OSError:
        return False


def check_distinct_files(outputs: Mapping[str, Path | None], inputs: Mapping[str, Path | None] | None = None) -> None:
    """Refuse, before any work, two outputs that are one file, or an output that is an input file.

    Parameters
    ----------
    outputs
        Option -> the checked output path (``None``: not given, or standard output).
    inputs
        Option (or name) -> an input file the command reads.

    Raises
    ------
    OutputPathError
        Two outputs name one file (the later would silently replace the earlier), or an output
        names an input (which the command would overwrite).
    """
    outs = [(k, v) for k, v in outputs.items() if v is not None]
    for i, (ka, a) in enumerate(outs):
        for kb, b in outs[:i]:
            if _same(a, b):
                raise OutputPathError(f"{kb} and {ka} name the same file ({a}): give two paths")
        for kc, c in (inputs or {}).items():
            if c is not None and _same(a, c):
                raise OutputPathError(f"{ka} {str(a)!r} is the input {kc}: it would be overwritten; give another path")


def check_output_dir(path: str | os.PathLike[str], option: str, *, create: bool = True) -> Path:
    """Validate (and by default create) an output directory before any work.

    Raises
    ------
    OutputPathError
        ``path`` is empty or ``"-"``, exists and is not a directory, cannot be created, or is not writable.
    """
    shown = os.fspath(path)
    refuse_empty_path(shown, option)
    if shown == STDOUT:
        raise OutputPathError(f"{option} '-': a directory is needed")
    p = Path(shown)
    if p.exists() and not p.is_dir():
        raise OutputPathError(f"{option} {shown!r} exists and is not a directory")
    if not p.exists():
        if not create:
            raise OutputPathError(f"{option} {shown!r}: directory does not exist")
        try:
            p.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise OutputPathError(f"{option} {shown!r}: cannot create the directory ({err.strerror or err})") from None
    _probe_writable(p, option, shown)
    return p


def discard_empty_dir(path: Path | None, existed: bool) -> None:
    """Remove ``path`` if this command created it (``existed`` False) and nothing was written into it.

    A command refused or failing after it checked (and so created) its output directory, a
    checkpoint of another run found when a check opens say, leaves the file system as it found
    it. Only an empty directory is removed (``rmdir``), so nothing written is ever lost.
    """
    if path is None or existed:
        return
    with contextlib.suppress(OSError):
        path.rmdir()


def _mode_for(target: Path) -> int:
    """The permission bits of the new file: the old file's, or the usual ones under the umask."""
    try:
        return target.stat().st_mode & 0o7777
    except OSError:
        mask = os.umask(0)
        os.umask(mask)
        return 0o666 & ~mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str], *, option: str = "output") -> Iterator[Path]:
    """A temporary path beside ``path`` to write to; renamed over ``path`` on success.

    The temporary file keeps ``path``'s suffix (``numpy.savez`` and ``savefig`` choose
    the format by it). On any exception, KeyboardInterrupt included, it is removed and
    ``path`` is left as it was.

    Raises
    ------
    OutputPathError
        The temporary file cannot be created or renamed (an ``OSError`` in the write
        itself is re-raised as this, naming ``option`` and ``path``).
    """
    # Through symbolic links (check_output_path's file): replacing a link's own name would leave
    # the file it points to unchanged, and replace a system link such as /dev/stdout.
    target = _through_links(path)
    try:
        fd, name = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=f".tmp{target.suffix}")
    except OSError as err:
        raise OutputPathError(f"{option} {str(target)!r}: cannot write ({err.strerror or err})") from None
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        os.chmod(tmp, _mode_for(target))
        os.replace(tmp, target)
    except OSError as err:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise OutputPathError(f"{option} {str(target)!r}: cannot write ({err.strerror or err})") from None
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


#: Prefix of :func:`staged_dir`'s staging directories.
STAGING_PREFIX = ".cbfverify-staging-"


def _refuse_unreplaceable(target: Path, names: Collection[str], option: str) -> None:
    """Refuse, before :func:`staged_dir` renames anything, a name of ``out`` it could not replace or remove.

    A directory (``os.replace`` of a file over it fails: ``IsADirectoryError``), another node that
    is not a regular file or a symbolic link (a FIFO, a device: as :func:`check_output_path`
    refuses them), and another user's file in a sticky directory that is not ours (``/tmp``:
    renaming over it or removing it is ``EPERM``, unless we are root). Checked for every name
    first, so that the step that follows starts only where it can be expected to finish.
    """
    try:
        dir_st = target.stat()
    except OSError as err:
        raise OutputPathError(f"{option} {str(target)!r}: cannot write ({err.strerror or err})") from None
    euid = os.geteuid() if hasattr(os, "geteuid") else None
    sticky = bool(dir_st.st_mode & stat.S_ISVTX) and euid not in (None, 0, dir_st.st_uid)
    for name in sorted(names):
        try:
            st = os.lstat(target / name)
        except FileNotFoundError:
            continue
        except OSError as err:
            raise OutputPathError(f"{option} {str(target)!r}: cannot replace {name!r} "
                                  f"({err.strerror or err}); nothing was changed") from None
        if stat.S_ISDIR(st.st_mode):
            raise OutputPathError(f"{option} {str(target)!r}: {name!r} is a directory, where this command "
                                  f"writes a file of that name; remove or rename it (nothing was changed)")
        if not (stat.S_ISREG(st.st_mode) or stat.S_ISLNK(st.st_mode)):
            raise OutputPathError(f"{option} {str(target)!r}: {name!r} exists and is not a regular file, where "
                                  f"this command writes a file of that name; remove it (nothing was changed)")
        if sticky and st.st_uid != euid:
            raise OutputPathError(f"{option} {str(target)!r}: {name!r} belongs to another user in a sticky "
                                  f"directory, so it cannot be replaced or removed (nothing was changed)")


def _swap(stage: Path, target: Path, written: list[str], stale: list[str], option: str) -> None:
    """Put ``stage``'s ``written`` files in place in ``target`` and remove ``target``'s ``stale`` ones.

    All or nothing: the previous files are kept in ``stage/.previous-*`` until every new file is in
    place, and on an ``OSError`` the renames already made are undone. The previous version of each
    replaced file is kept by a hard link (the rename of the new file over it then stays atomic for a
    reader, who sees the old file or the new one, never none); where a hard link cannot be made (a
    file system without them, ``fs.protected_hardlinks``) the previous file is moved instead. A stale
    file is moved there (the move is its removal).

    Raises :class:`OutputPathError` naming the file that failed. If the undoing itself fails, the
    message names the files that could not be restored and the folder holding their previous
    versions, and ``stage`` must then be kept (``.keep`` is written in it).
    """
    try:
        # Hidden (the block's files are the names not starting with "."), and a fresh name.
        backup = Path(tempfile.mkdtemp(dir=stage, prefix=".previous-"))
    except OSError as err:
        raise OutputPathError(f"{option} {str(target)!r}: cannot write ({err.strerror or err}); "
                              f"nothing was changed") from None
    linked: list[str] = []  # previous file still in target, a hard link of it in backup
    moved: list[str] = []  # previous file moved into backup (target has no file of that name)
    placed: list[str] = []  # the new file renamed into target
    step = ""
    try:
        for name in written:
            dst = target / name
            if not os.path.lexists(dst):
                continue
            step = f"cannot keep the previous {name!r}"
            _not_a_directory(dst)
            try:
                os.link(dst, backup / name, follow_symlinks=False)
                linked.append(name)
            except (OSError, NotImplementedError):  # no hard link possible here: moved instead (docstring)
                os.replace(dst, backup / name)
                moved.append(name)
        for name in stale:
            step = f"cannot remove the previous {name!r}"
            try:
                _not_a_directory(target / name)
                os.replace(target / name, backup / name)
            except FileNotFoundError:  # removed meanwhile by someone else: what this step was to do
                continue
            moved.append(name)
        for name in written:
            src, dst = stage / name, target / name
            step = f"cannot put {name!r} in place"
            os.chmod(src, _mode_for(backup / name if name in moved else dst))
            os.replace(src, dst)
            placed.append(name)
    except OSError as err:
        failed = _undo(target, backup, placed, linked, moved)
        why = f"{option} {str(target)!r}: {step} ({err.strerror or err})"
        if failed:
            (stage / ".keep").touch()
            raise OutputPathError(f"{why}; could not restore {', '.join(map(repr, failed))}: their previous "
                                  f"versions are in {str(backup)!r}") from None
        raise OutputPathError(f"{why}; nothing was changed") from None


def _not_a_directory(path: Path) -> None:
    """Raise ``IsADirectoryError`` for a directory (not a link to one) at ``path``.

    Checked again right before a previous file is moved aside: a directory made there since
    :func:`_refuse_unreplaceable` would be moved into the staging directory, which is then deleted.
    """
    if path.is_dir() and not path.is_symlink():
        raise IsADirectoryError(errno.EISDIR, "Is a directory", str(path))


def _undo(target: Path, backup: Path, placed: list[str], linked: list[str], moved: list[str]) -> list[str]:
    """Undo a part of :func:`_swap`: every previous file back in ``target``; the names not restored."""
    failed: list[str] = []
    for name in reversed(placed):
        try:
            if name in linked or name in moved:
                os.replace(backup / name, target / name)  # the previous file over the new one
            else:
                os.unlink(target / name)  # a name this run added
        except OSError:
            failed.append(name)
    for name in moved:
        if name in placed:
            continue
        try:
            os.replace(backup / name, target / name)
        except OSError:
            failed.append(name)
    return failed


@contextlib.contextmanager
def staged_dir(out: str | os.PathLike[str], owned: Collection[str], *, option: str = "output") -> Iterator[Path]:
    """A staging directory for the files of ``out``; on success they replace ``out``'s in one step.

    The block writes its files (plain files, no sub-directories) into the staging directory it
    is given. When it ends normally, every file written there is renamed into ``out``
    (:func:`os.replace`, over the previous file of that name), and every name of ``owned`` (the
    command's own output names) that this run did not write is removed from ``out``. Any other
    file in ``out`` (the user's) is never touched.

    What is guaranteed:

    * If the block raises (KeyboardInterrupt included), the staging directory is removed and
      ``out`` is left as it was.
    * Ctrl-C and SIGTERM cannot split the step: it runs inside
      :func:`cbfverify.interrupts.deferred_interrupts`, and the signal takes effect after it
      (a SIGTERM at its default disposition ends the process once the step and the removal of
      the staging directory are done).
    * Before the first rename, every name to be replaced or removed is checked: one that is a
      directory, another node that is not a regular file (a FIFO, a device), or another user's
      file in a sticky directory is refused, naming it, and nothing is changed.
    * Should the operating system refuse a rename nonetheless (a file made immutable, a disk
      error, a change to ``out`` by another process since the check), the renames already made
      are undone, so ``out`` holds the previous run's files again, and the error names the file.
      Only if that undoing fails too is ``out`` left mixed: the error then names the files not
      restored and the staging directory, which is kept and holds their previous versions.

    So ``out`` never mixes two runs' outputs, except in that last case, which the message states.
    A reader of one file sees the previous file or the new one (each rename is atomic); a reader
    of several files while the step runs (milliseconds) may see some of each.

    The staging directory is inside ``out`` (hidden, :data:`STAGING_PREFIX`), not beside it:
    on the same file system as ``out``'s files (so the renames are renames, not copies), and in
    the folder :func:`check_output_dir` probed for writing before the work, where ``out``'s
    parent may not be writable at all.

    Parameters
    ----------
    out
        The output directory (checked with :func:`check_output_dir` before the work).
    owned
        The file names this command writes into ``out`` in any run.
    option
        The option that named ``out``, for messages.

    Raises
    ------
    OutputPathError
        The staging directory cannot be created, a name of ``out`` cannot be replaced or removed
        (checked before any rename), or a rename failed (undone, as above); the message names the
        file.
    """
    target = Path(out)
    try:
        stage = Path(tempfile.mkdtemp(dir=target, prefix=STAGING_PREFIX))
    except OSError as err:
        raise OutputPathError(f"{option} {str(target)!r}: cannot write ({err.strerror or err})") from None
    try:
        yield stage
        try:
            written = sorted(p.name for p in stage.iterdir() if p.is_file() and not p.name.startswith("."))
        except OSError as err:
            raise OutputPathError(f"{option} {str(target)!r}: cannot write ({err.strerror or err})") from None
        # Only the stale names that are files (or links) are removed: a directory or a FIFO of such a
        # name is not this command's output, so it is left alone, as any other file of the user's.
        stale = [n for n in sorted(set(owned) - set(written))
                 if (target / n).is_symlink() or (target / n).is_file()]
        with deferred_interrupts():
            try:
                _refuse_unreplaceable(target, written + stale, option)
                _swap(stage, target, written, stale, option)
            finally:
                # Inside the deferred block: a held SIGTERM at its default disposition ends the process
                # when the block ends, before the outer ``finally`` could remove the staging directory.
                _remove_stage(stage)
    finally:
        _remove_stage(stage)


def _remove_stage(stage: Path) -> None:
    """Remove :func:`staged_dir`'s staging directory, unless :func:`_swap` kept it (``.keep``)."""
    if not (stage / ".keep").exists():
        shutil.rmtree(stage, ignore_errors=True)


def write_bytes(path: str | os.PathLike[str], data: bytes, *, option: str = "output") -> Path:
    """Write ``data`` to ``path`` atomically (flushed and fsynced before the rename)."""
    target = Path(path)
    with atomic_path(target, option=option) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
    return target


def write_text(path: str | os.PathLike[str], text: str, *, option: str = "output") -> Path | None:
    """Write ``text`` (UTF-8) to ``path`` atomically, or to standard output for ``"-"``.

    Returns the path written, ``None`` for standard output.
    """
    if os.fspath(path) == STDOUT:
        write_stdout(text)
        return None
    return write_bytes(path, text.encode("utf-8"), option=option)


def write_stdout(text: str) -> None:
    """Write ``text`` to standard output so that a reader that closes it is noticed (``BrokenPipeError``).

    Through the file descriptor, in pieces: a large ``sys.stdout.write`` to a pipe whose reader
    has gone (``... --csv - | head -c 100``) wrote part and lost the EPIPE in CPython's buffered
    writer, so the command exited 0 with its output cut (a review). ``os.write`` raises
    ``BrokenPipeError``, which the CLI maps to status 141. A standard output without a descriptor
    (a test's capture) is written as before.
    """
    out = sys.stdout
    try:
        fd = out.fileno()
    except (AttributeError, OSError, ValueError):  # io.UnsupportedOperation is both OSError and ValueError
        out.write(text)
        out.flush()
        return
    out.flush()  # what was printed before comes first
    data = memoryview(text.encode(getattr(out, "encoding", None) or "utf-8", getattr(out, "errors", None) or "strict"))
    while data:
        n = os.write(fd, data[:1 << 20])
        data = data[n:]


@contextlib.contextmanager
def reproducible_figures() -> Iterator[None]:
    """A context in which matplotlib writes the same bytes for the same figure (:data:`FIGURE_RC`)."""
    import matplotlib

    with matplotlib.rc_context(FIGURE_RC):  # type: ignore[arg-type]
        yield


def save_figure(fig: Any, path: str | os.PathLike[str], *, option: str = "figure", fmt: str | None = None,
                **kwargs: Any) -> Path:
    """``fig.savefig`` to ``path``, atomically and byte-reproducibly.

    The format is ``fmt`` or ``path``'s suffix; ``metadata`` without a date, the
    software's version or a random SVG salt (:data:`FIGURE_RC`), so that regenerating
    a tracked figure leaves the working tree clean. Further keywords go to ``savefig``.
    """
    target = Path(path)
    fmt = (fmt or target.suffix.lstrip(".") or "png").lower()
    metadata = {**_FIGURE_METADATA.get(fmt, {}), **kwargs.pop("metadata", {})}
    with reproducible_figures(), atomic_path(target, option=option) as tmp:
        fig.savefig(tmp, format=fmt, metadata=metadata or None, **kwargs)
    return target


#: The timestamp of every member of a :func:`save_npz` archive (the earliest a zip can hold).
_ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)


def save_npz(path: str | os.PathLike[str], arrays: Mapping[str, Any], *, option: str = "npz",
             compressed: bool = True) -> Path:
    """Write ``arrays`` as a ``.npz`` that ``numpy.load`` reads, atomically and byte-reproducibly.

    The format of ``numpy.savez_compressed`` (``compressed=False``: of ``numpy.savez``):
    one ``.npy`` member per array, deflated, each member dated :data:`_ZIP_EPOCH`
    explicitly (not left to the zipfile module), so that the same arrays give the
    same bytes.
    ``.npz`` is appended to ``path`` when missing, as numpy does. Object arrays are
    refused (``allow_pickle=False``), as ``numpy.load`` refuses them by default.
    """
    import numpy as np

    target = Path(path)
    if target.suffix != ".npz":
        target = target.with_name(target.name + ".npz")
    method = zipfile.ZIP_DEFLATED if compressed else zipfile.ZIP_STORED
    with atomic_path(target, option=option) as tmp:
        with zipfile.ZipFile(tmp, "w", compression=method, allowZip64=True) as zf:
            for key, value in arrays.items():
                info = zipfile.ZipInfo(f"{key}.npy", date_time=_ZIP_EPOCH)
                info.compress_type = method
                with zf.open(info, "w", force_zip64=True) as fh:
                    np.lib.format.write_array(fh, np.asanyarray(value), allow_pickle=False)
    return target
