"""Figures that render everywhere: JupyterLab, a headless kernel, CI.

:func:`setup` picks, once per process, how pyvista shows 3D scenes:

* an interactive ``trame`` widget inside JupyterLab when the lab extras are
  installed and a display is not required (the normal case for a learner);
* static PNG images rendered off screen otherwise (CI, nbval, a kernel started by
  ``jupyter nbconvert``, a machine without the lab extras). VTK 9.4+ wheels render
  off screen through EGL, so no X server is needed.

matplotlib falls back to Agg when there is no display.

One trap is handled here because this module is where the 3D stack comes in: Mesa's
software OpenGL (llvmpipe, what EGL renders with on a machine without a GPU driver)
loads the system's ``libLLVM`` into the process's *global* symbol scope. PyTorch's
Linux CUDA wheels bring ``triton``, whose ``libtriton.so`` carries its own, newer LLVM
with exported symbols; loaded after llvmpipe, its LLVM calls bind to the system's
LLVM instead of its own and the process dies with a segmentation fault in a static
initialiser (any ``torch.optim`` optimizer imports ``torch._dynamo``, which imports
``triton``). Loaded first, as a Python extension with local symbols, it keeps its own
LLVM and Mesa keeps the system's. :func:`setup` therefore imports ``triton`` (0.2 s)
before the first render, when it is installed; ``tests/test_triton_llvm.py`` keeps the
reduced reproduction.
"""

from __future__ import annotations

import importlib.util
import os
import sys
from contextlib import contextmanager
from pathlib import Path

_BACKEND: str | None = None


def _in_notebook() -> bool:
    shell = sys.modules.get("IPython")
    if shell is None:
        return False
    ip = shell.get_ipython()
    return ip is not None and type(ip).__name__ == "ZMQInteractiveShell"


def _headless() -> bool:
    return not os.environ.get("DISPLAY") and sys.platform.startswith("linux")


def choose_backend() -> str:
    """The pyvista backend this process should use: ``"trame"`` or ``"static"``.

    ``AUTOAVATAR_PYVISTA_BACKEND`` overrides the choice; CI is static (and so is every
    kernel the test suite starts: ``conftest.py``) so that nbval sees the same output every
    run. Fast mode alone does not change it: a learner in JupyterLab gets the same widgets.
    """
    forced = os.environ.get("AUTOAVATAR_PYVISTA_BACKEND")
    if forced:
        if forced not in ("trame", "static"):
            raise ValueError(
                f"AUTOAVATAR_PYVISTA_BACKEND={forced!r}: use 'trame' (interactive) or 'static'."
            )
        return forced
    if os.environ.get("CI") or not _in_notebook():
        return "static"
    if importlib.util.find_spec("trame") is None or importlib.util.find_spec("trame_vtk") is None:
        return "static"
    return "trame"


def load_triton_before_opengl() -> bool:
    """Import ``triton`` now, before OpenGL can load the system's LLVM (module docstring).

    Returns True when triton is installed (and is now loaded), False when it is not (the
    CPU wheels of PyTorch have none, and then nothing can clash).
    """
    if "triton" in sys.modules:
        return True
    if importlib.util.find_spec("triton") is None:
        return False
    import triton  # noqa: F401  (loaded for its side effect: libtriton's own LLVM)

    return True


def setup() -> str:
    """Configure pyvista and matplotlib for this process; returns the pyvista backend."""
    global _BACKEND
    if _BACKEND is not None:
        return _BACKEND
    load_triton_before_opengl()
    if _headless():
        # Without an X server VTK would first try X and warn; EGL renders directly.
        os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
        import matplotlib

        if not _in_notebook():
            matplotlib.use("Agg")
    import pyvista as pv

    backend = choose_backend()
    pv.OFF_SCREEN = backend == "static"
    if backend == "trame" and "trame.widgets.vtklocal" not in sys.modules:
        # The widgets render on the kernel's side (trame's remote view); VTK.wasm is not
        # used. trame-pyvista enables trame-vtklocal whenever it imports, and that fetches
        # the VTK.wasm bundle from gitlab.kitware.com on the first figure: a download no
        # lesson asks for, and on a closed network a "Task exception was never retrieved"
        # box under a figure. Without the import it is skipped (trame-pyvista allows that).
        sys.modules["trame.widgets.vtklocal"] = None
    if _in_notebook():
        pv.set_jupyter_backend(backend)
    pv.global_theme.window_size = [640, 480]
    pv.global_theme.font.size = 12
    _BACKEND = backend
    return backend


def plotter(**kwargs):
    """A ``pyvista.Plotter`` set up for this context (off screen when static)."""
    import pyvista as pv

    backend = setup()
    kwargs.setdefault("off_screen", backend == "static")
    return pv.Plotter(**kwargs)


def polydata(verts, faces):
    """A ``pyvista.PolyData`` from (V, 3) vertices and (F, 3) triangles (numpy or torch)."""
    import numpy as np
    import pyvista as pv

    v = np.asarray(verts.detach().cpu() if hasattr(verts, "detach") else verts, dtype=np.float32)
    f = np.asarray(faces.cpu() if hasattr(faces, "cpu") else faces, dtype=np.int64)
    return pv.PolyData(v, np.hstack([np.full((len(f), 1), 3), f]).ravel())


# One colour per predictor of Table 1, in the order `pretrained.evaluate_shipped` lists them
# (Template, Hold, SNARF, SoftSMPL, Pose, Pose+dPose, PoseTCN, G-embed, L-embed, Ours (paper
# inputs), Ours): matplotlib's default cycle has ten, and the eleventh line would take the
# first one's colour
LINE_COLORS = ("#7f7f7f", "#bcbd22", "#8c564b", "#e377c2", "#9467bd", "#17becf", "#2ca02c",
               "#ff7f0e", "#1f77b4", "#000080", "#d62728", "#4d4d4d")  # fmt: skip


@contextmanager
def distinct_lines():
    """matplotlib's colour cycle inside the block: `LINE_COLORS`, one colour for each of up to
    twelve lines (`evaluate.Evaluation.plot` draws one per predictor)."""
    import matplotlib
    from cycler import cycler

    with matplotlib.rc_context({"axes.prop_cycle": cycler(color=LINE_COLORS)}):
        yield


def error_per_frame(
    errors: dict, frames, path, ylabel: str = "mean error (mm)", title: str = ""
) -> Path:
    """A small PNG of each predictor's error against the frame: ``errors`` {name: (N,)
    values} over ``frames`` (N,); returns the path."""
    from matplotlib.figure import Figure  # no pyplot: the notebook's backend is left alone
    from matplotlib.ticker import MaxNLocator

    fig = Figure(figsize=(6.4, 3.2), dpi=100)
    ax = fig.subplots()
    for name, values in errors.items():
        ax.plot(list(frames), list(values), marker="o", markersize=3, label=name)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # frames: no 20.2 for a few of them
    ax.set_xlabel("frame")
    ax.set_ylabel(ylabel)
    ax.set_ylim(bottom=0)
    if title:
        ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(frameon=False)
    fig.tight_layout()
    fig.savefig(path)
    return Path(path)


def animate(
    sequences,
    faces,
    path,
    fps: float = 20.0,
    scalars=None,
    clim=None,
    cmap: str = "coolwarm",
    titles=None,
    window_size=(480, 480),
    stride: int = 1,
    scalar_title: str = "",
    zoom: float = 0.92,
    scalar_bar: dict | None = None,
):
    """Write a GIF (or MP4, by the suffix) of one or more mesh sequences side by side.

    sequences: list of (N, V, 3) vertex arrays (or one array), metres, one topology per
        sequence; or, for meshes whose topology changes every frame (marching cubes), a
        list of N (verts, faces) pairs in place of an array.
    faces: (F, 3) triangles, or a list of them (one per sequence; None for a sequence of
        (verts, faces) pairs).
    scalars: optional list, one entry per sequence, of per-vertex values to colour by, with
        ``clim``: (N, V) for an array sequence, a list of N arrays (one per mesh, of its
        vertices) for a sequence of (verts, faces) pairs; None for a plain colour.
    stride: keep every ``stride``-th frame (a 60 fps sequence at stride 3 plays at 20 fps).
    scalar_title: the colour bar's title, e.g. ``"offset (mm)"``.
    The camera frames the whole sequence (all frames), so raised arms and hops stay in view;
    ``zoom`` above 1 crops the margin that framing the box's bounding sphere leaves.
    scalar_bar: pyvista's ``scalar_bar_args`` for the colour bar (default: along the bottom).
    Returns the path. Renders off screen, so it works headless.
    """
    import imageio.v2 as imageio
    import numpy as np
    import pyvista as pv
    from tqdm.auto import tqdm

    setup()
    name = scalar_title or "value"
    if not isinstance(sequences, list | tuple):
        sequences = [sequences]
    faces_list = faces if isinstance(faces, list | tuple) else [faces] * len(sequences)
    if len(faces_list) != len(sequences):
        raise ValueError(
            f"faces must be one (F, 3) array or one entry per sequence ({len(sequences)}), "
            f"got {len(faces_list)}."
        )

    def is_mesh_list(seq) -> bool:
        return isinstance(seq, list | tuple) and len(seq) > 0 and isinstance(seq[0], tuple)

    n = min(len(s) for s in sequences)
    k = len(sequences)
    pl = pv.Plotter(off_screen=True, shape=(1, k), window_size=(window_size[0] * k, window_size[1]))
    meshes = []
    for i, (seq, fc) in enumerate(zip(sequences, faces_list, strict=True)):
        pl.subplot(0, i)
        mesh = polydata(*seq[0]) if is_mesh_list(seq) else polydata(seq[0], fc)
        kw = dict(color="#d9b38c", smooth_shading=True)
        if scalars is not None and scalars[i] is not None:
            mesh.point_data[name] = np.asarray(scalars[i][0])
            kw = dict(
                scalars=name,
                clim=clim,
                cmap=cmap,
                smooth_shading=True,
                show_scalar_bar=i == 0,
                scalar_bar_args={"title": name, **(scalar_bar or {})},
            )
        pl.add_mesh(mesh, **kw)
        if titles:
            pl.add_text(titles[i], font_size=10)
        pl.camera_position = "xy"
        pts = np.concatenate([v for v, _ in seq]) if is_mesh_list(seq) else np.asarray(seq)
        lo, hi = pts.reshape(-1, 3).min(0), pts.reshape(-1, 3).max(0)
        pl.reset_camera(bounds=(lo[0], hi[0], lo[1], hi[1], lo[2], hi[2]))
        pl.camera.zoom(zoom)
        meshes.append(mesh)
    pl.link_views()
    path = str(path)
    # GIF frame times are given in milliseconds, video frame rates in frames per second
    timing = {"duration": 1000.0 / fps, "loop": 0} if path.endswith(".gif") else {"fps": fps}
    writer = imageio.get_writer(path, **timing)
    for t in tqdm(range(0, n, stride), desc="rendering", leave=False):
        for i, mesh in enumerate(meshes):
            if is_mesh_list(sequences[i]):
                mesh.copy_from(polydata(*sequences[i][t]))
            else:
                mesh.points = np.asarray(sequences[i][t], dtype=np.float32)
            if scalars is not None and scalars[i] is not None:
                mesh.point_data[name] = np.asarray(scalars[i][t])
        pl.render()
        writer.append_data(pl.screenshot(return_img=True))
    writer.close()
    pl.close()
    return path
