"""Wall and CPU time of every tutorial notebook, fast and normal mode, and of the suite.

Each notebook runs top to bottom in a fresh kernel (as nbval and a learner run it), in a
scratch copy of the tutorial folder; the wall time includes the kernel's start, the CPU
time is the kernel's own (user + system, with its child processes). The script prints, per
notebook and mode, the median over the repeats, and the suite's total (the sum of the
medians); it fails if a cell raised an error. `notebooks/INSTRUCTORS.md` quotes its output.

    python benchmarks/notebook_times.py                       # fast and normal, once each
    python benchmarks/notebook_times.py --mode fast --repeat 3
    python benchmarks/notebook_times.py --mode normal --json times_normal.json
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import nbformat

from minimal_autoavatar import settings
from minimal_autoavatar.course import notebooks as nbtools

CPU_CELL = (
    "import resource as _r\n"
    "_s, _c = _r.getrusage(_r.RUSAGE_SELF), _r.getrusage(_r.RUSAGE_CHILDREN)\n"
    "print('CPU_SECONDS', _s.ru_utime + _s.ru_stime + _c.ru_utime + _c.ru_stime)\n"
)


def time_notebook(path: Path, fast: bool, timeout: float) -> tuple[float, float]:
    """(wall seconds, kernel CPU seconds) of one run of ``path`` in a fresh kernel."""
    env = dict(os.environ)
    env[settings.FAST_ENV] = "1" if fast else "0"
    env.setdefault("AUTOAVATAR_PYVISTA_BACKEND", "static")
    env.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    nb = nbformat.read(path, as_version=4)
    with tempfile.TemporaryDirectory(prefix="nbtime-") as tmp:
        work = Path(tmp) / "notebooks"
        shutil.copytree(path.parent, work, ignore=shutil.ignore_patterns("outputs", ".*"))
        start = time.perf_counter()
        run = nbtools.run_notebook(nb, work, timeout, env=env, final=CPU_CELL)
        wall = time.perf_counter() - start
    if run.status != "completed" or run.errors:
        raise RuntimeError(f"{path.name}: {run.describe()}; errors: {run.errors}")
    text = "".join(o.get("text", "") for o in run.final_outputs or [])
    cpu = float(text.split("CPU_SECONDS", 1)[1].split()[0])
    return wall, cpu


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mode", nargs="+", choices=("fast", "normal"), default=["fast", "normal"])
    parser.add_argument("--repeat", type=int, default=1, help="runs per notebook and mode")
    parser.add_argument("--timeout", type=float, default=3600, help="seconds per notebook")
    parser.add_argument("--json", type=Path, help="also write the raw times here")
    parser.add_argument("notebooks", nargs="*", type=Path, help="default: every notebook")
    args = parser.parse_args()
    if args.repeat < 1:
        parser.error(f"--repeat {args.repeat}: give at least 1 run per notebook.")
    paths = args.notebooks or sorted(nbtools.NOTEBOOKS.glob("*.ipynb"))
    print(f"{os.cpu_count()} CPUs, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}")
    raw: dict = {}
    for mode in args.mode:
        for rep in range(args.repeat):
            for path in paths:
                wall, cpu = time_notebook(path, mode == "fast", args.timeout)
                raw.setdefault(mode, {}).setdefault(path.stem, []).append((wall, cpu))
                print(f"{mode:6s} run {rep + 1}: {path.stem}: {wall:.1f} s wall, {cpu:.1f} s CPU",
                      flush=True)  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps(raw, indent=1))
    print(f"\nmedians of {args.repeat} run(s), seconds (wall / CPU)\n")
    print("| notebook | " + " | ".join(f"{m} wall | {m} CPU" for m in args.mode) + " |")
    print("| --- |" + " --- | --- |" * len(args.mode))
    totals = {m: [0.0, 0.0] for m in args.mode}
    for path in paths:
        row = []
        for mode in args.mode:
            runs = raw[mode][path.stem]
            wall = statistics.median(w for w, _ in runs)
            cpu = statistics.median(c for _, c in runs)
            totals[mode][0] += wall
            totals[mode][1] += cpu
            row += [f"{wall:.0f}", f"{cpu:.0f}"]
        print(f"| {path.stem} | " + " | ".join(row) + " |")
    row = [f"{v:.0f}" for m in args.mode for v in totals[m]]
    print("| suite | " + " | ".join(row) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
