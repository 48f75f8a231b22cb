"""k nearest neighbours of the decoder (Sec. 3.3): `decoder.knn` against scipy's cKDTree.

The decoder searches, for every query, the k = 20 nearest of the S subsampled template vertices
(tutorial template: S = 2145; large, SMPL-sized: S = 5013). Queries are near-surface points
(vertices plus 5 cm Gaussian noise), as in training. Both methods are exact; the script checks
that they agree and prints the best of a few runs, in milliseconds.

    python benchmarks/knn.py            # torch's default number of threads
    python benchmarks/knn.py --threads 1
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from scipy.spatial import cKDTree

from data_synth.body import build_template
from minimal_autoavatar.decoder import knn


def best_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=None, help="torch threads")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--k", type=int, default=20)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, k = {args.k}")
    print(f"{'template':9s} {'S':>5s} {'N':>6s} {'knn (ms)':>9s} {'cKDTree (ms)':>13s}")
    g = torch.Generator().manual_seed(0)
    for size in ("tutorial", "large"):
        template = build_template("A", size)
        points = template.verts[template.knn_idx]
        tree = cKDTree(points.numpy())
        for n in (10_000, 20_000):
            pick = torch.randint(0, template.num_verts, (n,), generator=g)
            queries = template.verts[pick] + 0.05 * torch.randn(n, 3, generator=g)
            dist, idx = knn(queries, points, args.k)
            want_d, _ = tree.query(queries.numpy(), args.k)
            assert np.allclose(dist.numpy(), want_d, atol=1e-5), "knn disagrees with cKDTree"
            t_knn = best_ms(lambda q=queries, p=points: knn(q, p, args.k), args.repeats)
            t_tree = best_ms(lambda q=queries, t=tree: t.query(q.numpy(), args.k), args.repeats)
            print(f"{size:9s} {len(points):5d} {n:6d} {t_knn:9.1f} {t_tree:13.1f}")


if __name__ == "__main__":
    main()
