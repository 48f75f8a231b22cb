"""The dataset cache: manifest, determinism, refusal of damaged or stale data, splits,
regenerated scans, and the command line."""

from __future__ import annotations

import json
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
