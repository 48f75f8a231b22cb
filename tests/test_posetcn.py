"""PoseTCN (Table 1): the TCN's inputs, its receptive field, rigid invariance, and the model
as a configuration of the shared encoder and decoder that trains, saves and loads."""

from __future__ import annotations

import dataclasses
import inspect

import pytest
import torch

from data_synth.dataset import Dataset
from data_synth.skeleton import PARENTS
from geometry3d import quat_from_axis_angle, quat_mul, quat_rotate
from minimal_autoavatar import posetcn as PT
from minimal_autoavatar import train as TR
from minimal_autoavatar.encoding import joint_association_matrix, pose_features
from minimal_autoavatar.evaluate import predictor_name
from minimal_autoavatar.model import AutoAvatar, ModelConfig

TINY = dict(uv_resolution=32, unet_depth=2, unet_width=8, feature_channels=16)


@pytest.fixture(scope="module")
def tiny():
    return Dataset("tiny")


def _config(**kw) -> PT.PoseTCNConfig:
    cfg = PT.posetcn_config("tutorial", predict_change=True, fill_holes=True)
    encoder = dataclasses.replace(cfg.encoder, **TINY)
    decoder = dataclasses.replace(cfg.decoder, feature_channels=16, k=6, hidden=32, pos_freqs=2)
    return dataclasses.replace(
        cfg, encoder=encoder, decoder=decoder, tcn_channels=12, tcn_hidden=10, **kw
    )


def _poses(tiny, start=2):
    seq = tiny.sequence("B", "jumping_jacks")
    return seq.fit_quats[start : start + 16], seq.fit_trans[start : start + 16]


def test_inputs_are_each_frames_localized_pose_and_the_root_relative_to_the_last(tiny):
    q, t = _poses(tiny)
    w = tiny.template("B").weights.float()
    W = joint_association_matrix(PARENTS)
    x = PT.tcn_inputs(q, t, w, W)
    assert x.shape == (w.shape[0], 16, PT.frame_channels())
    for k in (0, 7, 15):  # L(p_k): the frame alone, as the full model localizes p_{t+1}
        alone = pose_features(q[k : k + 1], t[k : k + 1], w, W, with_derivatives=False)
        torch.testing.assert_close(x[:, k, :96], alone)
    root = x[0, :, 96:]
    assert torch.equal(root, x[-1, :, 96:])  # the same at every vertex
    torch.testing.assert_close(root[-1], torch.tensor([1.0, 0, 0, 0, 0, 0, 0]))  # p_{t+1}
    # frame k's root position, seen from the root at p_{t+1}: its displacement, rotated in
    back = quat_rotate(q[-1, 0], root[:, 4:]) + t[-1]
    torch.testing.assert_close(back, t, atol=1e-5, rtol=0)
    assert (root[:, 0] >= 0).all()


def test_the_whole_input_is_unchanged_by_a_rigid_motion_of_the_sequence(tiny):
    q, t = _poses(tiny)
    g = quat_from_axis_angle(torch.tensor([0.4, -1.1, 0.7]))  # any axis, not only vertical
    q2 = q.clone()
    q2[:, 0] = quat_mul(g.expand(16, 4), q[:, 0])
    t2 = quat_rotate(g, t) + torch.tensor([1.5, -0.3, 2.0])
    w = tiny.template("B").weights.float()
    W = joint_association_matrix(PARENTS)
    torch.testing.assert_close(PT.tcn_inputs(q2, t2, w, W), PT.tcn_inputs(q, t, w, W), atol=2e-5,
                               rtol=0)  # fmt: skip


def test_the_tcn_sees_exactly_its_sixteen_frames():
    tcn = PT.TemporalConv(16, 5, 8, 3)
    assert [m.dilation[0] for m in tcn.net if isinstance(m, torch.nn.Conv1d)] == [1, 2, 4, 8]
    x = torch.randn(4, 16, 5, requires_grad=True)
    y = tcn(x)
    assert y.shape == (4, 3)
    (grad,) = torch.autograd.grad(y[1].sum(), x)
    # every frame of vertex 1 reaches the output, no other vertex does
    assert (grad[1].abs().sum(-1) > 0).all()
    assert grad[[0, 2, 3]].abs().max() == 0
    with pytest.raises(ValueError, match="16"):
        tcn(torch.randn(4, 12, 5))


def test_config_refuses_what_is_not_a_pose_only_model_of_its_frames():
    good = _config()
    assert (
        good.variant == "PoseTCN" and good.encoder.history == 15 and not good.encoder.with_heights
    )
    with pytest.raises(ValueError, match="pose-only"):
        dataclasses.replace(good, encoder=dataclasses.replace(good.encoder, history=3))
    with pytest.raises(ValueError, match="power of two"):
        PT.posetcn_config("tutorial", frames=12)
    assert isinstance(good, ModelConfig)
    assert TR.model_config_from_dict(good.to_dict()) == good
    assert TR.model_config_from_dict(ModelConfig().to_dict()) == ModelConfig()
    with pytest.raises(TR.CheckpointError, match="no model architecture"):
        TR.model_config_from_dict({**good.to_dict(), "unknown": 1})


def test_model_is_the_shared_encoder_and_decoder_with_the_tcn_in_front(tiny):
    model = TR.build_model(_config(), tiny.template("B"))
    assert isinstance(model, PT.PoseTCNAvatar) and isinstance(model, AutoAvatar)
    assert isinstance(model.encoder, PT.PoseTCNEncoder)
    assert model.encoder.unet.config.in_channels == 12  # the TCN's features, not poses
    assert model.history == 15 and not model.uses_heights
    assert predictor_name(model) == "PoseTCN"
    q, t = _poses(tiny)
    pred = model.predict(None, q, t)
    assert pred.Z.shape == (tiny.template("B").num_verts, 16)
    assert torch.equal(pred.Z, torch.zeros_like(pred.Z))  # the UNet's zero head
    with pytest.raises(ValueError, match="pose-only"):
        model.predict(torch.zeros(15, pred.Z.shape[0]), q, t)
    with pytest.raises(ValueError, match="16"):
        model.predict(None, q[:4], t[:4])


def test_its_code_version_covers_its_module_and_leaves_the_others_alone():
    base = TR.code_version()
    tcn = TR.code_version(modules=TR.forward_modules(_config()))
    assert TR.forward_modules(ModelConfig()) == TR.FORWARD_MODULES
    assert tcn != base
    sources = {m: inspect.getsource(__import__(m, fromlist=["x"])) for m in TR.FORWARD_MODULES}
    edited = (
        inspect.getsource(PT).replace("kernel 2", "kernel 2!").replace("nn.Softplus()", "nn.ReLU()")
    )
    assert TR.code_version({**sources, "minimal_autoavatar.posetcn": edited}) != tcn
    assert TR.code_version(sources) == base


def test_trains_saves_and_loads(tiny, tmp_path):
    tiny_cfg = TR.get_config("tiny")
    cfg = dataclasses.replace(tiny_cfg, name="tiny_posetcn", model=_config())
    ckpt = TR.train(cfg, out=tmp_path, progress=False)
    state = TR.load_checkpoint(ckpt)
    assert state["code_version"] == TR.code_version(modules=TR.forward_modules(cfg.model))
    assert TR.TrainConfig.from_dict(state["config"]) == cfg
    model, _ = TR.load_model(ckpt, tiny)
    assert isinstance(model, PT.PoseTCNAvatar)
    log = TR.read_log(tmp_path / "log.csv")
    assert len(log) == sum(s.iterations for s in cfg.stages)
    q, t = _poses(tiny)
    with torch.no_grad():
        z = model.predict(None, q, t).Z
    assert z.abs().max() > 0  # trained away from the zero head
