"""Solution maps, fluid and FE families through folds, and the wider search of solve.

References: the exact fluid equilibria (cmc.solve, every root) and cmc's own fold location
(contact_folds, an independent root search over the extrema of V); the FE at vanishing shear
against the fluid map; stability against the fold structure; solve against the maps' equilibria.
"""

import json
import math

import numpy as np
import pytest

from femcapsule import InfeasibleGeometry, Scene, cmc, maps, solve
from femcapsule.cli import main
from femcapsule.parameters import parameter

FLUID = Scene.default().replace(shear_modulus=0.0)
SHEAR = Scene.default()
FIG1 = Scene.default().replace(area=135.0, volume=115.0, pipette_radius=2.3, sphere_diameter=6.56,
                               contact_diameter=4.4)


def _exact_at(scene, value):
    try:
        return solve(scene.replace(contact_diameter=value), analyse=False).solutions
    except InfeasibleGeometry:
        return []


@pytest.fixture(scope="module")
def fluid_map():
    return maps.compute(FLUID, "contact.diameter", 4.5, 1.0, grid=15)


def test_fluid_map_is_the_exact_equilibria_at_every_grid_value(fluid_map):
    """Every grid equilibrium of every family is an exact root (1e-10 in P_c), and every exact
    root at every grid value lies on a family (the map is complete on its grid)."""
    on_map = {}
    for fam in fluid_map.families:
        for p in fam.points:
            if p.kind == "grid":
                on_map.setdefault(round(p.value, 12), []).append(p.equilibrium.internal_pressure_ratio)
    for value in fluid_map.grid:
        exact = [e.internal_pressure_ratio for e in _exact_at(FLUID, value)]
        found = on_map.get(round(value, 12), [])
        assert len(found) == len(exact), value
        for pc in exact:
            assert min(abs(pc - f) / pc for f in found) <= 1e-10


def test_fluid_folds_are_cmc_folds(fluid_map):
    """The map's folds equal cmc.contact_folds (an independent search over the extrema of V) to 1e-8."""
    folds = sorted(e["value"] for f in fluid_map.families for e in f.events if e["kind"] == "fold")
    rp = FLUID.pipette_radius
    exact = sorted(2 * rp * f.contact_radius for f in cmc.contact_folds(FLUID.problem(), 0.5 / rp, 4.5 / (2 * rp)))
    assert len(folds) == len(exact) >= 1
    np.testing.assert_allclose(folds, exact, rtol=1e-8)


def _stability_follows_folds(fmap):
    """Along each family (points in order), the stability index changes by one at every fold and
    nowhere else: returns the number of folds crossed (to show the check did something)."""
    crossed = 0
    for fam in fmap.families:
        index, folds_between = None, 0
        for p in fam.points:
            if p.kind == "fold":
                folds_between += 1
                continue
            if p.kind != "grid":
                continue
            current = p.equilibrium.stability.index
            if index is not None:
                assert abs(current - index) == folds_between % 2, (fam.index, p.value)
                crossed += folds_between
            index, folds_between = current, 0
    return crossed


def test_stability_changes_at_the_fold_only(fluid_map):
    assert _stability_follows_folds(fluid_map) >= 1
    # the high-tension end (largest contact) of the family is stable
    fam = fluid_map.families[0]
    top = max((p for p in fam.points if p.kind == "grid"), key=lambda p: p.value)
    assert top.equilibrium.stability.stable is True


def test_fe_at_vanishing_shear_is_the_fluid_map(fluid_map):
    """mu = 1e-8 mN/m: the FE map's equilibria and fold are the fluid map's (FE accuracy ~1e-7)."""
    fe_map = maps.compute(FLUID.replace(shear_modulus=1e-8), "contact.diameter", 4.5, 1.0, grid=8, verify=False)
    fluid = {round(p.value, 9): p.equilibrium.internal_pressure_ratio for f in fluid_map.families for p in f.points
             if p.kind == "grid"}
    n = 0
    for fam in fe_map.families:
        for p in fam.points:
            if p.kind == "grid":
                exact = [e.internal_pressure_ratio for e in _exact_at(FLUID, p.value)]
                assert min(abs(p.equilibrium.internal_pressure_ratio - q) / q for q in exact) <= 1e-5
                n += 1
    assert n >= 4
    fe_folds = [e["value"] for f in fe_map.families for e in f.events if e["kind"] == "fold"]
    fl_folds = [e["value"] for f in fluid_map.families for e in f.events if e["kind"] == "fold"]
    assert fe_folds and min(abs(fe_folds[0] - v) for v in fl_folds) <= 1e-5 * fl_folds[0]


@pytest.fixture(scope="module")
def shear_map():
    return maps.compute(SHEAR, "contact.diameter", 4.5, 1.0, grid=8, verify=False)


def test_shear_family_runs_below_the_fluid_fold(shear_map):
    """With shear the default cell's sealed family reaches Dc = 1.0 um, far below the fluid fold
    (1.457 um): issue 15's first reproduction. Its upper end: the tension diverging near 3.549 um."""
    fam = shear_map.families[0]
    values = [p.value for p in fam.points if p.kind == "grid"]
    assert min(values) == pytest.approx(1.0) and len(shear_map.families) == 1
    kinds = {e["kind"] for e in fam.events}
    assert "tension_diverges" in kinds
    assert all(p.equilibrium.stability.stable for p in fam.points if p.kind == "grid")


@pytest.mark.parametrize("dc", [1.0, 1.2])
def test_solve_finds_the_maps_equilibria_without_a_fluid_start(shear_map, dc):
    """Planted search: at Dc = 1.0 and 1.2 um the fluid capsule has no equilibrium, the map has one
    on its family; solve of that scene alone finds it (1e-6 in P_c), and says how."""
    assert not _exact_at(FLUID, dc)
    fam = shear_map.families[0]
    if dc == 1.2:
        expected = 4.1941945  # issue 15: the sequence's equilibrium, confirmed to 2e-7 by integration
    else:
        expected = next(p.equilibrium.internal_pressure_ratio for p in fam.points if p.value == pytest.approx(dc))
    eq = solve(SHEAR.replace(contact_diameter=dc)).primary
    assert eq.internal_pressure_ratio == pytest.approx(expected, rel=1e-6)
    assert "continued in the shear modulus, then in the" in eq.info.path


def test_fe_map_points_agree_with_shooting_started_from_them():
    """Every FE grid equilibrium of a map is solved again from it by an independent method: shooting
    (shooting.verify, Newton at tol 1e-10), or solve_bvp from its profile (bvp.verify, tol 1e-9)
    at Dc = 1.0 um, where the free region has a neck of radius 0.05 Rp and the single-shooting
    Jacobian's condition number is 7e7 (Newton diverges). The largest relative difference of P_c,
    L, theta_c and tau_c is the FE accuracy: <= 1e-6 at every point, none unchecked."""
    checked = maps.compute(SHEAR, "contact.diameter", 3.5, 1.0, grid=4, verify=True)
    points = [p for f in checked.families for p in f.points if p.kind == "grid"]
    checks = [p.check for p in points]
    assert len(checks) >= 4 and all(c is not None and c <= 1e-6 for c in checks), checks
    by_method = {round(p.value, 6): p.check_method for p in points}
    assert by_method[1.0] == "bvp" and by_method[3.5] == "shooting"


def test_solve_says_what_it_searched():
    """A scene with no sealed equilibrium on any family: the error names the contacts and volumes."""
    with pytest.raises(InfeasibleGeometry, match=r"no sealed equilibrium on any family continued from fluid "
                                                 r"equilibria at this scene or at contact diameters"):
        solve(SHEAR.replace(volume=80.0, contact_diameter=3.0))


def test_fig1_fold_converges_with_the_mesh():
    """The Fig. 1 cell's fold in Dc, located on P2 meshes of 32, 64, 128 elements per region: the
    differences fall like h^4 and the 64- and 128-element folds agree to 1e-7 (relative)."""
    from femcapsule.fe import paths

    eq = solve(FIG1, analyse=False).primary
    folds = []
    for elements in (32, 64, 128):
        fam = paths.follow(FIG1, parameter("contact.diameter"), eq, (4.0, 4.5), direction=-1.0, elements=elements)
        folds.append(next(e.point.lam for e in fam.events if e.kind == "fold"))
    assert abs(folds[2] - folds[1]) <= 1e-7 * folds[2]
    assert abs(folds[1] - folds[0]) >= 4 * abs(folds[2] - folds[1])
    assert folds[2] == pytest.approx(4.2164964, abs=2e-7)


def test_map_command_writes_csv_json_png(tmp_path, capsys):
    out = tmp_path / "map"
    scene = tmp_path / "fluid.toml"
    scene.write_text('[capsule]\narea = "135 um^2"\nvolume = "130 um^3"\nshear_modulus = 0\n[pipette]\nradius = 2.5\n'
                     'suction = 10\n[sphere]\ndiameter = 6\n[contact]\ndiameter = 3\n')
    code = main(["map", str(scene), "--vary", "contact.diameter=4.5 um:1.0 um:9", "--out", str(out)])
    assert code == 0
    text = capsys.readouterr().out
    assert "fold at contact diameter 1.4574" in text
    doc = json.loads((out / "map.json").read_text())
    assert doc["parameter"] == "contact.diameter" and doc["unit"] == "um" and doc["families"]
    header = (out / "map.csv").read_text().splitlines()[0].split(",")
    assert header[:4] == ["family", "index", "contact_diameter_um", "kind"] and "stable" in header
    assert (out / "map.png").stat().st_size > 10_000


@pytest.mark.parametrize("text, needle", [("volume", "KEY=START:STOP"), ("colour=1:2", "can be followed in"),
                                          ("contact.diameter=1", "START:STOP"), ("contact.diameter=1:2:1", "COUNT"),
                                          ("contact.diameter=1 Pa:2", "expected a quantity")])
def test_bad_vary_is_one_error_line(text, needle, capsys):
    assert main(["map", "--vary", text]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and needle in err
