"""Every notebook as a learner meets it, then solved, in one kernel (fast mode; the kernel's
folder is a temporary one, so the files a notebook writes (``outputs/``) start from nothing):

1. the learner edition top to bottom (every exercise a stub): only the exercises' check cells
   fail, each with the stubs' ``NotImplementedError`` (`notebooks.learner_problems`);
2. the solved notebook top to bottom, as a learner who has written the exercises runs it
   again: every cell but the exercises runs a second time, must raise nothing and finds what
   the first pass left (files written, models trained), and every exercise check passes;
3. the exercises and their checks once more: the same checks pass.
"""

from __future__ import annotations

import re
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient
from nbclient.exceptions import CellExecutionError

from minimal_autoavatar.course import notebooks as nbtools

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
PASSED = re.compile(r"^Exercise \d+\.\d+\b.*: all \d+ cases pass\.$", re.MULTILINE)


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_has_exercises(path):
    exercises = nbtools.find_exercises(nbformat.read(path, as_version=4), str(path))
    assert len(exercises) >= 2, f"{path.name} has {len(exercises)} exercises; a lesson needs >= 2"
    number = path.stem.split("_")[0].lstrip("0") or "0"
    assert all(e.id.split(".")[0] == number for e in exercises), [e.id for e in exercises]


def _run(client: NotebookClient, nb, cells, label: str) -> list[str]:
    """Execute the code cells ``cells`` (indices) of ``nb`` in order; the exercise checks'
    success lines."""
    client.nb = nb  # nbclient stores each executed cell into its notebook, at the cell's index
    passed = []
    for i in cells:
        cell = nb.cells[i]
        try:
            client.execute_cell(cell, i)
        except CellExecutionError as err:
            first = str(err).strip().splitlines()[-1]
            pytest.fail(f"{label}, cell {i}: {first}\n--- source ---\n{cell.source}")
        for out in cell.outputs:
            if out.output_type == "stream":
                passed += PASSED.findall(out.text)
    return passed


def _code(nb) -> list[int]:
    return [i for i, cell in enumerate(nb.cells) if cell.cell_type == "code"]


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_learner_edition_then_solved_then_the_exercises_again(path, tmp_path, monkeypatch):
    monkeypatch.setenv("AUTOAVATAR_FAST", "1")
    nb = nbformat.read(path, as_version=4)
    learner = nbtools.learner_notebook(nb, str(path))
    exercises = nbtools.find_exercises(nb, str(path))
    client = NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    )
    with client.setup_kernel():
        client.allow_errors = True  # the stubs raise; learner_problems judges where
        _run(client, learner, _code(learner), f"{path.name}, learner edition")
        problems = nbtools.learner_problems(learner, f"{path.name} (learner edition)")
        assert not problems, "\n".join(problems)
        client.allow_errors = False
        solved = _run(client, nb, _code(nb), f"{path.name}, solved")
        again = [i for e in exercises for i in (e.cell, e.check_cell)]
        repeated = _run(client, nb, again, f"{path.name}, the exercises again")
    assert len(solved) == len(exercises), (
        f"{path.name}: {len(solved)} exercise checks passed, {len(exercises)} exercises:\n"
        + "\n".join(solved)
    )
    assert repeated == solved, f"{path.name}: the exercises' checks differ when run again"
