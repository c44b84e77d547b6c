"""Real Dask components: a LocalCluster, and a `dask scheduler` with `dask worker`s as separate processes.

Every run here is compared with the in-process run of the same plan: the results (and the
``verify`` report, timing aside) must be identical. The worker-kill test kills a worker process by
its pid while it is running a chunk; the run must still complete with the identical result.
"""

from __future__ import annotations

import functools
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from cbfverify import chunks
from cbfverify.checks import sweeps
from cbfverify.cli import main
from cbfverify.errors import DistributedError
from cbfverify.verify import CheckContext

pytest.importorskip("distributed", reason="the dask extra (pip install -e '.[dask]') is not installed")

ROOT = Path(__file__).resolve().parents[1]
#: Seconds a test waits for a scheduler or worker process to come up: generous for a loaded 2-core machine.
STARTUP = 60.0


def _draws(c: chunks.Chunk) -> dict:
    x = c.rng().standard_normal(c.size)
    return {"sum": float(x.sum()), "head": x[:4], "pid": 0}


def _slow(c: chunks.Chunk, *, marks: str, delay: float) -> dict:
    """``_draws`` after ``delay`` seconds, leaving start/done marks (file names carry the worker's pid)."""
    Path(marks, f"start-{c.index}-{os.getpid()}").touch()
    time.sleep(delay)
    out = _draws(c)
    Path(marks, f"done-{c.index}-{os.getpid()}").touch()
    return out


def _same(a: chunks.ChunkRun, b: chunks.ChunkRun) -> bool:
    return all(x["sum"] == y["sum"] and np.array_equal(x["head"], y["head"])
               for x, y in zip(a.results, b.results, strict=True)) and len(a.results) == len(b.results)


def _strip(d):  # type: ignore[no-untyped-def]
    # The timing fields, and verify's meta.kernel_cache: the process that wrote the report, whose
    # canaries are those of the kernels that ran in it (docs/distributed.md, "Deterministic").
    if isinstance(d, dict):
        return {k: _strip(v) for k, v in d.items()
                if k not in ("seconds", "wall_seconds", "elapsed_seconds", "kernel_cache")}
    if isinstance(d, list):
        return [_strip(x) for x in d]
    return d


# ---- LocalCluster ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def local() -> chunks.Executor:
    with chunks.make_executor("dask-local", 2) as ex:
        yield ex


def test_local_cluster_gives_the_in_process_results(local: chunks.Executor) -> None:
    assert local.workers == 2 and "dask" in local.describe()
    pl = chunks.plan("lc", 300, 16, 4)
    assert _same(chunks.run_chunks(_draws, pl), chunks.run_chunks(_draws, pl, executor=local))


def test_sweep_claims_identical_on_a_local_cluster(local: chunks.Executor) -> None:
    ctx = dict(seed=9, states=30_000, quick=True)
    a = sweeps.sweep_claims(CheckContext(**ctx), search_examples=10)
    b = sweeps.sweep_claims(CheckContext(**ctx, executor=local), search_examples=10)
    assert [c.to_dict() for c in a] == [c.to_dict() for c in b]
    assert a[0].details["classes"]["certified"] > 0
    for claim in (sweeps.sat_bound_claim, sweeps.norm_exceedance_claim, sweeps.idempotence_claim):
        x = claim(CheckContext(**ctx), n_states=6_000, search_examples=5)
        y = claim(CheckContext(**ctx, executor=local), n_states=6_000, search_examples=5)
        assert x.to_dict() == y.to_dict() and x.states_checked >= 6_000, x.id
    from cbfverify.checks.intersample import intersample_claims

    x = intersample_claims(CheckContext(**ctx), n=150)
    y = intersample_claims(CheckContext(**ctx, executor=local), n=150)
    assert [c.to_dict() for c in x] == [c.to_dict() for c in y] and x[0].states_checked == 150
    from cbfverify.checks.intersample import gap_claims, integrate_claims

    # 2 x 20,000 grazing states: 2 chunks per group, the last ones short; 50 states: 3 chunks
    x = gap_claims(CheckContext(**ctx), n=40_000)
    y = gap_claims(CheckContext(**ctx, executor=local), n=40_000)
    assert [c.to_dict() for c in x] == [c.to_dict() for c in y] and x[0].verdict == "reproduced"
    x = integrate_claims(CheckContext(**ctx), n=50)
    y = integrate_claims(CheckContext(**ctx, executor=local), n=50)
    assert [c.to_dict() for c in x] == [c.to_dict() for c in y] and x[0].states_checked == 50
    from cbfverify.checks.sampled_data import broken_filters, default_filters, sd_filter_claims

    # 20,000 states: 2 chunks; the broken filters are refuted, so their counterexamples are compared too
    fl = default_filters(0.01, ["exact", "bgp-cor3"]) + broken_filters(0.01, ["z-margin", "one-step"])
    x = sd_filter_claims(CheckContext(**ctx), fl, n=20_000)
    y = sd_filter_claims(CheckContext(**ctx, executor=local), fl, n=20_000)
    assert [c.to_dict() for c in x] == [c.to_dict() for c in y]
    assert [c.verdict for c in x] == ["confirmed", "confirmed", "refuted", "refuted"]
    from cbfverify.checks.sampled_data import margin_sound_claims

    for scale in (1.0, 0.5):  # 0.5: broken margins, refuted with counterexamples
        x = margin_sound_claims(CheckContext(**ctx), n=500, margin_scale=scale, methods=["exact", "bgp-thm2"])
        y = margin_sound_claims(CheckContext(**ctx, executor=local), n=500, margin_scale=scale,
                                methods=["exact", "bgp-thm2"])
        assert [c.to_dict() for c in x] == [c.to_dict() for c in y]
        assert {c.verdict for c in x} == {"confirmed" if scale == 1.0 else "refuted"}


def test_sweep_table_identical_on_a_local_cluster(local: chunks.Executor) -> None:
    from cbfverify import sweep

    grid = sweep.Grid(lam=(0.5, 1.0), dt=(0.01, 0.02))
    a = sweep.run_sweep(grid, trials=12, states=300, seed=5)
    b = sweep.run_sweep(grid, trials=12, states=300, seed=5, executor=local)
    assert a.to_dict() == b.to_dict() and len(a.rows) == 4


def test_sd_conservatism_identical_on_a_local_cluster(local: chunks.Executor) -> None:
    from cbfverify.checks.sampled_data import conservatism_claims

    kw = dict(n=20_000, dts=(0.01, 0.05), trials=6)  # 2 chunks of states per dt; loops at dt = 0.05
    x = conservatism_claims(CheckContext(seed=9, quick=True), **kw)
    y = conservatism_claims(CheckContext(seed=9, quick=True, executor=local), **kw)
    assert [c.to_dict() for c in x] == [c.to_dict() for c in y] and x[0].verdict == "confirmed"


def test_montecarlo_identical_chunked_in_process_and_on_a_local_cluster(local: chunks.Executor, tmp_path) -> None:  # type: ignore[no-untyped-def]
    from cbfverify import montecarlo as mc

    prot = mc.Protocol(collision="intersample", horizon=4.0)  # 400 steps: most early collisions, a fifth of the cost
    rows = (*mc.default_rows(), mc.sampled_data_row(prot.dt))
    plan = mc.TrialPlan(700, 3, 300)  # 3 chunks, each drawing its own trials, the last one short
    whole = mc.run_rows(plan.draw(prot), prot, rows)  # every trial at once, in this process
    ck = chunks.InProcessExecutor(checkpoint=chunks.Checkpoint(tmp_path))
    for ex in (None, ck, local):
        part = mc.run_plan_rows(plan, prot, rows, executor=ex, per_trial=True)
        for name, r in whole.items():
            assert mc.rate(part[name]) == mc.rate(r), name
            assert np.array_equal(part[name].collided, r.collided) and np.array_equal(part[name].min_h_trials, r.min_h)
    assert whole["filter"].collided.any()  # the comparison covers colliding trials
    # the whole experiment, attribution included: the same JSON in process and on the cluster
    exp_a = mc.run_experiment(plan, prot)
    exp_b = mc.run_experiment(plan, prot, executor=local)
    assert len(exp_a.attributions) > 0
    assert [(a.trial, a.primary, a.causes, a.facts) for a in exp_a.attributions] == \
        [(b.trial, b.primary, b.causes, b.facts) for b in exp_b.attributions]
    assert _strip(mc.experiment_json(exp_a)) == _strip(mc.experiment_json(exp_b))
    assert ck.checkpoint is not None and ck.checkpoint.reused == {
        f"montecarlo-{r.name}-{prot.label()}+trials": (0, 3) for r in rows}
    # the command line: the same JSON summary and CSV (timing aside) in process and on dask-local
    base = ["montecarlo", "--trials", "6000", "--seed", "1", "--readings", "none", "--no-progress",
            "--horizon", "2"]  # 2 chunks of the default 5,000 trials
    main([*base, "--json", str(tmp_path / "a.json"), "--csv", str(tmp_path / "a.csv")])
    main([*base, "--scheduler", "dask-local", "--workers", "2", "--json", str(tmp_path / "b.json"),
          "--csv", str(tmp_path / "b.csv")])
    a, b = (json.loads((tmp_path / f).read_text()) for f in ("a.json", "b.json"))
    assert _strip(a) == _strip(b) and a["trials"] == 6000 and a["trial_chunk"] == mc.TRIAL_CHUNK
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()


def _untimed(report: dict) -> dict:
    """A JSON report without its timing fields, as ``Report.to_dict(timing=False)`` defines them."""
    out = _strip(report)
    # The counts without the timing rows, as to_dict(timing=False) has them: latency-500x's verdict
    # (not-reproduced or inconclusive) moved with the machine's load between the two runs and
    # failed this test once.
    out["counts"] = dict(Counter(c["verdict"] for c in out["claims"] if not c.get("timing_dependent")))
    for c in out["claims"]:
        if c.get("timing_dependent"):
            for key in ("verdict", "evidence", "worst_margin", "details", "counterexample", "states_checked",
                        "statistics"):  # the list of Report.to_dict(timing=False): a timing row's statistics vary
                c.pop(key, None)
    return out


def test_verify_json_identical_in_process_and_on_dask_local(tmp_path: Path) -> None:
    # every check that runs chunked; the whole --quick suite is the slow test below
    base = ["verify", "--quick", "--no-progress", "--seed", "4", "--states", "20000", "--check", "sweep",
            "--check", "sat-bound", "--check", "norm-exceedance", "--check", "idempotence",
            "--check", "remark-IV.2-gap", "--check", "intersample-integrate"]
    assert main([*base, "--json", str(tmp_path / "a.json")]) == 0
    assert main([*base, "--scheduler", "dask-local", "--workers", "2", "--json", str(tmp_path / "b.json")]) == 0
    a, b = (json.loads((tmp_path / f).read_text()) for f in ("a.json", "b.json"))
    assert _strip(a) == _strip(b) and len(a["claims"]) == 7


@pytest.mark.slow
def test_whole_quick_suite_identical_in_process_and_on_dask_local(tmp_path: Path) -> None:
    base = ["verify", "--quick", "--no-progress", "--seed", "7"]
    main([*base, "--json", str(tmp_path / "a.json")])
    main([*base, "--scheduler", "dask-local", "--json", str(tmp_path / "b.json")])
    a, b = (json.loads((tmp_path / f).read_text()) for f in ("a.json", "b.json"))
    assert _untimed(a) == _untimed(b) and not a["errors"]


# ---- a scheduler and workers as separate processes (the path a cluster user takes) ------------------

def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class _Cluster:
    """``dask scheduler`` and ``dask worker`` processes on 127.0.0.1; every one killed in :meth:`close`."""

    def __init__(self, n_workers: int) -> None:
        self.port = _free_port()
        self.address = f"tcp://127.0.0.1:{self.port}"
        self.env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
        self.procs: list[subprocess.Popen[bytes]] = []
        # --idle-timeout / --death-timeout: a process that outlives a crashed test still stops by itself
        self._spawn(["scheduler", "--host", "127.0.0.1", "--port", str(self.port), "--no-dashboard",
                     "--dashboard-address", ":0",
                     "--idle-timeout", "300"])
        self.workers = [self._spawn(["worker", self.address, "--nthreads", "1", "--no-nanny", "--no-dashboard",
                                     "--host", "127.0.0.1", "--death-timeout", "60", "--name", f"w{i}"])
                        for i in range(n_workers)]

    def _spawn(self, argv: list[str]) -> subprocess.Popen[bytes]:
        p = subprocess.Popen([sys.executable, "-m", "dask", *argv], cwd=ROOT, env=self.env,
                             stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        self.procs.append(p)
        return p

    def close(self) -> None:
        for p in reversed(self.procs):
            if p.poll() is None:
                p.kill()
        for p in self.procs:
            p.wait(timeout=30)


@pytest.fixture
def cluster() -> _Cluster:
    c = _Cluster(2)
    try:
        yield c
    finally:
        c.close()


def test_separate_scheduler_and_workers_give_the_in_process_results_and_survive_a_killed_worker(
        cluster: _Cluster, tmp_path: Path) -> None:
    pl = chunks.plan("kill", 12 * 8, 8, 21)
    ref = chunks.run_chunks(_draws, pl)
    fn = functools.partial(_slow, marks=str(tmp_path), delay=0.4)
    victim = cluster.workers[0]
    killed: list[int] = []

    def kill_when_busy() -> None:
        # kill worker 0 while it is in the middle of a chunk: a start mark of its pid without a done mark
        t_end = time.monotonic() + STARTUP
        while time.monotonic() < t_end and not killed:
            for f in tmp_path.glob(f"start-*-{victim.pid}"):
                if not (tmp_path / f.name.replace("start", "done")).exists():
                    os.kill(victim.pid, signal.SIGKILL)
                    killed.append(int(f.name.split("-")[1]))
                    return
            time.sleep(0.01)

    with chunks.make_executor(cluster.address, 2, timeout=STARTUP) as ex:
        assert ex.workers == 2
        assert _same(ref, chunks.run_chunks(_draws, pl, executor=ex))  # all workers alive
        killer = threading.Thread(target=kill_when_busy, daemon=True)
        killer.start()
        run = chunks.run_chunks(fn, pl, executor=ex)
        killer.join(timeout=5)
        assert killed, "the worker was never caught in the middle of a chunk"
        victim.wait(timeout=10)
        assert victim.returncode == -signal.SIGKILL
        # the chunk the dead worker held was recomputed elsewhere; every result is the in-process one
        assert _same(ref, run) and run.computed == len(pl)
        assert any(f.name.startswith(f"done-{killed[0]}-") for f in tmp_path.iterdir())
        assert ex.workers == 1
    # verify through the same cluster (one worker left): the report of the in-process run
    base = ["verify", "--quick", "--check", "sweep", "--no-progress", "--seed", "2", "--states", "13000"]
    assert main([*base, "--json", str(tmp_path / "a.json")]) == 0
    assert main([*base, "--scheduler", cluster.address, "--json", str(tmp_path / "b.json")]) == 0
    a, b = (json.loads((tmp_path / f).read_text()) for f in ("a.json", "b.json"))
    assert _strip(a) == _strip(b)
    # the Monte Carlo study through the same cluster: every chunk draws its own trials on a worker
    mc_args = ["montecarlo", "--trials", "900", "--seed", "3", "--readings", "none", "--no-progress", "--horizon", "4"]
    main([*mc_args, "--json", str(tmp_path / "c.json")])
    main([*mc_args, "--scheduler", cluster.address, "--json", str(tmp_path / "d.json")])
    c, d = (json.loads((tmp_path / f).read_text()) for f in ("c.json", "d.json"))
    assert _strip(c) == _strip(d) and c["rates"]["filter"]["trials"] == 900


def test_scene_montecarlo_through_a_separate_scheduler_gives_the_in_process_report(
        cluster: _Cluster, tmp_path: Path) -> None:
    # cbfverify montecarlo --scene on tcp://: every row's chunks drawn and run by the worker processes
    base = ["montecarlo", "--scene", str(ROOT / "docs" / "scenes" / "squeeze.json"), "--trials", "20",
            "--horizon", "1.0", "--seed", "3", "--no-progress"]
    assert main([*base, "--json", str(tmp_path / "a.json")]) == 0
    assert main([*base, "--scheduler", cluster.address, "--workers", "2", "--json", str(tmp_path / "b.json")]) == 0
    a, b = (json.loads((tmp_path / f).read_text()) for f in ("a.json", "b.json"))
    assert _strip(a) == _strip(b) and a["trials"] == 20


def _serve(port: int, reply: bytes | None, stop: threading.Event) -> threading.Thread:
    """A TCP server that is no Dask scheduler: it sends ``reply`` to each connection, or nothing (None)."""
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.1", port))
    srv.listen(8)
    srv.settimeout(0.2)
    held: list[socket.socket] = []

    def loop() -> None:
        while not stop.is_set():
            try:
                conn, _ = srv.accept()
            except TimeoutError:
                continue
            if reply is None:
                held.append(conn)  # accepted, never answered
            else:
                conn.sendall(reply)
                conn.close()
        for c in held:
            c.close()
        srv.close()

    th = threading.Thread(target=loop, daemon=True)
    th.start()
    return th


@pytest.mark.parametrize(("reply", "message"), [
    (None, "no Dask scheduler answered at"),  # Client waited forever on it
    (b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n", "is not a Dask scheduler"),  # exit 3 before
])
def test_a_server_that_is_no_scheduler_is_a_clear_error_not_a_hang(reply: bytes | None, message: str) -> None:
    port = _free_port()
    stop = threading.Event()
    th = _serve(port, reply, stop)
    try:
        t0 = time.perf_counter()
        with pytest.raises(DistributedError, match=message):
            chunks.make_executor(f"tcp://127.0.0.1:{port}", timeout=2.0)
        assert time.perf_counter() - t0 < 30
    finally:
        stop.set()
        th.join(5)


def test_unreachable_scheduler_is_a_clear_error_naming_the_address(capsys: pytest.CaptureFixture[str]) -> None:
    address = f"tcp://127.0.0.1:{_free_port()}"  # nothing listens there
    with pytest.raises(DistributedError, match=address.replace(".", r"\.")):
        chunks.make_executor(address, timeout=1.0)
    chunks_timeout = chunks.CONNECT_TIMEOUT
    try:
        chunks.CONNECT_TIMEOUT = 1.0
        assert main(["verify", "--check", "sweep", "--no-progress", "--scheduler", address]) == 2
    finally:
        chunks.CONNECT_TIMEOUT = chunks_timeout
    err = capsys.readouterr().err
    assert f"cannot reach the Dask scheduler at {address!r}" in err


def test_sweep_and_every_scheduler_command_silence_every_dask_logger_then_restore_them(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    # Dask's configuration gives distributed.client a level of its own: the parent's CRITICAL did not
    # silence its ERROR traceback of a lost scheduler. No cluster needed: the executor is a stand-in.
    import argparse
    import logging

    import distributed  # noqa: F401  (configures the loggers)

    from cbfverify.cli import _distributed

    own = {name: lg.level for name, lg in logging.root.manager.loggerDict.items()
           if name.startswith("distributed") and isinstance(lg, logging.Logger) and lg.level != logging.NOTSET}
    assert "distributed.client" in own  # the case the parent's level does not cover
    monkeypatch.delenv("CBFVERIFY_DEBUG", raising=False)
    monkeypatch.setattr(_distributed, "make_executor", lambda *a, **k: chunks.InProcessExecutor())
    args = argparse.Namespace(scheduler="tcp://127.0.0.1:1", workers=None, checkpoint=None)
    with _distributed.executor_from(args):
        for name in own:
            assert logging.getLogger(name).getEffectiveLevel() == logging.CRITICAL, name
        assert logging.getLogger("distributed.client").isEnabledFor(logging.ERROR) is False
    assert {name: logging.getLogger(name).level for name in own} == own  # restored after the run


def test_a_lost_scheduler_is_said_as_such_in_one_line(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from distributed.client import FutureCancelledError

    class _Fut:
        key = "k"

        def done(self) -> bool:
            return True

        def result(self):  # type: ignore[no-untyped-def]
            raise FutureCancelledError("k", "scheduler-connection-lost", "Client lost the connection.\nPlease re-run.")

    class _Client:
        def submit(self, fn, c, pure=False):  # type: ignore[no-untyped-def]
            return _Fut()

    import distributed

    ex = chunks.DaskExecutor(_Client(), address="tcp://127.0.0.1:18786")
    monkeypatch.setattr(distributed, "as_completed", lambda futures: iter(futures))
    with pytest.raises(DistributedError) as err:
        list(ex.completed(_draws, chunks.plan("x", 2, 2, 0)))
    msg = str(err.value)
    assert msg.startswith("lost the connection to the Dask scheduler at 'tcp://127.0.0.1:18786'") and "\n" not in msg
    assert "cancelled" not in msg
