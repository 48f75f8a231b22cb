"""Fast mode parsing and headless figures."""

from __future__ import annotations

import imageio.v2 as imageio
import numpy as np
import pytest
import trimesh

from minimal_autoavatar import settings, viz


@pytest.mark.parametrize(("value", "fast"), [("", False), ("0", False), ("1", True), ("yes", True)])
def test_fast_mode(monkeypatch, value, fast):
    monkeypatch.setenv(settings.FAST_ENV, value)
    assert settings.fast_mode() is fast
    assert settings.pick("normal", "fast") == ("fast" if fast else "normal")


def test_fast_mode_refuses_typos(monkeypatch):
    monkeypatch.setenv(settings.FAST_ENV, "ture")
    with pytest.raises(ValueError, match="AUTOAVATAR_FAST"):
        settings.fast_mode()


def test_backend_is_static_outside_a_notebook(monkeypatch):
    monkeypatch.delenv("AUTOAVATAR_PYVISTA_BACKEND", raising=False)
    assert viz.choose_backend() == "static"
    monkeypatch.setenv("AUTOAVATAR_PYVISTA_BACKEND", "interactive")
    with pytest.raises(ValueError, match="trame"):
        viz.choose_backend()


def test_offscreen_screenshot_and_animation(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.3)
    pl = viz.plotter()
    pl.add_mesh(viz.polydata(sphere.vertices, sphere.faces), color="tan")
    img = pl.screenshot(return_img=True)
    pl.close()
    assert img.ndim == 3 and img.std() > 1  # something was drawn
    frames = np.stack([sphere.vertices * (1 + 0.1 * t) for t in range(6)])
    scalars = [np.tile(np.arange(6.0)[:, None], (1, len(sphere.vertices)))]
    path = viz.animate(
        frames, sphere.faces, tmp_path / "a.gif", scalars=scalars, clim=(0, 5), stride=2
    )
    gif = imageio.mimread(path)
    assert len(gif) == 3 and gif[0].shape[:2] == (480, 480)
    assert np.abs(gif[0].astype(float) - gif[-1].astype(float)).mean() > 1  # frames differ
