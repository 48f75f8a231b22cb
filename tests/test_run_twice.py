"""Every command, run twice in a row, succeeds or declines in one line the second time and
leaves the first run's outputs as they were: byte for byte where the command makes them
again, untouched where it declines; files that are replaced are replaced whole (no
temporary file is left). Fast mode, the tiny dataset in a temporary data root, the tiny
config; the two commands that need the tutorial dataset (the shipped models) use it where
it is."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import imageio.v2 as imageio
import nbformat
import pytest
import torch
import trimesh

from data_synth.__main__ import main as data_cli
from data_synth.dataset import Dataset
from minimal_autoavatar import pretrained
from minimal_autoavatar.cli import main as cli
from minimal_autoavatar.course.cli import main as course_cli
from minimal_autoavatar.evaluate import evaluate
from minimal_autoavatar.train import load_model

FIXTURE = Path(__file__).parent / "fixtures" / "exercise_fixture.ipynb"


def _files(folder: Path) -> dict[str, tuple[str, int, int]]:
    """{relative path: (sha256, mtime in ns, inode)} of every file under ``folder``: a file
    replaced by a rename (whole) has another inode, one rewritten in place the same."""
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            st = p.stat()
            out[str(p.relative_to(folder))] = (
                hashlib.sha256(p.read_bytes()).hexdigest(), st.st_mtime_ns, st.st_ino
            )  # fmt: skip
    return out


def _bytes(files: dict) -> dict[str, str]:
    return {k: sha for k, (sha, *_) in files.items()}


def _replaced(before: dict, after: dict) -> bool:
    """Every file of ``before`` is now another file (renamed into place), with the same name."""
    return set(before) <= set(after) and all(after[k][2] != before[k][2] for k in before)


def _no_temporary_files(folder: Path) -> None:
    left = [p for p in folder.rglob("*") if ".tmp" in p.name]
    assert not left, f"temporary files left behind: {left}"


def _twice(run, capsys) -> tuple[str, str]:
    """Run ``run()`` twice; both must return 0; the stdout of each."""
    assert run() == 0
    first = capsys.readouterr().out
    assert run() == 0
    return first, capsys.readouterr().out


@pytest.fixture(autouse=True)
def _fast(monkeypatch):
    monkeypatch.setenv("AUTOAVATAR_FAST", "1")


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    """A data root of its own, with the tiny dataset built into it."""
    root = tmp_path_factory.mktemp("data")
    assert data_cli(["build", "--preset", "tiny", "--root", str(root)]) == 0
    return root


@pytest.fixture(scope="module")
def run_dir(root, tmp_path_factory):
    """The tiny config trained to its end by the command line (seconds)."""
    out = tmp_path_factory.mktemp("run")
    assert cli(["train", "--config", "tiny", "--out", str(out), "--data-root", str(root)]) == 0
    return out


def test_data_build_twice_writes_the_same_bytes(root, capsys):
    argv = ["build", "--preset", "tiny", "--root", str(root)]
    before = _files(root)
    assert data_cli(argv) == 0  # asked to build: builds again
    again = _files(root)
    assert _bytes(again) == _bytes(before) and "8 sequences" in capsys.readouterr().out
    assert _replaced(before, again)  # every file renamed into place, none half-written
    _no_temporary_files(root)
    assert data_cli([*argv, "--if-needed"]) == 0  # declines, touches nothing
    out = capsys.readouterr().out.strip()
    assert out == f"tiny: up to date at {root / 'tiny'} (manifest verified)"
    assert _files(root) == again


def test_info_and_stats_twice_say_the_same(root, capsys):
    before = _files(root)
    for argv in (["info"], ["stats", "--preset", "tiny", "--frames", "1"]):
        first, second = _twice(lambda a=argv: data_cli(["--root", str(root), *a]), capsys)
        assert first == second and first, argv
    assert _files(root) == before  # they only read


def test_data_export_twice_writes_the_same_files(root, tmp_path, capsys):
    argv = ["export", "--root", str(root), "--preset", "tiny", "--frame", "3"]
    assert data_cli([*argv, "--out", str(tmp_path)]) == 0
    first, before = capsys.readouterr().out, _files(tmp_path)
    assert data_cli([*argv, "--out", str(tmp_path)]) == 0
    assert capsys.readouterr().out == first
    assert _bytes(_files(tmp_path)) == _bytes(before) and len(before) >= 6


def test_train_twice_declines_in_one_line_and_touches_nothing(root, run_dir, capsys):
    before = _files(run_dir)
    capsys.readouterr()
    argv = ["train", "--config", "tiny", "--out", str(run_dir), "--data-root", str(root)]
    assert cli(argv) == 0
    (line,) = capsys.readouterr().out.strip().splitlines()
    assert str(run_dir / "checkpoint.pt") in line and "finished all 2 stages" in line
    assert "--restart" in line
    assert _files(run_dir) == before  # checkpoint, logs and config: not even rewritten


def test_a_finished_run_from_before_a_new_config_field_still_declines(
    root, run_dir, tmp_path, capsys
):
    """A field added to StageConfig since (here ``history_noise``), at its default, is the same
    config: the run is not refused as another one (which would force a retraining)."""
    shutil.copytree(run_dir, tmp_path / "run")
    path = tmp_path / "run" / "checkpoint.pt"
    state = torch.load(path, weights_only=True)
    for stage in state["config"]["stages"]:
        del stage["history_noise"]
    torch.save(state, path)
    before = _files(tmp_path / "run")
    capsys.readouterr()
    argv = ["train", "--config", "tiny", "--out", str(tmp_path / "run"), "--data-root", str(root)]
    assert cli(argv) == 0
    assert "finished all 2 stages" in capsys.readouterr().out
    assert _files(tmp_path / "run") == before


def test_export_model_twice_declines_and_force_replaces_whole_files(
    root, run_dir, tmp_path, capsys, monkeypatch
):
    # the shipped models' evaluation needs the tutorial clips; on the tiny ones, a small one
    report = dict(steps=(1, 2), resolution=32, every=5, max_rollouts=1)
    monkeypatch.setattr(pretrained, "REPORT", report)
    check = dict(splits=("extrapolation",), steps=(1,), resolution=32, max_rollouts=1, every=5)
    monkeypatch.setattr(pretrained, "CHECK", check)
    target, cache = tmp_path / "models" / "tiny.pt", tmp_path / "cache"
    argv = ["export-model", str(run_dir / "checkpoint.pt"), "--out", str(target)]
    argv += ["--data-root", str(root), "--cache", str(cache)]
    assert cli(argv) == 0
    first = _files(target.parent)
    assert sorted(first) == ["tiny.json", "tiny.pt", "tiny_log.csv"]
    # the export's evaluation is in the cache: the table's evaluation of the shipped file
    # (what make evaluate does) reads it, computes nothing, and gives the recorded rows
    records = _files(cache)
    assert records and not any(".tmp" in name for name in records)
    ds = Dataset("tiny", root)
    shipped, info = load_model(target, ds)
    table = evaluate([shipped], ds, info["config"]["subject"], cache=cache, **report)
    assert all(wall == 0 for wall, _ in table.seconds.values()), table.seconds
    assert repr(table.steps) == repr(info["metadata"]["metrics"]["rows"])
    assert _files(cache) == records
    capsys.readouterr()
    assert cli(argv) == 0
    (line,) = capsys.readouterr().out.strip().splitlines()
    assert f"{target} is already the export of" in line and "--force" in line
    assert _files(target.parent) == first  # untouched

    assert cli([*argv, "--force"]) == 0
    forced = _files(target.parent)
    _no_temporary_files(target.parent)
    assert _replaced(first, forced)  # each file written beside and renamed into place ...
    assert forced["tiny_log.csv"][0] == first["tiny_log.csv"][0]  # ... the same log
    meta = json.loads((target.parent / "tiny.json").read_text())["metadata"]
    assert meta["metrics"]["rows"] and meta["check"]["scan_mm"] > 0
    assert cli(argv) == 0  # and the forced export is again recognised as this checkpoint's
    assert "already the export of" in capsys.readouterr().out

    # a retrained checkpoint (other weights) is exported, not declined
    (run_dir.parent / "other").mkdir(exist_ok=True)
    other = run_dir.parent / "other" / "checkpoint.pt"
    state = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    name = next(iter(state["model"]))
    state["model"][name] = state["model"][name] + 1
    torch.save(state, other)
    assert cli(["export-model", str(other), "--out", str(target), "--data-root", str(root)]) == 0
    assert "wrote" in capsys.readouterr().out
    assert _files(target.parent)["tiny.pt"][0] != forced["tiny.pt"][0]


def test_rollout_twice_writes_the_same_meshes(root, run_dir, tmp_path, capsys):
    argv = ["rollout", "--checkpoint", str(run_dir / "checkpoint.pt"), "--motion",
            "one_leg_jump", "--start", "10", "--frames", "3", "--resolution", "32",
            "--out", str(tmp_path), "--data-root", str(root)]  # fmt: skip
    assert cli(argv) == 0
    first = _files(tmp_path)
    frames = ["frame_0010.ply", "frame_0011.ply", "frame_0012.ply"]
    assert sorted(first) == [*frames, "rollout.gif", "rollout_error.png"]
    assert cli(argv) == 0
    assert _bytes(_files(tmp_path)) == _bytes(first)
    # a shorter rollout into the same folder leaves no frame of the longer one behind
    assert cli([*argv[:7], "--frames", "2", *argv[9:]]) == 0
    assert sorted(_files(tmp_path)) == [*frames[:2], "rollout.gif", "rollout_error.png"]


def _check_demo(out: str, folder: Path) -> None:
    """What one run of the demo printed and wrote (in fast mode)."""
    for step in ("[1/4] dataset", "[2/4]", "[3/4] rollout", "[4/4] metrics", "true surface"):
        assert step in out, step
    plys = sorted(folder.glob("frame_*.ply"))
    assert len(plys) == 8 and len(trimesh.load(plys[0]).faces) > 100
    frames = imageio.mimread(folder / "rollout.gif")
    assert len(frames) == 8 and frames[0].shape[0] > frames[0].shape[1] / 2  # two tall panels
    assert (folder / "rollout_error.png").stat().st_size > 5000
    line = next(x for x in out.splitlines() if "mean distance to the true surface over" in x)
    assert "Hold" in line and "Template" in line and line.count(" mm") == 3, line
    done = out.strip().splitlines()[-3]  # the time of each step
    assert done.startswith("done in") and all(f"{x} " in done for x in ("dataset", "rollout")), done
    last = out.strip().splitlines()[-2:]  # where the files are, and what to open next
    assert "rollout.gif" in last[0] and "rollout_error.png" in last[0], last
    assert "00_the_jiggling_body_dataset.ipynb" in last[1] and "make lab" in last[1], last


def test_demo_twice_writes_the_same_rollout(root, tmp_path, capsys, monkeypatch):
    """The README's main command, in fast mode (the tiny dataset and a model trained on the
    spot; `make demo` uses the shipped model): every stage runs and writes its files, and a
    second run prints and writes the same."""
    monkeypatch.setenv("AUTOAVATAR_FAST", "1")
    argv = ["demo", "--out", str(tmp_path), "--data-root", str(root)]
    assert cli(argv) == 0
    first, meshes = capsys.readouterr().out, _files(tmp_path / "rollout")
    _check_demo(first, tmp_path / "rollout")
    assert cli(argv) == 0
    second = capsys.readouterr().out
    assert "[4/4] metrics" in second and len(meshes) == 8 + 2  # the meshes, the GIF, the plot
    # the tiny model is trained again from scratch with the same seed: every number printed
    # and every mesh written are the same (its checkpoint differs only in the timings)
    assert [x for x in first.splitlines() if "done in" not in x] == [
        x for x in second.splitlines() if "done in" not in x
    ]
    assert _bytes(_files(tmp_path / "rollout")) == _bytes(meshes)


def test_evaluate_twice_writes_the_same_tables(tmp_path, capsys):
    """`python -m minimal_autoavatar evaluate` on three shipped models (one of each kind of
    prediction: heights, a mesh; one rollout per split, coarse meshes; the others cost root
    finding or a code fit and are evaluated in tests/test_pretrained.py): every predictor in
    Table 1 (a) and (b), their CSV files and the plot; a second run reads every rollout from
    the cache and writes the same bytes."""
    argv = ["evaluate", "--out", str(tmp_path), "--max-rollouts", "1", "--resolution", "32"]
    argv += ["--steps", "1", "2", "--models", "tutorial", "tutorial_softsmpl", "tutorial_pose"]
    assert cli(argv) == 0
    out = capsys.readouterr().out
    assert out.startswith("evaluating tutorial, tutorial_softsmpl, tutorial_pose, Template")
    names = ("Template", "Hold", "SoftSMPL", "Pose", "Ours")
    for name in names:
        assert f"| {name} |" in out, name
    assert "| SNARF |" not in out
    first = _files(tmp_path)
    tables = [n for n in sorted(first) if not n.startswith("cache/")]
    assert tables == ["dynamics.csv", "evaluation.md", "rollout_errors.png", "steps.csv",
                      "table1a.csv", "table1b.csv"]  # fmt: skip
    md = (tmp_path / "evaluation.md").read_text()
    assert "**(a) mean scan-to-prediction distance" in md and "**(b) mean squared error" in md
    # a row per table and split, and one per split in the dynamics table
    assert md.count("| Ours |") == 2 * 2 + 2 and md.count("| Ours | interpolation |") == 1
    n = len(names)
    assert len((tmp_path / "steps.csv").read_text().splitlines()) == 1 + n * 2 * 2  # k = 1, 2
    for name in ("table1a.csv", "table1b.csv"):  # a row per predictor and split
        assert len((tmp_path / name).read_text().splitlines()) == 1 + n * 2
    assert any(n.startswith("cache/") for n in first)  # the rollouts, read by the second run
    assert cli(argv) == 0
    again = capsys.readouterr().out
    assert "rollouts already evaluated are read from" in again
    assert "rollout 0 / 0" in again and "volume (reference) 0 / 0" in again  # nothing recomputed
    _no_temporary_files(tmp_path)
    assert _bytes(_files(tmp_path)) == _bytes(first)


def test_course_commands_twice(tmp_path, capsys):
    out = tmp_path / "learner"
    assert course_cli(["build-learner", "--out", str(out), str(FIXTURE)]) == 0
    first = _files(out)
    assert course_cli(["build-learner", "--out", str(out), str(FIXTURE)]) == 0
    assert _bytes(_files(out)) == _bytes(first)  # the same bytes (no random cell id)
    assert capsys.readouterr().out == f"wrote {out / FIXTURE.name}\n" * 2

    first, second = _twice(lambda: course_cli(["check-learner", str(out)]), capsys)
    assert first == second == "learner notebooks: 1 run, 0 problems\n"

    nb = nbformat.read(FIXTURE, as_version=4)
    nb.cells[-1].outputs = [nbformat.v4.new_output("stream", text="4\n")]
    nb.cells[-1].execution_count = 3
    src = tmp_path / "fx.ipynb"
    nbformat.write(nb, src)
    assert course_cli(["strip", str(src)]) == 0
    assert capsys.readouterr().out == f"stripped {src}\n"
    stripped = src.read_bytes()
    assert course_cli(["strip", str(src)]) == 0  # nothing left to strip: says nothing
    assert capsys.readouterr().out == "" and src.read_bytes() == stripped
    shutil.rmtree(out)
