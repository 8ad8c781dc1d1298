"""The finite-element solver against the independent shooting and solve_bvp solvers (written
separately, sharing only the Problem) on shear cases: agreement to 1e-6 relative on P_c, L,
theta_c and the rim tension."""

import dataclasses

import pytest

from femcapsule import Scene, bvp, fe, shooting

QUANTITIES = {
    "P_c": lambda e: e.internal_pressure_ratio,
    "L": lambda e: e.length,
    "theta_c": lambda e: e.contact_angle,
    "tau_c": lambda e: e.rim_tension,
}

DEFAULT = Scene.default().problem()  # the red cell, mu = 6e-3 mN/m: mu = 0.48 in tension units
CASES = {
    "red cell": DEFAULT,
    "weak shear": dataclasses.replace(DEFAULT, mu=0.05),
    "strong shear": dataclasses.replace(DEFAULT, mu=2.0),
    "biconcave": dataclasses.replace(DEFAULT, reference_kind="biconcave", reference=None),
    "pressure-less": dataclasses.replace(DEFAULT, mu=2.0, pressureless=True),
}


def assert_agree(a, b, rel):
    for name, get in QUANTITIES.items():
        assert get(a) == pytest.approx(get(b), rel=rel), name


@pytest.mark.parametrize("name", CASES)
def test_fe_agrees_with_shooting(name):
    problem = CASES[name]
    reference = shooting.solve(problem, tol=1e-11)[0]
    # P2 error ~5e-8 at 64 elements, ~3e-9 at 128 on the red cell (the FE discretisation error)
    assert_agree(fe.solve(problem, order=2, elements=64)[0], reference, rel=1e-6)
    assert_agree(fe.solve(problem, order=2, elements=128)[0], reference, rel=1e-7)


@pytest.mark.parametrize("name", ["red cell", "strong shear"])
def test_fe_agrees_with_solve_bvp(name):
    problem = CASES[name]
    assert_agree(fe.solve(problem, order=2, elements=64)[0], bvp.solve(problem, tol=1e-9)[0], rel=1e-6)


def test_hemisphere_cap_option_agrees_across_methods():
    """Berk & Evans' simplification (cap assumed a hemisphere) is the same model in every method."""
    assert_agree(fe.solve(DEFAULT, cap="hemisphere")[0], shooting.solve(DEFAULT, cap="hemisphere")[0], rel=1e-6)
