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
    assert len(manifest["files"]) == 2 * len(cfg.subjects) * len(cfg.motions)  # capture, oracle
    assert D.verify("tiny", built) == []


def test_same_seed_gives_byte_identical_files(built, tmp_path):
    manifest = json.loads((built / "tiny" / "manifest.json").read_text())
    cfg = D.get_config("tiny")
    arrays = D.generate_sequence(cfg, "B", "jumping_jacks")
    files = D.sequence_files("B", "jumping_jacks")
    for kind, rel in zip(("capture", "oracle"), files, strict=True):
        D._write_npz(tmp_path / "again.npz", arrays[kind])
        assert D._sha256(tmp_path / "again.npz") == manifest["files"][rel]["sha256"]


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
    (root / "tiny" / "manifest.json").unlink()
    ds = D.Dataset("tiny", root)
    assert "building it now" in capsys.readouterr().out
    assert D.verify("tiny", root) == [] and ds.sequence("B", "chicken_wings").n_frames == 36


@pytest.mark.parametrize("damage", ["truncate", "flip", "delete"])
def test_a_broken_file_is_named_and_only_its_sequence_rebuilt(
    built, tmp_path, capsys, monkeypatch, damage
):
    root = _copy(built, tmp_path)
    folder = root / "tiny"
    broken = folder / "B" / "chicken_wings.oracle.npz"
    before = {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in folder.rglob("*.npz")}
    data = broken.read_bytes()
    if damage == "truncate":
        broken.write_bytes(data[:-100])
    elif damage == "flip":
        broken.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))
    else:
        broken.unlink()
    calls, build = [], D.build
    monkeypatch.setattr(D, "build", lambda *a, **k: calls.append(k.get("only")) or build(*a, **k))
    D.Dataset("tiny", root)
    out = capsys.readouterr().out
    assert "B/chicken_wings.oracle.npz" in out and "rebuilding B/chicken_wings only" in out
    assert calls == [[("B", "chicken_wings")]]
    assert D.verify("tiny", root) == []
    for p, (data, mtime) in before.items():
        assert p.read_bytes() == data  # the same bytes again, the repaired ones included
        if p.parent.name != "B" or not p.name.startswith("chicken_wings"):
            assert p.stat().st_mtime_ns == mtime  # untouched


def test_a_dataset_built_in_parts_builds_only_what_is_asked_then_the_rest(
    built, tmp_path, capsys, monkeypatch
):
    """`Dataset(preset, sequences=...)` builds and checks those sequences only (what the demo
    reads); a later `Dataset(preset)` builds the others and keeps them: the same bytes as
    one build of the whole."""
    root = tmp_path
    calls, build = [], D.build
    monkeypatch.setattr(D, "build", lambda *a, **k: calls.append(k.get("only")) or build(*a, **k))
    part = [("B", "jumping_jacks"), ("A", "one_leg_jump")]
    ds = D.Dataset("tiny", root, sequences=part)
    assert calls == [part] and ds.sequences == sorted(part)  # the preset's order: A first
    assert "opened for A/one_leg_jump, B/jumping_jacks" in repr(ds)
    assert ds.sequence("B", "jumping_jacks").n_frames == 36
    with pytest.raises(ValueError, match="not among the sequences this Dataset was opened with"):
        ds.sequence("A", "jumping_jacks")  # in the preset, not in this object
    with pytest.raises(ValueError, match="motions"):
        D.Dataset("tiny", root, sequences=[("A", "moonwalk")])
    files = json.loads((root / "tiny" / "manifest.json").read_text())["files"]
    assert sorted(files) == sorted(f for job in part for f in D.sequence_files(*job))
    problems = D.verify("tiny", root)  # the whole preset: the rest is not built yet
    assert len(problems) == 2 * (len(D._jobs(D.get_config("tiny"))) - 2), problems
    assert all(p.endswith(" is not built yet") for p in problems)
    assert D.verify("tiny", root, sequences=part) == []
    assert cli(["--root", str(root), "info"]) == 0
    assert "sequence(s) not built yet (built when needed)" in capsys.readouterr().out
    kept = {f: (root / "tiny" / f).stat().st_mtime_ns for f in files}
    calls.clear()
    D.Dataset("tiny", root)
    assert "Building the 6 sequence(s) of 'tiny' not built yet" in capsys.readouterr().out
    assert len(calls) == 1 and len(calls[0]) == len(D._jobs(D.get_config("tiny"))) - 2
    assert D.verify("tiny", root) == []
    assert all((root / "tiny" / f).stat().st_mtime_ns == t for f, t in kept.items())
    whole = json.loads((built / "tiny" / "manifest.json").read_text())["files"]
    again = json.loads((root / "tiny" / "manifest.json").read_text())["files"]
    assert again == whole  # every file's bytes as in one build of the whole preset


def test_a_stale_manifest_keeps_nothing_when_part_is_rebuilt(built, tmp_path, capsys):
    """A build of some sequences over a stale dataset (another generator) starts a new
    manifest: the stale files are not carried over as if they were current."""
    root = _copy(built, tmp_path)
    path = root / "tiny" / "manifest.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), "generator": "0" * 16}))
    part = [("A", "jumping_jacks")]
    D.Dataset("tiny", root, sequences=part)
    assert "built by another version of data_synth" in capsys.readouterr().out
    files = json.loads(path.read_text())["files"]
    assert sorted(files) == sorted(D.sequence_files(*part[0]))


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
    assert seq.fit_quats.shape == (n, 24, 4) and seq.fit_trans.shape == (n, 3)
    assert seq.scan_points.shape == (n, ds.config.n_surface_samples, 3)
    assert torch.allclose(seq.scan_normals.norm(dim=-1), torch.ones(()), atol=2e-3)
    # what a capture gives holds nothing of the truth, and nothing of a method
    fields = {f.name for f in dataclasses.fields(D.Sequence)}
    assert fields == {"subject", "motion", "fit_quats", "fit_trans", "scan_points",
                      "scan_normals", "n_scan_points"}  # fmt: skip
    truth = ds.oracle("A", "jumping_jacks")
    assert truth.true_quats.shape == (n, 24, 4) and truth.dynamic_offsets.shape == (n, v)
    # models see fitted poses, which differ from the true ones by a few degrees
    dot = (seq.fit_quats * truth.true_quats).sum(-1).abs().clamp(max=1)
    err_deg = torch.rad2deg(2 * torch.acos(dot))
    assert 0.5 < err_deg.mean() < 8.0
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
    with pytest.raises(ValueError, match="motions"):
        ds.oracle("A", "moonwalk")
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


def test_manifest_hash_names_the_config_not_the_code_or_the_bytes(built, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(built / "tiny", copy / "tiny")
    h = D.manifest_hash("tiny", copy)
    assert h == D.manifest_hash("tiny", built) and len(h) == 16
    path = copy / "tiny" / "manifest.json"
    manifest = json.loads(path.read_text())

    def hash_with(**changes):
        path.write_text(json.dumps({**manifest, **changes}))
        return D.manifest_hash("tiny", copy)

    assert hash_with(generator="0" * 16) == h  # other code that wrote the same data
    first = sorted(manifest["files"])[0]
    files = {**manifest["files"], first: {**manifest["files"][first], "sha256": "f" * 64}}
    assert hash_with(files=files) == h  # other floats: another processor's build
    assert hash_with(config={**manifest["config"], "n_frames": 7}) != h
    assert hash_with(format_version=manifest["format_version"] + 1) != h


# ------------------------------------------- the generator's speed-ups change no byte
# The sha256 of the tiny preset's files as the generator wrote them before it was made
# faster (when the files were split into capture and oracle, every array was checked equal
# to the one-file format's). A trained model is tied to its dataset's configuration
# (`manifest_hash`), not its code: a change of data_synth that moves one bit of the data
# must fail here, not in a retrained model. The capture files (the ray-cast scans) built
# on an AMD EPYC with AVX2 differ in their bytes from those recorded on an earlier machine,
# so only the oracle files, the same on both, are kept here.
TINY_ORACLE_SHA256 = {
    "A/chicken_wings.oracle.npz": (
        "8a918faac98a2b944de1d81baceabf5e9b97cf206fc5d1e4afa9fe688c3ace0b"
    ),
    "A/jumping_jacks.oracle.npz": (
        "1c26bcaeb828102560ccb1bd88fbb7012eeb10d982eb9e6375e62c015406d69d"
    ),
    "A/one_leg_jump.oracle.npz": (
        "db572a0cfee79de3ada61115fe77ab658fbd8af11a22250520c31c5b96c62639"
    ),
    "A/running_on_spot.oracle.npz": (
        "2ccfcaa2f15a743a73a69e6804502901c0504706d348313f39d412baa6ac4cd5"
    ),
    "B/chicken_wings.oracle.npz": (
        "a1ad94b93f484c72e61bb5d2e953f66d1224798b7648f9ea31c2bfcbc0ec7e5d"
    ),
    "B/jumping_jacks.oracle.npz": (
        "bcacad9592089e424551771c0abec9dfad35a63654940b0369a12b5747eafe6c"
    ),
    "B/one_leg_jump.oracle.npz": (
        "edba6106540730ba0c4f1a82bc4aa3f0ee5027f2dc96f7f37b3abc9658a0ce04"
    ),
    "B/running_on_spot.oracle.npz": (
        "4fbf720e02d531a811e073e7894b4f05617c46fe3821b472291a54985c3027ea"
    ),
}


def test_tiny_oracle_files_keep_their_bytes(built):
    manifest = json.loads((built / "tiny" / "manifest.json").read_text())
    assert len(TINY_ORACLE_SHA256) == 8
    written = {rel: manifest["files"][rel]["sha256"] for rel in TINY_ORACLE_SHA256}
    assert written == TINY_ORACLE_SHA256


def test_worker_processes_write_the_same_bytes(tmp_path, monkeypatch):
    small = dataclasses.replace(
        D.get_config("tiny"), motions=("chicken_wings", "one_leg_jump"), n_frames=20
    )
    monkeypatch.setitem(D.PRESETS, "tiny", small)
    one = D.build("tiny", tmp_path / "one", quiet=True, workers=1)
    two = D.build("tiny", tmp_path / "two", quiet=True, workers=2)  # shares the templates
    files = [json.loads((f / "manifest.json").read_text())["files"] for f in (one, two)]
    assert files[0] == files[1] and len(files[0]) == 8  # 4 sequences, capture + oracle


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
    assert given.keys() == built_here.keys() == {"capture", "oracle"}
    for kind in given:
        assert given[kind].keys() == built_here[kind].keys()
        assert all(np.array_equal(given[kind][k], built_here[kind][k]) for k in given[kind])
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
    from geometry3d import quat_normalize, quat_rotate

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
