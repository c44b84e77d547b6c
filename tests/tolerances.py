"""The one tolerance table of the test suite. Every entry says where its number comes from.

Rounding bounds of the reference itself live in :mod:`cbfverify.rounding` (derived
there); this table holds the tolerances of *tests*, which compare against
solvers, integrators or other approximations.
"""

from __future__ import annotations

from cbfverify.rounding import UNIT_ROUNDOFF, gamma

#: Unit roundoff u = 2**-53 (IEEE binary64, round to nearest).
U = UNIT_ROUNDOFF

TOL: dict[str, float] = {
    # Saturation output norm vs u_max: ||fl(u_max u/||u||)|| exceeds u_max by at most
    # gamma_5 relative (rounding.saturation_error_bound) plus the norm's own gamma_2.
    "saturate_norm_rel": gamma(7),
    # Scalar vs batch: the same compiled formulas, so bit-for-bit equality (0 ulps).
    "scalar_vs_batch_ulps": 0.0,
    # The projected command meets A u >= b up to the filter's rounding: the residual
    # b - A u* is at most gamma_16 times the magnitudes of its terms (9 roundings in b,
    # 2 in the dot product, the filter's 4 on u*, one for the difference).
    "ecbf_residual_rel": gamma(16),
    # Intersample (issue 4). min_h vs the 50-digit oracle, in u x h_scale: h at a float time
    # takes <= 11 roundings per path (gamma_11), unscaling one more: 12 (checks/intersample.py).
    "intersample_min_h_ulps": 12.0,
    # The enclosure's width target on well-conditioned states, relative to h_scale (issue 4).
    "intersample_width_rel": 1e-6,
    # h at the samples computed by numpy (another order of operations) vs min_h's evaluation:
    # each within gamma_12 of h_scale, so they differ by at most 2 gamma_12 (rounded up to 32u).
    "intersample_sample_vs_min_rel": 32 * U,
    # Event minimum vs a grid of the same dense solve_ivp solution: both evaluate one
    # interpolant; the event time is located by brentq to ~4 eps (h' = 0 there, so h moves by
    # ~1e-30); 1e-12 absolute is the solver tolerance, far above either.
    "integrate_event_vs_grid_abs": 1e-12,
    # Norm of the sampled-data filter's chord end point: U (1 + gamma_8) (a norm, a division,
    # two products and a sum on the path).
    "sd_output_norm_rel": gamma(8),
    # One obstacle through multi_sampled_data_filter vs sampled_data_filter: the same optimum of the
    # same rows, by the closed-form half-plane/chord formula or by the active-set candidates; each
    # has <= ~10 roundings on O(1..10) values (outputs |u| <= 2): a few 1e-15; 1e-12 bounds it.
    "sd_multi_vs_single_abs": 1e-12,
    # One-step rows (which carry a slack of 2**-36 ~ 1.5e-11 of their magnitudes, <= ~100 on these
    # states) vs the Bernstein coefficients recomputed in another order: slack plus ~10 roundings;
    # 2**-34 of (|beta| + 100) covers the slack with a factor 4.
    "sd_rows_vs_expansion_rel": 2.0**-34,
    # A sampled psi difference vs a margin, both sums of ~10 products of O(1..100) values: rounding
    # ~1e-14 absolute; 1e-9 relative plus 1e-12 absolute is far above it and far below the gaps tested
    # (the authors' bugged margin misses a first-order term, ~0.1 at dt = 0.05).
    "sd_margin_vs_sample_rel": 1e-9,
    "sd_margin_vs_sample_abs": 1e-12,
    # A published margin vs its closed form recomputed in the test (tests/test_audit3.py): the same
    # formula in another order, ~30 roundings a side on sums of positive terms and one subtraction that
    # loses at most a few bits at the states tested: ~gamma_30 * 16 < 1e-13; 1e-12 bounds it, and is
    # far below the changes it guards (a dropped 1/(1 - T) at T = 0.01, a speed term: >= 1e-3 relative).
    "sd_margin_closed_form_rel": 1e-12,
    # Euler-minus-exact position of one step, computed by subtracting two O(1) positions:
    # absolute error ~4u * |p + v dt| ~ 1e-15 against |u| dt^2/2 ~ 1e-4: 1e-11 relative; 1e-9 bounds it.
    "euler_dp_rel": 1e-9,
    # bench (issue 8): OSQP at eps_abs = eps_rel = 1e-9 with polishing, on the bench
    # states (|b|, |q| <= ~60): termination bounds the residuals by eps_abs + eps_rel * 60
    # ~ 6e-8 before polishing refines further; 1e-6 leaves a factor > 10 of margin.
    "osqp_tight_abs": 1e-6,
    # bench: exact (17) vs the exact inscribed-4096-gon QP. The polygon sits inside the
    # disk by U_max (1 - cos(pi/4096)) = 5.9e-7; where the chord end moves along the ECBF
    # line, the shift is that gap / sin(angle of line and circle), and the bench states'
    # feasibility margin 1e-3 keeps sin >= sqrt(2e-3) ~ 0.045: <= 1.3e-5. 1e-4 covers it.
    "joint_vs_fine_polygon_abs": 1e-4,
    # bench: KKT residuals of the 256-bit joint_projection, rounded to float64 and checked
    # in float64: each residual is a handful of products of O(10) numbers: 1e-12 absolute.
    "joint_kkt_abs": 1e-12,
    # montecarlo: 100 zero-order-hold steps vs the closed-form flow under a constant command.
    # Each step rounds p + v dt + u dt^2/2 four times on values <= 4 (<= 4 * 4u ~ 3.6e-15) and
    # v + u dt once; errors add over 100 steps (v's error feeds p with weight dt): <= ~4e-13. 1e-12.
    "zoh_flow_abs": 1e-12,
    # montecarlo: our closed-form Wilson bounds vs scipy's; both evaluate the same formula on
    # values <= 1 with ~10 roundings (a few 1e-16); 1e-12 leaves room for scipy's z quantile.
    "wilson_abs": 1e-12,
    # montecarlo: t-interval half-width vs a hand computation: the same quantile, a mean and a
    # standard deviation of three numbers (a few roundings): 1e-12 relative.
    "ci_rel": 1e-12,
    # proofs: crossing time of an integrated closed loop (DOP853, rtol = atol = 1e-12, event
    # located by root finding on the dense output) vs the analytic -h0/z0: the global error of
    # the state at t ~ 0.2 s is ~1e-12, h' ~ -0.5 there, so the event time errs by ~1e-11; 1e-6.
    "proofs_cross_time_abs": 1e-6,
    # proofs: the exact 2-D solution of (17) is optimal, a grid point can only tie it: the
    # exact one's cost carries ~10 roundings of O(10) values (~1e-14); 1e-9 absolute.
    "proofs_joint_vs_grid_abs": 1e-9,
    # proofs/multi.py's squeeze_states: h_k of a start on a boundary, c_k + r_k (cos a, sin a), computed
    # in floats: ||d||^2 - r^2 with |d| = r <= 0.6 and ~5 roundings of values <= 0.36: |h| <= ~2e-16;
    # 1e-15 is the module's own admission bound (the test checks the same number, not a looser one).
    "multi_boundary_h_abs": 1e-15,
    # multi: a 256-bit or rational reference rounded to float64 is within half an ulp, i.e.
    # u |x| relative; 2u also covers the comparison of a rounded value with a rounded one.
    "multi_reference_rounding_rel": 2 * U,
    # multi vs OSQP (eps_abs = eps_rel = 1e-10, polished) on the multi scenes (|b|, |q| <= ~100):
    # termination bounds the residuals by 1e-10 (1 + 100) ~ 1e-8 before polishing refines to
    # ~1e-12; 1e-6 leaves a factor 100 (cbfverify/checks/multi.py uses the same number).
    "multi_osqp_abs": 1e-6,
    # multi vs DAQP on the same scenes: DAQP ends on an active set and solves its KKT system
    # (at most 2 x 2 here) directly, so it is off by rounding only, ~u |u| cond with |u| <= ~100
    # (measured 2.2e-15 on the bench's 300 states at K = 8); 1e-9 leaves room for a cond ~1e4.
    "multi_daqp_abs": 1e-9,
    # multi vs an exact (rational / 256-bit) reference, relative to the data's scale
    # S = |u~|_1 + |u|_1 + max_k B_k/||A_k|| [+ U_max] (cbfverify.checks.multi.data_scale):
    # cbfverify.multi keeps a float answer only where its first-order error estimate is at most
    # 2^20 u S and computes the rest exactly (rounded once, <= u |x|); 2^22 u (~4.7e-10) leaves a
    # factor 4 for the first-order estimates (worst seen 2x) and is the check's own number.
    "multi_exact_rel": 2.0**22 * U,
    # cbfverify.stats against a published table printed to 4 decimals: half a unit of the
    # last printed digit, plus float noise.
    "published_4_decimals": 5e-5 + 1e-12,
    # cbfverify.stats against scipy computing the same closed formula (Welch's interval, the
    # Clopper-Pearson bound at k = 0): different operation orders and scipy's own t/beta
    # quantile solvers agree to ~1e-12 relative; 1e-9 leaves room for their iterative roots.
    "scipy_same_formula_rel": 1e-9,
    # conformance (tests/test_conformance_model.py): error / tolerance of an output offset from the
    # reference by a chosen fraction of the strict allowance tau = 4 B + 2 ulp, against that fraction.
    # The test's B is the checker's bit for bit (the same rounding.filter_error_bound on the same
    # floats); what moves the ratio is the rounding of ref + offset, at most half an ulp of the
    # answer, against tau >= 350 ulps on the states used (B >= 87 ulps): <= 0.0015 (measured 0.001).
    # 0.05 is 30x that and 20x below the verdict's 1, so a K off by 10 % or more cannot pass it.
    "conformance_offset_ratio_abs": 0.05,
    # cbfjax recipes (tests/test_conformance_recipes.py). cbfjax calls qpax with its default
    # solver_tol = 1e-5 and no way to change it. On 20,000 states (seed 0, docs/conformance.md) all
    # but 5 of its box-QP answers are within 2.4e-3 of the exact box QP (worst on the activation
    # boundary, where an interior-point method stops short of an almost-active row); the 5 fail
    # by up to 1.9 (the two traced: unconverged solves). 1e-2 -- 1000x qpax's tolerance, 4x that worst error --
    # is "certainly not solver noise": what fails it is another answer.
    "cbfjax_qpax_loose": 1e-2,
    # qpax's iterate on the same QP data, called alone vs inside cbfjax's jitted, vmapped filter:
    # the same 30 iterations compiled two ways differ by rounding (seen: 6.7e-16, 3 ulp at 1.96);
    # 1e-12 leaves three decades for the iterations' amplification and is 1e12x below the error shown.
    "cbfjax_same_qpax_iterate_abs": 1e-12,
}
