"""Fitted poses: the analogue of the AMASS / MoSh fits that come with DFaust.

AutoAvatar never sees the true pose: its inputs are the poses of a parametric body
fitted to the scans. A fit is close but not exact (a few degrees per joint, 5-10 mm
at the root), its errors drift slowly rather than flicker (the fitter regularises in
time), and it is a rigid articulated body, so it contains no soft-tissue dynamics at
all: everything the fit misses is left for the model to explain from the scans.

Here a fit is the true pose with smooth random errors: white Gaussian noise low-pass
filtered by a Gaussian kernel of width ``smoothness_s``, scaled to the requested RMS,
applied to the *global* orientation of every joint and as a shift of the root. The
errors are global because a fitter matches surface markers: a few degrees off at the
shoulder is corrected at the elbow rather than carried to the hand, so vertex errors
stay at the centimetre level of real fits. (Independent local errors would compound
along the chain: 3 degrees per joint put the hands 5-10 cm off.)
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.ndimage import gaussian_filter1d

from data_synth.skeleton import NUM_JOINTS, PARENTS, global_rotations
from geometry3d import (
    check_shape,
    quat_conjugate,
    quat_from_axis_angle,
    quat_identity,
    quat_mul,
    quat_normalize,
)

__all__ = ["fit_poses", "smooth_noise"]


def smooth_noise(
    rng: np.random.Generator, n_frames: int, shape: tuple[int, ...], sigma_frames: float
) -> np.ndarray:
    """Stationary Gaussian noise, smooth in time, with unit variance per entry.

    rng: the generator to draw from. n_frames: N. shape: trailing shape of each frame.
    sigma_frames: standard deviation of the Gaussian smoothing kernel, in frames (> 0).
    Returns (N, *shape) float64. The white noise is drawn with 4 sigma of margin on both
    sides, so every returned frame sees the whole kernel (no edge effects), and it is
    divided by the kernel's L2 norm, which is the filtered noise's standard deviation.
    """
    if sigma_frames <= 0:
        raise ValueError(f"sigma_frames must be > 0, got {sigma_frames}.")
    pad = int(math.ceil(4.0 * sigma_frames))
    white = rng.standard_normal((n_frames + 2 * pad, *shape))
    smooth = gaussian_filter1d(white, sigma_frames, axis=0, mode="constant", truncate=4.0)
    impulse = np.zeros(2 * pad + 1)
    impulse[pad] = 1.0
    kernel = gaussian_filter1d(impulse, sigma_frames, mode="constant", truncate=4.0)
    return smooth[pad : pad + n_frames] / np.linalg.norm(kernel)


def fit_poses(
    local_quats: torch.Tensor,
    root_trans: torch.Tensor,
    rng: np.random.Generator | int,
    rot_error_deg: float = 3.0,
    trans_error_m: float = 0.007,
    smoothness_s: float = 0.5,
    fps: float = 60.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """A simulated body-model fit of a true pose sequence.

    local_quats: (N, 24, 4) true local joint rotations, unit quaternions (w, x, y, z).
    root_trans: (N, 3) true root translation, metres.
    rng: a numpy Generator, or an int seed for one; the only source of randomness.
    rot_error_deg: RMS error of each joint's global orientation, degrees (the angle of
        G_true^-1 G_fit, G the rotation from the joint's frame to the world).
    trans_error_m: RMS root position error, metres (the length of the 3-D error).
    smoothness_s: standard deviation of the Gaussian kernel that smooths the errors in
        time, seconds; errors change little over that time scale.
    fps: frames per second of the sequence.
    Returns (fitted_quats (N, 24, 4) float32 with w >= 0, fitted_trans (N, 3) float32).
    """
    check_shape("local_quats", local_quats, (NUM_JOINTS, 4))
    check_shape("root_trans", root_trans, (3,))
    if local_quats.dim() != 3 or root_trans.shape != (local_quats.shape[0], 3):
        raise ValueError(
            f"local_quats must be (N, 24, 4) and root_trans (N, 3) with the same N, got "
            f"{tuple(local_quats.shape)} and {tuple(root_trans.shape)}."
        )
    if not isinstance(rng, (np.random.Generator, int, np.integer)):
        raise TypeError(f"rng must be a numpy Generator or an int seed, got {type(rng).__name__}.")
    if rot_error_deg < 0 or trans_error_m < 0 or smoothness_s <= 0 or fps <= 0:
        raise ValueError(
            "rot_error_deg and trans_error_m must be >= 0, smoothness_s and fps > 0; got "
            f"{rot_error_deg}, {trans_error_m}, {smoothness_s}, {fps}."
        )
    rng = np.random.default_rng(rng)
    n = local_quats.shape[0]
    sigma = smoothness_s * fps
    # Three independent components of variance e^2 / 3 give a 3-D RMS of e.
    rot = smooth_noise(rng, n, (NUM_JOINTS, 3), sigma) * math.radians(rot_error_deg) / math.sqrt(3)
    trans = smooth_noise(rng, n, (3,), sigma) * trans_error_m / math.sqrt(3.0)
    err = quat_from_axis_angle(torch.from_numpy(rot))
    glob = global_rotations(local_quats.double())
    fitted_glob = quat_mul(glob, err)
    # back to local rotations: L_j = G_parent^-1 G_j
    parent_glob = torch.cat(
        [quat_identity(n, 1, dtype=torch.float64), fitted_glob[:, list(PARENTS[1:])]], dim=1
    )
    fitted = quat_normalize(quat_mul(quat_conjugate(parent_glob), fitted_glob))
    return fitted.float(), (root_trans.double() + torch.from_numpy(trans)).float()
