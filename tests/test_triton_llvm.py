"""The reduced reproduction of a crash that killed notebooks 02-05 with PyTorch's Linux wheels.

Rendering off screen through Mesa's llvmpipe puts the system's ``libLLVM`` into the process's
global symbol scope; ``triton`` (shipped with PyTorch's CUDA wheels), imported afterwards by
the first ``torch.optim`` optimizer, then binds its own LLVM's symbols to the system's and
dies in a static initialiser. ``viz.setup`` loads triton first (``viz`` module docstring).

Each case runs in a subprocess, since the failure is a segmentation fault.
"""

from __future__ import annotations

import importlib.util
import signal
import subprocess
import sys
import textwrap

import pytest

RENDER = """
import faulthandler
faulthandler.enable()
import pyvista as pv
{setup}
plotter = pv.Plotter(off_screen=True)
plotter.add_mesh(pv.Sphere())
image = plotter.screenshot(return_img=True)
plotter.close()
assert image.std() > 1, "nothing was drawn"
maps = open("/proc/self/maps").read()
print("llvm mapped:", "libLLVM" in maps)
print("triton loaded:", "triton" in __import__("sys").modules)
{after}
print("survived")
"""


def _run(setup: str, after: str) -> subprocess.CompletedProcess:
    code = textwrap.dedent(RENDER).format(setup=setup, after=after)
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)


def _report(proc: subprocess.CompletedProcess) -> str:
    return (
        f"exit status {proc.returncode}\n--- stdout ---\n{proc.stdout}\n"
        f"--- stderr ---\n{proc.stderr}"
    )


@pytest.mark.parametrize(
    "after",
    [
        "import torch._dynamo",
        "import torch\ntorch.optim.Adam([torch.zeros(3, requires_grad=True)])",
    ],
    ids=["import-dynamo", "adam"],
)
def test_an_optimizer_after_a_render_through_viz(after):
    """The notebooks' order: viz.setup, a 3D figure, then training. Must not crash."""
    proc = _run("from minimal_autoavatar import viz\nviz.setup()", after)
    assert proc.returncode == 0 and "survived" in proc.stdout, _report(proc)
    if importlib.util.find_spec("triton") is not None:
        assert "triton loaded: True" in proc.stdout, _report(proc)


def test_viz_reports_whether_triton_is_there():
    from minimal_autoavatar import viz

    assert viz.load_triton_before_opengl() is (importlib.util.find_spec("triton") is not None)


def test_the_unprotected_order_is_what_crashes():
    """Without viz.setup, render then import triton: where both libraries are present this is
    the crash the guard prevents (so the test above has something to catch)."""
    if importlib.util.find_spec("triton") is None:
        pytest.skip("no triton in this environment (a CPU wheel of PyTorch): nothing can clash")
    proc = _run("", "import triton")
    if "llvm mapped: False" in proc.stdout:
        pytest.skip("this OpenGL driver does not load libLLVM (not Mesa's llvmpipe)")
    if proc.returncode == 0:
        pytest.skip(
            "triton imported after llvmpipe without crashing here: the clash is fixed upstream "
            "and viz.load_triton_before_opengl may no longer be needed"
        )
    assert proc.returncode == -signal.SIGSEGV, _report(proc)
    assert "libtriton" in proc.stderr or "triton" in proc.stderr, _report(proc)
