"""The generated tables of results, and the documents that include them.

Every table of measured results lives in ``benchmarks/results/<name>.md``, written only by
the command that measured it (`write`), whose first lines name that command, the machine,
the date and the time it took. A document shows such a table between two markers,

    <!-- include: benchmarks/results/evaluate.md -->
    ...the file's table, copied by `python benchmarks/results.py`...
    <!-- end include -->

and prose that quotes a number links the file it comes from. ``python benchmarks/results.py``
copies every file into the blocks that include it (README.md, benchmarks/RESULTS.md);
``--check`` only reports the blocks that differ. `tests/test_results.py` fails when a block
differs from its file, or when a paragraph of README.md, benchmarks/RESULTS.md or a notebook
quotes a number that the results file it links does not hold (`unbacked_numbers`).

    python benchmarks/results.py [--check]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
DOCUMENTS = ("README.md", "benchmarks/RESULTS.md")
INCLUDE = re.compile(
    r"(?P<open><!-- include: (?P<path>benchmarks/results/[\w.-]+\.md) -->\n)"
    r"(?P<body>.*?)"
    r"(?P<close><!-- end include -->)",
    re.S,
)


def machine() -> str:
    """The processor and threads a timing was taken on, in words."""
    import torch

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    threads = torch.get_num_threads()
    plural = "s" if threads != 1 else ""
    return f"{cpu}, {os.cpu_count()} cores, torch {torch.__version__}, {threads} thread{plural}"


def cpu_seconds() -> float:
    """CPU seconds of this process and of its finished children (worker processes, kernels),
    for commands whose work runs outside the process that times it."""
    import resource

    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + children.ru_utime + children.ru_stime


def write(name: str, table: str, command: str, wall: float, cpu: float) -> Path:
    """benchmarks/results/<name>.md: a provenance line, then ``table`` (Markdown).

    command: what reproduces the file, as typed in the repository's root. wall, cpu: the
    seconds the measurement took (CPU: user + system of this process)."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.md"
    head = (
        f"Written by `{command}` on {time.strftime('%Y-%m-%d')} ({machine()}) in "
        f"{wall / 60:.1f} min of wall time, {cpu / 60:.1f} min of CPU time. Run the command "
        "again to update it; do not edit it by hand.\n\n"
    )
    tmp = path.with_suffix(".md.tmp")
    tmp.write_text(head + table.strip() + "\n")
    tmp.replace(path)
    print(f"wrote {path.relative_to(ROOT)}")
    return path


def include(text: str, root: Path = ROOT) -> str:
    """``text`` with every include block's body replaced by the file it names."""

    def body(m: re.Match) -> str:
        source = root / m["path"]
        if not source.exists():
            raise FileNotFoundError(f"{m['path']} is included but does not exist: run its command.")
        return m["open"] + source.read_text() + m["close"]

    return INCLUDE.sub(body, text)


# a quoted result: a number with decimals (7.32, 0.61) or a percentage (17 %)
NUMBER = re.compile(r"(?<![\w.])\d+\.\d+(?![\w.])|(?<![\w.])\d+ ?%")
LINK = re.compile(r"\]\((?P<target>[^)#\s]+\.md)(?:#[^)]*)?\)|`(?P<code>[\w./-]+\.md)`")


def _paragraphs(text: str):
    """The paragraphs of Markdown ``text`` outside the include blocks (blank-line separated;
    a table is one paragraph)."""
    return [p for p in re.split(r"\n\s*\n", INCLUDE.sub("", text)) if p.strip()]


def unbacked_numbers(text: str, where: Path, root: Path = ROOT) -> list[tuple[str, str, str]]:
    """(number, results file, paragraph) for every number quoted in a paragraph of ``text``
    that links (or names) a file of benchmarks/results/ which does not hold that number.

    where: the folder of the document, against which its relative links resolve; a name in
    backquotes (``benchmarks/results/x.md``) is taken from the repository's root."""
    results_dir = (root / "benchmarks" / "results").resolve()
    out = []
    for para in _paragraphs(text):
        cited = set()
        for m in LINK.finditer(para):
            path = (where / m["target"]) if m["target"] else (root / m["code"])
            path = path.resolve()
            if path.parent == results_dir:
                cited.add(path)
        if not cited:
            continue
        held = {p: set(NUMBER.findall(p.read_text())) if p.exists() else set() for p in cited}
        for number in NUMBER.findall(para):
            if not any(number in numbers for numbers in held.values()):
                files = ", ".join(sorted(str(p.relative_to(root.resolve())) for p in cited))
                out.append((number, files, para.strip()[:200]))
    return out


def markdown_of(path: Path) -> str:
    """A document's Markdown: the file, or a notebook's Markdown cells."""
    if path.suffix != ".ipynb":
        return path.read_text()
    cells = json.loads(path.read_text())["cells"]
    return "\n\n".join("".join(c["source"]) for c in cells if c["cell_type"] == "markdown")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="report, do not write")
    args = parser.parse_args(argv)
    stale = []
    for name in DOCUMENTS:
        path = ROOT / name
        text = path.read_text()
        try:
            new = include(text)
        except FileNotFoundError as err:
            print(f"{name}: {err}", file=sys.stderr)
            return 2
        if new != text:
            stale.append(name)
            if not args.check:
                path.write_text(new)
                print(f"updated {name}")
    if args.check and stale:
        print(f"out of date: {', '.join(stale)} (run python benchmarks/results.py)")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
