"""Every notebook opens with a table of the paper's symbols it uses; notebooks/GLOSSARY.md
collects them all; every symbol links to a file that defines the name it gives."""

from __future__ import annotations

import importlib
import re
from pathlib import Path

import nbformat
import pytest

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
GLOSSARY = ROOT / "notebooks" / "GLOSSARY.md"
LINK = re.compile(r"\[`(?P<name>[\w.]+)`\]\((?P<path>[^)]+)\)")


def _rows(markdown: str) -> dict[str, list[str]]:
    """symbol -> the other cells of its table row (header and rule left out)."""
    out = {}
    for line in markdown.splitlines():
        if not line.startswith("| ") or line.startswith(("| symbol", "| ---")):
            continue
        cells = [c.strip() for c in line.strip().strip("|").split(" | ")]
        out[cells[0]] = cells[1:]
    return out


def _resolve(name: str, path: str) -> None:
    target = (ROOT / "notebooks" / path).resolve()
    assert target.is_file(), f"{path} does not exist"
    module_name, *attrs = name.split(".")
    if target.name == "__init__.py":  # a package: geometry3d.quat_mul -> geometry3d/__init__.py
        assert target.parent.name == module_name, f"{name} links to {path}"
        obj = importlib.import_module(module_name)
    else:
        assert target.stem == module_name, f"{name} links to {path}"
        obj = importlib.import_module(f"{target.parent.name}.{module_name}")
    for attr in attrs:
        fields = getattr(obj, "__dataclass_fields__", {})
        assert hasattr(obj, attr) or attr in fields, f"{name}: {path} defines no {attr}"
        obj = getattr(obj, attr, None)


def test_glossary_links_resolve_and_math_has_no_table_pipes():
    text = GLOSSARY.read_text()
    rows = _rows(text)
    assert len(rows) >= 20
    for symbol, (meaning, code, notebooks) in rows.items():
        links = LINK.findall(code)
        assert links, f"{symbol}: link it to the code that computes it"
        for name, path in links:
            _resolve(name, path)
        assert "|" not in "".join(re.findall(r"\$[^$]*\$", symbol + meaning)), symbol
        assert set(notebooks.split(", ")) <= {p.name[:2] for p in NOTEBOOKS}, notebooks


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_opens_with_its_notation_table(path):
    nb = nbformat.read(path, as_version=4)
    assert nb.cells[0].source.startswith("# "), "the title comes first"
    cell = nb.cells[1]
    assert cell.cell_type == "markdown" and cell.source.startswith("**Notation.**")
    mine = _rows(cell.source)
    glossary = _rows(GLOSSARY.read_text())
    number = path.name[:2]
    used_here = {s for s, (_, _, nbs) in glossary.items() if number in nbs.split(", ")}
    assert set(mine) == used_here, (set(mine) ^ used_here, "keep the table and GLOSSARY.md equal")
    for symbol, (meaning, code) in mine.items():
        assert [meaning, code] == glossary[symbol][:2], symbol


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_one_symbol_table_one_departures_table_and_explorations(path):
    """The Notation table is the notebook's only table of symbols; one cell lists its
    departures from the paper as a table (the paper, this notebook, why); one cell offers
    explorations (**Try it.**); the guide's section of the notebook lists both."""
    nb = nbformat.read(path, as_version=4)
    markdown = [c.source for c in nb.cells if c.cell_type == "markdown"]
    symbol_tables = [s for s in markdown if re.search(r"(?m)^\| *(symbol|paper) *\|", s)]
    assert len(symbol_tables) == 1 and symbol_tables[0].startswith("**Notation.**")
    departures = [s for s in markdown if s.startswith("**Departures from the paper.**")]
    assert len(departures) == 1, "one cell starts with **Departures from the paper.**"
    lines = departures[0].splitlines()
    assert "| the paper | this notebook | why |" in lines
    rows = [
        ln for ln in lines if ln.startswith("| ") and not ln.startswith(("| the paper", "| ---"))
    ]
    assert rows and all(len(r.strip().strip("|").split(" | ")) == 3 for r in rows), rows
    assert sum(s.startswith("**Try it.**") for s in markdown) == 1
    guide = (ROOT / "notebooks" / "INSTRUCTORS.md").read_text()
    section = re.search(rf"(?ms)^## {path.name[:2]} .*?(?=^## |\Z)", guide)[0]
    assert "- **Departures**" in section and "- **Try it**" in section, path.name[:2]
