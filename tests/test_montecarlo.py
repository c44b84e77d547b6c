"""Monte Carlo experiment of Section V: protocol, kernel = generic path, statistics, attribution, claims, CLI."""

from __future__ import annotations

import csv
import dataclasses
import functools
import json
import math
import re

import numpy as np
import pytest
from scipy import stats

from cbfverify import FilterParams, barrier, safety_filter
from cbfverify import montecarlo as mc
from cbfverify.checks import montecarlo as cm
from cbfverify.cli import main
from cbfverify.errors import InvalidArgument, InvalidParameter
from cbfverify.montecarlo import attribution
from tests.tolerances import TOL

try:
    from cbfverify.intersample import min_h  # noqa: F401
    HAVE_MIN_H = True
except ImportError:  # helper B's module not installed yet
    HAVE_MIN_H = False

needs_min_h = pytest.mark.skipif(not HAVE_MIN_H, reason="cbfverify.intersample.min_h not available")

# A short horizon keeps the generic path (about 0.3 ms per step) cheap; 3 s covers the approach
# to the obstacle from the Table I start box, where the projection is active.
SHORT = mc.Protocol(horizon=3.0)


def _fields(r: mc.RowResult) -> dict[str, bytes]:
    return {f.name: getattr(r, f.name).tobytes() for f in dataclasses.fields(r) if f.name not in ("name", "seconds")}


# ---------------------------------------------------------------------------------------------
# Protocol and trials
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kw", [{"goal": "gx"}, {"integrator": "rk4"}, {"collision": "always"}, {"dt": 0.0},
                                {"dt": 0.03, "horizon": 1.0}, {"clip": 1}, {"start_box": ((1, 0), (0, 1))},
                                {"kp": -1.0}, {"params": {"lam": 1}}])
def test_protocol_rejects_bad_fields(kw: dict) -> None:
    with pytest.raises(InvalidParameter):
        mc.Protocol(**kw)


def test_protocol_defaults_are_table_I() -> None:
    p = mc.Protocol()
    assert (p.dt, p.horizon, p.kp, p.kd, p.n_steps) == (0.01, 20.0, 1.0, 0.5, 2000)
    assert p.params == FilterParams()
    d = p.to_dict()
    for key in ("integrator", "dt", "horizon", "kp", "kd", "lam", "u_max", "obstacle_center", "obstacle_radius",
                "start_box", "velocity_box", "goal_box", "collision"):
        assert key in d
    assert d["goal_box"] == [[3.0, 7.0], [-2.0, 2.0]]


def test_draw_trials_boxes_seed_and_common_random_numbers() -> None:
    a = mc.draw_trials(500, 7)
    b = mc.draw_trials(500, 7)
    assert a.p0.tobytes() == b.p0.tobytes() and a.goal.tobytes() == b.goal.tobytes()
    assert ((a.p0[:, 0] >= -6) & (a.p0[:, 0] <= -1) & (abs(a.p0[:, 1]) <= 2)).all()
    assert (abs(a.v0) <= 0.5).all()
    assert ((a.goal[:, 0] >= 3) & (a.goal[:, 0] <= 7) & (abs(a.goal[:, 1]) <= 2)).all()
    c = mc.draw_trials(500, 7, mc.Protocol(goal="gx-box-gy-zero"))
    # Same starts and velocities under another goal reading: the readings differ only in the goal.
    assert c.p0.tobytes() == a.p0.tobytes() and c.v0.tobytes() == a.v0.tobytes()
    assert (c.goal[:, 1] == 0).all()
    assert mc.draw_trials(500, 8).p0.tobytes() != a.p0.tobytes()
    with pytest.raises(InvalidArgument):
        mc.draw_trials(0, 1)
    with pytest.raises(InvalidArgument):
        mc.draw_trials(3, -1)


# ---------------------------------------------------------------------------------------------
# Simulation
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("integrator", mc.INTEGRATORS)
@pytest.mark.parametrize("clip", [False, True])
def test_kernel_equals_generic_path_bit_for_bit(integrator: str, clip: bool) -> None:
    trials = mc.draw_trials(12, 3)
    prot = SHORT.replace(integrator=integrator, clip=clip)
    fast = mc.run_rows(trials, prot)
    slow = mc.run_rows(trials, prot, [mc.Row("nominal", lambda p, v, u, prm: mc.saturated_pd(p, v, u, prm)),
                                      mc.Row("filter", lambda p, v, u, prm: safety_filter(p, v, u, prm))])
    for name in ("nominal", "filter"):
        assert _fields(fast[name]) == _fields(slow[name])


def test_one_step_of_each_integrator_matches_its_formula() -> None:
    # One step from a state where the saturated PD command is a known constant.
    p0, v0, g = np.array([-3.0, 0.5]), np.array([0.2, -0.1]), np.array([5.0, 0.0])
    for integ in mc.INTEGRATORS:
        prot = mc.Protocol(dt=0.01, horizon=0.01, integrator=integ)
        tr = mc.trajectory(p0, v0, g, prot, mc.saturated_pd)
        u = tr.u[0]
        dt = 0.01
        if integ == "euler":
            p1, v1 = p0 + v0 * dt, v0 + u * dt
        elif integ == "semi-implicit":
            v1 = v0 + u * dt
            p1 = p0 + v1 * dt
        else:
            p1, v1 = p0 + v0 * dt + 0.5 * u * dt * dt, v0 + u * dt
        assert tr.p[1].tobytes() == p1.tobytes() and tr.v[1].tobytes() == v1.tobytes()


def test_zoh_integrator_is_exact_for_constant_command() -> None:
    # Under a constant command the zero-order hold is the exact flow of (1): compare with the
    # closed form after 100 steps (tolerance: 100 steps of a few roundings each, on values <= 10).
    prot = mc.Protocol(dt=0.01, horizon=1.0, integrator="zoh")
    u = np.array([[0.3, -0.2]])
    st = np.array([[-3.0, 0.5, 0.2, -0.1]])
    acc = np.zeros((1, 8))
    for k in range(prot.n_steps):
        mc._generic_step(st, np.zeros((1, 2)), k, lambda p, v, un, prm: u, prot, acc)
    t = 1.0
    exact = np.array([-3.0 + 0.2 * t + 0.15 * t * t, 0.5 - 0.1 * t - 0.1 * t * t])
    assert np.max(abs(st[0, :2] - exact)) <= TOL["zoh_flow_abs"]


def test_rows_are_any_callable_and_names_unique() -> None:
    trials = mc.draw_trials(8, 5)
    res = mc.run_rows(trials, SHORT, [mc.Row("a", functools.partial(safety_filter)), mc.Row("b", safety_filter)])
    assert _fields(res["a"]) == _fields(res["b"])
    with pytest.raises(InvalidArgument):
        mc.run_rows(trials, SHORT, [mc.Row("a", safety_filter), mc.Row("a", safety_filter)])
    with pytest.raises(InvalidArgument):
        mc.Row("", safety_filter)


@needs_min_h
def test_intersample_prefilter_is_exact() -> None:
    # The kernel leaves out arcs whose rigorous lower bound exceeds the running minimum; the
    # generic path evaluates min_h on every arc. Both must give the same minima and first steps.
    trials = mc.draw_trials(40, 11)
    prot = SHORT.replace(collision="intersample")
    fast = mc.run_rows(trials, prot)
    slow = mc.run_rows(trials, prot, [mc.Row("nominal", lambda p, v, u, prm: mc.saturated_pd(p, v, u, prm)),
                                      mc.Row("filter", lambda p, v, u, prm: safety_filter(p, v, u, prm))])
    for name in ("nominal", "filter"):
        assert fast[name].min_h.tobytes() == slow[name].min_h.tobytes()
        assert fast[name].first_step.tobytes() == slow[name].first_step.tobytes()
        assert (fast[name].min_h <= fast[name].min_h_sampled).all()
    assert fast["nominal"].collided.any()


def test_sampled_collision_matches_trajectory() -> None:
    trials = mc.draw_trials(30, 2)
    res = mc.run_rows(trials, SHORT)["nominal"]
    for i in range(5):
        tr = mc.trajectory(trials.p0[i], trials.v0[i], trials.goal[i], SHORT, mc.saturated_pd)
        assert tr.h.min() == res.min_h[i]
        neg = np.flatnonzero(tr.h < 0)
        assert (int(neg[0]) if neg.size else -1) == res.first_step[i]


# ---------------------------------------------------------------------------------------------
# Statistics
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("k", "n"), [(0, 10), (39, 10_000), (6944, 10_000), (10, 10)])
def test_wilson_interval_formula(k: int, n: int) -> None:
    z = stats.norm.ppf(0.975)
    ph = k / n
    centre = (ph + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(ph * (1 - ph) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    lo, hi = mc.wilson_interval(k, n)
    assert lo == pytest.approx(max(0.0, centre - half), abs=TOL["wilson_abs"])
    assert hi == pytest.approx(min(1.0, centre + half), abs=TOL["wilson_abs"])
    with pytest.raises(InvalidArgument):
        mc.wilson_interval(n + 1, n)


def test_rate_contains_with_printed_precision() -> None:
    r = mc.RateSummary(30, 10_000, 0.003, (0.0021, 0.0042))
    assert r.contains(0.0039, 4) and not r.contains(0.0050, 4)
    # 0.199 printed with 2 decimals stands for [0.194, 0.204], which meets [0.2, 0.3]; with 3, it misses.
    assert mc.RateSummary(1, 10, 0.1, (0.2, 0.3)).contains(0.199, 2)
    assert not mc.RateSummary(1, 10, 0.1, (0.2, 0.3)).contains(0.199, 3)


def _synthetic_row(nominal: np.ndarray, collided: np.ndarray, active: np.ndarray, act_sum: np.ndarray) -> mc.RowResult:
    n = len(nominal)
    z = np.zeros(n)
    return mc.RowResult("x", collided, np.where(collided, 1, -1), z, z, nominal, nominal / 2, active,
                        act_sum, act_sum / 2, z)


def test_mean_intervention_definitions() -> None:
    nominal = np.array([1.0, 2.0, 3.0, 100.0])
    collided = np.array([False, False, False, True])
    active = np.array([1, 3, 0, 5])
    act = np.array([2.0, 6.0, 0.0, 50.0])
    row = _synthetic_row(nominal, collided, active, act)
    m = mc.mean_intervention(row, "nominal", "all")
    assert m.mean == 2.0 and m.trials == 3
    half = stats.t.ppf(0.975, 2) * 1.0 / math.sqrt(3)  # sample std of (1, 2, 3) is 1
    assert m.ci95 == pytest.approx((2.0 - half, 2.0 + half), rel=TOL["ci_rel"])
    assert mc.mean_intervention(row, "saturated", "all").mean == 1.0
    a = mc.mean_intervention(row, "nominal", "active")
    assert a.mean == 8.0 / 4.0 and a.steps == 4  # pooled over active steps of successful trials
    with pytest.raises(InvalidArgument):
        mc.mean_intervention(row, "u_star", "all")


# ---------------------------------------------------------------------------------------------
# Failure attribution
# ---------------------------------------------------------------------------------------------


def _attr(p0: list[float], v0: list[float], goal: list[float], prot: mc.Protocol) -> mc.Attribution:
    tr = mc.TrialSet(np.array([p0]), np.array([v0]), np.array([goal]))
    exp = mc.run_experiment(tr, prot)
    assert len(exp.attributions) == 1, "the example must collide"
    a = exp.attributions[0]
    assert a.recheck(prot)
    return a


def test_cause_outside_second_order_set_and_infeasible() -> None:
    # |d| = 5 approaching at 5 m/s: b = 26 > U_max ||A|| = 20, so (18) fails at t = 0;
    # z(0) = 2 d.v + lam h = -50 + 24 < 0, and the continuous-time loop collides too.
    a = _attr([-5.0, 0.0], [5.0, 0.0], [5.0, 0.0], mc.Protocol(horizon=5.0))
    assert a.primary == "outside-second-order-set"
    assert "infeasible" in a.causes and a.facts["first_infeasible_step"] == 0
    assert a.facts["continuous"]["collided"] and a.facts["z0"] < 0


def test_cause_discretization() -> None:
    # lam = 4, dt = 0.5: z(0) > 0, so continuous time is safe (Theorem IV.1), but the zero-order
    # hold steps into the obstacle (found by a search over 200 random trials, seed 3).
    prot = mc.Protocol(params=FilterParams(lam=4.0), dt=0.5, horizon=10.0, integrator="zoh")
    a = _attr([-1.541444647774214, 0.883088678218531], [-0.2971616865304313, -0.31638101222448034],
              [4.275109020032598, -1.061051630820414], prot)
    assert a.primary == "discretization" and a.causes == ("discretization",)
    assert not a.facts["continuous"]["collided"] and a.facts["z0"] > 0


def test_cause_integrator() -> None:
    # Euler with dt = 0.25 collides where the exact zero-order hold does not (search, seed 1).
    prot = mc.Protocol(dt=0.25, start_box=((-4, -2), (-1, 1)), velocity_box=((1, 3), (-0.5, 0.5)))
    a = _attr([-3.6595876510405017, -0.39562338139424846], [2.24649771844717, 0.36537551579460015],
              [6.764679043240227, -0.24570442738247467], prot)
    assert a.primary == "integrator" and "integrator" in a.causes
    assert not a.facts["zoh_collided"]


def test_cause_unsafe_start() -> None:
    a = _attr([-0.5, 0.0], [0.0, 0.0], [5.0, 0.0], mc.Protocol(horizon=1.0))
    assert a.primary == "unsafe-start"


def test_classify_precedence_on_synthetic_facts() -> None:
    base = {"h0": 1.0, "z0": 1.0, "safeguard_steps": 0, "infeasible_steps": 0, "clipped_steps": 0,
            "continuous": {"collided": True}, "zoh_collided": True}
    prot = mc.Protocol()
    clip = mc.Protocol(clip=True)
    assert mc._classify(base, prot) == ("unexplained", ("unexplained",))
    assert mc._classify({**base, "safeguard_steps": 2, "infeasible_steps": 1}, prot)[0] == "safeguard"
    assert mc._classify({**base, "clipped_steps": 3}, prot)[0] == "unexplained"   # no clipping in this reading
    assert mc._classify({**base, "clipped_steps": 3}, clip)[0] == "norm-bound"
    p, c = mc._classify({**base, "z0": -1.0, "infeasible_steps": 4}, prot)
    assert p == "outside-second-order-set" and c == ("outside-second-order-set", "infeasible")
    # The boundaries of the predicates as CAUSES states them, "h(0) < 0" and "z(0) < 0" (a mutation
    # review: z0 < -1e-3 for z0 < 0 passed every test): the smallest float either side decides.
    tiny = 5e-324
    assert mc._classify({**base, "z0": -tiny}, prot)[0] == "outside-second-order-set"
    assert mc._classify({**base, "z0": 0.0}, prot)[0] == "unexplained"
    assert mc._classify({**base, "h0": -tiny}, prot)[0] == "unsafe-start"
    assert mc._classify({**base, "h0": 0.0, "z0": 0.0}, prot)[0] == "unexplained"
    # Safe in continuous time: the sampled-data level decides, whatever hypotheses fail.
    p, c = mc._classify({**base, "z0": -1.0, "infeasible_steps": 4, "continuous": {"collided": False}}, prot)
    assert p == "discretization" and "infeasible" in c
    assert mc._classify({**base, "continuous": {"collided": False}, "zoh_collided": False}, prot)[0] == "integrator"
    assert set(mc.CAUSES) >= {"discretization", "infeasible", "outside-second-order-set", "safeguard",
                              "norm-bound", "integrator", "unexplained"}


def _straight_trajectory(y0: float, x_k: float, step: float, k: int, n: int) -> mc.Trajectory:
    """A synthetic trajectory at constant velocity along y = ``y0``, sample ``k`` at x = ``x_k``.

    ``u = 0`` and ``p_{j+1} = p_j + v dt`` up to the rounding of the positions: the zero-order hold's
    arcs are the segments between the samples, which :func:`cbfverify.intersample.min_h` scans.
    """
    prm = FilterParams()
    dt = mc.Protocol().dt
    j = np.arange(n + 1, dtype=np.float64)
    p = np.stack([x_k + (j - k) * step, np.full(n + 1, y0)], axis=1)
    v = np.tile([step / dt, 0.0], (n + 1, 1))
    zero = np.zeros((n, 2))
    h = np.asarray(barrier(p, prm), dtype=np.float64)
    return mc.Trajectory(t=j * dt, p=p, v=v, u=zero, u_nom=zero.copy(), u_sat=zero.copy(), h=h)


@needs_min_h
def test_the_first_intersample_collision_is_the_arc_that_enters(monkeypatch: pytest.MonkeyPatch) -> None:
    """The first collision under the intersample reading is the step whose arc dips below h = 0.

    Mutant caught: in ``attribution._first_collision`` the fallback's ``int(neg[0]) - 1`` (the first
    negative sample closes the arc before it) with its ``- 1`` dropped passed every test; so would a
    shift of the main branch (``int(neg[0]) +- 1``), which the kernel comparison of
    test_attribution_under_intersample_reading_matches_kernel already catches. Here the collision
    step is known by construction. (i) A chord at y = 0.9 through the unit obstacle
    (half-length sqrt(1 - 0.81) = 0.436) crossed between samples 4 and 5 (x = -/+0.446, both outside):
    no sample is inside, the arc of step 4 is. (ii) Sample 5 inside (x = -0.5 on y = 0): the arc of
    step 4 enters, the sampled reading's first collision is sample 5. (iii) The fallback, where min_h
    (exact arcs) and h at the samples (float) disagree on a sign: a negative sample closes the arc
    before it. The attribution reports the step and its time k dt.
    """
    sample, inter = mc.Protocol(horizon=0.1), mc.Protocol(horizon=0.1, collision="intersample")
    chord = 2 * math.sqrt(1 - 0.9**2) + 0.02
    hidden = _straight_trajectory(0.9, -chord / 2, chord, 4, 10)
    assert (hidden.h > 0).all()
    assert attribution._first_collision(hidden, inter) == 4
    assert attribution._first_collision(hidden, sample) == -1
    entering = _straight_trajectory(0.0, -0.5, 0.7, 5, 10)
    assert np.flatnonzero(entering.h < 0)[0] == 5
    assert attribution._first_collision(entering, inter) == 4
    assert attribution._first_collision(entering, sample) == 5
    far = _straight_trajectory(5.0, -1.0, 0.1, 0, 10)  # never near the obstacle
    far.h[7] = -1e-300  # a sample's float h negative where every exact arc stays above 0
    assert attribution._first_collision(far, inter) == 6
    # Through attribute(): the facts of the synthetic trial report the step and its time.
    monkeypatch.setattr(attribution, "trajectory", lambda *args, **kwargs: hidden)
    trials = mc.TrialSet(hidden.p[:1].copy(), hidden.v[:1].copy(), np.array([[5.0, 0.9]]))
    (a,) = mc.attribute(trials, inter, [0])
    assert a.facts["first_step"] == 4 and a.facts["t_collision"] == 4 * inter.dt  # the same product


def test_continuous_showcase() -> None:
    s = mc.SHOWCASE
    prot = mc.Protocol(horizon=8.0)
    assert mc.simulate_continuous(s["start"], s["velocity"], s["goal"], prot, controller="nominal").collided
    run = mc.simulate_continuous(s["start"], s["velocity"], s["goal"], prot)
    assert not run.collided and run.min_h > 1.0
    with pytest.raises(InvalidArgument):
        mc.simulate_continuous(s["start"], s["velocity"], s["goal"], prot, controller="qp")


# ---------------------------------------------------------------------------------------------
# Claim rows: correct verdicts, and each shown to fail on broken input
# ---------------------------------------------------------------------------------------------


def _reading(nom: tuple[int, int], fil: tuple[int, int], mean: float, ci: tuple[float, float]) -> mc.ReadingResult:
    rates = {"nominal": mc.RateSummary(nom[0], nom[1], nom[0] / nom[1], mc.wilson_interval(*nom)),
             "filter": mc.RateSummary(fil[0], fil[1], fil[0] / fil[1], mc.wilson_interval(*fil))}
    ms = tuple(mc.MeanSummary(f"{r}/{s}", mean, ci, 100, 1000, sd=0.05) for r, s in mc.INTERVENTION_READINGS)
    return mc.ReadingResult(mc.Protocol(), rates, ms)


def test_table_claim_verdicts() -> None:
    good = _reading((6950, 10_000), (40, 10_000), 1.21, (1.20, 1.22))
    bad = _reading((7500, 10_000), (40, 10_000), 1.5, (1.45, 1.55))
    assert cm.table_claim([good, bad], quick=False).verdict == "reproduced"
    c = cm.table_claim([bad, good], quick=True)
    assert c.verdict == "not-reproduced" and "--quick" in c.evidence and len(c.details["readings"]) == 2
    assert cm.intervention_claim([good], quick=False).verdict == "reproduced"
    assert cm.intervention_claim([bad], quick=False).verdict == "not-reproduced"
    # Issue 13: 68.99% of 50,000 lies outside our own interval's reach of 69.44%, yet the two
    # estimates are compatible (the paper's rate has its own error, from 10,000 trials).
    big = _reading((34_495, 50_000), (190, 50_000), 1.21, (1.20, 1.22))
    assert not big.verdicts()["table_II_inside"] and big.verdicts()["table_II_compatible"]
    c = cm.table_claim([big], quick=False)
    assert c.verdict == "reproduced" and "Newcombe" in c.statistics and c.kind == "reproduction"


def test_kernel_claim_detects_a_broken_path(monkeypatch: pytest.MonkeyPatch) -> None:
    trials = mc.draw_trials(4, 1)
    prot = [mc.Protocol(horizon=1.0)]
    assert cm.kernel_claim(trials, prot).verdict == "confirmed"

    def broken(fn):  # type: ignore[no-untyped-def]
        return lambda p, v, u, prm: fn(p, v, u, prm) + 1e-12
    monkeypatch.setattr(cm, "_wrap", broken)
    c = cm.kernel_claim(trials, prot)
    assert c.verdict == "refuted" and c.counterexample is not None


def test_kernel_claim_states_the_horizon_it_ran() -> None:
    # The self-check runs a shortened horizon; its method says which (computed from the protocols).
    trials = mc.draw_trials(2, 1)
    c = cm.kernel_claim(trials, [mc.Protocol(horizon=0.5), mc.Protocol(horizon=0.5, integrator="zoh")])
    assert "0.5 s horizon (50 steps)" in c.method and "full horizon" not in c.method
    assert c.states_checked == 2 * 2 * 2 * 50


def test_attribution_claims_and_broken_attribution() -> None:
    prot = mc.Protocol(horizon=5.0)
    trials = mc.TrialSet(np.array([[-5.0, 0.0], [-4.0, 0.5]]), np.array([[5.0, 0.0], [0.0, 0.0]]),
                         np.array([[5.0, 0.0], [5.0, 0.0]]))
    exp = mc.run_experiment(trials, prot)
    paper, tool, remark = cm.attribution_claim(exp, quick=False)
    assert paper.verdict == "refuted" and paper.counterexample["primary"] == "outside-second-order-set"
    assert tool.verdict == "confirmed"
    # One collision cannot show that the gap causes less than half of them (exact 95% interval [0, 0.975]).
    assert remark.id == "remark-IV.2" and remark.verdict == "inconclusive" and "Clopper-Pearson" in remark.statistics
    a = exp.attributions[0]
    tampered = dataclasses.replace(exp, attributions=(dataclasses.replace(a, primary="discretization"),))
    paper2, tool2, remark2 = cm.attribution_claim(tampered, quick=False)
    assert tool2.verdict == "refuted"       # the recorded evidence does not give that cause
    assert paper2.verdict == "confirmed"    # ... and the paper's claim check follows the (tampered) causes
    # Twelve collisions, none (all) from the gap: the share's interval lies below (above) 1/2.
    many = dataclasses.replace(exp, attributions=(a,) * 12)
    assert cm.attribution_claim(many, quick=False)[2].verdict == "refuted"
    gap = dataclasses.replace(exp, attributions=(dataclasses.replace(a, primary="discretization"),) * 12)
    assert cm.attribution_claim(gap, quick=False)[2].verdict == "confirmed"  # the check reaches both verdicts
    none = dataclasses.replace(exp, attributions=())
    assert cm.attribution_claim(none, quick=False)[0].verdict == "inconclusive"  # nothing to attribute


def test_figure_claims_and_broken_showcase() -> None:
    sc = mc.showcase(mc.Protocol())
    claims = {c.id: c for c in cm.figure_claims(sc)}
    assert [claims[k].verdict for k in ("fig-1", "fig-2", "fig-3")] == ["confirmed"] * 3
    fil = sc.filtered
    dipped = dataclasses.replace(fil, h=np.where(np.arange(fil.h.size) == 300, -0.01, fil.h))
    broken = dataclasses.replace(sc, filtered=dipped, filtered_between_min_h=None)
    bc = {c.id: c for c in cm.figure_claims(broken)}
    assert bc["fig-3"].verdict == "refuted" and bc["fig-1"].verdict == "refuted"
    loud = dataclasses.replace(sc, filtered=dataclasses.replace(fil, u=fil.u * 1.5))
    assert {c.id: c for c in cm.figure_claims(loud)}["fig-2"].verdict == "refuted"


# ---------------------------------------------------------------------------------------------
# Outputs and CLI
# ---------------------------------------------------------------------------------------------


def test_cli_json_csv_figures(tmp_path) -> None:  # type: ignore[no-untyped-def]
    js, cs, figs = tmp_path / "mc.json", tmp_path / "mc.csv", tmp_path / "img"
    rc = main(["montecarlo", "--trials", "60", "--seed", "4", "--horizon", "4", "--readings", "none",
               "--json", str(js), "--csv", str(cs), "--figures", str(figs), "--no-progress"])
    assert rc in (0, 1)
    doc = json.loads(js.read_text())
    assert {"protocol", "rates", "attribution", "mean_intervention", "readings"} <= set(doc)
    assert set(doc["protocol"]) >= {"integrator", "dt", "horizon", "kp", "kd", "lam", "u_max", "obstacle_center",
                                    "obstacle_radius", "start_box", "velocity_box", "goal_box", "collision"}
    for row in ("nominal", "filter"):
        assert set(doc["rates"][row]) >= {"collisions", "rate", "ci95"} and len(doc["rates"][row]["ci95"]) == 2
    assert set(doc["attribution"]) == set(mc.CAUSES)
    assert sum(doc["attribution"].values()) == doc["rates"]["filter"]["collisions"]
    with cs.open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 60
    assert {"trial", "px0", "py0", "vx0", "vy0", "gx", "gy", "collided_nominal", "collided_filter", "min_h_filter",
            "cause"} <= set(rows[0])
    assert all((r["cause"] == "") == (r["collided_filter"] == "0") for r in rows)
    assert {p.name for p in figs.iterdir()} >= {f"fig{i}_{n}.{e}" for i, n in
                                                ((1, "trajectories"), (2, "control_norms"), (3, "barrier"))
                                                for e in ("png", "svg")}
    # the names the CLI compares --json and --csv with before the run are the files written
    from cbfverify.cli.montecarlo import FIGURE_FILES

    assert sorted(p.name for p in figs.iterdir()) == sorted(FIGURE_FILES)


def test_cli_bad_usage() -> None:
    with pytest.raises(SystemExit) as err:
        main(["montecarlo", "--integrator", "rk4"])
    assert err.value.code == 2
    assert main(["montecarlo", "--trials", "5", "--dt", "0.03", "--no-progress"]) == 2


def test_study_readings_one_at_a_time() -> None:
    exp, readings = mc.run_study(40, 2, mc.Protocol(horizon=3.0), readings="one", attribution=False)
    labels = [r.protocol.label() for r in readings]
    assert labels[0] == mc.Protocol(horizon=3.0).label() and len(set(labels)) == len(labels)
    goals = {r.protocol.goal for r in readings}
    assert goals == set(mc.GOAL_READINGS)
    assert {r.protocol.integrator for r in readings} == set(mc.INTEGRATORS)
    assert any(r.protocol.clip for r in readings)
    assert len(mc.protocol_variants(full=True, intersample=False)) == 3 * 3 * 2
    text = mc.summary_text(exp, readings)
    assert "Wilson" in text and "nominal/all" in text


def test_sampled_data_row_when_available() -> None:
    row = mc.sampled_data_row(0.01)
    if row is None:
        pytest.skip("cbfverify.sampled_data not available")
    res = mc.run_rows(mc.draw_trials(6, 1), mc.Protocol(horizon=1.0), [row])
    assert len(res[row.name]) == 6


@pytest.mark.slow
def test_full_default_run_reproduces_table_II() -> None:
    exp, readings = mc.run_study(mc.DEFAULT_TRIALS, 0, readings="none")
    assert readings[0].verdicts()["table_II_compatible"]
    assert sum(exp.attribution_counts().values()) == exp.rate("filter").collisions


def test_public_names() -> None:
    assert list(mc.__all__) == sorted(mc.__all__)
    assert all(hasattr(mc, n) for n in mc.__all__)


@needs_min_h
def test_attribution_under_intersample_reading_matches_kernel() -> None:
    # Trial 77 of seed 0 (a start just outside the obstacle moving inward: outside S2).
    prot = mc.Protocol(horizon=2.0, collision="intersample")
    trials = mc.TrialSet(np.array([[-1.024517473823379, -0.07433027399357384], [-4.0, 0.5]]),
                         np.array([[0.1950152563101436, -0.30585004530279924], [0.0, 0.0]]),
                         np.array([[6.957443439806523, -0.31472393624954353], [5.0, 0.0]]))
    exp = mc.run_experiment(trials, prot)
    assert [a.trial for a in exp.attributions] == [0]
    a = exp.attributions[0]
    assert a.facts["first_step"] == exp.results["filter"].first_steps()[0] and a.recheck(prot)
    assert a.primary == "outside-second-order-set"


def test_cli_sampled_data_row(tmp_path) -> None:  # type: ignore[no-untyped-def]
    if mc.sampled_data_row(0.01) is None:
        pytest.skip("cbfverify.sampled_data not available")
    js, cs = tmp_path / "mc.json", tmp_path / "mc.csv"
    main(["montecarlo", "--trials", "8", "--horizon", "1", "--readings", "none", "--sampled-data",
          "--json", str(js), "--csv", str(cs), "--no-progress"])
    doc = json.loads(js.read_text())
    assert "sampled-data" in doc["rates"]
    # the JSON names what each row ran: the sampled-data row's dt and (default) method
    assert doc["functions"]["sampled-data"] == ("partial(cbfverify.sampled_data.sampled_data_filter, dt=0.01, "
                                                "method='exact')")
    assert doc["functions"]["filter"] == "cbfverify.filters.safety_filter"
    with cs.open() as fh:
        assert "collided_sampled-data" in next(csv.reader(fh))


def test_cli_sampled_data_method(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    js = tmp_path / "mc.json"
    args = ["montecarlo", "--trials", "6", "--horizon", "0.5", "--readings", "none", "--no-progress", "--json", str(js)]
    # (exit 0 or 1: six trials decide nothing about Table II's rates)
    assert main([*args, "--sampled-data", "--sampled-data-method", "one-step"]) in (0, 1)
    assert "method='one-step'" in json.loads(js.read_text())["functions"]["sampled-data"]
    # without the row it chooses for, or with an unknown method: usage errors, nothing written
    js.unlink()
    assert main([*args, "--sampled-data-method", "one-step"]) == 2
    assert "--sampled-data-method needs --sampled-data" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main([*args, "--sampled-data", "--sampled-data-method", "bogus"])
    assert exc.value.code == 2 and not js.exists()
    with pytest.raises(InvalidArgument, match="method='bogus'"):
        mc.sampled_data_row(0.01, "bogus")


# Fast starts (|v| from 1 to 2.5 m/s towards the obstacle): some start outside S2, so the filter
# collides within 2 s and a skipped attribution leaves collisions without a cause.
FAST = mc.Protocol(horizon=2.0, velocity_box=((1.0, 2.5), (-0.5, 0.5)))


def test_skipped_attribution_is_null_not_zero_counts(monkeypatch: pytest.MonkeyPatch) -> None:
    from cbfverify.interrupts import Interrupted
    from cbfverify.montecarlo import experiment as mexp
    from tests.test_schema import assert_valid

    exp = mc.run_experiment(mc.TrialPlan(40, 0), FAST, attribution=False)
    assert exp.rate("filter").collisions > 0 and not exp.attributed and exp.attributions == ()
    doc = json.loads(json.dumps(mc.experiment_json(exp)))
    # zero counts would read "no cause applied" to collisions that were never examined
    assert doc["attribution"] is None and doc["attribution_all"] is None and doc["attribution_examples"] is None
    assert_valid("montecarlo", doc)
    text = mc.summary_text(exp)
    assert ("failure attribution: not run (attribution=False / --no-attribution); the filter's "
            f"{exp.rate('filter').collisions}") in text
    # a run whose attribution finished keeps the counts (every cause, zeros included)
    ran = mc.run_experiment(mc.TrialSet(np.array([[-4.0, 0.5]]), np.zeros((1, 2)), np.array([[5.0, 0.0]])), SHORT)
    assert ran.attributed and mc.experiment_json(ran)["attribution"] == dict.fromkeys(mc.CAUSES, 0)

    # stopped during the attribution: nothing kept, and the document says it did not run
    def stop(*args: object, **kw: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(mexp, "_attribute_chunked", stop)
    with pytest.raises(Interrupted) as info:
        mc.run_experiment(mc.TrialPlan(40, 0), FAST)
    part = info.value.partial
    assert part.interrupted and not part.attributed
    assert mc.experiment_json(part)["attribution"] is None and "failure attribution: not run" in mc.summary_text(part)


def test_cli_no_attribution_json_says_not_run(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    from tests.test_schema import assert_valid

    js = tmp_path / "na.json"
    rc = main(["montecarlo", "--trials", "60", "--seed", "4", "--horizon", "4", "--readings", "none",
               "--no-attribution", "--json", str(js), "--no-progress"])
    assert rc in (0, 1)
    doc = json.loads(js.read_text())
    assert doc["attribution"] is None and doc["attribution_all"] is None
    assert_valid("montecarlo", doc)
    assert "failure attribution: not run (attribution=False / --no-attribution)" in capsys.readouterr().out


def test_cli_json_and_csv_on_one_file_refused(tmp_path, capsys, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.chdir(tmp_path)
    (tmp_path / "sub").mkdir()
    (tmp_path / "link.json").symlink_to(tmp_path / "out.json")
    same = (("out.json", "out.json"), ("out.json", "./sub/../out.json"), ("link.json", str(tmp_path / "out.json")))
    for js, cs in same:
        # refused before any work (the CSV, written second, would replace the JSON)
        assert main(["montecarlo", "--trials", "5", "--no-progress", "--json", js, "--csv", cs]) == 2
        assert "--json and --csv name the same file" in capsys.readouterr().err
    assert not (tmp_path / "out.json").exists()


def test_help_says_a_field_run_writes_nothing_when_interrupted(capsys) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(SystemExit) as exc:
        main(["montecarlo", "--help"])
    assert exc.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "no figures; with --scene or --random-obstacles nothing is written and previous files stay" in text


def test_a_dt_that_does_not_divide_the_horizon_names_it_and_the_nearest_that_do() -> None:
    with pytest.raises(InvalidParameter, match=r"dt=0.03 must divide the horizon 20.0 s .* dt = 0.03003, 0.029985"):
        mc.Protocol(dt=0.03)
    assert mc.Protocol(dt=0.025).n_steps == 800


def test_protocol_refuses_more_control_steps_than_max_steps(capsys) -> None:  # type: ignore[no-untyped-def]
    from cbfverify.montecarlo.protocol import MAX_STEPS

    # 1e-300 divides 20 s "exactly" in float64 (2e301 steps), and 1e300 / 1e-300 is inf: both refused, not run
    for kw, count in (({"dt": 1e-300}, r"2e\+301"), ({"horizon": 1e300}, r"1e\+302"),
                      ({"dt": 1e-300, "horizon": 1e300}, "inf"), ({"dt": 0.001, "horizon": 10_000.001}, "1e\\+07")):
        with pytest.raises(InvalidParameter, match=rf"dt=.* and horizon=.* s give {count} control steps per trial, "
                           r"more than MAX_STEPS = 10,000,000"):
            mc.Protocol(**kw)
    assert mc.Protocol(dt=0.001, horizon=10_000.0).n_steps == MAX_STEPS
    # the defaults and the finest dt the checks use (Table II's 1 ms over 20 s) stay far below the cap
    from cbfverify.checks.sampled_data import LOOP_DTS, TABLE_DTS

    assert mc.Protocol().n_steps == 2000
    assert all(mc.Protocol(dt=dt).n_steps <= MAX_STEPS for dt in (*TABLE_DTS, *LOOP_DTS))
    assert main(["montecarlo", "--dt", "1e-300", "--trials", "2", "--readings", "none", "--no-progress"]) == 2
    assert "more than MAX_STEPS" in capsys.readouterr().err


def test_a_plan_of_more_trials_than_max_trials_is_refused() -> None:
    from cbfverify.errors import InvalidArgument

    with pytest.raises(InvalidArgument, match="MAX_TRIALS"):
        mc.TrialPlan(mc.MAX_TRIALS + 1)
    assert len(mc.TrialPlan(mc.MAX_TRIALS)) == mc.MAX_TRIALS  # the cap itself is a plan (drawn lazily)


def _mc_never_run(*args, **kwargs):  # type: ignore[no-untyped-def]
    raise AssertionError("the study started although its outputs collide")


@pytest.mark.parametrize(("argv", "needle"), [
    # each ran to the end, then a figure replaced the JSON or the CSV
    (["--json", "figs/fig1_trajectories.png"], "--json and --figures (fig1_trajectories.png) name the same file"),
    (["--csv", "figs/fig1_3_showcase.npz"], "--csv and --figures (fig1_3_showcase.npz) name the same file"),
    (["--json", "figs/../figs/fig3_barrier.svg"], "--json and --figures (fig3_barrier.svg)"),
    (["--random-obstacles", "3", "--csv", "figs/field_trajectories.npz"],
     "--csv and --figures (field_trajectories.npz) name the same file"),
    (["--scene", "scene.json", "--json", "figs/field_trajectories.png"], "--figures (field_trajectories.png)"),
    (["--scene", "scene.json", "--json", "scene.json"], "--json 'scene.json' is the input --scene"),
])
def test_cli_an_output_among_the_figures_or_the_scene_is_refused_before_any_work(argv, needle, tmp_path, monkeypatch,
                                                                                 capsys) -> None:  # type: ignore[no-untyped-def]
    from cbfverify.montecarlo import multi

    monkeypatch.chdir(tmp_path)
    (tmp_path / "figs").mkdir()
    scene = '{"obstacles": [{"center": [0, 0], "radius": 1}]}'
    (tmp_path / "scene.json").write_text(scene)
    monkeypatch.setattr(mc, "run_study", _mc_never_run)
    monkeypatch.setattr(multi, "run_field_montecarlo", _mc_never_run)
    assert main(["montecarlo", "--trials", "5", "--no-progress", *argv, "--figures", "figs"]) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert not any((tmp_path / "figs").iterdir()) and (tmp_path / "scene.json").read_text() == scene


def test_cli_an_output_on_the_figures_folder_to_be_made_is_refused_and_none_made(tmp_path, monkeypatch,
                                                                               capsys) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(mc, "run_study", _mc_never_run)
    # the folder did not exist: --csv passed its check, the run took its time, then writing the CSV failed
    assert main(["montecarlo", "--trials", "5", "--no-progress", "--csv", "out", "--figures", "out"]) == 2
    assert "--csv and --figures name the same file" in capsys.readouterr().err
    for empty in (["--json", ""], ["--csv", ""], ["--figures", ""]):  # '' is not "no file"
        assert main(["montecarlo", "--trials", "5", "--no-progress", *empty]) == 2
        assert "''" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_the_field_figure_names_are_the_files_plot_field_writes(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from cbfverify.cli.montecarlo import FIELD_FIGURE_FILES

    figs = tmp_path / "figs"
    rc = main(["montecarlo", "--random-obstacles", "2", "--trials", "4", "--horizon", "1", "--no-progress",
               "--no-attribution", "--figures", str(figs)])
    assert rc == 0
    assert sorted(p.name for p in figs.iterdir()) == sorted(FIELD_FIGURE_FILES)


# ---------------------------------------------------------------------------------------------
# One trial; parameters beyond the simulation's range; attribution's grazes and cost


def test_one_trial_statistics_undefined_alike_in_text_and_json(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    # One successful trial: its mean is defined, its interval and the Welch test are not; the text
    # says "undefined" / "undecided" where the JSON has null, and the steps are the steps simulated.
    path = tmp_path / "t1.json"
    main(["montecarlo", "--trials", "1", "--readings", "none", "--no-progress",
          "--no-attribution", "--json", str(path)])
    out = capsys.readouterr().out
    doc = json.loads(path.read_text())
    n_steps = doc["protocol"]["n_steps"]
    first = doc["interventions"][0]
    assert first["reading"] == "nominal/all" and first["trials"] == 1
    assert first["steps"] == n_steps and isinstance(first["mean"], float)
    assert first["ci95"] == [None, None] and first["sd"] is None
    assert doc["mean_intervention"] == first["mean"] and doc["mean_intervention_ci95"] == [None, None]
    assert doc["readings"][0]["intervention_compatible"]["nominal/all"] is None
    assert "nan" not in out
    assert f"{first['mean']:.4f} [undefined" in out
    assert "1.21 undecided" in out


@pytest.mark.parametrize("args, named", [
    (["--lam", "1e100"], "lam=1e+100"),
    (["--lam", "1e308", "--no-attribution"], "lam=1e+308"),
    (["--obstacle-radius", "1e300"], "obstacle_radius=1e+300"),
    (["--obstacle-center", "1e300", "0"], "obstacle_center=[1e+300, 0.0]"),
    (["--kp", "1e100", "--no-attribution"], "kp=1e+100"),
    (["--kd", "1e300"], "kd=1e+300"),
    (["--lam", "1e6"], "lam=1e+06 with horizon=20 s"),  # the attribution's cost bound
])
def test_parameters_beyond_the_simulation_range_refused_up_front(args, named, capsys) -> None:  # type: ignore[no-untyped-def]
    # Refused before any work (exit 2, one line naming the argument): no solver error (exit 3),
    # no RuntimeWarning, no message about an internal `u`.
    with __import__("warnings").catch_warnings():
        __import__("warnings").simplefilter("error", RuntimeWarning)
        assert main(["montecarlo", "--trials", "3", "--readings", "none", "--no-progress", *args]) == 2
    err = capsys.readouterr().err
    assert named in err and "internal error" not in err and len(err.strip().splitlines()) == 1


def test_attribution_cost_bound_is_the_stiff_step_count() -> None:
    from cbfverify.montecarlo import limits

    prot = mc.Protocol(params=FilterParams(lam=1000.0))
    t, step = prot.horizon, mc.IVP_OPTIONS["max_step"]
    assert limits.continuous_cost(prot) == 12 * (t / step + 1000.0 * t / limits.STIFF_RHO)
    limits.check_protocol(prot, attribution=True)  # lam = 1000 is attributed (~5e4 evaluations)
    limits.check_protocol(mc.Protocol(params=FilterParams(lam=1e6)), attribution=False)
    with pytest.raises(InvalidArgument, match="--no-attribution"):
        limits.check_protocol(mc.Protocol(params=FilterParams(lam=1e6)), attribution=True)
    # The limits check_protocol names (and cbfverify sweep --help prints) are its own boundary: a
    # lam 1e-9 relative below passes, 1e-9 above is refused, the refusal names the limit; the whole
    # seconds on either side of the horizon's limit (dt = 1 s, so that the steps are whole).
    lam_max = limits.attribution_lam_limit(prot.horizon)
    limits.check_protocol(mc.Protocol(params=FilterParams(lam=lam_max * (1 - 1e-9))), attribution=True)
    with pytest.raises(InvalidArgument, match=re.escape(f"lam <= {lam_max:.3g} at this horizon")):
        limits.check_protocol(mc.Protocol(params=FilterParams(lam=lam_max * (1 + 1e-9))), attribution=True)
    t_max = limits.attribution_horizon_limit(1.0)
    limits.check_protocol(mc.Protocol(horizon=float(math.floor(t_max)), dt=1.0), attribution=True)
    with pytest.raises(InvalidArgument, match="--no-attribution"):
        limits.check_protocol(mc.Protocol(horizon=float(math.ceil(t_max)), dt=1.0), attribution=True)


def test_the_velocity_term_of_b_is_bounded_up_front() -> None:
    # b = 2|v|^2 + 4 lam d.v + lam^2 h (12): a tiny lam does not make a huge velocity box harmless
    # (it passed the up-front check with b's lam terms alone, and was refused only after the rows ran).
    from cbfverify.montecarlo import limits

    prot = mc.Protocol(params=FilterParams(lam=1e-40), velocity_box=((-1e60, 1e60), (-1e60, 1e60)), kd=1e-30)
    assert limits.start_magnitude(prot)["velocity"] == pytest.approx(4e120, rel=1e-12)
    with pytest.raises(InvalidArgument, match="velocity_box=.*2 \\|v\\|\\^2"):
        limits.check_protocol(prot, attribution=False)


def test_row_leaving_the_float64_range_is_refused_after_it_runs() -> None:
    # A row whose commands exceed the range the statistics can square twice: refused, naming lam and dt,
    # with no RuntimeWarning from the moments.
    def huge(p, v, u, params):  # type: ignore[no-untyped-def]
        return np.full_like(np.asarray(u, dtype=np.float64), 1e80)

    plan = mc.TrialPlan(3, 0)
    with __import__("warnings").catch_warnings():
        __import__("warnings").simplefilter("error", RuntimeWarning)
        with pytest.raises(InvalidArgument, match=r"lam=1, dt=0.01, u_max=2: row 'huge'.*3 of 3 trials.*"
                           r"the row's own commands left the range"):
            mc.run_plan_rows(plan, mc.Protocol(horizon=0.1), [mc.Row("huge", huge)])


def test_h_rounding_bound_is_rigorous_and_a_graze_within_it_is_not_a_collision() -> None:
    from fractions import Fraction

    from cbfverify.montecarlo.continuous import h_rounding_bound

    rng = np.random.default_rng(5)
    for _ in range(2000):
        ang, r = rng.uniform(0, 2 * np.pi), float(rng.uniform(0.1, 10.0))
        ox, oy = (float(c) for c in rng.uniform(-5, 5, 2))
        x, y = ox + r * np.cos(ang), oy + r * np.sin(ang)  # on the circle up to rounding: h ~ 0
        d2 = float(((np.array([x]) - ox) ** 2 + (np.array([y]) - oy) ** 2)[0])
        h = float(((np.array([x]) - ox) ** 2 + (np.array([y]) - oy) ** 2 - r * r)[0])
        exact = (Fraction(x) - Fraction(ox)) ** 2 + (Fraction(y) - Fraction(oy)) ** 2 - Fraction(r) ** 2
        assert abs(Fraction(h) - exact) <= Fraction(h_rounding_bound(d2, r))
    base = {"h0": 1.0, "z0": 1.0, "safeguard_steps": 0, "infeasible_steps": 0, "clipped_steps": 0,
            "zoh_collided": False}
    graze = {"collided": True, "min_h": -4e-16, "h_rounding": 2.2e-15}
    want = ("integrator", ("rounding-graze", "integrator"))
    assert mc._classify({**base, "continuous": graze}, mc.Protocol()) == want
    deeper = {**graze, "min_h": -1e-12}
    assert mc._classify({**base, "continuous": deeper}, mc.Protocol())[0] == "unexplained"
    assert "rounding-graze" in mc.CAUSES
