"""The two ray casts of every dataset frame: `geometry3d.raycast` against trimesh.

Per frame the world's build casts (1) the cameras' rays at the true surface, first hits only
(`raycast.first_hits`, template topology, so its face tuples are cached), and the method's
training targets (`minimal_autoavatar.targets`) cast (2) one ray per template vertex along
its normal through the raw scan mesh, every crossing within the height range
(`raycast.all_hits` with ``max_distance`` = h_max - h_min + 1 cm, a new mesh every frame).
trimesh (``mesh.ray.intersects_id``, embree backend) does the same with a new ``Trimesh``
per call. The script checks that the answers agree (identical for first hits and
for all hits without a limit; with the limit, every crossing up to it) and prints the median
of a few runs, in milliseconds, on frames of the tutorial dataset.

    python benchmarks/raycast.py                # tutorial dataset, subject A, jumping_jacks
    python benchmarks/raycast.py --frames 12 --repeats 5
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
import trimesh

from data_synth.dataset import Dataset
from geometry3d import raycast
from minimal_autoavatar.observer import H_MAX, H_MIN


def median_ms(fn, repeats: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times)), out


def camera_rays(scan, n_rays: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """Rays from the scan's camera centres through some of its points: about the rays of
    the pixels that saw them (the points carry depth noise)."""
    pick = rng.choice(len(scan.points), size=min(n_rays, len(scan.points)), replace=False)
    origins = scan.camera_centers[scan.camera[pick]]
    return origins, scan.points[pick] - origins


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="tutorial")
    parser.add_argument("--subject", default="A")
    parser.add_argument("--motion", default="jumping_jacks")
    parser.add_argument("--frames", type=int, default=6, help="frames 20, 30, ... measured")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(1)
    ds = Dataset(args.preset)
    faces = ds.template(args.subject).faces.numpy()
    true = ds.true_surface(args.subject, args.motion).double().numpy()
    body, normals = (x.double().numpy() for x in ds.fitted_body(args.subject, args.motion))
    reach = (H_MAX - H_MIN) + 0.01
    rng = np.random.default_rng(0)
    rows = {k: [] for k in ("first trimesh", "first raycast", "all trimesh", "all raycast")}
    for frame in range(20, 20 + 10 * args.frames, 10):
        scan = ds.scan(args.subject, args.motion, frame)
        origins, directions = camera_rays(scan, 20000, rng)
        mesh = (true[frame], faces)
        t_tm, want = median_ms(
            lambda m=mesh, o=origins, d=directions: trimesh.Trimesh(*m, process=False)
            .ray.intersects_id(o, d, multiple_hits=False),
            args.repeats,
        )  # fmt: skip
        t_rc, got = median_ms(
            lambda m=mesh, o=origins, d=directions: raycast.first_hits(*m, o, d), args.repeats
        )
        assert all(np.array_equal(a, b) for a, b in zip(want, got, strict=True))
        rows["first trimesh"].append(t_tm)
        rows["first raycast"].append(t_rc)

        scan_mesh = (scan.points.astype(np.float64), scan.faces)
        o, d = body[frame] + H_MIN * normals[frame], normals[frame]
        t_tm, want = median_ms(
            lambda m=scan_mesh, o=o, d=d: trimesh.Trimesh(*m, process=False).ray.intersects_id(
                o, d, multiple_hits=True
            ),
            args.repeats,
        )
        t_rc, got = median_ms(
            lambda m=scan_mesh, o=o, d=d: raycast.all_hits(*m, o, d, max_distance=reach),
            args.repeats,
        )
        full = raycast.all_hits(*scan_mesh, o, d)
        assert all(np.array_equal(a, b) for a, b in zip(want, full, strict=True))
        assert set(zip(*got, strict=True)) <= set(zip(*want, strict=True))
        rows["all trimesh"].append(t_tm)
        rows["all raycast"].append(t_rc)
    print(
        f"{args.preset} {args.subject}/{args.motion}, {args.frames} frames, median of "
        f"{args.repeats} runs each (ms per call):"
    )
    for what in ("first", "all"):
        tm, rc = np.median(rows[f"{what} trimesh"]), np.median(rows[f"{what} raycast"])
        label = {"first": "camera rays, first hits", "all": "height rays, all crossings"}[what]
        print(f"  {label:28s} trimesh {tm:6.1f}   raycast {rc:6.1f}   ({tm / rc:.2f}x)")


if __name__ == "__main__":
    main()
