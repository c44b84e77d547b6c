"""The paper's scenario written with cbfpy (a JAX CBF library), wrapped for `cbfverify check`.

cbfpy is not a dependency of cbfverify: this module is a recipe of docs/conformance.md, used by
tests/test_conformance_recipes.py behind a skip when cbfpy is missing (`pip install cbfpy`).

cbfpy turns a relative-degree-2 barrier h into h_rd1 = hdot + alpha_2(h) and imposes
d/dt h_rd1 >= -alpha(h_rd1); with its default alpha(x) = x and alpha_2(h) = h this is
hdd + 2 hd + h >= 0, the ECBF (10) with lam = 1 (Table I). It solves min |u - u_des|^2 under that
constraint and box control limits, with no saturation pre-filter and no safeguard: check it with
`--problem qp --input-box 2 2`.
"""

from __future__ import annotations

import os

# cbfpy's README: float64 and a single CPU thread for precision and speed; set before jax loads.
os.environ.setdefault("JAX_ENABLE_X64", "1")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import numpy as np  # noqa: E402

U_BOX = 2.0
RADIUS = 1.0


def _make(relax_qp: bool, solver_tol: float):  # type: ignore[no-untyped-def]
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # cbfpy's advice on XLA flags at import time
        import jax
        import jax.numpy as jnp
        from cbfpy import CBF, CBFConfig

        # Also where jax was imported before this module set JAX_ENABLE_X64 (in a test session, say).
        jax.config.update("jax_enable_x64", True)

    class PointRobotConfig(CBFConfig):  # the way cbfpy's own point-robot demos are written
        def __init__(self) -> None:
            super().__init__(n=4, m=2, u_min=[-U_BOX, -U_BOX], u_max=[U_BOX, U_BOX], relax_qp=relax_qp,
                             solver_tol=solver_tol)

        def f(self, z, *args, **kwargs):  # type: ignore[no-untyped-def]
            return jnp.concatenate([z[2:], jnp.zeros(2)])

        def g(self, z, *args, **kwargs):  # type: ignore[no-untyped-def]
            return jnp.vstack([jnp.zeros((2, 2)), jnp.eye(2)])

        def h_2(self, z, *args, **kwargs):  # type: ignore[no-untyped-def]
            return jnp.array([z[0] ** 2 + z[1] ** 2 - RADIUS**2])  # obstacle at the origin, eq. (5)

    cbf = CBF.from_config(PointRobotConfig())

    def f(p: np.ndarray, v: np.ndarray, u_nom: np.ndarray) -> np.ndarray:
        out = np.empty_like(u_nom)
        for i in range(p.shape[0]):
            z = jnp.array([p[i, 0], p[i, 1], v[i, 0], v[i, 1]])
            out[i] = np.asarray(cbf.safety_filter(z, jnp.asarray(u_nom[i])))
        return out

    return f


_cache: dict[str, object] = {}


def cbfpy_default(p: np.ndarray, v: np.ndarray, u_nom: np.ndarray) -> np.ndarray:
    """cbfpy at its defaults: relaxed QP (slack penalty 1e3), solver_tol 1e-3."""
    if "default" not in _cache:
        _cache["default"] = _make(True, 1e-3)
    return _cache["default"](p, v, u_nom)  # type: ignore[operator]


def cbfpy_hard(p: np.ndarray, v: np.ndarray, u_nom: np.ndarray) -> np.ndarray:
    """cbfpy with hard constraints (relax_qp=False) and solver_tol 1e-8."""
    if "hard" not in _cache:
        _cache["hard"] = _make(False, 1e-8)
    return _cache["hard"](p, v, u_nom)  # type: ignore[operator]
