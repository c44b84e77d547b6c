"""Signal-to-exit latency of Ctrl-C / SIGTERM (issue 15, item 2: "the run stops within a second").

For ``cbfverify verify --quick`` and ``cbfverify montecarlo`` (with and without the
10,000-line ``--csv``): start the command with its
stderr on a pseudo-terminal (so that it draws progress bars, as in a terminal), wait until
a bar shows work, send SIGINT or SIGTERM, and time the interval from the signal to the
process's exit, which includes writing the partial JSON report and the interpreter's own
shutdown. The goal is < 1 s.

Run::

    .venv/bin/python benchmarks/bench_interrupt.py [--repeat 3] [--json out.json]

The machine is shared, so besides the wall times the script reports each latency as a
ratio to a baseline measured in the same run: a Python process that imports the same
modules (numba, the kernels) and is interrupted while idle, i.e. the interpreter's
shutdown alone. An interrupted command skips the module teardown (``cbfverify.cli._exit_interrupted``),
so its ratio is below 1 unless seeing the signal or writing the partial report is slow.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import pty
import re
import select
import signal
import statistics
import struct
import subprocess
import sys
import tempfile
import termios
import time

# tqdm's bar with its count: "  12%|#2   | 1.20M/10.0M [...".
_BAR = re.compile(r"\|\s*([0-9.]+)([kMG]?)/[0-9.]+[kMG]?\s*\[")

COMMANDS: dict[str, tuple[list[str], str]] = {
    # (arguments, the bar whose work triggers the signal)
    "verify": (["-m", "cbfverify", "verify", "--quick", "--json", "r.json"], "checks"),
    "montecarlo": (["-m", "cbfverify", "montecarlo", "--trials", "10000", "--horizon", "60", "--readings", "none",
                    "--no-attribution", "--json", "r.json", "--csv", "r.csv"], "filter ("),
    # The same without the per-trial CSV (10,000 lines to write): the stop itself.
    "montecarlo-json": (["-m", "cbfverify", "montecarlo", "--trials", "10000", "--horizon", "60", "--readings", "none",
                         "--no-attribution", "--json", "r.json"], "filter ("),
    # The interpreter's shutdown with the same imports, interrupted while idle.
    # SIGTERM raises KeyboardInterrupt there too, as in cbfverify.cli.
    "baseline": (["-c", "import signal, sys, time, numba, cbfverify.cli, cbfverify.montecarlo, cbfverify.verify\n"
                  "def stop(*a):\n    raise KeyboardInterrupt\n"
                  "signal.signal(signal.SIGTERM, stop)\n"
                  "try:\n    print('idle |  1/1 [', file=sys.stderr, flush=True)\n    time.sleep(600)\n"
                  "except KeyboardInterrupt:\n    sys.exit(130)"], "idle"),
}


def _ready(text: str, label: str) -> bool:
    for seg in reversed(re.split(r"[\r\n]", text)):
        if label in seg:
            m = _BAR.search(seg)
            if m and float(m.group(1)) > 0:
                return True
    return False


def latency(name: str, sig: int, timeout: float = 300.0) -> tuple[float, int]:
    """Seconds from ``sig`` to the exit of command ``name`` (sent once its bar shows work), and its status."""
    args, label = COMMANDS[name]
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 160, 0, 0))
    with tempfile.TemporaryDirectory() as cwd:
        # SIG_DFL for SIGINT: a background job inherits it ignored, and Python would keep it so.
        proc = subprocess.Popen([sys.executable, *args], cwd=cwd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                stderr=slave, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        os.close(slave)
        seen = b""
        deadline = time.monotonic() + timeout
        try:
            while not _ready(seen.decode(errors="replace"), label):
                if time.monotonic() > deadline or proc.poll() is not None:
                    raise RuntimeError(f"{name}: no progress on {label!r}: {seen[-300:]!r}")
                if select.select([master], [], [], 0.02)[0]:
                    try:
                        seen += os.read(master, 65536)
                    except OSError:
                        break
            t0 = time.perf_counter()
            proc.send_signal(sig)
            while proc.poll() is None:  # keep draining the terminal so that the child never blocks on it
                if select.select([master], [], [], 0.002)[0]:
                    try:
                        os.read(master, 65536)
                    except OSError:
                        pass
            dt = time.perf_counter() - t0
        finally:
            os.close(master)
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    return dt, proc.returncode


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="runs per command and signal (default 3)")
    ap.add_argument("--json", metavar="PATH", help="also write the results as JSON")
    args = ap.parse_args()
    results: dict[str, dict[str, float]] = {}
    base: dict[str, float] = {}
    for name in ("baseline", "montecarlo", "montecarlo-json", "verify"):
        for sig in (signal.SIGINT, signal.SIGTERM):
            runs = [latency(name, sig) for _ in range(args.repeat)]
            times = [t for t, _ in runs]
            key = f"{name} {signal.Signals(sig).name}"
            med = statistics.median(times)
            if name == "baseline":
                base[signal.Signals(sig).name] = med
            row = {"median_s": med, "max_s": max(times), "statuses": sorted({rc for _, rc in runs})}
            if name != "baseline":
                row["ratio_to_baseline"] = med / base[signal.Signals(sig).name]
            results[key] = row
            print(f"{key:22s} median {med:6.3f} s  max {max(times):6.3f} s  exit {row['statuses']}"
                  + (f"  x{row['ratio_to_baseline']:.2f} of the idle interpreter's shutdown"
                     if "ratio_to_baseline" in row else ""), flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=2)


if __name__ == "__main__":
    main()
