"""Procedural motions: shapes, rest start, smoothness, hops, seeding, errors."""

from __future__ import annotations

import pytest
import torch

from data_synth.motions import MOTION_NAMES, make_motion
from geometry3d import quat_conjugate, quat_mul, quat_to_axis_angle

DFAUST_NAMES = (
    "chicken_wings",
    "running_on_spot",
    "jumping_jacks",
    "one_leg_jump",
    "one_leg_loose",
    "shake_arms",
)
JUMPING = ("running_on_spot", "jumping_jacks", "one_leg_jump", "light_hopping")


def _angular_velocity(quats: torch.Tensor, fps: float) -> torch.Tensor:
    """(N-1, 24, 3) rad/s from consecutive local rotations."""
    dq = quat_mul(quats[1:], quat_conjugate(quats[:-1]))
    return quat_to_axis_angle(dq) * fps


def test_names_cover_the_dfaust_motions():
    assert set(DFAUST_NAMES) <= set(MOTION_NAMES) and len(MOTION_NAMES) >= 8


@pytest.mark.parametrize("name", MOTION_NAMES)
def test_shapes_unit_quaternions_and_rest_start(name):
    m = make_motion(name, 90, seed=3, hold_frames=30)
    assert m.local_quats.shape == (120, 24, 4) and m.root_trans.shape == (120, 3)
    assert m.local_quats.dtype == torch.float32 and m.root_trans.dtype == torch.float32
    assert m.n_frames == 120 and m.n_active == 90 and m.fps == 60.0
    assert torch.allclose(m.local_quats.norm(dim=-1), torch.ones(120, 24), atol=1e-6)
    assert (m.local_quats[..., 0] >= 0).all()
    identity = torch.tensor([1.0, 0.0, 0.0, 0.0])
    # frame 0 is the rest pose; the quintic ramp leaves it with zero velocity and
    # acceleration, so frame 1 is still within a tenth of a degree and a millimetre
    assert torch.equal(m.local_quats[0], identity.expand(24, 4))
    assert torch.equal(m.root_trans[0], torch.zeros(3))
    assert quat_to_axis_angle(m.local_quats[1]).norm(dim=-1).max() < 2e-3
    assert m.root_trans[1].abs().max() < 1e-3
    # the appended hold is exact rest
    assert torch.equal(m.local_quats[90:], identity.expand(30, 24, 4))
    assert torch.equal(m.root_trans[90:], torch.zeros(30, 3))


@pytest.mark.parametrize("name", MOTION_NAMES)
def test_velocity_is_continuous(name):
    # Sampled finely, a C1 motion changes its angular velocity by a vanishing amount per
    # frame; a velocity jump would stay a jump at any frame rate.
    fps = 1200.0
    m = make_motion(name, 2400, fps=fps, seed=1, hold_frames=120)
    w = _angular_velocity(m.local_quats.double(), fps)
    dw = (w[1:] - w[:-1]).norm(dim=-1).max()
    assert dw < 0.05 * w.norm(dim=-1).max()
    y = m.root_trans[:, 1].double()
    vy = (y[1:] - y[:-1]) * fps
    assert (vy[1:] - vy[:-1]).abs().max() < 0.05 * vy.abs().max() + 1e-6
    # bounded root acceleration: at most a few g
    ay = (vy[1:] - vy[:-1]) * fps
    assert ay.abs().max() < 60.0


@pytest.mark.parametrize("name", JUMPING)
def test_jumping_motions_leave_the_ground(name):
    m = make_motion(name, 300, seed=0)
    y = m.root_trans[:, 1]
    assert 0.03 < y.max() < 0.16  # apex above the touchdown height, metres
    # landing: the pelvis sinks fast below it, several times per clip
    dips = ((y[1:] < -0.02) & (y[:-1] >= -0.02)).sum()
    assert dips >= 3


def test_non_jumping_motion_stays_on_the_ground():
    m = make_motion("chicken_wings", 300, seed=0)
    assert m.root_trans[:, 1].max() < 1e-6


def test_seeds():
    a = make_motion("jumping_jacks", 120, seed=5)
    b = make_motion("jumping_jacks", 120, seed=5)
    c = make_motion("jumping_jacks", 120, seed=6)
    assert torch.equal(a.local_quats, b.local_quats) and torch.equal(a.root_trans, b.root_trans)
    assert (a.local_quats - c.local_quats).abs().max() > 0.05
    assert a.params != c.params


def test_amplitude_and_tempo():
    slow = make_motion("shake_arms", 200, seed=2, tempo=0.8)
    fast = make_motion("shake_arms", 200, seed=2, tempo=1.2)
    assert fast.params["freq_hz"] == pytest.approx(1.5 * slow.params["freq_hz"])
    small = make_motion("hips", 200, seed=2, amplitude=0.5)
    big = make_motion("hips", 200, seed=2, amplitude=1.0)
    ratio = big.root_trans[:, 0].abs().max() / small.root_trans[:, 0].abs().max()
    assert float(ratio) == pytest.approx(2.0, rel=1e-4)


def test_errors_name_the_problem():
    with pytest.raises(ValueError, match="chicken_wings.*jumping_jacks"):
        make_motion("moonwalk", 100)
    with pytest.raises(ValueError, match="n_frames"):
        make_motion("knees", 10)
    with pytest.raises(ValueError, match="amplitude"):
        make_motion("knees", 100, amplitude=5.0)
