r"""Monte Carlo reproduction of Section V: Table II, the mean intervention, Figures 1-3, failure attribution.

The experiment of Section V-C: :math:`N` randomized trials (Table I parameters), each
run with every *row* of the table, a controller with the call signature of
:func:`cbfverify.safety_filter`, ``(p, v, u_nom, params) -> u``. The paper's two rows
are :func:`saturated_pd` (saturation (13) only, "Saturated PD (No CBF)") and
:func:`cbfverify.safety_filter` (saturate-then-project (13)+(16), "Saturate + CBF");
any other function of that signature is a further row (e.g. the sampled-data filter,
``functools.partial(sampled_data_filter, dt=dt)``).

Where the paper leaves the protocol open, each reading is a field of :class:`Protocol`:

* ``goal``: what "p_g in [3, 7]" means for a 2-D point (:data:`GOAL_READINGS`);
* ``integrator``: explicit Euler (Section V-A), semi-implicit Euler, or the exact
  zero-order hold of Remark IV.2 (:data:`INTEGRATORS`);
* ``collision``: ``h < 0`` at a sample, or anywhere between samples under the
  zero-order hold (``cbfverify.intersample.min_h``) (:data:`COLLISIONS`);
* ``clip``: whether the command applied is :math:`u^*` or :math:`u^*` clipped to the ball
  :math:`\|u\| \le U_{\max}`;

and the mean intervention has its own readings (:data:`INTERVENTION_READINGS`).

The paper's two built-in rows run in one numba kernel looping over trials and steps
(:func:`cbfverify.montecarlo.kernels._advance`), built from the compiled formulas of
:mod:`cbfverify._kernels`;
any other row runs the generic path, vectorized across trials, one call per step.
Both paths evaluate the same floating-point operations in the same order, so for the
built-in rows they agree bit for bit (``tests/test_montecarlo.py`` checks it).

The package holds one module per concept (one-way imports, top to bottom):
:mod:`~cbfverify.montecarlo.protocol` (the readings and the trials), :mod:`~cbfverify.montecarlo.rows`
(the controllers), :mod:`~cbfverify.montecarlo.kernels` (the numba kernel),
:mod:`~cbfverify.montecarlo.simulate` (both simulation paths), :mod:`~cbfverify.montecarlo.continuous`
(the continuous-time closed loop), :mod:`~cbfverify.montecarlo.attribution`,
:mod:`~cbfverify.montecarlo.statistics`, :mod:`~cbfverify.montecarlo.experiment` (one experiment and
its readings), :mod:`~cbfverify.montecarlo.output` (JSON, CSV, text), :mod:`~cbfverify.montecarlo.figures`
:mod:`~cbfverify.montecarlo.study`, and for several obstacles :mod:`~cbfverify.montecarlo.field` (the
obstacle field and its trials) and :mod:`~cbfverify.montecarlo.multi` (the closed loop over it). Every
public name is re-exported here.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from cbfverify.montecarlo.attribution import CAUSES, Attribution, attribute, second_order_margin
    from cbfverify.montecarlo.attribution import _classify as _classify
    from cbfverify.montecarlo.continuous import CONTINUOUS_BAND, IVP_OPTIONS, ContinuousRun, simulate_continuous
    from cbfverify.montecarlo.experiment import (
        PAPER,
        Experiment,
        ReadingResult,
        protocol_variants,
        run_experiment,
        run_readings,
    )
    from cbfverify.montecarlo.field import check_field_trials, draw_field_trials, random_field
    from cbfverify.montecarlo.figures import SHOWCASE, Showcase, plot_field, plot_figures, showcase
    from cbfverify.montecarlo.kernels import _advance as _advance
    from cbfverify.montecarlo.multi import FieldExperiment, default_field_rows, run_field_study
    from cbfverify.montecarlo.output import experiment_json, summary_text, write_csv
    from cbfverify.montecarlo.protocol import (
        COLLISIONS,
        DEFAULT_TRIALS,
        GOAL_READINGS,
        INTEGRATORS,
        QUICK_TRIALS,
        TRIAL_CHUNK,
        TRIALS_CHECK_ID,
        Protocol,
        TrialPlan,
        TrialSet,
        draw_trials,
    )
    from cbfverify.montecarlo.rows import Row, default_rows, sampled_data_row, saturated_pd
    from cbfverify.montecarlo.simulate import RowResult, RowSummary, Trajectory, run_plan_rows, run_rows, trajectory
    from cbfverify.montecarlo.simulate import _generic_step as _generic_step
    from cbfverify.montecarlo.simulate import _min_h as _min_h
    from cbfverify.montecarlo.statistics import (
        INTERVENTION_READINGS,
        MeanSummary,
        RateSummary,
        mean_intervention,
        rate,
        wilson_interval,
    )
    from cbfverify.montecarlo.study import run_study

# Each name re-exported here and the submodule that defines it, imported on first use (PEP 562):
# ``import cbfverify.montecarlo`` (or one light submodule, the protocol's readings that the CLI's
# parser needs) then costs no import of scipy's statistics and integrators, which every command's
# ``--help`` paid before (about 1 s). ``from cbfverify.montecarlo import X`` and
# ``cbfverify.montecarlo.X`` work as they did.
# The private names ``_classify``, ``_advance``, ``_generic_step`` and ``_min_h`` are re-exported
# too (redundant aliases): tests, checks and benchmarks reach them as ``cbfverify.montecarlo._x``,
# as they did when the package was one module.
_WHERE: dict[str, str] = {
    "CAUSES": "attribution",
    "Attribution": "attribution",
    "attribute": "attribution",
    "second_order_margin": "attribution",
    "_classify": "attribution",
    "CONTINUOUS_BAND": "continuous",
    "IVP_OPTIONS": "continuous",
    "ContinuousRun": "continuous",
    "simulate_continuous": "continuous",
    "PAPER": "experiment",
    "Experiment": "experiment",
    "ReadingResult": "experiment",
    "protocol_variants": "experiment",
    "run_experiment": "experiment",
    "run_readings": "experiment",
    "check_field_trials": "field",
    "draw_field_trials": "field",
    "random_field": "field",
    "SHOWCASE": "figures",
    "Showcase": "figures",
    "plot_field": "figures",
    "plot_figures": "figures",
    "showcase": "figures",
    "_advance": "kernels",
    "FieldExperiment": "multi",
    "default_field_rows": "multi",
    "run_field_study": "multi",
    "experiment_json": "output",
    "summary_text": "output",
    "write_csv": "output",
    "COLLISIONS": "protocol",
    "DEFAULT_TRIALS": "protocol",
    "GOAL_READINGS": "protocol",
    "INTEGRATORS": "protocol",
    "MAX_STEPS": "protocol",
    "MAX_TRIALS": "protocol",
    "QUICK_TRIALS": "protocol",
    "TRIAL_CHUNK": "protocol",
    "TRIALS_CHECK_ID": "protocol",
    "Protocol": "protocol",
    "TrialPlan": "protocol",
    "TrialSet": "protocol",
    "draw_trials": "protocol",
    "Row": "rows",
    "default_rows": "rows",
    "sampled_data_row": "rows",
    "saturated_pd": "rows",
    "RowResult": "simulate",
    "RowSummary": "simulate",
    "Trajectory": "simulate",
    "run_plan_rows": "simulate",
    "run_rows": "simulate",
    "trajectory": "simulate",
    "_generic_step": "simulate",
    "_min_h": "simulate",
    "INTERVENTION_READINGS": "statistics",
    "MeanSummary": "statistics",
    "RateSummary": "statistics",
    "mean_intervention": "statistics",
    "rate": "statistics",
    "wilson_interval": "statistics",
    "run_study": "study",
}


def __getattr__(name: str) -> Any:
    mod = _WHERE.get(name)
    if mod is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{mod}"), name)
    globals()[name] = value  # the next access is a plain attribute
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_WHERE))


__all__ = [
    "Attribution",
    "CAUSES",
    "COLLISIONS",
    "CONTINUOUS_BAND",
    "ContinuousRun",
    "DEFAULT_TRIALS",
    "Experiment",
    "FieldExperiment",
    "GOAL_READINGS",
    "INTEGRATORS",
    "INTERVENTION_READINGS",
    "IVP_OPTIONS",
    "MAX_STEPS",
    "MAX_TRIALS",
    "MeanSummary",
    "PAPER",
    "Protocol",
    "QUICK_TRIALS",
    "RateSummary",
    "ReadingResult",
    "Row",
    "RowResult",
    "RowSummary",
    "SHOWCASE",
    "Showcase",
    "TRIALS_CHECK_ID",
    "TRIAL_CHUNK",
    "Trajectory",
    "TrialPlan",
    "TrialSet",
    "attribute",
    "check_field_trials",
    "default_field_rows",
    "default_rows",
    "draw_field_trials",
    "draw_trials",
    "experiment_json",
    "mean_intervention",
    "plot_field",
    "plot_figures",
    "protocol_variants",
    "random_field",
    "rate",
    "run_experiment",
    "run_field_study",
    "run_plan_rows",
    "run_readings",
    "run_rows",
    "run_study",
    "sampled_data_row",
    "saturated_pd",
    "second_order_margin",
    "showcase",
    "simulate_continuous",
    "summary_text",
    "trajectory",
    "wilson_interval",
    "write_csv",
]
