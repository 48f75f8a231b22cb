"""What each departure of the tutorial recipe buys: short trainings, one change at a time.

The tutorial model (`train.CONFIGS["tutorial"]`) departs from the paper in the ways that
benchmarks/RESULTS.md tabulates ("Departures from the paper"); each variant below undoes
one of them, or changes one stage of the recipe. Each trains on the tutorial dataset from
scratch for a fraction of the tutorial budget (``--scale``, default 0.25 of the iterations
of each stage), and all are evaluated side by side with Hold by `evaluate.evaluate` in
heights space (no meshes): the heights read back from the predicted SDF after 1, 8 and 30
rollout steps against the scan's and the true surface's heights, both splits; how the
8-step rollouts move (the correlation with the true soft tissue's changes and the fraction
of sign flips, `evaluate.dynamics_stats`); and the effect of a static history (H_t
repeated, zero derivatives) on the 1-step error of the soft regions.

    python benchmarks/ablation.py [--scale 0.25] [--variants all]

All variants at the default scale write benchmarks/results/ablation.md (`results.write`);
a subset or another scale prints its table only.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import results

from data_synth.dataset import Dataset
from minimal_autoavatar.evaluate import Reference, evaluate, predictor_name, static_history_effect
from minimal_autoavatar.losses import TUTORIAL_STAGE1
from minimal_autoavatar.model import model_config
from minimal_autoavatar.train import StageConfig, get_config, load_model, train

SPLITS = ("interpolation", "extrapolation")
_HEIGHTS = ("prior", "sdf")  # the two heights terms (`train.StageConfig.losses`)


def variants(scale: float) -> dict[str, object]:
    """name -> TrainConfig: the tutorial recipe and one change at a time, every stage's
    iterations scaled by ``scale``. "The recipe before" is the one the pose-only models
    still train with (`train._tutorial`)."""
    base = get_config("tutorial")

    def scaled(stages):
        return tuple(
            dataclasses.replace(s, iterations=max(1, round(scale * s.iterations))) for s in stages
        )

    stages = scaled(base.stages)
    first, own, decoder = stages
    full = dataclasses.replace(base, stages=stages, checkpoint_every=10_000)
    n_enc = first.iterations + own.iterations
    igr_its = max(1, n_enc // 4)  # an IGR iteration costs several heights ones
    noise = first.history_noise
    paper_history = dataclasses.replace(
        full.model.encoder, history=3, pose_history=None, with_skin_acceleration=False
    )
    return {
        "tutorial recipe": full,
        "the paper's history (3 frames of heights, no skin acceleration)": dataclasses.replace(
            full, model=dataclasses.replace(full.model, encoder=paper_history)
        ),
        "no skin acceleration": dataclasses.replace(
            full,
            model=dataclasses.replace(
                full.model,
                encoder=dataclasses.replace(full.model.encoder, with_skin_acceleration=False),
            ),
        ),
        "no own-rollout stage": dataclasses.replace(full, stages=(first, decoder)),
        "decoder stage trains the encoder too (prior + sdf)": dataclasses.replace(
            full,
            stages=(first, own, dataclasses.replace(decoder, frozen=(), losses=_HEIGHTS)),
        ),
        "no history noise": dataclasses.replace(
            full, stages=tuple(dataclasses.replace(s, history_noise=0.0) for s in stages)
        ),
        "the recipe before (1-step sdf, 2-step rollouts, all noisy)": dataclasses.replace(
            full, stages=scaled(get_config("tutorial_pose").stages)
        ),
        "no prior feedback (the measured surface, as the paper)": dataclasses.replace(
            full, model=dataclasses.replace(full.model, feed_back_prior=False)
        ),
        "no hole filling": dataclasses.replace(
            full, model=dataclasses.replace(full.model, fill_holes=False)
        ),
        "no predicted change (sdf only, template prior)": dataclasses.replace(
            full,
            stages=(
                StageConfig(n_enc, 3e-4, TUTORIAL_STAGE1, losses=("sdf",), history_noise=noise),
            ),
            model=model_config("Ours", "tutorial", template_prior=True, fill_holes=True),
        ),
        "IGR losses (Eq. 3) instead of heights": dataclasses.replace(
            full,
            stages=(
                StageConfig(igr_its, 3e-4, TUTORIAL_STAGE1, losses=("igr",), history_noise=noise),
            ),
        ),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scale", type=float, default=0.25, help="of each stage's iterations")
    parser.add_argument("--variants", nargs="*", default=None, help="names (default: all)")
    args = parser.parse_args(argv)
    t_all, c_all = time.perf_counter(), time.process_time()
    ds = Dataset("tutorial")
    configs = variants(args.scale)
    names = args.variants or list(configs)
    subject = configs[names[0]].subject
    models, rows = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for i, name in enumerate(names):
            cfg = dataclasses.replace(configs[name], name=f"ablation{i}")
            t0, c0 = time.perf_counter(), time.process_time()
            path = train(cfg, out=Path(tmp) / cfg.name, restart=True, progress=False)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            model = load_model(path, ds)[0]
            models.append(model)
            its = "+".join(str(s.iterations) for s in cfg.stages)
            static = [static_history_effect(model, ds, subject, s) for s in SPLITS]
            rows.append([name, its, wall, cpu, *static])
            print(f"trained '{name}' ({its} iterations) in {wall:.0f} s wall, {cpu:.0f} s CPU")
    lines = [
        "| variant | iterations | train wall / CPU (s) | split | 1 step vs scan (mm) | 1 step vs "
        "true (mm) | 8 steps vs true (mm) | 30 steps vs true (mm) | static history, soft 1 step "
        "(mm) | 8-step correlation | 8-step sign flips |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    tpl = ds.template(subject)
    steps = (1, 8, 30)
    for split_i, split in enumerate(SPLITS):
        refs = [Reference("hold", tpl), Reference("template", tpl)]
        result = evaluate(refs, ds, subject, (split,), steps=steps, resolution=None)
        for name in ("Hold", "Template"):
            lines.append(
                f"| {name} | - | - | {split} | {result.value(name, split, 1, 'heights_mm'):.2f} | "
                + " | ".join(f"{result.value(name, split, k, 'oracle_mm'):.2f}" for k in steps)
                + " | - | - | - |"
            )
        truth = next(d for d in result.dynamics if d["predictor"] == "true surface")
        lines.append(
            f"| true surface | - | - | {split} | - | - | - | - | - | {truth['corr']:.2f} | "
            f"{100 * truth['flips']:.0f} % |"
        )
        for model, row in zip(models, rows, strict=True):
            r = evaluate([model], ds, subject, (split,), steps=steps, resolution=None)
            v = predictor_name(model)
            dyn = next(d for d in r.dynamics if d["predictor"] == v)
            lines.append(
                f"| {row[0]} | {row[1]} | {row[2]:.0f} / {row[3]:.0f} | {split} | "
                f"{r.value(v, split, 1, 'heights_mm'):.2f} | "
                + " | ".join(f"{r.value(v, split, k, 'oracle_mm'):.2f}" for k in steps)
                + f" | {row[4 + split_i]:+.2f} | "
                + f"{dyn['corr']:.2f} | {100 * dyn['flips']:.0f} % |"
            )
    table = "\n".join(lines) + "\n"
    print(table)
    if args.variants is None and args.scale == parser.get_default("scale"):
        wall, cpu = time.perf_counter() - t_all, time.process_time() - c_all
        results.write("ablation", table, "python benchmarks/ablation.py", wall, cpu)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
