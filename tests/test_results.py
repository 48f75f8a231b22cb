"""Numbers that cannot drift: every generated table is included verbatim, says what made it,
and a paragraph that cites a table quotes only numbers the table holds
(benchmarks/results.py)."""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("results", ROOT / "benchmarks" / "results.py")
results = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(results)

CITING = [
    ROOT / "README.md",
    ROOT / "benchmarks" / "RESULTS.md",
    *sorted((ROOT / "notebooks").glob("*.ipynb")),
    *sorted((ROOT / "notebooks").glob("*.md")),
]


@pytest.mark.parametrize("name", results.DOCUMENTS)
def test_include_blocks_are_the_files_they_name(name):
    text = (ROOT / name).read_text()
    assert results.INCLUDE.search(text), f"{name} includes no generated table"
    assert results.include(text) == text, (
        f"{name} differs from the tables it includes: run python benchmarks/results.py"
    )


def test_every_generated_table_names_the_command_that_wrote_it():
    files = sorted(results.RESULTS.glob("*.md"))
    made = {"ablation", "evaluate", "evaluate_volume", "evaluate_dynamics", "evaluate_stages",
            "evaluate_summary"}  # fmt: skip
    assert {p.stem for p in files} >= made | {"history_length"}
    included = "".join((ROOT / d).read_text() for d in results.DOCUMENTS)
    for path in files:
        first = path.read_text().splitlines()[0]
        m = re.match(r"Written by `python (benchmarks/\w+\.py)[^`]*` on \d{4}-\d\d-\d\d \(", first)
        assert m and (ROOT / m[1]).exists(), (path.name, first)
        assert f"<!-- include: benchmarks/results/{path.name} -->" in included, path.name


@pytest.mark.parametrize("path", CITING, ids=lambda p: p.name)
def test_quoted_numbers_are_in_the_table_they_cite(path):
    text = results.markdown_of(path)
    assert results.unbacked_numbers(text, path.parent) == []


def test_the_checks_can_fail(tmp_path):
    table = tmp_path / "benchmarks" / "results" / "t.md"
    table.parent.mkdir(parents=True)
    table.write_text(
        "Written by `python benchmarks/t.py` on 2026-01-01 (x).\n\n| a | 7.32 | 17 % |\n"
    )
    block = "<!-- include: benchmarks/results/t.md -->\n{}<!-- end include -->"
    fresh = "# Doc\n\n" + block.format(table.read_text()) + "\n"
    stale = "# Doc\n\n" + block.format("| a | 7.30 |\n") + "\n"
    assert results.include(fresh, tmp_path) == fresh
    assert results.include(stale, tmp_path) == fresh
    doc = tmp_path / "notebooks"
    doc.mkdir()
    good = "The model reaches 7.32 mm, 17 % flips ([table](../benchmarks/results/t.md)).\n"
    assert results.unbacked_numbers(good, doc, tmp_path) == []
    for bad in (
        "The model reaches 7.33 mm ([table](../benchmarks/results/t.md)).",
        "The model reaches 7.32 mm and 8.26 mm (`benchmarks/results/t.md`).",
        "With 12 % flips, see [the table](../benchmarks/results/t.md#a).",
    ):
        found = results.unbacked_numbers(bad, doc, tmp_path)
        assert len(found) == 1 and found[0][1] == "benchmarks/results/t.md", (bad, found)
    # a paragraph that cites no table may quote what it likes; a block is not a quote
    assert results.unbacked_numbers("It took 8.26 min.\n\n" + stale, doc, tmp_path) == []
