"""Command line of the procedural world.

python -m data_synth build --preset tutorial [--root DIR] [--if-needed]
python -m data_synth info [--root DIR]
python -m data_synth stats --preset tutorial [--root DIR]
python -m data_synth export --preset tiny --subject A --motion jumping_jacks --frame 10 --out DIR

--root DIR (before or after the command) or $AUTOAVATAR_DATA: where the datasets live.
A mistake (an unknown subject or motion, a frame out of range, a dataset that cannot be
used) is answered with one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from . import dataset


def _info(root: Path) -> int:
    print(f"data root: {root}  (set by --root, ${dataset.DATA_ENV} or the default)")
    for preset, config in dataset.PRESETS.items():
        folder = root / preset
        problems = dataset.verify(preset, root, check_hashes=True)
        if not (folder / "manifest.json").exists():
            print(f"  {preset:9s} not built  (python -m data_synth build --preset {preset})")
            continue
        waiting = [p for p in problems if p.endswith(dataset.NOT_BUILT)]
        status = "ok" if not problems else "NEEDS REBUILD: " + "; ".join(problems)
        if problems and len(waiting) == len(problems):  # a build in parts
            status = f"ok, {len(waiting) // 2} sequence(s) not built yet (built when needed)"
        try:
            files = json.loads((folder / "manifest.json").read_text()).get("files", {})
            size = sum(f["bytes"] for f in files.values()) / 2**20
        except (ValueError, TypeError, KeyError, AttributeError):  # the problems name it
            print(f"  {preset:9s} {status}")
            continue
        n = len(config.subjects) * len(config.motions)
        print(
            f"  {preset:9s} {n} sequences x {config.n_frames} frames, {size:.1f} MiB, "
            f"template '{config.template_size}', {status}"
        )
        for split, clips in dataset.splits(config).items():
            frames = sum(c.n_frames for c in clips)
            names = ", ".join(f"{c.subject}/{c.motion}[{c.start}:{c.stop}]" for c in clips)
            print(f"      {split:13s} {frames:5d} frames: {names}")
    return 0


def _export(args) -> int:
    from .body import template_to_trimesh
    from .scanner import scan_to_trimesh

    config = dataset.get_config(args.preset)  # checked before a missing dataset is built
    _choose("--subject", args.subject, config.subjects, f"the subjects of '{args.preset}'")
    _choose("--motion", args.motion, config.motions, f"the motions of '{args.preset}'")
    if not 0 <= args.frame < config.n_frames:
        raise UsageError(
            f"--frame must be in [0, {config.n_frames}) (the frames of a '{args.preset}' "
            f"sequence), got {args.frame}."
        )
    ds = dataset.Dataset(args.preset, args.root)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = f"{args.subject}_{args.motion}_{args.frame:04d}"
    template = ds.template(args.subject)
    scan = ds.scan(args.subject, args.motion, args.frame)
    scan_to_trimesh(scan).export(out / f"{stem}_scan.ply")
    true = ds.true_surface(args.subject, args.motion)[args.frame]
    fit, _ = ds.fitted_body(args.subject, args.motion)
    # each OBJ names its own material file, so exports in one folder do not overwrite
    for name, verts in ((f"{stem}_true", true), (f"{stem}_fit", fit[args.frame]),
                        (f"{args.subject}_template", None)):  # fmt: skip
        mesh = template_to_trimesh(template, verts)
        mesh.export(out / f"{name}.obj", mtl_name=f"{name}.mtl")
    for p in sorted(out.glob(f"{stem}_*")) + [out / f"{args.subject}_template.obj"]:
        print(f"wrote {p}")
    return 0


class UsageError(ValueError):
    """A command-line value that does not fit: the message names it and the valid ones."""


def _choose(option: str, value: str, choices, what: str) -> None:
    if value not in choices:
        raise UsageError(f"{option} must be one of {list(choices)} ({what}), got {value!r}.")


# What a user's mistake raises: each message says what is wrong and what to do.
USER_ERRORS = (dataset.DatasetError, ValueError, OSError)


def report(err: BaseException, prog: str, paths: str) -> int:
    """One line on stderr for a user's mistake (no traceback); the exit status, 2.
    paths: the options that name files, for the hint after a file-system error."""
    if isinstance(err, OSError) and err.filename:
        message = f"cannot use {err.filename}: {err.strerror}; check {paths}."
    else:
        message = " ".join(str(err).split())
    print(f"{prog}: error: {message}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m data_synth",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--root", type=Path, default=None, help="data folder (default: see info)")
    sub = parser.add_subparsers(dest="command", required=True)
    b = sub.add_parser("build", help="generate a preset's dataset")
    b.add_argument("--preset", default="tutorial", choices=sorted(dataset.PRESETS))
    b.add_argument(
        "--if-needed",
        action="store_true",
        help="only when the files on disk are missing, stale or corrupt (checks the manifest)",
    )
    i = sub.add_parser("info", help="what is on disk, and whether it is usable")
    s = sub.add_parser("stats", help="measured scan noise, holes and dynamics of a preset")
    s.add_argument("--preset", default="tutorial", choices=sorted(dataset.PRESETS))
    s.add_argument("--frames", type=int, default=4, help="frames re-scanned per sequence")
    e = sub.add_parser("export", help="write one frame's scan (PLY) and surfaces (OBJ)")
    e.add_argument("--preset", default="tutorial", choices=sorted(dataset.PRESETS))
    e.add_argument("--subject", default="A")
    e.add_argument("--motion", default="jumping_jacks")
    e.add_argument("--frame", type=int, default=40)
    e.add_argument("--out", default="outputs/export")
    for p in (b, i, s, e):  # --root also accepted after the command
        p.add_argument("--root", type=Path, default=argparse.SUPPRESS, help="data folder")
    args = parser.parse_args(argv)
    try:
        return _run(args)
    except USER_ERRORS as err:
        return report(err, parser.prog, f"--root (or ${dataset.DATA_ENV}) and --out")


def _run(args) -> int:
    root = Path(args.root) if args.root else dataset.default_root()
    if args.command == "build":
        if not args.if_needed:
            dataset.build(args.preset, root)
        elif not dataset.repair(args.preset, root):  # only what is missing, stale or corrupt
            print(f"{args.preset}: up to date at {root / args.preset} (manifest verified)")
        return 0
    if args.command == "info":
        return _info(root)
    if args.command == "stats":
        from .stats import print_stats

        if args.frames < 1:
            raise UsageError(f"--frames must be at least 1 (frames re-scanned), got {args.frames}.")
        print_stats(dataset.Dataset(args.preset, root), frames_per_sequence=args.frames)
        return 0
    args.root = root
    return _export(args)


if __name__ == "__main__":
    sys.exit(main())
