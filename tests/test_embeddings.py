"""G-embed and L-embed (Table 1): codes per training frame, the shape decoder that reads
them, the dynamics, the test-time fit of the history's codes and the rollout in code space."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from data_synth.dataset import Dataset
from geometry3d import quat_from_axis_angle, quat_mul, quat_rotate
from minimal_autoavatar import embeddings as EM
from minimal_autoavatar import train as TR
from minimal_autoavatar.evaluate import predictor_name
from minimal_autoavatar.losses import heights_loss, prior_heights_loss
from minimal_autoavatar.pretrained import shipped_weights


@pytest.fixture(scope="module")
def tiny():
    return Dataset("tiny")


def _config(tiny, kind: str, **kw) -> EM.EmbeddingConfig:
    clips = [c for c in tiny.splits["train"] if c.subject == "B"]
    cfg = EM.embedding_config(kind, clips, predict_change=True, fill_holes=True)
    enc = dataclasses.replace(
        cfg.encoder, uv_resolution=32, unet_depth=2, unet_width=8, feature_channels=16
    )
    dec = dataclasses.replace(cfg.decoder, feature_channels=16, k=6, hidden=32, pos_freqs=2)
    local = {"latent_resolution": 16} if kind == "local" else {"latent_channels": 24}
    return dataclasses.replace(cfg, encoder=enc, decoder=dec, **local, **kw)


def _model(tiny, kind, heads=True):
    torch.manual_seed(0)
    model = TR.build_model(_config(tiny, kind), tiny.template("B"))
    if heads:  # the zero-initialised heads would make every code decode to the same body
        for unet in (model.encoder.unet,) + ((model.dynamics,) if kind == "local" else ()):
            torch.nn.init.normal_(unet.head.weight, std=0.05)
    return model


def test_every_training_frame_has_its_own_code(tiny):
    cfg = _config(tiny, "global")
    rows = [EM.frame_index(cfg, m, a) for m, a0, a1 in cfg.train_clips for a in range(a0, a1)]
    assert sorted(rows) == list(range(sum(b - a for _, a, b in cfg.train_clips)))
    with pytest.raises(ValueError, match="no training clip"):
        EM.frame_index(cfg, "one_leg_jump", 3)  # the extrapolation motion has none
    model = TR.build_model(cfg, tiny.template("B"))
    assert model.latents is None  # a shipped model has no training codes
    model.init_latents()
    assert model.latents.shape == (len(rows), 24)
    assert predictor_name(model) == "G-embed"


def test_config_refuses_what_the_method_cannot_be(tiny):
    cfg = _config(tiny, "local")
    assert cfg.variant == "L-embed" and cfg.latent_shape == (16, 16, 16)
    assert TR.model_config_from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="predict_change"):
        dataclasses.replace(cfg, predict_change=False)
    with pytest.raises(ValueError, match="multiple of 2"):
        dataclasses.replace(cfg, latent_resolution=6)
    with pytest.raises(ValueError, match="resolution"):
        dataclasses.replace(_config(tiny, "global"), latent_resolution=16)
    with pytest.raises(ValueError, match="history"):
        dataclasses.replace(cfg, encoder=dataclasses.replace(cfg.encoder, history=5))
    full = TR.get_config("tutorial_lembed").model
    assert full.latent_shape == (16, 64, 64) and TR.get_config(
        "tutorial_gembed"
    ).model.latent_shape == (512,)


def test_global_pose_input_is_unchanged_by_a_rigid_motion(tiny):
    seq = tiny.sequence("B", "jumping_jacks")
    q, t = seq.fit_quats[4:8], seq.fit_trans[4:8]
    g = quat_from_axis_angle(torch.tensor([0.3, 1.2, -0.5]))
    q2 = q.clone()
    q2[:, 0] = quat_mul(g.expand(4, 4), q[:, 0])
    t2 = quat_rotate(g, t) + torch.tensor([0.5, 1.0, -2.0])
    x = EM.global_pose_vector(q, t)
    assert x.shape == (4 * 23 + 3 * (4 * 24 + 3),)
    torch.testing.assert_close(EM.global_pose_vector(q2, t2), x, atol=2e-5, rtol=0)


@pytest.mark.parametrize("kind", ["global", "local"])
def test_the_shape_decoder_reads_the_code(tiny, kind):
    model = _model(tiny, kind)
    seq = tiny.sequence("B", "jumping_jacks")
    shape = model.config.latent_shape
    a, b = torch.zeros(shape), 0.5 * torch.randn(shape)
    with torch.no_grad():
        pa, pb = (model.decode(c, seq.fit_quats[5], seq.fit_trans[5]) for c in (a, b))
        both = model.decode(torch.stack((a, b)), seq.fit_quats[5:7], seq.fit_trans[5:7])
    assert pa.Z.shape == (tiny.template("B").num_verts, 16)
    assert (pa.prior_heights - pb.prior_heights).abs().max() > 1e-4  # the code matters
    torch.testing.assert_close(both.Z[0], pa.Z)  # a batch decodes as its frames do
    with pytest.raises(TypeError, match="codes, not heights"):
        model.predict(None, seq.fit_quats[:4], seq.fit_trans[:4])


@pytest.mark.parametrize("kind", ["global", "local"])
def test_the_dynamics_train_on_frozen_codes_and_auto_decoding_on_its_own(tiny, kind):
    model = _model(tiny, kind)
    model.init_latents()
    seq, scan_h = tiny.sequence("B", "jumping_jacks"), tiny_heights(tiny)
    coding, dynamics = (
        TR.StageConfig(1, 1e-3, TR.get_config("tiny").stages[0].sampling, losses=losses)
        for losses in (("prior", "sdf"), ("latent",))
    )
    terms = TR.training_step(model, seq, scan_h, 6, dynamics, torch.Generator())
    terms["total"].backward()
    assert terms["L_z"] > 0 and terms["L_hp"] == 0
    assert model.latents.grad is None and model.encoder.unet.head.weight.grad is None
    assert any(p.grad is not None for p in model.dynamics.parameters())
    model.zero_grad(set_to_none=True)
    terms = TR.training_step(model, seq, scan_h, 6, coding, torch.Generator())
    terms["total"].backward()
    assert terms["L_hp"] > 0 and terms["L_hs"] > 0
    row = EM.frame_index(model.config, "jumping_jacks", 6)
    touched = model.latents.grad.flatten(1).abs().sum(1) > 0
    assert touched[row] and touched.sum() == 1  # only frame 6's own code
    assert all(p.grad is None for p in model.dynamics.parameters())


def test_the_codes_adam_is_fused_and_does_the_plain_arithmetic(tiny):
    """`train.make_optimizer`: the codes in a group of their own at latent_lr_scale times the
    stage's rate, fused where PyTorch has it on a CPU (>= 2.4), and the fused updates are
    plain Adam's to rounding: the codes touched by three steps move by far more than the two
    differ, the codes no step touched not at all."""
    seq, scan_h = tiny.sequence("B", "jumping_jacks"), tiny_heights(tiny)
    cfg = dataclasses.replace(TR.get_config("tiny"), model=_config(tiny, "local"))
    stage = TR.StageConfig(3, 1e-3, cfg.stages[0].sampling, losses=("prior", "sdf"))
    rows = [EM.frame_index(cfg.model, "jumping_jacks", u) for u in (6, 7)]
    codes = {}
    for fuse in (True, False):
        model = _model(tiny, "local")
        opt = TR.make_optimizer(model, cfg, fuse_codes=fuse)
        start = model.latents.detach().clone()
        TR.begin_stage(model, opt, stage)
        group = opt.param_groups[1]
        assert group["params"] == [model.latents]
        assert group["lr"] == pytest.approx(1e-3 * cfg.model.latent_lr_scale)
        assert bool(group.get("fused")) == (fuse and torch.__version__ >= "2.4")
        for u in (6, 7, 6):
            terms = TR.training_step(model, seq, scan_h, u, stage, torch.Generator().manual_seed(u))
            opt.zero_grad(set_to_none=True)
            terms["total"].backward()
            opt.step()
        codes[fuse] = model.latents.detach().clone()
        moved = (codes[fuse] - start).flatten(1).abs().amax(1)
        assert (moved[rows] > 1e-3).all()
        assert moved.sum() == moved[rows].sum()  # every other frame's code as it was
    assert (codes[True] - codes[False]).abs().max() < 1e-6


def tiny_heights(tiny):
    from minimal_autoavatar.targets import scan_heights

    return scan_heights(tiny, "B", "jumping_jacks")


@pytest.mark.parametrize("kind", ["global", "local"])
def test_the_fit_lowers_the_training_loss_towards_a_known_code(tiny, kind):
    """Targets made by the decoder from a known code: fitting from 0 must lower the training
    loss it minimises and bring the prior heights closer to the targets, the network fixed."""
    model = _model(tiny, kind)
    seq = tiny.sequence("B", "one_leg_jump")
    frames = [10, 11, 12]
    truth = 0.5 * torch.randn(3, *model.config.latent_shape)
    with torch.no_grad():
        target = model.decode(truth, seq.fit_quats[frames], seq.fit_trans[frames]).prior_heights
    scan_h = torch.full((seq.fit_quats.shape[0], target.shape[-1]), float("nan"))
    scan_h[frames] = target
    weights = {k: v.clone() for k, v in model.state_dict().items()}
    c = model.config

    @torch.no_grad()
    def losses(codes):
        gap = objective = 0.0
        for i, a in enumerate(frames):
            p = model.decode(codes[i], seq.fit_quats[a], seq.fit_trans[a])
            hp = prior_heights_loss(p, target[i], c.h_min, c.h_max)
            objective += float(hp + heights_loss(p, target[i], c.h_min, c.h_max))
            gap += float(hp)
        return objective, gap

    codes = EM.fit_latents(model, seq, scan_h, frames, iterations=60, lr=5e-2)
    (obj0, gap0), (obj, gap) = losses(torch.zeros_like(codes)), losses(codes)
    assert obj < 0.8 * obj0 and gap < 0.8 * gap0, (obj0, obj, gap0, gap)
    assert losses(truth)[1] < 1e-6  # the targets are what the truth decodes to
    assert all(torch.equal(weights[k], v) for k, v in model.state_dict().items())  # frozen
    assert all(p.requires_grad for p in model.parameters())  # and given back
    with torch.no_grad():  # a rollout runs it under no_grad: it still fits, the same way
        again = EM.fit_latents(model, seq, scan_h, frames, iterations=60, lr=5e-2)
    torch.testing.assert_close(again, codes)
    with pytest.raises(ValueError, match="iterations"):
        EM.fit_latents(model, seq, scan_h, frames, iterations=-1, lr=1e-2)


@pytest.mark.parametrize("kind", ["global", "local"])
def test_the_rollout_feeds_the_dynamics_their_own_codes(tiny, kind):
    model = _model(tiny, kind)
    seq = tiny.sequence("B", "one_leg_jump")
    q, t = seq.fit_quats, seq.fit_trans
    history = 0.1 * torch.randn(3, *model.config.latent_shape)
    codes = EM.rollout_latents(model, q, t, 5, 4, history)
    assert codes.shape == (4, *model.config.latent_shape)
    window = list(history)
    with torch.no_grad():
        for k, a in enumerate(range(5, 9)):
            nxt = model.next_latent(torch.stack(window[-3:]), q[a - 3 : a + 1], t[a - 3 : a + 1])
            torch.testing.assert_close(codes[k], nxt)
            window.append(nxt)
    with pytest.raises(ValueError, match="start"):
        EM.rollout_latents(model, q, t, 2, 4, history)
    with pytest.raises(ValueError, match="history"):
        EM.rollout_latents(model, q, t, 5, 4, history[:2])


def test_trains_resumes_and_ships_without_its_training_codes(tiny, tmp_path):
    s = TR.get_config("tiny").stages[0].sampling
    cfg = dataclasses.replace(
        TR.get_config("tiny"), name="tiny_gembed", model=_config(tiny, "global"),
        stages=(TR.StageConfig(4, 1e-3, s, losses=("prior",)),
                TR.StageConfig(3, 1e-3, s, losses=("latent",))),
    )  # fmt: skip
    ckpt = TR.train(cfg, out=tmp_path, progress=False, stop_after=5)
    TR.train(cfg, out=tmp_path, progress=False)  # resumes, codes included
    state = TR.load_checkpoint(ckpt)
    assert state["stage"] == 2 and "latents" in state["model"]
    model, _ = TR.load_model(ckpt, tiny)
    assert torch.equal(model.latents.detach(), state["model"]["latents"])
    # auto-decoding moved the codes away from their initialisation
    fresh = TR.build_model(cfg.model, tiny.template("B"))
    fresh.init_latents(cfg.seed)
    assert not torch.equal(fresh.latents, model.latents)
    shipped = {**state, "model": shipped_weights(state["model"])}
    TR.save_checkpoint(tmp_path / "shipped.pt", shipped)
    small, _ = TR.load_model(tmp_path / "shipped.pt", tiny)
    assert small.latents is None
    assert torch.equal(small.dynamics[0].weight, model.dynamics[0].weight)
    # what the export evaluates (`model_from_state` of the shipped dict, before it is saved)
    # is keyed in the evaluation's cache as the shipped file loaded, not as the checkpoint
    from minimal_autoavatar.evaluate import predictor_key

    exported, _ = TR.model_from_state(shipped, tiny)
    fit = dict(iterations=2, lr=1e-2)
    assert predictor_key(exported, fit) == predictor_key(small, fit) != predictor_key(model, fit)


def test_the_evaluation_fits_the_codes_it_is_told_to_and_keys_the_cache_by_them(tiny):
    from minimal_autoavatar.evaluate import Reference, evaluate, predictor_key

    model = _model(tiny, "global").eval()
    args = (tiny, "B", ("extrapolation",))
    kwargs = dict(steps=(1, 2), every=10, resolution=None, volume=False, max_rollouts=1)
    with pytest.raises(ValueError, match="code_fit"):
        evaluate([model], *args, **kwargs)
    fit, longer = dict(iterations=2, lr=1e-2), dict(iterations=3, lr=1e-2)
    hold = Reference("hold", tiny.template("B"))
    e = evaluate([hold, model], *args, code_fit=fit, **kwargs)
    assert e.predictors() == ["Hold", "G-embed"]
    assert all(0 < r["heights_mm"] < 100 for r in e.steps)
    assert predictor_key(model, fit) != predictor_key(model, longer)
    assert predictor_key(hold, fit) == predictor_key(hold, longer)
    again = evaluate([hold, model], *args, code_fit=fit, jobs=2, **kwargs)  # in workers
    for r, s in zip(e.steps, again.steps, strict=True):
        assert r["heights_mm"] == pytest.approx(s["heights_mm"], rel=1e-4)
