"""The layer rules are an import-linter contract (pyproject.toml): kept here, broken by a reversed arrow."""

from __future__ import annotations

import pkgutil
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

import mvp_tr
from tests import ROOT

PACKAGES = ("mvp_tr", "encoders", "tasks", "recipes")
LINT = Path(sys.executable).with_name("lint-imports")
pytestmark = pytest.mark.skipif(not LINT.exists(), reason="import-linter is not installed (pip install -e '.[dev]')")


def _contracts() -> dict:
    return {c["id"]: c for c in tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"]}


def _lint(root: Path) -> subprocess.CompletedProcess:
    return subprocess.run([str(LINT), "--no-cache", str(root / "pyproject.toml")], cwd=root, capture_output=True,
                          text=True, timeout=120, env={"PYTHONPATH": str(root), "PATH": str(LINT.parent)})


def _copy_tree(tmp_path: Path) -> Path:
    for package in PACKAGES:
        shutil.copytree(ROOT / package, tmp_path / package, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    return tmp_path


def test_the_project_keeps_every_layer_contract():
    out = _lint(ROOT)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-2000:]
    assert "3 kept, 0 broken" in out.stdout


def test_the_base_contracts_name_every_module_of_mvp_tr_but_core():
    """A new module of mvp_tr is forbidden to encoders, tasks and the base until listed otherwise."""
    modules = {f"mvp_tr.{m.name}" for m in pkgutil.iter_modules(mvp_tr.__path__)} - {"mvp_tr.core"}
    contracts = _contracts()
    assert modules <= set(contracts["base"]["forbidden_modules"])
    assert modules <= set(contracts["core"]["forbidden_modules"])


@pytest.mark.parametrize("module, line, contract", [
    ("tasks/safety.py", "import mvp_tr.pipeline", "encoders and tasks use only mvp_tr.core of mvp_tr"),
    ("encoders/base.py", "import recipes", "recipes -> mvp_tr -> encoders | tasks"),
    ("mvp_tr/core/keys.py", "import encoders", "mvp_tr.core imports nothing else of ours"),
    ("encoders/base.py", "import tasks", "recipes -> mvp_tr -> encoders | tasks"),
])
def test_a_reversed_arrow_breaks_its_contract(tmp_path, module, line, contract):
    root = _copy_tree(tmp_path)
    path = root / module
    path.write_text(path.read_text() + f"\n{line}  # a wrong arrow\n")
    out = _lint(root)
    assert out.returncode != 0
    assert f"{contract} BROKEN" in out.stdout, out.stdout[-3000:]
