"""The house: each folder one responsibility, the import rules between them, no circle of imports.

The layers (docs/design.md):

* ``testconfig`` - the typed configuration: imports nothing of the project;
* ``tickjit`` - the compiled tick's decorator (numba, ``RTHT_NO_JIT``): nothing of the project;
* ``models_mjcf`` - the MuJoCo models: nothing of the project;
* ``controller`` - the algorithms: ``testconfig`` (parameter records) and ``tickjit`` only, and no I/O;
* ``rig`` - the driver interface, the simulated rig, the HIL side: ``testconfig``, ``models_mjcf``, ``tickjit``;
  never ``controller`` or ``runner``;
* ``runlog`` - the MCAP log: ``tickjit`` only;
* ``runner`` - builds and runs a test: the only package that sees controller, rig and log together;
* ``twin`` - the digital twin (calibration from logs): ``testconfig``, ``models_mjcf``, ``rig``, ``runlog``,
  ``tickjit``; never ``controller`` or ``runner``;
* ``rigcli``, ``experiments``, ``benchmarks``, ``tests`` - the users of all the above.
"""
from __future__ import annotations

import ast
import pathlib
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
OURS = {"testconfig", "tickjit", "models_mjcf", "controller", "rig", "runlog", "runner", "rigcli", "experiments",
        "benchmarks", "tests", "twin"}

#: package -> the packages of ours it may import
ALLOWED = {
    "testconfig": set(),
    "tickjit": set(),
    "models_mjcf": set(),
    "controller": {"testconfig", "tickjit"},
    "rig": {"testconfig", "models_mjcf", "tickjit"},
    "runlog": {"tickjit"},
    "runner": {"testconfig", "models_mjcf", "controller", "rig", "runlog", "tickjit"},
    "twin": {"testconfig", "models_mjcf", "rig", "runlog", "tickjit"},
    "rigcli": {"testconfig", "models_mjcf", "controller", "rig", "runlog", "runner", "tickjit", "twin"},
    "experiments": {"testconfig", "models_mjcf", "controller", "rig", "runlog", "runner", "rigcli", "tickjit", "twin"},
}
#: modules no algorithm may touch: no MuJoCo, sockets, clocks, files or processes in controller/
NO_IO = {"mujoco", "socket", "select", "time", "os", "pathlib", "subprocess", "io", "shutil", "tempfile",
         "threading", "multiprocessing", "asyncio", "struct", "tomllib", "json"}


def _modules(pkg: str) -> list[pathlib.Path]:
    return sorted(p for p in (ROOT / pkg).rglob("*.py") if "__pycache__" not in p.parts)


def _module_name(path: pathlib.Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: pathlib.Path) -> list[tuple[str, int]]:
    """Every module a file imports (absolute names; relative imports resolved), with its line."""
    tree = ast.parse(path.read_text(), str(path))
    here = _module_name(path).split(".")
    is_pkg = path.name == "__init__.py"
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here if is_pkg else here[:-1]
                base = base[:len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.append((mod, node.lineno))
            out += [(f"{mod}.{a.name}", node.lineno) for a in node.names]   # from pkg import module
    return out


@pytest.mark.parametrize("pkg", sorted(ALLOWED))
def test_imports_follow_the_layers(pkg):
    bad = []
    for path in _modules(pkg):
        for mod, line in _imports(path):
            top = mod.split(".")[0]
            if top in OURS and top != pkg and top not in ALLOWED[pkg]:
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {mod}")
    assert not bad, f"{pkg} may import only {sorted(ALLOWED[pkg]) or 'nothing'} of the project:\n" + "\n".join(bad)


def test_controller_does_no_io():
    bad = []
    for path in _modules("controller"):
        for mod, line in _imports(path):
            if mod.split(".")[0] in NO_IO:
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {mod}")
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in ("open", "print"):
                bad.append(f"{path.relative_to(ROOT)}:{node.lineno} calls {node.func.id}()")
    assert not bad, "controller/ holds the algorithms only, without I/O:\n" + "\n".join(bad)


def test_controller_uses_testconfig_for_records_only():
    """controller may take its parameter records from testconfig.schema, never read configuration files."""
    for path in _modules("controller"):
        for mod, line in _imports(path):
            if mod.startswith("testconfig"):
                assert mod.startswith("testconfig.schema"), f"{path.relative_to(ROOT)}:{line} imports {mod}"


def test_no_circle_of_imports():
    """Among the project's modules, importing never leads back to where it started."""
    graph: dict[str, set[str]] = {}
    files = {}
    for pkg in sorted(ALLOWED):
        for path in _modules(pkg):
            files[_module_name(path)] = path
    for name, path in files.items():
        deps = set()
        for mod, _ in _imports(path):
            while mod and mod not in files:        # ``from pkg import name``: the module is pkg
                mod = mod.rpartition(".")[0]
            if mod and mod != name:
                deps.add(mod)
        graph[name] = deps
    # Tarjan's strongly connected components: any component of two or more modules is a circle
    index, low, stack, on, comps, counter = {}, {}, [], set(), [], [0]
    sys.setrecursionlimit(max(10000, sys.getrecursionlimit()))

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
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
                comps.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    assert not comps, f"circles of imports: {comps}"


def test_the_checker_sees_a_forbidden_import(tmp_path, monkeypatch):
    """The rule test itself fails when a rig module imports the controller."""
    fake = tmp_path / "rig"
    fake.mkdir()
    (fake / "bad.py").write_text("from controller.lms import LMSFilter\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    with pytest.raises(AssertionError, match="rig/bad.py:1 imports controller.lms"):
        test_imports_follow_the_layers("rig")


def test_the_checker_sees_a_circle(tmp_path, monkeypatch):
    """The circle test itself fails on two modules that import each other."""
    pkg = tmp_path / "runner"
    pkg.mkdir()
    (pkg / "a.py").write_text("from runner import b\n")
    (pkg / "b.py").write_text("import runner.a\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    with pytest.raises(AssertionError, match=r"circles of imports: \[\['runner.a', 'runner.b'\]\]"):
        test_no_circle_of_imports()
