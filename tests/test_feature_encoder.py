"""The dynamic feature encoder of Sec. 3.2 and its Table 1 configurations."""

from __future__ import annotations

import pytest
import torch

from data_synth.body import build_template
from data_synth.skeleton import PARENTS
from geometry3d import quat_from_axis_angle
from minimal_autoavatar.encoding import (
    ENCODER_VARIANTS,
    DynamicFeatureEncoder,
    encoder_config,
    vertex_input_channels,
)

SMALL = dict(uv_resolution=32, unet_depth=2, unet_width=4, feature_channels=6)


@pytest.fixture(scope="module")
def template():
    return build_template("A", "tiny")


def history(template, *batch: int, seed: int = 0):
    """Random (H (..., 3, V), quats (..., 4, 24, 4), root_trans (..., 4, 3)), T = 3."""
    g = torch.Generator().manual_seed(seed)
    H = 0.01 * torch.randn(*batch, 3, template.num_verts, generator=g)
    quats = quat_from_axis_angle(0.3 * torch.randn(*batch, 4, 24, 3, generator=g))
    root = 0.02 * torch.randn(*batch, 4, 3, generator=g)
    return H, quats, root


def make(template, variant: str, **kw) -> DynamicFeatureEncoder:
    torch.manual_seed(0)
    return DynamicFeatureEncoder(encoder_config(variant, **{**SMALL, **kw}), template, PARENTS)


@pytest.mark.parametrize("variant", list(ENCODER_VARIANTS))
def test_shapes_channels_and_zero_init(template, variant):
    enc = make(template, variant)
    cfg = enc.config
    H, quats, root = history(template, 2)
    H = H if cfg.with_heights else None
    x = enc.vertex_inputs(H, quats, root)
    want = vertex_input_channels(
        24, 3, cfg.with_heights, cfg.with_pose_derivatives, cfg.with_height_derivatives
    )
    assert x.shape == (2, template.num_verts, want) and cfg.in_channels == want
    assert enc.unet.stem.in_channels == want
    Z = enc(H, quats, root)
    assert Z.shape == (2, template.num_verts, 6) and Z.dtype == torch.float32
    assert torch.equal(Z, torch.zeros_like(Z))  # the zero-initialised head: Z = tanh(0)
    assert enc(None if H is None else H[0], quats[0], root[0]).shape == (template.num_verts, 6)


def test_table1_channel_counts():
    # Pose: 24 quaternions; + dPose: 3 frames of 23 localized quaternions and the root's
    # 4 + 3; Ours: + 20 H_t and 2 g(dH_k).
    assert encoder_config("Pose").in_channels == 96
    assert encoder_config("Pose+dPose").in_channels == 96 + 3 * (23 * 4 + 7)
    assert encoder_config("Ours").in_channels == 96 + 3 * (23 * 4 + 7) + 3
    assert encoder_config("Ours", with_height_derivatives=False).in_channels == 96 + 297 + 1
    # the tutorial model: 12 frames of heights, the poses of the last 3 and 2 accelerations
    longer = encoder_config("Ours", history=12, pose_history=3, with_skin_acceleration=True)
    assert longer.in_channels == 96 + 297 + 12 + 2
    paper = encoder_config("Ours", "paper")
    assert (paper.uv_resolution, paper.unet_depth, paper.feature_channels) == (256, 4, 64)


def test_heights_are_wired_through(template):
    enc = make(template, "Ours")
    H, quats, root = history(template)
    opt = torch.optim.Adam(enc.parameters(), lr=1e-2)
    target = torch.rand(template.num_verts, 6, generator=torch.Generator().manual_seed(1))
    for _ in range(2):  # the first step moves only the zero head; the second everything
        opt.zero_grad()
        (enc(H, quats, root) - target).square().mean().backward()
        opt.step()
    with torch.no_grad():
        Z = enc(H, quats, root)
        H2 = H.clone()
        H2[-1] += 0.01  # 1 cm more on every vertex at frame t
        assert float((enc(H2, quats, root) - Z).abs().max()) > 1e-4
        Zp = make(template, "Pose+dPose")(None, quats, root)
        assert Zp.shape == Z.shape


def test_skin_acceleration_is_the_posed_templates(template):
    """The encoder's last channels are the acceleration of its own template, posed at the
    newest P + 1 poses, along the normals (`skin_acceleration_features`)."""
    from data_synth.body import pose_template
    from minimal_autoavatar.encoding import skin_acceleration_features

    enc = make(template, "Ours", history=5, pose_history=3, with_skin_acceleration=True)
    g = torch.Generator().manual_seed(4)
    H = 0.01 * torch.randn(5, template.num_verts, generator=g)
    quats = quat_from_axis_angle(0.3 * torch.randn(6, 24, 3, generator=g))
    root = 0.02 * torch.randn(6, 3, generator=g)
    x = enc.vertex_inputs(H, quats, root)
    assert x.shape == (template.num_verts, enc.config.in_channels)
    verts, normals = pose_template(template, quats[-4:], root[-4:])
    torch.testing.assert_close(x[:, -2:], skin_acceleration_features(verts, normals))
    assert x[:, -2:].abs().max() > 0.05  # the random poses do push the skin
    with pytest.raises(ValueError, match="needs at least 3 poses"):
        encoder_config("Ours", history=3, pose_history=1, with_skin_acceleration=True)
    with pytest.raises(
        ValueError,
        match=r"pose_history must be None \(all T frames, the paper\) or lie in \[1, T\] = \[1, 3",
    ):
        encoder_config("Ours", pose_history=4)


def test_bad_inputs_are_explained(template):
    enc = make(template, "Ours")
    H, quats, root = history(template)
    with pytest.raises(ValueError, match="configured with heights"):
        enc(None, quats, root)
    with pytest.raises(ValueError, match="configured without heights"):
        make(template, "Pose")(H, quats, root)
    with pytest.raises(ValueError, match=r"quats must have shape \(\.\.\., 4, 24, 4\)"):
        enc(H, quats[:-1], root)
    with pytest.raises(ValueError, match=r"root_trans must have shape \(\.\.\., 4, 3\)"):
        enc(H, quats, root[:-1])
    with pytest.raises(ValueError, match=r"H must be \(\.\.\., T, M\)"):
        enc(H[:, :-1], quats, root)
    with pytest.raises(ValueError, match="must be divisible by 2\\^unet_depth"):
        encoder_config("Ours", uv_resolution=100)
    with pytest.raises(ValueError, match="variant must be one of"):
        encoder_config("Posed")
