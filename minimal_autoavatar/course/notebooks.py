"""Solution notebooks, learner notebooks and running them.

The notebooks in ``notebooks/`` are the solutions. An exercise is a code cell whose
first line is a marker comment::

    # EXERCISE 0.1: the quaternion product
    def quat_mul(a, b):
        \"\"\"Docstring the learner keeps.\"\"\"
        ...solution...

and the code cell right after it is its check, e.g. ``check_quat_mul(quat_mul)``.
An exercise cell holds only comments and function definitions, so that nothing of
the solution survives in the learner's copy (`learner_notebook`). Notebooks are read as
``.ipynb`` or as jupytext's percent-format ``.py`` (`read_notebook`, `read_percent`) and run
headless in a fresh kernel by `run_notebook`.
"""

from __future__ import annotations

import ast
import math
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

import nbformat

MARKER = re.compile(r"^#\s*EXERCISE\s+(?P<id>\d+\.\d+)\s*:\s*(?P<title>.+?)\s*$")
REPO = Path(__file__).resolve().parents[2]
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
    """Execute learner notebooks; return a list of problems (empty when all is well), as
    `learner_problems` judges them.

    cwd: the kernel's working folder (default: each notebook's own folder).
    """
    from nbclient import NotebookClient

    problems = []
    for path in paths:
        nb = nbformat.read(path, as_version=4)
        client = NotebookClient(
            nb,
            timeout=timeout,
            kernel_name="python3",
            allow_errors=True,
            resources={"metadata": {"path": str(cwd or path.parent)}},
        )
        client.execute()
        problems += learner_problems(nb, path.name)
    return problems


def learner_problems(nb: nbformat.NotebookNode, name: str = "notebook") -> list[str]:
    """The problems of an executed learner notebook (its cells' outputs), empty when all is
    well. Allowed: a ``NotImplementedError`` raised in an exercise's check cell. Required:
    every check cell raises one, which shows the stub really replaced the solution."""
    checks = {e.check_cell: e for e in find_exercises(nb, name)}
    problems = []
    for i, cell in enumerate(nb.cells):
        if cell.cell_type != "code":
            continue
        errors = [o for o in cell.outputs if o.output_type == "error"]
        for err in errors:
            if err.ename == "NotImplementedError" and i in checks:
                continue
            problems.append(
                f"{name}, cell {i}: {err.ename}: {err.evalue} (only the stubs' "
                "NotImplementedError in check cells is allowed)"
            )
        if i in checks and not any(e.ename == "NotImplementedError" for e in errors):
            problems.append(
                f"{name}, cell {i}: the check of Exercise {checks[i].id} did not "
                "raise NotImplementedError, so the stub did not replace the solution"
            )
    return problems


# --- notebooks as jupytext percent-format scripts -------------------------------------

_PERCENT = re.compile(r"^# %%(?P<rest>(?:\s.*)?)$")


def read_percent(text: str, path: str = "script") -> nbformat.NotebookNode:
    """A notebook from jupytext's percent format: cells start at ``# %%`` lines,
    ``# %% [markdown]`` cells hold commented Markdown, a leading ``# ---`` block (jupytext's
    header) is skipped. Enough for submissions saved by jupytext; jupytext itself is not
    needed."""
    lines = text.splitlines()
    if lines and lines[0].strip() == "# ---":
        end = next((i for i in range(1, len(lines)) if lines[i].strip() == "# ---"), None)
        if end is None:
            raise ValueError(f"{path}: the '# ---' header block is never closed.")
        lines = lines[end + 1 :]
    if not any(_PERCENT.match(line) for line in lines):
        raise ValueError(
            f"{path}: no '# %%' cell markers; save the notebook as a jupytext percent script "
            "(jupytext --to py:percent) or hand in the .ipynb."
        )
    chunks: list[tuple[str, list[str]]] = []
    kind, body = "code", []
    for line in lines:
        m = _PERCENT.match(line)
        if m:
            chunks.append((kind, body))
            rest = m["rest"].strip()
            kind = "markdown" if rest.startswith(("[markdown]", "[md]")) else "code"
            if rest.startswith("[raw]"):
                kind = "raw"
            body = []
        else:
            body.append(line)
    chunks.append((kind, body))
    nb = nbformat.v4.new_notebook()
    nb.metadata["kernelspec"] = {
        "name": "python3",
        "display_name": "Python 3",
        "language": "python",
    }
    for i, (kind, body) in enumerate(chunks):
        while body and not body[0].strip():
            body = body[1:]
        while body and not body[-1].strip():
            body = body[:-1]
        if i == 0 and not body:
            continue  # nothing before the first marker
        if kind == "code":
            nb.cells.append(nbformat.v4.new_code_cell("\n".join(body)))
            continue
        text_lines = [re.sub(r"^# ?", "", line) if line.startswith("#") else line for line in body]
        new = nbformat.v4.new_markdown_cell if kind == "markdown" else nbformat.v4.new_raw_cell
        nb.cells.append(new("\n".join(text_lines)))
    return nb


def write_percent(nb: nbformat.NotebookNode) -> str:
    """A notebook as a percent-format script that :func:`read_percent` (and jupytext) reads
    back into the same cells."""
    parts = []
    for cell in nb.cells:
        if cell.cell_type == "code":
            parts.append("# %%\n" + cell.source)
        else:
            tag = "[markdown]" if cell.cell_type == "markdown" else "[raw]"
            body = "\n".join(("# " + line).rstrip() for line in cell.source.split("\n"))
            parts.append(f"# %% {tag}\n{body}")
    return "\n\n".join(parts) + "\n"


def read_notebook(path: Path) -> nbformat.NotebookNode:
    """An ``.ipynb`` or a percent-format ``.py`` notebook; ValueError saying what is wrong
    with it otherwise (not JSON, not a notebook, no cell markers)."""
    path = Path(path)
    if path.suffix == ".py":
        return read_percent(path.read_text(encoding="utf-8", errors="replace"), str(path))
    if path.suffix != ".ipynb":
        raise ValueError(f"{path}: not a notebook; hand in an .ipynb or a jupytext .py file.")
    try:
        nb = nbformat.read(path, as_version=4)
    except Exception as err:  # nbformat raises JSON errors, validation errors, ...
        raise ValueError(f"{path}: not a readable notebook ({type(err).__name__}: {err})") from err
    if not isinstance(nb.get("cells"), list):
        raise ValueError(f"{path}: not a notebook: it has no list of cells.")
    return nb


# --- running a notebook in a fresh kernel ---------------------------------------------


@dataclass
class NotebookRun:
    """How a headless run ended.

    status: ``"completed"``, ``"timeout"`` (the time limit ran out in cell ``stopped_at``) or
    ``"kernel died"`` (in cell ``stopped_at``). seconds: wall time of the notebook's cells.
    final_outputs: the outputs of the extra cell run after the notebook (None when it could
    not run: the kernel was dead or stuck).
    """

    status: str
    stopped_at: int | None
    seconds: float
    final_outputs: list | None = None
    errors: list[tuple[int, str]] = field(default_factory=list)

    def describe(self) -> str:
        if self.status == "completed":
            return f"ran to the end in {self.seconds:.1f} s"
        if self.status == "timeout":
            return f"stopped by the time limit in cell {self.stopped_at} after {self.seconds:.0f} s"
        return f"the kernel died in cell {self.stopped_at}"


def run_notebook(
    nb: nbformat.NotebookNode,
    cwd: Path,
    timeout: float,
    env: dict[str, str] | None = None,
    final: str | None = None,
    final_timeout: float = 120,
) -> NotebookRun:
    """Execute ``nb`` in place in a fresh ``python3`` kernel started in ``cwd``.

    timeout: seconds for all the notebook's cells together; when it runs out the kernel is
    interrupted. final: code run after the notebook in the same kernel (even after a
    timeout, if the interrupt frees the kernel), within ``final_timeout`` seconds; the kernel
    is killed at the end in every case. Errors in cells do not stop the run.
    """
    import tempfile

    from traitlets.config import Config

    if timeout <= 0:
        raise ValueError(f"timeout={timeout}: give the seconds a notebook may run, > 0.")
    # the kernel talks over Unix sockets in a folder of its own: no TCP port is opened, and
    # the kernel has no unencrypted TCP transport to warn about
    with tempfile.TemporaryDirectory(prefix="kernel-") as sockets:
        config = Config()
        config.KernelManager.transport = "ipc"
        config.KernelManager.ip = f"{sockets}/k"
        return _run(nb, cwd, timeout, env, final, final_timeout, config)


def _run(nb, cwd, timeout, env, final, final_timeout, config) -> NotebookRun:
    """`run_notebook` with the kernel manager's ``config``."""
    from nbclient import NotebookClient
    from nbclient.exceptions import DeadKernelError

    # on a timeout nbclient interrupts the kernel and moves on; a kernel that ignores the
    # interrupt leaves the extra cell waiting. At the end the kernel is killed, not asked to
    # shut down (which waits about a second and a half for it), as the outputs are in by then
    client = NotebookClient(
        nb,
        config=config,
        timeout=math.ceil(timeout),
        kernel_name="python3",
        allow_errors=True,
        interrupt_on_timeout=True,
        error_on_timeout={"ename": "TimeoutError", "evalue": "time limit", "traceback": []},
        iopub_timeout=5,
        shutdown_kernel="immediate",
    )
    status, stopped, final_outputs = "completed", None, None
    start = time.perf_counter()
    deadline = start + timeout
    kernel_args = {"cwd": str(cwd)} | ({"env": env} if env is not None else {})
    with client.setup_kernel(**kernel_args):
        client.reset_execution_trackers()
        for i, cell in enumerate(nb.cells):
            if cell.cell_type != "code":
                continue
            left = deadline - time.perf_counter()
            if left <= 0:
                status, stopped = "timeout", i
                break
            client.timeout = max(1, math.ceil(left))
            try:
                client.execute_cell(cell, i)
            except DeadKernelError:
                status, stopped = "kernel died", i
                break
            if time.perf_counter() >= deadline:
                status, stopped = "timeout", i
                break
        seconds = time.perf_counter() - start
        if final is not None and status != "kernel died":
            nb.cells.append(nbformat.v4.new_code_cell(final))
            client.timeout = max(1, math.ceil(final_timeout))
            try:
                client.execute_cell(nb.cells[-1], len(nb.cells) - 1)
                final_outputs = nb.cells[-1].outputs
            except DeadKernelError:
                final_outputs = None
            finally:
                nb.cells.pop()
    errors = [
        (i, f"{o.ename}: {o.evalue}")
        for i, c in enumerate(nb.cells)
        if c.cell_type == "code"
        for o in c.get("outputs", [])
        if o.output_type == "error"
    ]
    return NotebookRun(status, stopped, seconds, final_outputs, errors)
