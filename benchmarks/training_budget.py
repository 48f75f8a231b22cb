"""The training budget of every shipped model, as its own training run measured it.

Each shipped file's metadata (`pretrained.export_model`) holds what its run logged: the
iterations of each stage, the median seconds of one iteration (`pretrained._throughput`, from
the run's log.csv) and the training time. This lays them side by side, with the parameters of
each network, so that "about the same budget" and SNARF's cost per iteration against the
full model's are read off one table. The runs were made by ``make table1`` (one thread each,
two at a time on 2 cores) or by ``python -m minimal_autoavatar train`` on the machine named
in each file's metadata; nothing is re-timed here.

    python benchmarks/training_budget.py

Seconds. Writes benchmarks/results/training_budget.md (`results.write`), which
benchmarks/RESULTS.md includes.
"""

from __future__ import annotations

import time

import results

from minimal_autoavatar.evaluate import predictor_name
from minimal_autoavatar.pretrained import SHIPPED_NAMES, load_shipped


def main() -> int:
    t0, c0 = time.perf_counter(), results.cpu_seconds()
    lines = [
        "From each shipped model's metadata: iterations and median iterations per second of "
        "each stage, as its training run logged them, and its whole training time.",
        "",
        "| model | config | parameters | stages: iterations at iterations/s | train min | "
        "machine, date |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for name in SHIPPED_NAMES:
        model, meta = load_shipped(name)
        info = meta["metadata"]
        stages = "; ".join(
            f"{s['iterations']:,} at {s['iterations_per_second']:.2f}"
            for _, s in sorted(info["training"].items())
        )
        n = sum(p.numel() for p in model.parameters())
        lines.append(
            f"| {predictor_name(model)} | `{name}` | {n:,} | {stages} | "
            f"{info['train_seconds'] / 60:.1f} | {info['machine']}, {info['date']} |"
        )
    table = "\n".join(lines) + "\n"
    print(table)
    results.write("training_budget", table, "python benchmarks/training_budget.py",
                  time.perf_counter() - t0, results.cpu_seconds() - c0)  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
