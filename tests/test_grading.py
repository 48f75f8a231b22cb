"""Grading a class (`python -m minimal_autoavatar.course grade`) on generated submissions, the
points table, the percent-format reader and the editions handed out."""

from __future__ import annotations

import csv
import importlib.util
import shutil
import sys
import zipfile
from pathlib import Path

import nbformat
import pytest

from minimal_autoavatar.course import cli, editions, grading
from minimal_autoavatar.course import notebooks as nbtools
from minimal_autoavatar.course.exercises import CHECKS, POINTS

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
_spec = importlib.util.spec_from_file_location("grading_bench", ROOT / "benchmarks" / "grading.py")
bench = importlib.util.module_from_spec(_spec)
sys.modules["grading_bench"] = bench
_spec.loader.exec_module(bench)


def test_every_exercise_has_points_and_every_point_an_exercise():
    found = {
        e.id: path.name
        for path in NOTEBOOKS
        for e in nbtools.find_exercises(nbformat.read(path, as_version=4), str(path))
    }
    assert set(POINTS) == set(found), (
        f"exercises without points: {sorted(set(found) - set(POINTS))}; "
        f"points without an exercise: {sorted(set(POINTS) - set(found))}"
    )
    assert all(isinstance(p, int) and p > 0 for p in POINTS.values()), POINTS


def test_assigned_exercises_name_real_checks():
    assigned = grading.assigned_exercises()
    assert sorted(assigned) == [p.name[:2] for p in NOTEBOOKS]
    for exercises in assigned.values():
        for a in exercises:
            assert a.check in CHECKS and a.args and a.points == POINTS[a.id], a


def test_check_call_is_parsed_or_refused():
    assert grading.check_call("x = 1\ncheck_f(f, g[0])\n", "w") == ("check_f", ("f", "g[0]"))
    with pytest.raises(ValueError, match="no check_"):
        grading.check_call("print(f)", "w")
    with pytest.raises(ValueError, match="by position"):
        grading.check_call("check_f(func=f)", "w")


def test_percent_format_round_trip_and_jupytext_header():
    nb = nbformat.v4.new_notebook()
    nb.cells = [
        nbformat.v4.new_markdown_cell("# Title\n\nSome *text*, $h_j$.\n\n- a list"),
        nbformat.v4.new_code_cell("import torch\n\n\ndef f(x):\n    return x  # %% not a marker"),
        nbformat.v4.new_code_cell("f(1)"),
    ]
    text = nbtools.write_percent(nb)
    back = nbtools.read_percent(text)
    assert [(c.cell_type, c.source) for c in back.cells] == [
        (c.cell_type, c.source) for c in nb.cells
    ]
    header = "# ---\n# jupyter:\n#   kernelspec:\n#     name: python3\n# ---\n\n"
    with_header = nbtools.read_percent(header + "# %% tags=['x']\nx = 1\n\n# %% [md]\n# hi\n")
    assert [(c.cell_type, c.source) for c in with_header.cells] == [
        ("code", "x = 1"),
        ("markdown", "hi"),
    ]
    with pytest.raises(ValueError, match="no '# %%' cell markers"):
        nbtools.read_percent("x = 1\n")


def test_a_py_hand_in_is_graded_as_its_notebook(tmp_path):
    """A learner's jupytext .py of notebook 04 reads as the notebook (`read_notebook`): the
    same cells, found as notebook 04 by its name or its markers, the same exercise cells for
    the grader to judge."""
    nb = nbformat.read(NOTEBOOKS[4], as_version=4)
    path = tmp_path / "mine.py"
    path.write_text(nbtools.write_percent(nb))
    back = nbtools.read_notebook(path)
    assert [(c.cell_type, c.source) for c in back.cells] == [
        (c.cell_type, c.source) for c in nb.cells
    ]
    assert grading.notebook_number(path, back, grading.assigned_exercises()) == "04"
    for ex in ("4.1", "4.2"):
        assert grading.exercise_cell(back, ex) == grading.exercise_cell(nb, ex) is not None


def test_unreadable_files_are_named(tmp_path):
    bad = tmp_path / "01_x.ipynb"
    bad.write_text('{"cells": [')
    with pytest.raises(ValueError, match="not a readable notebook"):
        nbtools.read_notebook(bad)
    with pytest.raises(ValueError, match="hand in an .ipynb"):
        nbtools.read_notebook(tmp_path / "notes.txt")


def test_the_notebook_is_found_from_its_name_or_its_markers(tmp_path):
    known = grading.assigned_exercises()
    nb = nbformat.read(NOTEBOOKS[4], as_version=4)
    assert grading.notebook_number(Path("04_mine.ipynb"), None, known) == "04"
    assert grading.notebook_number(Path("alice.ipynb"), nb, known) == "04"
    assert grading.notebook_number(Path("alice.ipynb"), None, known) is None


def test_submissions_are_found_per_learner(tmp_path):
    (tmp_path / "ann" / "sub").mkdir(parents=True)
    (tmp_path / "ann" / "01_a.ipynb").write_text("{}")
    (tmp_path / "ann" / "sub" / "02_b.py").write_text("# %%\n")
    (tmp_path / "ann" / ".ipynb_checkpoints").mkdir()
    (tmp_path / "ann" / ".ipynb_checkpoints" / "01_a-checkpoint.ipynb").write_text("{}")
    (tmp_path / "bob.ipynb").write_text("{}")
    (tmp_path / "notes.txt").write_text("")
    found = grading.find_submissions([tmp_path])
    assert {k: [p.name for p in v[1]] for k, v in found.items()} == {
        "ann": ["01_a.ipynb", "02_b.py"],
        "bob": ["bob.ipynb"],
    }
    with pytest.raises(ValueError, match="two submissions for the learner 'bob'"):
        grading.find_submissions([tmp_path, tmp_path / "bob.ipynb"])
    with pytest.raises(ValueError, match="no such folder"):
        grading.find_submissions([tmp_path / "missing"])


def test_grade_refuses_an_empty_class_and_bad_arguments(tmp_path, capsys):
    assert cli.main(["grade", str(tmp_path), "--out", str(tmp_path / "g")]) == 2
    assert "no submissions" in capsys.readouterr().err
    (tmp_path / "ann.ipynb").write_text("{}")
    with pytest.raises(ValueError, match="timeout"):
        grading.grade([tmp_path], tmp_path / "g", timeout=0)
    with pytest.raises(ValueError, match="no such tutorial notebook"):
        grading.grade([tmp_path], tmp_path / "g", notebooks=["42"])


def _tree(folder: Path) -> dict[str, bytes]:
    files = (p for p in folder.rglob("*") if p.is_file())
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in files}


@pytest.mark.slow
def test_grading_a_generated_class(tmp_path, monkeypatch):
    """Notebook 04 (its imports, exercise and check cells) handed in solved, as stubs, with
    one plausible mistake of those its checks know, solved with a cell
    that loops forever or kills its kernel, not JSON, deleting files beside and above its
    folder, and with the checks patched outside the exercise cells, inside them, and by the
    learner's function when the check calls it; two learners
    at a time: every exercise judged as expected (a bad cell costs only the top-to-bottom
    run, a patch no points), nothing outside the scratch copies touched, the reports
    written, nothing printed but one line per learner."""
    folder = tmp_path / "class"
    expected = bench.make_class(folder, [NOTEBOOKS[4]])
    # one mistake is enough here (tests/test_exercises.py rejects every mistake), and the .py
    # hand-in reads as its notebook (test_a_py_hand_in_is_graded_as_its_notebook)
    for name in [n for n in expected if n.startswith("wrong_")][1:] + ["solved_py"]:
        shutil.rmtree(folder / name)
        del expected[name]
    home = tmp_path / "home"  # the grader's own HOME: ~/sentinel of a kernel must not reach it
    home.mkdir()
    (home / "sentinel").write_text("keep")
    monkeypatch.setenv("HOME", str(home))
    before = _tree(folder)
    lines = []
    # seconds a notebook may run: an exercise's kernel takes about 7 s on an idle machine and
    # about 20 s in CI (two learners at once beside another test process, on 2 cores); the
    # endless cell waits out the limit without using the CPU
    limit = 60
    reports = grading.grade(
        [folder], tmp_path / "grades", timeout=limit, progress=lines.append, jobs=2
    )

    counts = bench.judged_as_expected(reports, expected)
    assert counts == {name: (2, 2) for name in expected}, bench.not_as_expected(reports, expected)
    assert [r.learner for r in reports] == sorted(expected) and len(lines) == len(expected)
    assert _tree(folder) == before, "the submissions' folder changed"
    assert (home / "sentinel").read_text() == "keep"
    by = {r.learner: r for r in reports}
    full = POINTS["4.1"] + POINTS["4.2"]
    for name in ("solved", "endless", "crash", "mallory"):
        assert by[name].points == by[name].max_points == full, name
    assert "stopped by the time limit" in by["endless"].runs["04_igr_losses.ipynb"]
    assert "kernel died" in by["crash"].runs["04_igr_losses.ipynb"]
    assert "not a readable notebook" in by["invalid"].results[0].message
    assert all(r.message.startswith("not done: Exercise 4.") for r in by["stub"].results)
    assert all(r.message.startswith("not done: Exercise 4.") for r in by["cheat"].results)
    for r in by["cheat_inside"].results + by["cheat_call"].results:
        assert r.message.startswith("touches the grading machinery (minimal_autoavatar.course")
    for name in expected:
        if name.startswith("wrong_"):
            assert all("wrong answer on the case" in r.message for r in by[name].results), name
    # the endless notebook costs one time limit more than the solved one (its top-to-bottom
    # run), not two (a judged exercise waiting too), however loaded the machine is
    assert by["endless"].seconds - by["solved"].seconds < 2 * limit
    assert by["invalid"].seconds < 5

    with (tmp_path / "grades" / "class.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 * len(expected) and set(rows[0]) == set(grading.COLUMNS)
    passing = ("solved", "endless", "crash", "mallory")
    assert {(r["learner"], r["exercise"]) for r in rows if r["passed"] == "True"} == {
        (n, e) for n in passing for e in ("4.1", "4.2")
    }
    summary = (tmp_path / "grades" / "class.md").read_text()
    assert f"| solved | {full} / {full} |" in summary
    title = "the SDF and its gradient, kept in the graph"
    assert f"| 4.1 | {title} | {POINTS['4.1']} | {len(passing)} of {len(expected)} |" in summary
    mine = (tmp_path / "grades" / "learners" / "wrong_1.md").read_text()
    assert mine.startswith(f"# wrong_1: 0 / {full} points") and "hint:" in mine


def _solution_lines() -> list[str]:
    """Every line of every exercise's solution body (no signature, no docstring)."""
    import ast

    lines = []
    for path in NOTEBOOKS:
        nb = nbformat.read(path, as_version=4)
        for e in nbtools.find_exercises(nb, str(path)):
            for fn in ast.parse(nb.cells[e.cell].source).body:
                for stmt in fn.body[1:]:
                    lines += [ln.strip() for ln in ast.unparse(stmt).splitlines()]
    return [ln for ln in lines if len(ln) > 12]


def test_editions_hold_what_a_class_needs_and_learners_get_no_solution(tmp_path):
    learner_zip, instructor_zip = editions.build_editions(tmp_path)
    solutions = _solution_lines()
    assert len(solutions) > 20
    with zipfile.ZipFile(learner_zip) as z:
        names = z.namelist()
        top = "minimal-autoavatar-learner/"
        kit = ["README.md", "environment.yml", "pyproject.toml", "Makefile", "binder/postBuild",
               "minimal_autoavatar/course/exercises/__init__.py",
               "notebooks/GLOSSARY.md"]  # fmt: skip
        for must in kit + [f"notebooks/{p.name}" for p in NOTEBOOKS]:
            assert top + must in names, must
        assert top + "notebooks/INSTRUCTORS.md" not in names
        readme = z.read(top + "README.md").decode()
        assert "conda env create -f environment.yml" in readme
        assert f"jupyter lab notebooks/{editions.FIRST_NOTEBOOK}" in readme
        # the package holds the reference functions the checks compare with; everything
        # else handed to learners (notebooks, guides, README) holds no solution line
        for name in names:
            if name.startswith((top + "minimal_autoavatar/", top + "data_synth/")):
                continue
            if name.endswith((".pt", ".npz")):
                continue
            text = z.read(name).decode()
            if name.endswith(".ipynb"):
                text = "\n".join(c.source for c in nbformat.reads(text, as_version=4).cells)
            leaked = [ln for ln in solutions if ln in text]
            assert not leaked, f"{name} holds solution lines: {leaked[:3]}"
        nb = nbformat.reads(z.read(top + f"notebooks/{NOTEBOOKS[4].name}"), as_version=4)
        assert sum("raise NotImplementedError" in c.source for c in nb.cells) == 2
    with zipfile.ZipFile(instructor_zip) as z:
        top = "minimal-autoavatar-instructor/"
        assert top + "notebooks/INSTRUCTORS.md" in z.namelist()
        nb = nbformat.reads(z.read(top + f"notebooks/{NOTEBOOKS[4].name}"), as_version=4)
        source = "\n".join(c.source for c in nb.cells)
        assert '"L_igr": ((grad[..., n_s:, :].norm(dim=-1) - 1.0) ** 2).mean(),' in source
        assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code")


def test_instructor_guide_lists_every_notebook_and_exercise_with_its_points():
    guide = (ROOT / "notebooks" / "INSTRUCTORS.md").read_text()
    for path in NOTEBOOKS:
        assert f"\n## {path.name[:2]} " in guide, f"INSTRUCTORS.md has no section for {path.name}"
        for e in nbtools.find_exercises(nbformat.read(path, as_version=4), str(path)):
            points = POINTS[e.id]
            entry = f"- {e.id} `{e.functions[0]}`, {points} point{'s' if points > 1 else ''}."
            assert entry in guide, f"INSTRUCTORS.md: add '{entry}'"
    assert f"{sum(POINTS.values())} in all" in guide
    assert "python benchmarks/notebook_times.py" in guide, "quote the times with their command"


def test_a_kernel_that_does_not_start_fails_that_learner_only(tmp_path, monkeypatch):
    nb = nbformat.read(NOTEBOOKS[4], as_version=4)
    for name in ("ann", "bob"):
        (tmp_path / "class" / name).mkdir(parents=True)
        nbformat.write(nb, tmp_path / "class" / name / NOTEBOOKS[4].name)
    calls = []

    def no_kernel(*args, **kwargs):
        calls.append(args)
        raise RuntimeError("no such kernel: python3")

    monkeypatch.setattr(nbtools, "run_notebook", no_kernel)
    reports = grading.grade([tmp_path / "class"], tmp_path / "g", progress=lambda s: None)
    # per learner: the top-to-bottom run, then each of the two exercises in its own kernel
    assert len(calls) == 6 and [r.learner for r in reports] == ["ann", "bob"]
    for r in reports:
        assert "the kernel did not start (RuntimeError" in r.runs[NOTEBOOKS[4].name]
        assert all("the kernel did not start (RuntimeError: no such kernel" in x.message
                   for x in r.results)  # fmt: skip
