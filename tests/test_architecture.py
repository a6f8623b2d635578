"""The house rules: one import name (dsebench), layers that import downwards only, no import cycle."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: import name -> folder (pyproject.toml's package-dir)
LAYERS = {"dsebench.grid_models": "grid_models", "dsebench.estimators": "estimators", "dsebench.bench": "bench"}
#: what each layer may import of the others (docs/architecture.md)
ALLOWED = {"dsebench.grid_models": set(), "dsebench.estimators": {"dsebench.grid_models"},
           "dsebench.bench": {"dsebench.grid_models", "dsebench.estimators"}}


def _modules() -> dict[str, Path]:
    out = {"dsebench": ROOT / "dsebench" / "__init__.py"}
    for name, folder in LAYERS.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            rel = path.relative_to(ROOT / folder)
            if rel.parts[0] == "perf":  # bench/perf: benchmark scripts, not a package
                continue
            parts = [*rel.parts[:-1]] + ([] if rel.name == "__init__.py" else [rel.stem])
            out[".".join([name, *parts])] = path
    return out


def _imports(name: str, path: Path, modules) -> set[str]:
    """Every dsebench module ``name`` imports, at module level or inside functions alike."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")
                up = up[:len(up) - (node.level - 1)]
                base = ".".join(up + ([base] if base else []))
            # `from a import b`: the submodule a.b where there is one, else the module a
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in modules:  # `import a.b.c` of a module inside a package
                t = t.rpartition(".")[0]
            if t and t != name:
                found.add(t)
    return found


def _graph():
    modules = _modules()
    return {m: _imports(m, p, modules) for m, p in modules.items()}


def _cycles(graph) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_no_import_cycle_even_through_imports_inside_functions():
    graph = _graph()
    assert len(graph) > 50  # the walk found the packages
    assert _cycles(graph) == []


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_layers_import_downwards_only():
    for mod, deps in _graph().items():
        layer = next((name for name in LAYERS if mod == name or mod.startswith(name + ".")), None)
        if layer is None:
            continue
        for d in deps:
            other = next((name for name in LAYERS if d == name or d.startswith(name + ".")), None)
            assert other in (None, layer) or other in ALLOWED[layer], f"{mod} imports {d}"


def test_every_import_is_under_dsebench():
    """No module imports a layer by its folder's name (`import bench`): the distribution owns one name."""
    for mod, path in _modules().items():
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                     [node.module] if isinstance(node, ast.ImportFrom) and not node.level else [])
            assert not any(n.split(".")[0] in LAYERS.values() for n in names if n), f"{mod}: {ast.unparse(node)}"


@pytest.mark.parametrize("folder", sorted(LAYERS.values()))
def test_a_layer_imported_by_its_folder_name_says_how(folder):
    """From a source tree, `import bench` would find the folder: it refuses, naming the right import."""
    code = subprocess.run([sys.executable, "-c", f"import {folder}"], cwd=ROOT, capture_output=True, text=True)
    assert code.returncode != 0
    assert f"imported as 'dsebench.{folder}'" in code.stderr
    ok = subprocess.run([sys.executable, "-c", f"import dsebench.{folder}"], cwd=ROOT.parent, capture_output=True,
                        text=True)
    assert ok.returncode == 0, ok.stderr


def test_the_public_api_is_reexported():
    from dsebench.bench import load_suite
    from dsebench.estimators import Estimator, check_estimator
    from dsebench.estimators.base import Estimator as Base
    from dsebench.estimators.testing import check_estimator as check
    from dsebench.grid_models import load_case

    assert Estimator is Base and check_estimator is check and callable(load_suite) and callable(load_case)


def test_the_grid_model_is_short_functions_and_special_cases_no_controller():
    """No function of grid_models/dynamics.py above 80 lines, and no exciter or governor model named in
    its code (docstrings and comments aside): they are all devices of grid_models/controllers.py."""
    from dsebench.grid_models.controllers import BY_MODEL

    tree = ast.parse((ROOT / "grid_models" / "dynamics.py").read_text())
    long = [(f.name, f.end_lineno - f.lineno + 1) for f in ast.walk(tree)
            if isinstance(f, ast.FunctionDef) and f.end_lineno - f.lineno + 1 > 80]
    assert long == []
    docstrings = {id(n.body[0].value) for n in ast.walk(tree)
                  if isinstance(n, (ast.Module, ast.ClassDef, ast.FunctionDef)) and n.body
                  and isinstance(n.body[0], ast.Expr) and isinstance(n.body[0].value, ast.Constant)}
    named = [c.value for c in ast.walk(tree) if isinstance(c, ast.Constant) and isinstance(c.value, str)
             and id(c) not in docstrings and any(m in c.value for m in BY_MODEL)]
    assert named == []


def test_controller_parameters_are_read_only_as_declared():
    import numpy as np

    from dsebench.grid_models.controllers import CONTROLLERS, IEEET1
    from dsebench.grid_models.io import load_case

    case = load_case("ieee39")
    recs = [r for r in case.dynamics if r.model == "IEEET1"]
    dev = IEEET1(np.arange(len(recs)), recs, [f"G{k}" for k in range(len(recs))])
    assert dev.param("KA").shape == (len(recs),) and (dev.param("TB", 0.0) == 0).all()  # IEEEX1's, defaulted
    with pytest.raises(KeyError, match="'KAA' is not a parameter of IEEET1, IEEEX1"):
        dev.param("KAA")
    for cls in CONTROLLERS:  # every class declares what it simulates, in DYR order
        assert cls.specs and all(s.group == cls.group for s in cls.specs)
