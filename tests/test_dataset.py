"""The dataset cache: manifest, determinism, refusal of damaged or stale data, splits,
regenerated scans, and the command line."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil

import numpy as np
import pytest
import torch
import trimesh

from data_synth import dataset as D
from data_synth.__main__ import main as cli
from data_synth.scanner import sample_scan_surface, scan_mesh


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    D.build("tiny", root, quiet=True)
    return root


def test_manifest_records_everything(built):
    manifest = json.loads((built / "tiny" / "manifest.json").read_text())
    cfg = D.get_config("tiny")
    assert manifest["format_version"] == D.FORMAT_VERSION
    assert manifest["config"] == cfg.to_json() and manifest["seed"] == cfg.seed
    assert manifest["generator"] == D.generator_version()
    assert len(manifest["files"]) == len(cfg.subjects) * len(cfg.motions)
    assert D.verify("tiny", built) == []


def test_same_seed_gives_byte_identical_files(built, tmp_path):
    manifest = json.loads((built / "tiny" / "manifest.json").read_text())
    cfg = D.get_config("tiny")
    D._write_npz(tmp_path / "again.npz", D.generate_sequence(cfg, "B", "jumping_jacks"))
    assert D._sha256(tmp_path / "again.npz") == manifest["files"]["B/jumping_jacks.npz"]["sha256"]


def _copy(built, tmp_path):
    shutil.copytree(built / "tiny", tmp_path / "tiny")
    return tmp_path


def test_truncated_modified_and_missing_files_are_refused(built, tmp_path):
    root = _copy(built, tmp_path)
    f = root / "tiny" / "A" / "jumping_jacks.npz"
    data = f.read_bytes()
    f.write_bytes(data[:-100])
    assert any("truncated" in p for p in D.verify("tiny", root))
    f.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))
    assert any("sha256" in p for p in D.verify("tiny", root))
    f.unlink()
    assert any("missing" in p for p in D.verify("tiny", root))
    with pytest.raises(D.DatasetError, match=r"python -m data_synth build --preset tiny"):
        D.Dataset("tiny", root, build_if_needed=False)


@pytest.mark.parametrize(
    ("key", "value", "match"),
    [
        ("format_version", 0, "format version"),
        ("generator", "0" * 16, "another version of data_synth"),
        ("config", {"preset": "tiny"}, "another configuration"),
    ],
)
def test_stale_data_is_refused(built, tmp_path, key, value, match):
    root = _copy(built, tmp_path)
    path = root / "tiny" / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest[key] = value
    path.write_text(json.dumps(manifest))
    assert any(match in p for p in D.verify("tiny", root))


def test_interrupted_build_leaves_no_manifest(built, tmp_path, monkeypatch):
    root = _copy(built, tmp_path)

    def boom(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(D, "_write_sequence", boom)
    with pytest.raises(KeyboardInterrupt):
        D.build("tiny", root, quiet=True)
    assert D.verify("tiny", root) == [f"no dataset at {root / 'tiny'} (no manifest.json)"]


def test_missing_dataset_is_built_on_first_use(built, tmp_path, capsys):
    root = _copy(built, tmp_path)
    (root / "tiny" / "B" / "chicken_wings.npz").unlink()
    ds = D.Dataset("tiny", root)
    assert "building it now" in capsys.readouterr().out
    assert D.verify("tiny", root) == [] and ds.sequence("B", "chicken_wings").n_frames == 36


def test_splits_follow_the_paper():
    for preset in D.PRESETS:
        cfg = D.get_config(preset)
        sp = D.splits(cfg)
        extrap = dict(cfg.extrapolation_motion)
        for clip in sp["train"]:
            assert clip.motion != extrap[clip.subject]
        for clip in sp["interpolation"]:
            assert clip.motion in cfg.interpolation_motions
            assert (clip.start, clip.stop) == (cfg.n_frames // 2, cfg.n_frames)
        assert {c.subject for c in sp["extrapolation"]} == set(cfg.subjects)
        # every frame of every sequence is in exactly one split
        frames = {(s, m): np.zeros(cfg.n_frames, int) for s in cfg.subjects for m in cfg.motions}
        for clips in sp.values():
            for c in clips:
                frames[c.subject, c.motion][c.start : c.stop] += 1
        assert all((f == 1).all() for f in frames.values())
    tut = D.get_config("tutorial")
    assert dict(tut.extrapolation_motion) == {"A": "one_leg_jump", "B": "one_leg_loose"}


def test_sequence_contents(built):
    ds = D.Dataset("tiny", built)
    seq = ds.sequence("A", "jumping_jacks")
    n, v = ds.config.n_frames, ds.template("A").num_verts
    assert seq.fit_quats.shape == (n, 24, 4) and seq.gt_heights.shape == (n, v)
    assert seq.scan_points.shape == (n, ds.config.n_surface_samples, 3)
    assert torch.allclose(seq.scan_normals.norm(dim=-1), torch.ones(()), atol=2e-3)
    # models see fitted poses, which differ from the true ones by a few degrees
    dot = (seq.fit_quats * seq.true_quats).sum(-1).abs().clamp(max=1)
    err_deg = torch.rad2deg(2 * torch.acos(dot))
    assert 0.5 < err_deg.mean() < 8.0
    h = seq.gt_heights
    assert h.min() >= D.H_MIN - 1e-6 and h.max() <= D.H_MAX + 1e-6
    assert (h > D.H_MIN + 1e-4).float().mean() > 0.6  # most rays find the scan
    true = ds.true_surface("A", "jumping_jacks")
    assert true.shape == (n, v, 3) and torch.isfinite(true).all()


def test_regenerated_scan_is_the_one_the_build_sampled(built):
    ds = D.Dataset("tiny", built)
    frame = 17
    scan = ds.scan("B", "running_on_spot", frame)
    assert np.array_equal(scan.points, ds.scan("B", "running_on_spot", frame).points)
    # the build drew the stored surface samples from this very scan, with the same rng
    rng = D._frame_rngs(ds.config, "B", "running_on_spot")[frame]
    true = ds.true_surface("B", "running_on_spot")[frame].numpy()
    rescan = scan_mesh(true, ds.template("B").faces.numpy(), ds.config.scanner, rng)
    assert np.array_equal(rescan.points, scan.points)
    points, _ = sample_scan_surface(rescan, ds.config.n_surface_samples, rng)
    stored = ds.sequence("B", "running_on_spot").scan_points[frame].numpy()
    assert np.array_equal(points, stored)
    with pytest.raises(ValueError, match="frame must be in"):
        ds.scan("B", "running_on_spot", ds.config.n_frames)


def test_unknown_names_are_explained(built):
    ds = D.Dataset("tiny", built)
    with pytest.raises(ValueError, match="subjects"):
        ds.sequence("Z", "jumping_jacks")
    with pytest.raises(ValueError, match="preset must be one of"):
        D.get_config("huge")


def test_cli_info_and_export(built, tmp_path, capsys):
    assert cli(["--root", str(built), "info"]) == 0
    out = capsys.readouterr().out
    assert "tiny" in out and ", ok" in out and "not built" in out
    args = ["export", "--root", str(built), "--preset", "tiny", "--subject", "A"]
    assert cli([*args, "--motion", "jumping_jacks", "--frame", "5", "--out", str(tmp_path)]) == 0
    scan = trimesh.load(tmp_path / "A_jumping_jacks_0005_scan.ply", process=False)
    true = trimesh.load(tmp_path / "A_jumping_jacks_0005_true.obj", process=False)
    assert len(scan.vertices) > 500
    assert len(true.faces) == D.Dataset("tiny", built).template("A").num_faces


def test_build_if_needed_skips_a_verified_dataset(built, capsys, monkeypatch):
    calls = []
    monkeypatch.setattr(D, "build", lambda *a, **k: calls.append(a))
    assert cli(["--root", str(built), "build", "--preset", "tiny", "--if-needed"]) == 0
    assert calls == [] and "up to date" in capsys.readouterr().out
    assert cli(["--root", str(built), "build", "--preset", "tiny"]) == 0  # asked: builds
    assert len(calls) == 1


def test_manifest_hash_names_the_data_not_the_code(built, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(built / "tiny", copy / "tiny")
    h = D.manifest_hash("tiny", copy)
    assert h == D.manifest_hash("tiny", built) and len(h) == 16
    path = copy / "tiny" / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest["generator"] = "0" * 16  # other code that wrote the same bytes
    path.write_text(json.dumps(manifest))
    assert D.manifest_hash("tiny", copy) == h
    first = sorted(manifest["files"])[0]
    manifest["files"][first]["sha256"] = "f" * 64  # other bytes
    path.write_text(json.dumps(manifest))
    assert D.manifest_hash("tiny", copy) != h


# ------------------------------------------- the generator's speed-ups change no byte
# The sha256 of the tiny preset's files as the generator wrote them before it was made
# faster. A trained model is tied to its dataset's bytes (`manifest_hash`): a change of
# data_synth that moves one bit of the data must fail here, not in a retrained model.
TINY_SHA256 = {
    "A/chicken_wings.npz": "4464ea3a7b224fb14de3eb47d1b204b2303386ee994eb6a630c7493800f57964",
    "A/jumping_jacks.npz": "abaf6a0988d4ca6816f8f990f964a6f6e81bbb89c753012abc080f45503a690f",
    "A/one_leg_jump.npz": "da64781bbb3c141f1221bdf9f5fd6e929138705faacbbbf9e0c9a5ae659a65a5",
    "A/running_on_spot.npz": "523ae2aec5759f190a3a25f0c922bce31ec83af1ca0222cf4e6d375da5467614",
    "B/chicken_wings.npz": "2f7d3febb6aabcd7288921a3e4b20635a6cb60262fcc9744e89aa558e0e80fca",
    "B/jumping_jacks.npz": "4b3ddf439f6f5ab622b249192a860e916e697b069ba05024010f8d143e538d09",
    "B/one_leg_jump.npz": "a77f740a6ea63629b9e55c05e6cf841f4ae74ea8d115ce45482026235b1bb741",
    "B/running_on_spot.npz": "63a3ea77293244f9ea734c1a3c13e9ad69429c89380c357641b93827a8fffd62",
}


def test_tiny_files_keep_their_bytes(built):
    manifest = json.loads((built / "tiny" / "manifest.json").read_text())
    assert {rel: f["sha256"] for rel, f in manifest["files"].items()} == TINY_SHA256


def test_worker_processes_write_the_same_bytes(tmp_path, monkeypatch):
    small = dataclasses.replace(
        D.get_config("tiny"), motions=("chicken_wings", "one_leg_jump"), n_frames=20
    )
    monkeypatch.setitem(D.PRESETS, "tiny", small)
    one = D.build("tiny", tmp_path / "one", quiet=True, workers=1)
    two = D.build("tiny", tmp_path / "two", quiet=True, workers=2)  # shares the templates
    files = [json.loads((f / "manifest.json").read_text())["files"] for f in (one, two)]
    assert files[0] == files[1] and len(files[0]) == 4


def test_workers_start_with_one_blas_thread(monkeypatch):
    # Read by BLAS when it loads, in a spawned worker before any initializer: they have to
    # be in the environment the worker starts with.
    monkeypatch.setenv("OMP_NUM_THREADS", "7")
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    with D._single_threaded_children():
        assert all(os.environ[k] == "1" for k in D._THREAD_VARS)
    assert os.environ["OMP_NUM_THREADS"] == "7" and "OPENBLAS_NUM_THREADS" not in os.environ


def test_a_sequence_can_be_given_its_template():
    from data_synth.body import build_template

    config = dataclasses.replace(D.get_config("tiny"), n_frames=20)
    given = D.generate_sequence(config, "A", "jumping_jacks", template=build_template("A", "tiny"))
    built_here = D.generate_sequence(config, "A", "jumping_jacks")
    assert given.keys() == built_here.keys()
    assert all(np.array_equal(given[k], built_here[k]) for k in given)
    with pytest.raises(ValueError, match="template is 'B'"):
        D.generate_sequence(config, "A", "jumping_jacks", template=build_template("B", "tiny"))


def _skyline_pack_reference(sizes):
    """`body._skyline_pack` as it was first written (pure Python)."""
    sky = [(0.0, 1.0, 0.0)]
    pos, turned = np.zeros_like(sizes), np.zeros(len(sizes), dtype=bool)
    for r, (w0, h0) in enumerate(sizes):
        best = None
        for turn, (w, h) in ((False, (w0, h0)), (True, (h0, w0))):
            for x, _, _ in sky:
                if x + w > 1.0 + 1e-12:
                    break
                y = max(sy for sx, sw, sy in sky if sx < x + w - 1e-12 and sx + sw > x + 1e-12)
                if best is None or (y + h, x) < (best[0], best[1]):
                    best = (y + h, x, y, w, turn)
        if best is None:
            return pos, turned, np.inf
        top, x, y, w, turn = best
        pos[r], turned[r] = (x, y), turn
        new = []
        for sx, sw, sy in sky:
            if sx < x:
                new.append((sx, min(sw, x - sx), sy))
            if sx + sw > x + w:
                start = max(sx, x + w)
                new.append((start, sx + sw - start, sy))
        new.append((x, w, top))
        sky = sorted(new)
    return pos, turned, max(sy for _, _, sy in sky)


def test_uv_packing_is_the_reference_one():
    from data_synth.body import _skyline_pack

    rng = np.random.default_rng(8)
    for trial in range(40):
        n = int(rng.integers(1, 60))
        sizes = rng.uniform(0.01, 0.3, (n, 2)) ** rng.uniform(0.5, 2.0)
        if trial % 4 == 0:  # equal sizes: ties everywhere
            sizes = np.full((n, 2), sizes[0, 0])
        want = _skyline_pack_reference(sizes)
        got = _skyline_pack(sizes)
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
        assert got[2] == want[2]
        # stopping early changes only heights above the limit, to inf
        limited = _skyline_pack(sizes, max_height=0.5)[2]
        assert limited == (want[2] if want[2] <= 0.5 else np.inf)


def test_forward_kinematics_rotates_exactly_as_quat_rotate():
    from data_synth.skeleton import _rotate
    from minimal_autoavatar.geometry import quat_normalize, quat_rotate

    gen = torch.Generator().manual_seed(0)
    for dtype in (torch.float32, torch.float64):
        q = quat_normalize(torch.randn(30, 7, 4, dtype=dtype, generator=gen))
        for v in (torch.randn(3, dtype=dtype, generator=gen), torch.randn(7, 3, dtype=dtype)):
            assert torch.equal(_rotate(q, v), quat_rotate(q, v))  # broadcast either way
            one = v.reshape(-1, 3)[0]
            assert torch.equal(_rotate(q[:, 2], one), quat_rotate(q[:, 2], one))


def test_build_uses_the_cores_it_may_run_on(monkeypatch):
    if not hasattr(os, "sched_getaffinity"):
        pytest.skip("no CPU affinity on this system")
    assert 1 <= D._usable_cores() == len(os.sched_getaffinity(0)) <= (os.cpu_count() or 1)
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {3})  # e.g. `taskset -c 3`
    assert D._usable_cores() == 1
