"""Editions to hand out: one zip per edition, learner (stubs) and instructor (solutions).

``python -m minimal_autoavatar.course editions --out DIR`` writes
``minimal-autoavatar-learner.zip`` and ``minimal-autoavatar-instructor.zip``, each a folder
with the notebooks, the packages, the environment files and a README for the class.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import nbformat

from .. import settings
from .notebooks import REPO, learner_notebook, strip_notebook

EDITIONS = ("learner", "instructor")
FIRST_NOTEBOOK = settings.FIRST_NOTEBOOK
# what a class needs beside the notebooks: the packages, method, world and geometry (the checks
# compare with the package's reference functions), the environment and the start command
_KIT_FILES = ("pyproject.toml", "environment.yml", "Makefile", "binder/environment.yml",
              "binder/postBuild")  # fmt: skip
_KIT_TREES = ("minimal_autoavatar", "data_synth", "geometry3d")
_GUIDES = {"learner": ("GLOSSARY.md",), "instructor": ("GLOSSARY.md", "INSTRUCTORS.md")}

CLASS_README = """# minimal-autoavatar: {title}

AutoAvatar (Bai et al., ECCV 2022) rebuilt from scratch on a procedural jiggling body, one
notebook per stage of the method, on a laptop CPU: no download, no GPU.

{what}

## Start

With conda (the kernel is the environment's own Python, `python3`):

```bash
conda env create -f environment.yml
conda activate minimal-autoavatar
python -m data_synth build --preset tutorial --if-needed   # once, about 2 minutes
jupyter lab notebooks/{first}
```

Without conda, with Python 3.11+ and `make`: `make lab` (a `.venv/` in this folder, the
dataset, then JupyterLab at the first notebook).

Each notebook runs top to bottom in a fresh kernel; `{fast}=1` before `jupyter lab`
shrinks every size (seconds to a few minutes a notebook). `notebooks/GLOSSARY.md` names every
symbol of the paper and the code that computes it.
"""

_EDITION_TEXT = {
    "learner": (
        "learner edition",
        "Every exercise raises `NotImplementedError` until you write it; the cell after it "
        "checks your answer and names the case it gets wrong. Hand in the notebooks as they "
        "are (`.ipynb`, or jupytext percent `.py`), run top to bottom.",
    ),
    "instructor": (
        "instructor edition",
        "The notebooks with their solutions. `notebooks/INSTRUCTORS.md` is the guide: goals, "
        "times, points and the mistakes each check rejects. Grade a class with\n"
        "`python -m minimal_autoavatar.course grade SUBMISSIONS/ --out grades/`; hand out "
        "`minimal-autoavatar-learner.zip`.",
    ),
}


def _kit_members(root: Path) -> list[Path]:
    members = [root / f for f in _KIT_FILES if (root / f).exists()]
    for tree in _KIT_TREES:
        members += sorted(
            p
            for p in (root / tree).rglob("*")
            if p.is_file() and "__pycache__" not in p.parts and p.suffix != ".pyc"
        )
    return members


def build_editions(out: Path, notebooks: list[Path] | None = None, root: Path = REPO) -> list[Path]:
    """Write ``minimal-autoavatar-<edition>.zip`` for each edition into ``out``: a folder of
    that name with the notebooks (stubbed for learners, solutions for instructors, without
    outputs), the guides, the package, the environment files and a README with the command
    that starts the class. Returns the zips' paths."""
    notebooks = notebooks or sorted((root / "notebooks").glob("*.ipynb"))
    out.mkdir(parents=True, exist_ok=True)
    kit = _kit_members(root)
    missing = [g for e in EDITIONS for g in _GUIDES[e] if not (root / "notebooks" / g).is_file()]
    if missing:
        raise FileNotFoundError(f"notebooks/{missing[0]} is missing; the editions include it.")
    written = []
    for edition in EDITIONS:
        name = f"minimal-autoavatar-{edition}"
        target = out / f"{name}.zip"
        tmp = target.with_suffix(".zip.part")
        title, what = _EDITION_TEXT[edition]
        readme = CLASS_README.format(
            title=title, what=what, first=FIRST_NOTEBOOK, fast=settings.FAST_ENV
        )
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as z:
            z.writestr(f"{name}/README.md", readme)
            for path in kit:
                z.write(path, f"{name}/{path.relative_to(root).as_posix()}")
            for guide in _GUIDES[edition]:
                z.write(root / "notebooks" / guide, f"{name}/notebooks/{guide}")
            for path in notebooks:
                nb = nbformat.read(path, as_version=4)
                if edition == "learner":
                    nb = learner_notebook(nb, str(path))
                else:
                    strip_notebook(nb)
                z.writestr(f"{name}/notebooks/{path.name}", nbformat.writes(nb))
        tmp.replace(target)
        written.append(target)
    return written
