"""A 3D off-screen picture of an equilibrium scene (pyvista).

:func:`render_png` draws the capsule coloured by its meridional tension (with a scalar bar in
mN/m), the bonded contact patch in a solid colour, the test sphere translucent grey and the
pipette cut open along a plane through its axis (the half facing the camera removed) so that
the aspirated part of the capsule is visible, and writes it atomically (temporary file in the
same directory, then ``os.replace``). The 2D meridian plot (matplotlib) is
:func:`femcapsule.plotting.profile_png`.

Rendering needs an OpenGL context without a display. The vtk wheels from PyPI (9.4 and later)
choose one at run time: an X display if there is one, otherwise EGL, otherwise OSMesa, through
the system's libraries, which are not in the wheel. On Debian/Ubuntu either of

* ``apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri`` (EGL with Mesa's software
  rasteriser llvmpipe; what this project's machines use), or
* ``apt-get install libosmesa6`` (OSMesa; the fallback VTK tries last, not exercised on this
  project's machines)

is enough; no X server or Xvfb is needed. Without any of them VTK crashes the process (a
segmentation fault, not a Python exception), so :func:`render_png` first renders a tiny scene
in a subprocess (once per process) and raises :class:`RenderError` with this advice if that
fails. Without pyvista or vtk (the extra ``[render]`` not installed) it raises
:class:`femcapsule.errors.MissingDependency` naming the pip command instead; the OpenGL advice
is given only when pyvista and vtk are installed and the probe still fails.

The picture is cropped to its content (a small margin kept) and labels the capsule, the bonded
contact, the test sphere and the pipette. pyvista and vtk are imported only inside the
functions here.
"""

from __future__ import annotations

import functools
import io
import subprocess
import sys
from pathlib import Path

import numpy as np

from .errors import FemcapsuleError, require_installed
from .export import (
    PIPETTE_BEHIND_POLE,
    PIPETTE_WALL,
    capsule_surface,
    pipette_surface,
    sphere_centre_height,
    sphere_surface,
)
from .outputs import atomic_write_bytes
from .result import CONTACT, Equilibrium

INSTALL_HINT = (
    "off-screen rendering needs an OpenGL library VTK can load without a display: on Debian/Ubuntu "
    "'apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri' (EGL) or 'apt-get install libosmesa6' (OSMesa)"
)
BACKGROUND = (1.0, 1.0, 1.0)
TENSION_COLORMAP = "viridis"
CONTACT_COLOR = (0.70, 0.16, 0.16)
SPHERE_COLOR = (0.62, 0.62, 0.62)
GLASS_COLOR = (0.72, 0.80, 0.88)
LABEL_COLOR = (0.1, 0.1, 0.1)
CROP_MARGIN = 16  # pixels of background kept around the content
RENDER_PURPOSE = "3D rendering (femcapsule render --png, [output] png)"

_PROBE = r"""
import numpy as np, pyvista as pv
p = pv.Plotter(off_screen=True, window_size=(64, 48))
p.add_mesh(pv.Sphere(), color="red")
img = p.screenshot(return_img=True)
p.close()
print("ok" if np.ptp(img) > 0 else "blank")
"""


class RenderError(FemcapsuleError):
    """A picture cannot be made (no off-screen OpenGL, or the renderer produced a blank image)."""


@functools.lru_cache(maxsize=1)
def rendering_available() -> tuple[bool, str]:
    """Whether VTK can render off-screen here: (ok, detail), probed once in a subprocess.

    The probe runs in a child process because a missing OpenGL library makes VTK crash instead
    of raising. Takes about a second (importing pyvista); the answer is cached per process.
    """
    try:
        out = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True, timeout=120,
                             check=False)
    except (OSError, subprocess.SubprocessError) as exc:
        return False, f"probe could not run: {exc}"
    if out.returncode == 0 and out.stdout.strip().endswith("ok"):
        return True, "ok"
    last = (out.stderr.strip().splitlines() or ["(no message)"])[-1]
    return False, f"probe exited with status {out.returncode}: {last[:300]}"


def _polydata(surface, keep_cells=None):
    """pyvista.PolyData of a triangle Surface (optionally only some of its triangles)."""
    import pyvista as pv

    tri = surface.triangles if keep_cells is None else surface.triangles[keep_cells]
    faces = np.column_stack([np.full(len(tri), 3, dtype=np.int64), tri]).ravel()
    mesh = pv.PolyData(surface.points, faces)
    for name, values in surface.point_data.items():
        mesh.point_data[name] = values
    return mesh.clean(tolerance=0.0) if keep_cells is not None else mesh


def tension_range(equilibrium: Equilibrium) -> tuple[float, float]:
    """Colour range (mN/m) of the meridional tension over the free membrane (cap, cylinder, free).

    The bonded contact (tension not resolved, reported 0) is left out. A uniform tension (the
    fluid case) gets a +-5 % band so that the colour bar is readable.
    """
    p = equilibrium.problem
    prof = equilibrium.profile
    values = prof.tau_m[prof.region != CONTACT] * p.tension_scale_mN_per_m
    lo, hi = float(np.min(values)), float(np.max(values))
    if hi - lo <= 1e-9 * max(abs(hi), abs(lo), 1e-300):
        pad = 0.05 * abs(hi) if hi != 0 else 1e-3
        lo, hi = lo - pad, hi + pad
    return lo, hi


def _silence_vtk_warnings():
    """Lower VTK's stderr log to errors (the harmless 'bad X server connection' warning that
    precedes the EGL fallback); returns a function restoring the previous cutoff."""
    try:
        from vtkmodules.vtkCommonCore import vtkLogger
    except ImportError:  # pragma: no cover - older vtk
        return lambda: None
    previous = vtkLogger.GetCurrentVerbosityCutoff()
    vtkLogger.SetStderrVerbosity(vtkLogger.VERBOSITY_ERROR)
    return lambda: vtkLogger.SetStderrVerbosity(previous)


def require_rendering() -> None:
    """Raise unless a picture can be made here: MissingDependency (with the pip command) without
    pyvista or vtk; RenderError (with the system packages to install) when they are installed but
    VTK cannot open an off-screen OpenGL context."""
    for module in ("pyvista", "vtk"):
        require_installed(module, RENDER_PURPOSE)
    ok, detail = rendering_available()
    if not ok:
        raise RenderError(f"cannot render: pyvista is installed, but VTK cannot open an off-screen OpenGL "
                          f"context; {INSTALL_HINT} ({detail})")


def crop_to_content(image: np.ndarray, background=BACKGROUND, margin: int = CROP_MARGIN) -> np.ndarray:
    """``image`` (h, w, 3 uint8) cut to the bounding box of its non-background pixels plus
    ``margin`` pixels (within the image); unchanged when it is all background."""
    bg = np.round(np.asarray(background) * 255).astype(int)
    content = np.any(np.abs(image[..., :3].astype(int) - bg) > 8, axis=-1)
    rows, cols = np.flatnonzero(content.any(axis=1)), np.flatnonzero(content.any(axis=0))
    if not rows.size:
        return image
    top, bottom = max(rows[0] - margin, 0), min(rows[-1] + margin + 1, image.shape[0])
    left, right = max(cols[0] - margin, 0), min(cols[-1] + margin + 1, image.shape[1])
    return image[top:bottom, left:right]


def render_image(equilibrium: Equilibrium, *, window_size=(1200, 900), divisions: int = 96) -> np.ndarray:
    """The 3D scene as an (height, width, 3) uint8 RGB array, cropped to its content (see
    :func:`render_png`)."""
    require_rendering()
    import pyvista as pv

    p = equilibrium.problem
    rp = p.pipette_radius_um
    capsule = capsule_surface(equilibrium, divisions, "triangle")
    in_contact = (capsule.point_data["region"][capsule.triangles] == CONTACT).any(axis=1)
    membrane = _polydata(capsule, ~in_contact)
    contact = _polydata(capsule, in_contact)
    sphere = _polydata(sphere_surface(equilibrium, divisions, "triangle"))
    glass = _polydata(pipette_surface(equilibrium, divisions, "triangle"))
    # cut the pipette along the plane y = 0 and keep the far half y <= 0 (the camera looks from
    # +y); clip_closed_surface keeps the side the normal points to and closes the cut faces
    try:
        glass_half = glass.clip_closed_surface(normal=(0.0, -1.0, 0.0), origin=(0.0, 0.0, 0.0))
    except (RuntimeError, ValueError):  # vtk found the tube not manifold: an open cut will do
        glass_half = glass.clip(normal=(0.0, 1.0, 0.0), origin=(0.0, 0.0, 0.0), invert=True)

    restore = _silence_vtk_warnings()
    font_scale = max(0.4, window_size[1] / 900.0)  # pyvista's font sizes are in points, not relative

    def font(points: float) -> int:
        return max(6, round(points * font_scale))

    plotter = pv.Plotter(off_screen=True, window_size=tuple(int(v) for v in window_size))
    try:
        plotter.set_background(BACKGROUND)
        # no depth peeling: with Mesa's llvmpipe over EGL it drops translucent actors entirely;
        # plain alpha blending of the few translucent actors here is good enough
        clim = tension_range(equilibrium)
        plotter.add_mesh(
            membrane, scalars="tension_meridional_mN_per_m", cmap=TENSION_COLORMAP, clim=clim,
            smooth_shading=True, ambient=0.2, show_scalar_bar=True,
            scalar_bar_args=dict(title="meridional tension (mN/m)", vertical=True, position_x=0.84,
                                 position_y=0.2, width=0.05, height=0.6, color="black", fmt="%.4g",
                                 title_font_size=font(17), label_font_size=font(15), n_labels=5),
        )
        if contact.n_cells:
            plotter.add_mesh(contact, color=CONTACT_COLOR, smooth_shading=True, ambient=0.2)
        plotter.add_mesh(sphere, color=SPHERE_COLOR, opacity=0.35, smooth_shading=True)
        plotter.add_mesh(glass_half, color=GLASS_COLOR, opacity=0.55)
        d = equilibrium.to_dict()
        caption = (f"Pc/Pp = {d['internal_pressure_ratio']:.4g}    tension at the rim {d['tension_rim_mN_per_m']:.4g} "
                   f"mN/m    contact angle {d['contact_angle_deg']:.4g}\u00b0\n"
                   f"L = {d['length_um']:.4g} \u00b5m    Dc = {2 * p.contact_radius * rp:.4g} \u00b5m    "
                   f"Dp = {2 * p.sphere_radius * rp:.4g} \u00b5m    contact (bonded) in red")
        z_lo = -PIPETTE_BEHIND_POLE * rp
        z_hi = (sphere_centre_height(equilibrium) + p.sphere_radius) * rp
        centre = np.array([0.0, 0.0, 0.5 * (z_lo + z_hi)])
        span = z_hi - z_lo
        # a scale bar under the pipette over 5 um (added before the camera is set: adding
        # actors may reset the camera)
        x_ruler = -(1.0 + PIPETTE_WALL) * rp * 1.25
        plotter.add_ruler((x_ruler, 0.0, z_lo), (x_ruler, 0.0, z_lo + 5.0), title="\u00b5m", number_labels=2,
                          label_format="%.0f", font_size_factor=0.5, label_color="black", tick_color="black")
        # what is what: labels anchored beside each part (above it on the screen, x up)
        prof = equilibrium.profile
        r_max = float(np.max(prof.r)) * rp
        z_free = float(np.mean(prof.z[prof.region != CONTACT])) * rp
        z_sphere = sphere_centre_height(equilibrium) * rp
        anchors = np.array([
            [r_max + 0.35 * rp, 0.0, z_free],                                   # capsule
            [p.sphere_radius * rp * 1.08, 0.0, z_sphere],                       # sphere
            [(1.0 + PIPETTE_WALL) * rp + 0.3 * rp, 0.0, z_lo + 0.35 * rp],       # pipette
        ])
        plotter.add_point_labels(anchors, ["capsule", "test sphere", "pipette"], font_size=font(15),
                                 text_color=LABEL_COLOR, shape=None, show_points=False, always_visible=True,
                                 bold=False)
        # side view: z (pipette -> sphere) to the right, x up, from +y, a little above and ahead
        direction = np.array([0.45, 1.0, 0.2])
        direction /= np.linalg.norm(direction)
        plotter.camera_position = [tuple(centre + 2.2 * span * direction), tuple(centre), (1.0, 0.0, 0.0)]
        plotter.camera.view_angle = 30.0
        plotter.reset_camera()
        plotter.camera.zoom(1.1)
        # pan so the scene sits left of the colour bar (the right ~18 % of the frame)
        shift = np.array([0.0, 0.0, 0.1 * span])
        plotter.camera.position = tuple(np.add(plotter.camera.position, shift))
        plotter.camera.focal_point = tuple(np.add(plotter.camera.focal_point, shift))
        plotter.reset_camera_clipping_range()
        image = plotter.screenshot(return_img=True)
    finally:
        plotter.close()
        restore()
    image = np.asarray(image)[..., :3]
    if image.size == 0 or np.ptp(image) == 0:
        raise RenderError(f"renderer produced a blank image; {INSTALL_HINT}")
    return with_caption(crop_to_content(image), caption, font_points=11 * font_scale)


def with_caption(image: np.ndarray, caption: str, font_points: float = 11.0) -> np.ndarray:
    """``image`` (h, w, 3 uint8) with ``caption`` (lines of text) in a strip above it, drawn by
    matplotlib on the Agg canvas (no pyplot)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    dpi = 100.0
    lines = caption.count("\n") + 1
    strip = int(round(lines * font_points * 1.6 * dpi / 72.0 + 10))
    h, w = image.shape[:2]
    fig = Figure(figsize=(w / dpi, (h + strip) / dpi), dpi=dpi, facecolor=BACKGROUND)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes((0.0, 0.0, 1.0, h / (h + strip)))
    ax.imshow(image, interpolation="none")
    ax.set_axis_off()
    fig.text(8.0 / w, 1.0 - 5.0 / (h + strip), caption, ha="left", va="top", fontsize=font_points,
             color="black", linespacing=1.4)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def _png_bytes_of_array(image: np.ndarray) -> bytes:
    from matplotlib.image import imsave

    buffer = io.BytesIO()
    imsave(buffer, image, format="png")
    return buffer.getvalue()


def render_png(equilibrium: Equilibrium, path, *, window_size=(1200, 900), divisions: int = 96) -> Path:
    """Render the scene off-screen to a PNG file, atomically.

    Parameters
    ----------
    equilibrium : Equilibrium
    path : str or Path
        Destination PNG; replaced atomically (an existing file is untouched on failure).
    window_size : (width, height) in pixels
    divisions : int
        Azimuthal divisions of the meshes.

    Returns
    -------
    Path of the written file.

    Raises
    ------
    MissingDependency
        pyvista or vtk is not installed (the message names the pip command of ``[render]``).
    RenderError
        No off-screen OpenGL context is available (message says which system package to
        install) or the renderer returned a blank image.
    """
    image = render_image(equilibrium, window_size=window_size, divisions=divisions)
    return atomic_write_bytes(path, _png_bytes_of_array(image))


__all__ = ["INSTALL_HINT", "RenderError", "crop_to_content", "with_caption", "render_image", "render_png", "rendering_available",
           "require_rendering", "tension_range"]
