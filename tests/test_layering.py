"""One direction of dependence: the method imports the world, the world knows nothing of the
method, and the shared geometry imports neither (benchmarks/import_graph.py prints the graph)."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location(
    "import_graph", ROOT / "benchmarks" / "import_graph.py"
)
graph_tool = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(graph_tool)


def test_only_the_allowed_directions_are_imported():
    edges = graph_tool.cross_edges(graph_tool.imports(ROOT))
    assert set(edges) == {
        ("minimal_autoavatar", "data_synth"),
        ("minimal_autoavatar", "geometry3d"),
        ("data_synth", "geometry3d"),
    }, edges


def _packages(root: Path) -> None:
    """Empty packages of the three names under ``root``, for a check to fail on."""
    for pkg in graph_tool.PACKAGES:
        (root / pkg).mkdir()
        (root / pkg / "__init__.py").write_text("")


def test_the_graph_sees_a_forbidden_import(tmp_path):
    # the check can fail: a world module that imports the method is found, relative or not
    _packages(tmp_path)
    (tmp_path / "minimal_autoavatar" / "observer.py").write_text("H_MIN = -0.02\n")
    (tmp_path / "data_synth" / "dataset.py").write_text(
        "from minimal_autoavatar.observer import H_MIN\n"
    )
    (tmp_path / "geometry3d" / "raycast.py").write_text("from data_synth import dataset\n")
    edges = graph_tool.cross_edges(graph_tool.imports(tmp_path))
    assert edges[("data_synth", "minimal_autoavatar")] == [
        ("data_synth.dataset", "minimal_autoavatar.observer")
    ]
    assert edges[("geometry3d", "data_synth")] == [("geometry3d.raycast", "data_synth.dataset")]


def test_importing_the_world_loads_nothing_of_the_method():
    code = (
        "import pkgutil, sys, data_synth, geometry3d, geometry3d.raycast\n"
        "for m in pkgutil.iter_modules(data_synth.__path__):\n"
        "    __import__('data_synth.' + m.name)\n"
        "bad = sorted(k for k in sys.modules if k.split('.')[0] == 'minimal_autoavatar')\n"
        "print(bad)\n"
        "sys.exit(1 if bad else 0)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def _course(module: str) -> bool:
    return module == "minimal_autoavatar.course" or module.startswith("minimal_autoavatar.course.")


def test_the_method_never_imports_the_course():
    graph = graph_tool.imports(ROOT)
    method = {m for m in graph if m.split(".")[0] == "minimal_autoavatar" and not _course(m)}
    assert len(method) > 15, sorted(method)
    bad = {m: sorted(t for t in graph[m] if _course(t)) for m in method}
    assert not {m: t for m, t in bad.items() if t}, bad


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """The first import cycle among the minimal_autoavatar modules of ``graph``, or None."""
    ours = {m for m in graph if m.split(".")[0] == "minimal_autoavatar"}
    done, path = set(), []

    def visit(m):
        if m in path:
            return path[path.index(m) :] + [m]
        if m in done:
            return None
        path.append(m)
        for t in sorted(graph[m] & ours):
            if found := visit(t):
                return found
        path.pop()
        done.add(m)
        return None

    for m in sorted(ours):
        if found := visit(m):
            return found
    return None


def test_no_import_cycle_inside_the_method_and_the_course():
    # a cycle ties two modules into one idea; imports inside functions count too
    cycle = _cycle(graph_tool.imports(ROOT))
    assert cycle is None, " -> ".join(cycle)


def test_the_cycle_check_can_fail(tmp_path):
    _packages(tmp_path)
    (tmp_path / "minimal_autoavatar" / "a.py").write_text("from minimal_autoavatar import b\n")
    (tmp_path / "minimal_autoavatar" / "b.py").write_text(
        "def f():\n    from minimal_autoavatar.a import x\n"
    )
    cycle = _cycle(graph_tool.imports(tmp_path))
    assert cycle == ["minimal_autoavatar.a", "minimal_autoavatar.b", "minimal_autoavatar.a"]
