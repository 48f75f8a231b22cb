"""Fitted poses: error magnitude, smoothness, seeding."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from data_synth.fits import fit_poses, smooth_noise
from data_synth.motions import make_motion
from data_synth.skeleton import global_rotations
from geometry3d import quat_conjugate, quat_mul, quat_to_axis_angle


@pytest.fixture(scope="module")
def motion():
    # long enough for ~100 independent error samples per joint at smoothness 0.5 s
    return make_motion("running_on_spot", 6000, seed=0)


def _errors(motion, fq, ft):
    # the errors live on each joint's global orientation (see data_synth/fits.py)
    true_glob = global_rotations(motion.local_quats.double())
    rel = quat_mul(quat_conjugate(true_glob), global_rotations(fq.double()))
    angle = quat_to_axis_angle(rel).norm(dim=-1)  # (N, 24) radians
    shift = (ft.double() - motion.root_trans.double()).norm(dim=-1)  # (N,) metres
    return angle, shift


def test_errors_have_the_configured_magnitude(motion):
    fq, ft = fit_poses(motion.local_quats, motion.root_trans, 0, rot_error_deg=3.0)
    assert fq.shape == (6000, 24, 4) and ft.shape == (6000, 3) and fq.dtype == torch.float32
    assert torch.allclose(fq.norm(dim=-1), torch.ones(6000, 24), atol=1e-6)
    angle, shift = _errors(motion, fq, ft)
    rms_deg = torch.rad2deg(angle.pow(2).mean(dim=0).sqrt())
    assert ((rms_deg > 2.4) & (rms_deg < 3.6)).all(), rms_deg
    assert 0.0056 < shift.pow(2).mean().sqrt() < 0.0084


def test_errors_are_smooth(motion):
    fq, ft = fit_poses(motion.local_quats, motion.root_trans, 1, smoothness_s=0.5)
    rel = quat_mul(
        quat_conjugate(global_rotations(motion.local_quats.double())),
        global_rotations(fq.double()),
    )
    err = quat_to_axis_angle(rel)
    step = (err[1:] - err[:-1]).norm(dim=-1).max()
    # per frame at most a tenth of the RMS error (white noise would jump by the RMS)
    assert step < math.radians(3.0) / 10
    trans_step = ((ft - motion.root_trans)[1:] - (ft - motion.root_trans)[:-1]).norm(dim=-1)
    assert trans_step.max() < 0.007 / 10


def test_seeding(motion):
    q, t = motion.local_quats[:300], motion.root_trans[:300]
    a = fit_poses(q, t, np.random.default_rng(7))
    b = fit_poses(q, t, 7)
    c = fit_poses(q, t, 8)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert (a[0] - c[0]).abs().max() > 1e-3 and (a[1] - c[1]).abs().max() > 1e-4


def test_smooth_noise_has_unit_variance():
    x = smooth_noise(np.random.default_rng(0), 20000, (8,), sigma_frames=10.0)
    assert x.shape == (20000, 8)
    assert x.std() == pytest.approx(1.0, rel=0.05)


def test_errors_name_the_argument(motion):
    q, t = motion.local_quats[:10], motion.root_trans[:10]
    with pytest.raises(ValueError, match="root_trans"):
        fit_poses(q, t[:5], 0)
    with pytest.raises(TypeError, match="rng"):
        fit_poses(q, t, "seed")
    with pytest.raises(ValueError, match="smoothness_s"):
        fit_poses(q, t, 0, smoothness_s=0.0)


def test_errors_do_not_compound_along_the_chain(motion):
    # a fitter matches the surface: the hand is about as far off as the shoulder
    from data_synth.body import build_template, pose_template

    template = build_template("A", "tiny")
    q, t = motion.local_quats[:600], motion.root_trans[:600]
    fq, ft = fit_poses(q, t, 3, rot_error_deg=3.0)
    true, _ = pose_template(template, q, t)
    fit, _ = pose_template(template, fq, ft)
    err = (fit - true).norm(dim=-1)
    hands = template.part_mask("left_hand", "right_hand")
    assert err[:, hands].pow(2).mean().sqrt() < 0.03  # metres
    assert err.pow(2).mean().sqrt() < 0.02  # real body-model fits are 1-2 cm off
