"""The learner version of every tutorial notebook runs, and fails only where a learner
has work to do: in the exercises' check cells, with the stubs' NotImplementedError."""

from __future__ import annotations

from pathlib import Path

import nbformat
import pytest

from minimal_autoavatar.course import notebooks as nbtools

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_has_exercises(path):
    exercises = nbtools.find_exercises(nbformat.read(path, as_version=4), str(path))
    assert len(exercises) >= 2, f"{path.name} has {len(exercises)} exercises; a lesson needs >= 2"
    number = path.stem.split("_")[0].lstrip("0") or "0"
    assert all(e.id.split(".")[0] == number for e in exercises), [e.id for e in exercises]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_learner_notebook_fails_only_in_exercises(path, tmp_path):
    (learner,) = nbtools.build_learner(tmp_path, [path])
    # learner notebooks open their files relative to the tutorial folder, as in the lab
    problems = nbtools.check_learner([learner], cwd=path.parent)
    assert not problems, "\n".join(problems)
