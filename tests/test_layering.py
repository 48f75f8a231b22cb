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


def test_the_graph_sees_a_forbidden_import(tmp_path):
    # the check can fail: a world module that imports the method is found, relative or not
    for pkg in graph_tool.PACKAGES:
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "__init__.py").write_text("")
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
