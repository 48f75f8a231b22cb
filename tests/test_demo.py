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
    assert len(imageio.mimread(tmp_path / "rollout" / "rollout.gif")) == 8


def test_evaluate_command_in_fast_mode(tmp_path, monkeypatch, capsys):
    """`python -m minimal_autoavatar evaluate` on the shipped models, fast mode: every
    predictor in one Markdown table and two CSV files."""
    monkeypatch.setenv("AUTOAVATAR_FAST", "1")
    assert main(["evaluate", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    for name in ("| Template |", "| Hold |", "| Pose |", "| Pose+dPose |", "| Ours |"):
        assert name in out, name
    md = (tmp_path / "evaluation.md").read_text()
    assert md.count("| Ours | interpolation |") == 4 + 1  # steps 1, 2, 4, 8 and the dynamics
    with (tmp_path / "steps.csv").open() as f:
        assert len(f.readlines()) == 1 + 5 * 2 * 4
    assert (tmp_path / "dynamics.csv").exists()
