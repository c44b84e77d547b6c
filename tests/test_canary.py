"""The canary at first use of every compiled entry point beyond the batch kernels (issue 20, item 2).

Each family of entry points (the Monte Carlo loop, the intersample minimum and enclosure,
the several-obstacle rows and selection, the conformance bounds, the sweep kernels) is shown
to catch a compiled kernel that disagrees with its Python source: a dispatcher compiled from
a mutated copy of the kernel's source, whose ``py_func`` is the true source, exactly as a
stale cached object file would be. And every numba dispatcher of the package, found at run
time, is a canaried entry point, compiled into one, or exempted with a reason.
"""

from __future__ import annotations

import importlib
import inspect
import pkgutil
import re
import textwrap
from typing import Any

import numba
import numpy as np
import pytest
from numba.core.dispatcher import Dispatcher

import cbfverify
from cbfverify import _canary
from cbfverify.errors import CacheWarning, VerificationError


def _all_dispatchers() -> list[Any]:
    """Every module-level numba dispatcher of every cbfverify module (imported now)."""
    found: dict[int, Any] = {}
    for info in pkgutil.walk_packages(cbfverify.__path__, "cbfverify."):
        if info.name.endswith("__main__"):
            continue  # running it would parse this process's argv
        module = importlib.import_module(info.name)
        for value in vars(module).values():
            if isinstance(value, Dispatcher):
                found[id(value)] = value
    return list(found.values())


def test_every_dispatcher_is_canaried_compiled_into_a_canaried_one_or_exempt():
    dispatchers = _all_dispatchers()
    kinds = _canary.classify(dispatchers)
    assert kinds["uncovered"] == [], f"compiled kernels no canary checks: {kinds['uncovered']}"
    # The walk found the entry points named in the issue, and every exemption names a real kernel.
    assert {"cbfverify.montecarlo.kernels._advance", "cbfverify.intersample._min_batch",
            "cbfverify._multi_kernels.multi_rows", "cbfverify.multi._select_kernel"} <= set(kinds["entry"])
    assert set(_canary.EXEMPT) <= set(kinds["exempt"]), "a stale exemption"
    assert all(len(reason) > 40 for reason in _canary.EXEMPT.values())


def test_a_new_kernel_would_not_escape(monkeypatch):
    # A dispatcher nobody canaries, as a new module-level kernel would be: reported uncovered.
    new = numba.njit(lambda x: x + 1.0)
    assert _canary.classify([new])["uncovered"]


def test_every_family_passes_and_compiles_no_new_specialisation():
    for family in _canary.FAMILIES:
        _canary.ensure(family)
    before = {name: len(d.signatures) for name, d in _canary.entry_dispatchers().items() if name in
              _canary.ENTRY_POINTS}
    status = _canary.status()
    assert all(status[name] in ("passed", "recompiled") for name in _canary.ENTRY_POINTS)
    for name in _canary.ENTRY_POINTS:
        _canary._reset_for_tests(name)
        assert _canary.entry_problem(name) is None, name
    after = {name: len(_canary.entry_dispatcher(name).signatures) for name in _canary.ENTRY_POINTS}
    assert after == before  # the canary's argument types are the ones it compiled for, once
    for family in _canary.FAMILIES:
        _canary.ensure(family)


# (family, entry point, mutation of the kernel's source): each mutated line runs on the canary inputs.
MUTATIONS = [
    ("montecarlo", "montecarlo.advance", ("0.5 * ux * dt * dt", "0.25 * ux * dt * dt")),  # the zoh update
    ("montecarlo", "montecarlo.final_sample", ("dx = st[i, 0] - ox", "dx = st[i, 0] - ox + 1e-9")),
    ("intersample.min_h", "intersample.min_batch", ("h_out[i] = _scl(hv, -2 * m, fb, ib)",
                                                    "h_out[i] = _scl(hv, -2 * m + 1, fb, ib)")),  # rescaled path
    ("intersample.min_h", "intersample.sign_unsure", ("sc = qx * qx + qy * qy + r * r",
                                                      "sc = qx * qx + qy * qy + r * r + 1e300")),
    ("intersample.enclose", "intersample.enclose_batch", ("hi_out[i] = _unscale_up(hi, -2 * m, fb, ib)",
                                                          "hi_out[i] = _unscale_up(hi, -2 * m + 1, fb, ib)")),
    ("multi.rows", "multi.single_rows", ("wx = tx + mu * ax", "wx = tx + mu * ax * 1.5")),
    # ~24 s (the largest kernel compiled once more, uncached): under -m slow; the default suite
    # still mutates every other entry point, and fast_rows' canary runs in every test process.
    pytest.param("multi.fast", "multi.fast_rows",
                 ("S[_UR * B + q] = 0.0 if tk else wr", "S[_UR * B + q] = 1e-300 if tk else wr"),
                 marks=pytest.mark.slow),
    ("multi.rows", "multi.saturate_flat", ("out[2 * i + 1] = ty", "out[2 * i + 1] = ty * 1.5")),
    ("multi.fast", "multi.empty_rows", ("found = True", "found = False")),
    ("multi.select", "multi.select_kernel", ("bound[i] = bnd", "bound[i] = 1.5 * bnd")),
    ("conformance", "conformance.bounds_batch", ("a2 = ax * ax + ay * ay", "a2 = ax * ax + ay * ay * 1.5")),
    ("sweeps.theorem", "sweeps.thm_kernel", ("margin[i] = res / scale", "margin[i] = 1.5 * res / scale")),
    ("sweeps.feasibility", "sweeps.feas_kernel", ("rel[i] = m / scale", "rel[i] = -m / scale")),
    ("sampled_data.thm1", "sampled_data.thm1_kernel", ("c = vx + lam * dx", "c = vx + 0.5 * lam * dx")),
    ("sampled_data.project", "sampled_data.project_kernel", ("feas[i] = best >= 0", "feas[i] = best > 0")),
    # Kernels whose outputs are booleans only: each caught at its decision boundary (the boundary probes).
    ("intersample.min_h", "intersample.sign_unsure", ("sc = qx * qx + qy * qy + r * r",
                                                      "sc = qx * qx + qy * qy + 2 * r * r")),
    ("multi.fast", "multi.feasible_rows", ("dres = n2 - um2", "dres = n2 - 1.01 * um2")),
    ("multi.fast", "multi.feasible_rows", ("derr = 2 * u_max * rc", "derr = 3 * u_max * rc")),
]


def _compiled_from_mutated_source(kernel: Any, old: str, new: str, *, count: int = 1,
                                  callees: dict[str, Any] | None = None) -> Any:
    """A dispatcher whose machine code comes from the mutated source, its ``py_func`` the true one.

    ``old`` must occur ``count`` times; ``callees`` rebinds globals of the kernel (a mutated
    kernel it calls), as tests/test_multi_fast.py does.
    """
    source = textwrap.dedent(inspect.getsource(kernel.py_func))
    assert source.count(old) == count, f"mutation {old!r} not found {count} time(s) in {kernel.py_func.__name__}"
    lines = [ln for ln in source.replace(old, new).splitlines() if not ln.startswith("@")]
    env = dict(kernel.py_func.__globals__)
    env.update(callees or {})
    exec("\n".join(lines), env)  # noqa: S102 - the kernel's own source, mutated by this test
    bad = numba.njit(error_model="numpy")(env[kernel.py_func.__name__])
    bad.py_func = kernel.py_func  # what a stale object file is: compiled code older than its source
    return bad


def _values(m):  # type: ignore[no-untyped-def]
    return m.values if hasattr(m, "values") else m  # a pytest.param's arguments


@pytest.mark.parametrize(("family", "name", "mutation"), MUTATIONS,
                         ids=[f"{_values(m)[1]}:{_values(m)[2][1]}" for m in MUTATIONS])
def test_the_canary_refuses_a_compiled_kernel_that_disagrees_with_its_source(monkeypatch, family, name,
                                                                            mutation):
    module_name, attr, _calls = _canary.ENTRY_POINTS[name]
    module = importlib.import_module(module_name)
    good = getattr(module, attr)
    bad = _compiled_from_mutated_source(good, *mutation)
    monkeypatch.setattr(module, attr, bad)
    _canary._reset_for_tests(name)
    recompiled: list = []
    # Recompiling the mutated dispatcher compiles the mutated source again: still wrong, so refused.
    monkeypatch.setattr(_canary, "discard_and_recompile", lambda d: (recompiled.append(d), d.recompile()))
    try:
        with pytest.raises(VerificationError, match=f"{name}.*disagrees with its own Python source"):
            _canary.ensure(family)
        assert recompiled == [bad] and _canary.status()[name] == "failed"
        with pytest.raises(VerificationError):  # and again on every later call
            _canary.ensure(family)
        # A recompilation that restores the true code (a stale cache file replaced): passes, "recompiled".
        _canary._reset_for_tests(name)
        monkeypatch.setattr(_canary, "discard_and_recompile", lambda d: setattr(module, attr, good))
        with pytest.warns(CacheWarning, match=f"{name} disagreed with its own Python source"):
            _canary.ensure(family)
        assert _canary.status()[name] == "recompiled"
    finally:
        _canary._reset_for_tests(name)
        monkeypatch.undo()
    _canary.ensure(family)
    assert _canary.status()[name] == "passed"


def test_the_mutated_line_is_what_the_canary_catches():
    # Control for the test above: the same recompiled-from-source dispatcher *without* the
    # mutation passes, so the failure there is the mutation's, not an artefact of the copy.
    good = _canary.entry_dispatcher("montecarlo.final_sample")
    same = _compiled_from_mutated_source(good, "dx = st[i, 0] - ox", "dx = st[i, 0] - ox")
    for args in _canary.ENTRY_POINTS["montecarlo.final_sample"][2]():
        assert _canary.compare_kernel(same, args) is None


class _Hooked(Exception):
    pass


def test_hooks_run_the_canary_before_the_first_compiled_call(monkeypatch):
    # Each public path calls its family's canary before its kernels: a canary that raises stops
    # the call there (so no kernel needs to run for this test).
    import cbfverify as cv
    from cbfverify import intersample, multi, sampled_data
    from cbfverify.checks import sweeps
    from cbfverify.conformance import reference
    from cbfverify.montecarlo import simulate
    from cbfverify.montecarlo.protocol import Protocol

    def refuse(family: str) -> None:
        raise _Hooked(family)

    monkeypatch.setattr(_canary, "ensure", refuse)
    obstacles = [multi.Obstacle((0.0, 0.0), 1.0), multi.Obstacle((2.5, 0.0), 0.5)]
    p, v, u = np.array([[1.2, 0.1]]), np.array([[0.5, 0.0]]), np.array([[0.0, 0.0]])
    calls = {
        "intersample.min_h": lambda: intersample.min_h([1.5, 0.0], [-1.0, 0.0], [0.0, 0.0], 0.1),
        "intersample.enclose": lambda: intersample.enclose_min_h([1.5, 0.0], [-1.0, 0.0], [0.0, 0.0], 0.1),
        "multi.rows": lambda: multi.multi_feasible([1.2, 0.1], [0.5, 0.0], obstacles[:1]),
        "multi.fast": lambda: multi._fast_then_rows(p, v, u, np.array([[0.0, 0.0], [2.5, 0.0]]), np.array([1.0, 0.5]),
                                                    cv.FilterParams(), np.empty((1, 2)), *(np.empty(1, bool),) * 3,
                                                    np.empty(1), np.empty((1, 2), bool), np.empty(1, bool)),
        "montecarlo": lambda: simulate.trajectory([-2.0, 0.0], [0.0, 0.0], [2.0, 0.1], Protocol(),
                                                  cv.safety_filter),
        "sweeps.feasibility": lambda: sweeps.classify_feasibility(p, v, cv.FilterParams()),
        "conformance": lambda: reference._paper_reference(p, v, u, cv.FilterParams(), qp=False),
        "multi.select": lambda: multi._chunk_eval(p, v, u, np.array([[0.0, 0.0], [2.5, 0.0]]), np.array([1.0, 0.5]),
                                                  cv.FilterParams(), True),
        "sweeps.theorem": lambda: sweeps.classify_residual_fast(p, v, u, u, cv.FilterParams()),
        "sampled_data.thm1": lambda: sampled_data._margin_flat(p, v, cv.FilterParams(), 0.1, "bgp-thm1",
                                                                sampled_data.LipschitzDomain()),
        "sampled_data.project": lambda: sampled_data._project(p, np.zeros((1, 1, 2)), np.zeros((1, 1)),
                                                              np.ones((1, 1)), 2.0),
    }
    for family, call in calls.items():
        with pytest.raises(_Hooked, match=family.replace(".", r"\.")):
            call()
    with pytest.raises(_Hooked, match="multi"):
        multi.multi_filter([1.2, 0.1], [0.5, 0.0], [0.0, 0.0], obstacles)
    assert set(calls) == set(_canary.FAMILIES)


def test_kernel_canary_row_names_every_entry_point_and_refuses_an_uncovered_kernel(monkeypatch):
    from cbfverify import intersample
    from cbfverify.checks import cache as cache_check

    claim = cache_check.canary_claim()
    assert claim.verdict == "confirmed"
    for name in (*_canary.ENTRY_POINTS, *_canary.kernel_names(), "scalar_filter"):
        assert name in claim.evidence and claim.details["entry_points"][name] in ("passed", "recompiled")
    # A new module-level kernel that no canary checks makes the row fail, naming it.
    monkeypatch.setattr(intersample, "_new_kernel", numba.njit(lambda x: x + 1.0), raising=False)
    claim = cache_check.canary_claim()
    assert claim.verdict == "refuted" and "compiled kernels no canary checks" in claim.evidence
    assert claim.counterexample["uncovered"]


# ---- the batch kernels of cbfverify._kernels ----------------------------------------------------------------

# The reviewer's stale kernel: formulas.ecbf_coefficients with 3 lambda for 4 lambda.
ECBF_MUTATION = ("4 * lam * (dx * vx + dy * vy)", "3 * lam * (dx * vx + dy * vy)")

# (batch kernel, its dispatcher in _kernels, mutation of its own source or None, mutation of
# formulas.ecbf_coefficients compiled into it or None).
KERNEL_MUTATIONS = [
    ("feasibility_batch", "_feasibility_batch_nb", None, ECBF_MUTATION),  # decides the 13 states alike
    ("feasibility_batch", "_feasibility_batch_nb", ("err = 16.0 *", "err = 8.0 *"), None),  # the flag's bound
    ("feasibility_batch", "_feasibility_batch_nb", ("m = _margin(math.sqrt(a2), b, u_max)",
                                                    "m = _margin(math.sqrt(a2) * 1.000001, b, u_max)"), None),
    ("ecbf_batch", "_ecbf_batch_nb", None, ECBF_MUTATION),
    ("saturate_batch", "_saturate_batch_nb", ("out[i, 1] = sy", "out[i, 1] = sy * 1.5"), None),
    ("nominal_pd_batch", "_nominal_pd_batch_nb", ("out[i, 0] = ux", "out[i, 0] = ux * 1.5"), None),
    ("filter_batch(strict)", "_filter_batch_strict_nb", ("u_max, ox, oy, r, eps, True)",
                                                         "u_max * 1.5, ox, oy, r, eps, True)"), None),
    ("filter_batch(moderate)", "_filter_batch_moderate_nb", ("u_max, ox, oy, r, eps, False)",
                                                             "u_max * 1.5, ox, oy, r, eps, False)"), None),
]


def _mutated_batch_kernel(attr: str, own: tuple[str, str] | None, ecbf: tuple[str, str] | None) -> Any:
    from cbfverify import _kernels, formulas

    good = getattr(_kernels, attr)
    callees = {}
    if ecbf is not None:
        source = textwrap.dedent(inspect.getsource(formulas.ecbf_coefficients))
        assert source.count(ecbf[0]) == 1
        env = dict(formulas.ecbf_coefficients.__globals__)
        exec(source.replace(*ecbf), env)  # noqa: S102 - the formula's own source, mutated by this test
        callees["_ecbf"] = numba.njit(error_model="numpy")(env["ecbf_coefficients"])
    old, new = own if own is not None else ("n = p.shape[0]", "n = p.shape[0]")
    return _compiled_from_mutated_source(good, old, new, callees=callees)


@pytest.mark.parametrize(("name", "attr", "own", "ecbf"), KERNEL_MUTATIONS,
                         ids=[f"{m[0]}:{(m[2] or m[3])[1]}" for m in KERNEL_MUTATIONS])
def test_the_canary_refuses_a_stale_batch_kernel(monkeypatch, name, attr, own, ecbf):
    from cbfverify import _kernels

    bad = _mutated_batch_kernel(attr, own, ecbf)
    monkeypatch.setattr(_kernels, attr, bad)
    monkeypatch.setattr(_canary, "_ENTRIES", None)  # rebuilt with the stale dispatcher
    monkeypatch.setattr(_canary, "discard_and_recompile", lambda d: d.recompile())  # the mutation again
    _canary._reset_for_tests(name)
    try:
        with pytest.raises(VerificationError, match=rf"{re.escape(name)} disagrees with its own Python source"):
            _canary.kernel_first_use(name)
        assert _canary.status()[name] == "failed"
    finally:
        _canary._reset_for_tests(name)
        monkeypatch.undo()
    _canary._ENTRIES = None
    _canary.kernel_first_use(name)
    assert _canary.status()[name] == "passed"


def test_a_stale_feasibility_kernel_no_longer_answers_wrongly(monkeypatch):
    # The review's reproduction: the stale kernel said True for a state whose exact answer is False.
    from cbfverify import _kernels
    from cbfverify.feasibility import feasibility_exact

    params = cbfverify.FilterParams(u_max=0.5)
    assert not feasibility_exact((-1.5, 0.2), (1.0, 0.3), params)  # b = 2.29 > u_max ||A|| = 1.51
    bad = _mutated_batch_kernel("_feasibility_batch_nb", None, ECBF_MUTATION)
    out, flags = np.zeros(1, np.bool_), np.zeros(1, np.bool_)
    bad(np.array([[-1.5, 0.2]]), np.array([[1.0, 0.3]]), out, flags, 1.0, 0.5, 0.0, 0.0, 1.0)
    assert out[0] and not flags[0]  # what the stale kernel decides
    monkeypatch.setattr(_kernels, "_feasibility_batch_nb", bad)
    monkeypatch.setattr(_kernels, "_PENDING", _kernels._PENDING | {"feasibility_batch"})
    monkeypatch.setattr(_canary, "_ENTRIES", None)
    monkeypatch.setattr(_canary, "discard_and_recompile", lambda d: d.recompile())
    _canary._reset_for_tests("feasibility_batch")
    try:
        with pytest.raises(VerificationError, match="at the boundary of test \\(18\\)"):
            cbfverify.is_feasible([-1.5, 0.2], [1.0, 0.3], params)
    finally:
        _canary._reset_for_tests("feasibility_batch")
        monkeypatch.undo()
    _canary._ENTRIES = None
    # The real kernel's canary again: the restored _PENDING no longer names it, and later tests
    # (tests/test_kernels.py) read its status.
    _canary.kernel_first_use("feasibility_batch")
    assert _canary.status()["feasibility_batch"] == "passed"
    assert not cbfverify.is_feasible([-1.5, 0.2], [1.0, 0.3], params)


def test_boundary_probes_straddle_every_change_of_the_outputs():
    # Three changes along t (at 2, 3 and 5): each is found to adjacent floats; a family with
    # none gives its ends only.
    def decide(t: np.ndarray) -> np.ndarray:
        return np.stack([(t >= 2.0) & (t < 5.0), t >= 3.0], axis=-1) & (np.arange(len(t))[:, None, None] == 0)

    probes = _canary.boundary_probes(decide, np.array([1.0, 1.0]), np.array([8.0, 8.0]))
    assert probes[0].tolist() == [1.0, 8.0, np.nextafter(2.0, 0), 2.0, np.nextafter(3.0, 0), 3.0,
                                  np.nextafter(5.0, 0), 5.0]
    assert set(probes[1].tolist()) == {1.0, 8.0}


def test_every_boolean_probe_family_crosses_its_boundary():
    # The probes are where the true kernels' decisions change: each family's decision differs
    # between its ends, at every parameter set (a family that never crosses would probe nothing).
    from cbfverify import _kernels

    for args in _canary._feasibility_boundary_calls(_kernels._feasibility_batch_nb):
        args = list(args)
        _kernels._feasibility_batch_nb(*args)
        dec = args[2].reshape(-1, 14)
        assert len(dec) >= 2 and (dec[:, 0] != dec[:, 1]).all()
        assert args[3].reshape(-1, 14)[:, 2:8].any(axis=1).all()  # the flagged band is probed too


# ---- a corrupted cache file -----------------------------------------------------------------------------------


def _run_with_cache(cache: Any, code: str) -> Any:
    import json
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if not k.startswith(("NUMBA_", "XDG_CACHE"))}
    env["XDG_CACHE_HOME"] = str(cache)
    script = ("import json, warnings\nwarnings.simplefilter('always')\nimport cbfverify as cv\n"
              "from cbfverify import _cache, _canary\nout = {}\n" + code + "\nout['status'] = _canary.status()\n"
              "out['key'] = _cache.layout().key\nprint(json.dumps(out))\n")
    res = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout.strip().splitlines()[-1]), res.stderr


@pytest.mark.parametrize("suffix", [".nbi", ".nbc"])
@pytest.mark.parametrize("signature", ["canary's", "read-only"])
def test_a_corrupted_cache_file_is_discarded_and_recompiled(tmp_path, suffix, signature):
    # A private copy of this process's cache (the same key: no cold compilation), with the
    # moderate filter kernel's index or every data file overwritten by random bytes.
    import shutil

    from cbfverify import _cache

    lay = _cache.layout()
    if lay.key_dir is None or lay.private:
        pytest.skip("no shared disk cache to copy")
    cbfverify.safety_filter([-1.5, 0.2], [1.0, 0.3], [0.3, 0.0])  # the kernel is in the cache
    root = tmp_path / "cache" / "cbfverify" / lay.key
    shutil.copytree(lay.key_dir, root)
    files = sorted(root.rglob(f"_kernels._filter_batch_moderate_nb-*{suffix}"))
    assert files
    rng = np.random.default_rng(4)
    for f in files:
        f.write_bytes(rng.bytes(100))
    code = "out['u'] = cv.safety_filter([-1.5, 0.2], [1.0, 0.3], [0.3, 0.0]).tolist()"
    if signature == "read-only":
        # After the canary: another signature's data file (read-only arrays), read by this call only.
        code = ("cv.safety_filter([-1.5, 0.2], [1.0, 0.3], [0.3, 0.0])\n"
                "from cbfverify import _kernels\nimport numpy as np\n"
                "a = np.array([[-1.5, 0.2]]); b = np.array([[1.0, 0.3]]); c = np.array([[0.3, 0.0]])\n"
                "for x in (a, b, c): x.setflags(write=False)\n"
                "o = np.empty((1, 2)); f = np.empty(1, np.bool_)\n"
                "_kernels._filter_batch_moderate_nb(a, b, c, o, f, 1.0, 2.0, 0.0, 0.0, 1.0, 1e-10)\n" + code)
    want = cbfverify.safety_filter([-1.5, 0.2], [1.0, 0.3], [0.3, 0.0]).tolist()
    out, err = _run_with_cache(tmp_path / "cache", code)
    assert out["key"] == lay.key  # it read the corrupted copy (the sources did not change meanwhile)
    # The damaged file is a miss (compiled again, rewritten): the canary then passes.
    assert out["u"] == want and out["status"]["filter_batch(moderate)"] in ("passed", "recompiled")
    assert err.count("CacheWarning") == 1 and "cache file is damaged" in err
    # The recompiled kernel was written back: the next process loads it and passes.
    out, err = _run_with_cache(tmp_path / "cache", code)
    assert out["u"] == want and out["status"]["filter_batch(moderate)"] == "passed" and "CacheWarning" not in err


def test_a_check_that_raises_is_recompiled_once_then_refused_with_its_cause():
    calls = {"recompile": 0}

    def recompile() -> None:
        calls["recompile"] += 1

    def corrupt_then_fine() -> str | None:
        if calls["recompile"] == 0:
            raise EOFError("Ran out of input")  # what a truncated cache file raises
        return None

    try:
        with pytest.warns(CacheWarning, match="test-raises-once could not be loaded or run.*EOFError"):
            _canary.first_use("test-raises-once", corrupt_then_fine, recompile)
        assert _canary.status()["test-raises-once"] == "recompiled" and calls["recompile"] == 1

        def always() -> str | None:
            raise ValueError("unsupported pickle protocol: 56")

        with pytest.raises(VerificationError, match="test-raises-always still fails.*ValueError") as info:
            _canary.first_use("test-raises-always", always, recompile)
        assert isinstance(info.value.__cause__, ValueError) and calls["recompile"] == 2
        with pytest.raises(VerificationError) as info:  # and on every later call, with its cause
            _canary.first_use("test-raises-always", always, recompile)
        assert isinstance(info.value.__cause__, ValueError) and calls["recompile"] == 2

        def oom() -> str | None:
            raise MemoryError

        with pytest.raises(MemoryError):  # not a property of the cache: not retried
            _canary.first_use("test-oom", oom, recompile)
        assert calls["recompile"] == 2
    finally:
        for name in ("test-raises-once", "test-raises-always", "test-oom"):
            _canary._reset_for_tests(name)


# ---- extreme parameters -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("prm", [dict(lam=1e300, obstacle_radius=1e300), dict(u_max=1e300, obstacle_radius=1e300),
                                 dict(lam=1e200, u_max=1e300, obstacle_center=(1e308, -1e308))])
def test_extreme_parameters_leak_no_warning_and_probe_finite_states(prm):
    import warnings

    params = cbfverify.FilterParams(**prm)
    ox, oy = params.obstacle_center
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        arrays = _canary.filter_arrays(params.lam, params.u_max, ox, oy, params.obstacle_radius)
        assert all(np.isfinite(a).all() for a in arrays)  # every state is compared, none skipped
        assert np.signbit(arrays[0]).any() or ox != 0.0  # the signed zero survives
        fn = cbfverify.scalar_filter(params)
        assert _canary.scalar_problem(fn, params) is None


# One-operator mutants of cbfverify/_multi_fast.py's kernels: each listed operator of a code line
# (after the module's helpers begin) changed in turn; interpreted (numba.njit as the identity), so
# that hundreds run in seconds: a canary compares a kernel with its interpretation, and a mutant
# interpretation differs from the compiled kernel exactly where a stale compiled kernel would.
_OPS = ((" + ", " - "), (" - ", " + "), (" * ", " / "), (" < ", " <= "), (" <= ", " < "), (" > ", " >= "),
        (" >= ", " > "), (" and ", " or "), (" or ", " and "), (" & ", " | "), (" | ", " & "), ("== 1.0", "!= 1.0"),
        (" == ", " != "), ("1.0 if", "0.0 if"), ("[j]", "[0]"))


def _fast_rows_mutants() -> list[Any]:
    import types

    from cbfverify import _multi_fast

    src = inspect.getsource(_multi_fast)
    lines = src.split("\n")
    first = next(i for i, ln in enumerate(lines) if ln.startswith("def _inline("))
    real = numba.njit

    def ident(*a: Any, **k: Any) -> Any:
        return a[0] if a and callable(a[0]) else (lambda f: f)

    out = []
    in_doc = False
    for li in range(first, len(lines)):
        s = lines[li].strip()
        if s.count('"""') == 1:
            in_doc = not in_doc
            continue
        if in_doc or '"""' in s or not s or s.startswith(("#", "@", "def ")):
            continue
        code = lines[li].split("#")[0]
        for a, b in _OPS:
            k = code.find(a)
            if k < 0:
                continue
            text = "\n".join([*lines[:li], lines[li][:k] + b + lines[li][k + len(a):], *lines[li + 1:]])
            mod = types.ModuleType("mutant")
            numba.njit = ident  # type: ignore[assignment]
            try:
                exec(compile(text, "mutant.py", "exec"), mod.__dict__)  # noqa: S102 - our own source, mutated
            except Exception:  # noqa: BLE001 - a mutant that does not even define its functions
                continue
            finally:
                numba.njit = real  # type: ignore[assignment]
            out.append(mod.fast_rows)
    return out


def _detected_by(fn: Any, call: tuple[Any, ...]) -> set[int]:
    """The states (rows) of ``call`` on which ``fn`` differs from the compiled fast_rows (or raises)."""
    from cbfverify import _multi_fast

    n = len(call[0])
    bad = set()
    for i in range(n):
        row = [x[i:i + 1].copy() if isinstance(x, np.ndarray) and j not in (3, 4) else
               (x.copy() if isinstance(x, np.ndarray) else x) for j, x in enumerate(call)]
        ref = [x.copy() if isinstance(x, np.ndarray) else x for x in row]
        want = _multi_fast.fast_rows(*ref)
        try:
            with np.errstate(all="ignore"):
                got = fn(*row)
        except Exception:  # noqa: BLE001 - a mutant that raises is caught by the canary too
            bad.add(i)
            continue
        if got != want or any(a.tobytes() != b.tobytes() for a, b in zip(row[16:], ref[16:], strict=True)):
            bad.add(i)
    return bad


@pytest.mark.slow  # ~30 s: 295 mutants on 48 + 10 states, interpreted
def test_the_fast_rows_canary_states_detect_every_mutant_the_whole_scene_detects() -> None:
    # _canary.FAST_ROWS_STATES: 10 of the 48 four-obstacle states. Every mutant that the 48 detect
    # and the two-obstacle calls do not is detected by the 10, by two of them where two of the 48 do.
    calls = _canary._fast_rows_calls()  # two (depth 3), four (3), four without w's test (3), two (0), four (2)
    p4, v4, t4, c4, r4 = _canary._four_scene()
    whole = [(p4, v4, t4, c4, r4, *calls[k][5:]) for k in (1, 2, 4)]
    whole = [tuple(np.zeros((48, *x.shape[1:]), x.dtype) if isinstance(x, np.ndarray) and j >= 16 else x
                   for j, x in enumerate(c)) for c in whole]
    mutants = _fast_rows_mutants()
    assert len(mutants) > 250
    sel = set(_canary.FAST_ROWS_STATES)
    unique = 0
    for fn in mutants:
        if any(_detected_by(fn, calls[k]) for k in (0, 3)):
            continue  # the two-obstacle states catch it
        found = set().union(*(_detected_by(fn, c) for c in whole))
        assert len(found & sel) >= min(2, len(found)), (fn, sorted(found))
        unique += len(found) == 1
    assert unique > 0  # some mutants only one state of the 48 detects: the choice of states matters


def test_nans_of_any_sign_or_payload_agree_and_every_other_bit_is_compared() -> None:
    # A review: a kernel and its source that both gave NaN (of different signs) were reported as
    # disagreeing, "compiled nan, Python source nan". IEEE 754 leaves a NaN result's sign and payload open.
    from cbfverify._canary import _bits

    payload = np.array([0x7FF8_0000_DEAD_0001], dtype=np.uint64).view(np.float64)
    assert _bits(np.array([1.0, np.nan])) == _bits(np.array([1.0, -np.nan])) == _bits(np.array([1.0, payload[0]]))
    assert _bits(np.array([0.0])) != _bits(np.array([-0.0]))
    assert _bits(np.array([np.nan])) != _bits(np.array([np.inf]))
    assert _bits(np.array([1.0])) != _bits(np.array([np.nextafter(1.0, 2.0)]))
