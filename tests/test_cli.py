"""Both command lines answer a user's mistake with one line on stderr and exit status 2, no
traceback: an unknown name (with the valid ones), a missing or foreign checkpoint, a
dataset that cannot be used, a path that cannot be written. ``--root`` is accepted by
every command of both."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch

from data_synth import dataset as D
from data_synth.__main__ import main as data_cli
from minimal_autoavatar import pretrained
from minimal_autoavatar import train as TR
from minimal_autoavatar.cli import main as cli

DATA = "python -m data_synth: error: "
METHOD = "python -m minimal_autoavatar: error: "


def _error(capsys, prog: str) -> str:
    """The one line of stderr, without the program's prefix (stdout may hold progress)."""
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(prog), err
    assert "Traceback" not in err
    return err[len(prog) :]


@pytest.fixture(scope="module")
def tiny_root():
    """The data root of the tiny dataset (built there on first use)."""
    return D.Dataset("tiny").root


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory, tiny_root):
    """A finished tiny run, and checkpoints that must be refused: of another config, of
    other data, unfinished, and not a checkpoint at all."""
    folder = tmp_path_factory.mktemp("tiny_cli")
    path = TR.train("tiny", out=folder / "run", progress=False)
    state = torch.load(path, weights_only=True)
    bad = {
        "config": {**state, "config": {**state["config"], "seed": 7}},
        "data": {**state, "dataset": {**state["dataset"], "manifest_hash": "0123456789abcdef"}},
        "unfinished": {**state, "stage": 0, "iteration": 4},
    }
    for name, s in bad.items():
        (folder / name).mkdir()
        torch.save(s, folder / name / "checkpoint.pt")
    (folder / "junk.pt").write_bytes(b"not a checkpoint")
    return folder


# ---------------------------------------------------------------------- data_synth


@pytest.mark.parametrize("where", ["before", "after"])
def test_every_data_command_takes_root_before_or_after_it(where, tiny_root, tmp_path, capsys):
    root = ["--root", str(tiny_root)]
    commands = [
        (["build", "--preset", "tiny", "--if-needed"], f"up to date at {tiny_root / 'tiny'}"),
        (["info"], f"data root: {tiny_root}"),
        (["stats", "--preset", "tiny", "--frames", "1"], f"at {tiny_root / 'tiny'})"),
        (["export", "--preset", "tiny", "--subject", "B", "--frame", "3", "--out", str(tmp_path)],
         f"wrote {tmp_path / 'B_jumping_jacks_0003_scan.ply'}"),
    ]  # fmt: skip
    for command, expected in commands:
        argv = root + command if where == "before" else command[:1] + root + command[1:]
        assert data_cli(argv) == 0, argv
        assert expected in capsys.readouterr().out, argv


def test_build_refuses_an_unknown_preset_and_an_unusable_root(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        data_cli(["build", "--preset", "huge"])
    assert exit_.value.code == 2 and "invalid choice: 'huge'" in capsys.readouterr().err
    (tmp_path / "file").write_text("")
    assert data_cli(["build", "--preset", "tiny", "--root", str(tmp_path / "file")]) == 2
    err = _error(capsys, DATA)
    assert "file/tiny" in err and "check --root" in err


def test_info_reports_an_unreadable_manifest_instead_of_failing(tmp_path, capsys):
    (tmp_path / "tiny").mkdir()
    (tmp_path / "tiny" / "manifest.json").write_text("{ half a manifest")
    assert data_cli(["info", "--root", str(tmp_path)]) == 0
    line = next(x for x in capsys.readouterr().out.splitlines() if x.strip().startswith("tiny"))
    assert "NEEDS REBUILD" in line and "not valid JSON" in line


def test_stats_refuses_no_frames_and_reports_a_dataset_error(tiny_root, capsys, monkeypatch):
    assert data_cli(["stats", "--preset", "tiny", "--frames", "0"]) == 2
    assert "--frames must be at least 1" in _error(capsys, DATA)

    def unusable(preset, root=None, **kw):
        raise D.DatasetError(f"The '{preset}' dataset cannot be used: A/x.npz is corrupt.")

    monkeypatch.setattr(D, "Dataset", unusable)
    assert data_cli(["stats", "--preset", "tiny", "--root", str(tiny_root)]) == 2
    assert "A/x.npz is corrupt" in _error(capsys, DATA)


@pytest.mark.parametrize(
    "option, value, expected",
    [
        ("--subject", "Z", "--subject must be one of ['A', 'B'] (the subjects of 'tiny'), got 'Z'"),
        ("--motion", "moonwalk", "--motion must be one of ['chicken_wings', 'running_on_spot'"),
        ("--frame", "36", "--frame must be in [0, 36)"),
    ],
)
def test_export_names_the_valid_values(option, value, expected, tiny_root, tmp_path, capsys):
    argv = ["export", "--preset", "tiny", "--root", str(tiny_root), "--out", str(tmp_path)]
    assert data_cli([*argv, option, value]) == 2
    assert expected in _error(capsys, DATA)
    assert not list(tmp_path.iterdir())  # refused before writing anything


# -------------------------------------------------------------- minimal_autoavatar


def test_every_method_command_takes_root(capsys):
    for command in ("demo", "heights", "train", "rollout", "export-model", "evaluate"):
        with pytest.raises(SystemExit) as exit_:
            cli([command, "--help"])
        assert exit_.value.code == 0
        assert "--data-root DATA_ROOT, --root DATA_ROOT" in capsys.readouterr().out, command


def test_heights_refuses_an_unknown_preset_and_verifies_a_built_cache(tiny_root, capsys):
    assert cli(["heights", "--preset", "huge"]) == 2
    assert "preset must be one of" in _error(capsys, METHOD)
    assert cli(["heights", "--preset", "tiny", "--root", str(tiny_root)]) == 0
    capsys.readouterr()
    assert cli(["heights", "--preset", "tiny", "--root", str(tiny_root)]) == 0  # twice
    out = capsys.readouterr().out
    assert "signed heights of 'tiny': up to date" in out and "(verified)" in out


def test_train_refuses_a_changed_config_an_unknown_one_and_a_missing_device(tiny_run, capsys):
    with pytest.raises(SystemExit) as exit_:
        cli(["train", "--config", "huge"])
    assert exit_.value.code == 2 and "invalid choice: 'huge'" in capsys.readouterr().err
    state = (tiny_run / "config" / "checkpoint.pt").read_bytes()
    assert cli(["train", "--config", "tiny", "--out", str(tiny_run / "config")]) == 2
    err = _error(capsys, METHOD)
    assert "belongs to another configuration than 'tiny'" in err and "--restart" in err
    assert (tiny_run / "config" / "checkpoint.pt").read_bytes() == state  # left alone
    assert cli(["train", "--config", "tiny", "--device", "tpu"]) == 2
    assert "--device must be cpu, cuda (or cuda:N) or mps, got 'tpu'" in _error(capsys, METHOD)
    if not torch.cuda.is_available():
        assert cli(["train", "--config", "tiny", "--device", "cuda"]) == 2
        assert "no cuda device here; use --device cpu" in _error(capsys, METHOD)


def test_an_interrupted_training_says_how_to_resume(tmp_path, capsys, monkeypatch):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(TR, "train", interrupted)
    assert cli(["train", "--config", "tiny", "--out", str(tmp_path)]) == 130
    err = capsys.readouterr().err.strip()
    assert err == (
        "interrupted: the same command resumes from the last checkpoint "
        f"({tmp_path / 'checkpoint.pt'})"
    )


def test_rollout_refuses_bad_checkpoints_and_names(tiny_run, tmp_path, capsys):
    out = ["--out", str(tmp_path / "out")]
    cases = [
        (["--checkpoint", str(tmp_path / "missing.pt")], "no checkpoint at"),
        (["--checkpoint", str(tiny_run / "junk.pt")], "is not a readable checkpoint"),
        (["--checkpoint", str(tiny_run / "data" / "checkpoint.pt"), "--motion", "one_leg_jump"],
         "with manifest 0123456789abcdef, but this dataset is 'tiny' with manifest"),
        (["--checkpoint", str(tiny_run / "run" / "checkpoint.pt"), "--motion", "moonwalk"],
         "--motion must be one of ['chicken_wings', 'running_on_spot', 'jumping_jacks', "
         "'one_leg_jump'] (the motions of the 'tiny' dataset), got 'moonwalk'"),
        (["--checkpoint", str(tiny_run / "run" / "checkpoint.pt"), "--motion", "one_leg_jump",
          "--start", "36"], "--start must be below 36"),
        (["--checkpoint", str(tiny_run / "run" / "checkpoint.pt"), "--motion", "one_leg_jump",
          "--frames", "0"], "--frames must be at least 1"),
    ]  # fmt: skip
    for argv, expected in cases:
        assert cli(["rollout", *argv, *out]) == 2, argv
        assert expected in _error(capsys, METHOD), argv
    assert not (tmp_path / "out").exists()


def test_export_model_refuses_missing_unfinished_and_unnamed_runs(tiny_run, tmp_path, capsys):
    out = ["--out", str(tmp_path / "m" / "x.pt")]
    cases = [
        ([str(tmp_path / "missing.pt"), *out], "no checkpoint at"),
        ([str(tiny_run / "unfinished" / "checkpoint.pt"), *out],
         "is unfinished (stage 1 of 2, iteration 4): run the training to its end first"),
        ([str(tiny_run / "run" / "checkpoint.pt")],
         "the config 'tiny' of " + str(tiny_run / "run" / "checkpoint.pt") + " has no shipped "
         f"model (those are {list(pretrained.SHIPPED_NAMES)}): pass --out"),
        ([str(tiny_run / "data" / "checkpoint.pt"), *out], "with manifest 0123456789abcdef"),
    ]  # fmt: skip
    for argv, expected in cases:
        assert cli(["export-model", *argv]) == 2, argv
        assert expected in _error(capsys, METHOD), argv
    assert not (tmp_path / "m").exists()


def test_evaluate_refuses_a_missing_shipped_model(tmp_path, capsys, monkeypatch):
    assert cli(["evaluate", "--max-rollouts", "0", "--out", str(tmp_path)]) == 2
    assert "--max-rollouts must be at least 1, got 0" in _error(capsys, METHOD)
    assert cli(["evaluate", "--steps", "1", "0", "--out", str(tmp_path)]) == 2
    assert "--steps must be at least 1, got 0" in _error(capsys, METHOD)
    assert cli(["evaluate", "--models", "tutorial", "huge", "--out", str(tmp_path)]) == 2
    assert "--models must be some of ['tutorial', " in _error(capsys, METHOD)
    monkeypatch.setattr(pretrained, "MODELS", tmp_path / "no_models")
    assert cli(["evaluate", "--out", str(tmp_path)]) == 2
    assert "tutorial.pt is missing: make it with `make model`" in _error(capsys, METHOD)


def test_demo_reports_an_unusable_data_root(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("AUTOAVATAR_FAST", "1")
    (tmp_path / "file").write_text("")
    assert cli(["demo", "--root", str(tmp_path / "file"), "--out", str(tmp_path / "o")]) == 2
    err = _error(capsys, METHOD)
    assert "cannot use" in err and "file/tiny" in err and "--data-root" in err


@pytest.mark.parametrize(
    "argv, expected",
    [
        (["-m", "data_synth", "export", "--preset", "tiny", "--subject", "Z"], "--subject must"),
        (["-m", "minimal_autoavatar", "rollout", "--checkpoint", "missing.pt"], "no checkpoint"),
    ],
)
def test_the_real_entry_points_exit_2_with_one_line(argv, expected, tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(
        [sys.executable, *argv], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "error: " in lines[0] and expected in lines[0], done.stderr
    assert done.stdout == ""
