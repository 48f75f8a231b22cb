"""Command line: ``python -m minimal_autoavatar demo``.

``demo`` is the main job of the README: build (or verify) the tutorial dataset, then
run every later stage of the pipeline that exists, and say plainly which stages do not
exist yet rather than pretend.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from .settings import pick

NOT_YET = (
    "training (stage 1 teacher forcing, stage 2 rollout), the shipped tutorial model, "
    "autoregressive rollout and the Table 1 metrics"
)


def demo(out: Path, preset: str | None = None) -> int:
    from data_synth.dataset import Dataset
    from data_synth.stats import dynamics_table

    from . import viz

    preset = preset or pick("tutorial", "tiny")
    t0 = time.perf_counter()
    print(f"[1/2] dataset '{preset}'")
    ds = Dataset(preset)
    print(f"      {ds}")
    for split, clips in ds.splits.items():
        print(f"      {split:13s} {sum(c.n_frames for c in clips):5d} frames in {len(clips)} clips")
    print(dynamics_table(ds))

    print("[2/2] animation of a ground-truth sequence (true surface beside the fitted template)")
    out.mkdir(parents=True, exist_ok=True)
    subject, motion = ds.config.subjects[-1], "jumping_jacks"
    true = ds.true_surface(subject, motion).numpy()
    fit, _ = ds.fitted_body(subject, motion)
    dyn = ds.sequence(subject, motion).dynamic_offsets.numpy() * 1000.0
    faces = ds.template(subject).faces
    path = viz.animate(
        [true, fit.numpy()],
        faces,
        out / f"{subject}_{motion}.gif",
        fps=20,
        scalars=[dyn, None],
        scalar_title="dynamic offset (mm)",
        clim=(-20, 20),
        stride=3,
        titles=["true surface", "fitted template"],
    )
    print(f"      wrote {path}")
    print(f"done in {time.perf_counter() - t0:.0f} s.")
    print(f"Not implemented yet, so not run: {NOT_YET}.")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m minimal_autoavatar")
    sub = parser.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="the tutorial pipeline, end to end")
    d.add_argument("--out", type=Path, default=Path("outputs/demo"))
    d.add_argument(
        "--preset", default=None, help="dataset preset (default: tutorial; tiny in fast mode)"
    )
    args = parser.parse_args(argv)
    return demo(args.out, args.preset)


if __name__ == "__main__":
    sys.exit(main())
