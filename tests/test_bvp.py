"""Tests of the collocation (solve_bvp) solver: against the exact fluid solution and the shooting
solver, which integrates the same equations with a different method (Runge-Kutta at rtol 1e-12
and Newton on the end conditions vs. 4th-order collocation on an adaptive mesh)."""

import math

import numpy as np
import pytest

from femcapsule import bvp, cmc, shooting
from femcapsule.errors import InfeasibleGeometry, NotConverged
from femcapsule.geometry import Problem
from femcapsule.result import CAP, FREE

RED_CELL = dict(area=135 / 6.25, volume=130 / 15.625, contact_radius=0.6, sphere_radius=1.2,
                pipette_radius_um=2.5, suction_Pa=10)
RED_CELL_MU = 2 * 6e-3 / (10 * 2.5 * 1e-3)


def scalars(eq):
    """P_c, L, theta_c, rim tension, free area, free volume, free reach."""
    return np.array([eq.internal_pressure_ratio, eq.length, eq.contact_angle, eq.rim_tension, eq.free_area,
                     eq.free_volume, eq.free_reach])


@pytest.mark.parametrize("cap", ["free", "hemisphere"])
def test_fluid_matches_cmc(cap):
    problem = Problem(mu=0.0, **RED_CELL)
    exact = cmc.solve(problem)[0]
    eq = bvp.solve(problem, cap=cap)[0]
    # solve_bvp at tol 1e-8 (bc_tol 1e-9): achieved ~3e-11
    np.testing.assert_allclose(scalars(eq), scalars(exact), rtol=1e-7)
    assert eq.info["residual"] <= 1e-8 and eq.info["cap_model"] == cap


CASES = {
    "red cell": dict(mu=RED_CELL_MU),
    "weak shear": dict(mu=0.05),
    "strong shear": dict(mu=2.0),
    "biconcave": dict(mu=RED_CELL_MU, reference_kind="biconcave"),
    "pressureless": dict(mu=2.0, pressureless=True),
}


@pytest.mark.parametrize("case, cap", [(case, "free") for case in CASES]
                         + [("red cell", "hemisphere"), ("strong shear", "hemisphere")])
def test_agrees_with_shooting(case, cap):
    problem = Problem(**CASES[case], **RED_CELL)
    reference = shooting.solve(problem, cap=cap)
    found = bvp.solve(problem, cap=cap)
    assert len(found) == len(reference) == 1
    eq, ref = found[0], reference[0]
    # achieved: <= 6e-10 relative on every scalar (P_c = 0 exactly in the pressure-less case)
    np.testing.assert_allclose(scalars(eq), scalars(ref), rtol=1e-6, atol=1e-12)
    assert eq.rim_angle == pytest.approx(ref.rim_angle, rel=1e-6)
    assert eq.cylinder_length == pytest.approx(ref.cylinder_length, rel=1e-6)
    if cap == "free":
        assert eq.info["pole_tension"] == pytest.approx(ref.info["pole_tension"], rel=1e-6)


def test_profile_bookkeeping_red_cell():
    """First integrals of the axial force hold along the collocation solution (not imposed)."""
    problem = Problem(mu=RED_CELL_MU, **RED_CELL)
    eq = bvp.solve(problem)[0]
    p_c = eq.internal_pressure_ratio
    cap, free = eq.profile.select(CAP), eq.profile.select(FREE)
    np.testing.assert_allclose(cap.tau_m[1:] * np.sin(cap.theta[1:]), (p_c + 1) * cap.r[1:], atol=1e-7)
    np.testing.assert_allclose(free.r * free.tau_m * np.sin(free.theta), p_c * free.r**2 + 1, atol=1e-7)
    assert eq.total_volume == pytest.approx(problem.volume, rel=1e-8)
    assert free.r[-1] == pytest.approx(problem.contact_radius, abs=1e-8)
    assert cap.theta[-1] == pytest.approx(math.pi / 2, abs=1e-8)


def test_infeasible():
    with pytest.raises(InfeasibleGeometry, match="cannot seal"):
        bvp.solve(Problem(mu=RED_CELL_MU, **dict(RED_CELL, volume=10.0)))


def test_not_converged_with_too_small_a_mesh():
    with pytest.raises(NotConverged, match="bvp"):
        bvp.solve(Problem(mu=RED_CELL_MU, **RED_CELL), max_nodes=45)


# ---- where a family ends: the same physics as the shooting solver reports ----------------------
def test_default_time_limit_is_short():
    """The stability contract: fail within ~20 s by default, never hang."""
    import inspect

    assert inspect.signature(bvp.solve).parameters["time_limit"].default <= 20.0


# The tension vanishing at strong shear and the lost seal of the red cell are compared with the
# shooting solver's (and FE's) in test_family_ends.py: the same end, kind and wording.


# ---- several families within one time limit (issue 15, item 5) ---------------------------------
def test_a_family_out_of_time_keeps_the_others():
    """The two-family biconcave cell of test_shooting.py: the first family (turning back in mu,
    which solve_bvp cannot follow) takes all the time it gets; the second is found in ~0.3 s
    and agrees with FE (2.61266420, P2 256 elements) and shooting; the warning names the first."""
    from .test_shooting import FE_PRESSURE, two_families

    eqs = bvp.solve(two_families(), time_limit=4.0)
    assert [e.info["family"] for e in eqs] == [1] and eqs[0].info["branch"] == 1
    assert eqs[0].internal_pressure_ratio == pytest.approx(FE_PRESSURE, rel=1e-6)
    assert eqs[0].warnings and all(w.startswith("the family from fluid start 0 was not finished within the time "
                                                  "limit of 4 s (") for w in eqs[0].warnings)


def test_every_family_out_of_time_is_not_converged(monkeypatch):
    def out_of_time(*args):
        raise bvp._Timeout("shear stage, not started")

    monkeypatch.setattr(bvp, "_follow", out_of_time)
    with pytest.raises(NotConverged, match=r"bvp: time limit of 15 s reached: the family from fluid start 0 was "
                                           r"not finished within the time limit of 15 s \(shear stage, not started\)"):
        bvp.solve(Problem(mu=RED_CELL_MU, **RED_CELL))
