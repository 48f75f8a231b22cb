"""The solution notebooks as assignments of two common graders: nbgrader and otter-grader.

``python -m minimal_autoavatar.course export --format nbgrader --out DIR`` writes a course
folder ``DIR/nbgrader/`` (``nbgrader_config.py``, and ``source/<notebook>/<notebook>.ipynb``:
one assignment per notebook, named after it); ``--format otter`` writes otter-grader master
notebooks ``DIR/otter/<notebook>.ipynb``, one per notebook, for ``otter assign``.

In both, every exercise cell becomes a solution cell: each function keeps its signature and
docstring, and its body (what `notebooks.stub_source` removes for the learner edition) lies
between the tool's solution markers, which the tool replaces with its own stub. The check
cell becomes the graded test, worth the exercise's :data:`.exercises.POINTS`, all or nothing
as ``course grade`` awards them:

- nbgrader: an autograded test cell (locked, ``points``, ``grade_id`` ``check_4_1``) whose
  hidden part, between ``### BEGIN HIDDEN TESTS`` and ``### END HIDDEN TESTS``, imports the
  check from the package, so a name the learner rebinds in the notebook is not what grades;
- otter: a question ``exercise_4_1`` with otter's exception-based tests: a public test (the
  notebook's check cell as the learner runs it, worth nothing, so that ``grader.check``
  shows the check's message) and a hidden test, run only by the autograder, that calls the
  check imported from the package and carries the points. A check runs all its cases at
  once, the hard ones included, so the hidden test is the whole check, not a subset.

Every other cell (Markdown, the set-up and the cells between exercises) is kept as it is,
without outputs. What the tools do not isolate: both run the learner's notebook top to
bottom in one kernel, so a cell outside an exercise that loops forever, kills the kernel or
patches the checks affects the grades; ``course grade`` (:mod:`.grading`) judges each
exercise in a kernel of its own.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import nbformat

from .. import settings
from . import notebooks as nbtools
from .exercises import POINTS
from .grading import check_call

FORMATS = ("nbgrader", "otter")
COURSE_ID = "minimal-autoavatar"

NBGRADER_CONFIG = '''\
"""nbgrader's configuration for the tutorial's notebooks, one assignment per notebook
(written by ``python -m minimal_autoavatar.course export --format nbgrader``).

    nbgrader generate_assignment 04_igr_losses    # release/04_igr_losses/, stubs for learners
    nbgrader db student add ann                   # once per learner
    nbgrader autograde 04_igr_losses              # submitted/<learner>/04_igr_losses/*.ipynb

Run these from this folder. Set %(fast)s=1 to grade in fast mode, as
``python -m minimal_autoavatar.course grade`` does.
"""

c = get_config()  # noqa: F821 (nbgrader defines it)
c.CourseDirectory.course_id = "%(course)s"
# seconds for one cell of a learner's notebook (the notebooks' training cells take minutes)
c.Execute.timeout = 900
c.ClearSolutions.code_stub = {
    "python": 'raise NotImplementedError("write this function (see its docstring), then run '
    'the check below")'
}
'''

# otter assign's configuration: learners hand in the .ipynb (no export cell); the solutions
# are not run at assign time (the project's own tests run them); exception-based tests kept
# in the notebooks' metadata; an autograder zip for ``otter run`` (no Docker) or ``otter grade``
OTTER_CONFIG = """\
# ASSIGNMENT CONFIG
name: {name}
init_cell: true
export_cell: false
check_all_cell: false
run_tests: false
tests:
  files: false
  ok_format: false
generate:
  pdf: false
  show_stdout: true
  show_hidden: true
"""


def solution_regions(source: str, begin: str, end: str, where: str = "cell") -> str:
    """An exercise cell with the body of each function after its docstring between a line
    ``begin`` and a line ``end``, indented as the body; the marker, the comments before the
    first definition, the signatures and the docstrings stay outside."""
    tree = ast.parse(source)
    lines = source.split("\n")
    inserts = []  # (line index to insert at, text), applied from the bottom up
    for node in tree.body:
        if not isinstance(node, ast.FunctionDef) or ast.get_docstring(node) is None:
            raise ValueError(f"{where}: expected function definitions with docstrings only.")
        if len(node.body) < 2:
            raise ValueError(f"{where}: {node.name}() has a docstring and no body to hide.")
        first, last = node.body[1], node.body[-1]
        indent = re.match(r"\s*", lines[first.lineno - 1])[0]
        start = node.body[0].end_lineno  # the line after the docstring (0-based index)
        stop = last.end_lineno  # one past the last line of the body (0-based)
        # comments after the last statement, indented as the body, belong to it
        k = stop
        while k < len(lines) and (not lines[k].strip() or lines[k].startswith(indent + "#")):
            if lines[k].strip():
                stop = k + 1
            k += 1
        inserts += [(start, indent + begin), (stop, indent + end)]
    for index, text in sorted(inserts, reverse=True):
        lines.insert(index, text)
    return "\n".join(lines)


def _grade_id(prefix: str, exercise_id: str) -> str:
    return f"{prefix}_{exercise_id.replace('.', '_')}"


def _package_import(check: str) -> str:
    return f"from minimal_autoavatar.course.exercises import {check}"


def nbgrader_notebook(nb: nbformat.NotebookNode, path: str = "notebook") -> nbformat.NotebookNode:
    """A solution notebook as an nbgrader source notebook (see the module's docstring)."""
    nb = nbformat.from_dict(nb)
    for ex in nbtools.find_exercises(nb, path):
        where = f"{path}, Exercise {ex.id}"
        cell = nb.cells[ex.cell]
        cell.source = solution_regions(cell.source, "### BEGIN SOLUTION", "### END SOLUTION", where)
        cell.metadata["nbgrader"] = {
            "grade": False,
            "grade_id": _grade_id("exercise", ex.id),
            "locked": False,
            "schema_version": 3,
            "solution": True,
            "task": False,
        }
        test = nb.cells[ex.check_cell]
        check, _ = check_call(test.source, where)
        test.source = (
            f"### BEGIN HIDDEN TESTS\n{_package_import(check)}\n### END HIDDEN TESTS\n"
            + test.source
        )
        test.metadata["nbgrader"] = {
            "grade": True,
            "grade_id": _grade_id("check", ex.id),
            "locked": True,
            "points": POINTS[ex.id],
            "schema_version": 3,
            "solution": False,
            "task": False,
        }
    nbtools.strip_notebook(nb)
    return nb


def _otter_test(ex_id: str, check: str, args: tuple[str, ...], hidden: bool) -> str:
    """An exception-based otter test: the notebook's ``check`` (public, no points) or the
    package's (hidden, the exercise's points) called on the notebook's ``args``."""
    values = ", ".join(f"env[{a!r}]" if a.isidentifier() else f"eval({a!r}, env)" for a in args)
    config = f'""" # BEGIN TEST CONFIG\npoints: {POINTS[ex_id] if hidden else 0}\n'
    config += f'hidden: {str(hidden).lower()}\n""" # END TEST CONFIG\n'
    if hidden:
        body = (
            f"def test_exercise_{ex_id.replace('.', '_')}(env):\n"
            f'    """Exercise {ex_id}: the package\'s check, whatever the notebook calls '
            f'{check}."""\n'
            f"    {_package_import(check)}\n\n"
            f"    {check}({values})\n"
        )
    else:
        body = (
            f"def test_exercise_{ex_id.replace('.', '_')}_public(env):\n"
            f'    """Exercise {ex_id}: the check cell, as the learner runs it."""\n'
            f"    env[{check!r}]({values})\n"
        )
    return config + body


def otter_notebook(nb: nbformat.NotebookNode, path: str = "notebook") -> nbformat.NotebookNode:
    """A solution notebook as an otter-grader master notebook (see the module's docstring)."""
    nb = nbformat.from_dict(nb)
    exercises = {ex.cell: ex for ex in nbtools.find_exercises(nb, path)}
    checks = {ex.check_cell for ex in exercises.values()}
    raw = nbformat.v4.new_raw_cell
    name = Path(path).stem
    cells = [raw(OTTER_CONFIG.format(name=name))]
    for i, cell in enumerate(nb.cells):
        if i in checks:
            continue  # it became the question's tests, below
        if i not in exercises:
            cells.append(cell)
            continue
        ex = exercises[i]
        where = f"{path}, Exercise {ex.id}"
        check, args = check_call(nb.cells[ex.check_cell].source, where)
        cell.source = solution_regions(cell.source, "# BEGIN SOLUTION", "# END SOLUTION", where)
        question = _grade_id("exercise", ex.id)
        cells += [
            raw(f"# BEGIN QUESTION\nname: {question}\npoints: {POINTS[ex.id]}"),
            raw("# BEGIN SOLUTION"),
            cell,
            raw("# END SOLUTION"),
            raw("# BEGIN TESTS"),
            nbformat.v4.new_code_cell(_otter_test(ex.id, check, args, hidden=False)),
            nbformat.v4.new_code_cell(_otter_test(ex.id, check, args, hidden=True)),
            raw("# END TESTS"),
            raw("# END QUESTION"),
        ]
    # ids that do not change from one export to the next: the same notebook, the same bytes
    kept = {id(c) for c in nb.cells}
    for k, cell in enumerate(cells):
        if id(cell) not in kept:
            cell["id"] = f"otter-{k}"
    nb.cells = cells
    nbtools.strip_notebook(nb)
    return nb


def export(out: Path, notebooks: list[Path] | None = None, format: str = "nbgrader") -> list[Path]:
    """Write ``notebooks`` (default: every solution notebook) for the grader ``format``
    (``"nbgrader"`` or ``"otter"``) under ``out``; returns the files written."""
    if format not in FORMATS:
        raise ValueError(f"format={format!r}: choose one of {', '.join(FORMATS)}.")
    paths = [Path(p) for p in notebooks] if notebooks else sorted(nbtools.NOTEBOOKS.glob("*.ipynb"))
    if not paths:
        raise ValueError("notebooks=[]: no solution notebooks to export.")
    written = []
    for path in paths:
        if path.suffix != ".ipynb" or not path.is_file():
            raise ValueError(f"notebooks: {path} is not a notebook file (.ipynb).")
        nb = nbformat.read(path, as_version=4)
        if format == "nbgrader":
            target = out / "nbgrader" / "source" / path.stem / path.name
            converted = nbgrader_notebook(nb, str(path))
        else:
            target = out / "otter" / path.name
            converted = otter_notebook(nb, str(path))
        target.parent.mkdir(parents=True, exist_ok=True)
        nbformat.write(converted, target)
        written.append(target)
    if format == "nbgrader":
        config = out / "nbgrader" / "nbgrader_config.py"
        config.write_text(NBGRADER_CONFIG % {"fast": settings.FAST_ENV, "course": COURSE_ID})
        written.insert(0, config)
    return written
