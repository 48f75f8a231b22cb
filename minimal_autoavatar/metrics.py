"""The surface-position metric of the paper (Sec. 4.1) and its rollout protocol.

Scan-to-prediction distance: the mean distance from each point of a raw scan to the
closest point of the predicted surface (the marching-cubes mesh of the predicted SDF), in
millimetres. The paper uses the vertices of a decimated scan (about 10k) with the points
farther than 10 cm from the body removed; here the scan's stored surface samples
(``Sequence.scan_points``, a few thousand uniform samples of the raw scan) play that role,
with the same 10 cm cut. Distances are exact point-to-triangle distances (trimesh).

The noise floor: the same distance from the scan to the *true* surface. No model can be
expected to get much below it, because the scan itself is noisy (depth noise, outliers,
normals estimated from depth).

Protocol (Sec. 4.1): on each clip of an evaluation split, a rollout starts every 20 frames
(the 20th frame of the clip, the 40th, ...), with the ground-truth heights only before its
first frame; the error after k rollout steps is that of the k-th predicted frame, averaged
over the rollouts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree

from minimal_autoavatar.rollout import predicted_mesh, rollout

__all__ = [
    "MAX_BODY_DISTANCE",
    "scan_points_near_body",
    "scan_to_mesh_distance",
    "rollout_starts",
    "RolloutErrors",
    "evaluate_rollouts",
]

MAX_BODY_DISTANCE = 0.1  # metres: scan points farther from the body are not evaluated


def scan_points_near_body(
    points, body_verts, max_distance: float = MAX_BODY_DISTANCE
) -> np.ndarray:
    """The scan points (P, 3) within ``max_distance`` metres of a body vertex (V, 3)."""
    p = np.asarray(points, dtype=np.float64)
    d, _ = cKDTree(np.asarray(body_verts, dtype=np.float64)).query(p)
    return p[d <= max_distance]


def scan_to_mesh_distance(points, mesh_verts, mesh_faces) -> np.ndarray:
    """(P,) metres: the distance from each point (P, 3) to the closest point of the mesh."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (P, 3), got {p.shape}.")
    mesh = trimesh.Trimesh(
        np.asarray(mesh_verts, np.float64), np.asarray(mesh_faces), process=False
    )
    if len(mesh.faces) == 0:
        raise ValueError("the mesh has no faces; nothing to measure a distance to.")
    _, dist, _ = trimesh.proximity.closest_point(mesh, p)
    return dist


def rollout_starts(clip_start: int, clip_stop: int, steps: int, every: int = 20) -> list[int]:
    """First frames of the rollouts on a clip: every ``every`` frames from the clip's
    ``every``-th frame, as long as ``steps`` predicted frames fit in the clip."""
    return list(range(clip_start + every, clip_stop - steps + 1, every))


@dataclass
class RolloutErrors:
    """Mean scan-to-prediction distance (mm) after each number of rollout steps, the noise
    floor (scan to true surface, mm) on the same frames, and how many rollouts were averaged."""

    prediction_mm: dict[int, float]
    noise_floor_mm: dict[int, float]
    n_rollouts: int

    def table(self) -> str:
        lines = ["steps  prediction (mm)  true surface (mm)"]
        for k in self.prediction_mm:
            lines.append(f"{k:5d}  {self.prediction_mm[k]:15.2f}  {self.noise_floor_mm[k]:17.2f}")
        return "\n".join(lines)


def evaluate_rollouts(
    model,
    dataset,
    subject: str,
    split: str,
    steps: tuple[int, ...] = (1, 8),
    every: int = 20,
    resolution: int = 128,
    max_rollouts: int | None = None,
    progress: bool = False,
) -> RolloutErrors:
    """The paper's protocol on one split of one subject (module docstring).

    model: a trained `AutoAvatar`. dataset: the `data_synth.dataset.Dataset` it was
    trained on. split: "interpolation" or "extrapolation" (or "train"). steps: the rollout
    lengths to report. resolution: of the meshes (paper: 256). max_rollouts: evaluate only
    the first so many rollouts (a quick check). Returns `RolloutErrors`.
    """
    if not steps or min(steps) < 1:
        raise ValueError(f"steps must be positive rollout lengths, got {steps}.")
    clips = [c for c in dataset.splits[split] if c.subject == subject]
    n_steps = max(steps)
    jobs = [(c, a) for c in clips for a in rollout_starts(c.start, c.stop, n_steps, every)]
    if max_rollouts is not None:
        jobs = jobs[:max_rollouts]
    if not jobs:
        raise ValueError(f"no rollout of {n_steps} steps fits in the {split} clips of {subject}.")
    faces = dataset.template(subject).faces.numpy()
    pred_err: dict[int, list[float]] = {k: [] for k in steps}
    floor_err: dict[int, list[float]] = {k: [] for k in steps}
    T = model.history
    if progress:
        from tqdm.auto import tqdm

        jobs = tqdm(jobs, desc=f"{split} rollouts")
    for clip, a in jobs:
        seq = dataset.sequence(subject, clip.motion)
        true = dataset.true_surface(subject, clip.motion)
        meshes = {}

        def keep(frame, pred, _h, a=a, meshes=meshes):
            k = frame - a + 1
            if k in pred_err:
                meshes[k] = predicted_mesh(pred, resolution)

        with torch.no_grad():
            rollout(
                model,
                seq.fit_quats,
                seq.fit_trans,
                a,
                n_steps,
                history=seq.gt_heights[a - T : a],
                callback=keep,
            )
        for k, (v, f) in meshes.items():
            frame = a + k - 1
            body = model.body(seq.fit_quats[frame], seq.fit_trans[frame])[0].cpu().numpy()
            pts = scan_points_near_body(seq.scan_points[frame].numpy(), body)
            pred_err[k].append(1000.0 * float(scan_to_mesh_distance(pts, v, f).mean()))
            floor_err[k].append(
                1000.0 * float(scan_to_mesh_distance(pts, true[frame].numpy(), faces).mean())
            )
    return RolloutErrors(
        prediction_mm={k: float(np.mean(v)) for k, v in pred_err.items()},
        noise_floor_mm={k: float(np.mean(v)) for k, v in floor_err.items()},
        n_rollouts=len(jobs),
    )
