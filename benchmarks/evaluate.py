"""Table 1 of the shipped models, each beside Template and Hold, and where its time goes.

Every shipped model (`pretrained.SHIPPED_NAMES`) with the fitted template (Template) and
the last observed heights reposed (Hold), 1 to 30 rollout steps from every 20th frame of
both evaluation splits of the tutorial data (`pretrained.evaluate_shipped`, meshes at
128^3, nothing read from a cache): (a) the mean scan-to-prediction distance (the heights
error against the true surface in parentheses) and (b) the mean squared error of the volume
change against the scan (against the true surface), each with its noise floor (the true
surface against the scan) and the paper's DFaust numbers beside; how the 8-step rollouts
move (`evaluate.dynamics_stats`); and the seconds of every stage of the evaluation
(`evaluate.STAGES`, the models' steps split into the network and the observer-point
search).

Writes benchmarks/results/evaluate.md (Table 1 (a) and (b), which README.md and
benchmarks/RESULTS.md include), benchmarks/results/evaluate_dynamics.md (how the rollouts
move, in RESULTS.md), benchmarks/results/evaluate_stages.md (the seconds) and
benchmarks/results/evaluate.png (each metric against the rollout length); ``make evaluate``
runs it and copies the tables into the documents. ``--max-rollouts N`` (per split) prints
the same for a quick look and writes nothing.

    python benchmarks/evaluate.py [--max-rollouts N]
"""

from __future__ import annotations

import argparse
import time

import results

from minimal_autoavatar import model as model_module
from minimal_autoavatar.evaluate import STAGES
from minimal_autoavatar.pretrained import evaluate_shipped


def _timed(fn, seconds: list[float]):
    """``fn``, adding the wall and CPU seconds of every call to ``seconds``."""

    def timed(*args, **kwargs):
        w, c = time.perf_counter(), time.process_time()
        try:
            return fn(*args, **kwargs)
        finally:
            seconds[0] += time.perf_counter() - w
            seconds[1] += time.process_time() - c

    return timed


def stage_table(seconds: dict, search: list[float], wall: float, cpu: float) -> str:
    """Markdown: the seconds of each stage, the rollout's split into the network and the
    observer-point search (``search``), and what no stage claims (loading, the tables)."""
    rows = []
    for stage in STAGES:
        w, c = seconds[stage]
        if stage == "rollout":
            rows.append(
                ("rollout: the network (encoder and decoder)", w - search[0], c - search[1])
            )
            rows.append(("rollout: the observer-point search (heights)", *search))
        else:
            rows.append((stage, w, c))
    rest = wall - sum(w for _, w, _ in rows), cpu - sum(c for _, _, c in rows)
    rows.append(("the rest (loading the models and data, the tables)", *rest))
    lines = ["| stage | wall (s) | CPU (s) | share of the wall time |", "| --- | --- | --- | --- |"]
    lines += [f"| {s} | {w:.0f} | {c:.0f} | {100 * w / wall:.0f} % |" for s, w, c in rows]
    lines.append(f"| all | {wall:.0f} | {cpu:.0f} | 100 % |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--max-rollouts", type=int, default=None, help="per split; writes nothing")
    args = parser.parse_args(argv)
    search = [0.0, 0.0]
    model_module.signed_heights = _timed(model_module.signed_heights, search)
    t0, c0 = time.perf_counter(), time.process_time()
    result = evaluate_shipped(max_rollouts=args.max_rollouts, progress=True)
    tables, dynamics = result.tables(dynamics=False), result.dynamics_table()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    stages = stage_table(result.seconds, search, wall, cpu)
    print(tables, dynamics, stages, sep="\n")
    if args.max_rollouts is None:
        command = "python benchmarks/evaluate.py"
        results.write("evaluate", tables, command, wall, cpu)
        results.write("evaluate_dynamics", dynamics, command, wall, cpu)
        results.write("evaluate_stages", stages, command, wall, cpu)
        print(f"wrote {result.plot(results.RESULTS / 'evaluate.png')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
