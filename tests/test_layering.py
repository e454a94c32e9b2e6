"""The layer map of docs/ARCHITECTURE.md, enforced: who may import whom, no cycles, no dask below pipeline/.

Imports are read from the source (``ast``), including the ones inside functions, so a cycle or a
forbidden edge cannot hide behind a deferred import. One subprocess then imports the lower layers
with dask made unimportable, which is what a worker without a scheduler (or a user of
``stages``/``render`` as a library) sees.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

ALLOWED: dict[str, set[str]] = {
    # the bottom: contracts as data + validation
    "schemas": set(),
    "recording": {"schemas"},
    "kinematics": {"schemas"},
    "render": {"schemas", "kinematics"},
    "stages": {"schemas", "recording", "kinematics", "render"},
    "calibrate": {"schemas", "recording", "kinematics", "render", "stages"},
    "pipeline": {"schemas", "recording", "kinematics", "render", "stages", "calibrate"},
    # not the product: may use all of it, never the other way round
    "tools": {"schemas", "recording", "kinematics", "render", "stages", "calibrate", "pipeline"},
    # the RISE-2 plugin is its own distribution: LeRobot and torch only
    "lerobot_policy_rise2": set(),
}
"""Top-level package -> the project packages it may import (itself always)."""

PACKAGE_DIRS = {name: ROOT / name for name in ALLOWED} | {
    "lerobot_policy_rise2": ROOT / "policies" / "rise2" / "lerobot_policy_rise2"}

BELOW_PIPELINE = ("schemas", "recording", "kinematics", "render", "stages")


def _module_name(path: Path) -> str:
    for top, folder in PACKAGE_DIRS.items():
        if path.is_relative_to(folder):
            rel = path.relative_to(folder).with_suffix("")
            parts = [top, *rel.parts]
            return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
    raise ValueError(path)


def _modules() -> dict[str, Path]:
    out = {}
    for folder in PACKAGE_DIRS.values():
        for path in sorted(folder.rglob("*.py")):
            if "__pycache__" not in path.parts:
                out[_module_name(path)] = path
    return out


MODULES = _modules()


def _resolve(name: str) -> str | None:
    """The longest known module that ``name`` (``a.b.c``, maybe ``a.b`` + attribute ``c``) refers to."""
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        candidate = ".".join(parts[:n])
        if candidate in MODULES:
            return candidate
    return None


def _imports(module: str) -> set[str]:
    """Project modules ``module`` imports anywhere in its source (module level and inside functions)."""
    path = MODULES[module]
    is_package = path.name == "__init__.py"
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: from the module's package
                base = module.split(".") if is_package else module.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                prefix = ".".join(base + ([node.module] if node.module else []))
            else:
                prefix = node.module or ""
            names = [f"{prefix}.{a.name}" for a in node.names] or [prefix]
        for name in names:
            target = _resolve(name)
            if target is not None and target != module:
                found.add(target)
    return found


GRAPH = {m: _imports(m) for m in MODULES}


def test_the_map_knows_every_top_level_package() -> None:
    tops = {p.name for p in ROOT.iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    assert tops <= set(ALLOWED), f"add {sorted(tops - set(ALLOWED))} to the layer map (and ARCHITECTURE.md)"
    assert len(MODULES) > 100  # the walk found the tree


def test_imports_follow_the_layer_map() -> None:
    wrong = sorted(f"{m} imports {t}" for m, targets in GRAPH.items() for t in targets
                   if t.split(".")[0] != m.split(".")[0] and t.split(".")[0] not in ALLOWED[m.split(".")[0]])
    assert not wrong, "\n".join(wrong)


def test_no_import_cycles() -> None:
    """Tarjan's strongly connected components over the module graph: every component is one module."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []

    def visit(v: str) -> None:
        # iterative DFS: the graph is a few hundred modules, but recursion depth is not ours to spend
        work = [(v, iter(sorted(GRAPH[v])))]
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        while work:
            node, children = work[-1]
            for w in children:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(GRAPH[w]))))
                    break
                if w in on_stack:
                    low[node] = min(low[node], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        comp.append(w)
                        if w == node:
                            break
                    if len(comp) > 1:
                        cycles.append(sorted(comp))

    for v in sorted(GRAPH):
        if v not in index:
            visit(v)
    assert not cycles, "import cycles: " + "; ".join(" <-> ".join(c) for c in cycles)


def test_private_modules_stay_in_their_package() -> None:
    """A module whose name starts with ``_`` is imported only from inside its own package."""
    wrong = []
    for m, targets in GRAPH.items():
        for t in targets:
            parts = t.split(".")
            private = [i for i, p in enumerate(parts) if p.startswith("_") and not p.startswith("__")]
            if private and not m.startswith(".".join(parts[: private[0]]) + "."):
                wrong.append(f"{m} imports {t}")
    assert not wrong, "\n".join(sorted(wrong))


def test_only_pipeline_imports_dask() -> None:
    users = []
    for m, path in MODULES.items():
        if m.split(".")[0] == "pipeline":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            mods = ([a.name for a in node.names] if isinstance(node, ast.Import)
                    else [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else [])
            users += [f"{m} imports {n}" for n in mods if n.split(".")[0] in ("dask", "distributed")]
    assert not users, "\n".join(users)


def test_the_test_scaffolding_is_not_in_the_product() -> None:
    """tests/fixtures is for tests: no project package imports it (they would break on an installed wheel)."""
    wrong = []
    for m, path in MODULES.items():
        for node in ast.walk(ast.parse(path.read_text())):
            mods = ([a.name for a in node.names] if isinstance(node, ast.Import)
                    else [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else [])
            wrong += [f"{m} imports {n}" for n in mods if n.split(".")[0] in ("fixtures", "tests")]
    assert not wrong, "\n".join(wrong)


@pytest.mark.slow
def test_lower_layers_import_without_dask() -> None:
    """Every module below pipeline/ imports in a process where ``import dask`` fails."""
    below = sorted(m for m in MODULES if m.split(".")[0] in BELOW_PIPELINE and not m.endswith("__main__"))
    code = ("import importlib, sys\n"
            "sys.modules['dask'] = None; sys.modules['distributed'] = None\n"
            f"for m in {below!r}:\n"
            "    importlib.import_module(m)\n"
            "print(len([m for m in sys.modules if m.split('.')[0] in ('dask', 'distributed') and sys.modules[m]]))\n")
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.strip().splitlines()[-1] == "0"
