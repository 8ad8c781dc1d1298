"""Tests of femcapsule.render (off-screen 3D pictures) and of the 2D meridian plot
(femcapsule.plotting), by pixel statistics.

The pictures are judged by numbers, not by eye: fraction of non-background pixels, colours of
the tension colormap where the capsule must be, and the direction of the colour gradient for a
tension that grows along the meridian.
"""

from __future__ import annotations

import colorsys
import dataclasses
import os
import subprocess
import sys

import numpy as np
import pytest
from matplotlib import colormaps
from matplotlib.colors import to_rgb
from matplotlib.image import imread

from femcapsule import cmc, plotting, render
from femcapsule.geometry import Problem

WINDOW = (480, 360)  # small windows keep the tests fast; the layout is relative to the window


@pytest.fixture(scope="module")
def equilibrium():
    problem = Problem(area=135 / 6.25, volume=130 / 15.625, contact_radius=0.6, sphere_radius=1.2, mu=0.0,
                      pipette_radius_um=2.5, suction_Pa=10)
    return cmc.solve(problem)[0]


@pytest.fixture(scope="module")
def graded_equilibrium(equilibrium):
    """The same shape with a meridional tension rising 50 % from the cap pole to the rim."""
    prof = equilibrium.profile
    tau = prof.tau_m * (1.0 + 0.5 * prof.a / prof.a.max())
    return dataclasses.replace(equilibrium, profile=dataclasses.replace(prof, tau_m=tau))


def rgb(path):
    image = imread(path)
    assert image.dtype == np.float32 and image.max() <= 1.0
    return image[..., :3].astype(float)


def chroma(image):
    return image.max(axis=-1) - image.min(axis=-1)


def hue(image):
    flat = image.reshape(-1, 3)
    return np.array([colorsys.rgb_to_hsv(*px)[0] for px in flat]).reshape(image.shape[:2])


def test_rendering_is_available_here():
    ok, detail = render.rendering_available()
    assert ok, f"{render.INSTALL_HINT}: {detail}"


@pytest.fixture(scope="module")
def uniform_png(equilibrium, tmp_path_factory):
    path = tmp_path_factory.mktemp("render") / "scene.png"
    assert render.render_png(equilibrium, path, window_size=WINDOW, divisions=48) == path
    return path


def test_png_is_non_blank_and_shows_the_scene(uniform_png):
    image = rgb(uniform_png)
    # cropped to the scene (no wider than the window) plus a caption strip above it
    assert image.shape[1] <= WINDOW[0] and image.shape[0] <= WINDOW[1] + 80 and image.shape[2] == 3
    background = np.all(image > 0.97, axis=-1)
    # capsule, sphere, pipette and colour bar: a sizeable but not overwhelming share of the frame
    assert 0.15 < 1.0 - background.mean() < 0.8
    assert sorted(p.name for p in uniform_png.parent.iterdir()) == ["scene.png"]  # no temporaries


def test_png_has_no_wide_white_margins(uniform_png):
    """Every edge of the picture is within a few pixels of something drawn (crop_to_content)."""
    content = ~np.all(rgb(uniform_png) > 0.97, axis=-1)
    rows, cols = np.flatnonzero(content.any(axis=1)), np.flatnonzero(content.any(axis=0))
    margin = render.CROP_MARGIN + 2
    assert rows[0] <= margin and cols[0] <= margin
    assert content.shape[0] - 1 - rows[-1] <= margin and content.shape[1] - 1 - cols[-1] <= margin


def test_crop_to_content_keeps_a_margin():
    image = np.full((100, 200, 3), 255, dtype=np.uint8)
    image[40:50, 60:90] = (10, 20, 30)
    cropped = render.crop_to_content(image, margin=5)
    assert cropped.shape == (20, 40, 3)
    assert np.array_equal(cropped[5:15, 5:35], image[40:50, 60:90])
    assert render.crop_to_content(np.full((4, 4, 3), 255, dtype=np.uint8)).shape == (4, 4, 3)


def test_png_labels_capsule_sphere_and_pipette(equilibrium, monkeypatch):
    """The labels are added as point labels at the parts they name (pyvista's add_point_labels)."""
    import pyvista as pv

    seen = []
    original = pv.Plotter.add_point_labels

    def spy(self, points, labels, *args, **kwargs):
        seen.append((np.asarray(points), list(labels)))
        return original(self, points, labels, *args, **kwargs)

    monkeypatch.setattr(pv.Plotter, "add_point_labels", spy)
    render.render_image(equilibrium, window_size=WINDOW, divisions=24)
    points, labels = seen[-1]
    assert labels == ["capsule", "test sphere", "pipette"]
    rp = equilibrium.problem.pipette_radius_um
    assert points[0][0] > equilibrium.profile.r.max() * rp          # above the capsule
    assert points[1][0] > equilibrium.problem.sphere_radius * rp     # above the sphere
    assert points[2][2] < 0.0                                        # at the pipette's back (behind the pole)


def test_capsule_shows_the_colormap_colour_of_its_tension(uniform_png):
    """Fluid membrane: uniform tension at mid-range (clim is +-5 %), i.e. viridis(0.5) shaded."""
    image = rgb(uniform_png)
    height, width = image.shape[:2]
    scene = image[:, : int(0.82 * width)]  # left of the vertical colour bar
    expected_hue = colorsys.rgb_to_hsv(*colormaps["viridis"](0.5)[:3])[0]
    coloured = chroma(scene) > 0.2
    near = coloured & (np.abs(hue(scene) - expected_hue) < 0.04)
    assert near.mean() > 0.05, f"capsule pixels of the expected colour: {near.mean():.4f}"
    # the colour bar on the right: the whole colormap, many distinct hues
    bar = image[int(0.2 * height):int(0.8 * height), int(0.82 * width):]
    bar_coloured = chroma(bar) > 0.2
    hues = hue(bar)[bar_coloured]
    assert np.unique(np.floor(hues * 36)).size >= 6


def test_colour_follows_the_tension(graded_equilibrium, tmp_path):
    """Low tension at the cap pole (dark violet end of viridis), high at the rim (yellow end)."""
    path = render.render_png(graded_equilibrium, tmp_path / "graded.png", window_size=WINDOW, divisions=48)
    image = rgb(path)
    scene = image[:, : int(0.82 * image.shape[1])]  # left of the colour bar
    coloured = chroma(scene) > 0.2
    cols = np.flatnonzero(coloured.any(axis=0))
    left, right = cols.min(), cols.max()
    width = right - left
    yellowness = scene[..., 0] + scene[..., 1] - 2.0 * scene[..., 2]  # viridis: < 0 low end, > 0 high end
    low_end = coloured[:, left:left + width // 6]
    high_end = coloured[:, right - width // 3:right]
    assert low_end.sum() > 50 and high_end.sum() > 50
    assert yellowness[:, left:left + width // 6][low_end].mean() < -0.1
    # the high end mixes the yellow rim with the red contact patch seen through the sphere
    assert yellowness[:, right - width // 3:right][high_end].mean() > 0.3
    yellow = np.array(colormaps["viridis"](1.0)[:3])
    assert np.any(np.linalg.norm(scene - yellow, axis=-1) < 0.15)


def test_missing_pyvista_names_the_pip_command_not_opengl(equilibrium, tmp_path, monkeypatch):
    """Without pyvista the message is the extra's pip command; the OpenGL advice is not given."""
    from femcapsule.errors import MissingDependency

    monkeypatch.setitem(sys.modules, "pyvista", None)
    probed = []
    monkeypatch.setattr(render, "rendering_available", lambda: probed.append(1) or (False, "never asked"))
    with pytest.raises(MissingDependency) as err:
        render.render_png(equilibrium, tmp_path / "x.png", window_size=WINDOW)
    message = str(err.value)
    assert 'pyvista, which is not installed: pip install "femcapsule[render]"' in message
    assert "apt-get" not in message and "OpenGL" not in message and not probed
    assert list(tmp_path.iterdir()) == []


def test_render_failure_leaves_old_file(equilibrium, tmp_path, monkeypatch):
    path = tmp_path / "scene.png"
    path.write_bytes(b"old picture")
    monkeypatch.setattr(render, "rendering_available", lambda: (False, "simulated: no OpenGL"))
    with pytest.raises(render.RenderError, match="apt-get install"):
        render.render_png(equilibrium, path, window_size=WINDOW)
    assert path.read_bytes() == b"old picture"
    assert [p.name for p in tmp_path.iterdir()] == ["scene.png"]


def test_probe_reports_a_crashing_renderer(monkeypatch):
    """VTK without OpenGL segfaults; the probe runs in a child and turns that into (False, why)."""
    monkeypatch.setattr(render, "_PROBE", "import os; os.abort()")
    render.rendering_available.cache_clear()
    try:
        ok, detail = render.rendering_available()
    finally:
        render.rendering_available.cache_clear()
    assert not ok
    assert "status" in detail


def test_tension_range_pads_uniform_tension(equilibrium, graded_equilibrium):
    t = equilibrium.to_dict()["tension_pipette_mN_per_m"]
    lo, hi = render.tension_range(equilibrium)
    assert lo == pytest.approx(0.95 * t, rel=1e-12) and hi == pytest.approx(1.05 * t, rel=1e-12)
    lo, hi = render.tension_range(graded_equilibrium)
    assert lo == pytest.approx(t, rel=1e-12) and hi == pytest.approx(1.5 * t, rel=1e-12)


def test_profile_png(equilibrium, tmp_path):
    path = tmp_path / "profile.png"
    path.write_bytes(b"old")
    assert plotting.profile_png(equilibrium, path) == path
    image = rgb(path)
    assert image.shape[0] > 300 and image.shape[1] > 600
    assert 0.02 < 1.0 - np.all(image > 0.97, axis=-1).mean() < 0.6
    for colour in plotting.REGION_COLORS.values():  # every region is drawn in its colour
        close = np.linalg.norm(image - np.array(to_rgb(colour)), axis=-1) < 0.08
        assert close.sum() > 30, colour
    assert [p.name for p in tmp_path.iterdir()] == ["profile.png"]


def test_profile_figure_is_equal_aspect_in_micrometres(equilibrium):
    fig = plotting.profile_figure(equilibrium)
    ax = fig.axes[0]
    assert ax.get_aspect() == 1.0
    assert ax.get_xlabel() == "z (\u00b5m)" and ax.get_ylabel() == "r (\u00b5m)"  # the micro sign
    # the meridian spans z from the cap pole (0) past the rim, and r = +-Rp on the wall
    lines = [line for line in ax.get_lines() if line.get_label() in ("cap", "free")]
    z = np.concatenate([line.get_xdata() for line in lines])
    r = np.concatenate([line.get_ydata() for line in lines])
    assert z.min() == pytest.approx(0.0, abs=1e-12)
    assert r.max() == pytest.approx(2.5, rel=1e-12)


def test_import_does_not_load_pyvista_vtk_meshio():
    code = ("import sys, femcapsule.export, femcapsule.render; "
            "print(sorted(m for m in ('meshio', 'pyvista', 'vtk', 'vtkmodules') if m in sys.modules))")
    env = dict(os.environ)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
    assert out.stdout.strip() == "[]"
