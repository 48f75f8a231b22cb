"""SNARF's forward skinning and root finding against cases with known answers: a field with
all weight on one bone (a rigid transform), canonical points posed by a known field and
found again, Broyden against scipy's solver, and the implicit gradient of the roots against
finite differences."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from scipy.optimize import fsolve

from data_synth.body import build_template, skinning_transforms
from data_synth.motions import make_motion
from data_synth.skeleton import JOINT_INDEX
from minimal_autoavatar import snarf
from minimal_autoavatar import train as TR
from minimal_autoavatar.losses import SamplingConfig
from minimal_autoavatar.rollout import predicted_mesh
from minimal_autoavatar.train import StageConfig, TrainConfig


@pytest.fixture(scope="module")
def template():
    return build_template("B", "tutorial")


@pytest.fixture(scope="module")
def posed(template):
    """The bones of a pose far from the rest pose (jumping jacks, arms up)."""
    motion = make_motion("jumping_jacks", 60, seed=0)
    return skinning_transforms(template, motion.local_quats[30], motion.root_trans[30])


def _points_near_the_body(template, n, seed=0):
    g = torch.Generator().manual_seed(seed)
    idx = torch.randperm(template.num_verts, generator=g)[:n]
    return template.verts[idx] + 0.01 * torch.randn(n, 3, generator=g)


def test_the_field_starts_as_the_templates_weights(template):
    field = snarf.SkinningField(template)
    w = field(template.verts)
    assert w.shape == (template.num_verts, 24)
    assert torch.allclose(w.sum(-1), torch.ones(template.num_verts), atol=1e-5)
    assert (w >= 0).all()
    # a coarse grid blurs the weights across joints; they stay close on average
    assert (w - template.weights).abs().sum(-1).mean() < 0.15
    agree = w.argmax(-1) == template.weights.argmax(-1)
    assert agree.float().mean() > 0.85


def test_one_bone_field_is_that_bones_rigid_transform_and_its_inverse(template, posed):
    rot, trans = posed
    field = snarf.SkinningField(template)
    j = JOINT_INDEX["left_elbow"]
    with torch.no_grad():
        field.logits.fill_(-30.0)
        field.logits[:, j] = 30.0
    x_c = _points_near_the_body(template, 200)
    x_d = snarf.skin(field, x_c, rot, trans)
    assert torch.allclose(x_d, x_c @ rot[j].T + trans[j], atol=1e-5)
    J = snarf.skinning_jacobian(field, x_c, rot, trans)
    assert torch.allclose(J, rot[j].expand_as(J), atol=1e-5)
    found = snarf.correspondences(field, x_d, rot, trans)
    assert found.valid.all()  # every guess converges to the one root
    assert (found.x_c - x_c[:, None]).norm(dim=-1).max() < 1e-5


def test_root_finding_recovers_the_canonical_points_of_a_known_field(template, posed):
    rot, trans = posed
    field = snarf.SkinningField(template)
    x_c = _points_near_the_body(template, 2000)
    x_d = snarf.skin(field, x_c, rot, trans)
    found = snarf.correspondences(field, x_d, rot, trans, max_steps=10)
    assert found.x_c.shape == (2000, len(snarf.INIT_BONES), 3)
    err = (found.x_c - x_c[:, None]).norm(dim=-1)
    recovered = ((err < 1e-4) & found.valid).any(-1)
    assert recovered.float().mean() > 0.995, recovered.float().mean()
    # a valid root is a root: posed again it lands on its query
    again = snarf.skin(field, found.x_c, rot, trans)
    miss = (again - x_d[:, None]).norm(dim=-1)
    assert miss[found.valid].max() < 2e-5
    assert not found.x_c.requires_grad
    # a point far outside the body has no valid root
    far = snarf.correspondences(field, torch.tensor([[5.0, 5.0, 5.0]]), rot, trans)
    assert not far.valid.any()


def test_broyden_solves_what_scipy_solves():
    g = torch.Generator().manual_seed(1)
    f64 = torch.float64
    A = torch.eye(3, dtype=f64) + 0.3 * torch.randn(50, 3, 3, generator=g, dtype=f64)
    b = torch.randn(50, 3, generator=g, dtype=f64)

    def fun(x, i):
        return (A[i] @ x[..., None]).squeeze(-1) + 0.2 * torch.sin(3 * x) - b[i]

    x0 = torch.zeros(50, 3, dtype=torch.float64)
    J0 = A + 0.6 * torch.eye(3, dtype=torch.float64)  # the Jacobian at 0
    x, residual = snarf.broyden(fun, x0, torch.linalg.inv(J0), max_steps=100, tol=1e-12)
    assert residual.max() < 1e-11
    for i in range(0, 50, 7):
        want = fsolve(
            lambda y, i=i: A[i].numpy() @ y + 0.2 * np.sin(3 * y) - b[i].numpy(), np.zeros(3)
        )
        np.testing.assert_allclose(x[i].numpy(), want, atol=1e-9)


def test_the_implicit_gradient_matches_finite_differences(template, posed):
    rot, trans = (x.double() for x in posed)
    field = snarf.SkinningField(template).double()
    x_d = snarf.skin(field, _points_near_the_body(template, 6, seed=3).double(), rot, trans)
    a = torch.randn(6, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(4))

    def loss(field, x_d, trans):  # of the root found from the first guess (the pelvis)
        found = snarf.correspondences(field, x_d, rot, trans, max_steps=60, tol=1e-12)
        assert found.valid[:, 0].all()
        bone = torch.zeros(6, dtype=torch.long)
        x_c = snarf.attach(field, found.x_c[:, 0], found.valid[:, 0], bone, x_d, rot, trans)
        assert torch.allclose(x_c, found.x_c[:, 0], atol=1e-10)  # the value is the root's
        return (a * x_c).sum()

    x_d = x_d.detach().requires_grad_(True)
    trans = trans.clone().requires_grad_(True)
    loss(field, x_d, trans).backward()
    eps = 1e-6

    def central(perturb):
        with torch.no_grad():
            perturb(+eps)
            up = loss(field, x_d, trans)
            perturb(-2 * eps)
            down = loss(field, x_d, trans)
            perturb(+eps)
        return float(up - down) / (2 * eps)

    checked = 0
    for i, k in ((0, 0), (2, 1), (5, 2)):  # the posed points

        def move(e, i=i, k=k):
            x_d[i, k] += e

        assert central(move) == pytest.approx(float(x_d.grad[i, k]), rel=1e-5, abs=1e-8)
        checked += 1
    j = JOINT_INDEX["spine1"]

    def shift(e):  # one bone's translation
        trans[j, 1] += e

    assert central(shift) == pytest.approx(float(trans.grad[j, 1]), rel=1e-5, abs=1e-8)
    # the logits with the largest gradients: the field's parameters
    flat = field.logits.grad.flatten()
    for n in flat.abs().topk(3).indices.tolist():

        def nudge(e, n=n):
            field.logits.view(-1)[n] += e

        assert central(nudge) == pytest.approx(float(flat[n]), rel=1e-4, abs=1e-8)
        checked += 1
    assert checked == 6 and flat.abs().max() > 1e-3  # the gradients are not all zero


def test_a_query_without_a_valid_root_takes_its_bones_rigid_inverse(template, posed):
    rot, trans = posed
    field = snarf.SkinningField(template)
    x_d = torch.tensor([[0.3, 0.2, 0.1]], requires_grad=True)
    bone = torch.tensor([snarf.INIT_BONES[3]])
    x_c = snarf.attach(field, x_d.detach(), torch.tensor([False]), bone, x_d, rot, trans)
    r, t = rot[bone[0]], trans[bone[0]]
    assert torch.allclose(x_c[0], r.T @ (x_d[0] - t), atol=1e-6)
    (g,) = torch.autograd.grad(x_c[0, 1], x_d)  # a rotation's row: unit length
    assert torch.allclose(g[0], r.T[1], atol=1e-6)


def test_bad_input_is_refused_with_the_shape_to_pass(template, posed):
    rot, trans = posed
    field = snarf.SkinningField(template)
    with pytest.raises(ValueError, match=r"x_d must have shape \(\.\.\., 3\)"):
        snarf.correspondences(field, torch.zeros(4, 2), rot, trans)
    with pytest.raises(ValueError, match=r"bones of one pose"):
        snarf.correspondences(field, torch.zeros(4, 3), rot[None], trans[None])
    with pytest.raises(ValueError, match="resolution must be >= 2"):
        snarf.SkinningField(template, resolution=1)


def _tiny_config(iterations=(4, 2)) -> TrainConfig:
    model = snarf.SnarfConfig(grid=12, hidden=32, layers=2, pos_freqs=2)
    stages = tuple(
        StageConfig(n, 1e-3, SamplingConfig(300, 300, 100), losses=("igr", "sdf"))
        for n in iterations
    )
    return TrainConfig(
        name="tiny_snarf", dataset="tiny", subject="B", model=model, stages=stages,
        checkpoint_every=3,
    )  # fmt: skip


def test_an_untrained_model_is_the_posed_template(tiny_dataset):
    """The field starts as the template's weights and the canonical surface as the rest
    template: the posed template's vertices sit on the predicted surface, within the
    blur of the coarse field."""
    seq = tiny_dataset.sequence("B", tiny_dataset.config.motions[0])
    model = snarf.SnarfAvatar(snarf.SnarfConfig(), tiny_dataset.template("B"))
    pred = model.predict(None, seq.fit_quats[5:6], seq.fit_trans[5:6])
    with torch.no_grad():
        f = pred(pred.verts)
        out = pred(pred.verts + 0.02 * pred.normals)
        inside = pred(pred.verts - 0.02 * pred.normals)
    assert f.abs().median() < 3e-3, f.abs().median()
    assert (out > 0).float().mean() > 0.95 and (inside < 0).float().mean() > 0.95
    # its mesh is the posed template (trimesh's distances), with nothing anywhere else: a
    # query that no canonical point reaches is outside
    verts, _ = predicted_mesh(pred, resolution=64)
    lo, hi = pred.bounds()
    voxel = float((hi - lo).max()) / 64
    body = trimesh.Trimesh(pred.verts.numpy(), model.template.faces.numpy())
    d = trimesh.proximity.closest_point(body, verts)[1] / voxel
    assert np.median(d) < 0.15 and d.max() < 1.5, (np.median(d), d.max())


def test_a_snarf_model_trains_resumes_and_loads_as_any_model(tiny_dataset, tmp_path):
    config = _tiny_config()
    path = TR.train(config, out=tmp_path / "run", progress=False, stop_after=3)
    path = TR.train(config, out=tmp_path / "run", progress=False)  # resumes
    log = TR.read_log(tmp_path / "run" / "log.csv")
    assert [int(r["iteration"]) for r in log] == [1, 2, 3, 4, 1, 2]
    assert all(float(r["L_igr"]) > 0 and float(r["L_hs"]) > 0 for r in log)
    model, meta = TR.load_model(path, tiny_dataset)
    assert isinstance(model, snarf.SnarfAvatar) and model.config == config.model
    assert meta["code_version"] == TR.code_version(modules=TR.forward_modules(config.model))
    seq = tiny_dataset.sequence("B", tiny_dataset.config.motions[0])
    pred = model.predict(None, seq.fit_quats[7:8], seq.fit_trans[7:8])
    h = model.heights_from_prediction(pred)
    assert h.shape == (tiny_dataset.template("B").num_verts,) and torch.isfinite(h).all()
    verts, faces = predicted_mesh(pred, resolution=32)
    assert len(faces) > 100
    with torch.no_grad():
        on = pred(torch.as_tensor(verts, dtype=torch.float32))
    voxel = float((pred.bounds()[1] - pred.bounds()[0]).max()) / 32
    assert on.abs().max() < voxel


def test_a_pose_only_predict_refuses_heights_and_a_window(tiny_dataset):
    seq = tiny_dataset.sequence("B", tiny_dataset.config.motions[0])
    model = snarf.SnarfAvatar(snarf.SnarfConfig(grid=8), tiny_dataset.template("B"))
    with pytest.raises(ValueError, match="pose-only"):
        model.predict(torch.zeros(1, 10), seq.fit_quats[:1], seq.fit_trans[:1])
    with pytest.raises(ValueError, match=r"quats must have shape \(\.\.\., 1, 24, 4\)"):
        model.predict(None, seq.fit_quats[:2], seq.fit_trans[:2])
    with pytest.raises(ValueError, match="SnarfConfig.bones"):
        snarf.SnarfConfig(bones=(30,))
