"""Table 1 of the shipped models, each beside Template and Hold, and where its time goes.

Every shipped model (`pretrained.SHIPPED_NAMES`) with the fitted template (Template) and
the last observed heights reposed (Hold), 1 to 30 rollout steps from every 20th frame of
both evaluation splits of the tutorial data (`pretrained.evaluate_shipped`, meshes at
128^3, nothing read from a cache, ``--jobs`` rollouts at once): (a) the mean
scan-to-prediction distance (the heights error against the true surface in parentheses)
and (b) the mean squared error of the volume change against the scan (against the true
surface), each with its noise floor (the true surface against the scan) and the paper's
DFaust numbers beside; how the 8-step rollouts move (`evaluate.dynamics_stats`); and the
seconds of every stage of the evaluation (`evaluate.STAGES`, summed over the processes).

Writes benchmarks/results/evaluate.md (Table 1 (a), which README.md and
benchmarks/RESULTS.md include), evaluate_volume.md (Table 1 (b)), evaluate_dynamics.md
(how the rollouts move) and evaluate_stages.md (the seconds), the last three in
RESULTS.md, and evaluate.png (each metric against the rollout length); ``make evaluate``
runs it and copies the tables into the documents. ``--max-rollouts N`` (per split) prints
the same for a quick look and writes nothing.

    python benchmarks/evaluate.py [--jobs N] [--max-rollouts N]
"""

from __future__ import annotations

import argparse
import os
import time

import results

from minimal_autoavatar.evaluate import STAGES
from minimal_autoavatar.pretrained import evaluate_shipped


def stage_table(seconds: dict, wall: float, cpu: float, jobs: int) -> str:
    """Markdown: the seconds of each stage (summed over the ``jobs`` processes), and what no
    stage claims (starting the processes, loading the models and data, the tables)."""
    rows = [(stage, *seconds[stage]) for stage in STAGES]
    busy = jobs * wall  # the processes' wall time, of which the stages are part
    rest = busy - sum(w for _, w, _ in rows), cpu - sum(c for _, _, c in rows)
    rows.append(("the rest (starting the processes, loading the models and data)", *rest))
    lines = [
        f"Wall seconds summed over the {jobs} process{'es' * (jobs > 1)} that evaluated the "
        f"rollouts at once (the run took {wall:.0f} s of wall time).",
        "",
        "| stage | wall (s) | CPU (s) | share |",
        "| --- | --- | --- | --- |",
    ]
    lines += [f"| {s} | {w:.0f} | {c:.0f} | {100 * w / busy:.0f} % |" for s, w, c in rows]
    lines.append(f"| all | {busy:.0f} | {cpu:.0f} | 100 % |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--max-rollouts", type=int, default=None, help="per split; writes nothing")
    parser.add_argument(
        "--jobs", type=int, default=os.cpu_count(), help="rollouts at once (default: the cores)"
    )
    args = parser.parse_args(argv)
    t0, c0 = time.perf_counter(), results.cpu_seconds()
    result = evaluate_shipped(max_rollouts=args.max_rollouts, progress=True, jobs=args.jobs)
    wall, cpu = time.perf_counter() - t0, results.cpu_seconds() - c0
    table_a = result.tables(dynamics=False, metrics=("scan_mm",))
    table_b = result.tables(dynamics=False, metrics=("volume_scan",))
    dynamics = result.dynamics_table()
    stages = stage_table(result.seconds, wall, cpu, args.jobs)
    print(table_a, table_b, dynamics, stages, sep="\n")
    if args.max_rollouts is None:
        command = "python benchmarks/evaluate.py"
        written = {"evaluate": table_a, "evaluate_volume": table_b,
                   "evaluate_dynamics": dynamics, "evaluate_stages": stages}  # fmt: skip
        for name, table in written.items():
            results.write(name, table, command, wall, cpu)
        print(f"wrote {result.plot(results.RESULTS / 'evaluate.png')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
