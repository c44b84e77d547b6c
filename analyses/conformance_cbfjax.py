"""The paper's scenario written with cbfjax (a JAX CBF library), wrapped for `cbfverify check`.

cbfjax is not a dependency of cbfverify: this module is a recipe of docs/conformance.md, used by
tests/test_conformance_recipes.py behind a skip when cbfjax is missing (`pip install cbfjax`).

The scenario is written as cbfjax's README writes its own: the built-in
``DoubleIntegratorDynamics`` (state ``[x, y, vx, vy]``, control ``[ax, ay]``), a relative-degree-2
``Barrier`` ``h = |p - p_o|^2 - r^2`` (5) with one class-K gain ``alphas=(lam,)``, and a
min-intervention filter with ``alpha = lambda h: lam * h``. cbfjax's HOCBF series is
``psi_1 = hdot + alpha_1(h)`` and the constraint ``d/dt psi_1 >= -alpha(psi_1)``; with both gains
``lam`` this is ``hdd + 2 lam hd + lam^2 h >= 0``, the ECBF (10)-(12) of Table I (``lam = 1``).
Where cbfjax's formulation differs from the paper's, and the `cbfverify check` options that match:

* ``cbfjax_cf`` -- ``MinIntervCFSafeControl`` at its defaults, cbfjax's closed-form filter:
  ``u = u_d + Lg * relu(-omega) / (|Lg|^2 + psi_1^2 / slack_gain)``, ``slack_gain = 1e24``.
  No saturation (13), no input limit at all, no safeguard (16); the slack term in the denominator
  is a relaxation that acts like a soft safeguard where ``|Lg|^2 = |A|^2`` is below about
  ``psi_1^2 * 1e-24``. The matching reference is the exact QP (15) with the saturation made
  irrelevant: ``--problem qp --u-max 1e300``.
* ``cbfjax_qp_box`` -- ``MinIntervInputConstQPSafeControl`` with hard constraints
  (``slacked=False``) and box limits ``|u_x|, |u_y| <= 2`` (what cbfjax's input-constrained QP
  offers), solved by qpax, cbfjax's default backend. cbfjax calls qpax with its default
  ``solver_tol = 1e-5`` and has no parameter to change it. Target ``u_d``, no saturation, no
  safeguard: ``--problem qp --input-box 2 2 --solver-tolerance 1e-5``.
* ``cbfjax_qp_box_slacked`` -- the same with the slacked QP of cbfjax's README example
  (``slacked=True, slack_gain=200``): the ECBF row becomes ``... + s * psi_1 >= 0`` with ``s``
  penalised by ``slack_gain / 4 * s^2``, a relaxation, so another problem than (15).

The nominal command enters as cbfjax's documented "already-stateful" desired control
(``desired_control(x, state) -> (u, state)`` with ``desired_control_init_state``): the state is
``u_nom`` itself, so one compiled ``jax.vmap`` of ``optimal_control(x, u_nom)`` serves every batch.
"""

from __future__ import annotations

import os

# cbfjax computes in float64 ("64-bit precision by default"); make sure JAX does, on the CPU,
# before jax loads.
os.environ.setdefault("JAX_ENABLE_X64", "1")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

from collections.abc import Callable  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
from numpy.typing import NDArray  # noqa: E402

LAM, U_BOX, CENTER, RADIUS = 1.0, 2.0, (0.0, 0.0), 1.0  # Table I; the box of the libraries' QPs

Batch = Callable[[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]], NDArray[np.float64]]


def make_controller(kind: str):  # type: ignore[no-untyped-def]
    """The cbfjax safety filter of this scenario: ``"cf"``, ``"qp_box"`` or ``"qp_box_slacked"``.

    Returns the cbfjax controller itself (an ``equinox`` module with ``optimal_control(x, state)``).
    """
    import jax
    import jax.numpy as jnp

    # Also where jax was imported before this module set JAX_ENABLE_X64 (in a test session, say).
    jax.config.update("jax_enable_x64", True)
    import cbfjax

    dyn = cbfjax.DoubleIntegratorDynamics()
    c = jnp.array(CENTER)
    barrier = cbfjax.Barrier(barrier_func=lambda x: jnp.sum((x[:2] - c) ** 2) - RADIUS**2,  # eq. (5)
                             dynamics=dyn, rel_deg=2, alphas=(LAM,))
    common: dict[str, Any] = dict(action_dim=2, alpha=lambda h: LAM * h, dynamics=dyn, barrier=barrier,
                  desired_control=lambda x, u_d: (u_d, u_d), desired_control_init_state=lambda: jnp.zeros(2))
    if kind == "cf":
        return cbfjax.MinIntervCFSafeControl(**common)
    if kind in ("qp_box", "qp_box_slacked"):
        params = {"slacked": kind == "qp_box_slacked", "slack_gain": 200.0, "qp_solver": "qpax"}
        # mypy reads equinox's dataclass fields, not cbfjax's own __init__ (which takes these).
        return cbfjax.MinIntervInputConstQPSafeControl(  # type: ignore[call-arg]
            **common, control_low=(-U_BOX, -U_BOX), control_high=(U_BOX, U_BOX), params=params)
    raise ValueError(f"kind={kind!r} must be 'cf', 'qp_box' or 'qp_box_slacked'")


def make_filter(kind: str) -> Batch:
    """``fn(p, v, u_nom) -> u`` on arrays ``(N, 2)`` for ``cbfverify check``: one vmapped call per batch."""
    import jax
    import jax.numpy as jnp

    ctrl = make_controller(kind)
    batched = jax.jit(jax.vmap(lambda x, u: ctrl.optimal_control(x, u)[0]))

    def f(p: NDArray[np.float64], v: NDArray[np.float64], u_nom: NDArray[np.float64]) -> NDArray[np.float64]:
        n = p.shape[0]
        # jit compiles once per batch shape (a QP filter: ~2 s each); padding to the next power of
        # two with copies of the first state keeps the shapes few. vmap maps each state alone, so
        # the padding does not touch the other answers.
        m = 1 << max(n - 1, 0).bit_length()
        x = np.concatenate([p, v], axis=1)
        x, u = (np.concatenate([a, np.repeat(a[:1], m - n, axis=0)]) for a in (x, u_nom))
        return np.array(batched(jnp.asarray(x), jnp.asarray(u)), dtype=np.float64)[:n]

    return f


_cache: dict[str, Batch] = {}


def _cached(kind: str) -> Batch:
    if kind not in _cache:
        _cache[kind] = make_filter(kind)
    return _cache[kind]


def cbfjax_cf(p: NDArray[np.float64], v: NDArray[np.float64], u_nom: NDArray[np.float64]) -> NDArray[np.float64]:
    """cbfjax's closed-form ``MinIntervCFSafeControl`` at its defaults (``slack_gain = 1e24``)."""
    return _cached("cf")(p, v, u_nom)


def cbfjax_qp_box(p: NDArray[np.float64], v: NDArray[np.float64], u_nom: NDArray[np.float64]) -> NDArray[np.float64]:
    """cbfjax's ``MinIntervInputConstQPSafeControl``, hard constraints, box 2, qpax (tol 1e-5)."""
    return _cached("qp_box")(p, v, u_nom)


def cbfjax_qp_box_slacked(p: NDArray[np.float64], v: NDArray[np.float64],
                          u_nom: NDArray[np.float64]) -> NDArray[np.float64]:
    """The same QP slacked as in cbfjax's README (``slacked=True, slack_gain=200``)."""
    return _cached("qp_box_slacked")(p, v, u_nom)
