"""``cbfverify sweep`` (cbfverify.sweep): the table, the figures, the measures, the checkpoint."""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import os
import signal
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cbfverify import sweep
from cbfverify.chunks import Chunk
from cbfverify.cli import main
from cbfverify.errors import InvalidArgument
from cbfverify.feasibility import is_feasible
from cbfverify.params import FilterParams
from cbfverify.sampled_data import in_second_order_set

pq = pytest.importorskip("pyarrow.parquet", reason="the dask extra (pip install -e '.[dask]') is not installed")


def test_a_3x2_sweep_writes_its_table_and_figures_and_resumes_identically(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    argv = ["sweep", "--lam", "0.5", "1", "2", "--dt", "0.01", "0.02", "--trials", "20", "--states", "400",
            "--seed", "3", "--no-progress", "--checkpoint", str(tmp_path / "ck")]
    assert main([*argv, "--out", str(tmp_path / "a")]) == 0
    table = pq.read_table(tmp_path / "a" / "sweep.parquet").to_pylist()
    grid = {(a, b) for a in (0.5, 1, 2) for b in (0.01, 0.02)}
    assert len(table) == 6 and {(r["lam"], r["dt"]) for r in table} == grid
    with (tmp_path / "a" / "sweep.csv").open() as fh:
        assert len(list(csv.DictReader(fh))) == 6
    for m in sweep.MEASURES:
        assert (tmp_path / "a" / f"heatmap_{m}.png").stat().st_size > 1000
        assert (tmp_path / "a" / f"heatmap_{m}.svg").exists()
    maps = np.load(tmp_path / "a" / "heatmaps.npz")
    assert maps["filter_rate"].shape == (1, 2, 3) and list(maps["axis_lam"]) == [0.5, 1.0, 2.0]
    for r in table:
        assert r["trials"] == 20 and r["s2_states"] == 200 and r["dip_states"] == 400
        for row in ("filter", "sd"):
            assert r[f"{row}_ci95_low"] <= r[f"{row}_rate"] <= r[f"{row}_ci95_high"]
        assert 0 <= r["s2_infeasible_fraction"] <= 1 and 0 <= r["norm_exceedance_rate"] <= 1
        assert r["worst_dip_lo"] <= r["worst_dip_hi"]
        assert r["table_I"] == (r["lam"] == 1 and r["dt"] == 0.01)
    # the dip over one hold grows with the hold: worst certified min h is lower at dt = 0.02
    by = {(r["lam"], r["dt"]): r for r in table}
    assert all(by[(lam, 0.02)]["worst_dip_hi"] < by[(lam, 0.01)]["worst_dip_lo"] for lam in (0.5, 1, 2))
    assert f"checkpoint {tmp_path / 'ck'}: new, 12 chunks" in capsys.readouterr().err  # not "reused 0 of 12"
    # resumed from the checkpoint: nothing recomputed, the same table
    assert main([*argv, "--out", str(tmp_path / "b")]) == 0
    assert "reused 12 of 12 chunks" in capsys.readouterr().err
    a, b = (json.loads((tmp_path / d / "sweep.json").read_text()) for d in ("a", "b"))
    assert a == b
    # another grid in the same checkpoint directory is refused, not mixed in
    other = [("30" if a == "20" and argv[i - 1] == "--trials" else a) for i, a in enumerate(argv)]  # --trials 30
    assert main([*other, "--out", str(tmp_path / "c")]) == 2
    assert "were written for another run" in capsys.readouterr().err


def test_the_s2_measures_respond_to_the_parameters() -> None:
    res = sweep.run_sweep(sweep.Grid(u_max=(0.25, 2.0)), trials=10, states=600, seed=1, sampled_data=False)
    low, table_i = res.rows
    # less actuation, more of S2 where no bounded command meets the ECBF constraint (18)
    assert low["s2_infeasible_fraction"] > table_i["s2_infeasible_fraction"] >= 0
    assert table_i["table_I"] and "sd_rate" not in table_i


def test_s2_states_are_in_s2_and_the_fraction_is_is_feasibles() -> None:
    prm = FilterParams(u_max=0.5)
    p, v, u = sweep.s2_states(np.random.default_rng(0), 500, prm)
    assert p.shape == (500, 2) and in_second_order_set(p, v, prm, exact=True).all()
    assert np.abs(p).max() <= sweep.POSITION_HALF_WIDTH and np.abs(v).max() <= sweep.VELOCITY_HALF_WIDTH
    pg, vg, _ = sweep.s2_states(np.random.default_rng(0), 200, prm, grazing=True)
    h = np.einsum("ij,ij->i", pg, pg) - 1
    assert in_second_order_set(pg, vg, prm, exact=True).all() and (h < 0.011).all()
    assert 0 < np.count_nonzero(~is_feasible(p, v, prm)) < 500


def test_bad_grids_are_refused_with_the_argument_named() -> None:
    with pytest.raises(InvalidArgument, match="lam"):
        sweep.Grid(lam=(1.0, -1.0))
    with pytest.raises(InvalidArgument, match="twice"):
        sweep.Grid(dt=(0.01, 0.01))
    with pytest.raises(InvalidArgument, match="horizon/dt"):
        sweep.Grid(dt=(0.03,))
    with pytest.raises(InvalidArgument, match="trials"):
        sweep.run_sweep(sweep.Grid(), trials=1)


def test_a_lam_beyond_the_attributions_budget_is_refused_with_the_grid(tmp_path, capsys, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    # montecarlo's rule (limits.check_protocol with the attribution) at every grid point: at lam = 1e20
    # the attribution's solve_ivp failed mid-run ("Required step size is less than spacing"), exit 3.
    with pytest.raises(InvalidArgument, match=r"lam=1e\+20 with horizon=2 s: .* \(lam <= 1.67e\+05 at this "
                       r"horizon\); cbfverify sweep attributes .* \(--lam\) or a shorter horizon \(--horizon\)"):
        sweep.Grid(lam=(1.0, 1e20), horizon=2.0)
    sweep.Grid(lam=(1e5,), horizon=2.0)  # inside the budget: accepted
    monkeypatch.setattr(sweep, "run_sweep", _no_run)
    rc = main(["sweep", "--no-progress", "--trials", "50", "--states", "100", "--horizon", "2", "--lam", "1e20",
               "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and "lam=1e+20" in err and "--lam" in err and not (tmp_path / "o").exists()


def test_a_row_whose_loop_leaves_float64_is_refused_not_reported(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    # At u_max = 1e300 the sampled-data filter's commands reach ~1e300 (its margin scales with
    # u_max): every trial's loop leaves float64. montecarlo refused that row; the sweep wrote
    # sd_rate 0 (a rate of trials whose states had overflowed) after two numpy overflow warnings.
    import warnings

    base = ["sweep", "--no-progress", "--trials", "20", "--states", "20", "--horizon", "2", "--u-max", "1e300"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the overflow is named by the refusal, not by numpy
        rc = main([*base, "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and not (tmp_path / "o").exists()
    assert "'sampled-data'" in err and "20 of 20 trials" in err and "u_max = 1e+300 admits commands" in err
    assert "a u_max of at most 4.52e+74" in err and "--no-sampled-data" in err and "smaller lam" not in err
    # Without that row the paper's filter (saturated at 1e300: ordinary commands) is reported.
    assert main([*base, "--no-sampled-data", "--out", str(tmp_path / "p")]) == 0
    capsys.readouterr()


def test_an_unusable_out_directory_is_refused_before_the_work(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    (tmp_path / "f").write_text("")
    assert main(["sweep", "--out", str(tmp_path / "f" / "x"), "--trials", "2", "--no-progress"]) == 2
    assert "--out '" in capsys.readouterr().err


def test_the_horizon_is_the_grids_and_every_dt_must_divide_it() -> None:
    grid = sweep.Grid(dt=(0.02, 0.05), horizon=2.0)
    assert [grid.protocol(pt).n_steps for pt in grid.points()] == [100, 40]
    assert grid.to_dict()["horizon"] == 2.0
    assert sweep.Grid().protocol(sweep.Grid().points()[0]).horizon == sweep.HORIZON
    with pytest.raises(InvalidArgument, match="horizon 2.0 s"):
        sweep.Grid(dt=(0.03,), horizon=2.0)
    for bad in (-1.0, 0.0, float("inf"), (2.0, 4.0), True):
        with pytest.raises(InvalidArgument, match="horizon="):
            sweep.Grid(horizon=bad)  # type: ignore[arg-type]


@contextlib.contextmanager
def _deadline(seconds: float) -> Iterator[None]:
    """Turn a hang into a failure: ``TimeoutError`` after ``seconds`` (main thread, POSIX)."""
    def expire(signum, frame):  # type: ignore[no-untyped-def]
        raise TimeoutError(f"still running after {seconds} s")

    old = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def _no_run(*args, **kwargs):  # type: ignore[no-untyped-def]
    raise AssertionError("run_sweep was called: the refusal came after the work started")


def test_an_obstacle_covering_the_position_box_is_refused_and_s2_sampling_is_bounded(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    # The bound is the box's half-width; with it at least 1 - pi/4 of the box is outside the obstacle.
    assert sweep.MAX_OBSTACLE_RADIUS == sweep.POSITION_HALF_WIDTH
    for bad in (11.5, 8.5, sweep.MAX_OBSTACLE_RADIUS * (1 + 2**-52)):
        with pytest.raises(InvalidArgument, match=r"obstacle_radius=.* must be at most 8 m, the half-width"):
            sweep.Grid(obstacle_radius=(1.0, bad))
    with _deadline(120):
        rc = main(["sweep", "--obstacle-radius", "11.5", "--trials", "2", "--states", "2", "--no-progress",
                   "--out", str(tmp_path / "o")])
    assert rc == 2 and "obstacle_radius=11.5" in capsys.readouterr().err and not (tmp_path / "o").exists()
    # at the bound both halves sample quickly (>= ~10 % of the uniform draws are in S2)
    edge = FilterParams(obstacle_radius=sweep.MAX_OBSTACLE_RADIUS)
    sweep.Grid(obstacle_radius=(sweep.MAX_OBSTACLE_RADIUS,))
    with _deadline(60):
        for grazing in (False, True):
            p, v, _ = sweep.s2_states(np.random.default_rng(1), 2000, edge, grazing=grazing)
            assert len(p) == 2000 and in_second_order_set(p, v, edge, exact=True).all()
    # s2_states itself never hangs: S2 misses the box entirely here, and the draws are bounded
    covered = FilterParams(obstacle_radius=11.5)
    with _deadline(60):
        for n in (1, 2, 1000):
            with pytest.raises(InvalidArgument, match=r"only 0 of n=\d+ states of S2 in \d+ uniform draws "
                               r"\(obstacle_radius=11.5, lam=1.0"):
                sweep.s2_states(np.random.default_rng(0), n, covered)
    for bad_n in (-1, 2.0, True):
        with pytest.raises(InvalidArgument, match="n="):
            sweep.s2_states(np.random.default_rng(0), bad_n, edge)  # type: ignore[arg-type]


def test_an_obstacle_radius_whose_square_underflows_is_refused_with_the_grid(tmp_path, capsys, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    # At 1e-300 r * r = 0: the grazing draws divided 0 by 0 (a RuntimeWarning), and the run stopped
    # mid-way with "v contains NaN or infinite values"; now refused with the grid, naming the option.
    for bad in (1e-300, 1e-160, 1e-145 * (1 - 2**-52)):
        with pytest.raises(InvalidArgument, match=r"obstacle_radius=.* \(--obstacle-radius\) must be at least "
                           r"1e-145 m"):
            sweep.Grid(obstacle_radius=(1.0, bad))
    # at the bound, the grazing draws are finite states of S2 with h > 0
    edge = FilterParams(obstacle_radius=sweep.MIN_OBSTACLE_RADIUS)
    sweep.Grid(obstacle_radius=(sweep.MIN_OBSTACLE_RADIUS,))
    with __import__("warnings").catch_warnings():
        __import__("warnings").simplefilter("error", RuntimeWarning)
        p, v, _ = sweep.s2_states(np.random.default_rng(1), 500, edge, grazing=True)
    d = p - np.asarray(edge.obstacle_center)
    assert np.isfinite(v).all() and (np.einsum("ij,ij->i", d, d) > 0).all()
    monkeypatch.setattr(sweep, "run_sweep", _no_run)
    rc = main(["sweep", "--no-progress", "--trials", "50", "--states", "100", "--horizon", "2", "--obstacle-radius",
               "1e-300", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and "obstacle_radius=1e-300 (--obstacle-radius)" in err and not (tmp_path / "o").exists()


def test_a_state_block_of_one_state_has_an_empty_uniform_half() -> None:
    # states = 20,001: the second block holds one state, all of it the grazing half
    p, v, u = sweep.s2_states(np.random.default_rng(0), 0, FilterParams())
    assert p.shape == v.shape == u.shape == (0, 2)
    prot = sweep.Grid().protocol(sweep.Grid().points()[0])
    out = sweep._states_chunk(Chunk("sweep-states", 1, sweep.STATE_CHUNK, 1, 0, "0"), protocols=(prot,), seed=0)
    assert out["s2_states"] == 0 and out["dip_states"] == 1 and out["s2_infeasible"] == 0


def test_more_control_steps_than_the_cap_are_refused_before_the_work(tmp_path, capsys, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from cbfverify.montecarlo.protocol import MAX_STEPS

    for kw in ({"dt": (1e-300,)}, {"horizon": 1e300}, {"dt": (0.01, 1e-300), "horizon": 1e300}):
        with pytest.raises(InvalidArgument, match=r"control steps per trial, more than MAX_STEPS"):
            sweep.Grid(**kw)  # type: ignore[arg-type]
    # At dt = 1e-4 (horizon 1000 s): 1e5 s at dt = 0.01 is now refused by montecarlo's attribution budget
    # (12 (T / max_step + lam T / 4) evaluations per collision), which the sweep checks at every point.
    pt = {**sweep.TABLE_I, "dt": 1e-4}
    assert sweep.Grid(dt=(1e-4,), horizon=MAX_STEPS * 1e-4).protocol(pt).n_steps == MAX_STEPS
    monkeypatch.setattr(sweep, "run_sweep", _no_run)
    for flags in (["--dt", "1e-300"], ["--horizon", "1e300"]):
        with _deadline(60):
            rc = main(["sweep", *flags, "--trials", "2", "--states", "2", "--no-progress",
                       "--out", str(tmp_path / "o")])
        assert rc == 2 and "more than MAX_STEPS = 10,000,000" in capsys.readouterr().err
        assert not (tmp_path / "o").exists()


def test_out_is_checked_and_usage_errors_leave_no_directory(tmp_path, capsys, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sweep, "run_sweep", _no_run)
    base = ["sweep", "--trials", "2", "--states", "2", "--no-progress"]
    for out, why in (("-", "a directory is needed"), ("", "empty path")):
        assert main([*base, "--out", out]) == 2
        assert f"--out {out!r}: {why}" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []  # no directory named '-', nothing written into the current one
    if Path("/sys/kernel").is_dir():  # a folder not even root may write into
        for out in ("/sys/kernel", "/sys/kernel/cbfverify-sweep"):
            assert main([*base, "--out", out]) == 2
            assert f"--out {out!r}" in capsys.readouterr().err
    if os.geteuid() != 0:  # root writes into a mode-555 folder
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o555)
        try:
            assert main([*base, "--out", str(ro)]) == 2 and "not writable" in capsys.readouterr().err
        finally:
            ro.chmod(0o755)
            ro.rmdir()
    # a usage error, refused by the grid or by argparse, leaves no empty --out behind
    for flags in (["--lam", "-1"], ["--dt", "0.03"], ["--obstacle-radius", "9"]):
        assert main([*base, *flags, "--out", "fresh"]) == 2
        capsys.readouterr()
    for flags in (["--trials", "1"], ["--states", "1"], ["--trials", "1e400"], ["--seed", "-1"]):
        with pytest.raises(SystemExit) as exc:
            main([*base, *flags, "--out", "fresh"])
        assert exc.value.code == 2
    assert not Path("fresh").exists()
    for name in ("trials", "states"):
        with pytest.raises(InvalidArgument, match=f"{name}=1 must be an integer >= 2"):
            sweep.check_settings(**{"trials": 2, "states": 2, "seed": 0, name: 1})


def test_trials_and_states_below_two_are_argparse_errors_and_the_help_says_what_is_used(capsys) -> None:  # type: ignore[no-untyped-def]
    for flag in ("--trials", "--states"):
        for value in ("1", "0"):  # one message below the bound (0 said ">= 1")
            with pytest.raises(SystemExit) as exc:
                main(["sweep", flag, value, "--out", "never"])
            assert exc.value.code == 2
            assert f"argument {flag}: '{value}' must be a whole number >= 2" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["sweep", "--trials", "1e400", "--out", "never"])
    assert exc.value.code == 2 and "'1e400' must be a whole number" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["sweep", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "3 on an internal error, 130 when interrupted" in text
    assert "half (rounded down) uniform on S2, which give the fraction where (18) fails" in text
    assert "at most 8 m" in text and "at most 10,000,000 steps" in text
    assert not Path("never").exists()


# ---- review 13 ----------------------------------------------------------------------------------

#: A tiny grid that runs in well under a second: 10 steps of 0.01 s, two trials and two states a point.
_TINY = {"trials": 2, "states": 2, "seed": 1}


def _tiny(sampled_data: bool = True, **grid: Any) -> sweep.SweepResult:
    return sweep.run_sweep(sweep.Grid(horizon=0.1, **grid), sampled_data=sampled_data, **_TINY)  # type: ignore[arg-type]


def _snapshot(d: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(d.iterdir())}


def test_an_interrupt_while_the_sweep_writes_leaves_the_previous_outputs(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    res = _tiny(lam=(0.5, 1.0))
    res.write(tmp_path)
    before = _snapshot(tmp_path)
    calls = []
    real = sweep.save_figure

    def interrupted(fig, path, **kw):  # type: ignore[no-untyped-def]
        calls.append(path)
        if len(calls) == 3:  # Ctrl-C while the heat maps are drawn, after the table is written
            raise KeyboardInterrupt
        return real(fig, path, **kw)

    monkeypatch.setattr(sweep, "save_figure", interrupted)
    with pytest.raises(KeyboardInterrupt):
        dataclasses.replace(res, seed=9).write(tmp_path)  # another run's table (its seed in the JSON)
    assert _snapshot(tmp_path) == before  # nothing of the new run, no staging directory left


#: The interrupt-step test's body, run in a fresh interpreter (argv[1]: the output directory).
_STEP_SCRIPT = """
import json, os, signal, sys
from pathlib import Path
from cbfverify.interrupts import deferred_interrupts
from cbfverify.output import staged_dir
out, d = {}, Path(sys.argv[1])
# Ctrl-C's handler, as at a terminal: a process started in the background by a shell without job
# control (a CI script's `cmd &`) inherits SIGINT ignored, and Python then installs no handler.
signal.signal(signal.SIGINT, signal.default_int_handler)
done = False
try:
    with deferred_interrupts():
        os.kill(os.getpid(), signal.SIGINT)
        done = True  # reached: the signal waits for the end of the block
except KeyboardInterrupt:
    out["first"] = "raised"
out["done"] = done
out["restored"] = signal.getsignal(signal.SIGINT) is signal.default_int_handler
try:
    with staged_dir(d, ("a.txt", "b.txt")) as stage:
        (stage / "a.txt").write_text("new")
        (stage / "b.txt").write_text("new")
        os.kill(os.getpid(), signal.SIGINT)  # arrives before the step: nothing is put in place
except KeyboardInterrupt:
    out["second"] = "raised"
print(json.dumps(out))
"""


def test_the_sweep_puts_its_outputs_in_place_in_a_step_an_interrupt_cannot_split(tmp_path) -> None:  # type: ignore[no-untyped-def]
    # In a fresh interpreter, with Ctrl-C's handler installed first (the script): this test had
    # assumed the test process's SIGINT handler was Python's, and failed ("DID NOT RAISE") in a
    # pytest started in the background by a shell, where SIGINT is inherited ignored (an ignored
    # SIGINT held by deferred_interrupts is, correctly, still ignored when delivered).
    import subprocess
    import sys

    (tmp_path / "a.txt").write_text("old")
    (tmp_path / "mine.txt").write_text("the user's")
    run = subprocess.run([sys.executable, "-c", _STEP_SCRIPT, str(tmp_path)], capture_output=True, text=True,
                         timeout=120, check=False)
    assert run.returncode == 0, run.stderr
    assert json.loads(run.stdout) == {"first": "raised", "done": True, "restored": True, "second": "raised"}
    assert _snapshot(tmp_path) == {"a.txt": b"old", "mine.txt": b"the user's"}


def test_a_rerun_leaves_exactly_its_own_outputs_and_the_users_files(tmp_path) -> None:  # type: ignore[no-untyped-def]
    _tiny(lam=(0.5, 1.0)).write(tmp_path)
    assert (tmp_path / "heatmap_sd_rate.png").exists()
    (tmp_path / "notes.txt").write_text("keep me")
    written = _tiny(sampled_data=False, lam=(0.5, 1.0)).write(tmp_path)
    names = {p.name for p in tmp_path.iterdir()}
    assert names == {p.name for p in written} | {"notes.txt"}
    assert not {"heatmap_sd_rate.png", "heatmap_sd_rate.svg"} & names
    assert names - {"notes.txt"} <= set(sweep.OUTPUT_NAMES)
    assert "sd_rate" not in pq.read_table(tmp_path / "sweep.parquet").column_names
    assert (tmp_path / "notes.txt").read_text() == "keep me"


def test_trial_blocks_are_drawn_from_their_whole_seed_sequence() -> None:
    # Seeded with one 32-bit word of their sequences, these two blocks of seed 0 drew the same trials.
    prot = sweep.Grid().protocol(sweep.TABLE_I)
    a, b = (sweep._block_trials(0, k, 250, prot) for k in (115804, 118488))
    assert not np.array_equal(a.p0, b.p0) and not np.array_equal(a.goal, b.goal)
    from cbfverify.chunks import chunk_seed
    from cbfverify.montecarlo import draw_trials

    # the documented stream: the starts come from child 0 of the block's SeedSequence (docs/distributed.md)
    seq = chunk_seed(0, "sweep/trials", 7)
    first = draw_trials(5, seq, prot)
    (xlo, xhi), _ = prot.start_box
    assert np.array_equal(first.p0[:, 0], np.random.default_rng(seq.spawn(3)[0]).uniform(xlo, xhi, 5))
    assert np.array_equal(sweep._block_trials(0, 7, 5, prot).p0, first.p0)


def _figures(monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    seen: list[Any] = []

    def keep(fig, path, **kw):  # type: ignore[no-untyped-def]
        if str(path).endswith(".png"):
            fig.canvas.draw()
            seen.append((fig, [(ax, [ln for ln in ax.get_lines() if ln.get_marker() == "*"]) for ax in fig.axes]))
        return Path(path)

    monkeypatch.setattr(sweep, "save_figure", keep)
    monkeypatch.setattr(sweep, "save_npz", lambda path, arrays, **kw: Path(path))
    return seen


def test_the_table_i_star_is_only_on_the_cell_whose_every_parameter_is_table_is(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    seen = _figures(monkeypatch)
    # u_max fixed at 3: no point of the grid is Table I's, so no star (it was drawn at lam = 1)
    res = _tiny(lam=(0.5, 1.0, 2.0), u_max=(3.0,))
    assert not any(r["table_I"] for r in res.rows)
    sweep.plot_heatmaps(res, tmp_path)
    assert seen and all(not stars for _, axes in seen for _, stars in axes)
    for fig, _ in seen:  # the title, wrapped, fits the figure
        box = fig._suptitle.get_window_extent()
        assert 0 <= box.x0 and box.x1 <= fig.bbox.width
    # Table I's lam between two grid values: not a cell of the grid, no star (it was interpolated)
    seen.clear()
    sweep.plot_heatmaps(_tiny(lam=(0.5, 2.0)), tmp_path)
    assert all(not stars for _, axes in seen for _, stars in axes)
    # the Table I cell itself: one star per figure, at lam = 1 (x index 1), over Table I's horizon
    seen.clear()
    res = _over_table_i_horizon(_tiny(lam=(0.5, 1.0, 2.0)))
    sweep.plot_heatmaps(res, tmp_path)
    stars = [ln for _, axes in seen for _, lines in axes for ln in lines]
    assert len(stars) == len(seen) == len(sweep.MEASURES)
    assert all(list(ln.get_xdata()) == [1] and list(ln.get_ydata()) == [0] for ln in stars)


def _over_table_i_horizon(res: sweep.SweepResult) -> sweep.SweepResult:
    """``res`` as if run over Table I's horizon (20 s): the heat maps read the grid and the rows only."""
    return dataclasses.replace(res, grid=dataclasses.replace(res.grid, horizon=sweep.HORIZON))


def test_the_table_i_star_and_column_require_table_is_horizon(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    # Every parameter was checked, not the horizon: a 0.1 s run had its lam = 1 cell starred as Table I's.
    seen = _figures(monkeypatch)
    res = _tiny(lam=(0.5, 1.0, 2.0))  # horizon 0.1 s
    assert not any(r["table_I"] for r in res.rows)
    sweep.plot_heatmaps(res, tmp_path)
    assert seen and all(not stars for _, axes in seen for _, stars in axes)
    seen.clear()
    sweep.plot_heatmaps(_over_table_i_horizon(res), tmp_path)  # the same grid over 20 s: starred
    assert sum(len(stars) for _, axes in seen for _, stars in axes) == len(sweep.MEASURES)


def test_heatmaps_npz_names_every_swept_parameter(tmp_path) -> None:  # type: ignore[no-untyped-def]
    res = _tiny(sampled_data=False, lam=(0.5, 1.0), dt=(0.01, 0.02), u_max=(1.0, 2.0, 3.0))
    sweep.plot_heatmaps(res, tmp_path)
    z = np.load(tmp_path / "heatmaps.npz")
    assert z["filter_rate"].shape == (2, 3, 2)  # panels (dt), y (u_max), x (lam)
    assert list(z["axis_lam"]) == [0.5, 1.0] and list(z["axis_u_max"]) == [1.0, 2.0, 3.0]
    assert list(z["axis_dt"]) == [0.01, 0.02] and list(z["panel_dt"]) == [0.01, 0.02]
    by = {(r["dt"], r["u_max"], r["lam"]): r["filter_rate"] for r in res.rows}
    for (p, yi, xi), val in np.ndenumerate(z["filter_rate"]):
        assert val == by[(z["panel_dt"][p], z["axis_u_max"][yi], z["axis_lam"][xi])]


def test_the_bounds_on_trials_and_states_are_stated_and_values_printed_exactly(tmp_path, capsys, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(InvalidArgument, match=r"states=10,000,000,001 is above 10,000,000,000 per grid point"):
        sweep.check_settings(trials=2, states=10_000_000_001, seed=0)
    with pytest.raises(InvalidArgument, match=r"trials=1,000,000,001 is above 1,000,000,000 per grid point"):
        sweep.check_settings(trials=1_000_000_001, states=2, seed=0)
    with pytest.raises(SystemExit):
        main(["sweep", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "2 to 1,000,000,000" in text and "2 to 10,000,000,000" in text
    assert f"at most {sweep.MAX_RUN_CHUNKS:,} chunks" in text
    # The attribution's limits are computed (montecarlo.limits), not written into the help.
    from cbfverify.montecarlo import limits

    assert f"at most {limits.attribution_lam_limit(sweep.HORIZON):,.0f} at the default horizon" in text
    assert f"at lam 1, at most {limits.attribution_horizon_limit(1.0):,.0f} s" in text
    # the whole run is capped: four points of 10^9 trials are 16 million chunks, refused before the work
    monkeypatch.setattr(sweep, "run_sweep", _no_run)
    with _deadline(60):
        rc = main(["sweep", "--lam", "1", "2", "3", "4", "--trials", "1e9", "--states", "2", "--no-sampled-data",
                   "--no-progress", "--out", str(tmp_path / "u3")])
    err = capsys.readouterr().err
    assert rc == 2 and "the run would take 16,000,004 chunks (4 grid points x (1,000,000,000 trials" in err
    assert f"MAX_RUN_CHUNKS = {sweep.MAX_RUN_CHUNKS:,}" in err and not (tmp_path / "u3").exists()
    sweep.check_settings(trials=250 * sweep.MAX_RUN_CHUNKS // 2 - 250, states=2, seed=0,
                         grid=sweep.Grid(lam=(1.0, 2.0)))  # just below the cap: accepted
