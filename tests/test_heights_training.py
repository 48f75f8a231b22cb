"""The departures that make the tutorial model learn: filled history holes, prior heights
moved by a predicted change (zero network = Hold), and the heights loss."""

from __future__ import annotations

import pytest
import torch

from data_synth.body import build_template, pose_template
from data_synth.motions import make_motion
from minimal_autoavatar.encoding import fill_missing_heights, missing_heights
from minimal_autoavatar.losses import heights_loss
from minimal_autoavatar.model import AutoAvatar, ModelConfig, model_config
from minimal_autoavatar.observer import H_MIN


@pytest.fixture(scope="module")
def template():
    return build_template("B", "tiny")


def test_fill_keeps_found_heights_and_fills_holes_smoothly(template):
    v = template.verts
    h = 0.01 + 0.02 * (v[:, 1] - v[:, 1].min()) / (v[:, 1].max() - v[:, 1].min())  # smooth
    g = torch.Generator().manual_seed(0)
    holes = torch.rand(template.num_verts, generator=g) < 0.15
    H = torch.where(holes, torch.full_like(h, H_MIN), h)
    filled = fill_missing_heights(H, template.faces)
    assert torch.equal(filled[~holes], H[~holes])
    assert not missing_heights(filled).any()
    err = (filled - h)[holes].abs()
    assert float(err.mean()) < 1e-3  # 1 mm on a 2 cm ramp; h_min would be off by 3-5 cm
    # batched, several frames at once: the same as one by one
    both = fill_missing_heights(torch.stack((H, H.flip(0))), template.faces)
    torch.testing.assert_close(both[1], fill_missing_heights(H.flip(0), template.faces))


def test_fill_rejects_faces_of_another_mesh(template):
    with pytest.raises(ValueError, match="faces"):
        fill_missing_heights(torch.zeros(10), template.faces)


class Plane:
    """A stand-in Prediction: the plane z = z0 as an SDF, observer points on z = 0."""

    def __init__(self, z0, n=50):
        g = torch.Generator().manual_seed(1)
        self.verts = torch.cat((torch.rand(n, 2, generator=g), torch.zeros(n, 1)), dim=1)
        self.normals = torch.tensor([0.0, 0.0, 1.0]).expand(n, 3)
        self.z0 = z0

    def __call__(self, q):
        return q[..., 2] - self.z0


def test_heights_loss_is_the_height_error_on_a_plane():
    pred = Plane(0.01)
    assert float(heights_loss(pred, torch.full((50,), 0.01), H_MIN, 0.08)) < 1e-9
    off = heights_loss(pred, torch.full((50,), 0.013), H_MIN, 0.08)
    assert float(off) == pytest.approx(0.003, abs=1e-7)
    target = torch.full((50,), 0.01)
    target[:10] = H_MIN  # missing targets are left out
    assert float(heights_loss(pred, target, H_MIN, 0.08)) < 1e-9
    with pytest.raises(ValueError, match="one frame"):
        heights_loss(pred, torch.zeros(2, 50), H_MIN, 0.08)


def test_zero_network_with_predict_change_is_hold():
    """Before training, the model's surface is the last heights, reposed: Hold."""
    template = build_template("B", "tutorial")
    cfg = model_config(
        "Ours", "tutorial", predict_change=True, fill_holes=True, uv_resolution=32,
        unet_depth=2, unet_width=8,
    )  # fmt: skip
    model = AutoAvatar(cfg, template).eval()
    m = make_motion("jumping_jacks", 40, seed=0)
    q, t = m.local_quats[26:30].float(), m.root_trans[26:30].float()
    v = template.verts
    h = 0.005 + 0.01 * (v[:, 1] - v[:, 1].min()) / (v[:, 1].max() - v[:, 1].min())
    H = torch.stack((torch.zeros_like(h), 0.5 * h, h))
    with torch.no_grad():
        pred = model.predict(H, q, t)
        torch.testing.assert_close(pred.prior_heights, h)
        read = model.heights_from_prediction(pred)
    # the plane prior smooths over ~10 neighbours and tilts on curved parts: mm, not cm
    assert float((read - h).abs().median()) < 2e-3
    verts, normals = pose_template(template, q[-1], t[-1])
    with torch.no_grad():
        on = pred(verts + h[:, None] * normals)
    assert float(on.abs().median()) < 2e-3


def test_predict_change_is_one_switch():
    """predict_change alone gives the encoder its change channel and the decoder its template
    prior; the same model with the prior asked for too is the same config and network."""
    on = model_config("Ours", "tutorial", predict_change=True, uv_resolution=32, unet_depth=2)
    off = model_config("Ours", "tutorial", uv_resolution=32, unet_depth=2)
    assert on.decoder.template_prior and not off.decoder.template_prior
    assert on == ModelConfig(encoder=off.encoder, decoder=off.decoder, predict_change=True)
    assert ModelConfig.from_dict(on.to_dict()) == on
    tpl = build_template("B", "tiny")
    c_on, c_off = (AutoAvatar(c, tpl).encoder.out_channels for c in (on, off))
    assert c_on == c_off + 1 == on.encoder.feature_channels + 1
