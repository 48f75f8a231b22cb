"""Autoregressive rollout (paper Sec. 3.4, inference): animate a body from poses alone.

Given the fitted poses of a sequence and a start frame a, the model predicts frame a from
the heights of frames a-T .. a-1, measures the heights of its own prediction, and goes on
(the ``tutorial`` model feeds back its prior heights instead, ``ModelConfig.feed_back_prior``):

    H_{a-T..a-1} -> f_a -> H_a -> f_{a+1} -> H_{a+1} -> ...

The first T heights come from the ground truth (the heights measured on the raw scans,
`targets.scan_heights`), or, when there is none, from a pose-only model (``init_model``,
Table 1's "Pose" or "Pose+dPose", which needs no heights): each of the first T frames is
its prediction, measured by the same observer-point search.

The dynamic features of the head, hands and feet (`model.FROZEN_PARTS`) are frozen to those
of the first predicted frame, as in the paper (scans are noisiest there and the fit of the
head is poor). Nothing is differentiated: a rollout runs under ``torch.no_grad()``.

Command line: ``python -m minimal_autoavatar rollout --checkpoint models/tutorial.pt
--motion one_leg_loose`` writes one PLY per frame and a GIF of the rollout beside the true
surface.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from geometry3d import check_shape
from minimal_autoavatar.meshing import extract_mesh
from minimal_autoavatar.metrics import scan_to_mesh_distance
from minimal_autoavatar.model import AutoAvatar, Prediction

__all__ = [
    "RolloutResult",
    "rollout_step",
    "initial_heights",
    "rollout",
    "predicted_mesh",
    "write_rollout",
]

DISTANCE_CLIM_MM = 10.0  # the top of the colour scale of `write_rollout`'s distances


@dataclass
class RolloutResult:
    """What `rollout` produced.

    frames: the predicted frame indices a, a+1, ... (into the pose arrays).
    heights: (n, V) the heights of each predicted frame's surface (the observer search on its
        SDF), metres; the history fed back is these or, with ``ModelConfig.feed_back_prior``,
        the prior heights.
    history: (T, V) the heights the rollout started from.
    meshes: (verts (M, 3), faces (K, 3)) per predicted frame, when meshes were requested.
    """

    frames: list[int]
    heights: torch.Tensor
    history: torch.Tensor
    meshes: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)


def rollout_step(
    model: AutoAvatar,
    H: torch.Tensor,
    quats: torch.Tensor,
    trans: torch.Tensor,
    frozen: Prediction | None = None,
) -> tuple[Prediction, torch.Tensor]:
    """One autoregressive step: (prediction of frame t+1, the new history).

    H: (T, V) heights H_{t-T+1} .. H_t. quats (T+1, 24, 4), trans (T+1, 3): poses
    p_{t-T+1} .. p_{t+1}. frozen: the prediction whose features to keep on the frozen
    parts (or None).
    Returns the `Prediction` f_{t+1} and (T, V) heights H_{t-T+2} .. H_{t+1}: the oldest
    height dropped, the measured H_{t+1} appended.
    """
    with torch.no_grad():
        pred = model.predict(H, quats, trans, frozen=frozen)
        h = model.heights_from_prediction(pred)
    return pred, torch.cat((H[1:], h[None]), dim=0)


def _window(x: torch.Tensor, stop: int, length: int) -> torch.Tensor:
    """x[stop - length : stop], the first entry repeated where the window starts before 0."""
    idx = torch.arange(stop - length, stop).clamp_min(0)
    return x[idx]


def initial_heights(
    init_model: AutoAvatar, quats: torch.Tensor, trans: torch.Tensor, start: int, history: int
) -> torch.Tensor:
    """(history, V) heights of frames start-history .. start-1 from a pose-only model.

    Each frame is predicted from its own pose history (frames before 0 repeat frame 0, a
    body at rest before the sequence starts) and measured by the observer-point search.
    """
    if init_model.uses_heights:
        raise ValueError(
            "init_model must be a pose-only model (variant 'Pose' or 'Pose+dPose', which take "
            "no heights); this one needs heights itself."
        )
    T = init_model.history
    out = []
    with torch.no_grad():
        for a in range(start - history, start):
            pred = init_model.predict(
                None, _window(quats, a + 1, T + 1), _window(trans, a + 1, T + 1)
            )
            out.append(init_model.heights_from_prediction(pred))
    return torch.stack(out)


def predicted_mesh(
    pred: Prediction, resolution: int = 128, margin: float = 0.1
) -> tuple[np.ndarray, np.ndarray]:
    """The zero level set of a one-frame prediction: coarse-to-fine marching cubes in the
    posed body's box grown by ``margin`` metres (`meshing.extract_mesh`)."""
    lo, hi = pred.bounds(margin)
    return extract_mesh(pred.detach(), (lo.cpu().numpy(), hi.cpu().numpy()), resolution)


def rollout(
    model: AutoAvatar,
    quats: torch.Tensor,
    trans: torch.Tensor,
    start: int,
    n_steps: int,
    history: torch.Tensor | None = None,
    init_model: AutoAvatar | None = None,
    freeze: bool = True,
    mesh_resolution: int | None = None,
    callback: Callable[[int, Prediction, torch.Tensor], None] | None = None,
    progress: bool = False,
    measure_frames=None,
) -> RolloutResult:
    """Roll the model out for ``n_steps`` frames from frame ``start``.

    quats: (F, 24, 4), trans: (F, 3): the fitted poses of the whole sequence.
    start: the first predicted frame a; T <= a and a + n_steps <= F.
    history: (T, V) the heights of frames a-T .. a-1 (e.g. ``scan_heights(ds, s, m)[a-T:a]``); or
        None, and then ``init_model`` (pose-only) makes them.
    freeze: keep the features of FROZEN_PARTS at those of the first predicted frame.
    mesh_resolution: when given, a mesh per predicted frame at this resolution.
    callback: called as callback(frame, prediction, heights) after every step.
    measure_frames: the frames whose heights to measure (default: all). Only a model that
    feeds back its prior heights (``ModelConfig.feed_back_prior``) can leave frames out (the
    others need every frame's heights for their history); a frame left out costs no
    observer-point search, and its heights are NaN.
    Returns a `RolloutResult`.
    """
    check_shape("quats", quats, (-1, 24, 4), "Pass the sequence's fitted poses (F, 24, 4).")
    check_shape("trans", trans, (-1, 3), "Pass the sequence's root translations (F, 3).")
    T, F = model.history, quats.shape[0]
    if trans.shape[0] != F:
        raise ValueError(f"quats has {F} frames but trans has {trans.shape[0]}.")
    if not (T <= start and n_steps >= 1 and start + n_steps <= F):
        raise ValueError(
            f"need {T} <= start (T frames of history) and start + n_steps <= {F} frames, with "
            f"n_steps >= 1; got start={start}, n_steps={n_steps}."
        )
    if not model.uses_heights:
        raise ValueError("model takes no heights, so it has nothing to roll out: use predict().")
    V = model.template.num_verts
    if history is None:
        if init_model is None:
            raise ValueError(
                "pass history (T, V) ground-truth heights, or init_model, a pose-only model "
                "that predicts them from poses."
            )
        history = initial_heights(init_model, quats, trans, start, T)
    check_shape("history", history, (V,), f"Pass the (T, {V}) heights before the start frame.")
    if history.shape[0] != T:
        raise ValueError(f"history must hold T = {T} frames of heights, got {history.shape[0]}.")
    device = model.knn_idx.device
    H = history.to(device).float()
    result = RolloutResult(frames=[], heights=torch.empty(0, V), history=H.cpu())
    frozen = None
    steps = range(start, start + n_steps)
    if progress:
        from tqdm.auto import tqdm

        steps = tqdm(steps, desc="rollout", unit="frame")
    heights = []
    prior = model.config.feed_back_prior
    for a in steps:
        window = quats[a - T : a + 1], trans[a - T : a + 1]
        if not prior or measure_frames is None or a in measure_frames:
            pred, H = rollout_step(model, H, *window, frozen)
            measured = H[-1]  # the heights of the predicted surface
        else:
            with torch.no_grad():
                pred = model.predict(H, *window, frozen=frozen)
            measured = torch.full((V,), math.nan, device=device)
            H = torch.cat((H[1:], measured[None]), dim=0)
        if prior:  # the history takes the prior heights instead
            H = torch.cat((H[:-1], model.next_heights(pred)[None]), dim=0)
        if freeze and frozen is None:
            frozen = pred.detach()
        result.frames.append(a)
        heights.append(measured.cpu())
        if mesh_resolution is not None:
            result.meshes.append(predicted_mesh(pred, mesh_resolution))
        if callback is not None:
            callback(a, pred, measured)
    result.heights = torch.stack(heights)
    return result


def write_rollout(
    result: RolloutResult,
    out: Path,
    truth: np.ndarray | None = None,
    faces: np.ndarray | None = None,
    fps: float = 20.0,
) -> list[Path]:
    """PLY files ``frame_XXXX.ply`` of the predicted meshes, and ``rollout.gif``: the
    rollout, and, when the true surface is given (truth (n, V, 3) with the template's faces),
    the rollout coloured by each vertex's distance to it (mm, on a fixed scale of 0 to
    ``DISTANCE_CLIM_MM``, so the frames compare) beside it. Every file is written beside its
    final name and renamed into place, and the frames of an earlier rollout in ``out`` that
    this one does not have are removed, so the folder holds one rollout, whole. Returns the
    written paths."""
    import trimesh

    from minimal_autoavatar import viz

    if not result.meshes:
        raise ValueError("the rollout has no meshes: run rollout(..., mesh_resolution=128).")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for a, (v, f) in zip(result.frames, result.meshes, strict=True):
        p = out / f"frame_{a:04d}.ply"
        tmp = p.with_suffix(".tmp.ply")
        trimesh.Trimesh(v, f, process=False).export(tmp)
        os.replace(tmp, p)
        paths.append(p)
    for old in set(out.glob("frame_*.ply")) - set(paths):  # an earlier, longer rollout's
        old.unlink()
    sequences, faces_list = [list(result.meshes)], [None]
    titles, scalars = ["rollout (prediction)"], None
    if truth is not None:
        if faces is None:
            raise ValueError("truth needs faces: pass the template's (F, 3) triangles.")
        truth = np.asarray(truth)
        sequences.append(truth)
        faces_list.append(faces)
        titles = ["prediction: distance to the true surface", "true surface"]
        if len(truth) != len(result.meshes):
            raise ValueError(
                f"truth must hold one surface per predicted frame ({len(result.meshes)}), "
                f"got {len(truth)}."
            )
        pairs = zip(result.meshes, truth, strict=True)
        scalars = [[1e3 * scan_to_mesh_distance(v, t, faces) for (v, _), t in pairs], None]
    gif = out / "rollout.gif"
    tmp = viz.animate(
        sequences, faces_list, out / "rollout.tmp.gif", fps=fps, titles=titles, scalars=scalars,
        clim=(0.0, DISTANCE_CLIM_MM), cmap="inferno", window_size=(460, 520),
        scalar_title="mm", zoom=1.35,
        # upright at the panel's right edge, clear of the feet
        scalar_bar=dict(vertical=True, position_x=0.86, position_y=0.2, height=0.6, width=0.06),
    )  # fmt: skip
    os.replace(tmp, gif)
    paths.append(gif)
    return paths
