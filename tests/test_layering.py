"""Layering and dependency hygiene, checked by tools (import-linter, deptry) in the test command."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _tool(name: str) -> str:
    exe = Path(sys.executable).with_name(name)
    path = str(exe) if exe.exists() else shutil.which(name)
    if path is None:
        pytest.skip(f"{name} is not installed (pip install 'rmp-envs[dev]')")
    return path


def test_import_contracts_hold():
    """benchmarks -> rmp_envs -> policies, the layers inside policies and benchmarks,
    policies.rmp standalone, no sibling import cycles."""
    res = subprocess.run(
        [_tool("lint-imports"), "--config", str(ROOT / "pyproject.toml")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
        timeout=300,
    )
    assert res.returncode == 0, res.stdout + res.stderr
    n = (ROOT / "pyproject.toml").read_text().count("[[tool.importlinter.contracts]]")
    assert f"{n} kept, 0 broken" in res.stdout


def test_declared_dependencies_match_imports():
    """deptry: nothing imported but undeclared, nothing declared but unused."""
    res = subprocess.run(
        [_tool("deptry"), "."],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stdout + res.stderr


def import_cycles(graph) -> list[list[str]]:
    """The import cycles of a grimp graph: its strongly connected components of more than one
    module (Tarjan; every import counts, function-level ones and package ``__init__`` modules
    included), each sorted, in sorted order."""
    modules = sorted(graph.modules)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []
    for start in modules:
        if start in index:
            continue
        work = [(start, iter(sorted(graph.find_modules_directly_imported_by(start))))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph.find_modules_directly_imported_by(w)))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    cycles.append(sorted(comp))
    return sorted(cycles)


def test_cycle_search_finds_a_cycle_through_a_package_init():
    grimp = pytest.importorskip("grimp")
    g = grimp.ImportGraph()
    for m in ("pkg", "pkg.base", "pkg.registry", "pkg.other"):
        g.add_module(m)
    g.add_import(importer="pkg", imported="pkg.registry")  # a lazy __getattr__
    g.add_import(importer="pkg.registry", imported="pkg.base")
    g.add_import(importer="pkg.base", imported="pkg")  # a function-level import
    g.add_import(importer="pkg.other", imported="pkg.base")
    assert import_cycles(g) == [["pkg", "pkg.base", "pkg.registry"]]
    g.remove_import(importer="pkg.base", imported="pkg")
    assert import_cycles(g) == []


def test_no_import_cycle_anywhere_in_the_packages():
    """grimp's graph of every module of the three packages (function-level imports and the
    packages' lazy ``__getattr__`` imports included) has no cycle, e.g. none through
    ``policies/__init__.py``."""
    grimp = pytest.importorskip("grimp")
    g = grimp.build_graph("policies", "rmp_envs", "benchmarks", cache_dir=None)
    assert len(g.modules) > 50
    assert import_cycles(g) == []
    for pkg in ("policies", "rmp_envs", "benchmarks"):
        assert g.nominate_cycle_breakers(pkg) == set(), pkg
