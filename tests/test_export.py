"""Tests of femcapsule.export: revolved meshes, their geometry, files and atomic writes.

References are independent of the mesh code: the problem's A and V, closed-form areas and
volumes of inscribed polyhedra of revolution, analytic sphere/tube values, and meshio's readers.
"""

from __future__ import annotations

import collections
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from femcapsule import cmc, export
from femcapsule.errors import SceneError
from femcapsule.result import CAP, CONTACT, CYLINDER, FREE

import meshio  # noqa: E402  (the export extra, part of the test extras: a hard requirement)

from .conftest import RED_CELL_RP as RP  # pipette radius of the example problem, um
from .conftest import red_cell_problem


@pytest.fixture(scope="module")
def equilibrium():
    return cmc.solve(red_cell_problem())[0]


def merged_meridian(eq):
    """The meridian polyline (um) with repeated junction samples dropped (reference, not export's)."""
    prof = eq.full_profile()
    r, z = prof.r * RP, prof.z * RP
    keep = np.concatenate([[True], np.hypot(np.diff(r), np.diff(z)) > 1e-9])
    return r[keep], z[keep], prof, keep


def polyhedral_area(r, z, n):
    """Exact area of the revolved polyline with rings replaced by inscribed regular n-gons.

    Each band is n planar isosceles trapezoids with parallel sides 2 r_i sin(pi/n) and height
    sqrt(dz^2 + (dr cos(pi/n))^2) (distance of the edge midpoints); pole bands are the same
    with one parallel side 0.
    """
    dr, dz = np.diff(r), np.diff(z)
    return float(np.sum(n * (r[1:] + r[:-1]) * math.sin(math.pi / n) * np.hypot(dz, dr * math.cos(math.pi / n))))


def polyhedral_volume(r, z, n):
    """Exact volume of the same polyhedron: frustum volumes times n sin(2 pi/n) / (2 pi) (prismatoid rule)."""
    frustums = np.sum(math.pi / 3 * (r[1:] ** 2 + r[1:] * r[:-1] + r[:-1] ** 2) * np.diff(z))
    return float(frustums * n * math.sin(2 * math.pi / n) / (2 * math.pi))


def revolved_polyline(r, z):
    """Area and volume of the smooth revolution of the polyline (frustums): the n -> inf limit."""
    dr, dz = np.diff(r), np.diff(z)
    area = np.sum(math.pi * (r[1:] + r[:-1]) * np.hypot(dr, dz))
    volume = np.sum(math.pi / 3 * (r[1:] ** 2 + r[1:] * r[:-1] + r[:-1] ** 2) * dz)
    return float(area), float(volume)


def directed_edges(mesh):
    edges = collections.Counter()
    for block in mesh.cells:
        cells = np.asarray(block.data)
        k = cells.shape[1]
        for i in range(k):
            edges.update(zip(cells[:, i].tolist(), cells[:, (i + 1) % k].tolist()))
    return edges


def assert_closed_and_oriented(mesh):
    """Every edge in exactly two cells, traversed once in each direction (consistent orientation)."""
    directed = directed_edges(mesh)
    assert max(directed.values()) == 1, "an edge is traversed twice in the same direction"
    undirected = collections.Counter(tuple(sorted(e)) for e in directed.elements())
    counts = collections.Counter(undirected.values())
    assert set(counts) == {2}, f"edges by number of cells sharing them: {dict(counts)}"
    for a, b in directed:
        assert (b, a) in directed
    used = np.unique(np.concatenate([np.asarray(b.data).ravel() for b in mesh.cells]))
    assert used.size == len(mesh.points), "unused points"


# ---- mesh structure ---------------------------------------------------------------------------
@pytest.mark.parametrize("cell", ["quad", "triangle"])
def test_capsule_is_closed_watertight_and_outward(equilibrium, cell):
    mesh = export.capsule_mesh(equilibrium, divisions=24, cell=cell)
    assert_closed_and_oriented(mesh)
    # consistent orientation + positive divergence-theorem volume = outward normals
    assert export.enclosed_volume(mesh) > 0
    types = {b.type for b in mesh.cells}
    assert types == ({"triangle", "quad"} if cell == "quad" else {"triangle"})
    # Euler characteristic of a sphere: V - E + F = 2
    n_edges = len(directed_edges(mesh)) // 2
    n_faces = sum(len(b.data) for b in mesh.cells)
    assert len(mesh.points) - n_edges + n_faces == 2


@pytest.mark.parametrize("builder", [export.sphere_mesh, export.pipette_mesh])
@pytest.mark.parametrize("cell", ["quad", "triangle"])
def test_sphere_and_pipette_are_closed_and_outward(equilibrium, builder, cell):
    mesh = builder(equilibrium, divisions=20, cell=cell)
    assert_closed_and_oriented(mesh)
    assert export.enclosed_volume(mesh) > 0


def test_no_duplicate_points_seam_or_poles(equilibrium):
    from scipy.spatial import cKDTree

    n = 32
    mesh = export.capsule_mesh(equilibrium, divisions=n)
    r, _, _, _ = merged_meridian(equilibrium)
    # two pole points plus one ring per interior meridian point: nothing repeated at the seam
    assert len(mesh.points) == 2 + (r.size - 2) * n
    pairs = cKDTree(mesh.points).query_pairs(1e-9)
    assert not pairs, f"{len(pairs)} coincident point pairs"
    on_axis = np.hypot(mesh.points[:, 0], mesh.points[:, 1]) < 1e-12
    assert on_axis.sum() == 2


def test_point_data_names_values_and_units(equilibrium):
    mesh = export.capsule_mesh(equilibrium, divisions=16)
    assert set(mesh.point_data) == set(export.POINT_DATA_NAMES)
    for name, values in mesh.point_data.items():
        assert values.shape == (len(mesh.points),), name
        assert np.all(np.isfinite(values)), name
    region = mesh.point_data["region"]
    assert np.issubdtype(region.dtype, np.integer)
    assert set(np.unique(region)) == {CAP, CYLINDER, FREE, CONTACT}
    # independent reference: the physical-unit profile table of the equilibrium
    table = equilibrium.profile_table()
    d = equilibrium.to_dict()
    membrane = region != CONTACT
    tm = mesh.point_data["tension_meridional_mN_per_m"]
    # fluid membrane: uniform tension (P_c + 1) Pp Rp / 2 on cap, cylinder and free region
    np.testing.assert_allclose(tm[membrane], d["tension_pipette_mN_per_m"], rtol=1e-12)
    np.testing.assert_allclose(mesh.point_data["tension_circumferential_mN_per_m"][membrane],
                               d["tension_pipette_mN_per_m"], rtol=1e-12)
    assert np.all(tm[~membrane] == 0.0)  # not resolved in the bonded contact (result.full_profile)
    s = mesh.point_data["arc_length_um"]
    assert s.min() == 0.0
    np.testing.assert_allclose(s.max(), table["s_um"].max(), rtol=1e-14)
    # stretches: incompressibility lambda_m lambda_phi = 1 and lambda_phi = r / r0(a)
    np.testing.assert_allclose(mesh.point_data["stretch_meridional"] * mesh.point_data["stretch_circumferential"],
                               1.0, rtol=1e-12)
    radius = np.hypot(mesh.points[:, 0], mesh.points[:, 1])
    cyl = region == CYLINDER
    np.testing.assert_allclose(radius[cyl], RP, rtol=1e-14)  # the cylinder lies on the wall
    # the rim ring keeps the free region's tension (tension at the perimeter)
    rim = np.isclose(mesh.points[:, 2], export.rim_height(equilibrium) * RP, rtol=0, atol=1e-9)
    assert rim.sum() == 16
    np.testing.assert_allclose(tm[rim], d["tension_rim_mN_per_m"], rtol=1e-12)
    assert np.all(region[rim] == FREE)


# ---- geometry against the equilibrium -----------------------------------------------------------
@pytest.mark.parametrize("cell", ["quad", "triangle"])
@pytest.mark.parametrize("n", [7, 64])
def test_area_and_volume_equal_inscribed_polyhedron_exactly(equilibrium, cell, n):
    """Triangle sums against the closed-form polyhedral area/volume of the same rings (1e-12)."""
    mesh = export.capsule_mesh(equilibrium, divisions=n, cell=cell)
    r, z, _, _ = merged_meridian(equilibrium)
    assert export.surface_area(mesh) == pytest.approx(polyhedral_area(r, z, n), rel=1e-12)
    assert export.enclosed_volume(mesh) == pytest.approx(polyhedral_volume(r, z, n), rel=1e-12)


def test_area_and_volume_match_equilibrium(equilibrium):
    """Default mesh: within the polyhedral bound pi^2/(6N^2)-type error plus the profile sampling."""
    p = equilibrium.problem
    area, volume = p.area * RP**2, p.volume * RP**3
    assert equilibrium.total_volume == pytest.approx(p.volume, rel=1e-12)
    n = 64
    mesh = export.capsule_mesh(equilibrium, divisions=n)
    sampling = 3e-5  # meridian polyline vs smooth meridian for the default cmc profile (measured 1.3e-5)
    area_err = export.surface_area(mesh) / area - 1
    volume_err = export.enclosed_volume(mesh) / volume - 1
    # inscribed polygons only lose area/volume; bounds: slant-band area factor <= (pi/N)^2 / 2,
    # volume factor 1 - n sin(2 pi/n) / (2 pi) <= 2 pi^2 / (3 n^2)
    assert -(math.pi / n) ** 2 / 2 - sampling < area_err < sampling
    assert -2 * math.pi**2 / (3 * n**2) - sampling < volume_err < sampling
    # the revolved polyline itself matches A and V to the sampling error
    r, z, _, _ = merged_meridian(equilibrium)
    poly_area, poly_volume = revolved_polyline(r, z)
    assert poly_area == pytest.approx(area, rel=sampling)
    assert poly_volume == pytest.approx(volume, rel=sampling)


def test_area_and_volume_converge_second_order(equilibrium):
    """Error ratio ~4 per doubling of divisions; Richardson extrapolation recovers A and V."""
    p = equilibrium.problem
    area, volume = p.area * RP**2, p.volume * RP**3
    r, z, _, _ = merged_meridian(equilibrium)
    poly_area, poly_volume = revolved_polyline(r, z)
    ns = (16, 32, 64, 128)
    a = {n: export.surface_area(export.capsule_mesh(equilibrium, n, "triangle")) for n in ns}
    v = {n: export.enclosed_volume(export.capsule_mesh(equilibrium, n, "triangle")) for n in ns}
    # against the problem's A and V while the polyhedral error dominates the sampling error
    for n in (16, 32):
        assert 3.6 < (a[n] - area) / (a[2 * n] - area) < 4.4
        assert 3.6 < (v[n] - volume) / (v[2 * n] - volume) < 4.4
    # against the n -> inf limit of this meridian: clean second order up to n = 128
    for n in (16, 32, 64):
        assert 3.9 < (a[n] - poly_area) / (a[2 * n] - poly_area) < 4.1
        assert 3.9 < (v[n] - poly_volume) / (v[2 * n] - poly_volume) < 4.1
    # Richardson extrapolation from 64 and 128 divisions
    extrapolated_area = (4 * a[128] - a[64]) / 3
    extrapolated_volume = (4 * v[128] - v[64]) / 3
    assert extrapolated_area == pytest.approx(poly_area, rel=2e-7)
    assert extrapolated_volume == pytest.approx(poly_volume, rel=2e-7)
    assert extrapolated_area == pytest.approx(area, rel=3e-5)
    assert extrapolated_volume == pytest.approx(volume, rel=3e-5)


def test_sphere_touches_the_contact_cap(equilibrium):
    p = equilibrium.problem
    radius = p.sphere_radius * RP
    n = 48
    sphere = export.sphere_mesh(equilibrium, divisions=n)
    capsule = export.capsule_mesh(equilibrium, divisions=n)
    centre = np.array([0.0, 0.0, export.sphere_centre_height(equilibrium) * RP])
    np.testing.assert_allclose(np.linalg.norm(sphere.points - centre, axis=1), radius, rtol=1e-13)
    # every capsule point in the contact region (rim ring included) lies on the sphere
    contact = capsule.point_data["region"] == CONTACT
    rim = np.isclose(capsule.points[:, 2], export.rim_height(equilibrium) * RP, rtol=0, atol=1e-9)
    on_sphere = np.linalg.norm(capsule.points[contact | rim] - centre, axis=1)
    np.testing.assert_allclose(on_sphere, radius, rtol=1e-12)
    # rim radius rc, and the capsule's contact pole is the sphere's pole facing it
    np.testing.assert_allclose(np.hypot(*capsule.points[rim, :2].T), p.contact_radius * RP, rtol=1e-12)
    np.testing.assert_allclose(capsule.points[-1], centre - [0, 0, radius], atol=1e-12)
    # UV sphere: inscribed polyhedron, second-order close to the analytic sphere
    area_err = export.surface_area(sphere) / (4 * math.pi * radius**2) - 1
    volume_err = export.enclosed_volume(sphere) / (4 / 3 * math.pi * radius**3) - 1
    assert -2 * (math.pi / n) ** 2 < area_err < 0
    assert -2 * (math.pi / n) ** 2 < volume_err < 0


def test_pipette_geometry(equilibrium):
    n = 40
    mesh = export.pipette_mesh(equilibrium, divisions=n)
    radius = np.hypot(mesh.points[:, 0], mesh.points[:, 1])
    np.testing.assert_allclose(np.unique(np.round(radius, 12)), [RP, 1.2 * RP], rtol=1e-12)
    z_mouth = (equilibrium.cap_length + equilibrium.cylinder_length) * RP
    assert mesh.points[:, 2].max() == pytest.approx(z_mouth, rel=1e-14)
    assert mesh.points[:, 2].min() == pytest.approx(-export.PIPETTE_BEHIND_POLE * RP, rel=1e-14)
    length = z_mouth + export.PIPETTE_BEHIND_POLE * RP
    # annular prism with n-gon cross-section: exact volume (n/2) sin(2 pi/n) (ro^2 - ri^2) L
    exact = 0.5 * n * math.sin(2 * math.pi / n) * ((1.2 * RP) ** 2 - RP**2) * length
    assert export.enclosed_volume(mesh) == pytest.approx(exact, rel=1e-12)


# ---- input errors -----------------------------------------------------------------------------
def test_bad_parameters_raise_scene_errors(equilibrium, tmp_path):
    with pytest.raises(SceneError, match="divisions"):
        export.capsule_mesh(equilibrium, divisions=2)
    with pytest.raises(SceneError, match="cell"):
        export.capsule_mesh(equilibrium, cell="hexahedron")
    with pytest.raises(SceneError, match="suffix"):
        export.write_scene(equilibrium, tmp_path / "scene.stl")
    with pytest.raises(SceneError, match="format"):
        export.write_scene(equilibrium, tmp_path / "scene.vtu", fmt="obj")
    assert list(tmp_path.iterdir()) == []


def test_meridian_must_close_on_axis():
    with pytest.raises(export.ExportError, match="axis"):
        export.revolve_meridian([0.0, 1.0, 1.0], [0.0, 0.0, 1.0])
    with pytest.raises(export.ExportError, match="pinch"):
        export.revolve_meridian([0.0, 1.0, 0.0, 1.0, 0.0], [0.0, 1.0, 2.0, 3.0, 4.0])


def test_reversed_meridian_is_reoriented():
    """A clockwise meridian gives the same outward mesh (volume of the unit sphere polyhedron)."""
    t = np.linspace(0, math.pi, 41)
    r, z = np.sin(t), -np.cos(t)
    r[0] = r[-1] = 0.0
    forward = export.revolve_meridian(r, z, 32).to_meshio()
    backward = export.revolve_meridian(r[::-1], z[::-1], 32).to_meshio()
    assert export.enclosed_volume(backward) == pytest.approx(export.enclosed_volume(forward), rel=1e-13)
    assert export.enclosed_volume(forward) == pytest.approx(polyhedral_volume(r, z, 32), rel=1e-12)


# ---- files ------------------------------------------------------------------------------------
@pytest.mark.parametrize("fmt", ["vtu", "vtk", "xdmf"])
@pytest.mark.parametrize("cell", ["quad", "triangle"])
def test_round_trip_through_meshio(equilibrium, tmp_path, fmt, cell):
    path = tmp_path / f"scene.{fmt}"
    written = export.write_scene(equilibrium, path, divisions=12, cell=cell)
    assert written == {
        "capsule": path,
        "sphere": tmp_path / f"scene_sphere.{fmt}",
        "pipette": tmp_path / f"scene_pipette.{fmt}",
    }
    # exactly the three files: no temporaries, no HDF5 companion for xdmf
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in written.values())
    expected = {
        "capsule": export.capsule_mesh(equilibrium, 12, cell),
        "sphere": export.sphere_mesh(equilibrium, 12, cell),
        "pipette": export.pipette_mesh(equilibrium, 12, cell),
    }
    for name, mesh in expected.items():
        back = meshio.read(written[name])
        np.testing.assert_array_equal(back.points, mesh.points)
        assert [b.type for b in back.cells] == [b.type for b in mesh.cells]
        for b_back, b_mesh in zip(back.cells, mesh.cells):
            np.testing.assert_array_equal(b_back.data, b_mesh.data)
        assert set(back.point_data) == set(mesh.point_data)
        for key, values in mesh.point_data.items():
            np.testing.assert_array_equal(back.point_data[key], values)
        if name == "capsule":
            assert np.issubdtype(back.point_data["region"].dtype, np.integer)


def test_xdmf_is_self_contained(equilibrium, tmp_path):
    path = tmp_path / "a" / "scene.xdmf"
    path.parent.mkdir()
    export.write_scene(equilibrium, path, divisions=8)
    assert 'Format="XML"' in path.read_text()
    moved = tmp_path / "moved.xdmf"
    os.replace(path, moved)  # no companion file to carry along
    back = meshio.read(moved)
    assert set(back.point_data) == set(export.POINT_DATA_NAMES)


def test_format_override_and_file_mode(equilibrium, tmp_path):
    path = tmp_path / "scene.data"
    export.write_scene(equilibrium, path, fmt="vtk", divisions=8)
    assert path.read_bytes().startswith(b"# vtk DataFile")
    mask = os.umask(0)
    os.umask(mask)
    assert (path.stat().st_mode & 0o777) == (0o666 & ~mask)


def test_failed_write_leaves_old_files_intact(equilibrium, tmp_path, monkeypatch):
    path = tmp_path / "scene.vtu"
    written = export.write_scene(equilibrium, path, divisions=8)
    before = {name: p.read_bytes() for name, p in written.items()}
    real_write = meshio.write
    calls = []

    def failing_write(filename, mesh, *args, **kwargs):
        calls.append(filename)
        if len(calls) < 3:
            return real_write(filename, mesh, *args, **kwargs)
        with open(filename, "wb") as f:  # half a file, then the disk is full
            f.write(b"<?xml version")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(meshio, "write", failing_write)
    with pytest.raises(OSError, match="No space"):
        export.write_scene(equilibrium, path, divisions=32)
    assert len(calls) == 3
    # every temporary was in the destination directory, and all are gone
    assert all(os.path.dirname(str(c)) == str(tmp_path) for c in calls)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in written.values())
    # all-or-nothing: the two files that were written successfully did not replace the old ones
    for name, p in written.items():
        assert p.read_bytes() == before[name], name


def test_failed_first_write_creates_nothing(equilibrium, tmp_path, monkeypatch):
    def failing_write(filename, *args, **kwargs):
        with open(filename, "wb") as f:
            f.write(b"partial")
        raise KeyboardInterrupt  # even an interrupt cleans up

    monkeypatch.setattr(meshio, "write", failing_write)
    with pytest.raises(KeyboardInterrupt):
        export.write_scene(equilibrium, tmp_path / "scene.vtk")
    assert list(tmp_path.iterdir()) == []


def test_missing_h5py_is_reported_before_writing(equilibrium, tmp_path, monkeypatch):
    from femcapsule.errors import MissingDependency

    monkeypatch.setitem(sys.modules, "h5py", None)  # import h5py now fails, find_spec gives None
    with pytest.raises(MissingDependency, match=r'h5py, which is not installed: pip install "femcapsule\[export\]"'):
        export.write_scene(equilibrium, tmp_path / "scene.xdmf")
    assert list(tmp_path.iterdir()) == []


def test_missing_meshio_names_the_pip_command(equilibrium, tmp_path, monkeypatch):
    from femcapsule.errors import MissingDependency

    monkeypatch.setitem(sys.modules, "meshio", None)
    with pytest.raises(MissingDependency, match=r'meshio, which is not installed: pip install "femcapsule\[export\]" '
                                                r'\(from a clone of the repository: pip install "\.\[export\]"\)'):
        export.write_scene(equilibrium, tmp_path / "scene.vtu")
    with pytest.raises(MissingDependency, match="meshio"):
        export.capsule_mesh(equilibrium, 8)
    assert list(tmp_path.iterdir()) == []


def test_import_does_not_load_meshio():
    code = "import sys, femcapsule.export; print(sorted(m for m in ('meshio', 'pyvista', 'vtk', 'vtkmodules') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
