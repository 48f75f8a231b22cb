"""Every notebook runs twice: top to bottom, then every code cell a second time, in order, in
the same kernel (as a learner who re-runs a cell, or the whole notebook, does). The second
pass must raise nothing and pass the same exercise checks; cells that write files or train
find what the first pass left. Fast mode; the kernel's folder is a temporary one, so the
files a notebook writes (``outputs/``) start from nothing."""

from __future__ import annotations

import re
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient
from nbclient.exceptions import CellExecutionError

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
PASSED = re.compile(r"^Exercise \d+\.\d+\b.*: all \d+ cases pass\.$", re.MULTILINE)


def _run_every_cell(client: NotebookClient, nb, label: str) -> list[str]:
    """Execute the code cells of ``nb`` in order; the exercise checks' success lines."""
    passed = []
    for i, cell in enumerate(nb.cells):
        if cell.cell_type != "code":
            continue
        try:
            client.execute_cell(cell, i)
        except CellExecutionError as err:
            first = str(err).strip().splitlines()[-1]
            pytest.fail(f"{label}, cell {i}: {first}\n--- source ---\n{cell.source}")
        for out in cell.outputs:
            if out.output_type == "stream":
                passed += PASSED.findall(out.text)
    return passed


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_every_cell_runs_a_second_time(path, tmp_path, monkeypatch):
    monkeypatch.setenv("AUTOAVATAR_FAST", "1")
    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    )
    with client.setup_kernel():
        first = _run_every_cell(client, nb, f"{path.name}, first pass")
        second = _run_every_cell(client, nb, f"{path.name}, second pass")
    assert first, f"{path.name}: no exercise check passed on the first pass"
    assert second == first, f"{path.name}: the checks of the second pass differ from the first"
