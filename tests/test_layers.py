"""The layer rules are an import-linter contract (pyproject.toml): kept here, broken by a reversed arrow."""

from __future__ import annotations

import ast
import pkgutil
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

import mvp_tr
from tests import ROOT

PACKAGES = ("mvp_tr", "encoders", "tasks", "recipes", "benchmarks")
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
    assert "4 kept, 0 broken" in out.stdout


def test_the_base_contracts_name_every_module_of_mvp_tr_but_core():
    """A new module of mvp_tr is forbidden to encoders, tasks and the base until listed otherwise."""
    modules = {f"mvp_tr.{m.name}" for m in pkgutil.iter_modules(mvp_tr.__path__)} - {"mvp_tr.core"}
    contracts = _contracts()
    assert modules <= set(contracts["base"]["forbidden_modules"])
    assert modules <= set(contracts["core"]["forbidden_modules"])


@pytest.mark.parametrize("module, line, contract", [
    ("tasks/safety.py", "import mvp_tr.study.compare", "encoders and tasks use only mvp_tr.core of mvp_tr"),
    ("encoders/base.py", "import recipes", "benchmarks -> recipes -> mvp_tr -> encoders | tasks"),
    ("mvp_tr/core/keys.py", "import encoders", "mvp_tr.core imports nothing else of ours"),
    ("encoders/base.py", "import tasks", "benchmarks -> recipes -> mvp_tr -> encoders | tasks"),
    ("recipes/compare.py", "import benchmarks.encoders", "benchmarks -> recipes -> mvp_tr -> encoders | tasks"),
    # inside mvp_tr: a part reaching up to a workflow, and one stage using its sibling
    ("mvp_tr/stats.py", "import mvp_tr.study.compare", "mvp_tr: workflows -> stages -> records and parts -> core"),
    ("mvp_tr/evaluate.py", "import mvp_tr.bc.train", "mvp_tr: workflows -> stages -> records and parts -> core"),
    ("mvp_tr/deploy/policies.py", "import mvp_tr.study.contenders", "mvp_tr: workflows -> stages -> records and parts -> core"),
])
def test_a_reversed_arrow_breaks_its_contract(tmp_path, module, line, contract):
    root = _copy_tree(tmp_path)
    path = root / module
    path.write_text(path.read_text() + f"\n{line}  # a wrong arrow\n")
    out = _lint(root)
    assert out.returncode != 0
    assert f"{contract} BROKEN" in out.stdout, out.stdout[-3000:]


def _private_imports(root: Path) -> list[str]:
    """``from <ours> import _name`` (or from a ``_module`` of ours), anywhere in the packages."""
    found = []
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text())):
                if not isinstance(node, ast.ImportFrom) or node.module == "__future__":
                    continue
                module = node.module or ""
                if node.level == 0 and module.split(".")[0] not in PACKAGES:
                    continue
                private = [a.name for a in node.names if a.name.startswith("_") and not a.name.startswith("__")]
                private += [p for p in module.split(".") if p.startswith("_") and not p.startswith("__")]
                if private:
                    found.append(f"{path.relative_to(root)}:{node.lineno}: {', '.join(private)}")
    return found


def test_no_file_imports_another_files_private_names():
    assert _private_imports(ROOT) == []


def test_a_private_import_is_found(tmp_path):
    for package in PACKAGES:
        (tmp_path / package).mkdir()
    (tmp_path / "mvp_tr" / "a.py").write_text("from mvp_tr.stats import _helper\nfrom ._storage import x\n")
    assert _private_imports(tmp_path) == ["mvp_tr/a.py:1: _helper", "mvp_tr/a.py:2: _storage"]


def _top_level_names(path: Path) -> set[str]:
    """What a module defines itself: its functions, classes and assigned names (conditional ones too)."""
    names = set()
    for node in ast.parse(path.read_text()).body:
        for n in ast.walk(node) if isinstance(node, (ast.If, ast.Try)) else [node]:
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                names.add(n.name)
            elif isinstance(n, (ast.Assign, ast.AnnAssign)):
                for target in n.targets if isinstance(n, ast.Assign) else [n.target]:
                    names |= {e.id for e in ast.walk(target) if isinstance(e, ast.Name)}
    return names


def _reexported_imports(root: Path) -> list[str]:
    """``from <our module> import name`` where the module (a file, not a package's ``__init__``) does not
    define ``name`` itself: an import through a module that only imported it (a re-export)."""
    found = []
    for package in PACKAGES + ("tests",):
        for path in sorted((root / package).rglob("*.py")):
            parts = path.relative_to(root).with_suffix("").parts
            for node in ast.walk(ast.parse(path.read_text())):
                if not isinstance(node, ast.ImportFrom) or node.module == "__future__":
                    continue
                base = parts[:-1][:len(parts) - node.level] if node.level else ()
                module = ".".join(base + tuple((node.module or "").split(".")) if node.module else base)
                target = root / (module.replace(".", "/") + ".py")
                if module.split(".")[0] not in PACKAGES + ("tests",) or not target.is_file():
                    continue
                for alias in node.names:
                    if alias.name not in _top_level_names(target) and not (target.with_suffix("") / alias.name).exists():
                        found.append(f"{path.relative_to(root)}:{node.lineno}: {alias.name} from {module}")
    return found


def test_every_name_is_imported_from_the_module_that_defines_it():
    """No re-export shims: a name comes from where it is defined (a package's __init__ may gather its API)."""
    assert _reexported_imports(ROOT) == []


def test_a_reexported_import_is_found(tmp_path):
    for package in PACKAGES + ("tests",):
        (tmp_path / package).mkdir()
    (tmp_path / "mvp_tr" / "a.py").write_text("X = 1\n")
    (tmp_path / "mvp_tr" / "b.py").write_text("from mvp_tr.a import X\n")
    (tmp_path / "mvp_tr" / "c.py").write_text("from mvp_tr.b import X\nfrom .a import X as Y\n")
    assert _reexported_imports(tmp_path) == ["mvp_tr/c.py:1: X from mvp_tr.b"]


def import_cycles(imports: dict[str, set[str]]) -> list[list[str]]:
    """The groups of modules that import each other in a ring (strongly connected, more than one module)."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(v):  # Tarjan
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(imports.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            ring = []
            while not ring or ring[-1] != v:
                ring.append(stack.pop())
                on_stack.discard(ring[-1])
            if len(ring) > 1:
                found.append(sorted(ring))

    for v in sorted(imports):
        if v not in index:
            visit(v)
    return found


def test_no_module_of_ours_is_in_an_import_cycle():
    """No cycle, not even through an import inside a function or under TYPE_CHECKING (grimp sees them all)."""
    import grimp

    graph = grimp.build_graph(*PACKAGES, cache_dir=None)
    imports = {m: set(graph.find_modules_directly_imported_by(m)) for m in graph.modules}
    assert import_cycles(imports) == []


def test_an_import_cycle_is_found():
    assert import_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert import_cycles({"a": {"b"}, "b": set()}) == []
