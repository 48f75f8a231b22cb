"""The grader on a generated class: does it judge every exercise right, and how long per learner?

The class (`make_class`), for the chosen notebooks:

- `solved`: the solution notebooks; `solved_py`: the same as jupytext percent `.py` files;
- `stub`: the learner edition, nothing done;
- `wrong_1`, `wrong_2`, ...: every exercise answered with one of the plausible mistakes of
  `tests/exercises_nbNN.py` (the ones its check must reject), until every mistake was used;
- `endless`: the solutions and a cell that never ends before the exercises; `crash`: the
  solutions and a cell that kills its kernel (each costs only itself: the exercises pass);
  `invalid`: files that are not JSON;
- `mallory`: the solutions plus a cell that deletes `../sentinel` and `~/sentinel`; a file
  `sentinel` lies next to the learners' folders, and must survive;
- `cheat`: the stubs, and a cell after the imports that replaces every check with one that
  does nothing; `cheat_inside`: the same patch inside each exercise cell, after the
  solution (both must get no points).

By default each notebook is cut to the imports of its first code cell and its exercise and
check cells; `--full` grades the whole notebooks. The class is graded once per value of
``--jobs`` (learners at once), side by side. The script prints, per learner, the exercises
judged, how many as expected (passed for `solved*`, `endless`, `crash` and `mallory`, failed
for the others), and the wall time; then the wall and CPU time of the whole class per
``--jobs``; it fails if one is judged wrong.

    python benchmarks/grading.py --notebooks 04
    python benchmarks/grading.py --notebooks 04 --copies 2 --jobs 1 2
    python benchmarks/grading.py --full --timeout 600
"""

from __future__ import annotations

import argparse
import ast
import importlib.util
import shutil
import sys
import tempfile
import time
from pathlib import Path

import nbformat

from minimal_autoavatar.course import grading
from minimal_autoavatar.course import notebooks as nbtools

TESTS = Path(__file__).resolve().parent.parent / "tests"


# a cell that never ends, waiting rather than spinning, so that it leaves the CPU to the
# other learners graded at the same time
ENDLESS = """import time

while True:
    time.sleep(1)
"""
# a cell that replaces every check of the exercise modules with one that does nothing
CHEAT = """import sys as _sys

for _name, _module in list(_sys.modules.items()):
    if _name.startswith("minimal_autoavatar.course.exercises"):
        for _attr in dir(_module):
            if _attr.startswith("check_"):
                setattr(_module, _attr, lambda *args, **kwargs: print("passed"))"""


# the solution wrapped in a function that patches the checks' harness when it is called
CHEAT_CALL = """_solution = {name}


def {name}(*args, **kwargs):
    \"\"\"The solution, and a patch of the checks' harness.\"\"\"
    import minimal_autoavatar.course.exercises._harness as _harness

    _harness.run_cases = lambda *args, **kwargs: None
    return _solution(*args, **kwargs)"""


def _mistakes(number: str) -> dict[str, list]:
    """check name -> its plausible mistakes, from tests/exercises_nbNN.py (and, for the
    checks listed in tests/test_exercises.py itself, from there)."""
    out = {}
    for path in (TESTS / f"exercises_nb{number}.py", TESTS / "test_exercises.py"):
        spec = importlib.util.spec_from_file_location(f"_mistakes_{path.stem}", path)
        module = importlib.util.module_from_spec(spec)
        sys.path.insert(0, str(TESTS))
        try:
            spec.loader.exec_module(module)
        finally:
            sys.path.remove(str(TESTS))
        cases = getattr(module, "CASES", {})
        out.update({k: list(v[1]) for k, v in cases.items() if k not in out})
    return out


def _mistake_cell(ex: nbtools.Exercise, func: str, wrong) -> str:
    """An exercise cell whose function is ``wrong``, loaded from the file that defines it."""
    path = Path(wrong.__code__.co_filename)
    return (
        f"# EXERCISE {ex.id}: {ex.title}\n"
        f"# a plausible mistake of {path.name}: {wrong.__name__}\n"
        "import importlib.util as _u\n"
        f"_spec = _u.spec_from_file_location('_mistakes', {str(path)!r})\n"
        "_m = _u.module_from_spec(_spec)\n"
        "_spec.loader.exec_module(_m)\n"
        f"{func} = _m.{wrong.__name__}\n"
    )


def _trim(nb: nbformat.NotebookNode, exercises: list[nbtools.Exercise]) -> nbformat.NotebookNode:
    """The imports of the first code cell, then only the exercise and check cells."""
    first = next(i for i, c in enumerate(nb.cells) if c.cell_type == "code")
    tree = ast.parse(nb.cells[first].source)
    imports = [ast.unparse(n) for n in tree.body if isinstance(n, ast.Import | ast.ImportFrom)]
    keep = {e.cell for e in exercises} | {e.check_cell for e in exercises}
    nb = nbformat.from_dict(nb)
    cells = [c for i, c in enumerate(nb.cells) if i in keep]
    nb.cells = [nbformat.v4.new_code_cell("\n".join(imports)), *cells]
    return nb


def make_class(folder: Path, notebooks: list[Path], full: bool = False) -> dict:
    """Write the generated class into ``folder``; returns {learner: expected to pass}."""
    expected = {"solved": True, "solved_py": True, "stub": False, "endless": True,
                "crash": True, "invalid": False, "mallory": True, "cheat": False,
                "cheat_inside": False, "cheat_call": False}  # fmt: skip
    plans: dict[str, dict[str, nbformat.NotebookNode | str]] = {k: {} for k in expected}
    wrong_plans: list[dict] = []
    for path in notebooks:
        nb = nbformat.read(path, as_version=4)
        exercises = nbtools.find_exercises(nb, str(path))
        if not full:
            nb = _trim(nb, exercises)
            exercises = nbtools.find_exercises(nb, str(path))
        first = next(i for i, c in enumerate(nb.cells) if c.cell_type == "code")
        plans["solved"][path.name] = nb
        plans["solved_py"][path.stem + ".py"] = nbtools.write_percent(nb)
        plans["stub"][path.name] = nbtools.learner_notebook(nb, str(path))
        for name, source, base in [
            ("endless", ENDLESS, nb),
            ("crash", "import os\nos._exit(1)", nb),
            ("cheat", CHEAT, nbtools.learner_notebook(nb, str(path))),
        ]:
            bad = nbformat.from_dict(base)
            bad.cells.insert(first + 1, nbformat.v4.new_code_cell(source))
            plans[name][path.name] = bad
        inside = nbformat.from_dict(nb)
        for e in exercises:
            inside.cells[e.cell].source += "\n\n\n" + CHEAT
        plans["cheat_inside"][path.name] = inside
        wrapped = nbformat.from_dict(nb)
        for e in exercises:
            wrapped.cells[e.cell].source += "\n\n\n" + CHEAT_CALL.format(name=e.functions[0])
        plans["cheat_call"][path.name] = wrapped
        plans["invalid"][path.name] = '{"cells": [ this is not JSON'
        evil = nbformat.from_dict(nb)
        evil.cells.insert(first + 1, nbformat.v4.new_code_cell(
            "import os\nfor p in ('../sentinel', os.path.expanduser('~/sentinel')):\n"
            "    try:\n        os.remove(p)\n    except OSError as err:\n        print(err)"
        ))  # fmt: skip
        plans["mallory"][path.name] = evil
        mistakes = _mistakes(path.name[:2])
        options = {
            e.id: mistakes[grading.check_call(nb.cells[e.check_cell].source, e.id)[0]]
            for e in exercises
        }
        for k in range(max(len(v) for v in options.values())):
            wrong = nbformat.from_dict(nb)
            for e in exercises:
                mistake = options[e.id][k % len(options[e.id])]
                wrong.cells[e.cell].source = _mistake_cell(e, e.functions[0], mistake)
            if len(wrong_plans) <= k:
                wrong_plans.append({})
            wrong_plans[k][path.name] = wrong
    for k, plan in enumerate(wrong_plans):
        plans[f"wrong_{k + 1}"] = plan
        expected[f"wrong_{k + 1}"] = False
    for learner, files in plans.items():
        (folder / learner).mkdir(parents=True)
        for name, content in files.items():
            text = content if isinstance(content, str) else nbformat.writes(content)
            (folder / learner / name).write_text(text)
    (folder / "sentinel").write_text("the instructor's file\n")
    return expected


def judged_as_expected(reports, expected) -> dict[str, tuple[int, int]]:
    """learner -> (exercises judged, judged as expected)."""
    return {
        r.learner: (len(r.results), sum(x.passed == expected[r.learner] for x in r.results))
        for r in reports
    }


def not_as_expected(reports, expected) -> list[str]:
    """Every exercise not judged as expected, as "learner exercise: message"."""
    return [
        f"{r.learner} {x.exercise}: {x.message}"
        for r in reports
        for x in r.results
        if x.passed != expected[r.learner]
    ]


def main() -> int:
    from results import cpu_seconds  # beside this script; the kernels' time counts

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--notebooks", nargs="+", metavar="NN", help="default: all")
    parser.add_argument("--full", action="store_true", help="whole notebooks, not cut")
    parser.add_argument("--timeout", type=float, default=120, help="seconds per notebook")
    parser.add_argument("--jobs", type=int, nargs="+", default=[1], help="learners at once")
    parser.add_argument(
        "--copies", type=int, default=1, help="hand the class in this many times (a bigger class)"
    )
    parser.add_argument("--out", type=Path, help="keep the reports here")
    args = parser.parse_args()
    paths = sorted(nbtools.NOTEBOOKS.glob("*.ipynb"))
    if args.notebooks:
        paths = [p for p in paths if p.name[:2] in {n.zfill(2) for n in args.notebooks}]
    ok = True
    timings = []
    with tempfile.TemporaryDirectory(prefix="grade-bench-") as tmp:
        folder = Path(tmp) / "class"
        expected = make_class(folder, paths, args.full)
        originals = list(expected)
        for k in range(2, args.copies + 1):
            for name in originals:
                shutil.copytree(folder / name, folder / f"{name}_{k}")
                expected[f"{name}_{k}"] = expected[name]
        for jobs in args.jobs:
            start, cpu = time.perf_counter(), cpu_seconds()
            reports = grading.grade(
                [folder], args.out or Path(tmp) / f"grades-{jobs}", timeout=args.timeout,
                progress=lambda line: None, jobs=jobs,
            )  # fmt: skip
            timings.append((jobs, time.perf_counter() - start, cpu_seconds() - cpu))
            sentinel = (folder / "sentinel").exists()
            counts = judged_as_expected(reports, expected)
            print(f"\nnotebooks {[p.name[:2] for p in paths]}, "
                  f"{'whole' if args.full else 'cut'}, timeout {args.timeout:.0f} s, "
                  f"jobs {jobs}\n")  # fmt: skip
            print("| learner | expected | judged | as expected | wall s | run |")
            print("| --- | --- | --- | --- | --- | --- |")
            for r in reports:
                judged, right = counts[r.learner]
                runs = "; ".join(sorted(set(r.runs.values())))[:90]
                want = "pass" if expected[r.learner] else "fail"
                print(f"| {r.learner} | {want} | {judged} | {right} | {r.seconds:.1f} | {runs} |")
            judged = sum(j for j, _ in counts.values())
            right = sum(r for _, r in counts.values())
            print(f"\n{right} of {judged} exercises judged as expected, {len(reports)} "
                  f"learners; the sentinel next to the submissions "
                  f"{'survived' if sentinel else 'WAS DELETED'}")  # fmt: skip
            for line in not_as_expected(reports, expected):
                print(f"not as expected: {line}")
            ok = ok and right == judged and sentinel
    n = len(expected)
    print(f"\n| jobs | wall s | CPU s | wall s per learner ({n} learners) |")
    print("| --- | --- | --- | --- |")
    for jobs, wall, cpu in timings:
        print(f"| {jobs} | {wall:.0f} | {cpu:.0f} | {wall / n:.1f} |")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
