"""The chunk engine (cbfverify.chunks) in process: plans, seeds, checkpoints, resumption, refusals."""

from __future__ import annotations

import builtins
import io
import json

import numpy as np
import pytest

from cbfverify import chunks
from cbfverify.errors import CheckpointError, DistributedError, InvalidArgument


def _draws(c: chunks.Chunk) -> dict:
    x = c.rng().standard_normal(c.size)
    return {"sum": float(x.sum()), "head": x[:3], "group": c.group, "nested": {"n": c.size, "t": (1, 2)}}


def test_plan_cuts_fixed_size_chunks_with_seeds_from_the_chunk_alone() -> None:
    pl = chunks.plan_groups("thm-II.2", {"box": 10, "tiny": 0, "dyadic": 3}, 4, 7)
    assert [(c.group, c.start, c.size, c.index) for c in pl] == [
        ("box", 0, 4, 0), ("box", 4, 4, 1), ("box", 8, 2, 2), ("dyadic", 0, 3, 3)]
    # the seed is (root seed, check id, index): the same chunk draws the same numbers, a different one not
    a, b = pl[1].rng().random(5), chunks.Chunk("thm-II.2", 1, 4, 4, 7, "box").rng().random(5)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, pl[2].rng().random(5))
    assert not np.array_equal(a, chunks.Chunk("prop-II.4", 1, 4, 4, 7, "box").rng().random(5))
    assert not np.array_equal(a, chunks.Chunk("thm-II.2", 1, 4, 4, 8, "box").rng().random(5))
    assert len(chunks.plan("x", 0, 5, 0)) == 0 and len(chunks.plan("x", 11, 5, 0)) == 3
    with pytest.raises(InvalidArgument, match="chunk_size"):
        chunks.plan("x", 10, 0, 0)
    with pytest.raises(InvalidArgument, match="n_items"):
        chunks.plan("x", -1, 5, 0)


def test_results_come_back_in_chunk_order_normalised() -> None:
    pl = chunks.plan("order", 50, 8, 3)
    run = chunks.run_chunks(_draws, pl)
    assert run.reused == 0 and run.computed == len(pl) == 7
    assert [r["nested"]["n"] for r in run.results] == [8] * 6 + [2]
    # a fresh result is what a checkpoint would give back: tuples become lists, arrays stay arrays
    assert run.results[0]["nested"]["t"] == [1, 2] and isinstance(run.results[0]["head"], np.ndarray)
    back = chunks.run_chunks(lambda c: {"x": np.float64(0.1), "k": np.int64(3), "b": np.bool_(True)}, pl).results[0]
    assert back == {"x": 0.1, "k": 3, "b": True} and type(back["x"]) is float and type(back["b"]) is bool
    with pytest.raises(InvalidArgument, match="same check"):
        chunks.run_chunks(_draws, (*pl[:2], chunks.Chunk("other", 2, 0, 1, 3)))


class _Interrupt:
    """A chunk function that is interrupted (Ctrl-C) at its ``stop``-th call."""

    def __init__(self, stop: int) -> None:
        self.calls, self.stop = 0, stop

    def __call__(self, c: chunks.Chunk) -> dict:
        self.calls += 1
        if self.calls == self.stop:
            raise KeyboardInterrupt
        return _draws(c)


def test_interrupted_run_resumes_from_its_checkpoint_to_the_identical_result(tmp_path) -> None:  # type: ignore[no-untyped-def]
    pl = chunks.plan("mc", 90, 10, 11)
    ref = chunks.run_chunks(_draws, pl)
    ck = chunks.Checkpoint(tmp_path / "ck")
    ex = chunks.InProcessExecutor(checkpoint=ck)
    with pytest.raises(KeyboardInterrupt):
        chunks.run_chunks(_Interrupt(5), pl, executor=ex, key={"n": 90})
    assert len(list((tmp_path / "ck" / "mc").glob("chunk-*.npz"))) == 4
    counting = _Interrupt(10**9)
    run = chunks.run_chunks(counting, pl, executor=ex, key={"n": 90})
    assert (run.reused, run.computed, counting.calls) == (4, 5, 5)
    assert ck.reused["mc"] == (4, 9)
    for a, b in zip(ref.results, run.results, strict=True):
        assert a["sum"] == b["sum"] and np.array_equal(a["head"], b["head"]) and a["nested"] == b["nested"]
    # everything stored: a third run computes nothing
    assert chunks.run_chunks(_Interrupt(1), pl, executor=ex, key={"n": 90}).computed == 0


def test_a_checkpoint_of_another_run_is_refused_not_mixed(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    pl = chunks.plan("sweep", 40, 10, 0)
    ex = chunks.InProcessExecutor(checkpoint=chunks.Checkpoint(tmp_path))
    chunks.run_chunks(_draws, pl, executor=ex, key={"lam": 1.0})
    with pytest.raises(CheckpointError, match=r"param:lam: stored 1.0, this run 2.0"):
        chunks.run_chunks(_draws, pl, executor=ex, key={"lam": 2.0})
    with pytest.raises(CheckpointError, match="another run, with seed 0; this run's seed is 1"):
        chunks.run_chunks(_draws, chunks.plan("sweep", 40, 10, 1), executor=ex, key={"lam": 1.0})
    with pytest.raises(CheckpointError, match="plan_sha256"):
        chunks.run_chunks(_draws, chunks.plan("sweep", 40, 8, 0), executor=ex, key={"lam": 1.0})
    assert ex.failures and "another run" in ex.failures[0]
    monkeypatch.setattr(chunks, "__version__", "99.0")
    with pytest.raises(CheckpointError, match="version: stored '0"):
        chunks.run_chunks(_draws, pl, executor=ex, key={"lam": 1.0})
    monkeypatch.undo()
    # a chunk file copied in from another run is refused too (its hash names the run)
    other = tmp_path / "o"
    chunks.run_chunks(_draws, pl, executor=chunks.InProcessExecutor(checkpoint=chunks.Checkpoint(other)),
                      key={"lam": 3.0})
    (tmp_path / "sweep" / "chunk-000001.npz").write_bytes((other / "sweep" / "chunk-000001.npz").read_bytes())
    with pytest.raises(CheckpointError, match="belongs to another run"):
        chunks.run_chunks(_draws, pl, executor=ex, key={"lam": 1.0})
    (tmp_path / "sweep" / "chunk-000001.npz").write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="unreadable"):
        chunks.run_chunks(_draws, pl, executor=ex, key={"lam": 1.0})
    key = json.loads((tmp_path / "sweep" / "key.json").read_text())
    assert key["key"]["check_id"] == "sweep" and len(key["sha256"]) == 64
    (tmp_path / "f").write_text("")
    with pytest.raises(CheckpointError, match="not a directory"):
        chunks.Checkpoint(tmp_path / "f")


def test_a_damaged_key_is_refused_and_an_unusable_directory_before_any_work(tmp_path) -> None:  # type: ignore[no-untyped-def]
    pl = chunks.plan("sweep", 40, 10, 0)
    chunks.run_chunks(_draws, pl, executor=chunks.InProcessExecutor(checkpoint=chunks.Checkpoint(tmp_path)))
    key = tmp_path / "sweep" / "key.json"
    for damaged in ('{"key": ', "[]", "", '{"sha256": 1, "key": {}}', b"\xff\xfe"):
        key.write_bytes(damaged if isinstance(damaged, bytes) else damaged.encode())
        with pytest.raises(CheckpointError, match="key.json' is damaged.*delete"):
            chunks.run_chunks(_draws, pl, executor=chunks.InProcessExecutor(checkpoint=chunks.Checkpoint(tmp_path)))
    (tmp_path / chunks.ROOT_FILE).write_text("{")
    with pytest.raises(CheckpointError, match="checkpoint.json' is damaged"):
        chunks.run_chunks(_draws, pl, executor=chunks.InProcessExecutor(checkpoint=chunks.Checkpoint(tmp_path)))
    with pytest.raises(CheckpointError, match="checkpoint='': a directory is needed"):
        chunks.make_executor(checkpoint="")
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(CheckpointError, match="cannot use the directory"):
        chunks.make_executor(checkpoint=blocker / "ck")  # a path through a file: refused when made, not at a check


def test_a_refused_run_leaves_the_checkpoint_as_it_found_it(tmp_path) -> None:  # type: ignore[no-untyped-def]
    # Run A writes checks "x" and "z". Run B (same seed, another budget) uses a new check "y" and
    # then "z" under another key: refused at z, B's "y" is removed with the block that made it, so
    # it cannot refuse a later run; A's own directories stay.
    def ck() -> chunks.Checkpoint:
        return chunks.Checkpoint(tmp_path)

    with chunks.InProcessExecutor(checkpoint=ck()) as ex:
        chunks.run_chunks(_draws, chunks.plan("x", 20, 10, 0), executor=ex, key={"n": 1})
        chunks.run_chunks(_draws, chunks.plan("z", 20, 10, 0), executor=ex, key={"n": 1})
    with pytest.raises(CheckpointError, match="the chunks of 'z' were written for another run"):
        with chunks.InProcessExecutor(checkpoint=ck()) as ex:
            chunks.run_chunks(_draws, chunks.plan("y", 20, 10, 0), executor=ex, key={"n": 2})
            assert (tmp_path / "y").is_dir()
            chunks.run_chunks(_draws, chunks.plan("z", 20, 10, 0), executor=ex, key={"n": 2})
    assert sorted(p.name for p in tmp_path.iterdir()) == [chunks.ROOT_FILE, "x", "z"]
    # Another seed is refused at the first check it opens, before its work and before it writes.
    with pytest.raises(CheckpointError, match="another run, with seed 0; this run's seed is 5"):
        with chunks.InProcessExecutor(checkpoint=ck()) as ex:
            chunks.run_chunks(_draws, chunks.plan("w", 20, 10, 5), executor=ex, key={"n": 1})
    assert not (tmp_path / "w").exists()
    # A run that is not refused keeps what it wrote.
    with chunks.InProcessExecutor(checkpoint=ck()) as ex:
        chunks.run_chunks(_draws, chunks.plan("y", 20, 10, 0), executor=ex, key={"n": 2})
    assert (tmp_path / "y" / "chunk-000001.npz").is_file()


def test_scheduler_options_are_validated_and_dask_absence_names_the_extra(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    assert isinstance(chunks.make_executor(), chunks.InProcessExecutor)
    with pytest.raises(InvalidArgument, match="needs a scheduler"):
        chunks.make_executor(None, 2)
    with pytest.raises(InvalidArgument, match="scheduler='local'"):
        chunks.make_executor("local")
    with pytest.raises(InvalidArgument, match="workers=0"):
        chunks.make_executor("dask-local", 0)
    # Only tcp://HOST:PORT: a malformed address or another scheme is bad usage, refused before Dask
    # is imported (each was an internal error inside distributed).
    for bad in ("tcp://127.0.0.1:notaport", "tcp://127.0.0.1:70000", "tcp://127.0.0.1:0", "inproc://x",
                "tls://127.0.0.1:1", "tcp://[::1:8786", "tcp://", "tcp://host"):
        with pytest.raises(InvalidArgument, match="only tcp:// is supported"):
            chunks.make_executor(bad)
    with pytest.raises(InvalidArgument, match=f"workers={chunks.MAX_LOCAL_WORKERS + 1} is more than dask-local"):
        chunks.make_executor("dask-local", chunks.MAX_LOCAL_WORKERS + 1)
    real_import = builtins.__import__

    def no_dask(name, *a, **k):  # type: ignore[no-untyped-def]
        if name.split(".")[0] in ("distributed", "dask"):
            raise ImportError(f"No module named {name!r}")
        return real_import(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_dask)
    with pytest.raises(DistributedError, match=r"pip install -e '\.\[dask\]'"):
        chunks.make_executor("dask-local", 1)
    from cbfverify.cli import main
    assert main(["verify", "--check", "sweep", "--scheduler", "tcp://127.0.0.1:9"]) == 2


def test_killed_verify_run_resumes_from_its_checkpoint_to_the_identical_report(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    """A real interruption: ``cbfverify verify --checkpoint`` SIGKILLed mid-sweep, then run again."""
    import signal
    import subprocess
    import sys
    import time

    from cbfverify.cli import main

    ck = tmp_path / "ck"
    # 1.5e6 states: 13 strata of ~115k states, 13 chunks (< CHUNK each); ~0.2 s a chunk
    base = ["verify", "--quick", "--check", "sweep", "--no-progress", "--seed", "6", "--states", "1500000"]
    proc = subprocess.Popen([sys.executable, "-m", "cbfverify", *base, "--checkpoint", str(ck)],
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        t_end = time.monotonic() + 120
        while time.monotonic() < t_end and proc.poll() is None and len(list(ck.glob("sweep/chunk-*.npz"))) < 3:
            time.sleep(0.005)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    stored = len(list(ck.glob("sweep/chunk-*.npz")))
    assert proc.returncode == -signal.SIGKILL and 3 <= stored < 13, stored
    assert main([*base, "--checkpoint", str(ck), "--json", str(tmp_path / "resumed.json")]) == 0
    assert f"reused {stored} of 13 chunks" in capsys.readouterr().err
    assert main([*base, "--json", str(tmp_path / "straight.json")]) == 0

    def strip(d):  # type: ignore[no-untyped-def]
        if isinstance(d, dict):
            return {k: strip(v) for k, v in d.items() if k != "seconds"}
        return [strip(x) for x in d] if isinstance(d, list) else d

    a, b = (json.loads((tmp_path / f).read_text()) for f in ("resumed.json", "straight.json"))
    assert strip(a) == strip(b)
    assert len(list(ck.glob("sweep/chunk-*.npz"))) == 13


def test_chunked_gap_integrate_and_sd_filter_checks_resume_from_a_checkpoint_to_the_identical_claims(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from cbfverify.checks.intersample import gap_claims, integrate_claims
    from cbfverify.checks.sampled_data import margin_sound_claims, sd_filter_claims
    from cbfverify.verify import CheckContext

    for fn, n in ((gap_claims, 40_000), (integrate_claims, 30), (sd_filter_claims, 20_000),
                  (margin_sound_claims, 500)):
        plain = [c.to_dict() for c in fn(CheckContext(seed=3, quick=True), n=n)]
        ck = chunks.Checkpoint(tmp_path / fn.__name__)
        first = [c.to_dict() for c in fn(CheckContext(seed=3, quick=True, executor=chunks.InProcessExecutor(
            checkpoint=ck)), n=n)]
        again = chunks.InProcessExecutor(checkpoint=ck)
        second = [c.to_dict() for c in fn(CheckContext(seed=3, quick=True, executor=again), n=n)]
        assert plain == first == second
        (check_id, (reused, total)), = ck.reused.items()
        assert reused == total > 1, (check_id, reused, total)
        # another seed draws other states: its chunks differ (the seed is part of every chunk's stream)
        other = [c.to_dict() for c in fn(CheckContext(seed=4, quick=True), n=n)]
        assert other != plain


def test_a_sweep_keeps_one_chunk_of_states_alive_only_while_it_runs() -> None:
    # checks/sweeps.py holds the previous chunk's states between chunks (malloc would otherwise return
    # and re-fault that memory every chunk); once the sweep is over nothing is held
    from cbfverify.checks import sweeps
    from cbfverify.verify import CheckContext

    seen: list[bool] = []
    orig = sweeps.sample

    def spy(*a, **k):  # type: ignore[no-untyped-def]
        seen.append(sweeps._LAST_BATCH[0] is not None)
        return orig(*a, **k)

    sweeps.sample = spy
    try:
        sweeps.thm_ii2_claim(CheckContext(seed=1, states=4_000, quick=True), search_examples=0)
    finally:
        sweeps.sample = orig
    assert len(seen) > 2 and not seen[0] and all(seen[1:])
    assert sweeps._LAST_BATCH[0] is None


def test_sd_conservatism_in_chunks_resumes_and_refuses_another_runs_checkpoint(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from cbfverify.checks.sampled_data import conservatism_claims
    from cbfverify.errors import CheckpointError
    from cbfverify.verify import CheckContext

    # 20,000 states: 2 chunks of states (the last one short); 6 trials at dt = 0.05 for each of 12 filters
    kw = dict(n=20_000, dts=(0.05,), trials=6)
    plain = [c.to_dict() for c in conservatism_claims(CheckContext(seed=3, quick=True), **kw)]
    ck = chunks.Checkpoint(tmp_path / "ck")
    first = [c.to_dict() for c in conservatism_claims(
        CheckContext(seed=3, quick=True, executor=chunks.InProcessExecutor(checkpoint=ck)), **kw)]
    again = chunks.Checkpoint(tmp_path / "ck")
    second = [c.to_dict() for c in conservatism_claims(
        CheckContext(seed=3, quick=True, executor=chunks.InProcessExecutor(checkpoint=again)), **kw)]
    assert plain == first == second and plain[0]["verdict"] == "confirmed"
    assert again.reused == {"sd-conservatism": (2, 2), "sd-conservatism-loop": (12, 12)}
    assert "20,000 states" in plain[0]["details"]["markdown"]
    # another seed draws other states, and its chunks are refused by this checkpoint, not mixed in
    assert conservatism_claims(CheckContext(seed=4, quick=True), **kw)[0].to_dict() != plain[0]
    with pytest.raises(CheckpointError, match="another run, with seed 3; this run's seed is 4"):
        conservatism_claims(CheckContext(seed=4, quick=True, executor=chunks.InProcessExecutor(checkpoint=ck)), **kw)
    with pytest.raises(CheckpointError, match="param:trials"):
        conservatism_claims(CheckContext(seed=3, quick=True, executor=chunks.InProcessExecutor(checkpoint=ck)),
                            **{**kw, "trials": 7})


def test_a_checkpoint_refused_when_its_check_opens_leaves_no_new_output_directory(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    # The same seed with other settings is refused only when the check opens (its key depends on
    # the plan), after sweep created --out and montecarlo --figures: the refused run removes them.
    from cbfverify.cli import main

    pytest.importorskip("pyarrow")
    ck = tmp_path / "ck"
    base = ["sweep", "--states", "200", "--no-progress", "--no-sampled-data", "--checkpoint", str(ck)]
    assert main([*base, "--trials", "20", "--out", str(tmp_path / "first")]) == 0
    assert main([*base, "--trials", "30", "--out", str(tmp_path / "second")]) == 2
    assert not (tmp_path / "second").exists()
    # An existing --out is left alone (only an empty directory this run created is removed).
    (tmp_path / "mine").mkdir()
    assert main([*base, "--trials", "30", "--out", str(tmp_path / "mine")]) == 2
    assert (tmp_path / "mine").is_dir()
    mc = ["montecarlo", "--no-progress", "--no-attribution", "--checkpoint", str(tmp_path / "mck")]
    assert main([*mc, "--trials", "20"]) in (0, 1)
    assert main([*mc, "--trials", "30", "--figures", str(tmp_path / "figs")]) == 2
    assert not (tmp_path / "figs").exists()
    assert "were written for another run" in capsys.readouterr().err


def test_bad_distributed_options_stop_sweep_before_it_creates_its_directory(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    from cbfverify.cli import main

    pytest.importorskip("pyarrow")
    base = ["sweep", "--trials", "300", "--states", "2000", "--no-progress"]
    for i, extra in enumerate((["--scheduler", "tcp://127.0.0.1:notaport"], ["--checkpoint", ""],
                               ["--checkpoint", str(tmp_path / "file" / "ck")])):
        (tmp_path / "file").write_text("")
        out = tmp_path / f"out{i}"
        assert main([*base, "--out", str(out), *extra]) == 2
        assert not out.exists(), extra
    err = capsys.readouterr().err
    assert "only tcp:// is supported" in err and "--checkpoint '': empty path" in err


def test_a_chunk_file_with_a_valid_header_but_another_body_is_refused_as_damaged(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    # The sweep's S2-state chunks: the header kept, the body emptied or one count edited.
    from cbfverify.cli import main

    argv = ["sweep", "--trials", "2", "--states", "2", "--horizon", "0.1", "--no-sampled-data", "--no-progress",
            "--checkpoint", str(tmp_path / "ck"), "--out", str(tmp_path / "o")]
    assert main(argv) == 0
    path = tmp_path / "ck" / "sweep-states" / "chunk-000000.npz"
    good = path.read_bytes()
    with np.load(path) as z:
        meta = json.loads(str(z["__meta__"]))
    for body in ({}, {**meta["body"], "s2_infeasible": 250}):
        buf = io.BytesIO()
        np.savez(buf, __meta__=np.array(json.dumps({"header": meta["header"], "body": body})))
        path.write_bytes(buf.getvalue())
        capsys.readouterr()
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert f"checkpoint file {str(path)!r} is damaged (its body does not match the SHA-256" in err, err
    for header in ({k: v for k, v in meta["header"].items() if k != "body_sha256"}, {**meta["header"], "index": "0"}):
        buf = io.BytesIO()
        np.savez(buf, __meta__=np.array(json.dumps({"header": header, "body": meta["body"]})))
        path.write_bytes(buf.getvalue())
        assert main(argv) == 2
        assert f"checkpoint file {str(path)!r} is damaged (its header's" in capsys.readouterr().err
    path.write_bytes(good)
    assert main(argv) == 0  # the file as written is reused


def test_a_checkpoint_of_the_previous_format_is_refused_by_name(tmp_path) -> None:  # type: ignore[no-untyped-def]
    (tmp_path / chunks.ROOT_FILE).write_text(json.dumps({"format": 1, "root_seed": 0}))
    ck = chunks.Checkpoint(tmp_path)
    with pytest.raises(CheckpointError, match=r"written in checkpoint format 1; this cbfverify reads format 2"):
        chunks.run_chunks(_draws, chunks.plan("x", 4, 2, 0), executor=chunks.InProcessExecutor(checkpoint=ck))
