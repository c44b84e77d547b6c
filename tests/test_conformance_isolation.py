"""The filter under test runs in a child process: exits, crashes and hangs are reported, never passed.

Each test here spawns a child interpreter (about 1-2 s each): they are few on purpose.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from cbfverify.conformance import CLibrary, check_filter
from cbfverify.errors import FilterUnderTestError

C_DIR = Path(__file__).parent / "c"

BAD = textwrap.dedent("""
    import ctypes, os, sys, time
    import numpy as np
    from cbfverify import safety_filter

    def good(p, v, u):
        return safety_filter(p, v, u)

    def exits(p, v, u):
        print("FILTER-SAYS-HI")  # the filter's own output goes to stderr, not into the report
        if p.shape[0] > 4:      # passes the probe batch, then ends the process
            sys.exit(0)
        return safety_filter(p, v, u)

    def hard_exit(p, v, u):
        if p.shape[0] > 4:
            os._exit(0)
        return safety_filter(p, v, u)

    def segfault(p, v, u):
        if p.shape[0] > 4:
            ctypes.string_at(0)
        return safety_filter(p, v, u)

    def hangs(p, v, u):
        if p.shape[0] > 4:
            time.sleep(1000)
        return safety_filter(p, v, u)

    def interrupts(p, v, u):
        if p.shape[0] > 4:
            raise KeyboardInterrupt
        return safety_filter(p, v, u)

    def slow(p, v, u):
        time.sleep(0.02)
        return safety_filter(p, v, u)

    def raise_then_slow(p, v, u):
        if p.shape[0] > 4:
            raise RuntimeError("batched call not supported")
        time.sleep(0.02)
        return safety_filter(p, v, u)
""")


@pytest.fixture
def bad_module(tmp_path, monkeypatch):
    (tmp_path / "bad_filters.py").write_text(BAD)
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    return tmp_path


def test_cli_sys_exit_in_the_filter_is_exit_status_4_not_a_pass(bad_module):
    exe = Path(sys.executable).with_name("cbfverify")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "cbfverify"]
    res = subprocess.run([*cmd, "check", "bad_filters:exits", "--states", "2000"], cwd=bad_module,
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 4, (res.stdout, res.stderr)
    assert "terminated" in res.stderr and "SystemExit(0)" in res.stderr
    assert "CONFORMS" not in res.stdout
    assert "FILTER-SAYS-HI" in res.stderr and "FILTER-SAYS-HI" not in res.stdout


@pytest.mark.parametrize("name, message", [
    pytest.param("hard_exit", "exited with status 0", marks=pytest.mark.slow),  # same path as the segfault
    ("segfault", "SIGSEGV"),
    ("hangs", "timed out"),
    # The child ignores SIGINT, so a KeyboardInterrupt there is the filter's own: named, like SystemExit
    # (before, the child died with a traceback and the parent could only say "exited with status 1").
    ("interrupts", "raised KeyboardInterrupt itself"),
])
def test_exit_crash_and_hang_raise_filter_under_test_error(bad_module, name, message):
    with pytest.raises(FilterUnderTestError, match=message) as info:
        check_filter(f"bad_filters:{name}", states=2_000, isolate=True, timeout=3.0)
    assert info.value.kind == ("timed out" if name == "hangs" else "terminated")


def test_a_timeout_while_re_running_a_raising_batch_names_the_batch_exception(bad_module):
    # The batch raised at once; its states run one at a time (0.02 s each) past the timeout: the
    # message says so, not "no answer on a batch" as if the batch had hung.
    with pytest.raises(FilterUnderTestError, match=r"one at a time after the batch raised RuntimeError: "
                                                   r"batched call not supported") as info:
        check_filter("bad_filters:raise_then_slow", states=2_000, isolate=True, timeout=1.0, batch_size=256)
    assert info.value.kind == "timed out"


def test_budget_gives_an_honest_partial_report():
    import time

    from cbfverify import safety_filter

    def slow(p, v, u):
        time.sleep(0.02)
        return safety_filter(p, v, u)

    # Compile everything the sweep uses first, so that the budget is spent on batches, not on numba.
    check_filter(safety_filter, states=2_000)
    # >= 0.02 s per call of 16 states, budget 1 s: at most 50 batches, 800 states, under the 1,000-state
    # minimum sample, yet time for every stratum's first batch even on a loaded machine.
    part = check_filter(slow, states=20_000, budget=1.0, batch_size=16)
    assert part.budget_exhausted and part.inconclusive and not part.passed
    assert 0 < part.states_checked < 1_000 and part.verdict == "inconclusive"
    assert sum(s.not_run for s in part.per_stratum) > 0
    assert "PARTIAL" in part.summary()
    # Every stratum got its share before the budget ended (round robin over the strata).
    assert all(s.judged > 0 for s in part.per_stratum if s.stratum != "huge")
    # Past the minimum sample the partial sweep conforms, and says it is partial. (Each stratum's
    # first calls are small, SMALL_CALLS: the first ~100 calls judge only ~150 states.)
    ok = check_filter(slow, states=20_000, budget=1.0, batch_size=16, min_states=10)
    assert ok.passed and ok.budget_exhausted and "PARTIAL" in ok.summary()


def test_in_process_sys_exit_is_reported_too():
    def exits(p, v, u):
        raise SystemExit(3)

    with pytest.raises(FilterUnderTestError, match=r"SystemExit\(3\)"):
        check_filter(exits, states=100)


def test_fast_math_library_flush_to_zero_is_detected_in_the_child(tmp_path):
    # -ffast-math links crtfastmath, which turns on flush-to-zero when the library loads: in the
    # child only, so the reference keeps IEEE arithmetic and the verdict stands, with a note.
    cc = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if cc is None:
        pytest.skip("no C compiler (cc, gcc or clang) on PATH")
    lib = tmp_path / "libfast.so"
    subprocess.run([cc, "-O2", "-ffast-math", "-fPIC", "-shared", str(C_DIR / "ref_filter.c"), "-o", str(lib),
                    "-lm"], check=True, capture_output=True)
    rep = check_filter(CLibrary(str(lib), "cbf_filter"), states=2_000, isolate=True)
    from cbfverify.conformance.cfilter import flushes_subnormals
    assert not flushes_subnormals()  # this process was never touched
    if not rep.flush_to_zero:
        pytest.skip("this platform's -ffast-math does not enable flush-to-zero at load time")
    assert "flushes subnormals" in rep.summary()


def test_a_closure_cannot_be_isolated_and_says_what_to_do():
    from cbfverify.errors import InvalidArgument

    k = 2.0

    def closure(p, v, u):
        return u * k

    with pytest.raises(InvalidArgument, match="MODULE:FUNCTION"):
        check_filter(closure, states=100, isolate=True)


def test_a_script_without_a_main_guard_is_told_to_add_one(bad_module):
    # spawn imports the script again in the child, which calls check_filter once more at its top
    # level: that is the user's script, not their filter crashing, and the error says what to do.
    (bad_module / "unguarded.py").write_text(textwrap.dedent("""
        from cbfverify.conformance import check_filter
        from cbfverify.errors import InvalidArgument
        try:
            check_filter("bad_filters:good", isolate=True, states=64)
        except InvalidArgument as err:
            print("REFUSED:", err)
        else:
            print("NO ERROR")
    """))
    out = subprocess.run([sys.executable, "unguarded.py"], cwd=bad_module, capture_output=True, text=True,
                         timeout=300)
    assert out.stdout.startswith("REFUSED:"), (out.stdout, out.stderr)
    assert 'if __name__ == "__main__":' in out.stdout
