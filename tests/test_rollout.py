"""Autoregressive rollout and the scan-to-prediction metric (the evaluation of every
predictor side by side: tests/test_evaluate.py)."""

from __future__ import annotations

import dataclasses

import imageio.v2 as imageio
import numpy as np
import pytest
import torch
import trimesh

from data_synth.fits import fit_poses
from data_synth.motions import make_motion
from minimal_autoavatar import metrics as M
from minimal_autoavatar import train as TR
from minimal_autoavatar.model import FROZEN_PARTS, AutoAvatar
from minimal_autoavatar.rollout import initial_heights, rollout, write_rollout
from minimal_autoavatar.targets import scan_heights


@pytest.fixture(scope="module")
def tiny(tiny_dataset):
    return tiny_dataset


def JJ(ds):
    """The signed heights of B/jumping_jacks on its raw scans."""
    return scan_heights(ds, "B", "jumping_jacks")


@pytest.fixture(scope="module")
def model(tiny_model):
    return tiny_model


def test_a_300_frame_rollout_stays_finite_and_in_range(model, tiny):
    mot = make_motion("jumping_jacks", 303, seed=3)
    quats, trans = fit_poses(mot.local_quats, mot.root_trans, np.random.default_rng(0))
    h0 = JJ(tiny)[:3]
    res = rollout(model, quats.float(), trans.float(), 3, 300, history=h0)
    c = model.config
    assert res.heights.shape == (300, model.template.num_verts) and res.frames == list(
        range(3, 303)
    )
    assert torch.isfinite(res.heights).all()
    assert float(res.heights.min()) >= c.h_min and float(res.heights.max()) <= c.h_max
    # the model does not collapse to "no surface in range" (h_min everywhere)
    assert float((res.heights > c.h_min).float().mean()) > 0.5


def test_frozen_parts_keep_the_first_frames_features(model, tiny):
    seq = tiny.sequence("B", "jumping_jacks")
    Zs = []
    rollout(model, seq.fit_quats, seq.fit_trans, 5, 4, history=JJ(tiny)[2:5],
            callback=lambda a, pred, h: Zs.append(pred.Z))  # fmt: skip
    mask = model.template.part_mask(*FROZEN_PARTS)
    for Z in Zs[1:]:
        assert torch.equal(Z[mask], Zs[0][mask])
        assert not torch.equal(Z[~mask], Zs[0][~mask])
    Zs.clear()
    rollout(model, seq.fit_quats, seq.fit_trans, 5, 3, history=JJ(tiny)[2:5], freeze=False,
            callback=lambda a, pred, h: Zs.append(pred.Z))  # fmt: skip
    assert not torch.equal(Zs[2][mask], Zs[0][mask])


def test_pose_only_model_makes_the_initial_history(model, tiny):
    cfg = TR.get_config("tiny").model
    pose_only = AutoAvatar(
        dataclasses.replace(cfg, encoder=dataclasses.replace(cfg.encoder, with_heights=False)),
        tiny.template("B"),
    )
    torch.nn.init.normal_(pose_only.decoder.head[-1].weight, std=0.05)
    torch.nn.init.constant_(pose_only.decoder.head[-1].bias, -0.01)
    seq = tiny.sequence("B", "jumping_jacks")
    h = initial_heights(pose_only, seq.fit_quats, seq.fit_trans, start=2, history=3)
    assert h.shape == (3, model.template.num_verts) and torch.isfinite(h).all()
    res = rollout(model, seq.fit_quats, seq.fit_trans, 3, 2, init_model=pose_only)
    torch.testing.assert_close(res.history, initial_heights(pose_only, seq.fit_quats,
                                                            seq.fit_trans, 3, 3))  # fmt: skip
    with pytest.raises(ValueError, match="pose-only model"):
        initial_heights(model, seq.fit_quats, seq.fit_trans, 3, 3)
    with pytest.raises(ValueError, match="pass history"):
        rollout(model, seq.fit_quats, seq.fit_trans, 3, 2)


def test_rollout_errors(model, tiny):
    seq = tiny.sequence("B", "jumping_jacks")
    h = JJ(tiny)[:3]
    with pytest.raises(ValueError, match="start"):
        rollout(model, seq.fit_quats, seq.fit_trans, 2, 2, history=h)
    with pytest.raises(ValueError, match="n_steps"):
        rollout(model, seq.fit_quats, seq.fit_trans, 3, 100, history=h)
    with pytest.raises(ValueError, match="history must hold T = 3"):
        rollout(model, seq.fit_quats, seq.fit_trans, 3, 2, history=JJ(tiny)[:2])


def test_meshes_ply_and_animation(model, tiny, tmp_path):
    seq = tiny.sequence("B", "jumping_jacks")
    res = rollout(model, seq.fit_quats, seq.fit_trans, 10, 3, history=JJ(tiny)[7:10],
                  mesh_resolution=32)  # fmt: skip
    assert len(res.meshes) == 3
    truth = tiny.true_surface("B", "jumping_jacks")[10:13].numpy()
    paths = write_rollout(res, tmp_path, truth, tiny.template("B").faces.numpy())
    for p in paths[:-1]:
        mesh = trimesh.load(p)
        assert len(mesh.faces) > 100
    gif = imageio.mimread(paths[-1])
    assert len(gif) == 3 and gif[0].shape[:2] == (520, 2 * 460)  # two panels side by side
    # the prediction is coloured by its distance to the truth (inferno: purples, bluer than
    # green), the truth is not (skin: greener than blue)
    rgb = gif[0][..., :3].astype(int)
    purple = rgb[..., 2] > rgb[..., 1] + 20
    assert purple[:, :460].sum() > 500 and purple[:, 460:].sum() == 0
    with pytest.raises(ValueError, match="one surface per predicted frame"):
        write_rollout(res, tmp_path, truth[:2], tiny.template("B").faces.numpy())
    with pytest.raises(ValueError, match="truth needs faces"):
        write_rollout(res, tmp_path, truth)


# ------------------------------------------------------------------------- metrics


def test_scan_to_mesh_distance_against_a_sphere():
    sphere = trimesh.creation.icosphere(subdivisions=6, radius=0.3)
    rng = np.random.default_rng(0)
    dirs = rng.normal(size=(500, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    offset = rng.uniform(-0.02, 0.05, size=500)
    d = M.scan_to_mesh_distance(dirs * (0.3 + offset[:, None]), sphere.vertices, sphere.faces)
    # exact point-to-triangle distance; the icosphere's chords sit < 0.03 mm inside
    np.testing.assert_allclose(d, np.abs(offset), atol=5e-5)
    with pytest.raises(ValueError, match="points must have shape"):
        M.scan_to_mesh_distance(np.zeros((3, 2)), sphere.vertices, sphere.faces)


def test_scan_points_near_body_and_starts():
    body = np.zeros((1, 3))
    pts = np.array([[0.05, 0, 0], [0.0, 0.099, 0], [0.2, 0, 0]])
    np.testing.assert_array_equal(M.scan_points_near_body(pts, body), pts[:2])
    assert M.rollout_starts(60, 120, 8) == [80, 100]
    assert M.rollout_starts(0, 120, 8) == [20, 40, 60, 80, 100]
    assert M.rollout_starts(0, 30, 16) == []


def test_feed_back_prior_puts_the_prior_heights_in_the_history(model, tiny, monkeypatch):
    """ModelConfig.feed_back_prior: the rollout reports the heights measured on each predicted
    surface but feeds back the prior heights H_t + dH; with it off, the measured ones."""
    fb = AutoAvatar(dataclasses.replace(model.config, feed_back_prior=True), tiny.template("B"))
    fb.load_state_dict(model.state_dict())
    fb.eval()
    seq = tiny.sequence("B", "jumping_jacks")
    for m in (model, fb):
        fed, priors = [], []
        real = m.predict

        def spy(H, q, t, frozen=None, real=real, fed=fed, priors=priors):
            fed.append(H.clone())
            pred = real(H, q, t, frozen)
            priors.append(pred.prior_heights.detach())
            return pred

        monkeypatch.setattr(m, "predict", spy)
        res = rollout(m, seq.fit_quats, seq.fit_trans, 5, 3, history=JJ(tiny)[2:5])
        monkeypatch.undo()
        with torch.no_grad():
            first = real(fed[0], seq.fit_quats[2:6], seq.fit_trans[2:6])
            measured = m.heights_from_prediction(first)
        assert torch.equal(res.heights[0], measured)  # reported: the surface's heights
        want = priors[0] if m is fb else res.heights[0]
        torch.testing.assert_close(fed[1][-1], want)  # fed back: the prior, or the surface
    assert not torch.allclose(priors[0], res.heights[0], atol=1e-4)  # the check can fail
    with pytest.raises(ValueError, match="feed_back_prior"):
        pose_only = dataclasses.replace(model.config.encoder, with_heights=False)
        dataclasses.replace(model.config, encoder=pose_only, feed_back_prior=True)


def test_measuring_some_frames_leaves_the_rollout_unchanged(model, tiny):
    """`rollout`'s measure_frames: a model that feeds back its prior heights needs no
    observer-point search on the frames left out (their heights NaN), and its rollout is the
    same; one that feeds back the measured heights measures every frame regardless."""
    fb = AutoAvatar(dataclasses.replace(model.config, feed_back_prior=True), tiny.template("B"))
    fb.load_state_dict(model.state_dict())
    fb.eval()
    seq = tiny.sequence("B", "jumping_jacks")
    args = (seq.fit_quats, seq.fit_trans, 5, 6)
    for m in (fb, model):
        features = {True: [], False: []}
        results = {}
        for some in (False, True):
            res = rollout(
                m, *args, history=JJ(tiny)[2:5], measure_frames={5, 8} if some else None,
                callback=lambda a, pred, h, out=features[some]: out.append(pred.Z),
            )  # fmt: skip
            results[some] = res.heights
        for z_all, z_some in zip(features[False], features[True], strict=True):
            assert torch.equal(z_all, z_some)  # the same predictions, frame by frame
        if m is fb:
            kept = [0, 3]  # frames 5 and 8
            assert torch.equal(results[True][kept], results[False][kept])
            assert torch.isnan(results[True][[1, 2, 4, 5]]).all()
        else:
            assert torch.equal(results[True], results[False])
