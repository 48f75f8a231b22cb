"""Course tooling: learner notebooks generated from the solution notebooks.

The notebooks in ``notebooks/`` are the solutions. An exercise is a code cell whose
first line is a marker comment::

    # EXERCISE 0.1: the quaternion product
    def quat_mul(a, b):
        \"\"\"Docstring the learner keeps.\"\"\"
        ...solution...

and the code cell right after it is its check, e.g. ``check_quat_mul(quat_mul)``.
An exercise cell holds only comments and function definitions, so that nothing of
the solution survives in the learner's copy.

Commands (``python -m minimal_autoavatar.course ...``):

``build-learner --out DIR [NOTEBOOK ...]``
    write learner notebooks in which every exercise function keeps its signature and
    docstring and raises ``NotImplementedError("Exercise 0.1: ...")``;
``check-learner DIR``
    execute learner notebooks; fail unless the only errors are the
    ``NotImplementedError`` of the stubs, raised in the exercises' check cells, and
    every check cell raises one;
``strip [NOTEBOOK ...]``
    remove outputs and execution counts, as every committed notebook must be.
"""

from __future__ import annotations

import argparse
import ast
import re
import sys
from dataclasses import dataclass
from pathlib import Path

import nbformat

MARKER = re.compile(r"^#\s*EXERCISE\s+(?P<id>\d+\.\d+)\s*:\s*(?P<title>.+?)\s*$")
REPO = Path(__file__).resolve().parent.parent
NOTEBOOKS = REPO / "notebooks"


@dataclass(frozen=True)
class Exercise:
    """An exercise found in a notebook: its cell index and that of its check cell."""

    id: str
    title: str
    cell: int
    check_cell: int
    functions: tuple[str, ...]


def find_exercises(nb: nbformat.NotebookNode, path: str = "notebook") -> list[Exercise]:
    """The exercises of a notebook, validated: each has function definitions only and a
    following code cell that calls a ``check_*`` function."""
    found = []
    cells = nb.cells
    for i, cell in enumerate(cells):
        if cell.cell_type != "code":
            continue
        first = cell.source.lstrip().split("\n", 1)[0]
        m = MARKER.match(first)
        if not m:
            continue
        where = f"{path}, cell {i} (Exercise {m['id']})"
        tree = ast.parse(cell.source)
        funcs = []
        for node in tree.body:
            if not isinstance(node, ast.FunctionDef):
                raise ValueError(
                    f"{where}: an exercise cell may hold only function definitions, found "
                    f"{type(node).__name__} on line {node.lineno}; move it to another cell."
                )
            if ast.get_docstring(node) is None:
                raise ValueError(f"{where}: give {node.name}() a docstring for the learner.")
            funcs.append(node.name)
        if not funcs:
            raise ValueError(f"{where}: the exercise cell defines no function.")
        j = i + 1
        while j < len(cells) and cells[j].cell_type != "code":
            j += 1
        if j == len(cells) or "check_" not in cells[j].source:
            raise ValueError(f"{where}: the next code cell must call a check_* function.")
        found.append(Exercise(m["id"], m["title"], i, j, tuple(funcs)))
    ids = [e.id for e in found]
    if len(set(ids)) != len(ids):
        raise ValueError(f"{path}: exercise numbers repeat: {ids}.")
    return found


def stub_source(source: str, exercise_id: str) -> str:
    """The learner's version of an exercise cell: the marker and comments before the
    first definition, then each function with its signature and docstring only."""
    tree = ast.parse(source)
    lines = source.split("\n")
    first = tree.body[0]
    start = min([first.lineno] + [d.lineno for d in first.decorator_list])
    head = lines[: start - 1]
    out = ["\n".join(head).rstrip()] if head else []
    for node in tree.body:
        doc = ast.get_docstring(node, clean=False)
        msg = (
            f"Exercise {exercise_id}: implement {node.name}() (see its docstring), "
            "then run the check cell below."
        )
        node.body = [
            ast.Expr(ast.Constant(doc)),
            ast.Raise(ast.Call(ast.Name("NotImplementedError"), [ast.Constant(msg)], []), None),
        ]
        out.append(ast.unparse(node))
    return "\n\n\n".join(out) + "\n"


def learner_notebook(nb: nbformat.NotebookNode, path: str = "notebook") -> nbformat.NotebookNode:
    """A copy of a solution notebook with every exercise stubbed and outputs removed."""
    nb = nbformat.from_dict(nb)
    for ex in find_exercises(nb, path):
        nb.cells[ex.cell].source = stub_source(nb.cells[ex.cell].source, ex.id)
    strip_notebook(nb)
    nb.cells.insert(
        0,
        nbformat.v4.new_markdown_cell(
            "*Learner version.* Each exercise below raises `NotImplementedError` until you "
            "write it; the cell after it checks your answer.",
            id="learner-version",  # not a random one: building twice writes the same bytes
        ),
    )
    return nb


def strip_notebook(nb: nbformat.NotebookNode) -> bool:
    """Remove outputs, execution counts and per-run metadata in place; True if changed."""
    changed = False
    for cell in nb.cells:
        if cell.cell_type == "code":
            if cell.outputs or cell.execution_count is not None:
                changed = True
            cell.outputs = []
            cell.execution_count = None
        for key in ("execution", "collapsed", "scrolled"):
            if key in cell.metadata:
                del cell.metadata[key]
                changed = True
    return changed


def build_learner(out: Path, notebooks: list[Path]) -> list[Path]:
    """Write the learner version of each notebook into ``out``; returns their paths."""
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for path in notebooks:
        nb = nbformat.read(path, as_version=4)
        target = out / path.name
        nbformat.write(learner_notebook(nb, str(path)), target)
        written.append(target)
    return written


def check_learner(paths: list[Path], timeout: int = 900, cwd: Path | None = None) -> list[str]:
    """Execute learner notebooks; return a list of problems (empty when all is well).

    Allowed: a ``NotImplementedError`` raised in an exercise's check cell. Required:
    every check cell raises one, which shows the stub really replaced the solution.
    cwd: the kernel's working folder (default: each notebook's own folder).
    """
    from nbclient import NotebookClient

    problems = []
    for path in paths:
        nb = nbformat.read(path, as_version=4)
        exercises = find_exercises(nb, str(path))
        checks = {e.check_cell: e for e in exercises}
        client = NotebookClient(
            nb,
            timeout=timeout,
            kernel_name="python3",
            allow_errors=True,
            resources={"metadata": {"path": str(cwd or path.parent)}},
        )
        client.execute()
        for i, cell in enumerate(nb.cells):
            if cell.cell_type != "code":
                continue
            errors = [o for o in cell.outputs if o.output_type == "error"]
            for err in errors:
                if err.ename == "NotImplementedError" and i in checks:
                    continue
                problems.append(
                    f"{path.name}, cell {i}: {err.ename}: {err.evalue} (only the stubs' "
                    "NotImplementedError in check cells is allowed)"
                )
            if i in checks and not any(e.ename == "NotImplementedError" for e in errors):
                problems.append(
                    f"{path.name}, cell {i}: the check of Exercise {checks[i].id} did not "
                    "raise NotImplementedError, so the stub did not replace the solution"
                )
    return problems


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m minimal_autoavatar.course")
    sub = parser.add_subparsers(dest="command", required=True)
    b = sub.add_parser("build-learner", help="write learner notebooks with stubbed exercises")
    b.add_argument("--out", type=Path, required=True, help="output folder")
    b.add_argument("notebooks", nargs="*", type=Path, help="default: every notebook")
    c = sub.add_parser("check-learner", help="execute learner notebooks and vet their errors")
    c.add_argument("folder", type=Path)
    s = sub.add_parser("strip", help="remove outputs and execution counts")
    s.add_argument("notebooks", nargs="*", type=Path, help="default: every notebook")
    args = parser.parse_args(argv)

    if args.command == "build-learner":
        notebooks = args.notebooks or sorted(NOTEBOOKS.glob("*.ipynb"))
        for p in build_learner(args.out, notebooks):
            print(f"wrote {p}")
        return 0
    if args.command == "check-learner":
        paths = sorted(args.folder.glob("*.ipynb"))
        if not paths:
            print(f"no notebooks in {args.folder}; run build-learner first", file=sys.stderr)
            return 2
        problems = check_learner(paths)
        for p in problems:
            print(p, file=sys.stderr)
        print(f"learner notebooks: {len(paths)} run, {len(problems)} problems")
        return 1 if problems else 0
    notebooks = args.notebooks or sorted(NOTEBOOKS.glob("*.ipynb"))
    for path in notebooks:
        nb = nbformat.read(path, as_version=4)
        if strip_notebook(nb):
            nbformat.write(nb, path)
            print(f"stripped {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
