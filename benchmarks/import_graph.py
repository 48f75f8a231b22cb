"""The import graph between the project's packages: which module imports which, across them.

    python benchmarks/import_graph.py [--root DIR]

Reads every module of ``data_synth`` (the world), ``minimal_autoavatar`` (the method) and
``geometry3d`` (the layer under both) with `ast` (nothing is imported or run), and prints,
for each ordered pair of packages, the edges ``module -> module`` between them and the
number of modules of each side involved. The layering asks for edges method -> world,
method -> geometry3d and world -> geometry3d only (`tests/test_layering.py`).
"""

from __future__ import annotations

import argparse
import ast
from collections import defaultdict
from pathlib import Path

PACKAGES = ("data_synth", "minimal_autoavatar", "geometry3d")
ROOT = Path(__file__).resolve().parent.parent


def _module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(root: Path = ROOT) -> dict[str, set[str]]:
    """{module: the modules of PACKAGES it imports} for every module of PACKAGES under root
    (``from pkg import name`` counts as pkg.name when that is a module, pkg otherwise)."""
    modules = {
        _module_name(p, root): p
        for pkg in PACKAGES
        if (root / pkg).is_dir()
        for p in sorted((root / pkg).rglob("*.py"))
    }
    out: dict[str, set[str]] = {}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        found = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:  # relative: resolved against this module's package
                    up = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join([*up, base] if base else up)
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base
                           for a in node.names]  # fmt: skip
            else:
                continue
            found |= {t for t in targets if t.split(".")[0] in PACKAGES and t != name}
        out[name] = found
    return out


def cross_edges(graph: dict[str, set[str]]) -> dict[tuple[str, str], list[tuple[str, str]]]:
    """{(importing package, imported package): [(module, module), ...]}, across packages."""
    edges = defaultdict(list)
    for src, targets in sorted(graph.items()):
        for dst in sorted(targets):
            a, b = src.split(".")[0], dst.split(".")[0]
            if a != b:
                edges[a, b].append((src, dst))
    return dict(edges)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, default=ROOT, help="a source checkout")
    args = parser.parse_args(argv)
    edges = cross_edges(imports(args.root))
    for a in PACKAGES:
        for b in PACKAGES:
            if a == b or (a, b) not in edges:
                continue
            e = edges[a, b]
            n_src, n_dst = len({s for s, _ in e}), len({d for _, d in e})
            print(f"{a} -> {b}: {len(e)} imports, {n_src} modules of {a} import {n_dst} of {b}")
            for s, d in e:
                print(f"    {s} -> {d}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
