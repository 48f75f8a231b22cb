"""The learner's real path: JupyterLab in a real browser, Run All Cells, every notebook.

JupyterLab is started on the loopback with a random token, in a scratch copy of the
notebooks (so nothing is saved into the committed ones), with the environment a learner has:
no ``CI`` and no forced pyvista backend, so the 3D figures are trame widgets. Chromium, driven
by Playwright, opens each notebook and runs all its cells from the menu. Then, per notebook:
the kernel never died or restarted, every code cell ran, no cell shows an error or any
stderr output (warnings included), and every 3D view is an interactive trame widget whose
page connected to its server and drew the scene. A screenshot per notebook lands in
``outputs/lab/`` (``AUTOAVATAR_LAB_ARTIFACTS`` to change it).

Marked ``browser`` and left out of ``make test``; ``make test-lab`` runs it (``NOTEBOOKS="00
03"`` for some). It needs the ``browser`` extra (Playwright) and a Chromium: Debian's
``apt-get install chromium``, or ``python -m playwright install chromium`` where downloads
are allowed, or ``AUTOAVATAR_CHROMIUM=/path/to/chrome``.

Harmless and allowed: the trame page first asks its server for a ParaView session manager
(``POST .../paraview/``), gets 405, and connects by WebSocket instead; one per 3D view.
"""

from __future__ import annotations

import io
import json
import os
import re
import secrets
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import nbformat
import numpy as np
import pytest
from PIL import Image

pytestmark = pytest.mark.browser

ROOT = Path(__file__).resolve().parent.parent
ALL = sorted((ROOT / "notebooks").glob("*.ipynb"))
CHOSEN = os.environ.get("AUTOAVATAR_LAB_NOTEBOOKS", "").split()
NOTEBOOKS = [p for p in ALL if not CHOSEN or p.name[:2] in CHOSEN]
ARTIFACTS = Path(os.environ.get("AUTOAVATAR_LAB_ARTIFACTS", ROOT / "outputs" / "lab"))
TIMEOUT = float(os.environ.get("AUTOAVATAR_LAB_TIMEOUT", 1800))  # seconds per notebook
CHROMIUM_FLAGS = [  # no sandbox as root; no background traffic on a closed network
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
# The only failed requests allowed: trame's session-manager probe (module docstring).
ALLOWED_FAILURES = re.compile(r"^405 POST http://localhost:\d+/paraview/$")
ALLOWED_CONSOLE = re.compile(r"^Failed to load resource: .*status of 405 \(Method Not Allowed\)$")
TRAME_PAGE = re.compile(r"^http://localhost:\d+/index\.html\?ui=")
DRAWN_STD = 20.0  # grey-level std of a drawn view; its toolbar over nothing gives about 13


def _chromium() -> str | None:
    """The browser to drive: AUTOAVATAR_CHROMIUM, a system Chromium, else Playwright's own."""
    if os.environ.get("AUTOAVATAR_CHROMIUM"):
        return os.environ["AUTOAVATAR_CHROMIUM"]
    names = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
    return next(filter(None, map(shutil.which, names)), None)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """A JupyterLab server on the loopback over a scratch copy of the notebooks."""
    root = tmp_path_factory.mktemp("lab")
    shutil.copytree(ROOT / "notebooks", root / "notebooks")
    port, token = _free_port(), secrets.token_hex(16)
    env = {k: v for k, v in os.environ.items() if k not in ("CI", "AUTOAVATAR_PYVISTA_BACKEND")}
    # No "get notified about Jupyter news?" toast over the notebook (and no request for it);
    # every cell kept in the page (JupyterLab's default drops cells scrolled far out of
    # sight, and their prompts and 3D views with them, from what the test can read).
    settings = {
        "apputils-extension/notification": {"fetchNews": "false", "checkForUpdates": False},
        "notebook-extension/tracker": {"windowingMode": "none"},
    }
    for name, values in settings.items():
        path = root / "lab-settings" / "@jupyterlab" / f"{name}.jupyterlab-settings"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(values))
    env["JUPYTERLAB_SETTINGS_DIR"] = str(root / "lab-settings")
    log = open(root / "jupyter.log", "w")  # noqa: SIM115  (closed below)
    proc = subprocess.Popen(
        [sys.executable, "-m", "jupyter", "lab", "--no-browser", "--allow-root",
         "--ServerApp.ip=127.0.0.1", f"--ServerApp.port={port}", "--ServerApp.port_retries=0",
         f"--IdentityProvider.token={token}", f"--ServerApp.root_dir={root}",
         f"--LabApp.workspaces_dir={root / 'workspaces'}",
         "--LabApp.check_for_updates_class=jupyterlab.NeverCheckForUpdate"],
        env=env, stdout=log, stderr=subprocess.STDOUT,
    )  # fmt: skip
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while True:
        try:
            urllib.request.urlopen(f"{base}/api/status?token={token}", timeout=5)
            break
        except OSError:
            if proc.poll() is not None or time.monotonic() > deadline:
                log.close()
                pytest.fail(f"JupyterLab did not start:\n{(root / 'jupyter.log').read_text()}")
            time.sleep(1)
    yield {"base": base, "token": token, "root": root, "log": root / "jupyter.log"}
    proc.terminate()
    try:
        proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
    log.close()


@pytest.fixture(scope="module")
def browser():
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.fail('Playwright is missing: pip install -e ".[browser]" (make test-lab does).')
    executable = _chromium()
    with sync_playwright() as p:
        try:
            b = p.chromium.launch(executable_path=executable, headless=True, args=CHROMIUM_FLAGS)
        except Exception as err:  # Playwright's own browser is not installed either
            pytest.fail(
                f"no Chromium to drive ({str(err).splitlines()[0]}): on Debian or Ubuntu "
                "`apt-get install chromium`, elsewhere `python -m playwright install chromium`, "
                "or set AUTOAVATAR_CHROMIUM to a Chrome or Chromium executable."
            )
        yield b
        b.close()


def _prompts(page) -> list[str]:
    return page.eval_on_selector_all(
        ".jp-Notebook .jp-CodeCell .jp-InputPrompt", "els => els.map(e => e.textContent.trim())"
    )


def _shut_down_kernels(lab) -> None:
    """End every kernel of the server (a notebook's kernel would outlive its closed page)."""

    def call(method: str, path: str):
        request = urllib.request.Request(f"{lab['base']}{path}?token={lab['token']}", method=method)
        with urllib.request.urlopen(request, timeout=30) as response:
            return json.loads(response.read() or b"null")

    for session in call("GET", "/api/sessions"):
        call("DELETE", f"/api/sessions/{session['id']}")


def _menu(page, menu: str, item: str) -> None:
    """Click ``item`` (a regular expression) in the menu bar's ``menu``, as a learner does."""
    page.locator(".lm-MenuBar-itemLabel", has_text=re.compile(f"^{menu}$")).click()
    page.locator(".lm-Menu-itemLabel", has_text=re.compile(f"^{item}$")).click()


def _run_all(page, n_code: int, log: Path) -> tuple[float, str | None]:
    """Run All Cells from the menu; wait until every code cell has run. (seconds, failure)."""
    _menu(page, "Run", "Run All Cells")
    start = time.monotonic()
    while True:
        time.sleep(1)
        elapsed = time.monotonic() - start
        for dialog in page.locator(".jp-Dialog").all():
            return elapsed, f"a dialog opened: {dialog.inner_text()[:300]!r}"
        text = log.read_text()
        if re.search(r"restarting kernel|Kernel restarted|died", text, re.I):
            return elapsed, "the kernel died (server log: " + text[-600:] + ")"
        prompts = _prompts(page)
        ran = [p for p in prompts if re.fullmatch(r"\[\d+\]:", p)]
        if len(ran) == n_code and not any("*" in p for p in prompts):
            return elapsed, None
        if elapsed > TIMEOUT:
            return elapsed, f"{len(ran)} of {n_code} code cells ran in {TIMEOUT:.0f} s"


def _wait_drawn(frame, timeout: float = 120) -> dict:
    """Scroll a trame view into sight (it draws only when visible) and wait until it shows
    its server's rendered image: whether it did, after how many seconds, how much its pixels
    vary (``DRAWN_STD``), and the view's screenshot (PNG bytes)."""
    element = frame.frame_element()
    element.scroll_into_view_if_needed()
    start = time.monotonic()
    while True:
        images = frame.evaluate(
            "() => [...document.querySelectorAll('img')]"
            ".filter(e => e.complete && e.naturalWidth > 50 && e.naturalHeight > 50).length"
        )
        png = element.screenshot()
        std = float(np.asarray(Image.open(io.BytesIO(png)).convert("L"), dtype=float).std())
        if (images and std >= DRAWN_STD) or time.monotonic() - start > timeout:
            break
        time.sleep(1)
    return {
        "url": frame.url,
        "image": bool(images),
        "seconds": round(time.monotonic() - start, 1),
        "pixel std": round(std, 1),
        "png": png,
    }


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_run_all_cells_in_jupyterlab(lab, browser, path):
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    nb = nbformat.read(path, as_version=4)
    n_code = sum(c.cell_type == "code" for c in nb.cells)
    n_3d = sum(  # each shows one plotter
        "viz.plotter(" in c.source and "pl.show()" in c.source
        for c in nb.cells
        if c.cell_type == "code"
    )
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    failed_requests, console_errors = [], []
    page.on(
        "response",
        lambda r: (
            failed_requests.append(f"{r.status} {r.request.method} {r.url}")
            if r.status >= 400
            else None
        ),
    )
    page.on("console", lambda m: console_errors.append(m.text) if m.type == "error" else None)
    # ?reset: a new workspace, so only this notebook's tab is open
    url = f"{lab['base']}/lab/tree/notebooks/{path.name}?reset&token={lab['token']}"
    page.goto(url)
    page.wait_for_selector(".jp-Notebook .jp-CodeCell", timeout=120_000)
    time.sleep(2)  # the kernel connects
    seconds, failure = _run_all(page, n_code, lab["log"])
    frames = [f for f in page.frames if TRAME_PAGE.match(f.url)] if failure is None else []
    views = [_wait_drawn(frame) for frame in frames]
    for k, view in enumerate(views):
        (ARTIFACTS / f"{path.stem}_view{k}.png").write_bytes(view.pop("png"))
    if frames:  # the page with its first 3D view in sight
        _wait_drawn(frames[0])
    page.screenshot(path=str(ARTIFACTS / f"{path.stem}.png"))
    saves = lab["log"].read_text().count(f"Saving file at /notebooks/{path.name}")
    _menu(page, "File", r"Save( Notebook)?")
    deadline = time.monotonic() + 60
    while lab["log"].read_text().count(f"Saving file at /notebooks/{path.name}") == saves:
        assert time.monotonic() < deadline, f"{path.name}: JupyterLab did not save the notebook"
        time.sleep(0.5)
    page.close()
    _shut_down_kernels(lab)
    summary = {
        "notebook": path.stem,
        "seconds": round(seconds, 1),
        "code cells": n_code,
        "3D cells": n_3d,
        "trame views": len(views),
        "views": views,
        "failed requests": failed_requests,
        "console errors": console_errors,
    }
    (ARTIFACTS / f"{path.stem}.json").write_text(json.dumps(summary, indent=1))
    print(json.dumps(summary))
    assert failure is None, f"{path.name}: {failure}"

    saved = nbformat.read(lab["root"] / "notebooks" / path.name, as_version=4)
    problems = []
    for i, cell in enumerate(saved.cells):
        if cell.cell_type != "code":
            continue
        if not cell.get("execution_count"):
            problems.append(f"cell {i} did not run")
        for out in cell.outputs:
            if out.output_type == "error":
                problems.append(f"cell {i} raised {out.ename}: {out.evalue}")
            elif out.output_type == "stream" and out.name == "stderr":
                problems.append(f"cell {i} wrote to stderr (a warning box): {out.text[:300]!r}")
    assert not problems, f"{path.name}:\n" + "\n".join(problems)

    assert len(views) == n_3d, f"{path.name}: {n_3d} 3D cells, {len(views)} trame widgets: {views}"
    blank = [v for v in views if not v["image"] or v["pixel std"] < DRAWN_STD]
    assert not blank, f"{path.name}: trame views that drew nothing: {blank}"
    unexpected = [r for r in failed_requests if not ALLOWED_FAILURES.match(r)]
    assert not unexpected, f"{path.name}: failed requests: {unexpected}"
    # the browser logs each failed request once more, as an error of its own
    errors = [e for e in console_errors if not ALLOWED_CONSOLE.search(e)]
    assert not errors, f"{path.name}: errors in the browser's console: {errors}"
