"""Test-session settings shared by the unit tests and the notebooks run by nbval.

Kernels started by nbval inherit this process's environment, so setting the
variables here makes every notebook render headless: matplotlib inline (Agg outside kernels),
pyvista as static PNGs through VTK's EGL window.
"""

import os

os.environ.setdefault("AUTOAVATAR_PYVISTA_BACKEND", "static")
os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")


def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist, each process starts on a slow test (minutes each: marked slow).

    make test runs ``--dist worksteal``: process w of n is first given the w-th of n
    contiguous shares of the list, and a process that runs out takes the far end of another's
    queue. So the slow tests are dealt out one per share in turn (the later notebooks, which
    train and evaluate, first), each share starting with its slow tests: they all run early,
    and the short ones fill in behind them, so no process ends on a long test."""
    workers = getattr(config, "workerinput", {}).get("workercount", 1)
    slow, rest = [], []
    for item in items:
        (slow if item.get_closest_marker("slow") else rest).append(item)
    slow.reverse()
    if workers < 2 or not slow:
        return
    order, left = [], len(items)
    for w in range(workers):
        share = left // (workers - w)  # as worksteal splits the list it is given
        left -= share
        mine = slow[w::workers]
        if share < len(mine):  # a selection of a few tests: leave the order alone
            return
        order += mine + rest[: share - len(mine)]
        rest = rest[share - len(mine) :]
    items[:] = order + rest
