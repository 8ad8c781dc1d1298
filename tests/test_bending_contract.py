"""The result contract of the bending model (docs/model.md, "Bending"): what an Equilibrium with a
:class:`femcapsule.result.Bending` record reports, checked against the same quantities computed
here in SI units from their definitions (physics.md), independently of result.py's scalings."""

import dataclasses
import math

import pytest

from femcapsule import Scene, solve
from femcapsule.result import Bending

KAPPA_J = 2e-19


@pytest.fixture(scope="module")
def fluid_with_bending_record():
    scene = Scene.default().replace(shear_modulus=0.0, bending_modulus=KAPPA_J)
    plain = solve(Scene.default().replace(shear_modulus=0.0), analyse=False).primary
    problem = scene.problem()
    record = Bending(curvature_jump=1.7, rim_curvature=1.7 - 1.0 / problem.sphere_radius,
                     apparent_rim_angle=plain.rim_angle + 0.05, outer_rim_tension=plain.rim_tension,
                     bending_energy=0.3, layer_width=math.sqrt(problem.kappa / plain.rim_tension))
    return scene, dataclasses.replace(plain, problem=problem, bending=record)


def test_json_of_the_bending_record_in_si_units(fluid_with_bending_record):
    scene, eq = fluid_with_bending_record
    d = eq.to_dict()
    rp = scene.pipette_radius * 1e-6                       # m
    pp = scene.suction                                     # Pa
    dk = eq.bending.curvature_jump / rp                    # 1/m
    assert d["curvature_jump_per_um"] == pytest.approx(dk * 1e-6, rel=1e-12)
    # w = (kappa / 2) Dk^2, J/m^2 -> mJ/m^2
    assert d["fracture_energy_bending_mJ_per_m2"] == pytest.approx(0.5 * KAPPA_J * dk**2 * 1e3, rel=1e-12)
    # lambda = sqrt(kappa / tau_hat_c), tau in N/m
    tau = eq.bending.outer_rim_tension * pp * rp / 2.0
    assert d["boundary_layer_width_um"] == pytest.approx(math.sqrt(KAPPA_J / tau) * 1e6, rel=1e-12)
    # energy in units of Pp Rp^3 -> fJ
    assert d["bending_energy_fJ"] == pytest.approx(0.3 * pp * rp**3 * 1e15, rel=1e-12)
    assert d["dimensionless_bending"] == pytest.approx(2 * KAPPA_J / (pp * rp**3), rel=1e-12)


def test_contact_angle_and_young_dupre_use_the_apparent_angle(fluid_with_bending_record):
    scene, eq = fluid_with_bending_record
    d = eq.to_dict()
    alpha = eq.problem.contact_half_angle
    theta_c = math.pi - abs(eq.bending.apparent_rim_angle - alpha)
    assert d["apparent_contact_angle_deg"] == pytest.approx(math.degrees(theta_c), rel=1e-12)
    assert d["contact_angle_deg"] == d["apparent_contact_angle_deg"]
    tau_mn = eq.bending.outer_rim_tension * scene.suction * scene.pipette_radius / 2.0 * 1e-3   # Pa um = 1e-3 mN/m
    assert d["fracture_energy_young_dupre_mJ_per_m2"] == pytest.approx(tau_mn * (1 - math.cos(theta_c)), rel=1e-12)
    assert d["fracture_energy_mJ_per_m2"] == d["fracture_energy_young_dupre_mJ_per_m2"]
    assert not any("bending not negligible" in w for w in eq.warnings)


def test_without_bending_the_new_keys_are_null_or_equal_to_the_old():
    d = solve(Scene.default().replace(shear_modulus=0.0), analyse=False).primary.to_dict()
    for key in ("fracture_energy_bending_mJ_per_m2", "boundary_layer_width_um", "bending_energy_fJ",
                "curvature_jump_per_um", "dimensionless_bending"):
        assert d[key] is None
    assert d["fracture_energy_young_dupre_mJ_per_m2"] == d["fracture_energy_mJ_per_m2"]
    assert d["apparent_contact_angle_deg"] == d["contact_angle_deg"]
