"""What SNARF's root finding costs on this CPU, and how many initial guesses and steps it needs.

The queries are what a training step of the tutorial recipe samples (`losses.sample_points`,
``TUTORIAL_STAGE1``: scan surface, near-surface and box points) on ``--frames`` frames spread
over subject B's training clips, posed by the fitted poses; the model is an untrained
`snarf.SnarfAvatar` (its skinning field the template's weights spread into space, its
canonical surface the rest template), so the values are the template's. For each choice of
initial guesses (the first 1, 3, 5 or all 9 of `snarf.INIT_BONES`, and all 24 bones) and of
Broyden's step limit, one thread:

* agree: the share of queries whose value (the lowest valid root's, `snarf.SnarfPrediction`)
  is within 0.1 mm of the reference's, every one of the 24 bones a guess and 50 steps;
* valid: the share of queries with at least one valid root;
* the CPU microseconds per query of the root finding (`snarf.correspondences`) and of the
  value (the root finding, the candidates' canonical values and the pick), without
  gradients, the median of ``--repeats`` runs.

Writes benchmarks/results/snarf_cost.md.

    python benchmarks/snarf_cost.py [--frames 6] [--repeats 3]
"""

from __future__ import annotations

import argparse
import statistics
import time

import results
import torch

from data_synth.body import pose_template
from data_synth.dataset import Dataset
from data_synth.skeleton import NUM_JOINTS
from minimal_autoavatar import snarf
from minimal_autoavatar.losses import TUTORIAL_STAGE1, sample_points
from minimal_autoavatar.train import Frames

GUESSES = {
    "pelvis": snarf.INIT_BONES[:1],
    "pelvis, hips": snarf.INIT_BONES[:3],
    "pelvis, hips, knees": snarf.INIT_BONES[:5],
    "SNARF's 9": snarf.INIT_BONES,
    "all 24": tuple(range(NUM_JOINTS)),
}
STEPS = (3, 5, 10, 20)


def queries(frames: int, seed: int = 0):
    """(the dataset's template, [(quats (1, 24, 4), trans (1, 3), points (N, 3))]) on
    ``frames`` training frames of subject B."""
    dataset = Dataset("tutorial")
    template = dataset.template("B")
    pairs = Frames(dataset, "B", 0).pairs(1)
    g = torch.Generator().manual_seed(seed)
    out = []
    for i in range(frames):
        motion, u = pairs[i * len(pairs) // frames]
        seq = dataset.sequence("B", motion)
        q, t = seq.fit_quats[u : u + 1], seq.fit_trans[u : u + 1]
        verts = pose_template(template, q[0], t[0])[0]
        s = sample_points(seq.scan_points[u], seq.scan_normals[u], verts, TUTORIAL_STAGE1, g)
        out.append((q, t, torch.cat((s.surface, s.near, s.box))))
    return template, out


def model(template, state, bones, steps) -> snarf.SnarfAvatar:
    """An untrained SNARF model with these guesses and steps, the weights ``state``."""
    m = snarf.SnarfAvatar(snarf.SnarfConfig(bones=bones, max_steps=steps), template)
    m.load_state_dict(state)
    return m


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=6)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    template, data = queries(args.frames)
    torch.manual_seed(0)
    state = snarf.SnarfAvatar(snarf.SnarfConfig(), template).state_dict()
    n = sum(x.shape[0] for *_, x in data)
    with torch.no_grad():
        ref = model(template, state, GUESSES["all 24"], 50)
        reference = [ref.predict(None, q, t)(x) for q, t, x in data]
        rows = []
        for name, bones in GUESSES.items():
            for steps in STEPS:
                m = model(template, state, bones, steps)
                preds = [(m.predict(None, q, t), x) for q, t, x in data]
                agree = valid = 0
                for (pred, x), want in zip(preds, reference, strict=True):
                    agree += int(((pred(x) - want).abs() < 1e-4).sum())
                    found = snarf.correspondences(m.field, x, pred.rot, pred.trans, bones, steps)
                    valid += int(found.valid.any(-1).sum())
                roots, values = [], []
                for _ in range(args.repeats):
                    t0 = time.process_time()
                    for pred, x in preds:
                        snarf.correspondences(m.field, x, pred.rot, pred.trans, bones, steps)
                    roots.append(time.process_time() - t0)
                    t0 = time.process_time()
                    for pred, x in preds:
                        pred(x)
                    values.append(time.process_time() - t0)
                rows.append(
                    (name, len(bones), steps, 100 * agree / n, 100 * valid / n,
                     1e6 * statistics.median(roots) / n, 1e6 * statistics.median(values) / n)
                )  # fmt: skip
                print(rows[-1], flush=True)
    lines = [
        f"{n} queries (scan surface, near-surface and box points of {args.frames} training "
        "frames, as a training step samples them), one thread; the reference: all 24 bones as "
        "guesses, 50 steps.",
        "",
        "| initial guesses | K | steps | agree (%) | valid (%) | root finding (us/query) | "
        "value (us/query) |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    lines += [
        f"| {name} | {k} | {s} | {a:.2f} | {v:.2f} | {r:.0f} | {t:.0f} |"
        for name, k, s, a, v, r, t in rows
    ]
    results.write(
        "snarf_cost",
        "\n".join(lines),
        "python benchmarks/snarf_cost.py",
        time.perf_counter() - wall0,
        time.process_time() - cpu0,
    )


if __name__ == "__main__":
    main()
