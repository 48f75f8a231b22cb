"""The README's main command runs every stage end to end (here in fast mode: the tiny
dataset and a model trained on the spot; `make demo` uses the shipped model)."""

from __future__ import annotations

import imageio.v2 as imageio
import trimesh

from minimal_autoavatar.cli import main


def test_demo_runs_every_stage(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("AUTOAVATAR_FAST", "1")
    assert main(["demo", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    for step in ("[1/4] dataset", "[2/4]", "[3/4] rollout", "[4/4] metrics", "true surface"):
        assert step in out, step
    plys = sorted((tmp_path / "rollout").glob("frame_*.ply"))
    assert len(plys) == 8 and len(trimesh.load(plys[0]).faces) > 100
    frames = imageio.mimread(tmp_path / "rollout" / "rollout.gif")
    assert len(frames) == 8 and frames[0].shape[0] > frames[0].shape[1] / 2  # two tall panels
    assert (tmp_path / "rollout" / "rollout_error.png").stat().st_size > 5000
    line = next(x for x in out.splitlines() if "mean distance to the true surface over" in x)
    assert "Hold" in line and "Template" in line and line.count(" mm") == 3, line
    last = out.strip().splitlines()[-2:]  # where the files are, and what to open next
    assert "rollout.gif" in last[0] and "rollout_error.png" in last[0], last
    assert "00_the_jiggling_body_dataset.ipynb" in last[1] and "make lab" in last[1], last


def test_evaluate_command_in_fast_mode(tmp_path, monkeypatch, capsys):
    """`python -m minimal_autoavatar evaluate` on the shipped models, fast mode: every
    predictor in Table 1 (a) and (b), their CSV files and the plot; a second run reads every
    rollout from the cache."""
    monkeypatch.setenv("AUTOAVATAR_FAST", "1")
    assert main(["evaluate", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    names = ("Template", "Hold", "Pose", "Pose+dPose", "PoseTCN", "G-embed", "L-embed",
             "Ours (paper inputs)", "Ours")  # fmt: skip
    for name in names:
        assert f"| {name} |" in out, name
    md = (tmp_path / "evaluation.md").read_text()
    assert "**(a) mean scan-to-prediction distance" in md and "**(b) mean squared error" in md
    # a row per table and split, and one per split in the dynamics table
    assert md.count("| Ours |") == 2 * 2 + 2 and md.count("| Ours | interpolation |") == 1
    with (tmp_path / "steps.csv").open() as f:
        assert len(f.readlines()) == 1 + 9 * 2 * 3  # 9 predictors, 2 splits, 3 lengths
    for name in ("table1a.csv", "table1b.csv"):
        with (tmp_path / name).open() as f:
            assert len(f.readlines()) == 1 + 9 * 2  # a row per predictor and split
    assert (tmp_path / "dynamics.csv").exists() and (tmp_path / "rollout_errors.png").exists()
    assert main(["evaluate", "--out", str(tmp_path)]) == 0
    again = capsys.readouterr().out
    assert "rollouts already evaluated are read from" in again
    assert "rollout 0 / 0" in again and "volume (reference) 0 / 0" in again  # nothing recomputed
    assert (tmp_path / "evaluation.md").read_text() == md
