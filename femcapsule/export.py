"""3D surface meshes of an equilibrium scene (capsule, test sphere, pipette) and files for them.

The axisymmetric meridian of :meth:`Equilibrium.full_profile` (cap, cylinder, free region and
the contact region on the sphere) is revolved about the pipette axis z into one closed,
watertight surface:

* the two axis points of the meridian (the pole of the cap in the pipette and the pole of the
  contact region on the sphere) become single mesh points closed by fans of triangles, so there
  are no degenerate quads and no repeated pole points;
* each interior meridian point becomes a ring of ``divisions`` points at azimuths
  ``2 pi k / divisions``; the seam at azimuth 0 is closed by index arithmetic, with no
  duplicate points;
* points where the solvers' profile repeats a sample (region junctions) are merged, keeping
  the first sample's data (at the contact perimeter: the free region's tension, the tension at
  the rim, rather than the 0 reported inside the bonded contact);
* every cell is ordered counter-clockwise seen from outside (outward normals), so the
  divergence-theorem volume :func:`enclosed_volume` is positive.

Coordinates are in micrometres; point data carry physical units in their names. The test sphere
and the pipette (a glass tube with inner radius Rp, from its mouth at the point where the
membrane leaves the wall back past the pole of the cap) are separate closed meshes.

Polyhedral error: rings are inscribed regular polygons, so the surface area and the enclosed
volume of a mesh fall short of those of the revolved meridian polyline by a relative amount
``~ pi**2 / (6 N**2)`` (area) and ``~ 2 pi**2 / (3 N**2)`` (volume), ``N = divisions``; the
polyline itself differs from the smooth meridian by the profile's sampling error (about 1e-5
relative for the default cmc profile). Tests check both.

meshio is imported only inside the functions that build meshio objects or write files, so
``import femcapsule.export`` costs nothing when no export is asked for.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import FemcapsuleError, SceneError, require_installed
from .outputs import atomic_write_all
from .result import Equilibrium

# names of the point-data arrays of the capsule mesh (the file format's contract)
POINT_DATA_NAMES = (
    "tension_meridional_mN_per_m",
    "tension_circumferential_mN_per_m",
    "stretch_meridional",
    "stretch_circumferential",
    "region",
    "arc_length_um",
)
CELL_TYPES = ("quad", "triangle")
FORMATS = {".vtu": "vtu", ".vtk": "vtk", ".xdmf": "xdmf", ".xmf": "xdmf"}
DEFAULT_DIVISIONS = 64
PIPETTE_WALL = 0.2  # wall thickness / Rp
PIPETTE_BEHIND_POLE = 1.0  # how far the tube reaches behind the pole of the cap, / Rp


class ExportError(FemcapsuleError):
    """A scene cannot be turned into a mesh (e.g. its meridian does not close on the axis)."""


@dataclass
class Surface:
    """A surface mesh as plain arrays (no meshio), the common form of every builder here.

    Attributes
    ----------
    points : (n, 3) float array
        Coordinates (micrometres once scaled by the public builders).
    triangles : (k, 3) int array
    quads : (m, 4) int array
        Cells, counter-clockwise seen from outside.
    point_data : dict of name -> (n,) array
    """

    points: np.ndarray
    triangles: np.ndarray
    quads: np.ndarray
    point_data: dict

    def cell_blocks(self) -> list[tuple[str, np.ndarray]]:
        """Non-empty cell blocks in meshio's (type, connectivity) form."""
        return [(kind, cells) for kind, cells in (("triangle", self.triangles), ("quad", self.quads)) if len(cells)]

    def to_meshio(self):
        from .errors import require

        meshio = require("meshio", "meshio meshes (femcapsule export, [output] mesh)")
        return meshio.Mesh(self.points, self.cell_blocks(), point_data=dict(self.point_data))


# ---- validation -----------------------------------------------------------------------------
def _check_divisions(divisions) -> int:
    if isinstance(divisions, bool) or not isinstance(divisions, (int, np.integer)) or divisions < 3:
        raise SceneError(f"divisions must be an integer >= 3, got {divisions!r}", key="divisions")
    return int(divisions)


def _check_cell(cell) -> str:
    if cell not in CELL_TYPES:
        raise SceneError(f"cell must be 'quad' or 'triangle', got {cell!r}", key="cell")
    return cell


# ---- revolution -----------------------------------------------------------------------------
def _ring_cells(lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Quads between two rings of point indices (same azimuths), outward for a CCW meridian.

    With the meridian running counter-clockwise in the (r, z) half-plane around the enclosed
    region, (lower k, lower k+1, upper k+1, upper k) is counter-clockwise seen from outside:
    its normal is e_phi x e_s, the outward normal.
    """
    nxt = np.roll(np.arange(lower.size), -1)
    return np.column_stack([lower, lower[nxt], upper[nxt], upper])


def _split_quads(quads: np.ndarray) -> np.ndarray:
    """Two triangles per quad along the (0, 2) diagonal, orientation kept."""
    if not len(quads):
        return np.empty((0, 3), dtype=quads.dtype)
    return np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])


def _finish(points, triangles, quads, cell, point_data) -> Surface:
    triangles = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    quads = np.asarray(quads, dtype=np.int64).reshape(-1, 4)
    if cell == "triangle":
        triangles = np.concatenate([triangles, _split_quads(quads)])
        quads = np.empty((0, 4), dtype=np.int64)
    return Surface(points=np.asarray(points, dtype=float), triangles=triangles, quads=quads, point_data=point_data)


def revolve_meridian(r, z, divisions: int = DEFAULT_DIVISIONS, cell: str = "quad", point_data=None) -> Surface:
    """Closed surface of revolution of a meridian that starts and ends on the axis.

    Parameters
    ----------
    r, z : (m,) arrays, m >= 3
        Meridian from one axis point (r = 0) to the other; interior points must have r > 0 and
        the path must run counter-clockwise in the (r, z) half-plane around the enclosed region
        (it is reversed, together with ``point_data``, when it runs the other way).
    divisions : int >= 3
        Points per ring (azimuthal divisions).
    cell : "quad" or "triangle"
        "quad": quads between rings plus triangle fans at the two poles; "triangle": every
        quad split in two.
    point_data : dict of name -> (m,) array, optional
        Meridian values, copied to every point of a ring.

    Returns
    -------
    Surface
        2 + (m - 2) * divisions points; the poles are points 0 and the last.

    Raises
    ------
    ExportError
        If an end is off the axis or an interior point is on it.
    """
    divisions = _check_divisions(divisions)
    cell = _check_cell(cell)
    r = np.asarray(r, dtype=float)
    z = np.asarray(z, dtype=float)
    point_data = {k: np.asarray(v) for k, v in (point_data or {}).items()}
    scale = max(float(np.max(np.abs(r))), float(np.ptp(z)), 1e-300)
    if r.size < 3 or abs(r[0]) > 1e-9 * scale or abs(r[-1]) > 1e-9 * scale:
        raise ExportError("meridian must start and end on the axis (r = 0) to close the surface")
    if np.any(r[1:-1] <= 1e-9 * scale):
        raise ExportError("meridian touches the axis between its ends: the surface would pinch off")
    # shoelace area of the meridian closed along the axis: > 0 for counter-clockwise
    if np.sum(r[:-1] * z[1:] - r[1:] * z[:-1]) < 0:
        r, z = r[::-1], z[::-1]
        point_data = {k: v[::-1] for k, v in point_data.items()}
    n_rings = r.size - 2
    phi = 2.0 * math.pi * np.arange(divisions) / divisions
    ring_r = r[1:-1, None]
    ring_points = np.stack(
        [ring_r * np.cos(phi), ring_r * np.sin(phi), np.broadcast_to(z[1:-1, None], (n_rings, divisions))], axis=-1
    ).reshape(-1, 3)
    points = np.concatenate([[[0.0, 0.0, z[0]]], ring_points, [[0.0, 0.0, z[-1]]]])
    first_pole, last_pole = 0, points.shape[0] - 1
    rings = 1 + np.arange(n_rings * divisions).reshape(n_rings, divisions)
    quads = [_ring_cells(rings[j], rings[j + 1]) for j in range(n_rings - 1)]
    quads = np.concatenate(quads) if quads else np.empty((0, 4), dtype=np.int64)
    nxt = np.roll(np.arange(divisions), -1)
    first, last = rings[0], rings[-1]
    # pole fans: the quad rule with the pole standing in for the collapsed ring
    fan_first = np.column_stack([np.full(divisions, first_pole), first[nxt], first])
    fan_last = np.column_stack([last, last[nxt], np.full(divisions, last_pole)])
    data = {k: np.concatenate([v[:1], np.repeat(v[1:-1], divisions), v[-1:]]) for k, v in point_data.items()}
    return _finish(points, np.concatenate([fan_first, fan_last]), quads, cell, data)


def revolve_loop(r, z, divisions: int = DEFAULT_DIVISIONS, cell: str = "quad") -> Surface:
    """Closed (torus-like) surface of revolution of a closed polygon with r > 0 everywhere.

    ``r, z`` list the polygon's vertices once (not repeating the first at the end); the
    orientation is fixed so that the normals point out of the solid of revolution.
    """
    divisions = _check_divisions(divisions)
    cell = _check_cell(cell)
    r = np.asarray(r, dtype=float)
    z = np.asarray(z, dtype=float)
    if r.size < 3 or np.any(r <= 0):
        raise ExportError("a revolved loop needs >= 3 vertices, all off the axis")
    if np.sum(r * np.roll(z, -1) - np.roll(r, -1) * z) < 0:
        r, z = r[::-1], z[::-1]
    phi = 2.0 * math.pi * np.arange(divisions) / divisions
    points = np.stack(
        [r[:, None] * np.cos(phi), r[:, None] * np.sin(phi), np.broadcast_to(z[:, None], (r.size, divisions))], axis=-1
    ).reshape(-1, 3)
    rings = np.arange(r.size * divisions).reshape(r.size, divisions)
    quads = np.concatenate([_ring_cells(rings[j], rings[(j + 1) % r.size]) for j in range(r.size)])
    return _finish(points, np.empty((0, 3)), quads, cell, {})


# ---- the scene ------------------------------------------------------------------------------
def _merged_meridian(equilibrium: Equilibrium):
    """The full meridian with coincident consecutive samples merged (the first one kept)."""
    prof = equilibrium.full_profile()
    r, z = np.asarray(prof.r, dtype=float), np.asarray(prof.z, dtype=float)
    scale = max(float(np.max(np.abs(r))), float(np.ptp(z)), 1e-300)
    step = np.hypot(np.diff(r), np.diff(z))
    keep = np.concatenate([[True], step > 1e-12 * scale])
    return prof, keep


def rim_height(equilibrium: Equilibrium) -> float:
    """z of the contact perimeter, z_rim = cap_length + Lcyl + free_length (units of Rp)."""
    return equilibrium.cap_length + equilibrium.cylinder_length + equilibrium.free_length


def wall_exit_height(equilibrium: Equilibrium) -> float:
    """z_t, where the membrane leaves the pipette wall (the pipette mouth), units of Rp."""
    return equilibrium.cap_length + equilibrium.cylinder_length


def sphere_centre_height(equilibrium: Equilibrium) -> float:
    """z of the test sphere's centre, z_rim + Rs cos(alpha) (units of Rp)."""
    p = equilibrium.problem
    return rim_height(equilibrium) + p.sphere_radius * math.cos(p.contact_half_angle)


def capsule_surface(equilibrium: Equilibrium, divisions: int = DEFAULT_DIVISIONS, cell: str = "quad") -> Surface:
    """The capsule as a :class:`Surface` in micrometres with the documented point data."""
    p = equilibrium.problem
    prof, keep = _merged_meridian(equilibrium)
    rp, tension = p.pipette_radius_um, p.tension_scale_mN_per_m
    data = {
        "tension_meridional_mN_per_m": prof.tau_m[keep] * tension,
        "tension_circumferential_mN_per_m": prof.tau_phi[keep] * tension,
        "stretch_meridional": prof.lambda_m[keep].astype(float),
        "stretch_circumferential": prof.lambda_phi[keep].astype(float),
        "region": prof.region[keep].astype(np.int32),
        "arc_length_um": prof.s[keep] * rp,
    }
    for name, values in data.items():
        if not np.all(np.isfinite(values)):
            raise ExportError(f"equilibrium profile has non-finite values in {name}: cannot export")
    surface = revolve_meridian(prof.r[keep] * rp, prof.z[keep] * rp, divisions, cell, point_data=data)
    return surface


def capsule_mesh(equilibrium: Equilibrium, divisions: int = DEFAULT_DIVISIONS, cell: str = "quad"):
    """The capsule membrane as one closed, watertight, outward-oriented surface.

    Parameters
    ----------
    equilibrium : Equilibrium
        Any solver's result; its :meth:`~Equilibrium.full_profile` is revolved about z.
    divisions : int >= 3
        Azimuthal divisions (points per ring).
    cell : "quad" or "triangle"
        "quad": quads plus one fan of triangles at each pole (two cell blocks);
        "triangle": triangles only.

    Returns
    -------
    meshio.Mesh
        Points in micrometres (pole of the cap at z = 0, z towards the sphere); point data
        ``tension_meridional_mN_per_m``, ``tension_circumferential_mN_per_m`` (0 in the bonded
        contact, where the model does not resolve them), ``stretch_meridional``,
        ``stretch_circumferential``, ``region`` (int32: 0 cap, 1 cylinder, 2 free, 3 contact),
        ``arc_length_um``. Area and volume match A Rp^2 and V Rp^3 to the polyhedral error
        stated in the module docstring.

    Raises
    ------
    SceneError
        Bad ``divisions`` or ``cell``.
    ExportError
        The profile does not close on the axis or holds non-finite values.
    """
    return capsule_surface(equilibrium, divisions, cell).to_meshio()


def sphere_surface(equilibrium: Equilibrium, divisions: int = DEFAULT_DIVISIONS, cell: str = "quad",
                   latitudes: int | None = None) -> Surface:
    """The test sphere (radius Dp/2) as a :class:`Surface` in micrometres."""
    divisions = _check_divisions(divisions)
    p = equilibrium.problem
    rp = p.pipette_radius_um
    latitudes = max(3, divisions // 2 + 1) if latitudes is None else int(latitudes)
    if latitudes < 3:
        raise SceneError(f"latitudes must be an integer >= 3, got {latitudes!r}", key="latitudes")
    t = np.linspace(0.0, math.pi, latitudes)
    radius = p.sphere_radius * rp
    zc = sphere_centre_height(equilibrium) * rp
    r = radius * np.sin(t)
    r[0] = r[-1] = 0.0
    return revolve_meridian(r, zc - radius * np.cos(t), divisions, cell)


def sphere_mesh(equilibrium: Equilibrium, divisions: int = DEFAULT_DIVISIONS, cell: str = "quad",
                latitudes: int | None = None):
    """The test sphere as a closed UV-sphere mesh (meshio.Mesh, micrometres).

    Centred on the axis at z = (z_rim + Rs cos(alpha)) Rp so that its surface passes through
    the contact perimeter (r = rc at z = z_rim) and its pole facing the capsule coincides with
    the capsule's contact pole. ``latitudes`` (default divisions // 2 + 1) counts meridian
    samples including both poles. No point data.
    """
    return sphere_surface(equilibrium, divisions, cell, latitudes).to_meshio()


def pipette_surface(equilibrium: Equilibrium, divisions: int = DEFAULT_DIVISIONS, cell: str = "quad",
                    wall: float = PIPETTE_WALL, behind_pole: float = PIPETTE_BEHIND_POLE) -> Surface:
    """The pipette's glass wall as a :class:`Surface` in micrometres."""
    if not (math.isfinite(wall) and wall > 0):
        raise SceneError(f"pipette wall thickness must be > 0 (units of Rp), got {wall!r}", key="wall")
    if not (math.isfinite(behind_pole) and behind_pole >= 0):
        raise SceneError(f"pipette length behind the pole must be >= 0 (units of Rp), got {behind_pole!r}",
                         key="behind_pole")
    rp = equilibrium.problem.pipette_radius_um
    z_mouth = wall_exit_height(equilibrium) * rp
    z_back = -behind_pole * rp
    if not z_mouth > z_back:
        raise ExportError("pipette mouth is not beyond its back end: nothing to draw")
    inner, outer = rp, (1.0 + wall) * rp
    return revolve_loop([inner, outer, outer, inner], [z_back, z_back, z_mouth, z_mouth], divisions, cell)


def pipette_mesh(equilibrium: Equilibrium, divisions: int = DEFAULT_DIVISIONS, cell: str = "quad",
                 wall: float = PIPETTE_WALL, behind_pole: float = PIPETTE_BEHIND_POLE):
    """The pipette as a closed tube (meshio.Mesh, micrometres, quads or triangles only).

    Inner radius Rp, outer radius (1 + wall) Rp; from the mouth at z_t (where the membrane
    leaves the wall, the end of the cylinder) back to ``behind_pole`` Rp behind the pole of the
    cap (z = -behind_pole Rp). The glass is a closed solid: inner and outer walls plus the two
    annular end faces (torus topology, every edge shared by two cells).
    """
    return pipette_surface(equilibrium, divisions, cell, wall, behind_pole).to_meshio()


# ---- measured geometry ----------------------------------------------------------------------
def _triangles_of(mesh) -> np.ndarray:
    blocks = []
    for block in mesh.cells:
        if block.type == "triangle":
            blocks.append(np.asarray(block.data).reshape(-1, 3))
        elif block.type == "quad":
            blocks.append(_split_quads(np.asarray(block.data).reshape(-1, 4)))
        else:
            raise ExportError(f"cannot measure cells of type {block.type!r} (triangles and quads only)")
    return np.concatenate(blocks) if blocks else np.empty((0, 3), dtype=int)


def surface_area(mesh) -> float:
    """Sum of the areas of the mesh's triangles (quads split along a diagonal; exact for planar quads).

    ``mesh`` is a meshio.Mesh; units are those of its points squared.
    """
    tri = _triangles_of(mesh)
    p = np.asarray(mesh.points, dtype=float)
    a, b, c = p[tri[:, 0]], p[tri[:, 1]], p[tri[:, 2]]
    return float(0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())


def enclosed_volume(mesh) -> float:
    """Volume enclosed by a closed surface mesh, by the divergence theorem: sum a.(b x c) / 6.

    Positive for outward orientation; meaningful only for a closed (watertight) mesh. Points
    are taken relative to their centroid to limit round-off.
    """
    tri = _triangles_of(mesh)
    p = np.asarray(mesh.points, dtype=float)
    p = p - p.mean(axis=0)
    a, b, c = p[tri[:, 0]], p[tri[:, 1]], p[tri[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


# ---- files ----------------------------------------------------------------------------------
def format_from_path(path, fmt: str | None = None) -> str:
    """"vtu", "vtk" or "xdmf": ``fmt`` if given, else from the suffix of ``path``.

    Raises SceneError (key "format") for an unknown format or suffix.
    """
    if fmt is not None:
        if fmt not in set(FORMATS.values()):
            raise SceneError(f"format must be one of vtu, vtk, xdmf, got {fmt!r}", key="format")
        return fmt
    suffix = Path(path).suffix.lower()
    if suffix not in FORMATS:
        raise SceneError(
            f"cannot tell the mesh format from the suffix {suffix or '(none)'!r} of {str(path)!r}: "
            "use .vtu, .vtk or .xdmf, or pass the format",
            key="format",
        )
    return FORMATS[suffix]


def _require_writer(fmt: str) -> None:
    """Fail before any file is touched when the writer for ``fmt`` cannot work here."""
    require_installed("meshio", "mesh export (femcapsule export, [output] mesh)")
    if fmt == "xdmf":
        require_installed("h5py", "xdmf export (meshio's XDMF writer and reader import h5py)")


def _write_meshio(mesh, path: Path, fmt: str) -> None:
    import meshio

    if fmt == "vtu":
        meshio.write(path, mesh, file_format="vtu", binary=True, compression="zlib")
    elif fmt == "vtk":
        meshio.write(path, mesh, file_format="vtk", binary=True)
    else:
        # data inline in the XML: one self-contained file, no .h5 companion to keep in step
        # (meshio's XDMF writer and reader still import h5py, whatever the data format)
        meshio.write(path, mesh, file_format="xdmf", data_format="XML")


def scene_paths(path, fmt: str | None = None) -> dict[str, Path]:
    """Where :func:`write_scene` puts its files: the capsule at ``path`` and siblings
    ``<stem>_sphere.<ext>``, ``<stem>_pipette.<ext>``."""
    path = Path(path)
    format_from_path(path, fmt)
    return {
        "capsule": path,
        "sphere": path.with_name(f"{path.stem}_sphere{path.suffix}"),
        "pipette": path.with_name(f"{path.stem}_pipette{path.suffix}"),
    }


def write_scene(equilibrium: Equilibrium, path, *, fmt: str | None = None, divisions: int = DEFAULT_DIVISIONS,
                cell: str = "quad") -> dict[str, Path]:
    """Write the capsule, the test sphere and the pipette as three mesh files.

    Parameters
    ----------
    equilibrium : Equilibrium
    path : str or Path
        The capsule's file; the sphere and pipette go to ``<stem>_sphere<suffix>`` and
        ``<stem>_pipette<suffix>`` beside it. The directory must exist.
    fmt : "vtu", "vtk", "xdmf" or None
        None: from the suffix (.vtu, .vtk, .xdmf or .xmf). vtu: binary, zlib-compressed VTK XML;
        vtk: binary legacy VTK 5.1; xdmf: XDMF 3 with the data inline as XML text (one
        self-contained file, no HDF5 companion).
    divisions, cell : see :func:`capsule_mesh` (used for all three meshes).

    Returns
    -------
    dict
        {"capsule": Path, "sphere": Path, "pipette": Path}.

    All three files are written to temporary files first and replace the destinations only
    when all three succeeded (see :func:`atomic_write_all`): an interrupted export leaves the
    previous files intact and no temporary behind.

    Raises
    ------
    SceneError
        Unknown format/suffix, bad divisions or cell.
    ExportError
        The equilibrium cannot be meshed, or meshio (any format) or h5py (xdmf) is missing.
    OSError
        The directory is missing or not writable (nothing is changed then).
    """
    fmt = format_from_path(path, fmt)
    paths = scene_paths(path, fmt)
    _require_writer(fmt)
    meshes = {
        "capsule": capsule_mesh(equilibrium, divisions, cell),
        "sphere": sphere_mesh(equilibrium, divisions, cell),
        "pipette": pipette_mesh(equilibrium, divisions, cell),
    }
    atomic_write_all(
        (paths[name], lambda tmp, mesh=mesh: _write_meshio(mesh, tmp, fmt)) for name, mesh in meshes.items()
    )
    return paths


__all__ = [
    "POINT_DATA_NAMES", "ExportError", "Surface", "capsule_mesh", "capsule_surface",
    "enclosed_volume", "format_from_path", "pipette_mesh", "pipette_surface", "revolve_loop", "revolve_meridian",
    "rim_height", "scene_paths", "sphere_centre_height", "sphere_mesh", "sphere_surface", "surface_area",
    "wall_exit_height", "write_scene",
]
