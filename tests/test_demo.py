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
    done = out.strip().splitlines()[-3]  # the time of each step
    assert done.startswith("done in") and all(f"{x} " in done for x in ("dataset", "rollout")), done
    last = out.strip().splitlines()[-2:]  # where the files are, and what to open next
    assert "rollout.gif" in last[0] and "rollout_error.png" in last[0], last
    assert "00_the_jiggling_body_dataset.ipynb" in last[1] and "make lab" in last[1], last
