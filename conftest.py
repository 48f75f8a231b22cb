"""Test-session settings shared by the unit tests and the notebooks run by nbval.

Kernels started by nbval inherit this process's environment, so setting the
variables here makes every notebook render headless: matplotlib inline (Agg outside kernels),
pyvista as static PNGs through VTK's EGL window.
"""

import os

os.environ.setdefault("AUTOAVATAR_PYVISTA_BACKEND", "static")
os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
