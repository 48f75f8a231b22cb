"""The lessons' text names the code it teaches: every backticked `module.NAME` in the notebooks'
markdown and in GLOSSARY.md exists in the package, and a number quoted as "`module.NAME` = 12"
or "`NAME` = 2 cm" (NAME a constant of the notebook's own code) is that constant's value."""

from __future__ import annotations

import ast
import importlib
import importlib.util
import math
import pkgutil
import re
from pathlib import Path

import nbformat
import pytest

import data_synth
import minimal_autoavatar

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
GLOSSARY = ROOT / "notebooks" / "GLOSSARY.md"
# the names the lessons use for the package's modules: `losses.GAMMA`, `body.Template`, ...
MODULES = {"minimal_autoavatar": "minimal_autoavatar", "data_synth": "data_synth"}
MODULES["geometry3d"] = "geometry3d"
for _pkg in (minimal_autoavatar, data_synth):
    for _info in pkgutil.iter_modules(_pkg.__path__):
        if not _info.name.startswith("_"):
            MODULES[_info.name] = f"{_pkg.__name__}.{_info.name}"

NAME = r"`(?P<name>[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*)`"
QUOTED = re.compile(NAME + r" = (?P<number>-?\d+(?:\.\d+)?)(?: (?P<unit>mm|cm|m)\b)?")
REFERENCE = re.compile(NAME)
UNITS = {None: 1.0, "m": 1.0, "cm": 1e-2, "mm": 1e-3}
_MISSING = object()


def _lookup(name: str, constants: dict, quoted: bool = False):
    """The value `name` names: a module's attribute (a dataclass field's default included) or,
    for a number quoted next to a bare NAME, a constant of the notebook; None when it is none
    of the package's names."""
    head, *attrs = name.split(".")
    if not attrs:
        return constants.get(name, _MISSING) if quoted and name.isupper() else None
    if head not in MODULES:
        return None  # a variable or a class of the lesson: `template.weights`, `Samples.box`
    obj = importlib.import_module(MODULES[head])
    for attr in attrs:
        if hasattr(obj, attr):
            obj = getattr(obj, attr)
        elif hasattr(obj, "__path__") and importlib.util.find_spec(f"{obj.__name__}.{attr}"):
            obj = importlib.import_module(f"{obj.__name__}.{attr}")  # a package's module
        elif attr in getattr(obj, "__dataclass_fields__", {}):
            obj = None  # a field without a default: it exists, it has no value to quote
        else:
            return _MISSING
    return obj


def problems(markdown: str, constants: dict) -> list[str]:
    """What the text names that does not exist, and the numbers it quotes that are wrong."""
    out = []
    for m in REFERENCE.finditer(markdown):
        if _lookup(m["name"], constants) is _MISSING:
            out.append(f"`{m['name']}` does not exist")
    for m in QUOTED.finditer(markdown):
        value = _lookup(m["name"], constants, quoted=True)
        if value is _MISSING and "." not in m["name"]:
            out.append(f"{m[0]!r}: the notebook assigns `{m['name']}` no literal to check")
        if value is None or value is _MISSING:
            continue
        quoted = float(m["number"]) * UNITS[m["unit"]]
        number = isinstance(value, int | float) and not isinstance(value, bool)
        if not number or not math.isclose(quoted, value, rel_tol=1e-9, abs_tol=1e-12):
            out.append(f"{m[0]!r}, but `{m['name']}` is {value!r}")
    return out


def notebook_constants(nb) -> dict:
    """The notebook's constants: NAME = literal at the top level of its code cells, and the
    names it imports from the package's modules."""
    constants = {}
    for cell in nb.cells:
        if cell.cell_type != "code":
            continue
        for node in ast.parse(cell.source).body:
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                head = node.module.split(".")[0]
                if head in ("minimal_autoavatar", "data_synth", "geometry3d"):
                    module = importlib.import_module(node.module)
                    for alias in node.names:
                        value = getattr(module, alias.name, None)
                        constants[alias.asname or alias.name] = value
            if isinstance(node, ast.Assign) and len(node.targets) == 1:
                target = node.targets[0]
                if isinstance(target, ast.Name):
                    try:
                        constants[target.id] = ast.literal_eval(node.value)
                    except ValueError:
                        pass
    return constants


@pytest.mark.parametrize("path", [*NOTEBOOKS, GLOSSARY], ids=lambda p: p.stem)
def test_the_text_names_code_that_exists_and_quotes_its_values(path):
    if path.suffix == ".md":
        found = problems(path.read_text(), {})
    else:
        nb = nbformat.read(path, as_version=4)
        constants = notebook_constants(nb)
        markdown = [c.source for c in nb.cells if c.cell_type == "markdown"]
        found = [p for text in markdown for p in problems(text, constants)]
    assert not found, found


def test_the_check_can_fail():
    constants = {"SLAB": 0.02}
    good = (
        "Within `SLAB` = 2 cm of the plane, `train.HEIGHTS_HISTORY` = 12 frames, "
        "`observer.H_MIN` = -2 cm, `encoding.EncoderConfig.history` = 3; `template.weights`."
    )
    assert problems(good, constants) == []
    for bad in (
        "Within `SLAB` = 4 cm of the plane.",  # the text drifted from the code
        "Within `SLAB` = 2 mm of the plane.",  # the wrong unit
        "`train.HEIGHTS_HISTORY` = 3 frames of heights.",
        "`losses.NEAR_SURFACE` keeps the points near the scan.",  # no such constant
        "`encoding.EncoderConfig.no_such_field`.",
        "Within `WIDTH` = 2 cm of the plane.",  # a constant the notebook does not define
    ):
        assert len(problems(bad, constants)) == 1, bad
