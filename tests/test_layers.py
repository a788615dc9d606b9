"""The layering of docs/architecture.md, beyond what `lint-imports` (make test) checks.

import-linter's contracts in pyproject.toml keep the layers pointing down and sibling
modules acyclic. Two things they do not see: a cycle between a package and one of its own
modules (``pkg/__init__.py`` imports ``pkg.a``, which imports ``pkg``), and a new top-level
package that no contract names. Both are checked here on the same import graph (grimp).
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import grimp

ROOT = Path(__file__).resolve().parents[1]


def _config() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def _strongly_connected(graph: grimp.ImportGraph) -> list[list[str]]:
    """Tarjan's components of the module graph with more than one module (iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    for root in sorted(graph.modules):
        if root in index:
            continue
        work = [(root, iter(sorted(graph.find_modules_directly_imported_by(root))))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            v, successors = work[-1]
            for w in successors:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph.find_modules_directly_imported_by(w)))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    component = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        component.append(w)
                        if w == v:
                            break
                    if len(component) > 1:
                        found.append(sorted(component))
    return found


def test_no_import_cycles_between_any_of_our_modules():
    roots = _config()["tool"]["importlinter"]["root_packages"]
    graph = grimp.build_graph(*roots, include_external_packages=False, cache_dir=None)
    assert {
        "fcbase.errors",
        "protocol.codec",
        "gcs.core.model",
        "vehicle_sim.missions",
        "gcs.agent.payload",
    } <= graph.modules
    assert _strongly_connected(graph) == []


def test_the_cycle_finder_finds_a_cycle():
    graph = grimp.ImportGraph()
    for m in ("p", "p.a", "p.b", "p.c"):
        graph.add_module(m)
    graph.add_import(importer="p", imported="p.a")
    graph.add_import(importer="p.a", imported="p.b")
    graph.add_import(importer="p.b", imported="p")
    graph.add_import(importer="p.c", imported="p.a")
    assert _strongly_connected(graph) == [["p", "p.a", "p.b"]]


def test_every_top_level_package_is_under_the_contracts_and_in_the_wheel():
    cfg = _config()
    packages = {
        p.parent.name
        for p in ROOT.glob("*/__init__.py")
        if p.parent.name not in {"tests", "benchmarks", "docker", "missions", "docs"}
    }
    assert packages == set(cfg["tool"]["importlinter"]["root_packages"])
    layered = {
        part.strip().split(".")[0]
        for c in cfg["tool"]["importlinter"]["contracts"]
        if c["type"] == "layers" and "containers" not in c
        for layer in c["layers"]
        for part in layer.replace(":", "|").split("|")
    }
    assert packages == layered
    included = cfg["tool"]["setuptools"]["packages"]["find"]["include"]
    assert {f"{p}*" for p in packages} <= set(included)


def test_the_live_view_sits_above_the_service_and_ships_its_page():
    """gcs.web reads the service; the service never imports it (it runs through
    ServiceOptions.companions), and its static files are package data of the wheel."""
    cfg = _config()
    layers = next(c for c in cfg["tool"]["importlinter"]["contracts"] if c["id"] == "layers")
    names = [layer.replace(" ", "") for layer in layers["layers"]]
    assert names.index("gcs.demo|gcs.web") < names.index("vehicle_sim|gcs.offline|gcs.service")
    graph = grimp.build_graph("gcs")
    assert not graph.chain_exists(importer="gcs.service", imported="gcs.web", as_packages=True)
    data = cfg["tool"]["setuptools"]["package-data"]["gcs.web"]
    static = sorted(p.name for p in (ROOT / "gcs" / "web" / "static").iterdir())
    assert static == ["app.js", "index.html", "style.css"]
    assert {f"static/*{Path(n).suffix}" for n in static} <= set(data)


def test_the_agents_sit_between_the_service_and_the_demo():
    layers = next(c for c in _config()["tool"]["importlinter"]["contracts"] if c["id"] == "layers")
    order = layers["layers"]
    assert (
        order.index("gcs.demo | gcs.web")
        < order.index("gcs.agent")
        < order.index("vehicle_sim | gcs.offline | gcs.service")
    )
