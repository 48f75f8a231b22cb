"""A prediction does not depend on where the body stands or which way it faces.

The world's soft tissue is driven by the skinned acceleration alone, so a whole sequence
turned and moved rigidly jiggles the same. The encoder expresses everything about the root
in the root's frame at p_{t+1} (`encoding.to_root_frame`); the decoder's inputs (d, c) are
rotation-invariant; so the predicted heights are unchanged, by construction.
"""

from __future__ import annotations

import math

import pytest
import torch

from data_synth.body import build_template, pose_template
from data_synth.motions import make_motion
from geometry3d import quat_from_axis_angle, quat_mul, quat_rotate
from minimal_autoavatar.encoding import pose_features, to_root_frame
from minimal_autoavatar.model import AutoAvatar, model_config

T = 3


@pytest.fixture(scope="module")
def template():
    return build_template("B", "tiny")


@pytest.fixture(scope="module")
def frames():
    m = make_motion("one_leg_loose", 40, seed=0)
    return m.local_quats[26:30].float(), m.root_trans[26:30].float()


def moved(template, quats, trans, axis_angle, shift):
    """The same sequence turned by G (axis-angle, radians) about the origin and shifted."""
    G = quat_from_axis_angle(torch.tensor(axis_angle, dtype=torch.float32))
    J0 = template.rest_joints[0].float()
    q = quats.clone()
    q[:, 0] = quat_mul(G, quats[:, 0])
    t = quat_rotate(G, J0 + trans) + torch.tensor(shift) - J0
    return q, t


def random_model(template, variant: str, **encoder) -> AutoAvatar:
    """A model whose features are not all zero: an untrained UNet's head is zero, and a zero
    network would be invariant trivially."""
    cfg = model_config(
        variant, "tutorial", predict_change=True, fill_holes=True, uv_resolution=32,
        unet_depth=2, unet_width=8, **encoder,
    )  # fmt: skip
    torch.manual_seed(0)
    model = AutoAvatar(cfg, template)
    with torch.no_grad():
        model.encoder.unet.head.weight.normal_(0, 0.05)
        model.decoder.head[-1].weight.normal_(0, 0.05)
    return model.eval()


@pytest.mark.parametrize(
    "axis_angle, shift",
    [((0.0, math.pi / 2, 0.0), (0.3, 0.0, -1.2)), ((0.0, -2.1, 0.0), (-2.0, 0.05, 0.7))],
)
def test_the_posed_body_moves_rigidly(template, frames, axis_angle, shift):
    q, t = frames
    q2, t2 = moved(template, q, t, axis_angle, shift)
    v = pose_template(template, q, t)[0]
    v2 = pose_template(template, q2, t2)[0]
    G = quat_from_axis_angle(torch.tensor(axis_angle))
    assert (quat_rotate(G, v) + torch.tensor(shift) - v2).norm(dim=-1).max() < 1e-5


def test_encoder_inputs_are_unchanged_by_any_rigid_motion(template, frames):
    q, t = frames
    g = torch.Generator().manual_seed(1)
    W = torch.eye(24)
    for _ in range(4):
        axis_angle = (torch.rand(3, generator=g) * 2 - 1) * 3.0  # any axis, not only vertical
        shift = (torch.rand(3, generator=g) * 4 - 2).tolist()
        q2, t2 = moved(template, q, t, axis_angle.tolist(), shift)
        a = pose_features(q, t, template.weights, W)
        b = pose_features(q2, t2, template.weights, W)
        torch.testing.assert_close(a, b, atol=2e-6, rtol=0)


def test_without_the_root_frame_the_inputs_would_change(template, frames):
    """The check above can fail: the world-frame root velocity does change with a turn (here
    about a horizontal axis: this motion's root moves up and down)."""
    q, t = frames
    q2, t2 = moved(template, q, t, (math.pi / 2, 0.0, 0.0), (0.3, 0.0, -1.2))
    v, v2 = t[1:] - t[:-1], t2[1:] - t2[:-1]
    assert (v - v2).abs().max() > 1e-4  # metres per frame
    dp = quat_mul(q[1:, 0], q[:-1, 0] * torch.tensor([1.0, -1, -1, -1]))
    dp2 = quat_mul(q2[1:, 0], q2[:-1, 0] * torch.tensor([1.0, -1, -1, -1]))
    _, r = to_root_frame(q[:, 0], dp, v)
    _, r2 = to_root_frame(q2[:, 0], dp2, v2)
    torch.testing.assert_close(r, r2, atol=1e-6, rtol=0)


# the tutorial model's inputs: the poses of the newest 2 of T = 3 derivatives, and the skin's
# acceleration (`encoding.EncoderConfig`)
ACCELERATION = dict(pose_history=2, with_skin_acceleration=True)


@pytest.mark.parametrize(
    "variant, encoder",
    [("Ours", {}), ("Ours", ACCELERATION), ("Pose+dPose", {}), ("Pose", {})],
)
def test_predicted_heights_do_not_depend_on_heading_or_position(template, frames, variant, encoder):
    model = random_model(template, variant, **encoder)
    q, t = frames
    g = torch.Generator().manual_seed(2)
    H = (
        0.004 + 0.01 * torch.rand(T, template.num_verts, generator=g)
        if model.uses_heights
        else None
    )
    with torch.no_grad():
        pred = model.predict(H, q, t)
        h = model.heights_from_prediction(pred)
        assert h.abs().max() > 1e-3  # the network does move the surface off the template
        for angle, shift in [(math.pi / 2, (0.3, 0.0, -1.2)), (-2.3, (1.5, 0.0, 2.0))]:
            q2, t2 = moved(template, q, t, (0.0, angle, 0.0), shift)
            h2 = model.heights_from_prediction(model.predict(H, q2, t2))
            diff = (h - h2).abs()
            assert float(diff.mean()) < 1e-5  # 0.01 mm
            assert float(diff.max()) < 2e-4
