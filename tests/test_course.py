"""The solution -> learner notebook machinery, on a fixture notebook."""

from __future__ import annotations

import shutil
from pathlib import Path

import nbformat
import pytest

from minimal_autoavatar.course import cli
from minimal_autoavatar.course import notebooks as nbtools

FIXTURE = Path(__file__).parent / "fixtures" / "exercise_fixture.ipynb"


def _nb(*cells):
    nb = nbformat.v4.new_notebook()
    nb.metadata["kernelspec"] = {
        "name": "python3",
        "display_name": "Python 3",
        "language": "python",
    }
    nb.cells = [nbformat.v4.new_code_cell(c) for c in cells]
    return nb


def test_find_exercises_on_fixture():
    nb = nbformat.read(FIXTURE, as_version=4)
    (e,) = nbtools.find_exercises(nb)
    assert (e.id, e.functions, e.check_cell) == ("0.1", ("quat_mul",), e.cell + 1)


def test_stub_keeps_signature_and_docstring_and_drops_the_solution():
    src = (
        "# EXERCISE 2.3: a thing\n# HINT: think of g.\n"
        "@staticmethod\n"
        'def f(x, y: int = 3, *, z=None):\n    """Doc of f."""\n    secret = x * 41\n'
        "    return secret\n\n\n"
        'def h(a):\n    """Doc of h."""\n    return a + 1\n'
    )
    out = nbtools.stub_source(src, "2.3")
    ns: dict = {}
    exec(out, ns)  # the stub is valid Python
    assert "secret" not in out and "41" not in out and "a + 1" not in out
    assert out.startswith("# EXERCISE 2.3: a thing\n# HINT: think of g.")
    assert "def f(x, y: int=3, *, z=None):" in out and '"""Doc of f."""' in out
    with pytest.raises(NotImplementedError, match=r"Exercise 2.3: implement h\(\)"):
        ns["h"](1)


@pytest.mark.parametrize(
    ("cells", "match"),
    [
        (("# EXERCISE 1.1: x\nA = 3\ndef f():\n    'd'\n", "check_f(f)"), "only function"),
        (("# EXERCISE 1.1: x\ndef f():\n    return 1\n", "check_f(f)"), "docstring"),
        (("# EXERCISE 1.1: x\ndef f():\n    'd'\n", "print(f())"), "check_"),
        (("# EXERCISE 1.1: x\ndef f():\n    'd'\n", "check_f(f)",
          "# EXERCISE 1.1: y\ndef g():\n    'd'\n", "check_g(g)"), "repeat"),
    ],
)  # fmt: skip
def test_malformed_exercises_are_refused(cells, match):
    with pytest.raises(ValueError, match=match):
        nbtools.find_exercises(_nb(*cells))


def test_build_learner_cli_and_strip(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    nb = nbformat.read(FIXTURE, as_version=4)
    nb.cells[-1].outputs = [nbformat.v4.new_output("stream", text="4\n")]
    nb.cells[-1].execution_count = 7
    nbformat.write(nb, src / "fx.ipynb")
    assert cli.main(["build-learner", "--out", str(tmp_path / "out"), str(src / "fx.ipynb")]) == 0
    learner = nbformat.read(tmp_path / "out" / "fx.ipynb", as_version=4)
    code = [c for c in learner.cells if c.cell_type == "code"]
    assert all(not c.outputs and c.execution_count is None for c in code)
    assert "aw * bw" not in learner.cells[3].source
    assert "NotImplementedError" in learner.cells[3].source
    assert cli.main(["strip", str(src / "fx.ipynb")]) == 0
    stripped = nbformat.read(src / "fx.ipynb", as_version=4)
    assert not stripped.cells[-1].outputs and stripped.cells[-1].execution_count is None


def test_check_learner_accepts_stubs_and_refuses_solutions_and_other_errors(tmp_path):
    learner = tmp_path / "learner"
    nbtools.build_learner(learner, [FIXTURE])
    assert nbtools.check_learner(sorted(learner.glob("*.ipynb"))) == []

    solution = tmp_path / "solution"
    solution.mkdir()
    shutil.copy(FIXTURE, solution)
    (problem,) = nbtools.check_learner([solution / FIXTURE.name])
    assert "did not raise NotImplementedError" in problem

    nb = nbformat.read(learner / FIXTURE.name, as_version=4)
    nb.cells[-1].source = "1 / 0"
    nbformat.write(nb, learner / FIXTURE.name)
    (problem,) = nbtools.check_learner([learner / FIXTURE.name])
    assert "ZeroDivisionError" in problem
