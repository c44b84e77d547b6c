r"""The one way to split a large check: fixed-size chunks, each with its own seed, run anywhere.

A large check (a sweep over millions of states, a Monte Carlo study, a parameter grid) is cut
into :class:`Chunk`\ s of a fixed size. Each chunk draws from its own generator, seeded by
``numpy.random.SeedSequence([root_seed, crc32(check_id), chunk_index])``: the seed of a chunk
depends on *what* is computed, never on *who* computes it (the worker count, the backend, the
order in which chunks finish). :func:`run_chunks` runs a chunk function on every chunk with an
:class:`Executor` and returns the results **in chunk order**, so the reduction a check does
afterwards is the same arithmetic whatever ran the chunks: a run in process, on a
``dask.distributed.LocalCluster`` (``--scheduler dask-local``) or on a cluster
(``--scheduler tcp://HOST:PORT``) gives the identical report.

With a :class:`Checkpoint`, each finished chunk is stored atomically as one ``.npz`` file
(arrays as arrays, the rest as JSON) under a directory per check, keyed by a hash of
(check id, parameters, version, chunk plan, root seed); a later run with the same key reuses the
stored chunks, a run with another key is refused (:class:`~cbfverify.errors.CheckpointError`).
A fresh chunk result goes through the same encoding as a stored one, so a resumed run reduces
exactly the values an uninterrupted one does.

Fault tolerance is Dask's: a task whose worker dies is rescheduled on another worker (up to
``distributed.scheduler.allowed-failures`` times); since a chunk's result is a function of the
chunk alone, the recomputed result is the one that would have come back.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import io
import json
import math
import os
import re
import shutil
import tempfile
import zlib
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cbfverify._version import __version__
from cbfverify.errors import CheckpointError, DistributedError, InvalidArgument
from cbfverify.progress import Progress

__all__ = [
    "DASK_EXTRA_HINT",
    "MAX_LOCAL_WORKERS",
    "ROOT_FILE",
    "Checkpoint",
    "Chunk",
    "ChunkRun",
    "DaskExecutor",
    "Executor",
    "InProcessExecutor",
    "callable_key",
    "check_executor_options",
    "chunk_seed",
    "make_executor",
    "plan",
    "plan_groups",
    "run_chunks",
]

#: What to install for the distributed backends.
DASK_EXTRA_HINT = "pip install -e '.[dask]'"
#: Seconds to wait for a scheduler to answer, and for a first worker to join it: long enough for a
#: scheduler on a loaded machine, short enough that a wrong address fails while the user watches.
CONNECT_TIMEOUT = 15.0
#: Version of the checkpoint layout (bumped when the file format changes: old checkpoints are refused).
#: 2: every chunk file's header holds the SHA-256 of its body (``body_sha256``), checked on read; and the
#: trial draws of the sweep, the several-obstacle study and sd-conservatism seed from the chunk's whole
#: SeedSequence (format 1's chunks of those drew from one 32-bit word of it).
CHECKPOINT_FORMAT = 2
#: The checkpoint directory's own record: the root seed of the run that first used it (:class:`Checkpoint`).
ROOT_FILE = "checkpoint.json"

ChunkFn = Callable[["Chunk"], Mapping[str, Any]]


# ---- what a chunk's function is, for a checkpoint's key ------------------------------------------

def callable_key(fn: Any) -> str:
    """A text naming ``fn`` for a checkpoint's key: its module and qualified name, and for a partial its arguments.

    ``functools.partial(f, 1, a=2)`` is ``"partial(mod.f, 1, a=2)"`` (keywords sorted; a partial's
    own function named the same way), so that two rows that differ only in a partial's arguments (a sample period,
    a margin method) do not share a checkpoint; a plain function is ``"mod.qualname"``. The
    arguments enter by their ``repr``.
    """
    if isinstance(fn, functools.partial):
        parts = [callable_key(fn.func), *(repr(a) for a in fn.args),
                 *(f"{k}={v!r}" for k, v in sorted(fn.keywords.items()))]
        return f"partial({', '.join(parts)})"
    return f"{getattr(fn, '__module__', '?')}.{getattr(fn, '__qualname__', type(fn).__name__)}"


# ---- chunks and their seeds ---------------------------------------------------------------------

def chunk_seed(root_seed: int, check_id: str, index: int) -> np.random.SeedSequence:
    """The seed of chunk ``index`` of ``check_id``: ``SeedSequence([root_seed, crc32(check_id), index])``.

    Independent streams for distinct chunks (SeedSequence's hashing), reproducible from the
    three numbers alone.
    """
    return np.random.SeedSequence([int(root_seed), zlib.crc32(check_id.encode()), int(index)])


@dataclass(frozen=True, slots=True)
class Chunk:
    """One fixed-size piece of a check.

    Parameters
    ----------
    check_id
        The check this chunk belongs to (part of its seed).
    index
        Position in the plan, from 0 (part of its seed; results come back in this order).
    start
        Index of the chunk's first item within its group.
    size
        Number of items (states, trials, grid points).
    root_seed
        The run's root seed.
    group
        The group of items (a stratum of states, a grid point), ``""`` if the plan has none.
    """

    check_id: str
    index: int
    start: int
    size: int
    root_seed: int
    group: str = ""

    def __post_init__(self) -> None:
        for name in ("index", "start", "size", "root_seed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise InvalidArgument(f"{name}={value!r} must be a non-negative integer")

    def seed_sequence(self) -> np.random.SeedSequence:
        """:func:`chunk_seed` of this chunk."""
        return chunk_seed(self.root_seed, self.check_id, self.index)

    def rng(self) -> np.random.Generator:
        """A generator seeded by :meth:`seed_sequence`."""
        return np.random.default_rng(self.seed_sequence())


def _check_size(chunk_size: int) -> None:
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
        raise InvalidArgument(f"chunk_size={chunk_size!r} must be a positive integer")


def plan_groups(check_id: str, counts: Mapping[str, int], chunk_size: int, root_seed: int) -> tuple[Chunk, ...]:
    """Chunks of at most ``chunk_size`` items over ``counts`` (group -> items), groups in the given order.

    Every group is cut into ``ceil(count / chunk_size)`` chunks, the last one short; the chunk
    indices run over all groups.
    """
    _check_size(chunk_size)
    out: list[Chunk] = []
    for group, count in counts.items():
        if isinstance(count, bool) or not isinstance(count, int) or count < 0:
            raise InvalidArgument(f"counts[{group!r}]={count!r} must be a non-negative integer")
        for start in range(0, count, chunk_size):
            out.append(Chunk(check_id, len(out), start, min(chunk_size, count - start), int(root_seed), group))
    return tuple(out)


def plan(check_id: str, n_items: int, chunk_size: int, root_seed: int) -> tuple[Chunk, ...]:
    """``ceil(n_items / chunk_size)`` chunks of ``chunk_size`` items (the last one short)."""
    if isinstance(n_items, bool) or not isinstance(n_items, int) or n_items < 0:
        raise InvalidArgument(f"n_items={n_items!r} must be a non-negative integer")
    return plan_groups(check_id, {"": n_items}, chunk_size, root_seed)


# ---- result encoding (the checkpoint format, applied to fresh results too) ----------------------

def _encode(value: Any, arrays: dict[str, np.ndarray]) -> Any:
    if isinstance(value, np.ndarray):
        key = f"a{len(arrays)}"
        arrays[key] = value
        return {"__array__": key}
    if isinstance(value, Mapping):
        if "__array__" in value:
            raise InvalidArgument("a chunk result may not use the key '__array__'")
        return {str(k): _encode(v, arrays) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_encode(v, arrays) for v in value]
    if isinstance(value, np.generic):
        # a numpy scalar becomes the Python scalar of the same value (as a checkpoint would return it)
        return value.item()
    return value


def _decode(value: Any, arrays: Mapping[str, np.ndarray]) -> Any:
    if isinstance(value, dict):
        if set(value) == {"__array__"}:
            return arrays[value["__array__"]]
        return {k: _decode(v, arrays) for k, v in value.items()}
    if isinstance(value, list):
        return [_decode(v, arrays) for v in value]
    return value


def _body_digest(body: Any, arrays: Mapping[str, np.ndarray]) -> str:
    """SHA-256 of a chunk file's body: its JSON text, then every array (name, dtype, shape, bytes) by name.

    The zip's CRC only catches a damaged member; this also catches a body that was rewritten whole (an
    edited count, an emptied body under the original header), which would otherwise be reused.
    """
    h = hashlib.sha256(json.dumps(body).encode())
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(json.dumps([name, a.dtype.str, list(a.shape)]).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _to_bytes(result: Mapping[str, Any], header: Mapping[str, Any]) -> bytes:
    arrays: dict[str, np.ndarray] = {}
    body = _encode(result, arrays)
    # json writes floats by repr (exact round trip) and keeps inf/nan as Infinity/NaN.
    # keys keep their order (no sort_keys): the decoded result must equal _normalize's, order included
    meta = json.dumps({"header": {**header, "body_sha256": _body_digest(body, arrays)}, "body": body})
    buf = io.BytesIO()
    np.savez(buf, __meta__=np.array(meta), **arrays)  # type: ignore[arg-type]  # numpy's stub misreads **kwargs
    return buf.getvalue()


class _Damaged(Exception):
    """A chunk file that reads but is not what :func:`_to_bytes` wrote (its message says how)."""


def _from_bytes(data: bytes) -> tuple[dict[str, Any], dict[str, Any]]:
    """A chunk file's ``(header, result)``; :class:`_Damaged` if its structure or body digest is wrong.

    Unreadable bytes (not a zip, a bad CRC) raise whatever numpy or json raises.
    """
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        if "__meta__" not in z.files:
            raise _Damaged("no '__meta__' member")
        arrays = {k: z[k] for k in z.files if k != "__meta__"}
        meta = json.loads(str(z["__meta__"]))
    if not isinstance(meta, dict) or not isinstance(meta.get("header"), dict) or not isinstance(meta.get("body"), dict):
        raise _Damaged("its '__meta__' is not {'header': {...}, 'body': {...}}")
    header, body = meta["header"], meta["body"]
    for name, kind in (("sha256", str), ("index", int), ("size", int), ("body_sha256", str)):
        value = header.get(name)
        if not isinstance(value, kind) or isinstance(value, bool):
            raise _Damaged(f"its header's {name!r} is {'missing' if value is None else repr(value)}")
    if _body_digest(body, arrays) != header["body_sha256"]:
        raise _Damaged("its body does not match the SHA-256 in its header")
    try:
        result = _decode(body, arrays)
    except (KeyError, TypeError) as err:  # an array reference to no member (cannot pass the digest unless forged)
        raise _Damaged(f"its body refers to a missing array ({err})") from None
    return header, result


def _normalize(result: Mapping[str, Any]) -> dict[str, Any]:
    """``result`` as it would come back from a checkpoint (tuples -> lists, arrays kept)."""
    if not isinstance(result, Mapping):
        raise InvalidArgument(f"a chunk function must return a mapping, got {type(result).__name__}")
    arrays: dict[str, np.ndarray] = {}
    body = _encode(result, arrays)
    out = _decode(json.loads(json.dumps(body)), arrays)
    assert isinstance(out, dict)
    return out


# ---- checkpoints --------------------------------------------------------------------------------

def _canonical(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return repr(x)
    if isinstance(x, Mapping):
        return {str(k): _canonical(v) for k, v in sorted(x.items(), key=lambda kv: str(kv[0]))}
    if isinstance(x, (list, tuple)):
        return [_canonical(v) for v in x]
    if hasattr(x, "tolist"):
        return _canonical(x.tolist())
    return x


def _safe_name(check_id: str) -> str:
    return re.sub(r"[^A-Za-z0-9._=-]+", "_", check_id)[:120] or "check"


@dataclass(frozen=True, slots=True)
class Checkpoint:
    """A directory of finished chunks; one sub-directory per check.

    ``DIR/<check id>/key.json`` records what the chunks were computed for (check id, the
    parameters the caller names, cbfverify's version, the chunk plan, the root seed) and its
    SHA-256; every chunk file ``chunk-NNNNNN.npz`` repeats the hash, and holds the SHA-256 of its own
    body (``body_sha256``), checked on read. A run whose key differs is refused with the fields that
    differ, never mixed in; a chunk file whose body, header or structure is not what was written is
    refused as damaged, naming the file (:class:`~cbfverify.errors.CheckpointError`, exit status 2).
    A checkpoint of another :data:`CHECKPOINT_FORMAT` is refused as such.

    ``DIR/checkpoint.json`` (:data:`ROOT_FILE`) records the root seed of the run that first
    used the directory: a run with another seed is refused when it opens its first check, before
    any work (its own keys would be refused one by one, some only after their work, since some
    keys depend on results). An executor used as a context manager (``with make_executor(...)
    as ex:``, as every command does) is one run: if a key of that run was refused, the check
    directories the run created are removed when the block ends (:meth:`discard_created`): they
    hold that run's chunks only, and left behind they would refuse the run the directory belongs to.

    Parameters
    ----------
    root
        The checkpoint directory (created by :meth:`prepare`, or on first use).
    """

    root: Path
    #: chunks reused / total, per check id, of this process' runs (filled by :func:`run_chunks`).
    reused: dict[str, tuple[int, int]] = field(default_factory=dict, compare=False)
    #: the check directories created through this object (:meth:`discard_created`).
    created: list[Path] = field(default_factory=list, compare=False)
    #: the refusals of another run's chunks through this object (their messages).
    refused: list[str] = field(default_factory=list, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))
        if self.root.exists() and not self.root.is_dir():
            raise CheckpointError(f"checkpoint={str(self.root)!r} exists and is not a directory")

    def prepare(self) -> None:
        """Create the directory and probe that it is writable: an unusable one is refused before any work."""
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=self.root, prefix=".probe.", suffix=".tmp")
            os.close(fd)
            os.unlink(tmp)
        except OSError as err:
            raise CheckpointError(f"checkpoint={str(self.root)!r}: cannot use the directory "
                                  f"({err.strerror or err})") from None

    def _refuse(self, message: str) -> CheckpointError:
        """The error refusing another run's chunks, recorded in :attr:`refused`."""
        self.refused.append(message)
        return CheckpointError(message)

    def discard_created(self) -> None:
        """Remove the check directories created through this object (a refused run's, see above)."""
        for d in self.created:
            shutil.rmtree(d, ignore_errors=True)
        self.created.clear()

    def _check_root_seed(self, root_seed: int | None) -> None:
        if root_seed is None:
            return
        path = self.root / ROOT_FILE
        if path.exists():
            try:
                stored = json.loads(path.read_text())
                seed = stored["root_seed"]
                fmt = stored.get("format")
            except (OSError, ValueError, KeyError, TypeError, AttributeError, RecursionError) as err:
                raise CheckpointError(f"checkpoint file {str(path)!r} is damaged ({type(err).__name__}: {err}); "
                                      "delete the directory, or use another checkpoint directory "
                                      "(checkpoint=, --checkpoint)") from None
            if fmt != CHECKPOINT_FORMAT:
                # Before any work, and before a key: every check directory of it is of that format.
                raise self._refuse(f"checkpoint={str(self.root)!r} was written in checkpoint format {fmt!r}; this "
                                   f"cbfverify reads format {CHECKPOINT_FORMAT} only (its chunk files carry a digest "
                                   "of their contents, and some checks draw other trials): delete the directory, or "
                                   "use another checkpoint directory (checkpoint=, --checkpoint)")
            if seed != root_seed:
                raise self._refuse(f"checkpoint={str(self.root)!r} holds the chunks of another run, with seed "
                                   f"{seed!r}; this run's seed is {root_seed!r}: they are not mixed in: use another "
                                   "checkpoint directory (checkpoint=, --checkpoint)")
            return
        self.root.mkdir(parents=True, exist_ok=True)
        _atomic_write(path, (json.dumps({"format": CHECKPOINT_FORMAT, "root_seed": root_seed}) + "\n").encode())

    def key(self, check_id: str, chunks: Sequence[Chunk], key: Mapping[str, Any]) -> dict[str, Any]:
        """The full key of a run: the caller's fields plus version, format, root seed and chunk plan."""
        sizes = [[c.group, c.start, c.size] for c in chunks]
        return _canonical({
            "check_id": check_id, "version": __version__, "format": CHECKPOINT_FORMAT,
            "root_seed": chunks[0].root_seed if chunks else None,
            "chunks": len(chunks), "plan_sha256": hashlib.sha256(json.dumps(sizes).encode()).hexdigest(),
            **{f"param:{k}": v for k, v in key.items()},
        })

    def _dir(self, check_id: str) -> Path:
        return self.root / _safe_name(check_id)

    def open(self, check_id: str, chunks: Sequence[Chunk], key: Mapping[str, Any]) -> _Store:
        """The store of one check's chunks; refuses a directory written under another key."""
        full = self.key(check_id, chunks, key)
        digest = hashlib.sha256(json.dumps(full, sort_keys=True).encode()).hexdigest()
        d = self._dir(check_id)
        kfile = d / "key.json"
        try:
            self._check_root_seed(full["root_seed"])
            if kfile.exists():
                stored = _read_key(kfile)
                if stored["key"].get("format") != CHECKPOINT_FORMAT:
                    raise self._refuse(
                        f"checkpoint={str(self.root)!r}: the chunks of {check_id!r} are in checkpoint format "
                        f"{stored['key'].get('format')!r}; this cbfverify reads format {CHECKPOINT_FORMAT} only (its "
                        f"chunk files carry a digest of their contents, and some checks draw other trials): delete "
                        f"{str(d)!r} to recompute, or use another checkpoint directory (checkpoint=, --checkpoint)")
                if stored["sha256"] != digest:
                    old = stored["key"]
                    diff = sorted(k for k in set(old) | set(full) if old.get(k) != full.get(k))
                    shown = "; ".join(f"{k}: stored {old.get(k)!r}, this run {full.get(k)!r}" for k in diff[:6])
                    raise self._refuse(
                        f"checkpoint={str(self.root)!r}: the chunks of {check_id!r} were written for another run "
                        f"({shown}); they are not mixed in: use another checkpoint directory (checkpoint=, "
                        f"--checkpoint) or delete {str(d)!r}")
            else:
                if not d.exists():
                    d.mkdir(parents=True)
                    self.created.append(d)
                _atomic_write(kfile, (json.dumps({"sha256": digest, "key": full}, indent=1, sort_keys=True)
                                      + "\n").encode())
        except OSError as err:
            raise CheckpointError(f"checkpoint={str(self.root)!r}: cannot use {str(d)!r}: {err}") from err
        return _Store(d, digest, self)


def _read_key(kfile: Path) -> dict[str, Any]:
    """A check's ``key.json``: ``{"sha256": str, "key": dict}``, or a :class:`CheckpointError` saying it is damaged."""
    try:
        stored = json.loads(kfile.read_text())
    except (ValueError, RecursionError) as err:  # JSONDecodeError, bytes that are not UTF-8, [[[...]]]
        stored = ValueError(f"{type(err).__name__}: {err}")
    if (not isinstance(stored, dict) or not isinstance(stored.get("sha256"), str)
            or not isinstance(stored.get("key"), dict)):
        why = f" ({stored})" if isinstance(stored, ValueError) else ""
        raise CheckpointError(f"checkpoint file {str(kfile)!r} is damaged{why}: it is not the key a run wrote; "
                              f"delete {str(kfile.parent)!r} to recompute that check")
    return stored


def _atomic_write(path: Path, data: bytes) -> None:
    # temp file in the same directory + os.replace: a reader sees the old file or the new one, never half
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


@dataclass(frozen=True, slots=True)
class _Store:
    directory: Path
    digest: str
    checkpoint: Checkpoint

    def _path(self, index: int) -> Path:
        return self.directory / f"chunk-{index:06d}.npz"

    def load(self, chunk: Chunk) -> dict[str, Any] | None:
        path = self._path(chunk.index)
        if not path.exists():
            return None
        try:
            header, body = _from_bytes(path.read_bytes())
        except _Damaged as err:  # reads, but is not a chunk file as written: refused, never reused or crashed on
            raise CheckpointError(f"checkpoint file {str(path)!r} is damaged ({err}); delete it to recompute") \
                from None
        except Exception as err:  # a damaged file is refused, not silently recomputed
            raise CheckpointError(f"checkpoint file {str(path)!r} is unreadable ({err}); delete it to recompute") \
                from err
        if header["sha256"] != self.digest or header["index"] != chunk.index:
            raise self.checkpoint._refuse(f"checkpoint file {str(path)!r} belongs to another run; it is not mixed in")
        if header["size"] != chunk.size:
            raise CheckpointError(f"checkpoint file {str(path)!r} is damaged (its header's size {header['size']} is "
                                  f"not the chunk's {chunk.size}); delete it to recompute")
        return body

    def save(self, chunk: Chunk, result: Mapping[str, Any]) -> None:
        data = _to_bytes(result, {"sha256": self.digest, "index": chunk.index, "size": chunk.size})
        try:
            _atomic_write(self._path(chunk.index), data)
        except OSError as err:
            raise CheckpointError(f"cannot write checkpoint file {str(self._path(chunk.index))!r}: {err}") from err


# ---- executors ----------------------------------------------------------------------------------

class Executor:
    """Where chunks run. Subclasses implement :meth:`completed`; :func:`run_chunks` does the rest.

    Parameters
    ----------
    checkpoint
        Where finished chunks are stored and found again (``None``: nowhere).
    """

    name = "executor"

    def __init__(self, *, checkpoint: Checkpoint | None = None) -> None:
        self.checkpoint = checkpoint
        #: messages of the DistributedError / CheckpointError raised inside runs: a check that hits one
        #: is reported as crashed by verify.run; the command line reads them to exit with status 2.
        self.failures: list[str] = []
        #: functions called when the ``with`` block ends, after :meth:`close` (the command line restores
        #: the log levels it changed for the run here: Dask logs the lost connection while closing too).
        self.on_exit: list[Callable[[], None]] = []

    def completed(self, fn: ChunkFn, chunks: Sequence[Chunk]) -> Iterator[tuple[int, Mapping[str, Any]]]:
        """Run ``fn`` on every chunk; yield ``(position in chunks, result)`` as each finishes."""
        raise NotImplementedError

    @property
    def workers(self) -> int:
        """Number of processes that run chunks."""
        return 1

    def close(self) -> None:
        """Release the backend's resources (idempotent)."""

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc: object) -> None:
        # The block is one run: if another run's chunks refused it, what it wrote goes (Checkpoint).
        if self.checkpoint is not None and self.checkpoint.refused:
            self.checkpoint.discard_created()
        try:
            self.close()
        finally:
            while self.on_exit:
                self.on_exit.pop()()

    def describe(self) -> str:
        """One line for logs: the backend and its size."""
        return f"{self.name} ({self.workers} worker{'s' if self.workers != 1 else ''})"


class InProcessExecutor(Executor):
    """Run the chunks one after the other in this process (the default; needs no Dask)."""

    name = "in-process"

    def completed(self, fn: ChunkFn, chunks: Sequence[Chunk]) -> Iterator[tuple[int, Mapping[str, Any]]]:
        """Run the chunks in plan order, one at a time."""
        for i, c in enumerate(chunks):
            yield i, fn(c)


def _import_distributed() -> Any:
    try:
        import distributed
    except ImportError as err:
        raise DistributedError("a Dask scheduler (scheduler=, --scheduler) needs dask.distributed, which is not "
                               f"installed: {DASK_EXTRA_HINT}") from err
    return distributed


class DaskExecutor(Executor):
    """Run the chunks as tasks of a ``dask.distributed`` cluster.

    Parameters
    ----------
    client
        A connected ``distributed.Client``.
    cluster
        The cluster this executor started (closed with it), or ``None`` for one it only uses.
    checkpoint
        As for :class:`Executor`.
    """

    name = "dask"

    def __init__(self, client: Any, cluster: Any = None, *, checkpoint: Checkpoint | None = None,
                 address: str = "") -> None:
        super().__init__(checkpoint=checkpoint)
        self.client, self.cluster, self.address = client, cluster, address

    @property
    def workers(self) -> int:
        """Workers currently connected to the scheduler."""
        return len(self.client.scheduler_info().get("workers", {}))

    def describe(self) -> str:
        """The scheduler's address and the worker count."""
        return f"dask {self.address or self.client.scheduler.address} ({self.workers} workers)"

    def completed(self, fn: ChunkFn, chunks: Sequence[Chunk]) -> Iterator[tuple[int, Mapping[str, Any]]]:
        """Submit every chunk as a task; yield results as they finish (``distributed.as_completed``)."""
        distributed = _import_distributed()
        # pure=False: every submission is a new task (keys are not derived from the arguments, so two
        # runs in one client never share a cached result they did not compute).
        futures = [self.client.submit(fn, c, pure=False) for c in chunks]
        where = {f.key: i for i, f in enumerate(futures)}
        try:
            for fut in distributed.as_completed(futures):
                try:
                    result = fut.result()
                except distributed.client.FutureCancelledError as err:
                    # Dask cancels every future when the client loses the scheduler: that is a lost
                    # connection, not a cancellation by the scheduler, and is said as one (in one line).
                    if getattr(err, "reason", None) == "scheduler-connection-lost":
                        raise DistributedError(f"lost the connection to the Dask scheduler at {self.address!r} "
                                               "(it stopped or became unreachable mid-run)") from err
                    why = getattr(err, "reason", None) or " ".join(str(err).split())
                    raise DistributedError(f"a chunk was cancelled by the scheduler at {self.address!r} ({why})") \
                        from err
                except distributed.comm.CommClosedError as err:  # not OSError: a chunk's own I/O error is its own
                    raise DistributedError(f"lost the connection to the Dask scheduler at {self.address!r}: "
                                           f"{' '.join(str(err).split())}") from err
                except distributed.scheduler.KilledWorker as err:
                    raise DistributedError(f"a chunk killed every worker that ran it (scheduler {self.address!r}): "
                                           f"{err}") from err
                fut.release()
                yield where[fut.key], result
        finally:
            # on Ctrl-C, an error, or an abandoned generator: stop the tasks still queued
            pending = [f for f in futures if not f.done()]
            if pending:
                with contextlib.suppress(Exception):
                    self.client.cancel(pending)

    def close(self) -> None:
        """Close the client, and the cluster if this executor started it."""
        with contextlib.suppress(Exception):
            self.client.close()
        if self.cluster is not None:
            with contextlib.suppress(Exception):
                self.cluster.close()
            self.cluster = None


# tcp://HOST:PORT, HOST a name, an IPv4 address or a bracketed IPv6 one. Dask's other schemes are
# refused: tls:// needs a security configuration these options do not take, inproc:// is a
# scheduler inside this very process, ws:// needs a scheduler started for it.
_SCHEDULER = re.compile(r"^tcp://(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9._-]+):([0-9]{1,5})$")

#: Most worker processes ``dask-local`` starts: 4 per core of this machine (more only oversubscribe
#: it: the chunks are single-threaded and CPU-bound, and each worker process costs ~100 MB).
MAX_LOCAL_WORKERS = 4 * (os.cpu_count() or 1)


def _check_address(scheduler: str) -> None:
    m = _SCHEDULER.match(scheduler)
    if m is None or not 1 <= int(m.group(2)) <= 65535:
        raise InvalidArgument(f"scheduler={scheduler!r} must be 'dask-local' or an address tcp://HOST:PORT such as "
                              "tcp://127.0.0.1:8786 (PORT 1-65535; only tcp:// is supported)")


def _probe_scheduler(distributed: Any, address: str, timeout: float) -> None:
    """Ask ``address`` who it is (the scheduler's ``identity`` call), within ``timeout`` s in all.

    ``distributed.Client`` waits forever on a server that accepts the connection and never
    answers, and fails deep inside on one that answers in another protocol (an HTTP server's
    first bytes read as a frame length of exabytes): this asks first, with a deadline.
    """
    import asyncio

    async def identity() -> Any:
        # Dask's connect (TCP, then its handshake) honours its timeout; the reply gets its own.
        comm = await distributed.comm.connect(address, timeout=timeout)
        try:
            await comm.write({"op": "identity", "reply": True})
            return await asyncio.wait_for(comm.read(), timeout)
        finally:
            comm.abort()

    hint = "start one with `dask scheduler` and pass the address it prints"
    silent = (f"no Dask scheduler answered at {address!r} within {timeout:g} s (something accepts connections "
              f"there but does not speak Dask's protocol); {hint}")
    try:
        # The outer deadline backs up the inner ones (Dask retries a handshake that gets no answer); its
        # 2 s of grace let an unreachable port fail with connect's own error.
        info = asyncio.run(asyncio.wait_for(identity(), timeout + 2))
    except TimeoutError:  # asyncio's, since Python 3.11
        raise DistributedError(silent) from None
    except OSError as err:
        if "handshake" in str(err).lower():
            raise DistributedError(silent) from None
        raise DistributedError(f"cannot reach the Dask scheduler at {address!r} within {timeout:g} s ({err}); "
                               f"{hint}") from None
    except Exception as err:  # noqa: BLE001  (a stranger's bytes can fail any way: MemoryError, ValueError, ...)
        raise DistributedError(f"the server at {address!r} is not a Dask scheduler (its answer could not be read: "
                               f"{type(err).__name__}); {hint}") from None
    if not isinstance(info, dict) or info.get("type") != "Scheduler":
        raise DistributedError(f"the server at {address!r} is not a Dask scheduler (it answered as "
                               f"{info.get('type') if isinstance(info, dict) else type(info).__name__!r}); {hint}")


def check_executor_options(scheduler: str | None = None, workers: int | None = None,
                           checkpoint: str | os.PathLike[str] | Checkpoint | None = None) -> Checkpoint | None:
    """:func:`make_executor`'s checks of its options, without connecting or starting anything.

    A command calls it before it creates its outputs, so that a bad ``--scheduler``,
    ``--workers`` or ``--checkpoint`` leaves nothing behind; the checkpoint directory is created
    and probed (:meth:`Checkpoint.prepare`). Returns the :class:`Checkpoint` (or ``None``).

    Raises
    ------
    InvalidArgument, CheckpointError
        As :func:`make_executor` (everything but the connection's errors).
    """
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise InvalidArgument(f"workers={workers!r} must be a positive integer")
    if checkpoint is not None and not isinstance(checkpoint, Checkpoint) and not os.fspath(checkpoint):
        raise CheckpointError("checkpoint='': a directory is needed")  # Path("") is ".", here: never meant
    ck = checkpoint if isinstance(checkpoint, Checkpoint) or checkpoint is None else Checkpoint(Path(checkpoint))
    if scheduler is None or scheduler == "in-process":
        if workers is not None:
            raise InvalidArgument(f"workers={workers!r} needs a scheduler (--scheduler dask-local or tcp://HOST:PORT)")
    elif not isinstance(scheduler, str):
        raise InvalidArgument(f"scheduler={scheduler!r} must be a string")
    elif scheduler != "dask-local":
        _check_address(scheduler)
    elif workers is not None and workers > MAX_LOCAL_WORKERS:
        raise InvalidArgument(f"workers={workers} is more than dask-local starts on this machine "
                              f"({MAX_LOCAL_WORKERS}: 4 per core); for more, start a cluster and pass its address")
    if ck is not None:
        ck.prepare()
    return ck


def make_executor(scheduler: str | None = None, workers: int | None = None, *,
                  checkpoint: str | os.PathLike[str] | Checkpoint | None = None,
                  timeout: float | None = None) -> Executor:
    """The executor named by ``--scheduler`` / ``--workers`` / ``--checkpoint``.

    Parameters
    ----------
    scheduler
        ``None`` (in process), ``"dask-local"`` (start a ``LocalCluster`` of ``workers`` single-threaded
        worker processes, default 2), or a scheduler address ``tcp://HOST:PORT`` (connect; with
        ``workers``, wait until that many workers have joined).
    workers
        See ``scheduler``; not allowed in process.
    checkpoint
        A directory (or :class:`Checkpoint`) for finished chunks.
    timeout
        Seconds to wait for the scheduler and the workers (default :data:`CONNECT_TIMEOUT`).

    Raises
    ------
    DistributedError
        Dask is not installed (the message says which extra to install), the scheduler cannot
        be reached, or what answers at the address is not a Dask scheduler (the message names the
        address), or no worker joined in time.
    InvalidArgument
        ``scheduler`` is neither ``"dask-local"`` nor ``tcp://HOST:PORT``; ``workers`` is not a
        positive integer, is given without a scheduler, or exceeds :data:`MAX_LOCAL_WORKERS` for
        ``dask-local``.
    CheckpointError
        ``checkpoint`` is empty, or cannot be created or written (before any work).
    """
    ck = check_executor_options(scheduler, workers, checkpoint)
    if scheduler is None or scheduler == "in-process":
        return InProcessExecutor(checkpoint=ck)
    distributed = _import_distributed()
    import logging

    timeout = CONNECT_TIMEOUT if timeout is None else float(timeout)

    if scheduler == "dask-local":
        n = 2 if workers is None else workers
        # single-threaded worker processes: the kernels are single-threaded numpy/numba, and processes
        # (not threads) give each its own GIL. No dashboard, and the scheduler's HTTP server on a free
        # port (":0"): its default, 8787, is taken by any other cluster on the machine.
        try:
            cluster = distributed.LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                               dashboard_address=":0", scheduler_kwargs={"dashboard": False},
                                               silence_logs=logging.ERROR)
            client = distributed.Client(cluster, timeout=timeout)
        except Exception as err:
            raise DistributedError(f"could not start a Dask LocalCluster of {n} workers: {err}") from err
        return DaskExecutor(client, cluster, checkpoint=ck, address=str(cluster.scheduler_address))
    _probe_scheduler(distributed, scheduler, timeout)
    try:
        client = distributed.Client(scheduler, timeout=timeout)
    except (OSError, TimeoutError) as err:
        raise DistributedError(f"cannot reach the Dask scheduler at {scheduler!r} within {timeout:g} s ({err}); "
                               "start one with `dask scheduler` and pass the address it prints") from None
    try:
        client.wait_for_workers(1 if workers is None else workers, timeout=timeout)
    except (OSError, TimeoutError) as err:
        client.close()
        raise DistributedError(f"the Dask scheduler at {scheduler!r} has fewer than {workers or 1} worker(s) after "
                               f"{timeout:g} s ({err}); start workers with `dask worker {scheduler}`") from None
    return DaskExecutor(client, None, checkpoint=ck, address=scheduler)


# ---- running a plan -----------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class ChunkRun:
    """The results of a plan, in chunk order, and how many came from the checkpoint."""

    results: tuple[dict[str, Any], ...]
    reused: int
    computed: int


def run_chunks(fn: ChunkFn, chunks: Sequence[Chunk], *, executor: Executor | None = None,
               key: Mapping[str, Any] | None = None, progress: Progress | None = None,
               label: str | None = None) -> ChunkRun:
    """Run ``fn`` on every chunk and return the results in chunk order.

    Parameters
    ----------
    fn
        ``chunk -> mapping`` of numpy arrays, scalars, strings, lists and dicts (numpy scalars come
        back as the Python scalars of the same value, tuples as lists: what the checkpoint's JSON
        keeps). Must be a function of the chunk alone (it runs on any worker, possibly twice). Dask
        pickles it with cloudpickle.
    chunks
        The plan (:func:`plan`, :func:`plan_groups`), all of one check.
    executor
        Where to run (default: in process, no checkpoint).
    key
        What else the results depend on (parameters, budgets, the function under test): part of
        the checkpoint key, so a checkpoint computed for other values is refused.
    progress
        The bar: chunks done / total, rate and ETA, the same for every backend.
    label
        The bar's name (default: the check id).
    """
    ex = InProcessExecutor() if executor is None else executor
    if not chunks:
        return ChunkRun((), 0, 0)
    try:
        return _run(fn, chunks, ex, key, progress, label)
    except (CheckpointError, DistributedError) as err:
        ex.failures.append(str(err))
        raise


def _run(fn: ChunkFn, chunks: Sequence[Chunk], ex: Executor, key: Mapping[str, Any] | None,
         progress: Progress | None, label: str | None) -> ChunkRun:
    check_id = chunks[0].check_id
    if any(c.check_id != check_id for c in chunks):
        raise InvalidArgument("run_chunks: every chunk of a plan must belong to the same check")
    if [c.index for c in chunks] != list(range(len(chunks))):
        raise InvalidArgument("run_chunks: chunk indices must be 0, 1, ... in plan order")
    store = ex.checkpoint.open(check_id, chunks, key or {}) if ex.checkpoint is not None else None
    results: list[dict[str, Any] | None] = [None] * len(chunks)
    if store is not None:
        for i, c in enumerate(chunks):
            results[i] = store.load(c)
    todo = [i for i, r in enumerate(results) if r is None]
    reused = len(chunks) - len(todo)
    if ex.checkpoint is not None:
        ex.checkpoint.reused[check_id] = (reused, len(chunks))
    prog = Progress(enabled=False) if progress is None else progress
    with prog.stage(label or check_id, total=len(chunks), unit="chunk") as bar:
        if reused:
            bar.describe(f"{reused} reused from checkpoint")
            bar.advance(reused)
        for pos, result in ex.completed(fn, [chunks[i] for i in todo]):
            i = todo[pos]
            out = _normalize(result)
            if store is not None:
                store.save(chunks[i], out)
            results[i] = out
            bar.advance()
    return ChunkRun(tuple(r for r in results if r is not None), reused, len(todo))
