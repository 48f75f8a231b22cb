"""SoftSMPL's registration-based model against cases with known answers: an untrained model
is the posed template, a known rest offset is posed as the skinning of the template with
that offset, its heights are the offset, its input does not see where the body is, its
training brings the mesh closer to the registrations, and its evaluation is that of a
mesh (an untrained one scores exactly as the Template reference)."""

from __future__ import annotations

import math

import pytest
import torch

from data_synth.body import pose_template
from geometry3d import quat_from_axis_angle, quat_mul
from minimal_autoavatar import softsmpl
from minimal_autoavatar import train as TR
from minimal_autoavatar.evaluate import Reference, evaluate, rollout_predictor
from minimal_autoavatar.losses import SamplingConfig
from minimal_autoavatar.metrics import inside_closed_mesh
from minimal_autoavatar.targets import scan_heights
from minimal_autoavatar.train import StageConfig, TrainConfig

SMALL = softsmpl.SoftSmplConfig(frames=4, hidden=16, subspace=4)


@pytest.fixture(scope="module")
def seq(tiny_dataset):
    return tiny_dataset.sequence("B", "jumping_jacks")


@pytest.fixture(scope="module")
def model(tiny_dataset):
    torch.manual_seed(0)
    return softsmpl.SoftSmplAvatar(SMALL, tiny_dataset.template("B"))


def _window(seq, a, frames=SMALL.frames):
    return seq.fit_quats[a - frames + 1 : a + 1], seq.fit_trans[a - frames + 1 : a + 1]


def test_an_untrained_model_is_the_posed_template(model, seq):
    q, t = _window(seq, 20)
    pred = model.predict(None, q, t)
    verts, normals = pose_template(model.template, q[-1], t[-1])
    assert torch.equal(pred.mesh_verts, verts) and torch.equal(pred.normals, normals)
    # its heights along the template's own normals are zero, but in the folds of the posed
    # body, where a ray starting inside first meets another part (an exit below the
    # surface, or an entry: h_min), as on any surface
    h = model.heights_from_prediction(pred)
    zero = h.abs() < 1e-5
    assert zero.float().mean() > 0.985 and (h[~zero] < 0).all()


def test_a_rest_offset_is_skinned_as_the_template_with_that_offset(model, seq):
    """The mean offset set to 1 cm along the rest normals: the mesh is pose_template's
    skinning of the template moved by 1 cm (an independent path: scalar rest offsets), and
    its heights along the posed template's normals are about 1 cm."""
    q, t = _window(seq, 25)
    offset = torch.full((model.template.num_verts,), 0.01)
    with torch.no_grad():
        model.mean.copy_(0.01 * model.template.rest_normals)
        pred = model.predict(None, q, t)
        model.mean.zero_()
    expected, _ = pose_template(model.template, q[-1], t[-1], rest_offsets=offset)
    assert torch.allclose(pred.mesh_verts, expected, atol=1e-6)
    h = model.heights_from_prediction(pred)
    assert abs(float(h.median()) - 0.01) < 5e-4, float(h.median())


def test_unposing_inverts_the_skinning_and_recovers_known_offsets(model, seq):
    """A template moved by 1 cm along its rest normals and posed (`pose_template`, scalar
    offsets: another path) is unposed back onto the moved rest template, and its registration
    offsets are those 1 cm offsets; unposed with another frame's pose, they are not."""
    tpl = model.template
    offset = torch.full((tpl.num_verts,), 0.01)
    posed, _ = pose_template(tpl, seq.fit_quats[25], seq.fit_trans[25], rest_offsets=offset)
    rest = softsmpl.unpose(tpl, posed, seq.fit_quats[25], seq.fit_trans[25])
    assert torch.allclose(rest, tpl.verts + 0.01 * tpl.rest_normals, atol=1e-5)
    d = softsmpl.registration_offsets(tpl, posed, seq.fit_quats[25], seq.fit_trans[25])
    assert torch.allclose(d, 0.01 * tpl.rest_normals, atol=1e-5)
    wrong = softsmpl.registration_offsets(tpl, posed, seq.fit_quats[5], seq.fit_trans[5])
    assert (wrong - 0.01 * tpl.rest_normals).norm(dim=-1).mean() > 0.02
    # batched: every frame of a sequence at once
    q, t = seq.fit_quats[20:23], seq.fit_trans[20:23]
    many, _ = pose_template(tpl, q, t, rest_offsets=offset)
    assert torch.allclose(softsmpl.unpose(tpl, many, q, t), rest.expand(3, -1, -1), atol=1e-5)


def test_the_pose_sequence_does_not_see_where_the_body_is(seq):
    """Turning the whole window about the vertical and moving it leaves the GRU's input as
    it was; moving one frame's root does not."""
    q, t = _window(seq, 30, 8)
    turn = quat_from_axis_angle(torch.tensor([0.0, 0.7, 0.0]))
    q2 = q.clone()
    q2[:, 0] = quat_mul(turn.expand(len(q), 4), q[:, 0])
    c, s = math.cos(0.7), math.sin(0.7)
    R = torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    t2 = t @ R.T + torch.tensor([1.0, 0.2, -3.0])
    x, x2 = softsmpl.pose_sequence(q, t), softsmpl.pose_sequence(q2, t2)
    assert x.shape == (8, 4 * 24 + 7)
    assert torch.allclose(x, x2, atol=1e-5), (x - x2).abs().max()
    t3 = t.clone()
    t3[3] += 0.05
    assert not torch.allclose(x, softsmpl.pose_sequence(q, t3), atol=1e-3)


def _tiny_config(iterations=(40, 20)) -> TrainConfig:
    stages = tuple(
        StageConfig(n, lr, SamplingConfig(100, 100, 100), losses=("registration",))
        for n, lr in zip(iterations, (3e-3, 1e-3), strict=True)
    )
    return TrainConfig(name="tiny_softsmpl", dataset="tiny", subject="B", model=SMALL,
                       stages=stages, checkpoint_every=25)  # fmt: skip


def _registration_error(model, frames, pairs):
    """Mean distance (m) from the predicted rest offsets to the registrations' (the targets,
    unposed with the registrations' own poses) over (motion, frame) pairs."""
    errs = []
    for motion, a in pairs:
        target = frames.registration_offsets(motion)[a]
        with torch.no_grad():
            pred = model.predict(None, *_window(frames.sequence(motion), a))
        errs.append(float((pred.offsets - target).norm(dim=-1).mean()))
    return sum(errs) / len(errs)


def test_it_trains_on_registrations_resumes_and_loads(tiny_dataset, tmp_path):
    config = _tiny_config()
    path = TR.train(config, out=tmp_path / "run", progress=False, stop_after=30)
    path = TR.train(config, out=tmp_path / "run", progress=False)  # resumes
    log = TR.read_log(tmp_path / "run" / "log.csv")
    assert [int(r["iteration"]) for r in log] == [*range(1, 41), *range(1, 21)]
    assert all(float(r["L_reg"]) > 0 and float(r["L_s"]) == 0 for r in log)
    model, meta = TR.load_model(path, tiny_dataset)
    assert isinstance(model, softsmpl.SoftSmplAvatar) and model.config == config.model
    assert meta["code_version"] == TR.code_version(modules=TR.forward_modules(config.model))
    frames = TR.Frames(tiny_dataset, "B", model.history)
    pairs = frames.pairs(1)[::10]
    untrained = softsmpl.SoftSmplAvatar(SMALL, tiny_dataset.template("B"))
    before = _registration_error(untrained, frames, pairs)
    after = _registration_error(model, frames, pairs)
    assert after < 0.6 * before, (before, after)
    # unposed with the scans' fitted poses instead, the targets hold the fitting error too
    own, fitted = (frames.registration_offsets("jumping_jacks", t) for t in softsmpl.TARGETS)
    assert own.shape == fitted.shape == (36, tiny_dataset.template("B").num_verts, 3)
    assert (own - fitted).norm(dim=-1).mean() > 1e-3


def test_it_is_evaluated_as_a_mesh(tiny_dataset, seq, model):
    """An untrained model is the posed template: the same scan distances and volume changes
        as the Template reference, and its oracle error the Template's but for the few
    heights missing in the folds of the posed body (the first test); its mesh and inside
        tests are those of the predicted mesh itself."""
    tpl = tiny_dataset.template("B")
    predictors = [Reference("template", tpl), model]
    report = evaluate(predictors, tiny_dataset, "B", splits=("extrapolation",), steps=(1, 2),
                      resolution=32, max_rollouts=1)  # fmt: skip
    rows = {(r["predictor"], r["k"]): r for r in report.steps}
    for k in (1, 2):
        a, b = rows["Template", k], rows["SoftSMPL", k]
        assert b["scan_mm"] == pytest.approx(a["scan_mm"], abs=1e-6)
        assert 0 <= b["oracle_mm"] - a["oracle_mm"] < 0.3
    assert rows["SoftSMPL", 2]["volume_scan"] == pytest.approx(rows["Template", 2]["volume_scan"])
    scan_h = scan_heights(tiny_dataset, "B", "jumping_jacks")
    v, n = pose_template(tpl, seq.fit_quats[11], seq.fit_trans[11])
    below, above = (v - 0.005 * n)[::5], (v + 0.005 * n)[::5]
    probes = {2: torch.cat((below, above)).numpy()}
    _, meshes, inside = rollout_predictor(model, seq, scan_h, 10, 2, None, (1, 2), probes)
    pred = model.predict(None, *_window(seq, 11))
    assert (meshes[2][0] == pred.numpy()[0]).all()
    assert (inside[2] == inside_closed_mesh(probes[2], *pred.numpy())).all()
    m = len(below)
    assert inside[2][:m].mean() > 0.9 and inside[2][m:].mean() < 0.1


def test_bad_input_is_refused(tiny_dataset, model, seq):
    q, t = _window(seq, 20)
    with pytest.raises(ValueError, match="pose-only"):
        model.predict(torch.zeros(1, 10), q, t)
    with pytest.raises(ValueError, match=r"quats must have shape \(\.\.\., 4, 24, 4\)"):
        model.predict(None, q[:2], t[:2])
    with pytest.raises(ValueError, match="one window of poses"):
        model.predict(None, q[None], t[None])
    pred = model.predict(None, q, t)
    with pytest.raises(ValueError, match="target must have shape"):
        softsmpl.registration_loss(pred, pred.offsets[:10])
    with pytest.raises(ValueError, match="SoftSmplConfig.targets"):
        softsmpl.SoftSmplConfig(targets="true")
    with pytest.raises(ValueError, match="SoftSmplConfig.subspace"):
        softsmpl.SoftSmplConfig(subspace=0)
    with pytest.raises(ValueError, match="'registration' .* trains alone"):
        StageConfig(10, 1e-3, SamplingConfig(10, 10, 10), losses=("registration", "igr"))
    with pytest.raises(ValueError, match="needs the sequence's registrations"):
        TR.training_step(model, seq, scan_heights(tiny_dataset, "B", "jumping_jacks"), 10,
                         _tiny_config().stages[0], torch.Generator())  # fmt: skip
