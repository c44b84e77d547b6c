"""Ctrl-C and SIGTERM (issue 15, item 2): prompt stop, one line, the finished work kept, exit 130.

Three layers: the compiled Monte Carlo kernel called in blocks gives the same bits as
one call; the library raises :class:`cbfverify.interrupts.Interrupted` carrying what
finished; a real subprocess sent SIGINT or SIGTERM mid-run writes a partial report that
validates against its schema and exits 130 with one line on stderr.
"""

from __future__ import annotations

import csv
import fcntl
import json
import os
import pty
import re
import select
import signal
import struct
import subprocess
import sys
import termios
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cbfverify import bench
from cbfverify import montecarlo as mc
from cbfverify.cli import main
from cbfverify.interrupts import Interrupted
from cbfverify.montecarlo import simulate
from cbfverify.montecarlo.protocol import Protocol, draw_trials
from cbfverify.montecarlo.rows import default_rows
from tests.test_schema import assert_valid

_FIELDS = ("collided", "first_step", "min_h", "min_h_sampled", "int_nominal", "int_saturated", "active_steps",
           "active_nominal", "active_saturated", "max_norm")


# --- 1. blocks of kernel calls change no bit ---------------------------------------------------------------

def _rows(protocol: Protocol, n: int, budget: int, monkeypatch: pytest.MonkeyPatch) -> tuple[dict[str, Any], int]:
    """Every default row over ``n`` trials with ``_CALL_BUDGET = budget``; the results and the kernel calls made."""
    calls = 0
    kernel = simulate._advance

    def counting(*args: Any) -> Any:
        nonlocal calls
        calls += 1
        return kernel(*args)

    monkeypatch.setattr(simulate, "_CALL_BUDGET", budget)
    monkeypatch.setattr(simulate, "_advance", counting)
    trials = draw_trials(n, 3, protocol)
    out = simulate.run_rows(trials, protocol, default_rows())
    monkeypatch.undo()
    return out, calls


@pytest.mark.parametrize("collision", ["sample", "intersample"])
def test_chunked_kernel_calls_give_the_same_bits(collision: str, monkeypatch: pytest.MonkeyPatch) -> None:
    # Exact equality (0 ulps, as tolerances "scalar_vs_batch_ulps"): the blocks only regroup
    # independent per-trial loops; the cross-arc reductions are minima, exact in any order.
    prot = Protocol().replace(horizon=4.0, collision=collision)
    n = 90
    whole, calls_whole = _rows(prot, n, 10**12, monkeypatch)
    # 37 trial-steps per call: 1 step of blocks of 37 trials (sample) or blocks of 1 trial x 64 steps.
    chunked, calls_chunked = _rows(prot, n, 37, monkeypatch)
    steps = prot.n_steps
    assert calls_whole == 2 * -(-steps // (200 if collision == "sample" else 64))
    assert calls_chunked > 10 * calls_whole  # the blocking happened (the test is not vacuous)
    assert any(r.collided.any() for r in whole.values())  # first_step is exercised, not all -1
    for name, ref in whole.items():
        for f in _FIELDS:
            np.testing.assert_array_equal(getattr(chunked[name], f), getattr(ref, f), err_msg=f"{name}.{f}")


def test_a_broken_block_offset_would_be_caught(monkeypatch: pytest.MonkeyPatch) -> None:
    # The comparison above fails when the blocks are wrong: number the arcs of every block from
    # trial 0 (the kernel's local numbering, uncorrected) and the per-trial minima move.
    prot = Protocol().replace(horizon=4.0, collision="intersample")
    whole, _ = _rows(prot, 90, 10**12, monkeypatch)
    blocks = simulate._blocks
    monkeypatch.setattr(simulate, "_blocks", lambda n, size: [(0, b - a) if a else (a, b) for a, b in blocks(n, size)])
    monkeypatch.setattr(simulate, "_CALL_BUDGET", 37)
    broken = simulate.run_rows(draw_trials(90, 3, prot), prot, default_rows())
    assert not all(np.array_equal(broken[k].min_h, whole[k].min_h) for k in whole)


# --- 2. the library keeps what finished -------------------------------------------------------------------

def _stop_at_row(name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    real = simulate._run_row

    def run_row(trials, protocol, row, bar=None):  # type: ignore[no-untyped-def]
        if row.name == name:
            raise KeyboardInterrupt
        return real(trials, protocol, row, bar)

    monkeypatch.setattr(simulate, "_run_row", run_row)


def test_run_study_interrupted_keeps_the_finished_rows(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _stop_at_row("filter", monkeypatch)
    with pytest.raises(Interrupted) as info:
        mc.run_study(40, 0, Protocol().replace(horizon=2.0), readings="one", per_trial=True)
    assert isinstance(info.value, KeyboardInterrupt)  # callers that do not look for it stop as on Ctrl-C
    exp, readings = info.value.partial
    assert exp.interrupted and list(exp.results) == ["nominal"] and readings == []
    doc = mc.experiment_json(exp, readings)
    assert doc["interrupted"] is True and doc["finished"] == {"rows": ["nominal"], "readings": []}
    assert_valid("montecarlo", json.loads(json.dumps(doc)))
    mc.write_csv(exp, tmp_path / "t.csv")
    with (tmp_path / "t.csv").open() as fh:
        lines = list(csv.DictReader(fh))
    assert len(lines) == 40 and all(r["interrupted"] == "1" and r["collided_filter"] == "" for r in lines)
    assert "INTERRUPTED" in mc.summary_text(exp, readings)


def test_interrupted_document_without_the_mark_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    # The schema accepts missing rows only when "interrupted" is true: the same document unmarked fails.
    import jsonschema

    from tests.test_schema import validator

    _stop_at_row("filter", monkeypatch)
    with pytest.raises(Interrupted) as info:
        mc.run_study(20, 0, Protocol().replace(horizon=1.0), readings="none")
    doc = json.loads(json.dumps(mc.experiment_json(*info.value.partial)))
    doc["interrupted"] = False
    with pytest.raises(jsonschema.ValidationError):
        validator("montecarlo").validate(doc)


def test_later_reading_interrupted_keeps_the_base_and_finished_readings(monkeypatch: pytest.MonkeyPatch) -> None:
    real = simulate._run_row
    seen: list[str] = []

    def run_row(trials, protocol, row, bar=None):  # type: ignore[no-untyped-def]
        seen.append(protocol.label())
        if len(set(seen)) == 3:  # the third reading
            raise KeyboardInterrupt
        return real(trials, protocol, row, bar)

    monkeypatch.setattr(simulate, "_run_row", run_row)
    with pytest.raises(Interrupted) as info:
        mc.run_study(30, 0, Protocol().replace(horizon=1.0), readings="one", attribution=False)
    exp, readings = info.value.partial
    assert exp.interrupted and set(exp.results) == {"nominal", "filter"} and len(readings) == 2
    assert_valid("montecarlo", json.loads(json.dumps(mc.experiment_json(exp, readings))))


def test_bench_interrupted_keeps_the_finished_methods(monkeypatch: pytest.MonkeyPatch) -> None:
    real = bench._time_scalar

    def stop(*args: Any) -> Any:
        raise KeyboardInterrupt

    monkeypatch.setattr(bench, "_time_scalar", stop)
    cfg = bench.BenchConfig(calls=20, batches=2, methods=("closed-form-numpy", "closed-form-python"), min_seconds=0)
    with pytest.raises(Interrupted) as info:
        bench.run_bench(cfg)
    res = info.value.partial
    assert res.interrupted and [m.id for m in res.methods] == ["closed-form-numpy"]
    doc = json.loads(json.dumps(res.to_dict()))
    assert doc["interrupted"] is True
    assert_valid("bench", doc)
    monkeypatch.setattr(bench, "_time_scalar", real)
    assert bench.run_bench(cfg).interrupted is False


def test_cli_montecarlo_interrupted_writes_atomically_and_exits_130(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    _stop_at_row("filter", monkeypatch)
    (tmp_path / "r.json").write_text("previous")
    rc = main(["montecarlo", "--trials", "30", "--horizon", "1", "--readings", "none", "--no-progress",
               "--json", str(tmp_path / "r.json"), "--csv", str(tmp_path / "r.csv")])
    assert rc == 130
    doc = json.loads((tmp_path / "r.json").read_text())
    assert doc["interrupted"] is True and list(doc["rates"]) == ["nominal"]
    assert_valid("montecarlo", doc)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.csv", "r.json"]  # no temporary file left
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("cbfverify montecarlo: interrupted; rows finished: nominal")


def test_cli_interrupt_while_writing_leaves_the_previous_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    # A second Ctrl-C during the write of the partial report: the previous file stays intact.
    import cbfverify.output as output

    _stop_at_row("filter", monkeypatch)

    def stopped_write(path, data, *, option="output"):  # type: ignore[no-untyped-def]
        with output.atomic_path(path, option=option) as tmp:
            tmp.write_bytes(data[:10])
            raise KeyboardInterrupt

    monkeypatch.setattr(output, "write_bytes", stopped_write)
    (tmp_path / "r.json").write_text("previous")
    rc = main(["montecarlo", "--trials", "20", "--horizon", "1", "--readings", "none", "--no-progress",
               "--json", str(tmp_path / "r.json")])
    assert rc == 130 and (tmp_path / "r.json").read_text() == "previous"
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]
    assert capsys.readouterr().err.strip() == "cbfverify montecarlo: interrupted"


# --- 3. a real process, a real signal ----------------------------------------------------------------------

# tqdm's bar with a count above zero: "  12%|#2   | 1.20M/10.0M [..." (unit_scale) or "3/20 [".
_BAR = re.compile(r"\|\s*([0-9.]+)([kMG]?)/[0-9.]+[kMG]?\s*\[")


def _bar_with_work(text: str, label: str, started: bool = False) -> bool:
    """Whether a bar naming ``label`` shows a count above zero (``started``: whether it is drawn at all)."""
    for seg in reversed(re.split(r"[\r\n]", text)):
        if label in seg:
            m = _BAR.search(seg)
            if m and (started or float(m.group(1)) > 0):
                return True
    return False


def _messages(text: str) -> list[str]:
    """The lines of ``text`` that are not progress bars (nor the blanks tqdm leaves clearing them)."""
    out = []
    for seg in re.split(r"[\r\n]", text):
        seg = re.sub(r"\x1b\[[0-9;]*[A-Za-z]", "", seg).strip()
        if seg and not ("%|" in seg or _BAR.search(seg)):
            out.append(seg)
    return out


def run_and_signal(argv: list[str], cwd: Path, sig: int, label: str, *, started: bool = False,
                   timeout: float = 240.0) -> tuple[int, float, list[str]]:
    """Start ``cbfverify argv`` with stderr on a pseudo-terminal (so that it draws progress bars), wait until
    the bar named ``label`` shows work (``started``: is drawn, i.e. the stage before it finished), send
    ``sig``; the exit status, the seconds from the signal to the exit, and the non-bar lines written to
    stderr after the signal."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 160, 0, 0))
    # A shell's background job (and so this test when run as one) ignores SIGINT, and an ignored
    # signal stays ignored across exec; the child must get Python's own Ctrl-C handler, as in a terminal.
    proc = subprocess.Popen([sys.executable, "-m", "cbfverify", *argv], cwd=cwd, stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=slave,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    os.close(slave)
    before = b""
    after = b""
    sent_at: float | None = None
    deadline = time.monotonic() + timeout
    try:
        while True:
            if time.monotonic() > deadline:
                raise AssertionError(f"no progress on {label!r} within {timeout} s: {before[-500:]!r}")
            ready, _, _ = select.select([master], [], [], 0.05)
            chunk = b""
            if ready:
                try:
                    chunk = os.read(master, 65536)
                except OSError:  # EIO: the child closed the terminal (it exited)
                    chunk = b""
                if not chunk:
                    break
            if sent_at is None:
                before += chunk
                if _bar_with_work(before.decode(errors="replace"), label, started):
                    sent_at = time.perf_counter()
                    proc.send_signal(sig)
                elif proc.poll() is not None:
                    raise AssertionError(f"exited ({proc.returncode}) before {label!r} showed work: {before[-800:]!r}")
            else:
                after += chunk
        rc = proc.wait(timeout=30)
        assert sent_at is not None
        latency = time.perf_counter() - sent_at
    finally:
        os.close(master)
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return rc, latency, _messages(after.decode(errors="replace"))


# A signal-to-exit bound for a loaded 2-core machine; the latency itself is measured by
# benchmarks/bench_interrupt.py (speed goals live in benchmarks, not in tests). Generous because a
# numba compilation in progress (a cold cache: the first run after any kernel source changed) holds
# the signal until it returns; this bound only catches a run that does not stop at all.
_GENEROUS_S = 30.0


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_montecarlo_subprocess_signal(sig: int, tmp_path: Path) -> None:
    # A 60 s horizon (6,000 steps): each row runs for seconds, so the signal lands inside the filter row.
    argv = ["montecarlo", "--trials", "10000", "--horizon", "60", "--readings", "none", "--no-attribution",
            "--json", "r.json", "--csv", "r.csv"]
    rc, latency, lines = run_and_signal(argv, tmp_path, sig, "filter (")
    print(f"montecarlo {signal.Signals(sig).name}: {latency:.3f} s from the signal to the exit")
    assert rc == 130
    assert len(lines) == 1 and lines[0].startswith("cbfverify montecarlo: interrupted; rows finished: nominal;")
    doc = json.loads((tmp_path / "r.json").read_text())
    assert doc["interrupted"] is True and doc["finished"]["rows"] == ["nominal"]
    assert_valid("montecarlo", doc)
    with (tmp_path / "r.csv").open() as fh:
        head = next(csv.reader(fh))
    assert head[-1] == "interrupted"
    assert latency < _GENEROUS_S


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_verify_subprocess_signal(sig: int, tmp_path: Path) -> None:
    rc, latency, lines = run_and_signal(["verify", "--quick", "--json", "r.json"], tmp_path, sig, "checks")
    print(f"verify {signal.Signals(sig).name}: {latency:.3f} s from the signal to the exit")
    assert rc == 130
    assert len(lines) == 1 and re.match(r"cbfverify verify: interrupted after \d+ rows", lines[0]), lines
    doc = json.loads((tmp_path / "r.json").read_text())
    assert doc["interrupted"] is True
    assert_valid("verify", doc)
    assert latency < _GENEROUS_S


def test_bench_subprocess_signal(tmp_path: Path) -> None:
    # closed-form-numpy is timed first (3 batches), then closed-form-python repeats passes over 2,000
    # states for seconds (10,000 passes at most): signalled once its bar is drawn. Its first pass is
    # too short for tqdm to redraw a count above 0, hence started=True.
    argv = ["bench", "--methods", "closed-form-numpy", "closed-form-python", "--calls", "2000", "--batches", "3",
            "--min-seconds", "60", "--json", "b.json"]
    rc, latency, lines = run_and_signal(argv, tmp_path, signal.SIGINT, "closed-form-python", started=True)
    print(f"bench SIGINT: {latency:.3f} s from the signal to the exit")
    assert rc == 130
    assert lines == ["cbfverify bench: interrupted; methods finished: closed-form-numpy; written to b.json"], lines
    doc = json.loads((tmp_path / "b.json").read_text())
    assert doc["interrupted"] is True and [m["id"] for m in doc["methods"]] == ["closed-form-numpy"]
    assert_valid("bench", doc)
    assert latency < _GENEROUS_S


# --- 4. deferred_interrupts: every held signal takes effect ------------------------------------------------

_ROOT = Path(__file__).resolve().parents[1]


def _python(code: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    """``code`` in a fresh interpreter (a signal at its default disposition would end the test runner)."""
    env = {**os.environ, "PYTHONPATH": str(_ROOT)}
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True, text=True, timeout=60)


def test_deferred_interrupts_delivers_a_sigterm_held_with_a_sigint() -> None:
    # SIGINT re-raised first was a KeyboardInterrupt out of the loop of deliveries: the SIGTERM held
    # with it was never delivered. Now SIGTERM goes first and each handler runs, whichever raises.
    from cbfverify.interrupts import deferred_interrupts

    seen: list[str] = []

    def term(signum: int, frame: Any) -> None:
        seen.append("TERM")

    def term_raising(signum: int, frame: Any) -> None:
        seen.append("TERM")
        raise SystemExit(143)

    def int_recording(signum: int, frame: Any) -> None:
        seen.append("INT")
        raise KeyboardInterrupt

    old_term, old_int = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    try:
        signal.signal(signal.SIGTERM, term)
        # Python's own SIGINT handler, whatever this process started with (a job started in the
        # background by a non-interactive shell starts with SIGINT ignored, and keeps it so).
        signal.signal(signal.SIGINT, signal.default_int_handler)
        with pytest.raises(KeyboardInterrupt), deferred_interrupts():
            os.kill(os.getpid(), signal.SIGINT)
            os.kill(os.getpid(), signal.SIGTERM)
        assert seen == ["TERM"]
        # both handlers raise: both run, the first exception (SIGTERM's) propagates
        seen.clear()
        signal.signal(signal.SIGTERM, term_raising)
        signal.signal(signal.SIGINT, int_recording)
        with pytest.raises(SystemExit), deferred_interrupts():
            os.kill(os.getpid(), signal.SIGINT)
            os.kill(os.getpid(), signal.SIGTERM)
        assert seen == ["TERM", "INT"]
        assert signal.getsignal(signal.SIGTERM) is term_raising and signal.getsignal(signal.SIGINT) is int_recording
    finally:
        signal.signal(signal.SIGTERM, old_term)
        signal.signal(signal.SIGINT, old_int)


def test_a_default_sigterm_held_with_a_sigint_ends_the_process(tmp_path: Path) -> None:
    # The review's case: SIGTERM at its default disposition, the KeyboardInterrupt caught by the caller;
    # the process carried on and exited 0.
    code = ("import os, signal, sys\nfrom cbfverify.interrupts import deferred_interrupts\n"
            "try:\n    with deferred_interrupts():\n        os.kill(os.getpid(), signal.SIGINT)\n"
            "        os.kill(os.getpid(), signal.SIGTERM)\nexcept KeyboardInterrupt:\n    pass\nsys.exit(0)\n")
    res = _python(code, tmp_path)
    assert res.returncode == -signal.SIGTERM, (res.returncode, res.stderr)


def test_a_default_sigterm_during_the_swap_leaves_no_staging_directory(tmp_path: Path) -> None:
    # Library use, no SIGTERM handler: the held SIGTERM ended the process when the deferred block ended,
    # before staged_dir's `finally` removed its staging directory from out.
    code = ("import os, signal\nfrom cbfverify import output\nreal = os.replace\n"
            "def replace(src, dst):\n    os.kill(os.getpid(), signal.SIGTERM)  # held: the step goes on\n"
            "    return real(src, dst)\n"
            "os.replace = replace\n"
            "with output.staged_dir('out', ('a.txt', 'b.txt')) as stage:\n"
            "    (stage / 'a.txt').write_text('new a')\n"
            "print('not reached')\n")
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "a.txt").write_text("old a")
    (tmp_path / "out" / "b.txt").write_text("old b")
    res = _python(code, tmp_path)
    assert res.returncode == -signal.SIGTERM and "not reached" not in res.stdout, (res.returncode, res.stderr)
    assert {p.name: p.read_text() for p in (tmp_path / "out").iterdir()} == {"a.txt": "new a"}
