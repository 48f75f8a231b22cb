"""Measured properties of a built dataset, against what its configuration asks for.

* scans: points per frame, depth noise along the camera rays, outlier fraction and the
  fraction of points lost to holes, measured on re-generated raw scans against the
  true surface;
* dynamics: statistics of the soft-tissue offsets per region and motion.

``python -m data_synth stats --preset tutorial`` prints both tables.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import trimesh

from .dataset import Dataset, _frame_rngs
from .scanner import expected_depth_sigma, scan_mesh
from .subjects import SOFT_REGIONS

OUTLIER_SIGMAS = 8.0  # a depth error beyond this many sigma(z) counts as an outlier


def depth_errors(scan, true_verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Depth error of each scan point along its camera ray, and the point's depth.

    Each point's own ray is cast again against the noiseless true surface; the error is
    measured along the optical axis, where the configured sigma(z) applies.
    Returns (errors (P,), depths (P,)), metres; NaN where the ray misses the surface.
    """
    mesh = trimesh.Trimesh(true_verts, faces, process=False)
    centers = scan.camera_centers[scan.camera]
    forward = scan.camera_forward[scan.camera]
    ray = scan.points - centers
    dist = np.linalg.norm(ray, axis=1)
    dirs = ray / dist[:, None]
    locations, index_ray, _ = mesh.ray.intersects_location(centers, dirs, multiple_hits=False)
    hit = np.full(len(dist), np.nan)
    hit[index_ray] = np.linalg.norm(locations - centers[index_ray], axis=1)
    cos = (dirs * forward).sum(1)  # along the ray -> along the optical axis
    return (dist - hit) * cos, dist * cos


def scan_table(ds: Dataset, frames_per_sequence: int = 4) -> str:
    """Measured versus configured scan noise, outliers, holes and points per frame."""
    cfg = ds.config.scanner
    no_holes = dataclasses.replace(cfg, hole_fraction=0.0)
    ratios, errors, outliers, kept, full, counts = [], [], [], [], [], []
    for subject, motion in ds.sequences:
        faces = ds.template(subject).faces.numpy()
        seq = ds.sequence(subject, motion)
        counts.append(seq.n_scan_points.numpy())
        true = ds.true_surface(subject, motion).numpy()
        picks = np.linspace(0, ds.config.n_frames - 1, frames_per_sequence).astype(int)
        rngs = _frame_rngs(ds.config, subject, motion)
        for f in picks:
            scan = scan_mesh(true[f], faces, cfg, rngs[f])
            err, depth = depth_errors(scan, true[f], faces)
            ok = np.isfinite(err)
            z = err[ok] / expected_depth_sigma(depth[ok], cfg)
            out = np.abs(z) > OUTLIER_SIGMAS
            outliers.append(out.mean())
            # robust std of the inliers, in units of the configured sigma(z)
            inl = z[~out]
            ratios.append(1.4826 * np.median(np.abs(inl - np.median(inl))))
            errors.append(np.abs(err[ok][~out]))
            # the same frame without holes, from an unrelated draw of the other defects
            again = scan_mesh(true[f], faces, no_holes, np.random.default_rng(int(f) + 1))
            kept.append(len(scan.points))
            full.append(len(again.points))
    counts = np.concatenate(counts)
    errors = np.concatenate(errors) * 1000
    lost = 1.0 - np.sum(kept) / np.sum(full)
    sigma_mid = 1000 * float(expected_depth_sigma(np.array([cfg.distance]), cfg)[0])
    rows = [
        ("points per frame (raw scan)", f"{np.median(counts):.0f} median, "
         f"{counts.min()}-{counts.max()}", "-"),
        ("|depth error| of inliers, mm", f"{np.median(errors):.2f} median, "
         f"{np.percentile(errors, 95):.2f} p95", f"sigma(z) = {sigma_mid:.2f} at {cfg.distance} m"),
        ("depth error std / sigma(z)", f"{np.median(ratios):.3f}", "1.000"),
        (f"outliers (> {OUTLIER_SIGMAS:g} sigma)", f"{100 * np.mean(outliers):.2f} %",
         f"{100 * cfg.outlier_fraction:.2f} %"),
        ("points lost to holes", f"{100 * lost:.1f} %", f"{100 * cfg.hole_fraction:.1f} %"),
    ]  # fmt: skip
    n = len(ratios)
    head = f"Scans, measured on {n} re-generated frames against the true surface"
    width = max(len(r[0]) for r in rows)
    lines = [head, f"  {'':{width}s}  {'measured':32s} configured"]
    lines += [f"  {a:{width}s}  {b:32s} {c}" for a, b, c in rows]
    return "\n".join(lines)


def dynamics_stats(ds: Dataset) -> dict[tuple[str, str, str], tuple[float, float, float]]:
    """(subject, motion, region) -> (mean, 95th percentile, max) of |dynamic offset|, mm,
    over the frames of the sequence and the vertices of the region (membership > 0.5)."""
    out = {}
    for subject, motion in ds.sequences:
        member = ds.template(subject).soft_regions.numpy() > 0.5
        s = np.abs(ds.oracle(subject, motion).dynamic_offsets.numpy()) * 1000
        for r, region in enumerate(SOFT_REGIONS):
            vals = s[:, member[:, r]]
            out[subject, motion, region] = (
                float(vals.mean()),
                float(np.percentile(vals, 95)),
                float(vals.max()),
            )
    return out


def dynamics_table(ds: Dataset) -> str:
    """Soft-tissue offsets per subject, motion and region: mean / p95 / max in mm."""
    stats = dynamics_stats(ds)
    lines = ["Dynamic offsets |s|, mm: mean / 95th percentile / max per region"]
    lines.append("  " + f"{'subject/motion':22s}" + "".join(f"{r:>17s}" for r in SOFT_REGIONS))
    for subject, motion in ds.sequences:
        cells = "".join(
            "{:>17s}".format("{:.1f}/{:.1f}/{:.1f}".format(*stats[subject, motion, r]))
            for r in SOFT_REGIONS
        )
        lines.append(f"  {subject + '/' + motion:22s}{cells}")
    return "\n".join(lines)


def print_stats(ds: Dataset, frames_per_sequence: int = 4) -> None:
    print(ds)
    print(scan_table(ds, frames_per_sequence))
    print(dynamics_table(ds))
