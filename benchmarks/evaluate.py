"""Table 1 of the shipped models, each beside Template and Hold, and where its time goes.

Every shipped model (`pretrained.SHIPPED_NAMES`) with the fitted template (Template) and
the last observed heights reposed (Hold), 1 to 30 rollout steps from every 20th frame of
both evaluation splits of the tutorial data (`pretrained.evaluate_shipped`, meshes at
128^3, ``--jobs`` rollouts at once, each model's rollouts kept in ``--cache``, so that a
run after adding or retraining a model evaluates that model alone, and one after ``make
table1``'s exports (``export-model --cache``) evaluates Template and Hold alone; ``--no-cache``
evaluates everything, for the timing of the whole): (a) the mean
scan-to-prediction distance (the heights error against the true surface in parentheses)
and (b) the mean squared error of the volume change against the scan (against the true
surface), each with its noise floor (the true surface against the scan) and the paper's
DFaust numbers beside; how the 8-step rollouts move (`evaluate.dynamics_stats`); and the
seconds of every stage of the evaluation (`evaluate.STAGES`, summed over the processes).

Writes benchmarks/results/evaluate.md (Table 1 (a)), evaluate_volume.md (Table 1 (b)),
evaluate_dynamics.md (how the rollouts move) and evaluate_stages.md (the seconds), all in
benchmarks/RESULTS.md, evaluate_summary.md (the extrapolation split of (a) after 1, 8 and 30
steps, in README.md), evaluate.png (each metric against the rollout length), evaluate.json (every
row of the tables: `evaluate.Evaluation.load`) and evaluate_spot.json (the spot check,
`pretrained.SPOT`: one rollout of every model in heights, which notebook 07 re-runs and
compares); ``make evaluate`` runs it and copies the tables into the documents.
``--max-rollouts N`` (per split) prints the same for a quick look and writes nothing.

    python benchmarks/evaluate.py [--jobs N] [--cache DIR | --no-cache] [--max-rollouts N]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import results

from minimal_autoavatar import viz
from minimal_autoavatar.evaluate import STAGES, Evaluation
from minimal_autoavatar.pretrained import FIG7, SPOT, evaluate_shipped, fig7_rollout

CACHE = results.ROOT / "outputs" / "table1" / "cache"


def stage_table(seconds: dict, wall: float, cpu: float, jobs: int, cached: bool) -> str:
    """Markdown: the seconds of each stage (summed over the ``jobs`` processes), and what no
    stage claims (starting the processes, loading the models and data, the tables)."""
    rows = [(stage, *seconds[stage]) for stage in STAGES]
    busy = jobs * wall  # the processes' wall time, of which the stages are part
    rest = busy - sum(w for _, w, _ in rows), cpu - sum(c for _, _, c in rows)
    rows.append(("the rest (starting the processes, loading the models and data)", *rest))
    lines = [
        f"Wall seconds summed over the {jobs} process{'es' * (jobs > 1)} that evaluated the "
        f"rollouts at once (the run took {wall:.0f} s of wall time"
        + (
            "; rollouts evaluated before were read from the cache and cost nothing here)."
            if cached
            else ", nothing read from a cache)."
        ),
        "",
        "| stage | wall (s) | CPU (s) | share |",
        "| --- | --- | --- | --- |",
    ]
    lines += [f"| {s} | {w:.0f} | {c:.0f} | {100 * w / busy:.0f} % |" for s, w, c in rows]
    lines.append(f"| all | {busy:.0f} | {cpu:.0f} | 100 % |")
    return "\n".join(lines) + "\n"


SUMMARY_STEPS = (1, 8, 30)


def summary_table(result, split: str = "extrapolation", steps=SUMMARY_STEPS) -> str:
    """Markdown: Table 1 (a) on one split at a few rollout lengths, the scan-to-prediction
    distance alone (the lowest of a column in bold), the noise floor and the paper's DFaust
    numbers beside (`Evaluation.wide`): the README's short form of evaluate.md."""
    rows = [r for r in result.wide("scan_mm") if r["split"] == split]
    best = {k: min(r[f"{k} steps"] for r in rows) for k in steps}
    head = [f"{k} step{'s' * (k > 1)}" for k in steps] + [f"DFaust {k}" for k in steps]
    lines = [f"| {split}, mm | " + " | ".join(head) + " |", "| --- |" + " --- |" * len(head)]
    for r in rows:
        cells = [
            f"**{r[f'{k} steps']:.2f}**" if r[f"{k} steps"] == best[k] else f"{r[f'{k} steps']:.2f}"
            for k in steps
        ]
        paper = [r[f"DFaust {k} steps"] for k in steps]
        cells += [f"{v:.2f}" if v != "" else "" for v in paper]
        lines.append(f"| {r['predictor']} | " + " | ".join(cells) + " |")
    first = rows[0]["predictor"]
    floor = [f"{result.value(first, split, k, 'floor_mm'):.2f}" for k in steps]
    lines.append("| noise floor | " + " | ".join(floor + [""] * len(steps)) + " |")
    return "\n".join(lines) + "\n"


FIG7_METRICS = {"scan_mm": "scan to prediction (mm)", "volume_scan": "volume change error"}


def per_frame(result: Evaluation, metric: str) -> tuple[list[int], dict[str, list[float]]]:
    """The frames of `FIG7`'s one rollout and each predictor's ``metric`` at each of them."""
    ks, values = result.by_step(metric, FIG7["splits"][0])
    start = fig7_rollout()[1]
    return [start + k - 1 for k in ks], values


def fig7_table(result: Evaluation) -> str:
    """Markdown: per predictor of `FIG7`, each metric's mean over the frames, and the share
    of the frames at which the full model's value is the lower (the paper's Fig. 7 claim:
    lower than SoftSMPL's "for the majority of frames")."""
    means = {m: per_frame(result, m) for m in FIG7_METRICS}
    frames = means["scan_mm"][0]
    lines = [
        f"One rollout of the extrapolation motion from frame {frames[0]}, {len(frames)} frames "
        "(`pretrained.FIG7`), each frame against its scan.",
        "",
        "| predictor | mean scan to prediction, mm | frames where Ours is closer | "
        "mean volume change error | frames where Ours is lower |",
        "| --- | --- | --- | --- | --- |",
    ]
    for name in means["scan_mm"][1]:
        cells = []
        for metric in FIG7_METRICS:
            values, ours = means[metric][1][name], means[metric][1]["Ours"]
            form = "{:.2f}" if metric == "scan_mm" else "{:.4f}"
            cells.append(form.format(sum(values) / len(values)))
            wins = sum(o < v for o, v in zip(ours, values, strict=True))
            cells.append("" if name == "Ours" else f"{wins} of {len(values)}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def fig7_plots(result: Evaluation, out: Path) -> list[Path]:
    """The PNGs of Fig. 7: each metric against the frame, one line per predictor."""
    paths = []
    for metric, label in FIG7_METRICS.items():
        frames, values = per_frame(result, metric)
        path = out / f"evaluate_fig7_{metric}.png"
        title = "the extrapolation motion, one rollout"
        paths.append(viz.error_per_frame(values, frames, path, ylabel=label, title=title))
    return paths


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--max-rollouts", type=int, default=None, help="per split; writes nothing")
    parser.add_argument(
        "--jobs", type=int, default=os.cpu_count(), help="rollouts at once (default: the cores)"
    )
    parser.add_argument("--cache", type=Path, default=CACHE, help=f"default: {CACHE}")
    parser.add_argument("--no-cache", action="store_true", help="evaluate everything again")
    args = parser.parse_args(argv)
    cache = None if args.no_cache else args.cache
    t0, c0 = time.perf_counter(), results.cpu_seconds()
    result = evaluate_shipped(
        max_rollouts=args.max_rollouts, progress=True, jobs=args.jobs, cache=cache
    )
    wall, cpu = time.perf_counter() - t0, results.cpu_seconds() - c0
    table_a = result.tables(dynamics=False, metrics=("scan_mm",))
    table_b = result.tables(dynamics=False, metrics=("volume_scan",))
    dynamics = result.dynamics_table()
    stages = stage_table(result.seconds, wall, cpu, args.jobs, cache is not None)
    print(table_a, table_b, dynamics, stages, sep="\n")
    if args.max_rollouts is None:
        command = "python benchmarks/evaluate.py"
        written = {"evaluate": table_a, "evaluate_volume": table_b,
                   "evaluate_dynamics": dynamics, "evaluate_stages": stages,
                   "evaluate_summary": summary_table(result)}  # fmt: skip
        for name, table in written.items():
            results.write(name, table, command, wall, cpu)
        with viz.distinct_lines():
            print(f"wrote {result.plot(results.RESULTS / 'evaluate.png')}")
        print(f"wrote {result.save(results.RESULTS / 'evaluate.json')}")
        spot = evaluate_shipped(progress=True, jobs=args.jobs, cache=cache, **SPOT)
        print(spot.markdown().split("\n\n")[0])
        print(f"wrote {spot.save(results.RESULTS / 'evaluate_spot.json')}")
        t1, c1 = time.perf_counter(), results.cpu_seconds()
        fig7 = evaluate_shipped(progress=True, jobs=args.jobs, cache=cache, **FIG7)
        results.write("evaluate_fig7", fig7_table(fig7), command,
                      time.perf_counter() - t1, results.cpu_seconds() - c1)  # fmt: skip
        print(fig7_table(fig7))
        print(f"wrote {fig7.save(results.RESULTS / 'evaluate_fig7.json')}")
        for path in fig7_plots(fig7, results.RESULTS):
            print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
