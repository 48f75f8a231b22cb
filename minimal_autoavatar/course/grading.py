"""Grading a class: run learners' completed notebooks headless and judge every exercise.

``python -m minimal_autoavatar.course grade SUBMISSIONS/ --out grades/`` takes a folder
with one subfolder or one notebook file per learner (``.ipynb`` or jupytext percent
``.py``), and for each notebook of each learner:

1. copies the learner's files into a fresh scratch folder (symbolic links are left out),
   with its own ``HOME`` and ``TMPDIR`` inside it;
2. runs the notebook top to bottom in a fresh kernel started in that copy, errors and all,
   within a time limit, and reports how that run ended (completed, which cell raised,
   timed out or killed its kernel): a report only, it gives no points;
3. judges every exercise in a kernel of its own, which the learner's other cells never
   touch: the solution notebook's set-up (its code cells before its first exercise, and the
   solutions of the exercises before this one), then the learner's exercise cell alone,
   then the check of the solution notebook's check cell (``check_*`` of
   :mod:`minimal_autoavatar.course.exercises`), within its own time limits, and records
   passed or failed, the check's message and the points of
   :data:`minimal_autoavatar.course.exercises.POINTS`.

So a cell that loops forever, raises or kills its kernel costs only the cells after it in
the top-to-bottom run, not the exercises; a cell outside an exercise that patches the
checks, the package, ``NotImplementedError`` or builtins never runs where an exercise is
judged; and an exercise cell that changes the grading machinery itself (the check
functions, their harness, their modules, builtins) is caught by comparing fingerprints of
that machinery taken before the learner's cell, after it and after the check, and gets no
points, its report saying what it changed. What the notebook is, is read from its file
name (``01_...``) or else from its exercise markers; the exercises and their checks come
from the solution notebooks, so a learner who edits or deletes a check cell is judged all
the same. ``jobs`` learners are graded at once, each in a process of its own. Reports:
``learners/<name>.csv`` and ``.md`` per learner, ``class.csv`` and ``class.md`` for the
class.

What the isolation is and is not: relative paths and ``~`` lead into the scratch copy, so a
cell that removes ``../something`` or ``~/something`` removes nothing of the instructor's.
It is not a sandbox: the kernels run as the grader's user, with the grader's permissions
and network; code that names an absolute path (the dataset folder included, which the
kernels share) can do what that user can, and an exercise cell written to defeat the
fingerprints (for example by patching what computes them) can succeed. Grade untrusted
submissions inside a container or a throwaway account.
"""

from __future__ import annotations

import ast
import csv
import json
import os
import re
import secrets
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import nbformat

from .. import settings
from . import notebooks as nbtools
from .exercises import POINTS

SUFFIXES = (".ipynb", ".py")
_NUMBER = re.compile(r"^(\d{1,2})(?=[_\-. ]|$)")


@dataclass(frozen=True)
class Assigned:
    """An exercise as the solution notebook defines it: its check call, with the source of
    each argument (``check_quat_mul(quat_mul)``: check ``check_quat_mul``, args ``quat_mul``)."""

    notebook: str  # "01"
    id: str
    title: str
    check: str
    args: tuple[str, ...]
    points: int
    setup: tuple[str, ...] = ()  # the solution's code run before the learner's exercise cell


@dataclass
class Result:
    """One exercise of one learner."""

    learner: str
    notebook: str
    exercise: str
    title: str
    passed: bool
    points: int
    max_points: int
    message: str
    run: str


@dataclass
class LearnerReport:
    learner: str
    results: list[Result] = field(default_factory=list)
    runs: dict[str, str] = field(default_factory=dict)  # file -> how its run ended
    errors: dict[str, list[str]] = field(default_factory=dict)  # file -> errors outside checks
    seconds: float = 0.0

    @property
    def points(self) -> int:
        return sum(r.points for r in self.results)

    @property
    def max_points(self) -> int:
        return sum(r.max_points for r in self.results)


def check_call(source: str, where: str) -> tuple[str, tuple[str, ...]]:
    """The ``check_*`` function a check cell calls, and the source of its arguments."""
    for node in ast.walk(ast.parse(source)):
        if (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Name)
            and node.func.id.startswith("check_")
        ):
            if node.keywords:
                raise ValueError(f"{where}: pass the check's arguments by position.")
            return node.func.id, tuple(ast.unparse(a) for a in node.args)
    raise ValueError(f"{where}: the check cell calls no check_* function.")


def assigned_exercises(notebooks: list[Path] | None = None) -> dict[str, list[Assigned]]:
    """The exercises of every solution notebook, by notebook number ("00", "01", ...)."""
    out = {}
    for path in notebooks or sorted(nbtools.NOTEBOOKS.glob("*.ipynb")):
        nb = nbformat.read(path, as_version=4)
        number = _NUMBER.match(path.name)[1].zfill(2)
        found = []
        exercises = nbtools.find_exercises(nb, str(path))
        first = exercises[0].cell if exercises else len(nb.cells)
        setup = [c.source for c in nb.cells[:first] if c.cell_type == "code"]
        for e in exercises:
            check, args = check_call(nb.cells[e.check_cell].source, f"{path.name}, {e.id}")
            if e.id not in POINTS:
                raise ValueError(
                    f"Exercise {e.id} ({path.name}) has no points: add it to POINTS in "
                    "minimal_autoavatar/course/exercises/__init__.py."
                )
            found.append(Assigned(number, e.id, e.title, check, args, POINTS[e.id], tuple(setup)))
            setup.append(nb.cells[e.cell].source)  # the later exercises build on its solution
        out[number] = found
    return out


def find_submissions(paths: list[Path]) -> dict[str, tuple[Path, list[Path]]]:
    """Learner -> (their folder or single file, their notebook files). Each path is a folder
    whose subfolders (one per learner) or notebook files (one per learner) are the
    submissions, or a single notebook file."""
    learners: dict[str, tuple[Path, list[Path]]] = {}

    def add(name: str, files: list[Path], origin: Path) -> None:
        if name in learners:
            raise ValueError(
                f"two submissions for the learner {name!r} (the second in {origin}); rename one."
            )
        learners[name] = (origin, files)

    for path in paths:
        path = Path(path)
        if path.is_file():
            add(path.stem, [path], path)
            continue
        if not path.is_dir():
            raise ValueError(f"{path}: no such folder or file; give the folder of submissions.")
        for child in sorted(path.iterdir()):
            if child.name.startswith(".") or child.is_symlink():
                continue
            if child.is_dir():
                files = sorted(
                    p
                    for p in child.rglob("*")
                    if p.suffix in SUFFIXES
                    and p.is_file()
                    and not any(part.startswith(".") for part in p.relative_to(child).parts)
                )
                add(child.name, files, child)
            elif child.suffix in SUFFIXES:
                add(child.stem, [child], child)
    return learners


def notebook_number(path: Path, nb: nbformat.NotebookNode | None, known) -> str | None:
    """Which tutorial notebook a submission is: the file name's leading number, or else the
    one number its exercise markers share."""
    m = _NUMBER.match(path.name)
    if m and m[1].zfill(2) in known:
        return m[1].zfill(2)
    if nb is None:
        return None
    numbers = set()
    for cell in nb.cells:
        first = str(cell.get("source", "")).lstrip().split("\n", 1)[0]
        marker = nbtools.MARKER.match(first)
        if cell.get("cell_type") == "code" and marker:
            numbers.add(marker["id"].split(".")[0].zfill(2))
    numbers &= set(known)
    return numbers.pop() if len(numbers) == 1 else None


# The grading machinery's fingerprint, computed in the kernel: the code of every function of
# the check modules and the harness, the identity of those modules and of every builtin.
FINGERPRINT = """
def _grading_fingerprint():
    import builtins, hashlib, sys, types
    parts = []
    for name in sorted(sys.modules):
        if name.startswith("minimal_autoavatar.course"):
            module = sys.modules[name]
            parts.append(f"{name} {id(module)}")
            for attr, value in sorted(vars(module).items()):
                code = getattr(value, "__code__", None)
                if isinstance(code, types.CodeType):
                    parts.append(f"{name}.{attr} {hashlib.sha256(code.co_code).hexdigest()}"
                                 f" {code.co_consts!r} {id(value)}")
                elif isinstance(value, type):
                    parts.append(f"{name}.{attr} {id(value)}")
    parts += [f"builtins.{k} {id(v)}" for k, v in sorted(vars(builtins).items())
              if not k.startswith("_") and k != "input"]  # the kernel rebinds input per cell
    return parts
"""

GUARD_CELL = (
    FINGERPRINT
    + """
import minimal_autoavatar.course.exercises
print(%(nonce)r + __import__("json").dumps(_grading_fingerprint()))
del _grading_fingerprint
"""
)

JUDGE_CELL = (
    FINGERPRINT
    + """
def _judge_exercise(ex_id, check, args, nonce):
    import contextlib, io, json
    import minimal_autoavatar.course.exercises as checks
    before = _grading_fingerprint()
    out = io.StringIO()
    try:
        values = [eval(a, globals()) for a in args]
    except NameError as err:
        verdict = (False, f"{err}: the exercise cell never defined it (was the function "
                          "renamed, or did the cell stop before defining it?)")
    else:
        try:
            with contextlib.redirect_stdout(out):
                getattr(checks, check)(*values)
            lines = out.getvalue().strip().splitlines()
            verdict = (True, (lines[-1:] or ["passed"])[0])
        except NotImplementedError as err:
            verdict = (False, f"not done: {err}")
        except checks.ExerciseFailed as err:
            verdict = (False, str(err))
        except BaseException as err:
            verdict = (False, f"the check stopped: {type(err).__name__}: {err}")
    print(nonce + json.dumps([*verdict, before, _grading_fingerprint()]))

_judge_exercise(%(id)r, %(check)r, %(args)r, %(nonce)r)
"""
)


def _kernel_env(scratch: Path, fast: bool) -> dict[str, str]:
    from data_synth.dataset import DATA_ENV, default_root

    env = dict(os.environ)
    # the datasets stay where the grader finds them (not under the scratch HOME, rebuilt)
    env[DATA_ENV] = str(default_root().resolve())
    home, tmp = scratch / "home", scratch / "tmp"
    home.mkdir()
    tmp.mkdir()
    env.update(HOME=str(home), TMPDIR=str(tmp), TMP=str(tmp), TEMP=str(tmp))
    env.update(USERPROFILE=str(home), XDG_CACHE_HOME=str(home / ".cache"))
    env[settings.FAST_ENV] = "1" if fast else "0"
    env.setdefault("AUTOAVATAR_PYVISTA_BACKEND", "static")
    env.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    try:  # a copy of matplotlib's font cache spares every kernel a rebuild
        import matplotlib

        cache = Path(matplotlib.get_cachedir())
        mpl = home / ".mpl"
        shutil.copytree(cache, mpl, ignore=shutil.ignore_patterns("tex.cache"))
        env["MPLCONFIGDIR"] = str(mpl)
    except (ImportError, OSError):
        pass
    return env


def _copy_submission(base: Path, work: Path) -> None:
    """Copy the learner's folder (or single file) into ``work``, leaving out links."""

    def ignore(folder, names):
        return [n for n in names if Path(folder, n).is_symlink() or n.startswith(".")]

    if base.is_dir():
        shutil.copytree(base, work, ignore=ignore)
    else:
        work.mkdir(parents=True)
        shutil.copy2(base, work / base.name)


def grade_learner(
    name: str,
    base: Path,
    files: list[Path],
    assigned: dict[str, list[Assigned]],
    timeout: float = 900,
    check_timeout: float = 120,
    fast: bool = True,
) -> LearnerReport:
    """Run and judge one learner's notebooks (see the module's docstring)."""
    report = LearnerReport(name)
    start = time.perf_counter()
    handed_in: dict[str, list[Result]] = {}
    with tempfile.TemporaryDirectory(prefix="grade-") as tmp:
        scratch = Path(tmp)
        env = _kernel_env(scratch, fast)
        work = scratch / "work" / "submission"
        _copy_submission(base, work)
        for path in files:
            rel = path.relative_to(base) if base.is_dir() else Path(path.name)
            copy = work / rel
            try:
                nb = nbtools.read_notebook(copy)
                problem = None
            except (ValueError, OSError, UnicodeDecodeError) as err:
                nb, problem = None, str(err).replace(str(copy), str(rel))
            number = notebook_number(path, nb, assigned)
            if number is None:
                report.runs[str(rel)] = problem or "not one of the tutorial notebooks"
                continue
            if number in handed_in:
                report.runs[str(rel)] = f"a second notebook {number}: ignored"
                continue
            if problem:
                report.runs[str(rel)] = f"could not be read: {problem}"
                handed_in[number] = _all_failed(name, assigned[number], f"not run: {problem}", "")
                continue
            whole = nbformat.from_dict(nb)
            try:  # the top-to-bottom run: reported, worth no points
                run = nbtools.run_notebook(whole, copy.parent, timeout, env=env)
                how = run.describe()
                report.errors[str(rel)] = [f"cell {i}: {e}" for i, e in run.errors]
            except Exception as err:  # the kernel did not start
                how = f"the kernel did not start ({type(err).__name__}: {err})"
            report.runs[str(rel)] = how
            handed_in[number] = [
                _judge_exercise(name, a, nb, copy.parent, env, timeout, check_timeout, how)
                for a in assigned[number]
            ]
    for number in sorted(assigned):
        report.results += handed_in.get(number) or _all_failed(
            name, assigned[number], "not handed in", "not handed in"
        )
    report.seconds = time.perf_counter() - start
    return report


def exercise_cell(nb: nbformat.NotebookNode, exercise_id: str) -> str | None:
    """The source of the learner's code cell marked ``# EXERCISE <id>: ...`` (the first, if
    several), whatever else it holds; None when there is none."""
    for cell in nb.cells:
        if cell.get("cell_type") != "code":
            continue
        first = str(cell.get("source", "")).lstrip().split("\n", 1)[0]
        marker = nbtools.MARKER.match(first)
        if marker and marker["id"] == exercise_id:
            return str(cell.source)
    return None


def _judge_exercise(learner, a: Assigned, nb, cwd, env, timeout, check_timeout, how) -> Result:
    """One exercise in a kernel of its own: the solution's set-up, the learner's exercise
    cell, the check; the grading machinery's fingerprints compared around the learner's
    code."""

    def result(passed: bool, message: str) -> Result:
        points = a.points if passed else 0
        return Result(learner, a.notebook, a.id, a.title, passed, points, a.points, message, how)

    source = exercise_cell(nb, a.id)
    if source is None:
        return result(False, f"no cell starts with `# EXERCISE {a.id}: ...`: the exercise "
                             "cell was deleted or its first line changed")  # fmt: skip
    nonce = f"GRADE-{secrets.token_hex(8)}:"
    cells = [*a.setup, GUARD_CELL % {"nonce": nonce}, source]
    alone = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell(c) for c in cells])
    judge = JUDGE_CELL % {"id": a.id, "check": a.check, "args": a.args, "nonce": nonce}
    try:
        run = nbtools.run_notebook(
            alone, cwd, timeout, env=env, final=judge, final_timeout=check_timeout
        )
    except Exception as err:  # the kernel did not start: this exercise only
        return result(False, f"not judged: the kernel did not start ({type(err).__name__}: {err})")
    learner_cell = len(cells) - 1
    if run.status == "kernel died":
        where = "the exercise cell" if run.stopped_at == learner_cell else "the set-up"
        return result(False, f"not judged: the kernel died in {where}")
    if run.status == "timeout":
        where = "the exercise cell" if run.stopped_at == learner_cell else "the set-up"
        return result(False, f"not judged: {where} ran out of time ({timeout:.0f} s)")
    setup_errors = [e for i, e in run.errors if i < len(a.setup)]
    if setup_errors:
        return result(False, f"not judged: the solution's set-up failed ({setup_errors[0]})")
    guard = _marked(alone.cells[len(a.setup)].get("outputs", []), nonce)
    verdict = _marked(run.final_outputs or [], nonce)
    if verdict is None:
        return result(False, f"not judged: the check did not answer within {check_timeout:.0f} s")
    passed, message, before, after = verdict
    changed = sorted((set(guard or []) - set(before)) | (set(before) - set(after)))
    if guard is None or changed:
        what = ", ".join(sorted({c.split(" ", 1)[0] for c in changed})[:3]) or "the guard"
        return result(False, f"touches the grading machinery ({what} changed): not graded")
    cell_errors = [e for i, e in run.errors if i == learner_cell]
    if not passed and cell_errors:
        message = f"{message} (the exercise cell raised {cell_errors[0]})"
    return result(bool(passed), message)


def _marked(outputs, nonce: str):
    """The JSON after ``nonce`` in the stream outputs, or None."""
    text = "".join(o.get("text", "") for o in outputs if o.get("output_type") == "stream")
    line = next((s for s in text.splitlines() if s.startswith(nonce)), None)
    return None if line is None else json.loads(line[len(nonce) :])


def _all_failed(learner, exercises, message, run) -> list[Result]:
    return [
        Result(learner, a.notebook, a.id, a.title, False, 0, a.points, message, run)
        for a in exercises
    ]


def grade(
    paths: list[Path],
    out: Path,
    timeout: float = 900,
    check_timeout: float = 120,
    fast: bool = True,
    notebooks: list[str] | None = None,
    progress=print,
    jobs: int = 1,
) -> list[LearnerReport]:
    """Grade every learner found in ``paths`` and write the reports into ``out``.

    notebooks: the numbers of the notebooks assigned ("01", "4", ...); default: every
    notebook that some learner handed in. jobs: learners graded at once, each in a process
    of its own (1: one after the other, in this process). Reports come in the learners'
    order whatever ``jobs`` is.
    """
    if timeout <= 0 or check_timeout <= 0:
        raise ValueError(
            f"timeout={timeout}, check_timeout={check_timeout}: both must be seconds > 0."
        )
    if not (isinstance(jobs, int) and jobs >= 1):
        raise ValueError(f"jobs={jobs!r}: give the number of learners to grade at once, >= 1.")
    learners = find_submissions(paths)
    if not learners:
        raise ValueError(
            f"no submissions in {', '.join(map(str, paths))}: expected one subfolder or one "
            ".ipynb / .py file per learner."
        )
    every = assigned_exercises()
    if notebooks:
        wanted = [n.zfill(2) for n in notebooks]
        unknown = sorted(set(wanted) - set(every))
        if unknown:
            raise ValueError(
                f"notebooks={unknown}: no such tutorial notebook; choose among {sorted(every)}."
            )
    else:
        wanted = set()
        for _, files in learners.values():
            for f in files:
                number = notebook_number(f, _try_read(f), every)
                if number:
                    wanted.add(number)
        wanted = sorted(wanted) or sorted(every)
    assigned = {n: every[n] for n in sorted(wanted)}
    args = [(name, base, files, assigned, timeout, check_timeout, fast)
            for name, (base, files) in learners.items()]  # fmt: skip

    def said(report: LearnerReport) -> LearnerReport:
        progress(
            f"{report.learner}: {report.points} / {report.max_points} points, "
            f"{sum(r.passed for r in report.results)} of {len(report.results)} exercises, "
            f"{report.seconds:.0f} s"
        )
        return report

    if jobs == 1 or len(args) == 1:
        reports = [said(grade_learner(*a)) for a in args]
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        done = {}
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(min(jobs, len(args)), context) as pool:
            futures = {pool.submit(grade_learner, *a): a[0] for a in args}
            for future in as_completed(futures):
                done[futures[future]] = said(future.result())
        reports = [done[a[0]] for a in args]
    write_reports(reports, out)
    return reports


def _try_read(path: Path):
    try:
        return nbtools.read_notebook(path)
    except (ValueError, OSError, UnicodeDecodeError):
        return None


COLUMNS = ["learner", "notebook", "exercise", "title", "passed", "points", "max_points",
           "message", "run"]  # fmt: skip


def _safe(name: str) -> str:
    return re.sub(r"[^\w.\-]", "_", name) or "_"


def _cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", "<br>")


def write_reports(reports: list[LearnerReport], out: Path) -> None:
    """``out/learners/<name>.csv`` and ``.md`` per learner, ``out/class.csv`` and
    ``out/class.md`` for the class."""
    (out / "learners").mkdir(parents=True, exist_ok=True)
    rows = [r for rep in reports for r in rep.results]
    for rep in reports:
        stem = out / "learners" / _safe(rep.learner)
        _write_csv(stem.with_suffix(".csv"), rep.results)
        lines = [f"# {rep.learner}: {rep.points} / {rep.max_points} points", ""]
        for file, how in rep.runs.items():
            lines.append(f"- `{file}`: {how}")
            for err in rep.errors.get(file, [])[:10]:
                lines.append(f"  - error in {err.splitlines()[0][:200]}")
        lines += ["", "| exercise | title | result | points | message |", "|---" * 5 + "|"]
        for r in rep.results:
            verdict = "passed" if r.passed else "failed"
            lines.append(
                f"| {r.exercise} | {_cell(r.title)} | {verdict} | {r.points} / {r.max_points} "
                f"| {_cell(r.message)} |"
            )
        stem.with_suffix(".md").write_text("\n".join(lines) + "\n")
    _write_csv(out / "class.csv", rows)
    exercises = []
    for r in rows:
        if (r.exercise, r.title, r.max_points) not in exercises:
            exercises.append((r.exercise, r.title, r.max_points))
    head = "| learner | points | " + " | ".join(e for e, _, _ in exercises) + " | seconds |"
    lines = ["# Class report", "", head, "| --- " * (len(exercises) + 3) + "|"]
    for rep in reports:
        marks = {r.exercise: "passed" if r.passed else "failed" for r in rep.results}
        lines.append(
            f"| {_cell(rep.learner)} | {rep.points} / {rep.max_points} | "
            + " | ".join(marks.get(e, "") for e, _, _ in exercises)
            + f" | {rep.seconds:.0f} |"
        )
    lines += ["", "| exercise | title | points | passed by |", "| --- | --- | --- | --- |"]
    for e, title, pts in exercises:
        n = sum(r.passed for r in rows if r.exercise == e)
        lines.append(f"| {e} | {_cell(title)} | {pts} | {n} of {len(reports)} |")
    (out / "class.md").write_text("\n".join(lines) + "\n")


def _write_csv(path: Path, results: list[Result]) -> None:
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(COLUMNS)
        for r in results:
            w.writerow([getattr(r, c) for c in COLUMNS])
