"""A newcomer's first run: `make demo` in a fresh clone, timed, with the time of each step.

Clones this repository's committed HEAD into a scratch folder, runs `make demo` there exactly
as the README writes it (make's own PyTorch, a new .venv, no dataset), and writes
benchmarks/results/first_run.md: the wall time of the install (everything before the demo's
first step), of each step the demo reports on its last lines, and the wall and CPU time of
the whole (CPU: user + system of make and everything it ran). The install reads the wheels
from pip's cache when this machine has them (a first install ever downloads them too).

    python benchmarks/first_run.py [--keep DIR]
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from results import ROOT, cpu_seconds, write  # noqa: E402

DONE = re.compile(r"^done in (\d+) s \((?P<steps>.*)\)\.$")
STEPS = {  # the demo's step names -> what each does
    "dataset": "dataset: the sequences it reads, their signed heights",
    "model": "the shipped model, loaded",
    "rollout": "rollout: 40 frames, their meshes, the GIF and the error plot",
    "metrics": "metrics: the recorded ones, the quick check re-run",
}


def first_run(folder: Path) -> tuple[dict[str, float], float, float, list[str]]:
    """({step: wall seconds}, whole wall seconds, whole CPU seconds, the demo's output) of
    `make demo` in a fresh clone at ``folder``."""
    subprocess.run(["git", "clone", "-q", str(ROOT), str(folder)], check=True)
    cpu0, t0 = cpu_seconds(), time.perf_counter()
    proc = subprocess.Popen(
        ["make", "demo"], cwd=folder, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    lines, install = [], None
    for line in proc.stdout:
        if install is None and line.startswith("[1/4]"):
            install = time.perf_counter() - t0
        lines.append(line.rstrip("\n"))
    if proc.wait() != 0:
        raise SystemExit("make demo failed:\n" + "\n".join(lines[-30:]))
    wall, cpu = time.perf_counter() - t0, cpu_seconds() - cpu0
    torch = subprocess.run(
        [str(folder / ".venv" / "bin" / "python"), "-c", "import torch; print(torch.__version__)"],
        capture_output=True, text=True, check=True,
    ).stdout.strip()  # fmt: skip
    lines.append(f"(the clone's PyTorch: {torch})")
    done = next(m for line in lines if (m := DONE.match(line.split("\r")[-1])))
    steps = {"install": install}
    for part in done["steps"].split(", "):
        name, seconds, _ = part.split(" ")
        steps[name] = float(seconds)
    return steps, wall, cpu, lines


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--keep", type=Path, help="clone here and keep it (default: scratch)")
    args = parser.parse_args(argv)
    scratch = None if args.keep else Path(tempfile.mkdtemp())
    folder = args.keep or scratch / "clone"
    try:
        steps, wall, cpu, lines = first_run(folder)
    finally:
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)
    install_lines = next(i for i, line in enumerate(lines) if line.startswith("[1/4]"))
    rows = [("install: .venv, PyTorch (`torch>=2.2`) and the package", steps.pop("install"))]
    rows += [(STEPS.get(name, name), s) for name, s in steps.items()]
    table = [
        "`make demo` in a fresh clone (no .venv, no dataset), wall seconds of each step:",
        "",
        "| step | wall, s |",
        "| --- | --- |",
        *[f"| {what} | {s:.0f} |" for what, s in rows],
        f"| **the whole `make demo`** | **{wall:.0f}** (CPU {cpu:.0f}) |",
        "",
        f"The install printed {install_lines} line(s) (pip's output is shown with VERBOSE=1) and "
        f"installed PyTorch {lines[-1].split(': ')[1][:-1]}.",
    ]
    write("first_run", "\n".join(table), "python benchmarks/first_run.py", wall, cpu)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
