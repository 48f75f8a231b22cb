"""Table 1 of the shipped models: each beside Template and Hold, on the same rollouts.

Every shipped model (`pretrained.SHIPPED_NAMES`) with the fitted template (Template) and
the last observed heights reposed (Hold), 1 to 30 rollout steps from every 20th frame of
both evaluation splits of the tutorial data (`pretrained.evaluate_shipped`, meshes at
128^3): the mean scan-to-prediction distance (the heights error against the true surface in
parentheses), the noise floor (the true surface's scan distance), and how the 8-step
rollouts move (`evaluate.dynamics_stats`). Writes benchmarks/results/evaluate.md
(`results.write`), which README.md and benchmarks/RESULTS.md include; ``make evaluate``
runs it and copies the table into them.

    python benchmarks/evaluate.py
"""

from __future__ import annotations

import argparse
import time

import results

from minimal_autoavatar.pretrained import evaluate_shipped


def main(argv=None) -> int:
    argparse.ArgumentParser(description=__doc__.split("\n\n")[0]).parse_args(argv)
    t0, c0 = time.perf_counter(), time.process_time()
    result = evaluate_shipped(progress=True)
    table = result.tables()
    print(table)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    results.write("evaluate", table, "python benchmarks/evaluate.py", wall, cpu)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
