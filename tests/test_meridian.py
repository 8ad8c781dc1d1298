"""Tests of the equations shared by the shooting and collocation solvers (femcapsule.meridian).

References: the reference shapes of geometry.py (exact sphere, Chebyshev disc), their own pole
expansions, and a tight DOP853 integration of the meridian ODE for the pole series.
"""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from femcapsule import meridian
from femcapsule.geometry import Problem

RED_CELL = dict(area=135 / 6.25, volume=130 / 15.625, contact_radius=0.6, sphere_radius=1.2,
                pipette_radius_um=2.5, suction_Pa=10)


@pytest.mark.parametrize("kind", ["sphere", "biconcave"])
def test_reference_map_matches_reference_shape(kind):
    problem = Problem(mu=0.0, reference_kind=kind, **RED_CELL)
    ref = meridian.ReferenceMap(problem.reference, problem.area)
    # a in [1e-3, 0.95 A]: near the poles the reference's own r0^2 loses relative digits (sphere:
    # cancellation in 1 - a/A; disc: absolute accuracy of its a(t) series), so there the map is
    # checked against the two-term pole expansion instead
    a = np.linspace(1e-3, 0.95 * problem.area, 997)
    exact = problem.reference.radius_squared(a)
    assert np.max(np.abs(ref.radius_squared_array(a) / exact - 1.0)) < 1e-12
    small = np.array([1e-10, 1e-8, 1e-6])
    expansion = small / math.pi * (1 - ref.pole_curvature_squared * small / (4 * math.pi))
    np.testing.assert_allclose(ref.radius_squared_array(small), expansion, rtol=1e-12)
    assert abs(ref.radius_squared(3.3) / problem.reference.radius_squared(3.3) - 1.0) < 1e-12
    # pole curvature from the reference's exact slope d(r0^2)/da = 1/pi - kappa^2 a / (2 pi^2) + O(a^2)
    h = 1e-4
    d1, d2 = problem.reference.d_radius_squared(np.array([h, 2 * h]))
    slope = (4 * (d1 - 1 / math.pi) - (d2 - 1 / math.pi)) / (2 * h)  # Richardson, O(h^2)
    assert ref.pole_curvature_squared == pytest.approx(-2 * math.pi**2 * slope, rel=1e-5)
    if kind == "sphere":
        assert ref.pole_curvature_squared == pytest.approx(4 * math.pi / problem.area, rel=1e-14)


@pytest.mark.parametrize("mu", [0.0, 0.48, 3.0])
def test_pole_series_has_fifth_order_error(mu):
    """The series at u1 vs integrating the ODE (rtol 1e-13) from u0 = 1e-4 up to u1.

    r, theta, T are exact to O(s^5) (z to O(s^6)): halving s must cut their error ~32 times; a
    wrong s^3 coefficient would cut it only 8 times and give errors ~1e-6 instead of ~1e-10.
    """
    problem = Problem(mu=mu, reference_kind="biconcave", **RED_CELL)
    ref = meridian.ReferenceMap(problem.reference, problem.area)
    jump, pole_tension, u0 = 2.3, 1.7, 1e-4
    y0 = meridian.pole_series(u0, jump, pole_tension, mu, ref.pole_curvature_squared)
    errors = []
    for u1 in (0.06, 0.03):
        sol = solve_ivp(meridian.slopes, (u0, u1), y0, method="DOP853", rtol=1e-13, atol=1e-18,
                        args=(jump, mu, ref.radius_squared, True))
        series = meridian.pole_series(u1, jump, pole_tension, mu, ref.pole_curvature_squared)
        errors.append(np.abs(sol.y[:, -1] - series))
        assert abs(sol.y[4, -1] / series[4] - 1) < 4 * u1**2  # volume: leading term, O(s^2) relative
    coarse, fine = errors
    rows = [0, 1, 3, 5]  # r, theta, T, s
    assert np.all(coarse[rows] < 3e-7) and np.all(fine[rows] < 1e-8)
    assert np.all(coarse[rows] / fine[rows] > 20)


def test_family_clock_shares_and_retries(monkeypatch):
    """Equal shares of the time left; a family stopped by its share is retried at the end with
    what is left; one stopped in the retry (or as the last family) is unfinished."""
    now = [0.0]
    monkeypatch.setattr(meridian.time, "monotonic", lambda: now[0])
    clock = meridian.FamilyClock(3, 12.0)
    given = []
    for k, deadline in clock.families():
        given.append((k, deadline - now[0]))
        if k == 0 and len(given) == 1:  # the first family uses its whole share and stops
            now[0] = deadline
            clock.timed_out(0, "followed to mu = 0.1")
        elif k == 1:  # the second finishes in 1 s
            now[0] += 1.0
        elif k == 2:  # the last one is given all that is left and stops too
            now[0] = deadline
            clock.timed_out(2)
    assert given == [(0, 4.0), (1, 4.0), (2, 7.0)]  # no time left for a retry of family 0
    assert clock.unfinished == [0, 2]
    assert clock.warnings() == [
        "the family from fluid start 0 was not finished within the time limit of 12 s (followed to mu = 0.1)",
        "the family from fluid start 2 was not finished within the time limit of 12 s"]
    message = str(clock.not_converged("bvp", ["family 1: cannot seal"]))
    assert message.startswith("bvp: time limit of 12 s reached: the family from fluid start 0")
    assert message.endswith("; family 1: cannot seal")

    now[0] = 0.0
    clock = meridian.FamilyClock(2, 10.0)
    given = []
    for k, deadline in clock.families():
        given.append((k, deadline - now[0]))
        if len(given) == 1:
            now[0] = deadline
            clock.timed_out(0)
        else:
            now[0] += 1.0  # family 1, then the retry of family 0, finish in 1 s each
    assert given == [(0, 5.0), (1, 5.0), (0, 4.0)] and clock.unfinished == []
