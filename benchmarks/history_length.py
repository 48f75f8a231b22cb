"""How far back must the heights reach? What a linear predictor makes of the history.

The heights measured on a raw scan move from frame to frame by the scan's noise as well as
by the soft tissue. This measures both on the tutorial data, and what the simplest learned
predictor can make of T frames of heights: one linear map, shared by all the soft-region
vertices, from the encoder's inputs [H_t, dH_k (the T - 1 height differences), and, if
asked, the skin acceleration g(n . a) of the last P + 1 = 4 poses
(`encoding.skin_acceleration_features`), 1] to the change H_{t+1} - H_t, fitted by least
squares on the training frames of the scans (the heights found there,
`targets.scan_heights`; the history's holes filled, `encoding.fill_missing_heights`). It is
then rolled out on its own heights from every start of the evaluation protocol
(`metrics.rollout_starts`, 8 steps), and scored like every predictor (`evaluate.dynamics_stats`):
``corr``, the correlation of its frame-to-frame changes with those of the true soft-tissue
offsets, and ``flips``. So the table says how long a history the tutorial model needs
(`train.HEIGHTS_HISTORY`), on a predictor that cannot overfit.

    python benchmarks/history_length.py [--histories 3 5 8 12 16] [--subject B]

About a minute on 2 cores. With the default arguments it writes
benchmarks/results/history_length.md (`results.write`), which benchmarks/RESULTS.md includes.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import results
import torch

from data_synth.body import pose_template
from data_synth.dataset import Dataset
from minimal_autoavatar.encoding import (
    fill_missing_heights,
    missing_heights,
    skin_acceleration_features,
)
from minimal_autoavatar.evaluate import DYNAMICS_STEPS, dynamics_stats
from minimal_autoavatar.metrics import rollout_starts
from minimal_autoavatar.model import FROZEN_PARTS
from minimal_autoavatar.targets import scan_heights

POSES = 4  # the poses the skin acceleration is taken over (P + 1, P = 3 as in the paper)


class Motion:
    """One sequence's filled scan heights, holes, skin acceleration and true offsets."""

    def __init__(self, dataset: Dataset, subject: str, motion: str):
        tpl = dataset.template(subject)
        seq = dataset.sequence(subject, motion)
        h = scan_heights(dataset, subject, motion)
        self.missing = missing_heights(h)
        self.heights = fill_missing_heights(h, tpl.faces).double()
        with torch.no_grad():
            verts, normals = pose_template(tpl, seq.fit_quats.float(), seq.fit_trans.float())
        # acc[t] = g(n_t . (x_{t+1} - 2 x_t + x_{t-1})), zero at the ends
        acc = torch.zeros_like(self.heights)
        acc[1:-1] = skin_acceleration_features(verts.double()[None], normals.double()[None])[0].T
        self.acc = acc
        self.offsets = dataset.oracle(subject, motion).dynamic_offsets.double()

    def features(self, H: torch.Tensor, t: int, with_acc: bool) -> torch.Tensor:
        """(V, C) the linear predictor's inputs for the step t -> t + 1, H (T, V) the heights
        of frames t-T+1 .. t."""
        cols = [H[-1], *(H[1:] - H[:-1]).flip(0)]
        if with_acc:  # the accelerations of the last P + 1 poses, p_{t-2} .. p_{t+1}
            cols += [self.acc[t - k] for k in range(POSES - 2)]
        cols.append(torch.ones_like(H[-1]))
        return torch.stack(cols, -1)


def fit(motions, clips, soft, T: int, with_acc: bool) -> torch.Tensor:
    """Least-squares coefficients (C,) of the change H_{t+1} - H_t on the training frames."""
    X, Y = [], []
    for c in clips:
        m = motions[c.motion]
        for t in range(c.start + max(T, POSES) - 1, c.stop - 1):
            found = soft & ~m.missing[t + 1]
            X.append(m.features(m.heights[t - T + 1 : t + 1], t, with_acc)[found])
            Y.append((m.heights[t + 1] - m.heights[t])[found])
    return torch.linalg.lstsq(torch.cat(X), torch.cat(Y)[:, None]).solution[:, 0]


def rollout_scores(motions, clips, soft, body, coef, T, with_acc) -> dict[str, float]:
    """corr and flips (`evaluate.dynamics_stats`) of the 8-step rollouts, mean over starts."""
    rows = []
    for c in clips:
        m = motions[c.motion]
        for a in rollout_starts(c.start, c.stop, DYNAMICS_STEPS, 20):
            H = m.heights[a - T : a]
            out = []
            for t in range(a - 1, a - 1 + DYNAMICS_STEPS):
                h = H[-1] + m.features(H, t, with_acc) @ coef
                out.append(h)
                H = torch.cat((H[1:], h[None]))
            offsets = m.offsets[a : a + DYNAMICS_STEPS]
            rows.append(dynamics_stats(torch.stack(out), offsets, soft, body))
    return {k: float(np.mean([r[k] for r in rows])) for k in ("corr", "flips")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--histories", type=int, nargs="+", default=[3, 5, 8, 12, 16])
    ap.add_argument("--subject", default="B")
    ap.add_argument("--preset", default="tutorial")
    args = ap.parse_args(argv)
    t0, c0 = time.perf_counter(), time.process_time()
    ds = Dataset(args.preset)
    tpl = ds.template(args.subject)
    body = ~tpl.part_mask(*FROZEN_PARTS)
    soft = (tpl.soft_regions.max(1).values > 0.5) & body
    clips = {k: [c for c in v if c.subject == args.subject] for k, v in ds.splits.items()}
    motions = {c.motion: Motion(ds, args.subject, c.motion) for v in clips.values() for c in v}

    train = [motions[c.motion] for c in clips["train"]]
    d_scan = torch.cat([(m.heights[1:] - m.heights[:-1])[:, soft].flatten() for m in train])
    found = torch.cat([(~(m.missing[1:] | m.missing[:-1]))[:, soft].flatten() for m in train])
    d_true = torch.cat([(m.offsets[1:] - m.offsets[:-1])[:, soft].flatten() for m in train])
    lines = [
        f"Soft regions, training frames: the scan's heights move {1e3 * d_scan[found].std():.2f} "
        f"mm per frame (std), the true soft tissue {1e3 * d_true.std():.2f} mm per frame.",
        "",
        "| history T | skin acceleration | interp corr | extrap corr | interp flips "
        "| extrap flips |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    print("\n".join(lines), flush=True)
    for T in args.histories:
        for with_acc in (False, True):
            coef = fit(motions, clips["train"], soft, T, with_acc)
            s = {
                k: rollout_scores(motions, clips[k], soft, body, coef, T, with_acc)
                for k in ("interpolation", "extrapolation")
            }
            i, e = s["interpolation"], s["extrapolation"]
            lines.append(
                f"| {T} | {'yes' if with_acc else 'no'} | {i['corr']:.2f} | {e['corr']:.2f} | "
                f"{100 * i['flips']:.0f} % | {100 * e['flips']:.0f} % |"
            )
            print(lines[-1], flush=True)
    defaults = {a.dest: a.default for a in ap._actions if a.dest != "help"}
    if vars(args) == defaults:
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        results.write("history_length", "\n".join(lines), "python benchmarks/history_length.py",
                      wall, cpu)  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
