"""Training throughput of a config, and mesh extraction: coarse-to-fine versus a dense grid.

Training: ``--iterations`` iterations of each stage of the config (default ``tutorial``),
from its initial weights on its dataset, exactly as `train.train` runs them (one frame,
fresh points, its Adam: `train.make_optimizer`); the first ``--warmup`` iterations of each
stage are not timed. Prints the median seconds per iteration and iterations per second. For
G-embed and L-embed each stage is timed twice in the same run, its codes' Adam fused (as
training runs it) and plain, and the ratio printed.

Meshing: the SDF the shipped tutorial model predicts for one frame, meshed at
``--resolution`` (default 128) cells along the body's longest side, once coarse-to-fine
(`meshing.extract_mesh`: 16^3, then only cells near the surface are refined) and once on the
dense grid (`meshing.dense_grid_mesh`), median of ``--repeats`` runs each, with the SDF
evaluations of both and the largest distance between the two meshes' vertices and the other
mesh (they should agree to well under a voxel).

The CPU time stolen by the hypervisor during the run (``steal`` in /proc/stat, Linux) is
printed too: on a shared virtual machine it can halve the throughput.

    python benchmarks/training_speed.py [--config tutorial] [--iterations 30] [--repeats 3]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch
from scipy.spatial import cKDTree

from data_synth.dataset import Dataset
from minimal_autoavatar import meshing
from minimal_autoavatar.embeddings import EmbeddingConfig
from minimal_autoavatar.pretrained import load_tutorial_model
from minimal_autoavatar.targets import scan_heights
from minimal_autoavatar.train import (
    Frames,
    begin_stage,
    build_model,
    get_config,
    make_optimizer,
    stage_pairs,
    training_step,
)


def _steal() -> tuple[int, int] | None:
    """(steal, total) jiffies of all CPUs so far, or None off Linux."""
    path = Path("/proc/stat")
    if not path.exists():
        return None
    fields = [int(v) for v in path.read_text().split("\n")[0].split()[1:]]
    return fields[7], sum(fields)


def training(
    config_name: str, iterations: int, warmup: int, fuse_codes: bool = True
) -> dict[int, list[float]]:
    config = get_config(config_name)
    dataset = Dataset(config.dataset)
    torch.manual_seed(config.seed)
    model = build_model(config.model, dataset.template(config.subject))
    frames = Frames(dataset, config.subject, model.history)
    opt = make_optimizer(model, config, fuse_codes=fuse_codes)
    g = torch.Generator().manual_seed(config.seed)
    times = {}
    for i, stage in enumerate(config.stages):
        begin_stage(model, opt, stage)
        pairs = stage_pairs(frames, model, stage)
        ts = []
        for it in range(warmup + iterations):
            motion, u = pairs[int(torch.randint(len(pairs), (1,), generator=g))]
            t0 = time.perf_counter()
            seq, scan_h = frames.sequence(motion), frames.heights(motion)
            terms = training_step(model, seq, scan_h, u, stage, g)
            opt.zero_grad(set_to_none=True)
            terms["total"].backward()
            opt.step()
            if it >= warmup:
                ts.append(time.perf_counter() - t0)
        times[i + 1] = ts
    return times


def meshing_speed(resolution: int, repeats: int) -> dict:
    dataset = Dataset("tutorial")
    model, meta = load_tutorial_model(dataset)
    subject = meta["config"]["subject"]
    seq = dataset.sequence(subject, "jumping_jacks")
    a, T = 40, model.history
    with torch.no_grad():
        pred = model.predict(scan_heights(dataset, subject, "jumping_jacks")[a - T : a],
                             seq.fit_quats[a - T : a + 1],
                             seq.fit_trans[a - T : a + 1]).detach()  # fmt: skip
    lo, hi = pred.bounds(0.1)
    bounds = (lo.numpy(), hi.numpy())
    out = {}
    for name, fn in (("coarse-to-fine", meshing.extract_mesh), ("dense", meshing.dense_grid_mesh)):
        ts = []
        for _ in range(repeats):
            counted = meshing.CountedSDF(pred)
            t0 = time.perf_counter()
            verts, faces = fn(counted, bounds, resolution=resolution)
            ts.append(time.perf_counter() - t0)
        out[name] = dict(seconds=ts, evaluations=counted.calls, verts=verts, faces=len(faces))
    a_v, b_v = out["coarse-to-fine"]["verts"], out["dense"]["verts"]
    gap = max(cKDTree(b_v).query(a_v)[0].max(), cKDTree(a_v).query(b_v)[0].max())
    out["max_vertex_gap_mm"] = 1e3 * float(gap)
    out["voxel_mm"] = 1e3 * float(meshing.make_grid(bounds, resolution, 8).voxel)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="tutorial")
    p.add_argument("--iterations", type=int, default=30, help="timed iterations per stage")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--resolution", type=int, default=128)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--skip-meshing", action="store_true")
    args = p.parse_args()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    s0 = _steal()
    t0 = time.perf_counter()
    coded = isinstance(get_config(args.config).model, EmbeddingConfig)
    runs = {}
    for label, fuse in (("codes' Adam fused", True), ("codes' Adam plain", False))[: 1 + coded]:
        runs[label] = training(args.config, args.iterations, args.warmup, fuse_codes=fuse)
        for stage, ts in runs[label].items():
            med = statistics.median(ts)
            print(f"{label + ', ' if coded else ''}stage {stage}: {med:.3f} s/iteration "
                  f"median of {len(ts)} ({1 / med:.2f} it/s; min {min(ts):.3f}, "
                  f"max {max(ts):.3f})")  # fmt: skip
    if coded:
        fused, plain = runs.values()
        for stage in fused:
            ratio = statistics.median(plain[stage]) / statistics.median(fused[stage])
            print(f"stage {stage}: plain / fused {ratio:.2f} x the time")
    if not args.skip_meshing:
        m = meshing_speed(args.resolution, args.repeats)
        for name in ("coarse-to-fine", "dense"):
            r = m[name]
            print(f"mesh {args.resolution}^3 {name:14s}: {statistics.median(r['seconds']):6.1f} s "
                  f"median of {len(r['seconds'])}, {r['evaluations']:,} SDF evaluations, "
                  f"{r['faces']:,} triangles")  # fmt: skip
        c2f, dense = (statistics.median(m[n]["seconds"]) for n in ("coarse-to-fine", "dense"))
        ev = m["dense"]["evaluations"] / m["coarse-to-fine"]["evaluations"]
        print(
            f"dense / coarse-to-fine: {dense / c2f:.1f} x the time, {ev:.1f} x the evaluations; "
            f"meshes agree to {m['max_vertex_gap_mm']:.2f} mm (voxel {m['voxel_mm']:.1f} mm)"
        )
    s1 = _steal()
    if s0 and s1:
        share = (s1[0] - s0[0]) / max(1, s1[1] - s0[1])
        print(f"CPU time stolen by the hypervisor during the run: {100 * share:.0f} %")
    print(f"total {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
