"""The experiment from nothing: `make table1` in a fresh clone without the shipped models, timed.

Clones this repository's committed HEAD into a scratch folder, deletes its shipped models
(minimal_autoavatar/models/), runs `make table1` there (a new .venv with TORCH, the tutorial
dataset and its signed heights, every model trained and exported JOBS at a time, each export
evaluating its model into the cache, then `make evaluate`) and writes
benchmarks/results/table1_run.md: the wall and CPU time of the whole, the wall time of each
stage and of each model's training and export (read off the lines the jobs print, as they
print them), whether each retrained model has the shipped model's weights, and Table 1 (a)
and (b) as that run computed them, with their largest difference from the shipped tables
(benchmarks/results/evaluate.json). It takes about as long as the command: hours.

    python benchmarks/table1_run.py [--torch SPEC] [--jobs N] [--keep DIR]
    python benchmarks/table1_run.py --keep DIR --reread   # the report again, from DIR's run
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from results import RESULTS, ROOT, cpu_seconds, write  # noqa: E402

MODELS = "minimal_autoavatar/models"
# searched anywhere in a line, since two jobs print into one pipe: another job's progress bar
# (\r, no newline) can share a line with a job's line; the paths as the commands print them
TRAINING = re.compile(r"training '(?P<name>\w+)' \(")
TRAINED = re.compile(r"checkpoint: (?:\S*/)?runs/(?P<name>\w+)/checkpoint\.pt \([\d.]+ min\)")
EXPORTED = re.compile(rf"wrote (?:\S*/)?{MODELS}/(?P<name>\w+)\.pt and ")
EVALUATE = re.compile(r"python benchmarks/evaluate\.py")
SAVED = "table1_run.json"  # the timed log and the CPU seconds of a run, in its folder


def timeline(lines: list[tuple[float, str]]) -> dict:
    """The stages of a `make table1` log, ``lines``: (seconds since the start, line) as they
    were printed. -> {"install": s, "dataset": s, "models": {name: {"train": s, "export": s}}
    in the order the trainings started, "trainings": s (the first training's start to the last
    export's end), "evaluate": s, "whole": s}. Raises ValueError naming what the log lacks (a
    model trained and never exported, no evaluation)."""
    if not lines:
        raise ValueError("lines: the log is empty (make table1 printed nothing)")
    install = next((t for t, line in lines if not line.startswith("setup:")), None)
    starts, trained, exported = {}, {}, {}
    evaluate = None
    for t, line in lines:
        for m in TRAINING.finditer(line):
            starts.setdefault(m["name"], t)
        for m in TRAINED.finditer(line):
            trained[m["name"]] = t
        for m in EXPORTED.finditer(line):
            exported[m["name"]] = t
        if EVALUATE.search(line) and evaluate is None:
            evaluate = t
    missing = [n for n in starts if n not in trained or n not in exported]
    if not starts or missing or evaluate is None:
        raise ValueError(
            "lines: not a whole make table1 log (trainings started: "
            f"{sorted(starts)}; trained or exported not: {missing}; evaluation started: "
            f"{evaluate is not None})"
        )
    first, whole = min(starts.values()), lines[-1][0]
    models = {
        n: {"train": trained[n] - s, "export": exported[n] - trained[n]}
        for n, s in sorted(starts.items(), key=lambda item: item[1])
    }
    return {
        "install": install,
        "dataset": first - install,
        "models": models,
        "trainings": max(exported.values()) - first,
        "evaluate": whole - evaluate,
        "whole": whole,
    }


def run_table1(folder: Path, torch: str, jobs: int) -> tuple[list[tuple[float, str]], float]:
    """(the timed log, CPU seconds) of `make table1` in a fresh clone at ``folder``."""
    subprocess.run(["git", "clone", "-q", str(ROOT), str(folder)], check=True)
    for path in (folder / MODELS).iterdir():
        path.unlink()
    env = dict(os.environ, PYTHONUNBUFFERED="1")  # each line timed when it is printed
    cpu0, t0 = cpu_seconds(), time.perf_counter()
    proc = subprocess.Popen(
        ["make", "table1", f"TORCH={torch}", f"JOBS={jobs}"], cwd=folder, env=env,
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    lines = []
    for line in proc.stdout:
        lines.append((time.perf_counter() - t0, line.rstrip("\n")))  # whole, \r and all
        print(f"{lines[-1][0] / 60:6.1f} min  {lines[-1][1].split(chr(13))[-1]}", flush=True)
    if proc.wait() != 0:
        raise SystemExit("make table1 failed:\n" + "\n".join(line for _, line in lines[-30:]))
    lines.append((time.perf_counter() - t0, "(make table1 ended)"))
    return lines, cpu_seconds() - cpu0


def same_weights(a: Path, b: Path) -> str:
    """Whether two shipped files hold the same weights: "yes", or the largest difference."""
    import torch

    from minimal_autoavatar.train import load_checkpoint

    wa, wb = load_checkpoint(a)["model"], load_checkpoint(b)["model"]
    if wa.keys() != wb.keys() or any(wa[k].shape != wb[k].shape for k in wa):
        return "no (other tensors)"
    worst = max(float((wa[k].double() - wb[k].double()).abs().max()) for k in wa)
    return "yes" if all(torch.equal(wa[k], wb[k]) for k in wa) else f"no (up to {worst:.2g})"


def largest_difference(rows: list[dict], shipped: list[dict]) -> float:
    """The largest |difference| in scan_mm between two tables' rows of the same predictor,
    split and steps (mm); NaN where they share no row."""
    key = lambda r: (r["predictor"], r["split"], r["k"])  # noqa: E731
    theirs = {key(r): r["scan_mm"] for r in shipped}
    gaps = [abs(r["scan_mm"] - theirs[key(r)]) for r in rows if key(r) in theirs]
    return max(gaps) if gaps else math.nan


def body(path: Path) -> str:
    """A results file without its provenance paragraph."""
    return path.read_text().split("\n\n", 1)[1].strip()


def report(log: dict, folder: Path, torch: str, jobs: int) -> str:
    """table1_run.md's text, from the `timeline` and the clone's files at ``folder``."""
    minutes = lambda s: f"{s / 60:.1f}"  # noqa: E731
    rows = []
    for name, m in log["models"].items():
        same = same_weights(folder / MODELS / f"{name}.pt", ROOT / MODELS / f"{name}.pt")
        rows.append(f"| `{name}` | {minutes(m['train'])} | {minutes(m['export'])} | {same} |")
    run = json.loads((folder / "benchmarks/results/evaluate.json").read_text())["steps"]
    shipped = json.loads((RESULTS / "evaluate.json").read_text())["steps"]
    gap = largest_difference(run, shipped)
    return "\n".join(
        [
            f"`make table1 TORCH={torch} JOBS={jobs}` in a fresh clone with no shipped model "
            "(no .venv, no dataset), wall minutes of each stage:",
            "",
            "| stage | wall, min |",
            "| --- | --- |",
            f"| install: .venv, PyTorch (`{torch}`) and the package | {minutes(log['install'])} |",
            f"| the tutorial dataset and its signed heights | {minutes(log['dataset'])} |",
            f"| the {len(rows)} models, {jobs} at a time: trained, then exported (each export "
            f"evaluates its model into the cache) | {minutes(log['trainings'])} |",
            "| `make evaluate`: Template, Hold, the spot check, the tables read from the cache | "
            f"{minutes(log['evaluate'])} |",
            f"| **the whole `make table1`** | **{minutes(log['whole'])}** |",
            "",
            "Each model, in the order its training started (wall minutes, one thread each, "
            f"{jobs} at a time), and whether its weights are the shipped model's:",
            "",
            "| model | training, min | export, min | the shipped weights |",
            "| --- | --- | --- | --- |",
            *rows,
            "",
            f"Table 1 (a) of this run (its largest difference from the shipped table: "
            f"{gap:.3f} mm):",
            "",
            body(folder / "benchmarks/results/evaluate.md"),
            "",
            "Table 1 (b) of this run:",
            "",
            body(folder / "benchmarks/results/evaluate_volume.md"),
        ]
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--torch", default="torch==2.13.0", help="make's TORCH: the PyTorch the clone installs"
    )
    parser.add_argument("--jobs", type=int, default=2, help="make's JOBS (default 2)")
    parser.add_argument("--keep", type=Path, help="clone here and keep it (default: scratch)")
    parser.add_argument(
        "--reread", action="store_true",
        help=f"write the report again from the run kept in --keep DIR (DIR/{SAVED}), not running",
    )  # fmt: skip
    args = parser.parse_args(argv)
    if args.jobs < 1:
        parser.error(f"--jobs must be at least 1, not {args.jobs}")
    if args.reread and not (args.keep and (args.keep / SAVED).exists()):
        parser.error(f"--reread needs --keep DIR, the folder of a kept run (with DIR/{SAVED})")
    scratch = None if args.keep else Path(tempfile.mkdtemp())
    folder = args.keep or scratch / "clone"
    try:
        if args.reread:
            saved = json.loads((folder / SAVED).read_text())
        else:
            lines, cpu = run_table1(folder, args.torch, args.jobs)
            saved = {"torch": args.torch, "jobs": args.jobs, "cpu": cpu, "lines": lines}
            (folder / SAVED).write_text(json.dumps(saved))  # read before it can fail below
        log = timeline([(t, line) for t, line in saved["lines"]])
        text = report(log, folder, saved["torch"], saved["jobs"])
    finally:
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)
    write("table1_run", text, "python benchmarks/table1_run.py", log["whole"], saved["cpu"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
