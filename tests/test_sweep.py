"""``cbfverify sweep`` (cbfverify.sweep): the table, the figures, the measures, the checkpoint."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from cbfverify import sweep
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
    assert "--out=" in capsys.readouterr().err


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
