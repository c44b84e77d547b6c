"""The single-obstacle Monte Carlo study in chunks: trials drawn per chunk from (root seed, check id, chunk index).

Issue 19, item 1: each chunk of trials draws its own trials from
``chunk_seed(seed, TRIALS_CHECK_ID, chunk index)``, the chunk size never depends on who runs it, a
chunk sends back a summary (counts, moments, the filter's collisions), and the client never holds
every trial. The comparisons across schedulers are in ``tests/test_dask.py``.
"""

from __future__ import annotations

import functools
import json
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from cbfverify import chunks
from cbfverify import montecarlo as mc
from cbfverify.errors import CheckpointError, InvalidArgument
from cbfverify.interrupts import Interrupted
from cbfverify.montecarlo import simulate

SHORT = mc.Protocol(horizon=3.0)


def _strip(d):  # type: ignore[no-untyped-def]
    if isinstance(d, dict):
        return {k: _strip(v) for k, v in d.items() if k != "seconds"}
    if isinstance(d, list):
        return [_strip(x) for x in d]
    return d


# ---- the draw -----------------------------------------------------------------------------------

def test_a_chunk_draws_from_its_own_seed_one_stream_per_quantity() -> None:
    plan = mc.TrialPlan(1200, 7, 500)
    b = plan.block(1, SHORT)
    sp, sv, sg = chunks.chunk_seed(7, mc.TRIALS_CHECK_ID, 1).spawn(3)
    u = np.random.default_rng(sp).random((500, 2))
    assert np.array_equal(b.p0, np.array([-6.0, -2.0]) + np.array([5.0, 4.0]) * u)
    assert np.array_equal(b.v0, -0.5 + np.random.default_rng(sv).random((500, 2)))
    goal = np.array([3.0, -2.0]) + np.array([4.0, 4.0]) * np.random.default_rng(sg).random((500, 2))
    assert np.array_equal(b.goal, goal)
    assert plan.bounds(2) == (1000, 200) and len(plan.block(2, SHORT)) == 200 and plan.n_chunks == 3
    with pytest.raises(InvalidArgument):
        plan.bounds(3)


def test_trials_do_not_depend_on_how_many_are_run_and_readings_share_starts() -> None:
    big, small = mc.TrialPlan(12_000, 3), mc.TrialPlan(700, 3)
    a, b = big.draw(SHORT), small.draw(SHORT)
    # trial j is trial j whatever the plan's length (a short last chunk is a prefix of the full one)
    assert np.array_equal(a.p0[:700], b.p0) and np.array_equal(a.goal[:700], b.goal)
    # the other goal readings: the same starts and velocities, other goals (common random numbers)
    c = big.draw(SHORT.replace(goal="gx-box-gy-zero"))
    assert np.array_equal(a.p0, c.p0) and np.array_equal(a.v0, c.v0) and not np.array_equal(a.goal, c.goal)
    assert (c.goal[:, 1] == 0.0).all()
    # the chunks are distinct streams, and another root seed is another draw
    assert not np.array_equal(a.p0[:5000], a.p0[5000:10_000])
    assert not np.array_equal(mc.TrialPlan(700, 4).draw(SHORT).p0, b.p0)
    # take() redraws any trial from its chunk's seed
    ix = [11_999, 3, 5001, 3]
    t = big.take(ix, SHORT)
    assert np.array_equal(t.p0, a.p0[ix]) and np.array_equal(t.goal, a.goal[ix])
    for bad in ({"n": 0}, {"n": 5, "seed": -1}, {"n": 5, "chunk": 0}):
        with pytest.raises(InvalidArgument):
            mc.TrialPlan(**bad)  # type: ignore[arg-type]


# ---- the summary a chunk sends back ---------------------------------------------------------------

def test_chunked_summary_equals_the_statistics_of_every_trial_at_once() -> None:
    prot = mc.Protocol(horizon=6.0)
    plan = mc.TrialPlan(700, 3, 150)  # 5 chunks, the last one short
    got = mc.run_plan_rows(plan, prot, per_trial=True)
    trials = plan.draw(prot)
    whole = mc.run_rows(trials, prot)
    z0 = mc.second_order_margin(trials.p0, trials.v0, prot.params)
    for name, r in whole.items():
        s = got[name]
        assert mc.rate(s) == mc.rate(r) and s.collisions > 0
        assert np.array_equal(s.collided, r.collided) and np.array_equal(s.min_h_trials, r.min_h)
        assert s.min_h == r.min_h.min() and s.max_norm == r.max_norm.max()
        assert s.starts_outside_s2 == int((z0 < 0).sum())
        assert s.collisions_outside_s2 == int((r.collided & (z0 < 0)).sum())
        for ref, steps in mc.INTERVENTION_READINGS:
            a = mc.mean_intervention(s, ref, steps, prot.n_steps)
            b = mc.mean_intervention(r, ref, steps, prot.n_steps)
            assert (a.trials, a.steps) == (b.trials, b.steps)
            if np.isfinite(b.mean):
                # merged moments against one pass: the same figures up to a few ulps of rounding
                assert a.mean == pytest.approx(b.mean, rel=1e-12) and a.sd == pytest.approx(b.sd, rel=1e-9)
        # the centred two-pass reference: a wrong merge (e.g. dropping Chan's correction term) fails here
        ok = ~r.collided
        assert s.successes == int(ok.sum())
        assert s.comoment[0, 0] == pytest.approx(((r.int_nominal[ok] - r.int_nominal[ok].mean()) ** 2).sum(), rel=1e-9)
    fil = got["filter"]
    wf = whole["filter"]
    assert fil.first_steps() == {int(i): int(wf.first_step[i]) for i in np.flatnonzero(wf.collided)}
    assert got["nominal"].collided_trials is None  # only the attributed row keeps its collisions
    with pytest.raises(InvalidArgument):
        got["nominal"].first_steps()


def test_a_broken_merge_is_caught() -> None:
    # the merge without the between-chunk term underestimates the spread: the reference check above must see it
    parts = [simulate._moments(np.array([[0.0], [1.0]])), simulate._moments(np.array([[10.0], [11.0]]))]
    good = simulate._merge(*parts)
    assert good[2][0, 0] == pytest.approx(((np.array([0, 1, 10, 11]) - 5.5) ** 2).sum())
    assert parts[0][2][0, 0] + parts[1][2][0, 0] != pytest.approx(good[2][0, 0])


# ---- memory --------------------------------------------------------------------------------------

def test_peak_client_memory_is_bounded_by_the_chunk_not_the_trials() -> None:
    """10^6 trials (2 steps each, so that the test is quick) in chunks of 10^4: peak memory O(chunk).

    The bound, 8 MB, is one float64 per trial: holding every trial's start alone (16 MB), or one
    per-trial array of any row, exceeds it; a chunk's working set is ~10^4 x 20 doubles = 1.6 MB.
    """
    prot = mc.Protocol(horizon=0.02)
    n = 1_000_000
    plan = mc.TrialPlan(n, 0, 10_000)
    mc.run_plan_rows(mc.TrialPlan(10, 0), prot)  # numba compilation / cache load outside the measurement
    tracemalloc.start()
    try:
        exp = mc.run_experiment(plan, prot, attribution=False)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert exp.rate("nominal").trials == n
    assert peak < 8 * n, f"peak {peak / 1e6:.1f} MB for {n:,} trials"
    # the same run holding the per-trial outcomes (what --csv asks for) is above the bound: the test can fail
    tracemalloc.start()
    try:
        mc.run_plan_rows(plan, prot, per_trial=True)
        _, peak_all = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak_all > 8 * n


# ---- checkpoints: resume, and old checkpoints refused -----------------------------------------------

def _stop_at_call(k: int, monkeypatch: pytest.MonkeyPatch) -> None:
    real = simulate._run_row
    calls = [0]

    def run_row(trials, protocol, row, bar=None):  # type: ignore[no-untyped-def]
        calls[0] += 1
        if calls[0] == k:
            raise KeyboardInterrupt
        return real(trials, protocol, row, bar)

    monkeypatch.setattr(simulate, "_run_row", run_row)


def test_interrupted_checkpointed_study_resumes_to_the_identical_report(tmp_path: Path,
                                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    prot = mc.Protocol(horizon=6.0)
    kw = {"readings": "none", "chunk": 150}
    ref = mc.experiment_json(*mc.run_study(600, 5, prot, **kw))
    ck = chunks.Checkpoint(tmp_path / "ck")
    _stop_at_call(6, monkeypatch)  # nominal: 4 chunks; filter: the 2nd chunk is interrupted
    with pytest.raises(Interrupted):
        mc.run_study(600, 5, prot, executor=chunks.InProcessExecutor(checkpoint=ck), **kw)
    monkeypatch.undo()
    ck2 = chunks.Checkpoint(tmp_path / "ck")
    got = mc.experiment_json(*mc.run_study(600, 5, prot, executor=chunks.InProcessExecutor(checkpoint=ck2), **kw))
    assert _strip(got) == _strip(ref) and got["attribution"] == ref["attribution"]
    assert ck2.reused[f"montecarlo-nominal-{prot.label()}"] == (4, 4)
    assert ck2.reused[f"montecarlo-filter-{prot.label()}"] == (1, 4)
    # a resumed run with other parameters is refused, not mixed in
    with pytest.raises(CheckpointError):
        mc.run_study(600, 6, prot, executor=chunks.InProcessExecutor(checkpoint=ck2), **kw)


def test_callable_key_names_a_partials_arguments() -> None:
    from cbfverify.filters import safety_filter

    assert chunks.callable_key(safety_filter) == "cbfverify.filters.safety_filter"
    p = functools.partial(safety_filter, params=None)
    assert chunks.callable_key(p) == "partial(cbfverify.filters.safety_filter, params=None)"
    # (functools flattens a partial of a partial; positional arguments before keywords)
    assert chunks.callable_key(functools.partial(p, 1, 2.5)) == (
        "partial(cbfverify.filters.safety_filter, 1, 2.5, params=None)")
    assert chunks.callable_key(functools.partial(safety_filter, b=1, a=2)) == (
        "partial(cbfverify.filters.safety_filter, a=2, b=1)")


def test_a_checkpoint_of_another_sampled_data_method_is_refused(tmp_path: Path) -> None:
    # The same row name with another margin method: the checkpoint's key holds the partial's
    # arguments, so the chunks of "exact" are not reused for "one-step" (before, the key said
    # only "functools.partial").
    prot = mc.Protocol(horizon=0.5)
    ck = chunks.Checkpoint(tmp_path / "ck")
    kw: dict = {"readings": "none", "attribution": False, "chunk": 10}
    exact = mc.sampled_data_row(prot.dt, "exact")
    mc.run_study(10, 0, prot, extra_rows=[exact], executor=chunks.InProcessExecutor(checkpoint=ck), **kw)
    again = chunks.Checkpoint(tmp_path / "ck")
    mc.run_study(10, 0, prot, extra_rows=[exact], executor=chunks.InProcessExecutor(checkpoint=again), **kw)
    assert again.reused[f"montecarlo-sampled-data-{prot.label()}"] == (1, 1)
    with pytest.raises(CheckpointError, match="one-step"):
        mc.run_study(10, 0, prot, extra_rows=[mc.sampled_data_row(prot.dt, "one-step")],
                     executor=chunks.InProcessExecutor(checkpoint=chunks.Checkpoint(tmp_path / "ck")), **kw)


def test_a_checkpoint_of_the_root_seed_draw_is_refused(tmp_path: Path) -> None:
    """The chunks of the previous layout (trials drawn in the client, keyed by their digest) are not reused."""
    prot = mc.Protocol(horizon=1.0)
    ck = chunks.Checkpoint(tmp_path)
    cid = f"montecarlo-nominal-{prot.label()}"
    plan = chunks.plan_groups(cid, {"": 40}, 40, 0)
    old_key = {"protocol": prot.to_dict(), "trials_sha256": "0" * 64, "row": "nominal",
               "fn": "cbfverify.montecarlo.rows.saturated_pd"}
    ck.open(cid, plan, old_key)  # writes key.json as the previous version did
    with pytest.raises(CheckpointError, match="trials_sha256"):
        mc.run_study(40, 0, prot, readings="none", attribution=False, chunk=40,
                     executor=chunks.InProcessExecutor(checkpoint=ck))


def test_csv_needs_the_per_trial_outcomes_and_is_written_chunk_by_chunk(tmp_path: Path) -> None:
    prot = mc.Protocol(horizon=3.0)
    exp, _ = mc.run_study(130, 2, prot, readings="none", chunk=50, per_trial=True)
    mc.write_csv(exp, tmp_path / "t.csv")
    lines = (tmp_path / "t.csv").read_text().splitlines()
    trials = exp.trials.draw(prot)
    assert len(lines) == 131 and lines[1].split(",")[1] == repr(float(trials.p0[0, 0]))
    assert lines[130].split(",")[:2] == ["129", repr(float(trials.p0[129, 0]))]
    lean, _ = mc.run_study(130, 2, prot, readings="none", chunk=50)
    with pytest.raises(InvalidArgument, match="per_trial"):
        mc.write_csv(lean, tmp_path / "u.csv")
    doc = mc.experiment_json(exp)
    assert doc["trial_chunk"] == 50 and json.loads(json.dumps(doc))["trials"] == 130


def test_a_loop_leaving_float64_names_what_let_it(capsys) -> None:  # type: ignore[no-untyped-def]
    # The refusal said "give a smaller lam or dt" whatever the cause; at lam dt = 0.01 with
    # u_max = 1e300 the cause is u_max (the sampled-data filter's commands reach it), and the
    # per-row count is the RowResult's own (the sweep's chunks check it too).
    import warnings

    from cbfverify.cli import main
    from cbfverify.params import FilterParams

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy's overflow warnings no longer precede the message
        rc = main(["montecarlo", "--u-max", "1e300", "--trials", "10", "--horizon", "2", "--sampled-data",
                   "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "'sampled-data'" in err and "10 of 10 trials" in err
    assert "u_max = 1e+300 admits commands above 4.52e+74" in err and "smaller lam" not in err
    prot = mc.Protocol(params=FilterParams(u_max=1e300), horizon=2.0)
    trials = mc.draw_trials(4, 0, prot)
    res = mc.run_rows(trials, prot, [mc.sampled_data_row(prot.dt)])
    assert res["sampled-data"].diverged == 4
    assert mc.run_rows(trials, prot)["filter"].diverged == 0
    # The lam dt > 2 reading keeps its remedy.
    amplifying = mc.Protocol(params=FilterParams(lam=300.0), horizon=2.0)
    with pytest.raises(InvalidArgument, match=r"lam dt = 3 > 2, where the sampled ECBF loop amplifies .*: give a "
                       r"smaller lam or dt \("):
        from cbfverify.montecarlo.limits import check_finite_rows

        check_finite_rows({"x": res["sampled-data"]}, amplifying)
