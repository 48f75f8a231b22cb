"""The course's command line: ``python -m minimal_autoavatar.course COMMAND``.

``build-learner --out DIR [NOTEBOOK ...]``
    write learner notebooks in which every exercise function keeps its signature and
    docstring and raises ``NotImplementedError("Exercise 0.1: ...")`` (`notebooks`);
``check-learner DIR``
    execute learner notebooks; fail unless the only errors are the
    ``NotImplementedError`` of the stubs, raised in the exercises' check cells, and
    every check cell raises one;
``strip [NOTEBOOK ...]``
    remove outputs and execution counts, as every committed notebook must be;
``editions --out DIR``
    write one zip per edition to hand out (`editions`);
``grade PATH ... --out DIR``
    run learners' completed notebooks headless and grade every exercise (`grading`);
``export --format {nbgrader,otter} --out DIR [NOTEBOOK ...]``
    write the notebooks as an nbgrader course folder or as otter-grader master notebooks
    (`export`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import nbformat

from . import editions, export, grading
from .notebooks import NOTEBOOKS, build_learner, check_learner, strip_notebook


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
    e = sub.add_parser("editions", help="write a zip per edition (learner, instructor)")
    e.add_argument("--out", type=Path, default=Path("dist"), help="output folder (dist/)")
    g = sub.add_parser("grade", help="run and grade learners' completed notebooks")
    g.add_argument(
        "paths",
        nargs="+",
        type=Path,
        help="folders with one subfolder or one notebook per learner, or notebooks",
    )
    g.add_argument("--out", type=Path, default=Path("grades"), help="reports (grades/)")
    g.add_argument(
        "--timeout", type=float, default=900,
        help="seconds for a notebook's top-to-bottom run, and for each exercise's set-up and "
        "cell (900)",
    )  # fmt: skip
    g.add_argument(
        "--check-timeout",
        type=float,
        default=120,
        help="seconds for the check of one exercise, after its cell ran (120)",
    )
    g.add_argument(
        "--jobs", type=int, default=1,
        help="learners graded at once, each in a process of its own (1)",
    )  # fmt: skip
    g.add_argument(
        "--notebooks",
        nargs="+",
        metavar="NN",
        help="the notebooks assigned (default: those handed in)",
    )
    g.add_argument("--normal", action="store_true",
                   help="normal mode (default: fast; the checks are the same)")  # fmt: skip
    x = sub.add_parser("export", help="write the notebooks for nbgrader or otter-grader")
    x.add_argument("--format", choices=export.FORMATS, required=True, help="the grader")
    x.add_argument("--out", type=Path, required=True, help="output folder")
    x.add_argument("notebooks", nargs="*", type=Path, help="default: every notebook")
    args = parser.parse_args(argv)

    if args.command == "export":
        try:
            written = export.export(args.out, args.notebooks, args.format)
        except ValueError as err:
            print(err, file=sys.stderr)
            return 2
        for p in written:
            print(f"wrote {p}")
        return 0

    if args.command == "editions":
        for p in editions.build_editions(args.out):
            print(f"wrote {p} ({p.stat().st_size / 2**20:.1f} MiB)")
        return 0
    if args.command == "grade":
        try:
            grading.grade(
                args.paths,
                args.out,
                timeout=args.timeout,
                check_timeout=args.check_timeout,
                fast=not args.normal,
                notebooks=args.notebooks,
                jobs=args.jobs,
            )
        except ValueError as err:
            print(err, file=sys.stderr)
            return 2
        print(f"reports in {args.out}/class.md, {args.out}/class.csv and {args.out}/learners/")
        return 0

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
