"""The repository's own rules: dependency lists in sync, notebooks without outputs,
fast mode read in one place, CI running the README's command, a build without warnings."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import nbformat
import pytest

ROOT = Path(__file__).resolve().parent.parent
# pip name -> conda-forge name, where they differ
CONDA_NAME = {"torch": "pytorch"}


def _split(req: str) -> tuple[str, str]:
    m = re.match(r"^\s*([A-Za-z0-9_.\-\[\]]+)\s*(.*?)\s*(;.*)?$", req)
    assert m, req
    return m[1].lower(), m[2].replace(" ", "")


def _pyproject_requirements() -> dict[str, str]:
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = list(meta["dependencies"])
    for extra in ("dev", "lab"):
        reqs += meta["optional-dependencies"][extra]
    out = {}
    for req in reqs:
        name, spec = _split(req)
        out[CONDA_NAME.get(name, name)] = spec
    return out


def _environment_requirements(path: str = "environment.yml") -> dict[str, str]:
    out = {}
    text = (ROOT / path).read_text()
    for line in text.split("\ndependencies:\n", 1)[1].splitlines():
        m = re.match(r"^  - ([A-Za-z0-9_.\-]+)(.*)$", line)
        if m and m[1] not in ("python", "pip"):
            out[m[1].lower()] = m[2].strip().replace(" ", "")
    return out


def test_environment_yml_mirrors_pyproject():
    pip, conda = _pyproject_requirements(), _environment_requirements()
    assert set(pip) == set(conda), (
        f"only in pyproject.toml: {sorted(set(pip) - set(conda))}; "
        f"only in environment.yml: {sorted(set(conda) - set(pip))}"
    )
    differ = {k: (pip[k], conda[k]) for k in pip if pip[k] != conda[k]}
    assert not differ, f"version bounds differ (pyproject, environment.yml): {differ}"


def test_binder_environment_is_the_conda_environment_without_the_package():
    """repo2docker reads binder/ (and then nothing at the top level): the same packages as
    environment.yml, the package itself and the tutorial dataset installed by postBuild."""
    assert _environment_requirements("binder/environment.yml") == _environment_requirements()
    binder = (ROOT / "binder" / "environment.yml").read_text()
    assert "-e ." not in binder.split("dependencies:", 1)[1], "postBuild installs the package"
    assert "--no-deps -e ." in (ROOT / "environment.yml").read_text()
    post = ROOT / "binder" / "postBuild"
    assert post.stat().st_mode & 0o111, "chmod +x binder/postBuild: repo2docker runs it"
    lines = [ln.strip() for ln in post.read_text().splitlines()]
    assert lines[0].startswith("#!") and "set -euo pipefail" in lines
    install = lines.index("python -m pip install --no-deps -e .")
    build = lines.index("python -m data_synth build --preset tutorial --if-needed")
    heights = lines.index("python -m minimal_autoavatar heights --preset tutorial")
    assert install < build < heights, "install the package, build its dataset, then the heights"


def test_class_environment_is_documented():
    readme = (ROOT / "README.md").read_text()
    for text in ("conda env create -f environment.yml", "conda activate minimal-autoavatar",
                 "make lab", "binder/", "python3"):  # fmt: skip
        assert text in readme, text
    make = (ROOT / "Makefile").read_text()
    lab = make.split("\nlab:", 1)[1].split("\n\n", 1)[0]
    first = sorted((ROOT / "notebooks").glob("*.ipynb"))[0].name
    assert f"jupyter lab notebooks/{first}" in lab, "make lab opens the first notebook"


def test_user_facing_torch_requirement_is_a_range():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    (torch,) = [r for r in meta["dependencies"] if r.startswith("torch")]
    assert ">=" in torch and "==" not in torch


def _notebooks():
    return sorted((ROOT / "notebooks").glob("*.ipynb")) + sorted(
        (ROOT / "tests" / "fixtures").glob("*.ipynb")
    )


def test_notebooks_are_committed_without_outputs():
    dirty = []
    for path in _notebooks():
        nb = nbformat.read(path, as_version=4)
        if any(
            c.get("outputs") or c.get("execution_count") for c in nb.cells if c.cell_type == "code"
        ):
            dirty.append(path.name)
    assert not dirty, f"strip them: python -m minimal_autoavatar.course strip {' '.join(dirty)}"


def test_fast_mode_is_read_in_one_place():
    readers = [
        p.relative_to(ROOT).as_posix()
        for d in ("minimal_autoavatar", "data_synth", "notebooks", "benchmarks")
        for p in (ROOT / d).rglob("*")
        if p.suffix in (".py", ".ipynb") and "AUTOAVATAR_FAST" in p.read_text()
    ]
    assert readers == ["minimal_autoavatar/settings.py"], readers


def test_ci_runs_the_readme_test_command():
    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    assert "make test" in readme and "make demo" in readme
    assert re.search(r"^make test$", ci, re.M), "CI runs `make test` as the README writes it"
    assert "TORCH=" not in ci, "CI installs the PyTorch a newcomer gets, make's default"
    assert re.search(r"^make test-lab\b", ci, re.M), "CI runs the browser test too"
    assert "make test-lab" in readme


def test_browser_test_is_left_out_of_make_test():
    """tests/test_lab_browser.py runs under `make test-lab` only (it needs a Chromium)."""
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert "-m 'not browser'" in meta["tool"]["pytest"]["ini_options"]["addopts"]
    assert "playwright" in " ".join(meta["project"]["optional-dependencies"]["browser"])
    make = (ROOT / "Makefile").read_text()
    assert re.search(r"pytest -m browser .*\n?.*tests/test_lab_browser\.py", make)


# what a build of the package does not read (and what the repository's own runs leave behind)
_NOT_BUILT = ("notebooks", "tests", "benchmarks", "data", "runs", "outputs", "grades", "learner")


@pytest.mark.slow
def test_the_package_builds_without_a_warning_and_installs(tmp_path):
    """The build backend, in a fresh virtual environment with its own build requirements,
    with every warning an error: the next deprecation of the backend (as that of a licence
    written as a TOML table, refused from 2027-02-18) fails here, not in a class's install."""
    src, venv, dist = tmp_path / "src", tmp_path / "venv", tmp_path / "dist"
    shutil.copytree(
        ROOT, src,
        ignore=shutil.ignore_patterns(".*", "build", "*.egg-info", "__pycache__", *_NOT_BUILT),
    )  # fmt: skip
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    python = str(venv / "bin" / "python")
    requires = tomllib.loads((ROOT / "pyproject.toml").read_text())["build-system"]["requires"]
    subprocess.run([python, "-m", "pip", "install", "-q", *requires], check=True)
    build = f"from setuptools import build_meta as b; print(b.build_wheel({str(dist)!r}))"
    run = subprocess.run(
        [python, "-W", "error", "-c", build], cwd=src, capture_output=True, text=True
    )
    assert run.returncode == 0, f"the build warned or failed:\n{run.stdout}\n{run.stderr}"
    (wheel,) = dist.glob("*.whl")
    subprocess.run([python, "-m", "pip", "install", "-q", "--no-deps", str(wheel)], check=True)
    meta = subprocess.run(
        [python, "-c", "from importlib.metadata import metadata as m; "
         "print(m('minimal-autoavatar')['License-Expression'])"],
        capture_output=True, text=True, check=True, cwd=tmp_path,
    )  # fmt: skip
    assert meta.stdout.strip() == "MIT"


def _dry_run(*args: str) -> list[str]:
    """The commands `make -n -B ARGS` would run, in a scratch .venv path."""
    if shutil.which("make") is None:
        pytest.skip("no make on this machine")
    run = subprocess.run(
        ["make", "-n", "-B", "VENV=/nonexistent/venv", *args], cwd=ROOT,
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    return run.stdout.splitlines()


def test_the_install_is_quiet_unless_asked_and_the_demo_needs_no_test_tools():
    """`make demo` installs PyTorch and the package, quietly (pip's -qq: no pages of build
    warnings); the dev extras come with `make test`; VERBOSE=1 shows pip's own output."""
    quiet = [line for line in _dry_run("setup") if "pip install" in line]
    assert len(quiet) == 2 and all("--quiet --quiet" in line for line in quiet), quiet
    assert not any("[dev" in line for line in quiet), "the demo installs no test tools"
    dev = [line for line in _dry_run("setup-dev") if "pip install" in line]
    assert any('-e ".[dev]"' in line for line in dev), dev
    loud = [line for line in _dry_run("setup-dev", "VERBOSE=1") if "pip install" in line]
    assert len(loud) == 3 and not any("--quiet" in line for line in loud), loud
    make = (ROOT / "Makefile").read_text()
    assert re.search(r"\ntest: .*setup-dev", make) and re.search(r"\ndemo: setup\n", make)


def test_the_makefile_trains_every_shipped_model():
    """`make table1` and `make baselines` train the models `pretrained.SHIPPED_NAMES` lists."""
    from minimal_autoavatar.pretrained import SHIPPED_NAMES

    make = (ROOT / "Makefile").read_text()
    listed = re.search(r"^SHIPPED := ((?:.*\\\n)*.*)$", make, re.M).group(1)
    assert sorted(listed.replace("\\\n", " ").split()) == sorted(SHIPPED_NAMES)
    table1 = make.split("\ntable1:", 1)[1].split("\n\n", 1)[0]
    assert "$(SHIPPED:%=$(MODELS)/%.pt)" in table1 and "evaluate" in table1
