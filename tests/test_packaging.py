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
