"""``cbfverify sweep`` (cbfverify.sweep): the table, the figures, the measures, the checkpoint."""

from __future__ import annotations

import contextlib
import csv
import json
import os
import signal
from collections.abc import Iterator
from pathlib import Path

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
    capsys.readouterr()
    # resumed from the checkpoint: nothing recomputed, the same table
    assert main([*argv, "--out", str(tmp_path / "b")]) == 0
    assert "reused 12 of 12 chunks" in capsys.readouterr().err
    a, b = (json.loads((tmp_path / d / "sweep.json").read_text()) for d in ("a", "b"))
    assert a == b
    # another grid in the same checkpoint directory is refused, not mixed in
    assert main([*argv[:-2], "--checkpoint", str(tmp_path / "ck"), "--trials", "30", "--out", str(tmp_path / "c")]) == 2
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
    assert sweep.Grid(dt=(0.01,), horizon=MAX_STEPS * 0.01).protocol(sweep.TABLE_I).n_steps == MAX_STEPS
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
