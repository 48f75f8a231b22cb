"""Command line: ``python -m minimal_autoavatar COMMAND``, COMMAND one of:

demo            the README's main command: the tutorial dataset, the shipped model, a rollout
                beside the ground truth and the model's recorded metrics (in fast mode: the
                tiny dataset and a model trained on the spot)
heights         python -m minimal_autoavatar heights --preset tutorial: compute (or verify)
                the training targets, the signed heights on every raw scan (`targets`)
train           python -m minimal_autoavatar train --config tutorial [--device cpu|cuda|mps]
rollout         python -m minimal_autoavatar rollout [--checkpoint FILE] --motion one_leg_loose
export-model    python -m minimal_autoavatar export-model runs/tutorial/checkpoint.pt
evaluate        python -m minimal_autoavatar evaluate: the shipped models beside Template and
                Hold, 1 to 30 rollout steps, both splits (Markdown and CSV in outputs/evaluate)
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from .settings import fast_mode


def _print_metrics(metadata: dict) -> None:
    m = metadata["metadata"]["metrics"]
    print(f"      recorded at export, meshes at {m['resolution']}^3 (mm):")
    print("      split          steps  rollouts  scan-to-prediction  noise floor  vs true surface")
    for r in m["rows"]:
        print(
            f"      {r['split']:13s}  {r['k']:5d}  {r['n']:8d}  {r['scan_mm']:18.2f}  "
            f"{r['floor_mm']:11.2f}  {r['oracle_mm']:15.2f}"
        )


def _rollout_and_write(
    model, ds, subject: str, motion: str, start: int, n: int, resolution: int, out: Path
) -> list[Path]:
    """Roll the model out for n frames from ``start`` (fed the dataset's heights of the T frames
    before it) and write its meshes beside the true surface (`rollout.write_rollout`)."""
    from .rollout import rollout, write_rollout
    from .targets import scan_heights

    seq = ds.sequence(subject, motion)
    T = model.history
    result = rollout(
        model,
        seq.fit_quats,
        seq.fit_trans,
        start,
        n,
        history=scan_heights(ds, subject, motion)[start - T : start],
        mesh_resolution=resolution,
        progress=True,
    )
    truth = ds.true_surface(subject, motion)[start : start + n].numpy()
    return write_rollout(result, out, truth, ds.template(subject).faces.numpy())


def rollout_command(
    checkpoint: Path | None,
    motion: str,
    start: int,
    frames: int,
    resolution: int,
    out: Path,
    device: str = "cpu",
) -> int:
    from data_synth.dataset import Dataset

    from .pretrained import SHIPPED
    from .train import TrainConfig, load_checkpoint, load_model

    checkpoint = checkpoint or SHIPPED
    config = TrainConfig.from_dict(load_checkpoint(checkpoint)["config"])
    ds = Dataset(config.dataset)
    model, _ = load_model(checkpoint, ds, device)
    subject = config.subject
    start = max(start, model.history)
    frames = min(frames, ds.sequence(subject, motion).n_frames - start)
    print(f"rollout of {subject}/{motion}, frames {start}..{start + frames - 1}, from {checkpoint}")
    paths = _rollout_and_write(model, ds, subject, motion, start, frames, resolution, out)
    print(f"wrote {len(paths) - 1} PLY files and {paths[-1]}")
    return 0


def demo(out: Path) -> int:
    from data_synth.dataset import Dataset
    from data_synth.stats import dynamics_table

    from .evaluate import Reference, evaluate
    from .pretrained import check_shipped, load_tutorial_model
    from .train import get_config, load_model, train

    t0 = time.perf_counter()
    preset = "tiny" if fast_mode() else "tutorial"
    print(f"[1/4] dataset '{preset}'")
    ds = Dataset(preset)
    print(f"      {ds}")
    for split, clips in ds.splits.items():
        print(f"      {split:13s} {sum(c.n_frames for c in clips):5d} frames in {len(clips)} clips")
    print(dynamics_table(ds))

    if fast_mode():
        print("[2/4] fast mode: training the 'tiny' config on the spot (seconds)")
        ckpt = train(get_config("tiny"), out=out / "run_tiny", restart=True)
        model, meta = load_model(ckpt, ds)
    else:
        print("[2/4] the shipped tutorial model")
        model, meta = load_tutorial_model(ds)
        tr = meta["metadata"]["training"]
        print(
            f"      trained by `{meta['metadata']['made_by'][0]}` in "
            f"{meta['metadata']['train_seconds'] / 60:.1f} min: "
            + ", ".join(
                f"{k} {v['iterations']} it at {v['iterations_per_second']:.2f} it/s"
                for k, v in tr.items()
            )  # fmt: skip
        )
    subject = get_config(meta["config"]["name"]).subject

    motion = dict(ds.config.extrapolation_motion)[subject]
    n = 8 if fast_mode() else 40
    start = 10 if fast_mode() else 20
    print(f"[3/4] rollout of {n} frames on the unseen motion {subject}/{motion}")
    resolution = 64 if fast_mode() else 128
    paths = _rollout_and_write(model, ds, subject, motion, start, n, resolution, out / "rollout")
    print(f"      wrote {len(paths) - 1} PLY meshes and {paths[-1]}")

    print("[4/4] metrics")
    if fast_mode():
        tpl = ds.template(subject)
        e = evaluate(
            [Reference("template", tpl), Reference("hold", tpl), model],
            ds,
            subject,
            ("extrapolation",),
            steps=(1, 2),
            every=10,
            resolution=64,
        )
        print("      (a model trained for seconds: the numbers only show the pipeline runs)")
        print("      " + e.markdown().replace("\n", "\n      "))
    else:
        _print_metrics(meta)
        recorded, measured = check_shipped(model, ds, meta)
        print(
            f"      quick check, 1 step: recorded {recorded['scan_mm']:.3f} mm, measured now "
            f"{measured['scan_mm']:.3f} mm; the full comparison: python -m minimal_autoavatar "
            "evaluate"
        )
    print(f"done in {time.perf_counter() - t0:.0f} s.")
    return 0


def evaluate_command(out: Path, resolution: int | None, max_rollouts: int | None) -> int:
    from data_synth.dataset import Dataset

    from .evaluate import STEPS, Reference, evaluate
    from .pretrained import SHIPPED_NAMES, load_shipped

    t0 = time.perf_counter()
    ds = Dataset("tutorial")
    loaded = [load_shipped(name, ds) for name in SHIPPED_NAMES]
    models = [model for model, _ in loaded]
    subject = loaded[0][1]["config"]["subject"]
    tpl = ds.template(subject)
    fast = fast_mode()
    steps = (1, 2, 4, 8) if fast else STEPS
    resolution = resolution or (64 if fast else 128)
    max_rollouts = max_rollouts or (2 if fast else None)
    predictors = [Reference("template", tpl), Reference("hold", tpl), *models[::-1]]
    print(
        f"evaluating {', '.join(m.config.variant for m in models)}, Template and Hold on "
        f"subject {subject}, meshes at {resolution}^3"
        + (f", at most {max_rollouts} rollouts per split (fast mode)" if fast else "")
    )
    result = evaluate(
        predictors, ds, subject, steps=steps, resolution=resolution,
        max_rollouts=max_rollouts, progress=True,
    )  # fmt: skip
    print(result.markdown())
    paths = result.write(out)
    print(f"wrote {', '.join(str(p) for p in paths)} in {time.perf_counter() - t0:.0f} s")
    return 0


def heights_command(preset: str, root: Path | None) -> int:
    from data_synth.dataset import Dataset

    from . import targets

    ds = Dataset(preset, root)
    problems, broken = targets.check(ds)
    if not problems and not broken:
        print(f"signed heights of '{preset}': up to date at {targets.folder(ds)} (verified)")
        return 0
    targets.ScanHeights(ds)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m minimal_autoavatar",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="the tutorial pipeline, end to end")
    d.add_argument("--out", type=Path, default=Path("outputs/demo"))

    h = sub.add_parser("heights", help="compute or verify the signed heights of a preset")
    h.add_argument("--preset", default="tutorial", help="a data_synth preset")
    h.add_argument("--data-root", type=Path, default=None, help="where the datasets live")

    from .train import CONFIGS

    t = sub.add_parser("train", help="staged training of a config (resumes; --restart)")
    t.add_argument("--config", default="tutorial", choices=list(CONFIGS))
    t.add_argument("--device", default="cpu", help="cpu, cuda or mps")
    t.add_argument("--out", type=Path, default=None, help="run folder (default runs/CONFIG)")
    t.add_argument("--restart", action="store_true", help="ignore an existing checkpoint")
    t.add_argument("--data-root", type=Path, default=None, help="where the datasets live")

    r = sub.add_parser("rollout", help="roll a model out on a sequence; PLY meshes and a GIF")
    r.add_argument("--checkpoint", type=Path, default=None, help="default: the shipped model")
    r.add_argument("--motion", default="one_leg_loose")
    r.add_argument("--start", type=int, default=20, help="first predicted frame")
    r.add_argument("--frames", type=int, default=60)
    r.add_argument("--resolution", type=int, default=128, help="marching-cubes grid")
    r.add_argument("--device", default="cpu")
    r.add_argument("--out", type=Path, default=Path("outputs/rollout"))

    e = sub.add_parser("export-model", help="evaluate a finished run and write the shipped file")
    e.add_argument("checkpoint", type=Path)
    e.add_argument("--out", type=Path, default=None, help="default: the shipped model's path")

    v = sub.add_parser("evaluate", help="every shipped model beside Template and Hold")
    v.add_argument("--out", type=Path, default=Path("outputs/evaluate"))
    v.add_argument("--resolution", type=int, default=None, help="marching-cubes grid")
    v.add_argument("--max-rollouts", type=int, default=None, help="per split (a quick look)")
    args = parser.parse_args(argv)

    if args.command == "demo":
        return demo(args.out)
    if args.command == "heights":
        return heights_command(args.preset, args.data_root)
    if args.command == "train":
        from .train import train

        path = train(args.config, args.out, args.device, args.data_root, args.restart)
        print(f"checkpoint: {path}")
        return 0
    if args.command == "rollout":
        return rollout_command(
            args.checkpoint, args.motion, args.start, args.frames, args.resolution, args.out,
            args.device,
        )  # fmt: skip
    if args.command == "evaluate":
        return evaluate_command(args.out, args.resolution, args.max_rollouts)
    from .pretrained import export_model

    path = export_model(args.checkpoint, args.out)
    print(f"wrote {path} and {path.with_suffix('.json')}")
    print(json.dumps(json.loads(path.with_suffix(".json").read_text())["metadata"], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
