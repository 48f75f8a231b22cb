"""The template body and the subjects: topology, skinning, UV atlas, posing, offsets."""

import time

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from data_synth import body
from data_synth.body import PART_NAMES, SOFT_REGIONS, build_template, pose_template
from data_synth.skeleton import JOINT_INDEX, NUM_JOINTS
from data_synth.subjects import SUBJECTS, Subject, get_subject, personal_offsets
from geometry3d import quat_from_axis_angle, quat_identity


@pytest.fixture(scope="module")
def tiny():
    return build_template("A", "tiny")


@pytest.fixture(scope="module")
def tut():
    return build_template("A", "tutorial")


@pytest.fixture(scope="module")
def tut_b():
    return build_template("B", "tutorial")


def _edges(t):
    e = t.faces.numpy()[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    return np.unique(np.sort(e, axis=1), axis=0)


def _edge_lengths(t):
    e = _edges(t)
    v = t.verts.numpy()
    return np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)


def _mean_edge(t):
    return _edge_lengths(t).mean()


@pytest.mark.parametrize("name", ["tiny", "tut", "tut_b"])
def test_mesh_is_closed_genus0_and_outward(name, request):
    t = request.getfixturevalue(name)
    m = trimesh.Trimesh(t.verts.numpy(), t.faces.numpy(), process=False)
    assert m.is_watertight and m.is_winding_consistent
    assert m.volume > 0.04  # m^3: a person, with faces pointing out
    assert len(m.vertices) - len(_edges(t)) + len(m.faces) == 2  # a sphere's Euler number
    assert trimesh.graph.connected_components(m.edges, min_len=1).__len__() == 1


def test_vertex_counts_and_proportions(tiny, tut, tut_b):
    assert 800 <= tiny.num_verts <= 1500
    assert 3000 <= tut.num_verts <= 4500
    for t in (tiny, tut, tut_b):
        assert t.num_faces == 2 * t.num_verts - 4  # closed genus-0 triangle mesh
        v = t.verts.numpy()
        height = get_subject(t.name).height
        assert abs(v[:, 1].min()) < 0.015 and abs(v[:, 1].max() - height) < 0.03
        assert np.allclose(t.rest_joints, body.rest_joints(t.name))
    assert (
        trimesh.Trimesh(tut_b.verts, tut_b.faces).volume
        > 1.2 * trimesh.Trimesh(tut.verts, tut.faces).volume
    )


def test_skinning_weights(tut):
    w = tut.weights.numpy()
    assert w.shape == (tut.num_verts, NUM_JOINTS)
    assert (w >= 0).all() and np.allclose(w.sum(axis=1), 1.0, atol=1e-5)
    assert ((w > 0).sum(axis=1) <= 4).all()
    assert (w.max(axis=0) > 0.5).all()  # every joint owns some skin
    # Smooth: the weights' gradient along edges, sum over joints, per metre. A blend over
    # ~10 cm allows ~20 /m; the steepest spots are under the chin, where head, neck and
    # collars meet within a few centimetres.
    e = _edges(tut)
    grad = np.abs(w[e[:, 0]] - w[e[:, 1]]).sum(axis=1) / _edge_lengths(tut)
    assert grad.mean() < 8.0 and np.percentile(grad, 99) < 30.0 and grad.max() < 45.0


def test_parts_are_where_they_belong(tut):
    v, parts, j = tut.verts.numpy(), tut.parts.numpy(), tut.rest_joints.numpy()
    assert set(np.unique(parts)) == set(range(len(PART_NAMES)))
    centre = {n: v[parts == i].mean(axis=0) for i, n in enumerate(PART_NAMES)}
    assert parts[v[:, 1].argmax()] == PART_NAMES.index("head")
    assert all(centre["head"][1] > c[1] for n, c in centre.items() if n != "head")
    for side, sx in (("left", 1), ("right", -1)):
        hand = v[parts == PART_NAMES.index(f"{side}_hand")]
        # Hands sit at the ends of the arms: farthest from the body's axis.
        assert sx * hand[:, 0].min() > sx * j[JOINT_INDEX[f"{side}_elbow"], 0] * sx * sx
        assert np.linalg.norm(centre[f"{side}_hand"] - j[JOINT_INDEX[f"{side}_hand"]]) < 0.06
        assert sx * centre[f"{side}_arm"][0] > 0.2
        foot = centre[f"{side}_foot"]
        assert foot[1] < 0.1 and sx * foot[0] > 0
    mask = tut.part_mask("head", "left_hand", "right_hand")
    assert mask.dtype == torch.bool and 0 < mask.sum() < tut.num_verts // 4
    with pytest.raises(ValueError, match="PART_NAMES"):
        tut.part_mask("tail")


def test_soft_regions(tut):
    r = tut.soft_regions.numpy()
    v, j = tut.verts.numpy(), tut.rest_joints.numpy()
    assert r.shape == (tut.num_verts, len(SOFT_REGIONS)) and r.min() >= 0 and r.max() <= 1
    inside = {n: v[r[:, i] > 0.5] for i, n in enumerate(SOFT_REGIONS)}
    assert all(len(x) > 20 for x in inside.values())
    spine_z = j[JOINT_INDEX["spine1"], 2]
    assert (inside["belly"][:, 2] > spine_z).all()
    assert (inside["chest"][:, 2] > spine_z).all()
    assert (inside["buttocks"][:, 2] < spine_z).all()
    assert inside["chest"][:, 1].mean() > inside["belly"][:, 1].mean()
    assert (inside["thighs"][:, 1] < j[JOINT_INDEX["left_hip"], 1] + 0.03).all()
    assert (inside["thighs"][:, 1] > j[JOINT_INDEX["left_knee"], 1] - 0.1).all()
    assert (np.abs(inside["upper_arms"][:, 0]) > 0.15).all()


def _rasterise_counts(uv, uv_faces, res):
    """How many UV triangles strictly contain each texel centre of a res x res grid."""
    count = np.zeros((res, res), dtype=np.int32)
    tri = uv[uv_faces] * res - 0.5  # texel centres at integer coordinates
    for a, b, c in tri:
        lo = np.floor(np.minimum(np.minimum(a, b), c)).astype(int)
        hi = np.ceil(np.maximum(np.maximum(a, b), c)).astype(int)
        xs, ys = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1))
        p = np.stack((xs.ravel(), ys.ravel()), axis=1).astype(float)
        inside = np.ones(len(p), dtype=bool)
        for s, t in ((a, b), (b, c), (c, a)):
            inside &= (t[0] - s[0]) * (p[:, 1] - s[1]) - (t[1] - s[1]) * (p[:, 0] - s[0]) > 1e-9
        hit = p[inside].astype(int)
        ok = (hit >= 0).all(axis=1) & (hit < res).all(axis=1)
        np.add.at(count, (hit[ok, 1], hit[ok, 0]), 1)
    return count


def test_uv_atlas(tut):
    uv, uvf = tut.uv.numpy().astype(np.float64), tut.uv_faces.numpy()
    u2v = tut.uv_to_vert.numpy()
    assert uv.min() >= 0 and uv.max() <= 1
    assert np.array_equal(u2v[uvf], tut.faces.numpy())
    copies = np.bincount(u2v, minlength=tut.num_verts)
    assert copies.min() == 1 and copies.max() > 1  # every vertex has a UV; seams exist
    tri = uv[uvf]
    area = 0.5 * (
        (tri[:, 1, 0] - tri[:, 0, 0]) * (tri[:, 2, 1] - tri[:, 0, 1])
        - (tri[:, 1, 1] - tri[:, 0, 1]) * (tri[:, 2, 0] - tri[:, 0, 0])
    )
    assert area.min() > 1e-11  # every face keeps its orientation and some area
    assert area.sum() > 0.45  # fill ratio of the unit square
    count = _rasterise_counts(uv, uvf, 1024)
    assert count.max() == 1  # no texel centre lies inside two triangles: no overlap
    assert abs(count.sum() / 1024**2 - area.sum()) < 0.02


def test_subsample_is_uniform(tiny, tut):
    for t in (tiny, tut):
        idx = t.knn_idx.numpy()
        assert 0.55 <= len(idx) / t.num_verts <= 0.60
        assert np.array_equal(idx, np.unique(idx))
        d, _ = cKDTree(t.verts.numpy()[idx]).query(t.verts.numpy())
        assert d.max() < 1.5 * _mean_edge(t)


def test_identity_pose_returns_rest(tut):
    q = quat_identity(2, NUM_JOINTS)
    verts, normals = pose_template(tut, q, torch.zeros(2, 3))
    assert verts.shape == (2, tut.num_verts, 3) and normals.shape == verts.shape
    assert torch.allclose(verts[0], tut.verts, atol=1e-5)
    assert torch.allclose(normals.norm(dim=-1), torch.ones(()), atol=1e-5)
    ref = trimesh.Trimesh(tut.verts.numpy(), tut.faces.numpy(), process=False).vertex_normals
    assert (np.sum(normals[0].numpy() * ref, axis=1) > 0.9).mean() > 0.98
    # Outward: along the direction away from the nearest point on the skeleton.
    j = tut.rest_joints.numpy()
    away = tut.verts.numpy() - j[tut.weights.numpy().argmax(axis=1)]
    assert (np.sum(normals[0].numpy() * away, axis=1) > 0).mean() > 0.95


def test_root_rotation_is_rigid(tut):
    aa = torch.tensor([0.3, 1.1, -0.4])
    q = quat_identity(1, NUM_JOINTS)
    q[0, 0] = quat_from_axis_angle(aa)
    trans = torch.tensor([[0.2, -0.1, 0.5]])
    verts, normals = pose_template(tut, q, trans)
    rot = torch.from_numpy(Rotation.from_rotvec(aa.numpy()).as_matrix()).float()
    root = tut.rest_joints[0]
    want = (tut.verts - root) @ rot.T + root + trans[0]
    assert torch.allclose(verts[0], want, atol=1e-5)
    assert torch.allclose(normals[0], tut.rest_normals @ rot.T, atol=1e-4)


def test_elbow_moves_only_the_forearm(tut):
    q = quat_identity(1, NUM_JOINTS)
    q[0, JOINT_INDEX["left_elbow"]] = quat_from_axis_angle(torch.tensor([0.0, 0.0, 1.2]))
    verts, _ = pose_template(tut, q, torch.zeros(1, 3))
    moved = (verts[0] - tut.verts).norm(dim=-1)
    legs = tut.part_mask("left_leg", "right_leg", "left_foot", "right_foot", "head")
    assert moved[legs].max() < 1e-6
    hand = tut.part_mask("left_hand")
    assert moved[hand].min() > 0.1  # the hand swings by ~0.3 m x 1.2 rad
    assert moved[tut.part_mask("right_arm")].max() < 1e-6


def test_rest_offsets_and_gradients(tut):
    q = quat_identity(1, NUM_JOINTS)
    offsets = torch.full((tut.num_verts,), 0.01, requires_grad=True)
    trans = torch.zeros(1, 3, requires_grad=True)
    verts, _ = pose_template(tut, q, trans, rest_offsets=offsets)
    assert torch.allclose(verts[0], tut.verts + 0.01 * tut.rest_normals, atol=1e-5)
    verts.sum().backward()
    assert torch.allclose(trans.grad, torch.full((1, 3), float(tut.num_verts)))
    assert offsets.grad.abs().sum() > 0


def test_pose_validation(tut):
    with pytest.raises(ValueError, match="local_quats"):
        pose_template(tut, torch.zeros(1, 23, 4), torch.zeros(1, 3))
    with pytest.raises(ValueError, match="same batch shape"):
        pose_template(tut, quat_identity(2, NUM_JOINTS), torch.zeros(3, 3))
    with pytest.raises(ValueError, match="rest_offsets"):
        pose_template(tut, quat_identity(1, NUM_JOINTS), torch.zeros(1, 3), torch.zeros(5))
    with pytest.raises(ValueError, match="size"):
        build_template("A", "huge")


def test_trimesh_export(tiny):
    split = body.template_to_trimesh(tiny)
    assert len(split.vertices) == tiny.num_uv
    assert np.allclose(split.visual.uv, tiny.uv.numpy())
    obj = trimesh.exchange.obj.export_obj(split)
    assert sum(line.startswith("vt ") for line in obj.splitlines()) == tiny.num_uv
    closed = body.template_to_trimesh(tiny, tiny.verts * 2, with_uv=False)
    assert closed.is_watertight and np.allclose(closed.vertices, 2 * tiny.verts.numpy())
    with pytest.raises(ValueError, match="verts"):
        body.template_to_trimesh(tiny, tiny.verts[:10])


def test_build_is_deterministic_and_fast():
    subject = get_subject("A")
    start = time.perf_counter()
    fresh = body._build_arrays.__wrapped__(subject, "tutorial")
    elapsed = time.perf_counter() - start
    cached = build_template("A", "tutorial")
    for key, value in fresh.items():
        assert np.array_equal(value, getattr(cached, key).numpy()), key
    assert elapsed < 12.0  # about 2 s on one free core
    start = time.perf_counter()
    body._build_arrays.__wrapped__(subject, "tiny")
    assert time.perf_counter() - start < 5.0
    t = build_template("A", "tutorial")
    t.verts[0] = 100.0  # fresh copies: the cache is not touched
    assert build_template("A", "tutorial").verts[0, 0] < 10


def test_subjects():
    assert {"A", "B"} <= set(SUBJECTS)
    a, b = SUBJECTS["A"], SUBJECTS["B"]
    # B is the softer subject: lower frequencies, less damping (its larger response to the
    # same motion is checked on the simulation in test_softtissue.py)
    assert b.frequency_scale < a.frequency_scale and b.damping_scale < a.damping_scale
    assert get_subject(a) is a
    with pytest.raises(ValueError, match="one of"):
        get_subject("Z")
    with pytest.raises(ValueError, match="fat_gain"):
        Subject(name="bad", fat_gain=(1.0, 1.0))
    with pytest.raises(ValueError, match="height"):
        Subject(name="bad", height=3.0)
    custom = Subject(name="custom", height=1.6)
    assert build_template(custom, "tiny").name == "custom"


def test_personal_offsets(tut, tut_b):
    off_a, off_b = personal_offsets(tut), personal_offsets(tut_b)
    assert off_a.shape == (tut.num_verts,) and off_a.dtype == torch.float32
    assert torch.equal(off_a, personal_offsets(tut, "A"))  # deterministic
    a, b = SUBJECTS["A"], SUBJECTS["B"]
    assert off_a.abs().max() < a.offset_max and off_b.abs().max() < b.offset_max
    assert off_a.abs().max() > 0.002 and 0.015 < off_b.max() < 0.03
    belly = lambda t: t.soft_regions[:, SOFT_REGIONS.index("belly")] > 0.5  # noqa: E731
    assert off_b[belly(tut_b)].mean() > off_a[belly(tut)].mean() + 0.008
    # Smooth along the surface: slopes well below 1 (mm of offset per mm along the skin).
    for t, off in ((tut, off_a), (tut_b, off_b)):
        e = _edges(t)
        slope = (off[e[:, 0]] - off[e[:, 1]]).abs().numpy() / _edge_lengths(t)
        assert slope.max() < 0.25
    # The same field at every size: bumps are placed in space, not on vertices.
    tiny_b = build_template("B", "tiny")
    near = cKDTree(tut_b.verts.numpy()).query(tiny_b.verts.numpy())[1]
    assert (personal_offsets(tiny_b) - off_b[near]).abs().mean() < 0.003
