"""What SoftSMPL's registrations buy: its surface, by the pose the targets are unposed with.

The registrations SoftSMPL trains on (`softsmpl`) are carried back to the rest pose before
the network learns them, and the pose they are unposed with decides what the targets hold.
With the registration's own pose (a body model fitted to a registration recovers it; here the
true pose), the offsets are the subject's shape and its soft tissue. With the pose fitted to
the frame's scan, as a canonical model must unpose a scan, they also hold the fitting error
of every training frame: a few millimetres along the normals, smooth in time and not
predictable from the poses, which a GRU over the poses of the training clips learns all the
same (it has only to recognise the frame) and then predicts on every other motion. This
trains ``tutorial_softsmpl`` both ways (`softsmpl.SoftSmplConfig.targets`), each for
``--iterations`` steps (the shipped model's stages cut to that budget, the same data and
seed), and measures, on every 5th frame of the training clips and of the two evaluation
splits, the mean |distance along the fitted template's normals| from each predicted vertex
to the same vertex of the true surface, over the body (head, hands and feet left out), in
mm; every model is posed with the fitted poses, as at test time. Beside them, a reference
that needs no learning: the subject's true rest shape (the template moved by its personal
offsets, `Dataset.personal_offsets`) posed with the fitted pose, the best a model of one
fixed shape can be.

    python benchmarks/softsmpl_targets.py [--iterations 6000]

About 2.5 minutes per model on one thread. With the default arguments it writes
benchmarks/results/softsmpl_targets.md (`results.write`), which benchmarks/RESULTS.md
includes.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import results
import torch

from data_synth.body import pose_template
from data_synth.dataset import Dataset
from minimal_autoavatar.model import FROZEN_PARTS
from minimal_autoavatar.softsmpl import TARGETS
from minimal_autoavatar.train import get_config, load_model, train

SPLITS = ("train", "interpolation", "extrapolation")
WITH = {"registration": "the registrations' own poses", "fitted": "the scans' fitted poses"}
EVERY = 5  # every 5th frame of each clip


def frames(dataset: Dataset, subject: str, split: str, history: int):
    """(motion, frame) pairs: every EVERY-th frame of the split's clips with a full window."""
    return [
        (c.motion, a)
        for c in dataset.splits[split]
        if c.subject == subject
        for a in range(max(c.start, history), c.stop, EVERY)
    ]


def normal_error_mm(dataset, subject, pairs, verts_of) -> float:
    """Mean over the pairs of the mean |(x - x_true) . n| over the body, mm; verts_of(motion,
    frame) -> (predicted vertices (V, 3), the fitted template's normals (V, 3))."""
    body = ~dataset.template(subject).part_mask(*FROZEN_PARTS)
    errs = []
    for motion, a in pairs:
        truth = dataset.true_surface(subject, motion)[a]
        x, n = verts_of(motion, a)
        errs.append(float(((x - truth) * n).sum(-1).abs()[body].mean()))
    return 1e3 * sum(errs) / len(errs)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--iterations", type=int, default=6000)
    args = parser.parse_args(argv)
    t0, c0 = time.perf_counter(), results.cpu_seconds()
    torch.set_num_threads(1)
    base = get_config("tutorial_softsmpl")
    dataset = Dataset(base.dataset)
    subject, history = base.subject, base.model.frames - 1
    pairs = {s: frames(dataset, subject, s, history) for s in SPLITS}
    tpl = dataset.template(subject)
    rest = dataset.personal_offsets(subject)

    def fixed_shape(motion, a):
        seq = dataset.sequence(subject, motion)
        x, _ = pose_template(tpl, seq.fit_quats[a], seq.fit_trans[a], rest_offsets=rest)
        return x, pose_template(tpl, seq.fit_quats[a], seq.fit_trans[a])[1]

    fixed = [normal_error_mm(dataset, subject, pairs[s], fixed_shape) for s in SPLITS]
    rows = [("the true rest shape, posed (no learning)", "", *fixed)]
    # the shipped stages cut to the budget in the same proportions
    total = sum(s.iterations for s in base.stages)
    stages = tuple(
        dataclasses.replace(s, iterations=round(args.iterations * s.iterations / total))
        for s in base.stages
    )
    for targets in TARGETS:
        model_config = dataclasses.replace(base.model, targets=targets)
        config = dataclasses.replace(base, model=model_config, stages=stages)
        with tempfile.TemporaryDirectory() as out:
            s0 = time.perf_counter()
            path = train(config, out=Path(out), progress=False)
            seconds = time.perf_counter() - s0
            model, _ = load_model(path, dataset)

        def predicted(motion, a, model=model):
            seq = dataset.sequence(subject, motion)
            q, t = seq.fit_quats[a - history : a + 1], seq.fit_trans[a - history : a + 1]
            with torch.no_grad():
                pred = model.predict(None, q, t)
            return pred.mesh_verts, pred.normals

        errors = [normal_error_mm(dataset, subject, pairs[s], predicted) for s in SPLITS]
        rows.append((f"SoftSMPL, unposed with {WITH[targets]}", f"{seconds:.0f}", *errors))
        print(rows[-1], flush=True)
    lines = [
        f"`tutorial_softsmpl` at {args.iterations} iterations each, subject "
        f"{subject}; mean |error along the normals| against the true surface over the body, "
        f"mm, on every {EVERY}th frame of each split.",
        "",
        "| model | train s | train | interpolation | extrapolation |",
        "| --- | --- | --- | --- | --- |",
    ]
    lines += [f"| {name} | {s} | " + " | ".join(f"{e:.2f}" for e in errs) + " |"
              for name, s, *errs in rows]  # fmt: skip
    table = "\n".join(lines) + "\n"
    print(table)
    defaults = parser.parse_args([])
    if args.iterations == defaults.iterations:
        results.write("softsmpl_targets", table, "python benchmarks/softsmpl_targets.py",
                      time.perf_counter() - t0, results.cpu_seconds() - c0)  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
