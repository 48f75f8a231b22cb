"""What the cameras' resolution costs and buys: the per-frame work of a dataset build, and
the ground-truth heights it gives, for several image sizes of the same rig.

Per frame a build scans the true surface and samples surface points on the scan
(`data_synth.dataset.build_frame`), and the method measures the fitted template's signed
heights on the scan, its training targets (`minimal_autoavatar.targets`). This script does
both on frames of a dataset, with the dataset's frame seeds, for each image size, and
reports:

- ms / frame: median over rounds of the CPU time (``time.process_time``, which leaves out
  the time the hypervisor takes) of those three steps, one thread; the sizes take turns
  within each round, so a slow stretch of the machine slows them all;
- scan points per frame (median);
- |h_scan - h_true|: the heights measured on the raw scan against the heights of the same
  rays on the noiseless true surface (closed, template topology), over the rays that find
  the surface on both (mean and 95th percentile, mm): what depth noise, sheet overlap and
  the scan's triangles do to stage 1's training targets;
- lost: the fraction of rays that find the true surface but not the scan (holes, grazing
  dropout, the silhouette's ragged edge), which get h_min.

    python benchmarks/scan_resolution.py             # tutorial dataset, A/jumping_jacks
    python benchmarks/scan_resolution.py --sizes 96x72 128x96 --frames 20 --rounds 5
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
import torch

from data_synth.dataset import Dataset, _frame_rngs, build_frame
from minimal_autoavatar.observer import H_MIN, signed_heights_from_mesh


def image_size(text: str) -> tuple[int, int]:
    """'96x72' (height x width, the order of ScannerConfig.image_size) -> (96, 72)."""
    try:
        height, width = (int(v) for v in text.lower().split("x"))
    except ValueError:
        msg = f"sizes are HEIGHTxWIDTH, e.g. 96x72; got {text!r}"
        raise argparse.ArgumentTypeError(msg) from None
    return height, width


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="tutorial")
    parser.add_argument("--subject", default="A")
    parser.add_argument("--motion", default="jumping_jacks")
    parser.add_argument(
        "--sizes", type=image_size, nargs="+", default=[(64, 48), (96, 72), (128, 96)]
    )
    parser.add_argument("--frames", type=int, default=12, help="frames spread over the clip")
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    ds = Dataset(args.preset)
    config = ds.config
    faces = ds.template(args.subject).faces.numpy()
    true = ds.true_surface(args.subject, args.motion).numpy()
    body, normals = ds.fitted_body(args.subject, args.motion)
    frames = np.linspace(0, config.n_frames - 1, args.frames).round().astype(int)
    truth = {
        f: signed_heights_from_mesh(true[f].astype(np.float64), faces, body[f], normals[f]).numpy()
        for f in frames
    }
    configs = {
        s: dataclasses.replace(config, scanner=dataclasses.replace(config.scanner, image_size=s))
        for s in args.sizes
    }
    cost = {s: [] for s in args.sizes}
    quality = {s: ([], [], []) for s in args.sizes}  # points, |dh|, lost
    for r in range(args.rounds):
        for size, frame_config in configs.items():
            # The build's own seeds: at the dataset's size these are its scans.
            rngs = _frame_rngs(config, args.subject, args.motion)
            start = time.process_time()
            out = []
            for f in frames:
                scan, _, _ = build_frame(frame_config, true[f], faces, rngs[f])
                out.append(
                    (scan, signed_heights_from_mesh(scan.points, scan.faces, body[f], normals[f]))
                )
            cost[size].append(1e3 * (time.process_time() - start) / len(frames))
            if r == 0:
                points, errors, lost = quality[size]
                for f, (scan, heights) in zip(frames, out, strict=True):
                    heights = heights.numpy()
                    on_truth = truth[f] > H_MIN
                    both = on_truth & (heights > H_MIN)
                    points.append(len(scan.points))
                    errors.append(np.abs(heights - truth[f])[both])
                    lost.append(np.mean(on_truth & ~(heights > H_MIN)) / np.mean(on_truth))
    rows = []
    print(
        f"{args.preset} {args.subject}/{args.motion}, {len(frames)} frames, "
        f"median of {args.rounds} rounds"
    )
    print(f"{'image':>8} {'ms/frame':>9} {'points':>7} {'|dh| mean':>10} {'p95':>6} {'lost':>6}")
    for size in args.sizes:
        points, errors, lost = quality[size]
        err = np.concatenate(errors) * 1e3
        row = {
            "size": size,
            "ms_per_frame": float(np.median(cost[size])),
            "points": float(np.median(points)),
            "dh_mean_mm": float(err.mean()),
            "dh_p95_mm": float(np.percentile(err, 95)),
            "lost": float(np.mean(lost)),
        }
        rows.append(row)
        print(
            f"{size[0]:>4}x{size[1]:<3} {row['ms_per_frame']:9.1f} {row['points']:7.0f} "
            f"{row['dh_mean_mm']:8.2f} mm {row['dh_p95_mm']:6.2f} {100 * row['lost']:5.1f}%"
        )
    return rows


if __name__ == "__main__":
    main()
