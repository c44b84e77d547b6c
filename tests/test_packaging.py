"""Packaging: proofs/ installs as cbfverify.proofs, never as a top-level ``proofs``; every subpackage is listed."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _pyproject() -> dict:  # type: ignore[type-arg]
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_cbfverify_proofs_is_importable_and_runnable(tmp_path: Path) -> None:
    spec = importlib.util.find_spec("cbfverify.proofs.model")
    assert spec is not None and spec.origin is not None
    assert Path(spec.origin).resolve() == (ROOT / "proofs" / "model.py").resolve()
    # From a folder that is not the repository: the installed mapping, not the cwd, finds it.
    done = subprocess.run([sys.executable, "-m", "cbfverify.proofs.cost"], cwd=tmp_path, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "claim-bounded-flops" in done.stdout
    top = subprocess.run([sys.executable, "-c", "import proofs"], cwd=tmp_path, capture_output=True, text=True)
    assert top.returncode != 0 and "No module named 'proofs'" in top.stderr


def test_every_subpackage_is_listed_in_pyproject() -> None:
    # find cannot see the mapped proofs/ folder, so the list is explicit; a new subpackage
    # of cbfverify left out of it would be missing from the wheel.
    listed = set(_pyproject()["tool"]["setuptools"]["packages"])
    inits = (ROOT / "cbfverify").rglob("__init__.py")
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in inits if "__pycache__" not in p.parts}
    assert found | {"cbfverify.proofs"} == listed
    assert _pyproject()["tool"]["setuptools"]["package-dir"] == {"cbfverify.proofs": "proofs"}


def test_editable_install_maps_no_top_level_proofs() -> None:
    finders = [m for name, m in sys.modules.items()
               if name.startswith("__editable___cbfverify") and hasattr(m, "MAPPING")]
    if not finders:
        pytest.skip("cbfverify is not installed in editable mode here")
    mapping = finders[0].MAPPING
    assert "proofs" not in mapping and Path(mapping["cbfverify.proofs"]).resolve() == (ROOT / "proofs").resolve()


@pytest.mark.slow
def test_wheel_holds_cbfverify_proofs_and_no_top_level_proofs(tmp_path: Path) -> None:
    # Build from a copy of the tracked files, so that the build leaves nothing in the worktree.
    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    src = tmp_path / "src"
    for f in files:
        if (ROOT / f).is_file():
            (src / f).parent.mkdir(parents=True, exist_ok=True)
            (src / f).write_bytes((ROOT / f).read_bytes())
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path / "dist"), str(src)],
                   check=True, capture_output=True, timeout=600)
    (wheel,) = (tmp_path / "dist").glob("cbfverify-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "cbfverify/proofs/model.py" in names and "cbfverify/proofs/__init__.py" in names
    assert not [n for n in names if n.startswith("proofs/")]
    tops = {n.split("/")[0] for n in names}
    assert tops == {"cbfverify", next(t for t in tops if t.endswith(".dist-info"))}


def test_a_read_only_package_directory_is_never_written(tmp_path: Path) -> None:
    # cbfverify installed where its user cannot write (a system site-packages, a read-only
    # image): its compiled kernels must go to the cache root (cbfverify._cache), never next to
    # the sources, and the answers must not change. The copy is made read-only; as root that
    # stops nothing, so the assertion is that no file in it appears or changes. The
    # interpreter's own bytecode is switched off: writing __pycache__ is Python's behaviour
    # (skipped silently where it cannot write), not cbfverify's.
    import os
    import shutil
    import stat

    files = subprocess.run(["git", "ls-files", "cbfverify"], cwd=ROOT, capture_output=True, text=True,
                           check=True).stdout.split()
    pkg = tmp_path / "site"
    for f in files:
        if (ROOT / f).is_file():
            (pkg / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / f, pkg / f)
    if not (pkg / "cbfverify" / "_version.py").exists():  # generated at install time, if untracked
        shutil.copy2(ROOT / "cbfverify" / "_version.py", pkg / "cbfverify" / "_version.py")
    tree = [pkg, *pkg.rglob("*")]
    for p in tree:
        p.chmod(p.stat().st_mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))
    before = {p: p.stat().st_mtime_ns for p in tree}
    code = (
        "import json, numpy as np, cbfverify\n"
        "from cbfverify import multi, safety_filter\n"
        "p = np.array([[-1.0, 0.2], [0.5, -0.7], [0.05, 0.4]])\n"
        "v = np.array([[0.4, 0.1], [-0.2, 0.3], [0.0, -0.6]])\n"
        "u = np.array([[1.0, 0.0], [0.3, 0.9], [-2.5, 0.7]])\n"
        "obs = [multi.Obstacle((0.5, 0.5), 0.3), multi.Obstacle((-0.4, 0.6), 0.2)]\n"
        "out = {'file': cbfverify.__file__, 'sf': safety_filter(p, v, u).tolist(),\n"
        "       'mf': multi.multi_filter(p, v, u, obs).u.tolist()}\n"
        "from cbfverify import _cache\n"
        "print(json.dumps({**out, 'cache': _cache.build_info()}))\n")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.update(PYTHONPATH=str(pkg), PYTHONDONTWRITEBYTECODE="1")
    try:
        done = subprocess.run([sys.executable, "-W", "error::UserWarning", "-c", code], cwd=tmp_path, env=env,
                              capture_output=True, text=True, timeout=600)
        after = {p: p.stat().st_mtime_ns for p in [pkg, *pkg.rglob("*")]}
    finally:
        for p in tree:  # writable again, so that pytest can remove tmp_path
            p.chmod(p.stat().st_mode | stat.S_IWUSR)
    assert done.returncode == 0, done.stderr
    import json

    import numpy as np

    from cbfverify import multi, safety_filter

    out = json.loads(done.stdout)
    assert Path(out["file"]).resolve() == (pkg / "cbfverify" / "__init__.py").resolve()
    # The kernels' cache: the user's cache root (not private: the root was usable), outside the copy.
    cache = out["cache"]
    assert not cache["private"] and cache["problem"] is None and cache["canary_passed"]
    assert Path(cache["cache_dir"]).is_dir() and pkg.resolve() not in Path(cache["cache_dir"]).resolve().parents
    assert sorted(map(str, set(after) - set(before))) == []
    assert [str(p) for p in before if after.get(p) != before[p]] == []
    ps = np.array([[-1.0, 0.2], [0.5, -0.7], [0.05, 0.4]])
    vs = np.array([[0.4, 0.1], [-0.2, 0.3], [0.0, -0.6]])
    us = np.array([[1.0, 0.0], [0.3, 0.9], [-2.5, 0.7]])
    obs = [multi.Obstacle((0.5, 0.5), 0.3), multi.Obstacle((-0.4, 0.6), 0.2)]
    assert out["sf"] == safety_filter(ps, vs, us).tolist()
    assert out["mf"] == multi.multi_filter(ps, vs, us, obs).u.tolist()


#: The design card's top level, and the repository's own files: anything else tracked at the root
#: is a stray output (two Monte Carlo JSON files were once committed there by accident).
_ROOT_ENTRIES = {".ci", ".gitignore", "CHANGELOG.md", "README.md", "analyses", "benchmarks", "cbfverify",
                 "docs", "proofs", "pyproject.toml", "tests"}


def test_the_repository_root_tracks_only_the_design_cards_entries() -> None:
    try:
        out = subprocess.run(["git", "-C", str(ROOT), "ls-files"], capture_output=True, text=True, check=True,
                             timeout=60).stdout
    except (OSError, subprocess.SubprocessError):
        pytest.skip("not a git checkout (an sdist or an installed copy)")
    top = {line.split("/", 1)[0] for line in out.splitlines() if line}
    assert top <= _ROOT_ENTRIES, f"stray files at the repository root: {sorted(top - _ROOT_ENTRIES)}"
