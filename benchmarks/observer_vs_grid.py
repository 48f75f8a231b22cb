"""Observer points versus a dense grid: the cost that motivates signed heights (paper Sec. 3.1).

To feed a neural implicit surface back into an autoregressive model, its shape must become
numbers every frame. The straightforward way (the paper: "evaluating the neural field on a
dense spatial grid and running marching cubes") costs one network evaluation per voxel, cubic
in the resolution. AutoAvatar instead evaluates the network only along the normals of the
template's vertices: M x (n_samples + n_iters) evaluations. This script measures both routes
on one frame of the procedural world and reports, per route: the number of SDF evaluations,
the wall time (median over the runs), the peak memory, the memory of the field values the
route must hold, and the error of the heights it produces.

The frame. Subject A at the chosen template size performs ``jumping_jacks`` (2 s, seed 0);
we take the frame where the soft tissue is displaced most (largest mean |dynamic offset|).
Its true surface is the template with the subject's personal offsets, posed, plus the
dynamic offsets along the posed normals (`data_synth.dataset.true_surface_from`). The
observer points are the template posed with the same pose, skinning only (no offsets), with
its vertex normals. Ground truth: the signed heights of these points on the true surface
mesh, by ray casting (`signed_heights_from_mesh`).

The SDF. No trained network exists at this point of the course, yet the cost must be a
neural field's. So the field is two things added together:

* ``SurfaceSDF``, cheap and accurate near the surface: the true surface is cut into
  triangles with edges of at most 8 mm (`trimesh.remesh.subdivide_to_size`); for a query
  point q with nearest sub-triangle centroid p (a KD-tree), f(q) = n . (q - p), n the normal
  of the original triangle, i.e. the signed distance to the plane of the nearest piece of
  surface. Its zero set lies within a fraction of a millimetre of the true mesh (heights
  agree with ray casting to 0.05 mm for 95 % of the vertices); far from the surface only its
  sign is right, which is all marching cubes needs there. Where the true surface touches
  itself (an arm against the torso, the thighs) the sign of the nearest plane can flicker,
  and a few rays see spurious crossings.
* ``DecoderCost``: an untrained network with the shape of the AutoAvatar decoder (paper
  Sec. 3.3, DESIGN.md): per query point the k = 20 nearest template vertices (among the
  template's k-NN subsample, posed), per neighbour [z_j (64 channels), PE(d_j), PE(c_j)]
  (82 inputs) -> 128 -> 128 with Softplus(beta=100), one weight logit per neighbour,
  softmax over the neighbours, the weighted mean, a head 128 -> 128 -> 1.

``DecoderCostSDF`` returns SurfaceSDF(q) + 0 * DecoderCost(q): every evaluation pays for the
network, and the field stays the true surface's. Both routes call the same field in the same
chunks (4096 points), so the network's activations bound the memory of both alike.

The routes.

* observer: `observer.signed_heights` with its defaults (6 samples in [-2, 8] cm, 3 secant
  steps), M x 9 evaluations.
* grid N: the box holding every point the observer search can reach (the posed template's
  bounding box grown by h_max = 8 cm) is sampled with isotropic voxels, N points along its
  longest side (fewer than N^3 points in all, which favours the grid); the field is
  evaluated on every grid point, slab by slab; `skimage.measure.marching_cubes` extracts the
  zero level set; the heights are then measured on that mesh by ray casting.
* observer, cheap SDF: the observer route on SurfaceSDF alone, for the cost of the search
  without a network (not part of the ratios).

Peak memory. Torch's CPU tensors are not seen by tracemalloc, so each route runs in a fresh
Python process: it loads the frame, builds the field, and just before each run resets the
kernel's peak-RSS counter (Linux: ``/proc/self/clear_refs``) and records its resident set;
the peak memory is the high-water mark reached during the run minus that baseline. Where the
counter cannot be reset (macOS), the peak is the process's ``ru_maxrss`` (``resource``)
minus the baseline, and includes whatever setup needed beyond it. A fresh process per route
also keeps the allocator's reuse of memory freed by one route from hiding the next one's.

Usage::

    python benchmarks/observer_vs_grid.py [--size tutorial] [--grids 128 256] [--repeats 3]
        [--time-limit 120] [--json PATH]

Every route runs ``--repeats`` times, or fewer when its runs already took longer than
``--time-limit`` seconds (the "runs" column says how many). `run` returns the results, so a
notebook can show a small configuration live.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree
from skimage.measure import marching_cubes
from tqdm.auto import tqdm

from data_synth.body import SIZES, build_template, pose_template
from data_synth.dataset import true_surface_from
from data_synth.motions import make_motion
from data_synth.softtissue import simulate, tissue_params
from data_synth.subjects import personal_offsets
from minimal_autoavatar.observer import H_MAX, signed_heights, signed_heights_from_mesh

__all__ = [
    "Frame",
    "make_frame",
    "SurfaceSDF",
    "DecoderCost",
    "DecoderCostSDF",
    "grid_axes",
    "observer_route",
    "grid_route",
    "run",
    "format_table",
    "main",
]

MOTION = "jumping_jacks"
N_FRAMES = 120  # 2 s at 60 fps
SURFACE_SPACING = 0.008  # metres: longest edge of SurfaceSDF's sub-triangles
CHUNK = 4096  # points per network call, in both routes
GRID_BLOCK = 16 * CHUNK  # grid points handed to the field at once
K_NEIGHBOURS = 20  # the decoder's k-NN (paper Sec. 4)
FEATURE_CHANNELS = 64  # C of Z_{t+1}, as the UNet's output in the authors' code
WIDTH = 128
PE_FREQUENCIES = 4  # d_j and c_j each become [x, sin(2^l x), cos(2^l x)], l < 4: 9 numbers
OBSERVER = "observer"
OBSERVER_CHEAP = "observer, cheap SDF"


# ------------------------------------------------------------------------------- the frame


@dataclass(frozen=True)
class Frame:
    """One frame of the procedural world, what both routes need.

    verts: (M, 3) float32, metres, the posed template (observer points).
    normals: (M, 3) float32, its unit outward vertex normals.
    faces: (F, 3) long, the template's triangles (also those of the true surface).
    true_verts: (M, 3) float32, metres, the true surface in template topology.
    anchors: (S, 3) float32, metres, the posed k-NN subsample (the decoder's neighbours).
    anchor_normals: (S, 3) float32, their normals.
    gt_heights: (M,) float32, metres, heights of the observer points on the true surface.
    size: template size. frame: index in the motion clip.
    """

    verts: torch.Tensor
    normals: torch.Tensor
    faces: torch.Tensor
    true_verts: torch.Tensor
    anchors: torch.Tensor
    anchor_normals: torch.Tensor
    gt_heights: torch.Tensor
    size: str
    frame: int

    def save(self, path: Path) -> None:
        arrays = {k: getattr(self, k).numpy() for k in _FRAME_TENSORS}
        np.savez(path, **arrays, size=self.size, frame=self.frame)

    @staticmethod
    def load(path: Path) -> Frame:
        with np.load(path) as z:
            tensors = {k: torch.from_numpy(z[k]) for k in _FRAME_TENSORS}
            return Frame(**tensors, size=str(z["size"]), frame=int(z["frame"]))


_FRAME_TENSORS = (
    "verts",
    "normals",
    "faces",
    "true_verts",
    "anchors",
    "anchor_normals",
    "gt_heights",
)


def make_frame(size: str = "tutorial", subject: str = "A") -> Frame:
    """The benchmark's frame (see the module docstring): deterministic for a size."""
    if size not in SIZES:
        raise ValueError(f"size must be one of {tuple(SIZES)}, got {size!r}.")
    template = build_template(subject, size)
    motion = make_motion(MOTION, N_FRAMES, seed=0)
    q, root = motion.local_quats, motion.root_trans
    with torch.no_grad():
        offsets = personal_offsets(template)
        skinned, skinned_normals = pose_template(template, q, root, rest_offsets=offsets)
        dynamic = simulate(skinned, skinned_normals, tissue_params(template))  # (N, M) metres
        t = int(dynamic.abs().mean(dim=1).argmax())
        true = true_surface_from(template, offsets, q[t], root[t], dynamic[t])
        verts, normals = pose_template(template, q[t], root[t])
    gt = signed_heights_from_mesh(true, template.faces, verts, normals)
    return Frame(
        verts=verts,
        normals=normals,
        faces=template.faces,
        true_verts=true,
        anchors=verts[template.knn_idx].contiguous(),
        anchor_normals=normals[template.knn_idx].contiguous(),
        gt_heights=gt,
        size=size,
        frame=t,
    )


# ------------------------------------------------------------------------------ the fields


class SurfaceSDF:
    """Signed distance to the plane of the nearest small piece of a closed triangle mesh.

    verts: (P, 3) metres, faces: (F, 3) counter-clockwise seen from outside.
    spacing: metres, the longest edge of the sub-triangles whose centroids are searched.
    Calling it on points (..., 3) returns values (...), negative inside; ``evaluations``
    counts the points seen so far.
    """

    def __init__(self, verts, faces, spacing: float = SURFACE_SPACING):
        v = np.asarray(verts, dtype=np.float64)
        f = np.asarray(faces, dtype=np.int64)
        sub_v, sub_f, parent = trimesh.remesh.subdivide_to_size(
            v, f, max_edge=spacing, return_index=True
        )
        self.points = sub_v[sub_f].mean(axis=1)  # (Q, 3) sub-triangle centroids
        self.normals = trimesh.Trimesh(v, f, process=False).face_normals[parent]  # (Q, 3)
        self.tree = cKDTree(self.points)
        self.evaluations = 0

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        q = x.detach().reshape(-1, 3).cpu().double().numpy()
        _, i = self.tree.query(q, workers=-1)
        f = np.einsum("ij,ij->i", q - self.points[i], self.normals[i])
        self.evaluations += len(q)
        return torch.from_numpy(f).to(x.dtype).reshape(x.shape[:-1])


class DecoderCost(torch.nn.Module):
    """An untrained network shaped like the AutoAvatar decoder (Sec. 3.3), for its cost.

    anchors: (S, 3) metres, the posed k-NN subsample of the template. anchor_normals:
    (S, 3) their unit normals. Features z_j (S, C) and all weights are drawn from ``seed``.
    forward: query points (P, 3) metres -> (P,) values (meaningless: only the cost counts).
    """

    def __init__(
        self,
        anchors: torch.Tensor,
        anchor_normals: torch.Tensor,
        channels: int = FEATURE_CHANNELS,
        k: int = K_NEIGHBOURS,
        width: int = WIDTH,
        n_freqs: int = PE_FREQUENCIES,
        seed: int = 0,
    ):
        super().__init__()
        if anchors.shape[0] < k:
            raise ValueError(f"anchors must hold at least k={k} points, got {anchors.shape[0]}.")
        g = torch.Generator().manual_seed(seed)
        self.k = k
        self.register_buffer("anchors", anchors.float())
        self.register_buffer("anchor_normals", anchor_normals.float())
        self.register_buffer("z", 0.1 * torch.randn(anchors.shape[0], channels, generator=g))
        self.register_buffer("freqs", 2.0 ** torch.arange(n_freqs, dtype=torch.float32))
        n_in = channels + 2 * (1 + 2 * n_freqs)
        act = torch.nn.Softplus(beta=100)
        self.point_mlp = torch.nn.Sequential(
            torch.nn.Linear(n_in, width), act, torch.nn.Linear(width, width), act
        )
        self.weight = torch.nn.Linear(width, 1)
        self.head = torch.nn.Sequential(
            torch.nn.Linear(width, width), act, torch.nn.Linear(width, 1)
        )
        for p in self.parameters():
            torch.nn.init.normal_(p, std=1.0 / math.sqrt(p.shape[-1]), generator=g)

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        dist, idx = torch.cdist(q, self.anchors).topk(self.k, dim=-1, largest=False)  # (P, k)
        diff = q[:, None, :] - self.anchors[idx]  # (P, k, 3)
        cos = (diff * self.anchor_normals[idx]).sum(-1) / dist.clamp_min(1e-9)
        geo = torch.stack((dist, cos), dim=-1)  # (P, k, 2): d_j, c_j
        ang = geo[..., None] * self.freqs  # (P, k, 2, L)
        pe = torch.cat((geo, ang.sin().flatten(-2), ang.cos().flatten(-2)), dim=-1)
        h = self.point_mlp(torch.cat((self.z[idx], pe), dim=-1))  # (P, k, width)
        w = self.weight(h).softmax(dim=1)  # (P, k, 1): weights over the neighbours
        return self.head((w * h).sum(dim=1))[:, 0]


class DecoderCostSDF:
    """SurfaceSDF(q) + 0 * DecoderCost(q): the true surface's field at a network's cost.

    Called on points (..., 3), returns (...); evaluates in chunks of ``chunk`` points under
    ``torch.no_grad()``; ``evaluations`` counts the points seen so far.
    """

    def __init__(self, surface: SurfaceSDF, decoder: DecoderCost, chunk: int = CHUNK):
        self.surface, self.decoder, self.chunk = surface, decoder, chunk
        self.evaluations = 0

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        flat = x.reshape(-1, 3).float()
        out = torch.empty(len(flat))
        with torch.no_grad():
            for s in range(0, len(flat), self.chunk):
                q = flat[s : s + self.chunk]
                out[s : s + self.chunk] = self.surface(q) + 0.0 * self.decoder(q)
        self.evaluations += len(flat)
        return out.to(x.dtype).reshape(x.shape[:-1])


def build_sdfs(frame: Frame) -> dict[str, SurfaceSDF | DecoderCostSDF]:
    """``{"cheap": SurfaceSDF, "decoder": DecoderCostSDF}`` of the frame's true surface."""
    surface = SurfaceSDF(frame.true_verts.numpy(), frame.faces.numpy())
    decoder = DecoderCost(frame.anchors, frame.anchor_normals).eval()
    return {"cheap": surface, "decoder": DecoderCostSDF(surface, decoder)}


# ------------------------------------------------------------------------------ the routes


def grid_axes(lo: np.ndarray, hi: np.ndarray, n: int) -> list[np.ndarray]:
    """Isotropic grid over the box [lo, hi] (metres), ``n`` points along its longest side.

    Returns three increasing 1-D arrays of coordinates, metres, with one common spacing.
    """
    if n < 2:
        raise ValueError(f"n must be at least 2 grid points per side, got {n}.")
    step = float((hi - lo).max()) / (n - 1)
    counts = np.ceil((hi - lo) / step - 1e-9).astype(int) + 1
    return [lo[i] + step * np.arange(counts[i]) for i in range(3)]


def observer_route(sdf, frame: Frame) -> tuple[torch.Tensor, dict]:
    """Signed heights straight from the field: (M,) metres, and a dict of timings (s)."""
    start = time.perf_counter()
    h = signed_heights(sdf, frame.verts, frame.normals)
    return h, {"search_s": time.perf_counter() - start}


def grid_route(sdf, frame: Frame, n: int, progress=None) -> tuple[torch.Tensor, dict]:
    """Field on a dense grid -> marching cubes -> heights on the mesh by ray casting.

    n: grid points along the longest side of the search box (see the module docstring).
    progress: optional callable receiving the number of points of each evaluated slab.
    Returns heights (M,) metres and a dict: grid shape, voxel size (m), mesh size, timings (s).
    """
    lo = frame.verts.numpy().min(axis=0) - H_MAX
    hi = frame.verts.numpy().max(axis=0) + H_MAX
    ax, ay, az = grid_axes(lo, hi, n)
    values = np.empty((len(ax), len(ay), len(az)), dtype=np.float32)
    yz = np.stack(np.meshgrid(ay, az, indexing="ij"), axis=-1).reshape(-1, 2)
    per_call = max(1, GRID_BLOCK // len(yz))  # slabs of constant x per call of the field
    start = time.perf_counter()
    for i in range(0, len(ax), per_call):
        xs = ax[i : i + per_call]
        block = np.concatenate((np.repeat(xs, len(yz))[:, None], np.tile(yz, (len(xs), 1))), 1)
        f = sdf(torch.from_numpy(block).float()).numpy()
        values[i : i + len(xs)] = f.reshape(len(xs), len(ay), len(az))
        if progress is not None:
            progress(len(block))
    t_eval = time.perf_counter()
    step = float(ax[1] - ax[0])
    mc_verts, mc_faces, _, _ = marching_cubes(values, level=0.0, spacing=(step, step, step))
    mc_verts += lo
    if trimesh.Trimesh(mc_verts, mc_faces, process=False).volume < 0:
        mc_faces = mc_faces[:, ::-1]  # face normals out of the body, as ray casting expects
    t_mc = time.perf_counter()
    h = signed_heights_from_mesh(
        mc_verts, np.ascontiguousarray(mc_faces), frame.verts, frame.normals
    )
    t_h = time.perf_counter()
    info = {
        "grid_shape": [len(ax), len(ay), len(az)],
        "voxel_m": step,
        "mesh_verts": len(mc_verts),
        "mesh_faces": len(mc_faces),
        "field_s": t_eval - start,
        "marching_cubes_s": t_mc - t_eval,
        "ray_cast_s": t_h - t_mc,
    }
    return h, info


# -------------------------------------------------------------------------- measurement


def _rss_bytes() -> int | None:
    """Resident set size of this process now, bytes (Linux /proc, else psutil, else None)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        import psutil
    except ImportError:
        return None
    return int(psutil.Process().memory_info().rss)


def _reset_peak() -> bool:
    """Reset the kernel's peak-RSS counter to the current RSS (Linux >= 4.0)."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _peak_bytes() -> int:
    """Peak resident set size of this process, bytes."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    import resource

    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak if sys.platform == "darwin" else peak * 1024  # macOS: bytes, Linux: KiB


def _measure(route: str, frame: Frame, sdfs: dict, repeats: int, time_limit_s: float, report):
    """Run one route ``repeats`` times (fewer past ``time_limit_s``) in this process."""
    sdf = sdfs["cheap"] if route == OBSERVER_CHEAP else sdfs["decoder"]
    sdf(frame.verts[:64])  # warm-up: thread pools, first-call overheads
    times, peaks, infos = [], [], []
    exact_peak = True
    while len(times) < repeats and (not times or sum(times) < time_limit_s):
        sdf.evaluations = 0
        gc.collect()
        base = _rss_bytes()
        exact_peak = _reset_peak() and exact_peak
        start = time.perf_counter()
        if route.startswith("grid "):
            h, info = grid_route(sdf, frame, int(route.split()[1]), progress=report)
        else:
            h, info = observer_route(sdf, frame)
            report(sdf.evaluations)
        times.append(time.perf_counter() - start)
        peaks.append(None if base is None else max(0, _peak_bytes() - base))
        infos.append(info)
    return {
        "route": route,
        "evaluations": sdf.evaluations,
        "runs": len(times),
        "times_s": times,
        "time_s": statistics.median(times),
        "peak_bytes": None if None in peaks else max(peaks),
        "peak_exact": exact_peak,
        "info": {
            k: statistics.median(i[k] for i in infos) if k.endswith("_s") else v
            for k, v in infos[0].items()
        },
        "heights": h.numpy(),
    }


def _worker(argv: list[str]) -> None:
    """Entry point of the per-route process: measure, write an .npz, print progress."""
    p = argparse.ArgumentParser()
    p.add_argument("--frame", type=Path, required=True)
    p.add_argument("--route", required=True)
    p.add_argument("--repeats", type=int, required=True)
    p.add_argument("--time-limit", type=float, required=True)
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args(argv)

    def report(n: int) -> None:
        print(f"progress {n}", flush=True)

    frame = Frame.load(a.frame)
    r = _measure(a.route, frame, build_sdfs(frame), a.repeats, a.time_limit, report)
    heights = r.pop("heights")
    np.savez(a.out, heights=heights, meta=json.dumps(r))


def _run_isolated(route, frame_path, repeats, time_limit_s, workdir, bar) -> dict:
    out = Path(workdir) / f"{route.replace(' ', '_').replace(',', '')}.npz"
    cmd = [
        sys.executable,
        str(Path(__file__).resolve()),
        "--worker",
        "--frame",
        str(frame_path),
        "--route",
        route,
        "--repeats",
        str(repeats),
        "--time-limit",
        str(time_limit_s),
        "--out",
        str(out),
    ]
    with subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) as proc:
        for line in proc.stdout:
            if line.startswith("progress ") and bar is not None:
                bar.update(int(line.split()[1]))
        err = proc.stderr.read()
    if proc.returncode != 0:
        raise RuntimeError(f"the measurement of route {route!r} failed:\n{err}")
    with np.load(out) as z:
        r = json.loads(str(z["meta"]))
        r["heights"] = z["heights"]
    return r


def _expected_evaluations(route: str, frame: Frame) -> int:
    if not route.startswith("grid "):
        return frame.verts.shape[0] * 9  # signed_heights' defaults: 6 samples + 3 secant steps
    lo = frame.verts.numpy().min(axis=0) - H_MAX
    hi = frame.verts.numpy().max(axis=0) + H_MAX
    return int(np.prod([len(a) for a in grid_axes(lo, hi, int(route.split()[1]))]))


def _errors(h: np.ndarray, gt: np.ndarray) -> dict:
    d = np.abs(np.asarray(h, dtype=np.float64) - np.asarray(gt, dtype=np.float64))
    return {
        "err_mean_m": float(d.mean()),
        "err_p95_m": float(np.quantile(d, 0.95)),
        "err_max_m": float(d.max()),
    }


def run(
    size: str = "tutorial",
    grids: tuple[int, ...] = (128, 256),
    repeats: int = 3,
    time_limit_s: float = 120.0,
    progress: bool = True,
    isolate: bool = True,
) -> dict:
    """Measure every route on the benchmark frame.

    size: template size ("tiny", "tutorial", "large"). grids: points along the longest side
    of each grid route. repeats: runs per route (fewer once a route's runs exceed
    ``time_limit_s`` seconds). progress: show a tqdm bar over each route's SDF evaluations.
    isolate: run each route in its own Python process (the benchmark's way: each peak memory
    is the route's own); False runs them in this process, a few seconds sooner per route
    (what a notebook wants), and the peaks of later routes may hide in memory the allocator
    kept from earlier ones.
    Returns a dict: "config" (what was measured, on what), "routes" (one dict per route:
    evaluations, runs, times_s, time_s (median), peak_bytes, values_bytes, info, heights
    (M,) metres, err_mean_m / err_p95_m / err_max_m against the ground truth), "ratios"
    (grid / observer, per grid) and "gt_heights" (M,) metres.
    """
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}.")
    if not grids or min(grids) < 2:
        raise ValueError(f"grids must list resolutions >= 2 points per side, got {grids}.")
    frame = make_frame(size)
    routes = [OBSERVER, *(f"grid {n}" for n in grids), OBSERVER_CHEAP]
    results = []
    sdfs = None if isolate else build_sdfs(frame)
    with tempfile.TemporaryDirectory() as workdir:
        frame_path = Path(workdir) / "frame.npz"
        frame.save(frame_path)
        for route in routes:
            total = _expected_evaluations(route, frame) * repeats
            with tqdm(total=total, desc=route, unit="eval", unit_scale=True,
                      disable=not progress, leave=False) as bar:  # fmt: skip
                if isolate:
                    r = _run_isolated(route, frame_path, repeats, time_limit_s, workdir, bar)
                else:
                    r = _measure(route, frame, sdfs, repeats, time_limit_s, bar.update)
            # float32 field values the route holds at once: the coarse samples of every
            # observer point (6 per point), or the whole grid
            held = 6 * frame.verts.shape[0] if route.startswith("observer") else r["evaluations"]
            r["values_bytes"] = 4 * held
            r.update(_errors(r["heights"], frame.gt_heights.numpy()))
            results.append(r)
    obs = results[0]
    ratios = {}
    for r in results[1:-1]:
        ratios[r["route"]] = {
            "evaluations": r["evaluations"] / obs["evaluations"],
            "time": r["time_s"] / obs["time_s"],
            "peak_memory": (r["peak_bytes"] / obs["peak_bytes"])
            if r["peak_bytes"] and obs["peak_bytes"]
            else None,
            "values_memory": r["values_bytes"] / obs["values_bytes"],
        }
    config = {
        "size": size,
        "motion": MOTION,
        "frame": frame.frame,
        "observer_points": int(frame.verts.shape[0]),
        "grids": list(grids),
        "repeats": repeats,
        "time_limit_s": time_limit_s,
        "chunk": CHUNK,
        "isolated": isolate,
        "torch_threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "machine": f"{platform.system()} {platform.machine()}",
        "load_average": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "torch": torch.__version__,
    }
    return {
        "config": config,
        "routes": results,
        "ratios": ratios,
        "gt_heights": frame.gt_heights.numpy(),
    }


def format_table(results: dict) -> str:
    """The results of `run` as a plain-text table with the grid / observer ratios."""
    c = results["config"]
    lines = [
        f"template {c['size']} ({c['observer_points']} observer points), {c['motion']} frame "
        f"{c['frame']}; {c['torch_threads']} torch threads on {c['cpu_count']} CPUs "
        f"({c['machine']}, load average {c['load_average']:.1f} at the start), torch {c['torch']}",
        "",
        f"{'route':<22}{'SDF evals':>12}{'time (s)':>10}{'runs':>6}{'us/eval':>9}"
        f"{'peak mem':>10}{'values':>9}{'|dh| mean':>11}{'p95':>8}{'max':>8}",
        f"{'':<22}{'':>12}{'median':>10}{'':>6}{'':>9}{'(MiB)':>10}{'(MiB)':>9}{'(mm)':>11}"
        f"{'(mm)':>8}{'(mm)':>8}",
    ]
    for r in results["routes"]:
        peak = "n/a" if r["peak_bytes"] is None else f"{r['peak_bytes'] / 2**20:.1f}"
        lines.append(
            f"{r['route']:<22}{r['evaluations']:>12,}{r['time_s']:>10.2f}{r['runs']:>6}"
            f"{1e6 * r['time_s'] / r['evaluations']:>9.0f}"
            f"{peak:>10}{r['values_bytes'] / 2**20:>9.2f}{1e3 * r['err_mean_m']:>11.3f}"
            f"{1e3 * r['err_p95_m']:>8.3f}{1e3 * r['err_max_m']:>8.2f}"
        )
    lines.append("")
    for r in results["routes"]:
        if r["route"].startswith("grid "):
            i = r["info"]
            shape = " x ".join(str(s) for s in i["grid_shape"])
            lines.append(
                f"{r['route']}: {shape} points, voxel {1e3 * i['voxel_m']:.1f} mm, mesh "
                f"{i['mesh_verts']:,} vertices; field {i['field_s']:.2f} s, marching cubes "
                f"{i['marching_cubes_s']:.2f} s, ray casting {i['ray_cast_s']:.2f} s"
            )
    for route, q in results["ratios"].items():
        peak = "n/a" if q["peak_memory"] is None else f"{q['peak_memory']:.1f}x"
        lines.append(
            f"{route} / observer: {q['evaluations']:.1f}x SDF evaluations, {q['time']:.1f}x "
            f"time, {peak} peak memory, {q['values_memory']:.1f}x field values held"
        )
    if not c["isolated"]:
        lines.append(
            "all routes ran in one process: a peak may hide in memory kept from an earlier "
            "route; the benchmark script runs each route in its own process."
        )
    if not all(r["peak_exact"] for r in results["routes"]):
        lines.append("peak memory: the peak counter could not be reset; peaks include setup.")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--worker"]:
        _worker(argv[1:])
        return 0
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--size", default="tutorial", choices=tuple(SIZES))
    p.add_argument("--grids", type=int, nargs="+", default=[128, 256])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--time-limit", type=float, default=120.0, help="seconds per route")
    p.add_argument("--json", type=Path, help="write the results (without per-vertex heights)")
    a = p.parse_args(argv)
    results = run(a.size, tuple(a.grids), a.repeats, a.time_limit)
    print(format_table(results))
    if a.json:
        slim = {k: v for k, v in results.items() if k != "gt_heights"}
        slim["routes"] = [{k: v for k, v in r.items() if k != "heights"} for r in results["routes"]]
        a.json.write_text(json.dumps(slim, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
