"""The notebooks exported for nbgrader and otter-grader (`python -m minimal_autoavatar.course
export`): their markers, metadata and points, and, where the tools are installed (the
``grading`` extra), both graders end to end on a generated class, against ``course grade``."""

from __future__ import annotations

import ast
import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import nbformat
import pytest

from minimal_autoavatar import settings
from minimal_autoavatar.course import cli, export, grading
from minimal_autoavatar.course import notebooks as nbtools
from minimal_autoavatar.course.exercises import POINTS

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
_spec = importlib.util.spec_from_file_location("grading_bench", ROOT / "benchmarks" / "grading.py")
bench = importlib.util.module_from_spec(_spec)
sys.modules.setdefault("grading_bench", bench)
_spec.loader.exec_module(bench)

SOLUTION = {"nbgrader": ("### BEGIN SOLUTION", "### END SOLUTION"),
            "otter": ("# BEGIN SOLUTION", "# END SOLUTION")}  # fmt: skip


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("export")
    for format in export.FORMATS:
        export.export(out, None, format)
    return out


def _released(source: str, format: str) -> str:
    """What the tool hands the learner: every solution region replaced by a stub line."""
    begin, end = (re.escape(m) for m in SOLUTION[format])
    return re.sub(rf"^([ \t]*){begin}\n.*?^[ \t]*{end}$", r"\1...", source, flags=re.M | re.S)


def _solution_lines(nb: nbformat.NotebookNode, path: Path) -> list[str]:
    """Every line of every exercise's solution body (no signature, no docstring)."""
    lines = []
    for e in nbtools.find_exercises(nb, str(path)):
        for fn in ast.parse(nb.cells[e.cell].source).body:
            for stmt in fn.body[1:]:
                lines += [ln.strip() for ln in ast.unparse(stmt).splitlines()]
    return [ln for ln in lines if len(ln) > 12]


def test_solution_regions_hold_each_body_after_its_docstring():
    source = (
        "# EXERCISE 9.1: two functions\n# a comment the learner keeps\n"
        'def f(x):\n    """Doc."""\n    # the idea\n    y = x + 1\n    return y\n'
        "    # a note on the answer\n\n\n"
        'def g(x):\n    """Doc of g,\n    two lines."""\n\n    def inner(z):\n'
        "        return z\n\n    return inner(x)\n"
    )
    marked = export.solution_regions(source, "# BEGIN SOLUTION", "# END SOLUTION")
    assert marked == (
        "# EXERCISE 9.1: two functions\n# a comment the learner keeps\n"
        'def f(x):\n    """Doc."""\n    # BEGIN SOLUTION\n    # the idea\n    y = x + 1\n'
        "    return y\n    # a note on the answer\n    # END SOLUTION\n\n\n"
        'def g(x):\n    """Doc of g,\n    two lines."""\n    # BEGIN SOLUTION\n\n'
        "    def inner(z):\n        return z\n\n    return inner(x)\n    # END SOLUTION\n"
    )
    ast.parse(marked)
    assert "y = x + 1" not in _released(marked, "otter") and "inner" not in _released(
        marked, "otter"
    )
    with pytest.raises(ValueError, match=r"f\(\) has a docstring and no body"):
        export.solution_regions('def f():\n    """Doc."""\n', "B", "E")


def test_nbgrader_source_notebooks_mark_solutions_and_grade_the_checks(exported):
    course = exported / "nbgrader"
    compile((course / "nbgrader_config.py").read_text(), "nbgrader_config.py", "exec")
    total, ids = 0, []
    for path in NOTEBOOKS:
        solution = nbformat.read(path, as_version=4)
        nb = nbformat.read(course / "source" / path.stem / path.name, as_version=4)
        exercises = nbtools.find_exercises(nb, path.name)  # the markers survive
        assert [e.id for e in exercises] == [
            e.id for e in nbtools.find_exercises(solution, path.name)
        ]
        assert len(nb.cells) == len(solution.cells)
        for e in exercises:
            cell, test = nb.cells[e.cell], nb.cells[e.check_cell]
            assert cell.metadata["nbgrader"] == {
                "grade": False, "grade_id": f"exercise_{e.id.replace('.', '_')}",
                "locked": False, "schema_version": 3, "solution": True, "task": False,
            }  # fmt: skip
            assert cell.source.count("### BEGIN SOLUTION") == len(e.functions)
            assert cell.source.count("### END SOLUTION") == len(e.functions)
            meta = test.metadata["nbgrader"]
            assert meta == {
                "grade": True, "grade_id": f"check_{e.id.replace('.', '_')}", "locked": True,
                "points": POINTS[e.id], "schema_version": 3, "solution": False, "task": False,
            }  # fmt: skip
            check, args = grading.check_call(solution.cells[e.check_cell].source, e.id)
            assert test.source.endswith(solution.cells[e.check_cell].source)
            hidden = test.source.split("### END HIDDEN TESTS\n")[0]
            assert f"from minimal_autoavatar.course.exercises import {check}" in hidden
            total += meta["points"]
            ids += [cell.metadata["nbgrader"]["grade_id"], meta["grade_id"]]
        others = {i for e in exercises for i in (e.cell, e.check_cell)}
        for i, (mine, theirs) in enumerate(zip(nb.cells, solution.cells, strict=True)):
            if i not in others:  # the rest of the notebook as it is
                assert (mine.cell_type, mine.source) == (theirs.cell_type, theirs.source)
                assert "nbgrader" not in mine.metadata
        released = "\n".join(_released(c.source, "nbgrader") for c in nb.cells)
        assert _solution_lines(solution, path), path.name
        leaked = [ln for ln in _solution_lines(solution, path) if ln in released]
        assert not leaked, f"{path.name}: solution lines outside the solution regions: {leaked}"
    assert total == sum(POINTS.values())
    assert len(set(ids)) == len(ids)


def _flat(text: str) -> dict:
    """A flat YAML mapping of names, integers and booleans (a question's or a test's
    configuration), read without PyYAML."""
    out = {}
    for line in text.strip().splitlines():
        if line.startswith("#"):
            continue
        key, value = (s.strip() for s in line.split(":", 1))
        out[key] = {"true": True, "false": False}.get(
            value, int(value) if value.isdigit() else value
        )
    return out


def test_otter_assignment_config_parses_as_yaml(exported):
    yaml = pytest.importorskip("yaml", reason="PyYAML (otter-grader's dependency) is not installed")
    for path in NOTEBOOKS:
        nb = nbformat.read(exported / "otter" / path.name, as_version=4)
        assert nb.cells[0].cell_type == "raw" and nb.cells[0].source.startswith("# ASSIGNMENT")
        config = yaml.safe_load(nb.cells[0].source)
        assert config["name"] == path.stem and config["tests"] == {
            "files": False,
            "ok_format": False,
        }
        assert config["generate"]["pdf"] is False and config["export_cell"] is False
        for cell in nb.cells[1:]:
            if cell.cell_type == "raw" and cell.source.startswith("# BEGIN QUESTION"):
                assert yaml.safe_load(cell.source) == _flat(cell.source)
            if cell.source.startswith('""" # BEGIN TEST CONFIG'):
                head = cell.source.split('""" # END TEST CONFIG')[0].split("\n", 1)[1]
                assert yaml.safe_load(head) == _flat(head)


def test_otter_master_notebooks_hold_a_question_per_exercise(exported):
    total = 0
    for path in NOTEBOOKS:
        solution = nbformat.read(path, as_version=4)
        nb = nbformat.read(exported / "otter" / path.name, as_version=4)
        assert nb.cells[0].cell_type == "raw" and nb.cells[0].source.startswith("# ASSIGNMENT")
        raw = [c.source.split("\n", 1)[0] for c in nb.cells if c.cell_type == "raw"][1:]
        exercises = nbtools.find_exercises(solution, path.name)
        block = ["# BEGIN QUESTION", "# BEGIN SOLUTION", "# END SOLUTION", "# BEGIN TESTS",
                 "# END TESTS", "# END QUESTION"]  # fmt: skip
        assert raw == block * len(exercises)
        for e in exercises:
            question = next(
                c for c in nb.cells
                if c.cell_type == "raw" and f"name: exercise_{e.id.replace('.', '_')}" in c.source
            )  # fmt: skip
            meta = _flat(question.source)
            assert meta["points"] == POINTS[e.id]
            total += meta["points"]
            i = nb.cells.index(question)
            cell = nb.cells[i + 2]
            assert nbtools.MARKER.match(cell.source.split("\n", 1)[0])["id"] == e.id
            assert cell.source.count("# BEGIN SOLUTION") == len(e.functions)
            public, hidden = nb.cells[i + 5], nb.cells[i + 6]
            configs = []
            for test in (public, hidden):
                head, body = test.source.split('""" # END TEST CONFIG\n')
                configs.append(_flat(head.split("\n", 1)[1]))
                tree = ast.parse(body)
                assert len(tree.body) == 1 and isinstance(tree.body[0], ast.FunctionDef)
                assert [a.arg for a in tree.body[0].args.args] == ["env"]
            assert configs == [{"points": 0, "hidden": False},
                               {"points": POINTS[e.id], "hidden": True}]  # fmt: skip
            check, _ = grading.check_call(solution.cells[e.check_cell].source, e.id)
            assert f"from minimal_autoavatar.course.exercises import {check}" in hidden.source
        kept = [(c.cell_type, c.source) for c in nb.cells if c.cell_type != "raw"]
        kept = [k for k in kept if not k[1].startswith(('""" # BEGIN TEST CONFIG', "# EXERCISE"))]
        others = {i for e in exercises for i in (e.cell, e.check_cell)}
        assert kept == [(c.cell_type, c.source) for i, c in enumerate(solution.cells)
                        if i not in others]  # fmt: skip
        released = "\n".join(_released(c.source, "otter") for c in nb.cells)
        leaked = [ln for ln in _solution_lines(solution, path) if ln in released]
        assert not leaked, f"{path.name}: solution lines outside the solution regions: {leaked}"
    assert total == sum(POINTS.values())


def test_the_command_line_exports_and_refuses_what_it_cannot(tmp_path, capsys):
    nb = str(NOTEBOOKS[4])
    assert cli.main(["export", "--format", "otter", "--out", str(tmp_path), nb]) == 0
    assert (tmp_path / "otter" / NOTEBOOKS[4].name).is_file()
    assert cli.main(["export", "--format", "nbgrader", "--out", str(tmp_path), nb]) == 0
    assert "wrote" in capsys.readouterr().out
    source = tmp_path / "nbgrader" / "source" / NOTEBOOKS[4].stem / NOTEBOOKS[4].name
    first = source.read_bytes()
    assert cli.main(["export", "--format", "nbgrader", "--out", str(tmp_path), nb]) == 0
    assert source.read_bytes() == first, "exporting twice writes the same bytes"
    assert cli.main(["export", "--format", "otter", "--out", str(tmp_path), "x.txt"]) == 2
    assert "not a notebook file" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["export", "--format", "moodle", "--out", str(tmp_path)])
    with pytest.raises(ValueError, match="format='moodle'"):
        export.export(tmp_path, [NOTEBOOKS[4]], "moodle")


# --- end to end: the real tools on a generated class -----------------------------------

LEARNERS = ("solved", "stub", "wrong_1", "half")  # half: 4.1 solved, 4.2 with wrong_2's mistake


def _tools() -> Path:
    """The folder of the grading extra's executables (beside this Python), or skip."""
    pytest.importorskip("nbgrader", reason="nbgrader is not installed (pip install '.[grading]')")
    pytest.importorskip("otter", reason="otter-grader is not installed (pip install '.[grading]')")
    bindir = Path(sys.executable).parent
    for tool in ("nbgrader", "otter", "alembic"):  # nbgrader's gradebook calls alembic
        if shutil.which(tool, path=str(bindir)) is None:
            pytest.skip(f"{tool} is not beside {sys.executable} (pip install '.[grading]')")
    return bindir


def _as_submission(handed_out: Path, learner: Path) -> nbformat.NotebookNode:
    """The tool's learner notebook with each exercise cell replaced by the learner's own
    (as a learner working in it would hand it in): the same answers `course grade` judges."""
    nb = nbformat.read(handed_out, as_version=4)
    theirs = nbtools.read_notebook(learner)
    for cell in nb.cells:
        marker = nbtools.MARKER.match(cell.source.lstrip().split("\n", 1)[0])
        if cell.cell_type == "code" and marker:
            answer = grading.exercise_cell(theirs, marker["id"])
            if answer is not None:
                cell.source = answer
    return nb


def _run(args: list[str], cwd: Path, env: dict[str, str]) -> None:
    done = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, f"{' '.join(args)}:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"


@pytest.mark.slow
def test_nbgrader_and_otter_give_the_points_course_grade_gives(tmp_path, monkeypatch):
    """Notebook 04, cut as benchmarks/grading.py cuts it, exported for both tools; learners
    who handed it in solved, as stubs, with plausible mistakes, and with the first exercise
    solved and the second mistaken; graded by `course grade`, by nbgrader (generate_assignment,
    autograde) and by otter (otter assign, otter run, no Docker): the same points for every
    exercise, and no solution line in what either tool hands out. The learners with cells
    outside the exercises or patched checks (endless, crash, mallory, cheat*) are left out:
    the tools run the whole notebook in one kernel and grade in it, so such cells change their
    grades, where `course grade` judges each exercise in a kernel of its own."""
    bindir = _tools()
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env[settings.FAST_ENV] = "1"
    env["PATH"] = f"{bindir}{os.pathsep}{env.get('PATH', '')}"
    monkeypatch.setenv("PATH", env["PATH"])
    path = NOTEBOOKS[4]
    solution = nbformat.read(path, as_version=4)
    cut = tmp_path / "cut" / path.name
    cut.parent.mkdir()
    nbformat.write(bench._trim(solution, nbtools.find_exercises(solution, str(path))), cut)
    folder = tmp_path / "class"
    expected = bench.make_class(folder, [cut])
    half = nbformat.read(folder / "solved" / cut.name, as_version=4)
    mistakes = nbformat.read(folder / "wrong_2" / cut.name, as_version=4)
    ids = [e.id for e in nbtools.find_exercises(half, cut.name)]
    for e in nbtools.find_exercises(half, cut.name)[1:]:
        half.cells[e.cell].source = grading.exercise_cell(mistakes, e.id)
    (folder / "half").mkdir()
    nbformat.write(half, folder / "half" / cut.name)
    for name in set(expected) - set(LEARNERS):
        shutil.rmtree(folder / name)

    # course grade
    reports = grading.grade(
        [folder], tmp_path / "grades", timeout=60, progress=lambda s: None, jobs=2
    )
    ours = {r.learner: {x.exercise: x.points for x in r.results} for r in reports}
    assert ours["solved"] == {i: POINTS[i] for i in ids}, ours
    assert ours["half"] == {i: POINTS[i] if i == ids[0] else 0 for i in ids}, ours

    # nbgrader: a course folder, the release, one submission per learner, the autograder
    out = tmp_path / "export"
    export.export(out, [cut], "nbgrader")
    course, assignment = out / "nbgrader", cut.stem
    _run([str(bindir / "nbgrader"), "generate_assignment", assignment], course, env)
    release = course / "release" / assignment / cut.name
    solution_lines = _solution_lines(nbformat.read(cut, as_version=4), cut)
    handed_out = "\n".join(c.source for c in nbformat.read(release, as_version=4).cells)
    assert not [ln for ln in solution_lines if ln in handed_out], "nbgrader's release leaks"
    from nbgrader.api import Gradebook

    with Gradebook(f"sqlite:///{course / 'gradebook.db'}") as gb:
        for learner in LEARNERS:
            gb.update_or_create_student(learner)
    for learner in LEARNERS:
        target = course / "submitted" / learner / assignment / cut.name
        target.parent.mkdir(parents=True)
        nbformat.write(_as_submission(release, folder / learner / cut.name), target)
    _run([str(bindir / "nbgrader"), "autograde", assignment], course, env)
    with Gradebook(f"sqlite:///{course / 'gradebook.db'}") as gb:
        theirs = {
            learner: {
                i: gb.find_grade(
                    f"check_{i.replace('.', '_')}", cut.stem, assignment, learner
                ).score  # fmt: skip
                for i in ids
            }
            for learner in LEARNERS
        }
    assert theirs == ours, f"nbgrader {theirs}, course grade {ours}"

    # otter: the master notebook, otter assign, otter run on each learner's notebook
    export.export(out, [cut], "otter")
    master = out / "otter" / cut.name
    _run([str(bindir / "otter"), "assign", str(master), "dist"], master.parent, env)
    (zipped,) = (master.parent / "dist" / "autograder").glob("*.zip")
    student = master.parent / "dist" / "student" / cut.name
    handed_out = "\n".join(c.source for c in nbformat.read(student, as_version=4).cells)
    assert not [ln for ln in solution_lines if ln in handed_out], "otter's student notebook leaks"
    otter = {}
    for learner in LEARNERS:
        work = tmp_path / "otter" / learner
        work.mkdir(parents=True)
        nbformat.write(_as_submission(student, folder / learner / cut.name), work / cut.name)
        _run([str(bindir / "otter"), "run", "--no-logo", "-a", str(zipped), "-o", str(work),
              str(work / cut.name)], work, env)  # fmt: skip
        tests = json.loads((work / "results.json").read_text())["tests"]
        scores = {t["name"]: t.get("score") for t in tests}
        otter[learner] = {i: scores[f"exercise_{i.replace('.', '_')}"] for i in ids}
    assert otter == ours, f"otter {otter}, course grade {ours}"
    print(json.dumps({"course grade": ours, "nbgrader": theirs, "otter": otter}))
