r"""Conformance of a user's implementation of the filter to the certified reference.

A user ports the saturate-then-project filter, eqs. (13) and (16), to their own
code (numpy, another framework, embedded C) and wants to know that it still
computes the paper's filter. :func:`check_filter` sweeps every stratum of
:mod:`cbfverify.sampling` (so the rare regions -- the obstacle centre, both sides
of the safeguard threshold, the activation, saturation and feasibility
boundaries, huge and tiny magnitudes -- get as many states as the bulk), judges
each state by the tolerance model below, and shrinks the worst failure to a
minimal counterexample with hypothesis.

The user's function runs in a spawned child process with a timeout per batch
(:mod:`~cbfverify.conformance.isolation`; ``isolate=True`` in the API, always in ``cbfverify check``),
failures are classified (:data:`~cbfverify.conformance.report.CLASSES`), and the reference problem is
selectable (:class:`~cbfverify.conformance.reference.Problem`: the paper's filter, the QP (15), the joint
problem (17), box input limits, several obstacles).

Tolerance model
---------------
The tolerance is the *strict model* below plus a stated ``atol + rtol s``, with ``s`` the scale of the
answer (:mod:`cbfverify.conformance.tolerance`); ``atol = rtol = 0`` by default. For the paper's
problem:

Let :math:`u^*` be the exact value of (13)+(16) at the float inputs, :math:`R`
the reference (:func:`cbfverify.safety_filter`) and :math:`G` the implementation
under test. :mod:`cbfverify.rounding` derives a rigorous bound
:math:`\|R - u^*\| \le B(x)` (:func:`~cbfverify.rounding.filter_error_bound`;
:func:`~cbfverify.rounding.saturation_error_bound` where the safeguard fires).
An implementation that evaluates the same formulas in another order, with at most
:math:`c` times our number of roundings on each path, has a first-order bound
:math:`c B` (first-order bounds are linear in the rounding count). The triangle
inequality then gives :math:`\|G - R\| \le (c + 1) B`. We accept

.. math::
    \|G - R\|_2 \le \tau = K\, B(x) + 2\,\mathrm{ulp}(\max(|R_x|, |R_y|)), \qquad K = 4,

that is :math:`c = 3`: the implementation may round three times as often as the
reference on every path (reordered sums, ``hypot`` instead of ``sqrt``, fused
multiply-adds -- which round less -- and a different saturation formula all fit).
The two ulps cover a different final rounding of each component. The bound is
evaluated in float64 at float approximations of its exact arguments: a relative
change below :math:`10^{-14}`, far inside the headroom of :math:`K`.

*Safeguard threshold.* Where the exact :math:`\|A\|^2` lies within
:math:`\gamma_{12}` of :math:`\epsilon`, either branch of (16) is accepted, as
:mod:`cbfverify.checks.reference` does within :math:`\gamma_5` for the reference
itself: the float value of :math:`\|A\|^2` has relative error :math:`\le \gamma_4`,
and an implementation may decide the safeguard another way (``||A|| < sqrt(eps)``
puts about :math:`\gamma_8` on the comparison in squared terms). Deciding
membership from our float value of :math:`\|A\|^2` widens the band to
:math:`\gamma_{16}` (a superset: never a false alarm). A bug confined to a
relative sliver of :math:`10^{-15}` around the threshold would go unseen; the
"safeguard too large" bug (``eps = 1e-6`` for ``1e-10``) is 10^4 times wider.

*Range.* States whose exact intermediates overflow float64 (``||u_nom||^2``,
``||A||^2`` or ``b`` beyond ``1.8e308``: the reference needs its 256-bit fallback and
a float64 implementation cannot be expected to follow) are sampled and counted as
``beyond_range`` but not judged. States that only underflow are judged where the
exact answer is the unchanged nominal command (safeguard active, no saturation),
which every implementation must return; otherwise they count as beyond range too.

*Property checks* that need no reference, on states where the projection branch
is mandatory (:math:`\|A\|^2 \ge \epsilon` outside the band):

* ``ecbf-constraint``: :math:`b - A G \le \|A\| (\tau + B) + E_b + \gamma_5(|A_x G_x| + |A_y G_y| + |b|)`,
  Theorem II.2's :math:`A u^* \ge b` up to the rounding of :math:`G` and of the residual;
* ``nearest-point``: with :math:`w = G - \tilde u`, the component of :math:`w`
  across :math:`A` is at most :math:`s = \tau + B + E_{\tilde u} + \gamma_4 \|w\|`,
  its component along :math:`A` is at least :math:`-s` (a non-negative multiple,
  KKT (21)-(22)), and :math:`\|w\| \le s` where :math:`\tilde u` satisfies the
  constraint with a margin beyond its rounding (the inactive case of (26)).

Both follow from the reference comparison when :math:`G` passes it; they are
reported separately because they say *what* is wrong ("violates the ECBF
constraint", "is not the nearest point").

Package layout
--------------
:mod:`~cbfverify.conformance.tolerance` the stated tolerance (``rtol``, ``atol``, presets);
:mod:`~cbfverify.conformance.reference` the reference problems (``paper``, ``qp``, ``joint``, the
box, a scene) and the judgement of outputs; :mod:`~cbfverify.conformance.isolation` calling the
filter in a child process; :mod:`~cbfverify.conformance.shrink` counterexamples;
:mod:`~cbfverify.conformance.report` the report and the failure classes;
:mod:`~cbfverify.conformance.sweep` the sweep itself; :mod:`~cbfverify.conformance.cfilter` C filters.
Every public name is importable from :mod:`cbfverify.conformance`.
"""

from __future__ import annotations

from cbfverify.conformance.cfilter import C_SIGNATURE, c_filter
from cbfverify.conformance.reference import CHECKS, EXTREME_HI, EXTREME_LO, PROBLEMS, Problem
from cbfverify.conformance.report import (
    CLASSES,
    NOISE_FACTOR,
    NOISE_RTOL,
    NONDEGENERATE_PARAMS,
    ConformanceReport,
    Counterexample,
    StratumResult,
    parameter_coincidences,
)
from cbfverify.conformance.sweep import (
    DEFAULT_STATES,
    MAX_STATES,
    STATE_BYTES,
    STRATA,
    STRATUM_DOCS,
    CLibrary,
    assert_conforms,
    check_filter,
    check_states,
    states_over_limit,
)
from cbfverify.conformance.tolerance import (
    SOLVER_TOLERANCE_PRESETS,
    TOLERANCE_FACTOR,
    TOLERANCE_ULPS,
    Tolerance,
)

# The first release's private name, used by the CLI help.
_C_SIGNATURE = C_SIGNATURE

__all__ = [
    "CHECKS",
    "CLASSES",
    "C_SIGNATURE",
    "DEFAULT_STATES",
    "EXTREME_HI",
    "EXTREME_LO",
    "MAX_STATES",
    "NOISE_FACTOR",
    "NOISE_RTOL",
    "NONDEGENERATE_PARAMS",
    "PROBLEMS",
    "SOLVER_TOLERANCE_PRESETS",
    "STATE_BYTES",
    "STRATA",
    "STRATUM_DOCS",
    "TOLERANCE_FACTOR",
    "TOLERANCE_ULPS",
    "CLibrary",
    "ConformanceReport",
    "Counterexample",
    "Problem",
    "StratumResult",
    "Tolerance",
    "assert_conforms",
    "c_filter",
    "check_filter",
    "check_states",
    "parameter_coincidences",
    "states_over_limit",
]
