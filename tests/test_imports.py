"""Layer rules (docs/architecture.md, "Layers"), checked on every module of nvsgrasp/, storage/ and tasks/.

Two checks per layer:

* every import in every module's source, parsed with ``ast``: module level or inside a function
  (lazy imports), ``import x``, ``from x import y`` and ``importlib.import_module("x")``;
* what the import system really loads: all of a layer's modules imported in one fresh interpreter,
  then ``sys.modules`` searched for the forbidden top-level packages (this catches what a module
  pulls in through another package).
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: Top-level package -> the top-level packages none of its modules may import.
FORBIDDEN: dict[str, frozenset[str]] = {
    "nvsgrasp": frozenset({"prefect", "storage", "tasks", "flows"}),
    "storage": frozenset({"prefect", "tasks", "flows", "torch"}),
    "tasks": frozenset({"flows"}),
}


def modules_of(package: str, root: Path = ROOT) -> list[tuple[str, Path]]:
    """(dotted module name, file) of every .py file below ``root/package``, sorted."""
    out = []
    for path in sorted((root / package).rglob("*.py")):
        parts = list(path.relative_to(root).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out.append((".".join(parts), path))
    return out


def imported_roots(source: str, module: str) -> dict[str, int]:
    """Top-level package -> first line of every import anywhere in ``source`` (relative imports
    resolve to ``module``'s own top-level package)."""
    found: dict[str, int] = {}

    def add(name: str, line: int) -> None:
        found.setdefault(name.split(".")[0], line)

    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            for alias in node.names:
                add(alias.name, node.lineno)
        elif isinstance(node, ast.ImportFrom):
            add(module if node.level else node.module or "", node.lineno)
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
            func = node.func
            name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", None)
            if name in ("import_module", "__import__") and isinstance(node.args[0].value, str):
                add(node.args[0].value, node.lineno)
    return found


def _forbidden(name: str, forbidden: frozenset[str]) -> bool:
    # Prefect's integrations (prefect_dask, ...) count as Prefect.
    return name in forbidden or ("prefect" in forbidden and name.startswith("prefect_"))


def violations(source: str, module: str) -> list[str]:
    """``line N: imports X`` for every import of ``source`` that the rules of ``module``'s layer forbid."""
    forbidden = FORBIDDEN[module.split(".")[0]]
    return [f"line {line}: imports {name}" for name, line in sorted(imported_roots(source, module).items(),
                                                                     key=lambda kv: kv[1])
            if _forbidden(name, forbidden)]


LAYER_MODULES = [(name, path) for layer in FORBIDDEN for name, path in modules_of(layer)]


def test_every_package_of_every_layer_is_walked():
    names = {name for name, _ in LAYER_MODULES}
    for expected in ("nvsgrasp", "nvsgrasp.config", "nvsgrasp.report", "nvsgrasp.data.graspnet",
                     "nvsgrasp.detect", "nvsgrasp.detect.base", "nvsgrasp.evaluate.coverage", "nvsgrasp.splat.fit",
                     "storage", "storage.codecs", "tasks", "tasks.stages"):
        assert expected in names, expected
    assert len(names) == len(LAYER_MODULES) > 40


@pytest.mark.parametrize(("module", "path"), LAYER_MODULES, ids=[name for name, _ in LAYER_MODULES])
def test_no_module_imports_across_its_layer(module, path):
    assert violations(path.read_text(), module) == [], f"{path.relative_to(ROOT)} breaks the layer rules"


@pytest.mark.parametrize(("module", "source", "expected"), [
    ("nvsgrasp.x", "import prefect", ["line 1: imports prefect"]),
    ("nvsgrasp.x", "import numpy\nfrom storage import codecs", ["line 2: imports storage"]),
    ("nvsgrasp.splat.x", "def f():\n    from tasks.common import run_stage\n", ["line 2: imports tasks"]),
    ("nvsgrasp.x", "class A:\n    def f(self):\n        import flows.cli as c\n", ["line 3: imports flows"]),
    ("nvsgrasp.x", "import importlib\nm = importlib.import_module('storage.codecs')", ["line 2: imports storage"]),
    ("nvsgrasp.x", "from prefect_dask import DaskTaskRunner", ["line 1: imports prefect_dask"]),
    ("storage.x", "def f():\n    import torch\n", ["line 2: imports torch"]),
    ("storage.x", "from prefect import task", ["line 1: imports prefect"]),
    ("tasks.x", "from flows.nvs_grasp import nvs_grasp", ["line 1: imports flows"]),
    ("nvsgrasp.x", "from . import grasps\nfrom .detect import base\nimport numpy, torch", []),
    ("storage.x", "from nvsgrasp.grasps import GraspSet\nfrom .store import ArtifactStore", []),
    ("tasks.x", "import prefect\nfrom storage import codecs\nimport torch", []),
])
def test_violations_are_found(module, source, expected):
    assert violations(source, module) == expected


def test_a_violating_module_in_a_package_fails_the_walk(tmp_path):
    """The walk reaches a module deep in a sub-package, and its lazy import is a violation."""
    (tmp_path / "nvsgrasp" / "deep" / "er").mkdir(parents=True)
    (tmp_path / "nvsgrasp" / "__init__.py").write_text("")
    (tmp_path / "nvsgrasp" / "deep" / "er" / "bad.py").write_text(
        '"""ok"""\nimport numpy as np\n\n\ndef save(x):\n    from storage import codecs\n    return codecs\n')
    found = {name: violations(path.read_text(), name) for name, path in modules_of("nvsgrasp", tmp_path)}
    assert found == {"nvsgrasp": [], "nvsgrasp.deep.er.bad": ["line 6: imports storage"]}


def _loaded_after(stmt: str) -> set[str]:
    code = f"import sys; {stmt}; print('\\n'.join(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT).stdout
    return {m.split(".")[0] for m in out.split()}


@pytest.mark.parametrize("layer", list(FORBIDDEN))
def test_importing_a_whole_layer_loads_nothing_forbidden(layer):
    names = [name for name, _ in modules_of(layer)]
    loaded = _loaded_after("; ".join(f"import {name}" for name in names))
    assert layer in loaded
    assert not {m for m in loaded if _forbidden(m, FORBIDDEN[layer])}, loaded & FORBIDDEN[layer]


def test_cli_help_is_light():
    loaded = _loaded_after("import flows.cli")
    assert "prefect" not in loaded and "torch" not in loaded


def test_folders_named_like_the_layers_elsewhere_on_sys_path_do_not_shadow_them(tmp_path):
    """A Dask worker puts its local directory (which holds a ``storage/`` spill folder) first on
    sys.path; pytest puts ``tests/`` (with ``tests/storage/``) there. Such folders must not become
    namespace packages named ``storage``, ``tasks``, ``flows`` or ``nvsgrasp`` ahead of the project's."""
    import os

    for name in ("storage", "tasks", "flows", "nvsgrasp"):
        (tmp_path / name).mkdir()
    code = ("import sys; sys.path.insert(0, sys.argv[1]); import tasks.stages, flows.nvs_grasp, storage, nvsgrasp; "
            "print(storage.__file__, tasks.__file__, flows.__file__, nvsgrasp.__file__)")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path)], cwd=tmp_path, env=env, check=False,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    files = out.stdout.split()
    assert len(files) == 4 and all(Path(f).parent.parent == ROOT for f in files), out.stdout


# ---------------------------------------------------------------------------- import circles
CYCLE_PACKAGES = ("nvsgrasp", "storage", "tasks", "flows")


def module_imports(root: Path = ROOT, packages: tuple[str, ...] = CYCLE_PACKAGES) -> dict[str, set[str]]:
    """Module -> the project modules it imports anywhere in its source (module level or lazily, and
    ``import_module("x")``); ``from a import b`` counts as ``a.b`` when that is a module, else ``a``."""
    mods = {name: path for pkg in packages for name, path in modules_of(pkg, root)}

    def resolve(name: str) -> str | None:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    edges: dict[str, set[str]] = {}
    for module, path in mods.items():
        package = module if path.name == "__init__.py" else module.rpartition(".")[0]
        names: list[str] = []
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names += [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package
                    for _ in range(node.level - 1):
                        up = up.rpartition(".")[0]
                    base = f"{up}.{base}" if base else up
                names += [f"{base}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
                func = node.func
                called = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", None)
                if called in ("import_module", "__import__") and isinstance(node.args[0].value, str):
                    names.append(node.args[0].value)
        edges[module] = {r for r in map(resolve, names) if r is not None and r != module}
    return edges


def import_circles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected groups of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                found.append(sorted(group))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return sorted(found)


def test_no_import_circles():
    edges = module_imports()
    assert len(edges) > 60 and "tasks.graph" in edges["flows.scheduler"]  # the walk sees the project
    assert import_circles(edges) == [], "modules that import each other (directly or around a circle)"


def test_an_import_circle_is_found(tmp_path):
    """A lazy import, a relative one and an import_module call each close a circle the test sees."""
    pkg = tmp_path / "nvsgrasp"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from nvsgrasp.sub import b\n")
    (pkg / "sub" / "b.py").write_text("def f():\n    from ..a import x\n")
    (pkg / "c.py").write_text("import importlib\nimportlib.import_module('nvsgrasp.d')\n")
    (pkg / "d.py").write_text("from nvsgrasp import c\n")
    (pkg / "e.py").write_text("from nvsgrasp import a, c\n")
    edges = module_imports(tmp_path, ("nvsgrasp",))
    assert edges["nvsgrasp.e"] == {"nvsgrasp.a", "nvsgrasp.c"}
    assert import_circles(edges) == [["nvsgrasp.a", "nvsgrasp.sub.b"], ["nvsgrasp.c", "nvsgrasp.d"]]
