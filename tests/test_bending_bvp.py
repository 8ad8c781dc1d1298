"""Tests of the collocation solver with bending stiffness (femcapsule.bending_bvp, method "bvp").

The references are independent of the solver's equations: the model without bending (the
kappa = 0 collocation solution, itself checked against the exact fluid solution and shooting),
the energy E (quadrature of the shape, not the ODE) differentiated along the family, the fluid
Helfrich membrane's uniform tension, SI-unit formulas of physics.md, and the CLI against the library.
"""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import femcapsule
from femcapsule import Scene, solve
from femcapsule import bending_bvp
from femcapsule.errors import InfeasibleGeometry, NotConverged, SceneError
from femcapsule.result import CAP, FREE
from femcapsule.solve import solve_problem

RED_CELL_KAPPA = 2e-19                      # J
LADDER = (2e-19, 2e-20, 2e-21)              # two decades of kappa, J
MODELS = {"fluid": 0.0, "shear": 6e-3}      # shear modulus, mN/m (the default red cell at 100 dyn/cm^2)


def scene(model, kappa=0.0, **changes):
    return Scene.default().replace(shear_modulus=MODELS[model], bending_modulus=kappa, **changes)


def bending_eq(model, kappa, release_rate=False, **changes):
    [eq] = solve_problem(scene(model, kappa, **changes).problem(), "bvp", release_rate=release_rate)
    return eq


@pytest.fixture(scope="module", params=sorted(MODELS))
def ladder(request):
    """(model, the kappa = 0 equilibrium, the equilibria at LADDER)."""
    model = request.param
    [plain] = solve_problem(scene(model).problem(), "bvp", cap="free")
    return model, plain, [bending_eq(model, k) for k in LADDER]


def exponent(kappas, values):
    """Least-squares slope of log|value| against log kappa."""
    return np.polyfit(np.log(kappas), np.log(np.abs(values)), 1)[0]


def test_kappa_to_zero_recovers_the_model_without_bending_like_sqrt_kappa(ladder):
    model, plain, eqs = ladder
    quantities = {
        "P_c": lambda e: e.internal_pressure_ratio,
        "tau_c": lambda e: e.rim_tension,                # tau_hat_c with bending, tau_c without
        "theta_c": lambda e: e.contact_angle,            # apparent angle with bending
        "L": lambda e: e.length,
    }
    for name, get in quantities.items():
        diffs = [get(e) - get(plain) for e in eqs]
        slope = exponent(LADDER, diffs)
        # observed 0.494-0.521 (theta_c the farthest), fluid and shear
        assert slope == pytest.approx(0.5, abs=0.1), (model, name, diffs)
        # and small at the smallest kappa (observed relative 1.1e-3 in L to 1.3e-2 in P_c)
        assert abs(diffs[-1]) < 0.03 * max(abs(get(plain)), 1.0), (model, name, diffs)


def test_young_dupre_from_the_apparent_angle_approaches_w(ladder):
    model, plain, eqs = ladder
    w = np.array([e.fracture_energy_bending for e in eqs])
    young_dupre = np.array([e.fracture_energy for e in eqs])
    # both tend to the Young-Dupre value without bending, which is G there (physics.md)
    assert exponent(LADDER, w - plain.fracture_energy) == pytest.approx(0.5, abs=0.1)
    rel = (w - young_dupre) / w
    # observed (w - YD)/w = 0.053, 0.017, 0.0053 (fluid) and 0.056, 0.018, 0.0058 (shear): exponents 0.50, 0.49
    assert exponent(LADDER, rel) == pytest.approx(0.5, abs=0.1)
    assert np.all(np.abs(rel) < [0.08, 0.025, 0.008])
    # with bending the meridian is tangent to the sphere at the perimeter (theta_rim = pi + alpha)
    for e in eqs:
        assert e.rim_angle == pytest.approx(math.pi + e.problem.contact_half_angle, abs=1e-9)


@pytest.mark.parametrize("model,kappa", [("fluid", RED_CELL_KAPPA), ("shear", RED_CELL_KAPPA), ("shear", 1e-18)])
def test_contact_curvature_w_equals_the_energy_release_rate(model, kappa):
    """w = (kappa/2) Dk^2 against G = dE/dA_c, E by quadrature of each solution (shear + bending
    energy of the whole membrane minus the suction work), central difference in Dc at fixed Pp, A, V."""
    eq = bending_eq(model, kappa, release_rate=True)
    w_rate = 0.5 * eq.fracture_energy_bending      # tension units (Pp Rp / 2) -> G's units (Pp Rp)
    # the method's own G (four solves next to it, Richardson-extrapolated): observed relative 5e-11
    # (fluid and shear at 2e-19 J; the quotient at one step alone was 6.5e-7 to 8e-7 off, its O(h^2) error)
    assert eq.release_rate == pytest.approx(w_rate, rel=1e-8)
    # the same derivative from two independent solves of neighbouring scenes (Dc +- 0.1 %)
    dc = scene(model).contact_diameter
    sides = [bending_eq(model, kappa, contact_diameter=dc * (1 + h)) for h in (1e-3, -1e-3)]
    g = (sides[0].energy - sides[1].energy) / (sides[0].problem.contact_area - sides[1].problem.contact_area)
    assert g == pytest.approx(w_rate, rel=2e-6)
    # the JSON keys agree (mJ/m^2: G in Pp Rp, w in Pp Rp / 2)
    d = eq.to_dict()
    assert d["energy_release_rate_mJ_per_m2"] == pytest.approx(d["fracture_energy_bending_mJ_per_m2"], rel=2e-6)


def test_fluid_membrane_with_bending_has_the_helfrich_tension():
    """For a fluid Helfrich membrane the in-plane tension is uniform (tangential balance) and equals
    Sigma = (Pc + Pp) Rp / 2 - kappa / (2 Rp^2) from the cylinder's axial balance (physics.md)."""
    sc = scene("fluid", RED_CELL_KAPPA)
    eq = solve(sc, "bvp").primary
    pc = eq.internal_pressure_ratio * sc.suction                         # Pa
    rp = sc.pipette_radius * 1e-6                                         # m
    sigma = (pc + sc.suction) * rp / 2 - RED_CELL_KAPPA / (2 * rp**2)     # N/m
    scale = sc.suction * rp / 2                                           # tension unit, N/m
    for region in (CAP, FREE):
        tau = eq.profile.select(region).tau_m[1:] * scale
        # observed 5e-12 relative (through the 0.03 Rp boundary layers, where the bending stress is O(1))
        np.testing.assert_allclose(tau, sigma, rtol=1e-7)
    assert eq.bending.outer_rim_tension * scale == pytest.approx(sigma, rel=1e-8)
    # boundary layer width sqrt(kappa / Sigma), um (physics.md: about 0.03 Rp)
    assert eq.to_dict()["boundary_layer_width_um"] == pytest.approx(math.sqrt(RED_CELL_KAPPA / sigma) * 1e6, rel=1e-8)
    # k_m = 0 where the membrane meets and leaves the wall (curvature continuous)
    assert eq.profile.select(CAP).k_m[-1] == pytest.approx(0.0, abs=1e-7)
    assert eq.profile.select(FREE).k_m[0] == pytest.approx(0.0, abs=1e-7)


def test_bending_energy_against_the_profile():
    """(kappa/2) int K^2 dA by the trapezoidal rule on the reported curvature columns (the profile's
    k_m and k_phi = sin(theta)/r, with the contact on the sphere): agrees with the method's quadrature."""
    sc = scene("shear", RED_CELL_KAPPA)
    eq = bending_eq("shear", RED_CELL_KAPPA)
    table = eq.full_profile(contact_points=401)
    with np.errstate(divide="ignore", invalid="ignore"):
        k_phi = np.where(table.r > 0, np.sin(table.theta) / table.r, table.k_m)
    big_k = table.k_m + k_phi
    rp = sc.pipette_radius * 1e-6
    area = table.a * rp**2
    energy = 0.5 * RED_CELL_KAPPA * np.sum(0.5 * (big_k[1:] ** 2 + big_k[:-1] ** 2) / rp**2 * np.diff(area))
    # trapezoid on ~2100 samples with the layer's nodes: observed 4.4e-5 relative
    assert eq.to_dict()["bending_energy_fJ"] == pytest.approx(energy * 1e15, rel=1e-3)


def test_kappa_continuation_agrees_with_the_direct_solve():
    """Continuation in kappa (used when the direct solve from the kappa = 0 shape fails) ends on the
    equilibrium the direct solve finds."""
    problem = scene("shear", RED_CELL_KAPPA).problem()
    [plain] = solve_problem(scene("shear").problem(), "bvp", cap="free")
    system = bending_bvp._System(problem, problem.kappa / 100.0)
    history = []
    start = bending_bvp._from_zero(system, plain, 1e-8, 50000, history)
    sol = bending_bvp.continue_kappa(system, start, problem.kappa / 100.0, problem.kappa, 1e-8, 50000, history)
    direct = bending_eq("shear", RED_CELL_KAPPA)
    assert system.kappa == problem.kappa
    # observed 3e-14
    np.testing.assert_allclose(sol.p[[0, 2, 3, 4]], direct.info["unknowns"], rtol=1e-9)


@pytest.mark.parametrize("changes,error,needle", [
    (dict(solver={"variant": "pressureless"}), SceneError, "pressureless"),
    (dict(solver={"cap": "hemisphere"}), SceneError, "hemisphere"),
])
def test_invalid_input_is_a_scene_error(changes, error, needle):
    sc = scene("shear", RED_CELL_KAPPA).replace(**changes)
    with pytest.raises(error, match=needle):
        solve(sc, "bvp")


def test_methods_without_bending_refuse_it_and_name_bvp():
    # (fe has bending too since the merge of bend-fe: tests/test_fe_bending.py)
    for name in ("cmc", "shooting"):
        with pytest.raises(SceneError, match="bvp"):
            solve(scene("fluid" if name == "cmc" else "shear", RED_CELL_KAPPA), name)


def test_no_seal_is_infeasible_with_bending():
    """The fluid capsule of V = 110 um^3 in a 5 um pipette cannot seal (physics.md): no kappa = 0
    start, so no equilibrium with bending either -- said as InfeasibleGeometry."""
    with pytest.raises(InfeasibleGeometry, match="no equilibrium|cannot seal"):
        solve(scene("fluid", RED_CELL_KAPPA, volume=110.0), "bvp")


def test_cli_solve_prints_the_bending_keys(tmp_path):
    default = (Path(femcapsule.__file__).parent / "data" / "default.toml").read_text()
    path = tmp_path / "bending.toml"
    path.write_text(default.replace("[capsule]", '[capsule]\nbending_modulus = "2e-19 J"', 1)
                    + '\n[solver]\nmethod = "bvp"\n')
    proc = subprocess.run([sys.executable, "-m", "femcapsule.cli", "solve", str(path), "--json"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["method"] == "bvp"
    cli = doc["solutions"][0]
    lib = solve(Scene.from_toml(path)).primary.to_dict()
    for key in ("fracture_energy_bending_mJ_per_m2", "fracture_energy_young_dupre_mJ_per_m2",
                "apparent_contact_angle_deg", "boundary_layer_width_um", "bending_energy_fJ",
                "curvature_jump_per_um", "dimensionless_bending", "energy_release_rate_mJ_per_m2"):
        assert cli[key] is not None and cli[key] == pytest.approx(lib[key], rel=1e-9), key


def test_cli_method_without_bending_is_one_line_exit_2(tmp_path):
    default = (Path(femcapsule.__file__).parent / "data" / "default.toml").read_text()
    path = tmp_path / "bending_shooting.toml"
    path.write_text(default.replace("[capsule]", '[capsule]\nbending_modulus = "2e-19 J"', 1))
    # shooting has no bending (fe has, since the merge of bend-fe)
    proc = subprocess.run([sys.executable, "-m", "femcapsule.cli", "solve", str(path), "--method", "shooting"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and "bvp" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr


def test_time_limit_is_not_converged_never_no_equilibrium():
    with pytest.raises(NotConverged, match="time limit"):
        solve_problem(scene("fluid", RED_CELL_KAPPA).problem(), "bvp", time_limit=0.2)
