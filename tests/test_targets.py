"""The method's training targets: the signed heights of the fitted template on the raw scans,
computed from what the world gives, cached beside the dataset and verified."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from data_synth import dataset as D
from minimal_autoavatar import targets as TG
from minimal_autoavatar.evaluate import true_heights
from minimal_autoavatar.observer import H_MAX, H_MIN, signed_heights_from_mesh


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    D.build("tiny", root, quiet=True)
    TG.build(D.Dataset("tiny", root), quiet=True)
    return root


def _copy(root, tmp_path):
    for name in ("tiny", "tiny.heights"):
        shutil.copytree(root / name, tmp_path / name)
    return D.Dataset("tiny", tmp_path)


def test_heights_are_the_observer_search_on_the_regenerated_scan(root):
    ds = D.Dataset("tiny", root)
    h = TG.ScanHeights(ds)("A", "jumping_jacks")
    n, v = ds.config.n_frames, ds.template("A").num_verts
    assert h.shape == (n, v) and h.dtype == torch.float32
    assert h.min() >= H_MIN - 1e-6 and h.max() <= H_MAX + 1e-6
    assert (h > H_MIN + 1e-4).float().mean() > 0.6  # most rays find the scan
    frame = 21
    scan = ds.scan("A", "jumping_jacks", frame)
    verts, normals = ds.fitted_body("A", "jumping_jacks")
    want = signed_heights_from_mesh(scan.points, scan.faces, verts[frame], normals[frame])
    assert torch.equal(h[frame], want)


def test_heights_on_the_scan_are_the_true_surfaces_up_to_the_scan_noise(root):
    # against the synthetic ground truth: the same search on the true surface
    ds = D.Dataset("tiny", root)
    frames = [6, 18, 30]
    h_scan = TG.scan_heights(ds, "B", "jumping_jacks")[frames]
    h_true = true_heights(ds, "B", "jumping_jacks", frames)
    found = (h_scan > H_MIN + 1e-6) & (h_true > H_MIN + 1e-6)
    err = (h_scan - h_true).abs()[found]
    assert float(err.median()) < 0.003  # a few mm of depth noise at 2.5 m
    assert float(h_true[found].abs().mean()) > 2 * float(err.median())  # not trivially 0


def test_manifest_records_data_code_and_settings(root):
    ds = D.Dataset("tiny", root)
    manifest = json.loads((TG.folder(ds) / "manifest.json").read_text())
    assert TG.folder(ds) == root / "tiny.heights"
    assert manifest["version"] == TG.version()
    assert manifest["settings"] == {"h_min": H_MIN, "h_max": H_MAX}
    c = ds.config
    assert set(manifest["files"]) == {f"{s}/{m}.npy" for s in c.subjects for m in c.motions}
    for s in c.subjects:
        for m in c.motions:
            assert manifest["files"][f"{s}/{m}.npy"]["data"] == TG.data_hash(ds, s, m)
    assert len({f["data"] for f in manifest["files"].values()}) == len(manifest["files"])
    assert TG.check(ds) == ([], {})


def test_heights_name_the_bytes_of_the_data(root, tmp_path):
    """Heights belong to the bytes of the scans they were computed from (another processor's
    build differs in its last bits; its heights are its own), a trained model to the
    dataset's configuration (`Dataset.manifest_hash`)."""
    ds = _copy(root, tmp_path)
    h, config_hash = TG.data_hash(ds, "A", "jumping_jacks"), ds.manifest_hash
    other = TG.data_hash(ds, "B", "jumping_jacks")
    path = ds.folder / "manifest.json"
    manifest = json.loads(path.read_text())
    rel = D.sequence_files("A", "jumping_jacks")[1]
    manifest["files"][rel]["sha256"] = "f" * 64  # the same data built elsewhere
    path.write_text(json.dumps(manifest))
    assert TG.data_hash(ds, "A", "jumping_jacks") != h
    assert TG.data_hash(ds, "B", "jumping_jacks") == other  # each sequence its own
    assert D.manifest_hash("tiny", ds.root) == config_hash
    problems, broken = TG.check(ds)
    assert not problems and list(broken) == ["A/jumping_jacks.npy"]
    assert "computed on other data" in broken["A/jumping_jacks.npy"]


def test_a_verified_cache_is_not_rebuilt(root, monkeypatch):
    monkeypatch.setattr(TG, "build", lambda *a, **k: pytest.fail("rebuilt a verified cache"))
    TG.ScanHeights(D.Dataset("tiny", root))


@pytest.mark.parametrize("damage", ["truncate", "flip", "delete"])
def test_a_broken_file_is_named_and_only_it_recomputed(root, tmp_path, capsys, damage):
    ds = _copy(root, tmp_path)
    folder = TG.folder(ds)
    broken = folder / "B" / "one_leg_jump.npy"
    before = {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in folder.rglob("*.npy")}
    data = broken.read_bytes()
    if damage == "truncate":
        broken.write_bytes(data[:-8])
    elif damage == "flip":
        broken.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))
    else:
        broken.unlink()
    with pytest.raises(D.DatasetError, match="B/one_leg_jump.npy.*python -m minimal_autoavatar"):
        TG.ScanHeights(ds, build_if_needed=False)
    heights = TG.ScanHeights(ds)
    assert "Recomputing B/one_leg_jump.npy only" in capsys.readouterr().out
    assert TG.check(ds) == ([], {})
    for p, (data, mtime) in before.items():
        assert p.read_bytes() == data
        if p != broken:
            assert p.stat().st_mtime_ns == mtime
    assert np.array_equal(heights("B", "one_leg_jump").numpy(), np.load(broken))


def test_a_dataset_opened_for_some_sequences_computes_only_theirs(root, tmp_path, capsys):
    """The heights of a `Dataset` opened for some sequences (the demo's) are computed for
    those alone; opened later for every sequence, the others are computed and these kept."""
    for name in ("tiny",):
        shutil.copytree(root / name, tmp_path / name)
    part = [("B", "one_leg_jump")]
    ds = D.Dataset("tiny", tmp_path, sequences=part)
    h = TG.scan_heights(ds, "B", "one_leg_jump")
    assert "Computing the signed heights of 'tiny'" in capsys.readouterr().out
    files = json.loads((TG.folder(ds) / "manifest.json").read_text())["files"]
    assert list(files) == ["B/one_leg_jump.npy"]
    kept = (TG.folder(ds) / "B" / "one_leg_jump.npy").stat().st_mtime_ns
    whole = D.Dataset("tiny", tmp_path)
    problems, broken = TG.check(whole)
    assert not problems and len(broken) == len(whole.sequences) - 1
    assert all(p.endswith("is not computed yet") for p in broken.values())
    TG.ScanHeights(whole)
    out = capsys.readouterr().out
    n = len(whole.sequences) - 1
    assert f"Computing the signed heights of {n} sequence(s) of 'tiny' not computed yet" in out
    assert "Recomputing" not in out and TG.check(whole) == ([], {})
    assert (TG.folder(ds) / "B" / "one_leg_jump.npy").stat().st_mtime_ns == kept
    assert torch.equal(TG.ScanHeights(whole)("B", "one_leg_jump"), h)
    assert (TG.folder(ds) / "manifest.json").read_text() == (
        TG.folder(D.Dataset("tiny", root)) / "manifest.json"
    ).read_text()  # as if computed in one go


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("version", "0" * 16, "another version of the observer code"),
        ("format_version", 1, "format version 1"),
        ("settings", {"h_min": -0.03, "h_max": 0.08}, "another search range"),
    ],
)
def test_stale_heights_are_recomputed(root, tmp_path, capsys, monkeypatch, field, value, match):
    ds = _copy(root, tmp_path)
    path = TG.folder(ds) / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest[field] = value
    path.write_text(json.dumps(manifest))
    problems, broken = TG.check(ds)
    assert any(match in p for p in problems) and not broken
    calls = []
    monkeypatch.setattr(TG, "build", lambda dataset, **k: calls.append(k))
    TG.ScanHeights(ds)
    assert calls == [{}]  # every sequence (a rebuild itself: the broken-file tests)
    assert "Computing the signed heights of 'tiny'" in capsys.readouterr().out


def test_the_version_changes_with_the_observer_code(tmp_path, monkeypatch):
    from pathlib import Path

    here = Path(TG.__file__).parent
    for name in ("targets.py", "observer.py"):
        shutil.copy(here / name, tmp_path / name)
    monkeypatch.setattr(TG, "__file__", str(tmp_path / "targets.py"))
    same = TG.version()
    (tmp_path / "observer.py").write_text((here / "observer.py").read_text() + "# edited\n")
    changed = TG.version()
    monkeypatch.undo()
    assert same == TG.version() and changed != same


def test_unknown_names_are_explained(root):
    heights = TG.ScanHeights(D.Dataset("tiny", root))
    with pytest.raises(ValueError, match="motions"):
        heights("A", "moonwalk")
