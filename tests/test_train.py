"""Two-stage training: the frames it draws, the rollout step, checkpoints, resuming."""

from __future__ import annotations

import csv
import dataclasses
import shutil

import pytest
import torch

from data_synth.dataset import Dataset
from minimal_autoavatar import losses as LS
from minimal_autoavatar import train as TR
from minimal_autoavatar.model import AutoAvatar
from minimal_autoavatar.targets import scan_heights


@pytest.fixture(scope="module")
def tiny():
    return Dataset("tiny")


@pytest.fixture(scope="module")
def run(tiny, tmp_path_factory):
    """The tiny config trained to its end once."""
    out = tmp_path_factory.mktemp("run")
    return TR.train("tiny", out=out, progress=False), out


def test_configs_round_trip_and_paper_numbers():
    for name, cfg in TR.CONFIGS.items():
        assert TR.TrainConfig.from_dict(cfg.to_dict()) == cfg, name
    paper = TR.CONFIGS["paper"]
    s1, s2 = paper.stages
    assert (s1.iterations, s1.lr, s1.rollout) == (90_000, 1e-4, 1)
    assert (s2.iterations, s2.lr, s2.rollout) == (7_500, 1e-5, 2)
    assert (s1.sampling.n_surface, s1.sampling.n_near, s1.sampling.n_box) == (10000, 10000, 2000)
    assert (s2.sampling.n_surface, s2.sampling.n_near, s2.sampling.n_box) == (1000, 1000, 500)
    assert paper.model.encoder.uv_resolution == 256 and paper.model.decoder.k == 20
    with pytest.raises(ValueError, match="config must be one of"):
        TR.get_config("huge")


def test_frames_stay_inside_training_clips(tiny):
    frames = TR.Frames(tiny, "B", history=3)
    clips = {c.motion: c for c in frames.clips}
    for rollout in (1, 2):
        pairs = frames.pairs(rollout)
        for motion, u in pairs:
            c = clips[motion]
            assert c.start + 3 <= u and u + rollout <= c.stop
        per_clip = sum(c.n_frames - 3 - rollout + 1 for c in frames.clips)
        assert len(pairs) == per_clip
    assert all(c.subject == "B" for c in frames.clips)
    assert "one_leg_jump" not in clips  # the extrapolation motion is never trained on
    with pytest.raises(ValueError, match="subject must be one of"):
        TR.Frames(tiny, "Z", 3)


def _spy(model, monkeypatch):
    """Record what model.predict is fed (H and whether a graph is built) and what
    model.heights_from_prediction returns."""
    fed, own = [], []
    real_predict, real_heights = model.predict, model.heights_from_prediction

    def predict(H, quats, trans, frozen=None):
        fed.append((H.clone(), torch.is_grad_enabled()))
        return real_predict(H, quats, trans, frozen)

    def heights(pred):
        own.append(real_heights(pred))
        return own[-1]

    monkeypatch.setattr(model, "predict", predict)
    monkeypatch.setattr(model, "heights_from_prediction", heights)
    return fed, own


def test_second_rollout_step_is_fed_the_models_own_detached_heights(tiny, monkeypatch):
    cfg = TR.get_config("tiny")
    torch.manual_seed(0)
    model = AutoAvatar(cfg.model, tiny.template("B"))
    seq = tiny.sequence("B", "jumping_jacks")
    fed, own = _spy(model, monkeypatch)
    u = 10
    scan_h = scan_heights(tiny, "B", "jumping_jacks")
    terms = TR.training_step(model, seq, scan_h, u, cfg.stages[1], torch.Generator().manual_seed(0))
    assert len(fed) == 2 and len(own) == 1
    (H1, _), (H2, _) = fed
    torch.testing.assert_close(H1, scan_h[u - 3 : u])  # step 1: ground truth
    torch.testing.assert_close(H2[:2], scan_h[u - 2 : u])  # step 2: shifted ...
    torch.testing.assert_close(H2[2], own[0])  # ... and the model's own prediction
    assert not H2.requires_grad
    assert set(terms) == set(TR.LOSS_NAMES) and terms["total"].requires_grad
    assert float(terms["L_s"].detach()) == 0 and float(terms["L_hs"].detach()) > 0  # heights only


def test_training_writes_log_and_checkpoint(run, tiny):
    path, out = run
    cfg = TR.get_config("tiny")
    with (out / "log.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == sum(s.iterations for s in cfg.stages)
    assert [int(r["stage"]) for r in rows] == [1] * 6 + [2] * 2
    assert all(torch.isfinite(torch.tensor(float(r["total"]))) for r in rows)
    state = torch.load(path, weights_only=True)  # plain data and tensors only
    assert state["stage"] == len(cfg.stages) and state["iteration"] == 0
    assert state["dataset"] == {"preset": "tiny", "manifest_hash": tiny.manifest_hash}
    assert state["code_version"] == TR.code_version()
    model, meta = TR.load_model(path, tiny)
    assert not model.training and "model" not in meta
    for k, v in model.state_dict().items():
        torch.testing.assert_close(v, state["model"][k])
    assert not (out / "checkpoint.pt.tmp").exists()


def test_resuming_gives_the_uninterrupted_result(run, tmp_path):
    path, _ = run
    # interrupted twice (inside stage 1 and inside stage 2), resumed each time
    TR.train("tiny", out=tmp_path, progress=False, stop_after=3)
    assert torch.load(tmp_path / "checkpoint.pt", weights_only=True)["iteration"] == 3
    TR.train("tiny", out=tmp_path, progress=False, stop_after=4)
    TR.train("tiny", out=tmp_path, progress=False)
    want = torch.load(path, weights_only=True)["model"]
    got = torch.load(tmp_path / "checkpoint.pt", weights_only=True)["model"]
    for k in want:
        torch.testing.assert_close(got[k], want[k], rtol=0, atol=1e-6)
    with (tmp_path / "log.csv").open() as f:
        assert len(list(csv.DictReader(f))) == 8  # no duplicated rows


def test_a_finished_run_goes_on_with_stages_added_to_its_config(run, tmp_path, capsys):
    """A config that gains stages after the ones a run finished trains only the new ones, as
    one run of the longer config from scratch would (the same weights, log and RNG)."""
    path, out = run
    cfg = TR.get_config("tiny")
    extra = dataclasses.replace(cfg.stages[1], iterations=3, rollout=3, losses=("prior",))
    longer = dataclasses.replace(cfg, stages=(*cfg.stages, extra))
    shutil.copytree(out, tmp_path / "continued")
    TR.train(longer, out=tmp_path / "continued", progress=False)
    assert "finished the first 2 stages of 'tiny', which now has 3" in capsys.readouterr().out
    TR.train(longer, out=tmp_path / "fresh", progress=False)
    got, want = (torch.load(tmp_path / d / "checkpoint.pt") for d in ("continued", "fresh"))
    assert got["stage"] == want["stage"] == 3
    for k in want["model"]:
        torch.testing.assert_close(got["model"][k], want["model"][k], rtol=0, atol=1e-6)
    with (tmp_path / "continued" / "log.csv").open() as f:
        assert [int(r["stage"]) for r in csv.DictReader(f)] == [1] * 6 + [2] * 2 + [3] * 3
    # only appended stages: a changed earlier stage is another configuration
    changed = dataclasses.replace(longer, stages=(extra, *cfg.stages))
    with pytest.raises(TR.CheckpointError, match="another configuration"):
        TR.train(changed, out=tmp_path / "continued", progress=False)
    # and an unfinished run of the shorter config is not continued by the longer one
    TR.train("tiny", out=tmp_path / "unfinished", progress=False, stop_after=3)
    with pytest.raises(TR.CheckpointError, match="another configuration"):
        TR.train(longer, out=tmp_path / "unfinished", progress=False)


def test_interrupted_save_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    path = tmp_path / "checkpoint.pt"
    TR.save_checkpoint(path, {"format": TR.CHECKPOINT_FORMAT, "x": torch.ones(3)})

    def broken_save(obj, f):
        open(f, "wb").write(b"half a file")
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(KeyboardInterrupt):
        TR.save_checkpoint(path, {"format": TR.CHECKPOINT_FORMAT, "x": torch.zeros(3)})
    assert torch.equal(TR.load_checkpoint(path)["x"], torch.ones(3))


def test_mismatches_are_refused_with_a_message(run, tiny, tmp_path, monkeypatch):
    path, out = run
    other = dataclasses.replace(TR.get_config("tiny"), seed=1)
    with pytest.raises(TR.CheckpointError, match="another configuration"):
        TR.train(other, out=out, progress=False)
    monkeypatch.setitem(tiny.__dict__, "manifest_hash", "0123456789abcdef")
    with pytest.raises(TR.CheckpointError, match="manifest 0123456789abcdef"):
        TR.load_model(path, tiny)
    monkeypatch.undo()
    monkeypatch.setattr(TR, "code_version", lambda *args, **kwargs: "0.0.0+changed")
    with pytest.warns(UserWarning, match="network code has changed"):
        TR.load_model(path, tiny)
    with pytest.raises(TR.CheckpointError, match="no checkpoint at"):
        TR.load_checkpoint(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(TR.CheckpointError, match="not a readable checkpoint"):
        TR.load_checkpoint(tmp_path / "junk.pt")


def test_history_noise_is_a_smooth_random_walk_that_keeps_holes(tiny):
    tpl = tiny.template("B")
    h_min = -0.02
    H = scan_heights(tiny, "B", "jumping_jacks")[10:13]
    assert (H <= h_min + 1e-6).any()  # the scan's holes
    sigma = 0.002
    noises = torch.stack([
        LS.history_noise(H, tpl.faces, sigma, h_min, torch.Generator().manual_seed(s)) - H
        for s in range(40)
    ])  # fmt: skip
    missing = H <= h_min + 1e-6
    assert (noises[:, missing] == 0).all()  # missing heights stay missing
    found = ~missing.all(0)
    std = noises[:, :, found].std(dim=(0, 2))  # per frame of the history
    assert std[-1] == pytest.approx(sigma, rel=0.15)  # the last frame: sigma
    ratio = (std / std[-1]).tolist()
    assert ratio == pytest.approx([(1 / 3) ** 0.5, (2 / 3) ** 0.5, 1.0], rel=0.15)  # a walk
    # smooth over the body: neighbours (shared edges) move together, unlike white noise
    e = tpl.faces[:, :2]
    n = noises[:, -1]
    ok = ~missing[-1][e[:, 0]] & ~missing[-1][e[:, 1]]
    a, b = n[:, e[ok, 0]].flatten(), n[:, e[ok, 1]].flatten()
    assert float(torch.corrcoef(torch.stack((a, b)))[0, 1]) > 0.8
    g1, g2 = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)
    assert torch.equal(
        LS.history_noise(H, tpl.faces, sigma, h_min, g1),
        LS.history_noise(H, tpl.faces, sigma, h_min, g2),
    )


def test_history_noise_corrupts_the_input_not_the_target(tiny, monkeypatch):
    cfg = TR.get_config("tiny")
    torch.manual_seed(0)
    model = AutoAvatar(cfg.model, tiny.template("B"))
    seq = tiny.sequence("B", "jumping_jacks")
    scan_h = scan_heights(tiny, "B", "jumping_jacks")
    stage = dataclasses.replace(cfg.stages[1], rollout=1, history_noise=0.003)
    fed, _ = _spy(model, monkeypatch)
    targets = []
    real = TR.prior_heights_loss
    monkeypatch.setattr(
        TR, "prior_heights_loss", lambda p, t, *a: targets.append(t.clone()) or real(p, t, *a)
    )
    u = 10
    TR.training_step(model, seq, scan_h, u, stage, torch.Generator().manual_seed(0))
    ((H, _),) = fed
    diff = (H - scan_h[u - 3 : u]).abs()
    assert 0.0005 < float(diff.mean()) < 0.005  # noisy: mm, not cm
    assert torch.equal(targets[0], scan_h[u])  # the target is the scan's, untouched
    with pytest.raises(ValueError, match="history_noise"):
        dataclasses.replace(stage, history_noise=0.05)


def _tiny_with(tmp_path, **stage_fields):
    """The tiny config with one more stage of 2 iterations (the fields given), trained on top
    of the finished tiny run: (state before the new stage, state after it)."""
    cfg = TR.get_config("tiny")
    extra = dataclasses.replace(cfg.stages[1], iterations=2, **stage_fields)
    longer = dataclasses.replace(cfg, stages=(*cfg.stages, extra))
    TR.train(cfg, out=tmp_path, progress=False)
    before = torch.load(tmp_path / "checkpoint.pt", weights_only=True)["model"]
    TR.train(longer, out=tmp_path, progress=False)
    return before, torch.load(tmp_path / "checkpoint.pt", weights_only=True)["model"]


def test_a_stage_with_a_frozen_encoder_trains_the_decoder_alone(tmp_path):
    before, after = _tiny_with(tmp_path, frozen=("encoder",))
    moved = {k.split(".")[0] for k in before if not torch.equal(before[k], after[k])}
    assert moved == {"decoder"}
    # and the parts are trainable again in the next run of the model
    model = AutoAvatar(TR.get_config("tiny").model, Dataset("tiny").template("B"))
    assert all(p.requires_grad for p in model.parameters())
    cfg = TR.get_config("tiny")
    assert TR.TrainConfig.from_dict(
        dataclasses.replace(cfg, stages=(dataclasses.replace(cfg.stages[0], frozen=("encoder",)),))
        .to_dict()
    ).stages[0].frozen == ("encoder",)  # fmt: skip
    for bad in (("unet",), ("encoder", "decoder")):
        with pytest.raises(ValueError, match="StageConfig.frozen"):
            dataclasses.replace(cfg.stages[0], frozen=bad)


def test_pose_only_configs_keep_the_recipe_before_the_own_rollouts():
    """The pose-only baselines have no state to roll out: the same data and first stage as
    the tutorial model, then encoder and decoder trained together (no frozen part, no
    6-step rollouts)."""
    tut, pose, dpose = (TR.CONFIGS[n] for n in ("tutorial", "tutorial_pose", "tutorial_pose_dpose"))
    assert pose.stages == dpose.stages and pose.stages[0] == tut.stages[0]
    assert (pose.dataset, pose.subject) == (tut.dataset, tut.subject)
    assert all(not s.frozen and s.rollout <= 2 for s in pose.stages)
    assert any(s.frozen for s in tut.stages) and max(s.rollout for s in tut.stages) == 6
    assert not pose.model.encoder.with_heights and tut.model.encoder.with_heights


def _forward_sources() -> dict[str, str]:
    import importlib
    import inspect

    return {m: inspect.getsource(importlib.import_module(m)) for m in TR.FORWARD_MODULES}


def test_code_version_follows_the_computation_not_the_prose():
    """A docstring, a comment, a line break or an error message leave the version of the
    network code as it is; a changed constant, operator or argument changes it."""
    sources = _forward_sources()
    v = TR.code_version(sources)
    assert v == TR.code_version() and len(v) == 12
    enc = sources["minimal_autoavatar.encoding"]
    prose = (
        enc.replace('"""Switches and sizes', '"""The switches and the sizes', 1)
        .replace("# ------------------------------------------------------------ the encoder",
                 "# the encoder (a comment reworded)\n# ---", 1)
        .replace(") must be divisible by \"", ") must divide by \"", 1)
        .replace("acc = verts[..., 2:, :, :] - 2.0 * verts[..., 1:-1, :, :] "
                 "+ verts[..., :-2, :, :]",
                 "acc = (\n        verts[..., 2:, :, :]\n        - 2.0 * verts[..., 1:-1, :, :]\n"
                 "        + verts[..., :-2, :, :]\n    )", 1)
    )  # fmt: skip
    assert prose.count('"""The switches and the sizes') == 1 and "(a comment reworded)" in prose
    assert ") must divide by " in prose and "acc = (\n" in prose
    assert TR.code_version({**sources, "minimal_autoavatar.encoding": prose}) == v
    for old, new in [
        ("- 2.0 * verts[..., 1:-1, :, :]", "- 2.5 * verts[..., 1:-1, :, :]"),  # a constant
        ("(acc * normals[..., 1:-1, :, :]).sum(-1)", "(acc * normals[..., 1:-1, :, :]).mean(-1)"),
        ("return g_transform(along).movedim(-2, -1)", "return along.movedim(-2, -1)"),
    ]:
        assert enc.count(old) == 1, old
        changed = {**sources, "minimal_autoavatar.encoding": enc.replace(old, new)}
        assert TR.code_version(changed) != v, new
    # the skinning of the template is part of the forward pass too
    body = sources["data_synth.body"]
    assert TR.code_version({**sources, "data_synth.body": body + "\nX = 1\n"}) != v
