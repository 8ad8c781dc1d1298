"""Multiple shooting where the tension in the pipette vanishes (femcapsule.multishoot).

References: single shooting (femcapsule.shooter.Shooter) where it is well conditioned, forward
differences of the segmented residual (for its complex-step Jacobian), and FE (an independent
discretisation) where single shooting cannot integrate the cap. The located end of the red cell's
family (shooting against FE and bvp, 1e-5) is in test_family_ends.py.
"""

import math

import numpy as np
import pytest

from femcapsule import fe, shooting
from femcapsule.errors import NotConverged
from femcapsule.geometry import Problem
from femcapsule.multishoot import SegmentedShooter
from femcapsule.shooter import Shooter

RED_CELL = dict(area=135 / 6.25, volume=130 / 15.625, contact_radius=0.6, sphere_radius=1.2,
                pipette_radius_um=2.5, suction_Pa=10)


@pytest.fixture(scope="module")
def well_conditioned():
    """(single-shooting solution x, Problem) of the red cell at mu = 2.0 (P_c + 1 = 0.44)."""
    problem = Problem(mu=2.0, **RED_CELL)
    eq = shooting.solve(problem, time_limit=60.0)[0]
    return eq.info["unknowns"], problem


def test_same_solution_as_single_shooting(well_conditioned):
    """Where single shooting converges (mu = 2.0), the segmented residual vanishes at its solution
    extended by the node states of one integration (1e-9, the integrator's tolerance times the
    growth), Newton stays there (unknowns to 1e-9) and the equilibrium built segment by segment
    has the same volume split, reach and rim (1e-9)."""
    x4, problem = well_conditioned
    seg = SegmentedShooter(problem)
    x = seg.extend(x4)
    assert x.size == seg.size == 4 + 3 * (seg.segments - 1) + 3 * (seg.free_segments - 1)
    f, _ = seg.residual(x)
    assert np.max(np.abs(f)) < 1e-9
    solved, norm, _ = seg.newton(x, 1e-11, 10, [])
    assert norm <= 1e-11
    np.testing.assert_allclose(solved[:4], x4, rtol=1e-9, atol=1e-9)
    one = shooting._equilibrium(Shooter(problem), x4, {}, 201)
    many = shooting._equilibrium(seg, solved, {}, 201)
    for name in ("cap_volume", "cap_length", "free_volume", "free_length", "free_reach", "rim_angle", "rim_tension"):
        assert getattr(many, name) == pytest.approx(getattr(one, name), rel=1e-9, abs=1e-10), name
    assert many.info["segments"] == [seg.segments, seg.free_segments]


def test_complex_step_jacobian_matches_differences(well_conditioned):
    """The complex-step Jacobian against central differences of the residual (step 1e-5 relative,
    error ~1e-9 of the column's size); a_cap and a_t columns are forward differences themselves."""
    x4, problem = well_conditioned
    seg = SegmentedShooter(problem, segments=4, free_segments=3)
    x = seg.extend(x4)
    f, ends = seg.residual(x)
    jac = seg.jacobian(x, ends)
    for j in (0, 1, 5, 4 + 3 * 3 + 2):   # P_c, tau_0, a cap node's theta, a free node's T
        h = 1e-5 * max(abs(x[j]), 1e-2)
        xp, xm = x.copy(), x.copy()
        xp[j] += h
        xm[j] -= h
        column = (seg.residual(xp)[0] - seg.residual(xm)[0]) / (2 * h)
        np.testing.assert_allclose(jac[:, j], column, atol=1e-6 * max(1.0, np.max(np.abs(column))))


@pytest.mark.slow
def test_verify_where_single_shooting_cannot_integrate_the_cap():
    """The FE equilibrium at mu = 3.0 (P_c + 1 = 2.0e-3): single shooting cannot integrate its cap
    (the shot from the pole reaches T = 0: the growth over the cap is ~e^100), verify() solves it
    with the segmented cap started from the FE profile, and P_c agrees with FE (accuracy 1e-8) to
    1e-7 (achieved ~3e-9), Lcyl to 1e-6 Rp."""
    eq = fe.solve(Problem(mu=3.0, **RED_CELL), accuracy=1e-8)[0]
    assert eq.internal_pressure_ratio + 1.0 == pytest.approx(2.02e-3, rel=1e-2)
    with pytest.raises(NotConverged):
        Shooter(eq.problem).newton(shooting.unknowns_of(eq), 1e-10, 30, [])
    check = shooting.verify(eq)
    assert check.info["segments"] and check.info["residual"] <= 1e-10
    assert check.internal_pressure_ratio == pytest.approx(eq.internal_pressure_ratio, abs=1e-7)
    assert check.cylinder_length == pytest.approx(eq.cylinder_length, abs=1e-6)
    assert math.isfinite(check.free_reach)
