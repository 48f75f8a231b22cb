"""Command line: ``python -m minimal_autoavatar COMMAND``, COMMAND one of:

demo            the README's main command: the tutorial dataset, the shipped model, a rollout
                beside the ground truth and the model's recorded metrics (in fast mode: the
                tiny dataset and a model trained on the spot)
heights         python -m minimal_autoavatar heights --preset tutorial: compute (or verify)
                the training targets, the signed heights on every raw scan (`targets`)
train           python -m minimal_autoavatar train --config tutorial [--device cpu|cuda|mps]
rollout         python -m minimal_autoavatar rollout [--checkpoint FILE] --motion one_leg_loose
export-model    python -m minimal_autoavatar export-model runs/tutorial/checkpoint.pt [--cache DIR]
evaluate        python -m minimal_autoavatar evaluate: the shipped models beside Template and
                Hold, 1 to 30 rollout steps, both splits, both metrics of Table 1 (Markdown, CSV
                and a plot in outputs/evaluate; rollouts cached in outputs/evaluate/cache)

Every command takes --data-root DIR (or --root DIR, or $AUTOAVATAR_DATA): where the datasets
live. A mistake (an unknown motion, a missing checkpoint, a checkpoint of other data or of
another config, a dataset that cannot be used) is answered with one line on stderr and
exit status 2. Every command is safe to run twice: a finished training says so and changes
nothing (--restart trains again), an export already made from the same checkpoint is left
alone (--force makes it again), and the other commands write the same files again.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from .settings import FIRST_NOTEBOOK, fast_mode

if TYPE_CHECKING:
    import numpy as np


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
) -> tuple[list[Path], dict[str, np.ndarray]]:
    """Roll the model out for n frames from ``start`` (fed the dataset's heights of the T frames
    before it), write its meshes and the GIF beside the true surface (`rollout.write_rollout`),
    and ``rollout_error.png``: per frame, the mean distance from the true surface's vertices to
    the prediction's mesh, beside Hold's and Template's on the same frames. Returns (the
    paths, {predictor: (n,) mean distances, mm})."""
    import numpy as np

    from . import viz
    from .evaluate import Reference, predictor_name, rollout_predictor
    from .metrics import scan_to_mesh_distance
    from .rollout import rollout, write_rollout
    from .targets import scan_heights

    seq = ds.sequence(subject, motion)
    T = model.history
    scan_h = scan_heights(ds, subject, motion)
    result = rollout(
        model,
        seq.fit_quats,
        seq.fit_trans,
        start,
        n,
        history=scan_h[start - T : start],
        mesh_resolution=resolution,
        progress=True,
        measure_frames=(),  # the meshes are what is shown (a model fed back its own heights
        # measures them whatever this says)
    )
    tpl = ds.template(subject)
    truth, faces = ds.true_surface(subject, motion)[start : start + n].numpy(), tpl.faces.numpy()
    paths = write_rollout(result, out, truth, faces)

    def mean_mm(k: int, mesh) -> float:  # step k (1-based): the true surface to a mesh
        return 1e3 * float(scan_to_mesh_distance(truth[k - 1], *mesh).mean())

    steps = range(1, n + 1)
    errors = {predictor_name(model): [mean_mm(k, result.meshes[k - 1]) for k in steps]}
    for kind in ("hold", "template"):
        reference = Reference(kind, tpl)
        _, meshes, _ = rollout_predictor(reference, seq, scan_h, start, n, None, mesh_steps=steps)
        errors[predictor_name(reference)] = [mean_mm(k, meshes[k]) for k in steps]
    png = out / "rollout_error.png"
    tmp = out / "rollout_error.tmp.png"
    viz.error_per_frame(
        errors, result.frames, tmp, "mean distance (mm)",
        f"the true surface to each prediction, {subject}/{motion}",
    )  # fmt: skip
    os.replace(tmp, png)
    return [*paths, png], {name: np.asarray(e) for name, e in errors.items()}


def rollout_command(
    checkpoint: Path | None,
    motion: str,
    start: int,
    frames: int,
    resolution: int,
    out: Path,
    device: str = "cpu",
    data_root: Path | None = None,
) -> int:
    from data_synth.dataset import Dataset, get_config

    from .pretrained import SHIPPED
    from .train import TrainConfig, load_checkpoint, load_model

    checkpoint = checkpoint or SHIPPED
    config = TrainConfig.from_dict(load_checkpoint(checkpoint)["config"])
    data = get_config(config.dataset)  # the names, checked before the data is loaded
    _choose("--motion", motion, data.motions, f"the motions of the '{config.dataset}' dataset")
    if frames < 1:
        raise UsageError(f"--frames must be at least 1, got {frames}.")
    if not start < data.n_frames:
        raise UsageError(
            f"--start must be below {data.n_frames} (the frames of a '{config.dataset}' "
            f"sequence), got {start}."
        )
    ds = Dataset(config.dataset, data_root, sequences=[(config.subject, motion)])
    model, _ = load_model(checkpoint, ds, device)
    subject = config.subject
    start = max(start, model.history)
    frames = min(frames, ds.sequence(subject, motion).n_frames - start)
    print(f"rollout of {subject}/{motion}, frames {start}..{start + frames - 1}, from {checkpoint}")
    paths, errors = _rollout_and_write(model, ds, subject, motion, start, frames, resolution, out)
    print(f"wrote {len(paths) - 2} PLY files, {paths[-2]} and {paths[-1]}")
    _print_errors(errors)
    return 0


def _print_errors(errors: dict[str, np.ndarray]) -> None:
    """One line: each predictor's mean distance to the true surface over the rollout."""
    print(
        "      mean distance to the true surface over the frames: "
        + ", ".join(f"{name} {e.mean():.2f} mm" for name, e in errors.items())
    )


def demo(out: Path, data_root: Path | None = None) -> int:
    from data_synth.dataset import Dataset
    from data_synth.dataset import get_config as get_data_config
    from data_synth.stats import dynamics_table

    from .evaluate import Reference, evaluate
    from .pretrained import check_sequences, check_shipped, load_tutorial_model
    from .targets import scan_heights
    from .train import get_config, load_model, train

    t0 = time.perf_counter()
    preset = "tiny" if fast_mode() else "tutorial"  # the dataset, and the config trained on it
    subject = get_config(preset).subject
    motion = dict(get_data_config(preset).extrapolation_motion)[subject]
    starts = {}  # when each step began, for the times printed at the end

    def step(name: str, line: str) -> None:
        starts[name] = time.perf_counter()
        print(f"[{len(starts)}/4] {line}")

    step("dataset", f"dataset '{preset}'")
    # The shipped model needs only the sequences the demo shows and checks (a model trained
    # on the spot needs its training clips: all of them)
    sequences = None if fast_mode() else [(subject, motion), *check_sequences(subject)]
    ds = Dataset(preset, data_root, sequences=sequences)
    print(f"      {ds}")
    for split, clips in ds.splits.items():
        print(f"      {split:13s} {sum(c.n_frames for c in clips):5d} frames in {len(clips)} clips")
    if sequences is not None:
        print(
            f"      the demo reads {len(sequences)} of its "
            f"{len(ds.config.subjects) * len(ds.config.motions)} sequences; the notebooks (or "
            "`make data`) build the others"
        )
    print(dynamics_table(ds))
    scan_heights(ds, subject, motion)  # the targets (computed once, cached beside the data)

    if fast_mode():
        step("model", "fast mode: training the 'tiny' config on the spot (seconds)")
        ckpt = train(get_config(preset), out / "run_tiny", dataset_root=data_root, restart=True)
        model, meta = load_model(ckpt, ds)
    else:
        step("model", "the shipped tutorial model")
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
    n = 8 if fast_mode() else 40
    start = 10 if fast_mode() else 20
    step("rollout", f"rollout of {n} frames on the unseen motion {subject}/{motion}")
    resolution = 64 if fast_mode() else 128
    paths, errors = _rollout_and_write(
        model, ds, subject, motion, start, n, resolution, out / "rollout"
    )
    print(f"      wrote {len(paths) - 2} PLY meshes, {paths[-2]} and {paths[-1]}")
    _print_errors(errors)

    step("metrics", "metrics")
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
            max_rollouts=3,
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
    ends = [*list(starts.values())[1:], time.perf_counter()]
    print(
        f"done in {ends[-1] - t0:.0f} s ("
        + ", ".join(f"{n} {e - s:.0f} s" for (n, s), e in zip(starts.items(), ends, strict=True))
        + ")."
    )
    print(
        f"open {paths[-2]} (the prediction coloured by its distance to the true surface, beside "
        f"it) and {paths[-1]} (the mean distance per frame, beside Hold and Template).\n"
        f"next: the first notebook, {FIRST_NOTEBOOK}: make lab (or: jupyter lab "
        f"notebooks/{FIRST_NOTEBOOK})"
    )
    return 0


def evaluate_command(
    out: Path,
    resolution: int | None,
    max_rollouts: int | None,
    data_root: Path | None = None,
    steps: list[int] | None = None,
    cache: Path | None = None,
    jobs: int = 1,
    models: list[str] | None = None,
) -> int:
    from data_synth.dataset import Dataset

    from .evaluate import STEPS
    from .pretrained import SHIPPED_NAMES, evaluate_shipped

    checked = [("--resolution", resolution), ("--max-rollouts", max_rollouts), ("--jobs", jobs)]
    for option, value in checked + [("--steps", k) for k in steps or ()]:
        if value is not None and value < 1:
            raise UsageError(f"{option} must be at least 1, got {value}.")
    unknown = [m for m in models or () if m not in SHIPPED_NAMES]
    if unknown:
        raise UsageError(f"--models must be some of {list(SHIPPED_NAMES)}, got {unknown}.")
    names = tuple(n for n in SHIPPED_NAMES if n in models) if models else SHIPPED_NAMES
    t0 = time.perf_counter()
    ds = Dataset("tutorial", data_root)
    fast = fast_mode()
    steps = tuple(steps) if steps else (1, 2, 4) if fast else STEPS
    resolution = resolution or (64 if fast else 128)
    max_rollouts = max_rollouts or (1 if fast else None)
    print(
        f"evaluating {', '.join(names)}, Template and Hold, meshes at {resolution}^3"
        + (f", at most {max_rollouts} rollouts per split (fast mode)" if fast else "")
        + (f"; rollouts already evaluated are read from {cache}" if cache else "")
    )
    result = evaluate_shipped(
        ds, steps, resolution, max_rollouts, progress=True, cache=cache, jobs=jobs, names=names
    )
    print(result.tables())
    print(
        "seconds (wall / CPU): "
        + ", ".join(f"{s} {w:.0f} / {c:.0f}" for s, (w, c) in result.seconds.items())
    )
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


def _same_export(target: Path, state: dict, log_csv: Path) -> bool:
    """Whether ``target`` (with its .json and log beside it) is what exporting the checkpoint
    ``state`` writes: the same weights, config, data, code and training log."""
    import torch

    from .pretrained import training_log
    from .train import CheckpointError, load_checkpoint

    info_path = target.with_suffix(".json")
    if not (target.exists() and info_path.exists()):
        return False
    try:
        shipped = load_checkpoint(target)
        info = json.loads(info_path.read_text())
    except (CheckpointError, ValueError):
        return False
    log = training_log(target)
    if log_csv.exists() and not (log.exists() and log.read_bytes() == log_csv.read_bytes()):
        return False
    keys = ("config", "stage", "iteration", "seconds", "dataset", "template", "code_version")
    if any(shipped.get(k) != state.get(k) for k in keys):
        return False
    from .pretrained import shipped_weights

    weights, exported = shipped_weights(state["model"]), shipped.get("model", {})
    if weights.keys() != exported.keys():
        return False
    if not all(torch.equal(weights[k], exported[k]) for k in weights):
        return False
    # the .json is the metadata of this very file, not of an export cut short before it
    return json.dumps(info.get("metadata"), sort_keys=True) == json.dumps(
        shipped.get("metadata"), sort_keys=True
    )


def export_command(
    checkpoint: Path,
    out: Path | None,
    data_root: Path | None,
    force: bool = False,
    cache: Path | None = None,
) -> int:
    from .pretrained import SHIPPED_NAMES, export_model, shipped_path
    from .train import load_checkpoint

    state = load_checkpoint(checkpoint)
    name = state["config"]["name"]
    if out is None and name not in SHIPPED_NAMES:
        raise UsageError(
            f"the config '{name}' of {checkpoint} has no shipped model (those are "
            f"{list(SHIPPED_NAMES)}): pass --out FILE.pt."
        )
    target = Path(out) if out is not None else shipped_path(name)
    if not force and _same_export(target, state, Path(checkpoint).parent / "log.csv"):
        print(
            f"{target} is already the export of {checkpoint} (same weights, config, data, code "
            "and log); nothing to do (--force exports it again)."
        )
        return 0
    path = export_model(checkpoint, target, dataset_root=data_root, cache=cache)
    print(f"wrote {path} and {path.with_suffix('.json')}")
    print(json.dumps(json.loads(path.with_suffix(".json").read_text())["metadata"], indent=1))
    return 0


class UsageError(ValueError):
    """A command-line value that does not fit: the message names it and the valid ones."""


def _choose(option: str, value: str, choices, what: str) -> None:
    if value not in choices:
        raise UsageError(f"{option} must be one of {list(choices)} ({what}), got {value!r}.")


def _check_device(device: str) -> None:
    import torch

    kind = device.split(":")[0]
    if kind not in ("cpu", "cuda", "mps"):
        raise UsageError(f"--device must be cpu, cuda (or cuda:N) or mps, got {device!r}.")
    available = {
        "cpu": True,
        "cuda": torch.cuda.is_available(),
        "mps": torch.backends.mps.is_available(),
    }
    if not available[kind]:
        raise UsageError(
            f"--device {device}: this PyTorch sees no {kind} device here; use --device cpu "
            f"(or install a PyTorch build for {kind})."
        )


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

    from .train import CONFIGS

    t = sub.add_parser("train", help="staged training of a config (resumes; --restart)")
    t.add_argument("--config", default="tutorial", choices=list(CONFIGS))
    t.add_argument("--device", default="cpu", help="cpu, cuda or mps")
    t.add_argument("--out", type=Path, default=None, help="run folder (default runs/CONFIG)")
    t.add_argument("--restart", action="store_true", help="ignore an existing checkpoint")
    t.add_argument(
        "--quiet", action="store_true",
        help="no progress bars: one line when it starts and one when it ends",
    )  # fmt: skip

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
    e.add_argument("--force", action="store_true", help="export even when already exported")
    e.add_argument(
        "--cache",
        type=Path,
        default=None,
        help="keep the evaluation's rollouts in DIR, where benchmarks/evaluate.py --cache DIR "
        "(make evaluate) reads them instead of evaluating the model again",
    )

    v = sub.add_parser("evaluate", help="every shipped model beside Template and Hold")
    v.add_argument("--out", type=Path, default=Path("outputs/evaluate"))
    v.add_argument("--resolution", type=int, default=None, help="marching-cubes grid")
    v.add_argument("--max-rollouts", type=int, default=None, help="per split (a quick look)")
    v.add_argument(
        "--steps",
        type=int,
        nargs="+",
        default=None,
        help="rollout lengths (default: 1 2 4 8 16 30; in fast mode 1 2 4)",
    )
    v.add_argument(
        "--cache", type=Path, default=None,
        help="where each model's rollouts are kept, so that a second run evaluates only what "
        "changed (default: OUT/cache)",
    )  # fmt: skip
    v.add_argument("--no-cache", action="store_true", help="evaluate everything again")
    v.add_argument(
        "--models", nargs="+", default=None, metavar="NAME",
        help="some of the shipped models (default: all of them: "
        "minimal_autoavatar.pretrained.SHIPPED_NAMES)",
    )  # fmt: skip
    v.add_argument(
        "--jobs", type=int, default=os.cpu_count() or 1,
        help="rollouts evaluated at once, each in its own process (default: the cores)",
    )  # fmt: skip
    for p in (d, h, t, r, e, v):
        p.add_argument(
            "--data-root", "--root", dest="data_root", type=Path, default=None,
            help="where the datasets live (default: $AUTOAVATAR_DATA or data/)",
        )  # fmt: skip
    args = parser.parse_args(argv)
    from data_synth.__main__ import report  # the world's: one line on stderr, exit 2
    from data_synth.dataset import DatasetError

    from .train import CheckpointError

    try:
        return _run(args)
    except (CheckpointError, DatasetError, ValueError, OSError) as err:  # a user's mistake
        return report(err, parser.prog, "--checkpoint, --out and --data-root")


def _run(args) -> int:
    if args.command == "demo":
        return demo(args.out, args.data_root)
    if args.command == "heights":
        return heights_command(args.preset, args.data_root)
    if args.command == "train":
        from .train import train

        _check_device(args.device)
        checkpoint = (args.out or Path("runs") / args.config) / "checkpoint.pt"
        before = checkpoint.stat().st_mtime_ns if checkpoint.exists() else None
        t0 = time.perf_counter()
        if args.quiet:
            print(f"training '{args.config}' ({checkpoint.parent}/log.csv shows its progress)")
        try:
            path = train(
                args.config, args.out, args.device, args.data_root, args.restart,
                progress=not args.quiet,
            )  # fmt: skip
        except KeyboardInterrupt:
            print(
                f"interrupted: the same command resumes from the last checkpoint ({checkpoint})",
                file=sys.stderr,
            )
            return 130
        if path.stat().st_mtime_ns != before:  # trained (a finished run said so instead)
            minutes = (time.perf_counter() - t0) / 60
            print(f"checkpoint: {path}" + (f" ({minutes:.1f} min)" if args.quiet else ""))
        return 0
    if args.command == "rollout":
        _check_device(args.device)
        return rollout_command(
            args.checkpoint, args.motion, args.start, args.frames, args.resolution, args.out,
            args.device, args.data_root,
        )  # fmt: skip
    if args.command == "evaluate":
        cache = None if args.no_cache else args.cache or args.out / "cache"
        return evaluate_command(
            args.out, args.resolution, args.max_rollouts, args.data_root, args.steps, cache,
            args.jobs, args.models,
        )  # fmt: skip
    return export_command(args.checkpoint, args.out, args.data_root, args.force, args.cache)
