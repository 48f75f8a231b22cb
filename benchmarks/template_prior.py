"""How close the decoder's template prior alone comes to the scans, by how many neighbours.

The tutorial decoder adds a template prior to its network's output
(`decoder.template_prior`): the average of the tangent planes of a query's nearest template
vertices, each moved out by its prior height, about the signed distance to the template
displaced by those heights. How many neighbours it averages, and among which vertices, decides
how much it blurs that surface. For a checkpoint (default: the shipped tutorial model), one
step from the ground-truth history at every evaluation start of both splits (the protocol of
`evaluate`), the mean scan-to-mesh distance (mm, `metrics.scan_to_mesh_distance`) of

* the template displaced by the prior heights (its own triangles: what the prior stands for);
* marching cubes of the prior alone (no network) over the k nearest of *all* the template
  vertices, for each k of ``--ks``;
* marching cubes of the prior alone over the k-NN subsample (`Template.knn_idx`, the
  candidates of the network's own neighbours), with the network's k (10 in the tutorial
  decoder);
* marching cubes of the model's SDF (prior and network);

and the noise floor (the true surface's mesh). Meshes at ``--resolution``^3 (coarse to fine,
`meshing.extract_mesh`).

    python benchmarks/template_prior.py [--checkpoint FILE] [--ks 4 6 10 20] [--resolution 128]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from data_synth.body import pose_template
from data_synth.dataset import Dataset
from minimal_autoavatar.decoder import template_prior
from minimal_autoavatar.evaluate import DYNAMICS_STEPS
from minimal_autoavatar.meshing import extract_mesh
from minimal_autoavatar.metrics import rollout_starts, scan_points_near_body, scan_to_mesh_distance
from minimal_autoavatar.pretrained import SHIPPED
from minimal_autoavatar.rollout import predicted_mesh
from minimal_autoavatar.targets import scan_heights
from minimal_autoavatar.train import TrainConfig, load_checkpoint, load_model

SPLITS = ("interpolation", "extrapolation")


def _prior_mesh(verts, normals, heights, k, box, resolution):
    """Marching cubes of the template prior alone over ``verts`` (no network)."""
    return extract_mesh(lambda x: template_prior(x, verts, normals, k, heights), box, resolution)


def prior_distances(
    model, dataset, subject: str, ks=(4, 6, 10, 20), resolution: int = 128, max_starts=None
) -> dict[str, dict[str, float]]:
    """{split: {row: mean scan-to-mesh distance, mm}} over the evaluation starts of each split
    (at most ``max_starts`` per split); rows as in the module docstring."""
    if not model.config.predict_change:
        raise ValueError(
            "the model has no prior heights: pass a checkpoint of a config with predict_change "
            "(tutorial, tiny)."
        )
    tpl = dataset.template(subject)
    faces, T = tpl.faces.numpy(), model.history
    out = {}
    for split in SPLITS:
        clips = [c for c in dataset.splits[split] if c.subject == subject]
        jobs = [(c, a) for c in clips for a in rollout_starts(c.start, c.stop, DYNAMICS_STEPS)]
        acc: dict[str, list[float]] = {}
        for clip, a in jobs[:max_starts]:
            seq = dataset.sequence(subject, clip.motion)
            q, t = seq.fit_quats, seq.fit_trans
            fit = dataset.fitted_body(subject, clip.motion)[0]
            pts = scan_points_near_body(seq.scan_points[a].numpy(), fit[a])
            v, n = pose_template(tpl, q[a], t[a])
            sub, k_net = tpl.knn_idx, model.config.decoder.k
            with torch.no_grad():
                pred = model.predict(
                    scan_heights(dataset, subject, clip.motion)[a - T : a],
                    q[a - T : a + 1],
                    t[a - T : a + 1],
                )
                hp = model.next_heights(pred).cpu()
                lo, hi = pred.bounds(0.1)
                box = (lo.cpu().numpy(), hi.cpu().numpy())
                meshes = {
                    "displaced template (its triangles)": ((v + hp[:, None] * n).numpy(), faces)
                }
                for k in ks:
                    meshes[f"prior alone, {k} of all vertices"] = _prior_mesh(
                        v, n, hp, k, box, resolution
                    )
                meshes[f"prior alone, {k_net} of the k-NN subsample"] = _prior_mesh(
                    v[sub], n[sub], hp[sub], k_net, box, resolution
                )
                meshes["model's SDF (prior + network)"] = predicted_mesh(pred.detach(), resolution)
            meshes["noise floor (true surface)"] = (
                dataset.true_surface(subject, clip.motion)[a].numpy(),
                faces,
            )
            for name, mesh in meshes.items():
                acc.setdefault(name, []).append(float(scan_to_mesh_distance(pts, *mesh).mean()))
        if acc:  # a split with no start (the tiny dataset's interpolation set) has no row
            out[split] = {name: 1e3 * float(np.mean(values)) for name, values in acc.items()}
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, default=SHIPPED)
    parser.add_argument("--ks", type=int, nargs="+", default=[4, 6, 10, 20])
    parser.add_argument("--resolution", type=int, default=128)
    parser.add_argument("--max-starts", type=int, default=None, help="per split")
    args = parser.parse_args(argv)
    config = TrainConfig.from_dict(load_checkpoint(args.checkpoint)["config"])
    ds = Dataset(config.dataset)
    model, _ = load_model(args.checkpoint, ds)
    print(f"{args.checkpoint}: its prior_k = {model.config.decoder.prior_k}")
    result = prior_distances(model, ds, config.subject, args.ks, args.resolution, args.max_starts)
    print("| mesh after one step | interpolation (mm) | extrapolation (mm) |")
    print("| --- | --- | --- |")
    names = next(iter(result.values()))
    for name in names:
        row = [f"{result[s][name]:.3f}" if s in result else "-" for s in SPLITS]
        print(f"| {name} | {row[0]} | {row[1]} |")
    return result


if __name__ == "__main__":
    main()
