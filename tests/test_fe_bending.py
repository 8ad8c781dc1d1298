"""The FE solver with shear and Helfrich bending (femcapsule/fe/bending.py, bending_solve.py;
docs/model.md, "Bending"), checked against references it does not compute itself:

* the energy identity: the contact-curvature fracture energy kappa_bar Dk^2 / 2 (from the curvature
  at the rim) equals 2 G, G = dE/dA_c a difference of the energy E (quadrature of the solution:
  shear + bending energy minus the suction's work, physics.md) between neighbouring contacts;
* the limit kappa -> 0: the FE model without bending (today's code path), approached like sqrt(kappa);
* for a fluid membrane, the isotropic tension tau_m - (kappa/2)(k_phi^2 - k_m^2) is uniform and equals
  its value on the cylinder (Pc + Pp) Rp / 2 - kappa / (2 Rp^2) (physics.md);
* finite differences for the Jacobian; the observed order of P_c under refinement; the Richardson
  estimate against the error measured on a much finer mesh.
"""

import json
import math
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from femcapsule import Scene, fe, solve
from femcapsule.fe import bending_solve as bs
from femcapsule.fe.bending import BendingSystem, newton

KAPPA_J = 2e-19                      # red cell, 50 kT


def red_cell(**changes):
    """(problem with bending, the FE equilibrium of the same scene without bending)."""
    problem = Scene.default().replace(**{"bending_modulus": KAPPA_J, **changes}).problem()
    return problem, fe.solve(replace(problem, kappa=0.0))[0]


@pytest.fixture(scope="module")
def shear_cell():
    return red_cell()


@pytest.fixture(scope="module")
def fluid_cell():
    return red_cell(shear_modulus=0.0)


def solved(problem, eq0, elements, order=2):
    beta = bs.grading_for(problem.kappa, min(eq0.rim_tension, eq0.internal_pressure_ratio + 1.0))
    return bs.reach_kappa(problem, eq0, order, elements, beta, tol=1e-10, history=[])


def test_jacobian_is_the_derivative_of_the_residual(shear_cell):
    problem, eq0 = shear_cell
    system = BendingSystem(problem, 2, 16, bs.grading_for(problem.kappa, 2.3), problem.kappa)
    u = bs.layer_start(system, eq0)            # not a solution: every term of the residual is active
    jac = system.jacobian(u).toarray()
    columns = list(np.random.default_rng(3).choice(system.size - 3, 25, replace=False)) + [system.size - 3,
                                                                                         system.size - 2,
                                                                                         system.size - 1]
    for c in columns:
        step = 1e-6 * max(1.0, abs(u[c]))
        e = np.zeros(system.size)
        e[c] = step
        fd = (system.residual(u + e)[0] - system.residual(u - e)[0]) / (2 * step)
        assert np.max(np.abs(fd - jac[:, c])) <= 1e-6 * max(1.0, np.max(np.abs(jac[:, c]))), c


def test_newton_converges_quadratically(shear_cell):
    problem, eq0 = shear_cell
    system = BendingSystem(problem, 2, 64, bs.grading_for(problem.kappa, 2.3), problem.kappa)
    _, norms, _ = newton(system, bs.layer_start(system, eq0), tol=1e-11)
    # observed 63, 11, 0.039, 4e-7, 6e-13: the last two steps are Newton's (b <= C a^2)
    pairs = [(a, b) for a, b in zip(norms, norms[1:]) if a < 0.1 and b > 1e-13]   # above round-off
    assert len(pairs) >= 2 and norms[-1] < 1e-10
    for a, b in pairs:
        assert b <= 100.0 * a * a, norms


@pytest.mark.parametrize("case", ["shear", "fluid", "weak bending", "large contact"])
def test_contact_curvature_equals_the_energy_release_rate(case):
    changes = {"shear": {}, "fluid": {"shear_modulus": 0.0}, "weak bending": {"bending_modulus": KAPPA_J / 16},
               "large contact": {"contact_diameter": 3.5}}[case]
    problem, eq0 = red_cell(**changes)
    system, u = solved(problem, eq0, 256)
    eq = bs.build(system, u, {})
    w = 0.5 * problem.kappa * eq.bending.curvature_jump ** 2          # units of Pp Rp / 2
    g = bs.release_rate(system, u, tol=1e-10)                          # units of Pp Rp
    assert 2.0 * g == pytest.approx(w, rel=1e-6)                       # observed 3e-9 to 4e-8


def test_solve_reports_the_release_rate_and_the_bending_record():
    scene = Scene.default().replace(bending_modulus=KAPPA_J)
    result = solve(scene)                                              # method auto -> fe
    assert result.method == "fe"
    eq = result.primary
    b = eq.bending
    p = eq.problem
    assert eq.info["error_estimate"] <= 1e-6
    assert 2.0 * eq.release_rate == pytest.approx(eq.fracture_energy_bending, rel=1e-6)
    # tangent to the sphere at the rim; the jump against the bonded curvature -1/Rs
    assert eq.rim_angle == pytest.approx(math.pi + p.contact_half_angle, abs=1e-12)
    assert b.curvature_jump == pytest.approx(b.rim_curvature + 1.0 / p.sphere_radius, rel=1e-12)
    assert b.layer_width == pytest.approx(math.sqrt(p.kappa / b.outer_rim_tension), rel=1e-12)
    # the bending energy (kappa_bar / 4) int H^2 da by the trapezoidal rule on the reported profile
    # (cap, cylinder, free region: H = k_m + sin(theta) / r) plus the contact's (H = -2 / Rs)
    prof = eq.profile
    assert prof.k_m is not None and np.all(np.isfinite(prof.k_m))
    with np.errstate(divide="ignore", invalid="ignore"):
        h = prof.k_m + np.where(prof.r > 0, np.sin(prof.theta) / np.where(prof.r > 0, prof.r, 1.0), prof.k_m)
    trapezoid = 0.25 * p.kappa * (np.trapezoid(h ** 2, prof.a) + (2.0 / p.sphere_radius) ** 2 * p.contact_area)
    assert b.bending_energy == pytest.approx(trapezoid, rel=1e-3)


def test_kappa_to_zero_reproduces_the_model_without_bending_like_sqrt_kappa(shear_cell):
    problem, eq0 = shear_cell
    kappas, dp, dl, dw = [], [], [], []
    for j in range(4):
        p = replace(problem, kappa=problem.kappa / 4 ** j)
        eq = bs.solve(p, initial=eq0, accuracy=1e-6)[0]
        kappas.append(p.kappa)
        dp.append(abs(eq.internal_pressure_ratio - eq0.internal_pressure_ratio))
        dl.append(abs(eq.length - eq0.length))
        dw.append(abs(eq.fracture_energy_bending - eq0.fracture_energy))   # -> Young-Dupre without bending
    for d in (dp, dl, dw):
        exponent = np.polyfit(np.log(kappas), np.log(d), 1)[0]
        assert exponent == pytest.approx(0.5, abs=0.1)                      # observed 0.499, 0.497, 0.5
    assert dp[-1] < 0.03 * eq0.internal_pressure_ratio


def test_fluid_membrane_with_bending_has_uniform_isotropic_tension(fluid_cell):
    problem, eq0 = fluid_cell
    scene = Scene.default().replace(shear_modulus=0.0, bending_modulus=KAPPA_J)
    eq = solve(scene, analyse=False).primary
    assert eq.method == "fe" and eq.problem.mu == 0
    prof, kap = eq.profile, problem.kappa
    with np.errstate(divide="ignore", invalid="ignore"):
        k_phi = np.where(prof.r > 0, np.sin(prof.theta) / np.where(prof.r > 0, prof.r, 1.0), prof.k_m)
    sigma = prof.tau_m - 0.5 * kap * (k_phi ** 2 - prof.k_m ** 2)
    cylinder = eq.internal_pressure_ratio + 1.0 - 0.5 * kap          # physics.md, in units of Pp Rp / 2
    free = prof.region == 2
    cap = prof.region == 0
    # observed: 5e-8 at the vertices, 3e-6 at the P2 midpoints (not superconvergent), 128 elements
    assert np.max(np.abs(sigma[free] - cylinder)) < 1e-5
    # in the cap tau_m converges at O(h^2) only (the axial balance fixes it weakly near the pole)
    assert np.max(np.abs(sigma[cap] - cylinder)) < 1e-4
    assert eq.bending.outer_rim_tension == pytest.approx(cylinder, abs=1e-6)


def test_observed_order_of_pc_and_the_richardson_estimate(shear_cell):
    problem, eq0 = shear_cell
    for order, expected in ((1, 2.0), (2, 4.0)):
        values = []
        meshes = (64, 128, 256) if order == 2 else (128, 256, 512)
        for n in meshes:
            system, u = solved(problem, eq0, n, order)
            values.append(u[-1])                                           # P_c
        d = np.abs(np.diff(values))
        assert math.log2(d[0] / d[1]) == pytest.approx(expected, abs=0.3)  # observed 1.98 and 3.95
    # the estimate at 128 P2 elements against the error measured on 1024
    system, u = solved(problem, eq0, 128)
    estimate, _ = bs.richardson(system, u, tol=1e-10)
    fine = bs.scalars(bs.build(*solved(problem, eq0, 1024), {}))
    error = np.max(np.abs(bs.scalars(bs.build(system, u, {})) - fine) / (1.0 + np.abs(fine)))
    assert error <= 1.5 * estimate and estimate <= 30 * error


def test_kappa_zero_is_the_model_without_bending(shear_cell):
    problem, eq0 = shear_cell
    assert eq0.bending is None and eq0.profile.k_m is None
    plain = solve(Scene.default(), analyse=False).primary
    assert plain.internal_pressure_ratio == eq0.internal_pressure_ratio


def test_cli_solve_with_bending_modulus(tmp_path):
    scene = tmp_path / "cell.toml"
    scene.write_text(
        '[capsule]\narea = "135 um^2"\nvolume = "130 um^3"\nshear_modulus = "6e-3 mN/m"\n'
        'bending_modulus = "2e-19 J"\n[pipette]\nradius = "2.5 um"\nsuction = "100 dyn/cm^2"\n'
        '[sphere]\ndiameter = "6.0 um"\n[contact]\ndiameter = "3.0 um"\n', encoding="utf-8")
    out = subprocess.run([sys.executable, "-m", "femcapsule", "solve", str(scene), "--json"], capture_output=True,
                         text=True, check=True).stdout
    data = json.loads(out)
    sol = (data["solutions"] if isinstance(data, dict) else data)[0]
    assert sol["dimensionless_bending"] == pytest.approx(2 * KAPPA_J / (10.0 * (2.5e-6) ** 3), rel=1e-12)
    assert sol["energy_release_rate_mJ_per_m2"] == pytest.approx(sol["fracture_energy_bending_mJ_per_m2"], rel=1e-6)
    assert sol["boundary_layer_width_um"] > 0


@pytest.mark.parametrize("changes", [{}, {"shear_modulus": 0.0}], ids=["shear", "fluid"])
def test_fe_agrees_with_the_independent_collocation_solver(changes):
    """fe (this package's mixed FE) against bvp (femcapsule.bending_bvp: solve_bvp collocation, no code
    shared) on the red cell with kappa = 2e-19 J, P3 so that the FE error is far below 1e-6."""
    scene = Scene.default().replace(bending_modulus=KAPPA_J, solver={"order": 3}, **changes)
    a = solve(scene, "fe", analyse=False).primary
    b = solve(scene, "bvp", analyse=False).primary
    for name, x, y in (("P_c", a.internal_pressure_ratio, b.internal_pressure_ratio), ("L", a.length, b.length),
                       ("Dk", a.bending.curvature_jump, b.bending.curvature_jump),
                       ("tau_hat_c", a.bending.outer_rim_tension, b.bending.outer_rim_tension),
                       ("bending energy", a.bending.bending_energy, b.bending.bending_energy),
                       # one definition (femcapsule.meridian.apparent_angle), each method's own meridian
                       ("apparent angle", a.bending.apparent_rim_angle, b.bending.apparent_rim_angle),
                       ("Young-Dupre", a.fracture_energy, b.fracture_energy)):
        # observed: P_c, Dk, tau_hat_c, bending energy <= 7e-9; L 6e-8 (shear), 4e-7 (fluid)
        assert x == pytest.approx(y, rel=1e-6), name
