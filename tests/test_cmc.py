"""The analytic fluid solution against independent computations.

References used here, none of which shares code with femcapsule.cmc:
* direct integration of the meridian ODE (normal balance) with DOP853 at rtol 1e-13;
* 30-digit mpmath quadrature of the arc-length integrands and mpmath root finding for the
  volume constraint (checks the elliptic closed forms and the root finder to 1e-12);
* the first integral of the equilibrium equations along the returned profile;
* area and volume bookkeeping, and a 20000-point scan for the multiplicity of equilibria.
"""

import dataclasses
import math

import mpmath as mp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from femcapsule import InfeasibleGeometry, Scene, solve
from femcapsule import cmc
from femcapsule.geometry import Problem
from femcapsule.result import FREE

from .conftest import FLUID_RED_CELL


def problem(area=135.0, volume=130.0, rp=2.5, dp=6.0, dc=3.0):
    return Scene(area=area, volume=volume, shear_modulus=0.0, pipette_radius=rp, suction=10.0,
                 sphere_diameter=dp, contact_diameter=dc).problem()


CASES = [  # (area, volume, Rp, Dp, Dc): the default cell, two-equilibria cases, a near-flat sphere
    (135.0, 130.0, 2.5, 6.0, 3.0),
    (135.0, 115.0, 2.5, 6.0, 3.0),
    (135.0, 133.8, 2.5, 6.0, 1.0),  # branches 0 and 1
    (135.0, 98.5, 2.0, 6.0, 1.0),  # branches 2 and 3: rims past the second and third necks
    (135.0, 128.0, 2.5, 1000.0, 2.0),  # nearly flat test surface
]


def ode_free_region(p_c, s_end):
    """Integrate dtheta/ds = 2 P/(P+1) - sin(theta)/r from the wall; returns r, z, theta, A, V."""
    k = 2 * p_c / (p_c + 1)

    def rhs(s, y):
        r, z, th, _, _ = y
        return [math.cos(th), math.sin(th), k - math.sin(th) / r, 2 * math.pi * r, math.pi * r * r * math.sin(th)]

    sol = solve_ivp(rhs, (0.0, s_end), [1.0, 0.0, math.pi / 2, 0.0, 0.0], method="DOP853", rtol=1e-13, atol=1e-14)
    return sol.y[:, -1]


@pytest.mark.parametrize("case", CASES)
def test_closed_form_matches_ode_integration(case):
    """Rim position, axial length, angle, area and volume of the free region to 1e-10."""
    prob = problem(*case)
    for eq in cmc.solve(prob):
        free = eq.profile.select(FREE)
        r, z, th, area, vol = ode_free_region(eq.internal_pressure_ratio, free.s[-1] - free.s[0])
        assert r == pytest.approx(prob.contact_radius, rel=1e-10)
        assert z == pytest.approx(eq.free_length, rel=1e-10)
        assert th == pytest.approx(eq.rim_angle, rel=1e-10)
        assert area == pytest.approx(eq.free_area, rel=1e-10)
        assert vol == pytest.approx(eq.free_volume, rel=1e-10)


def mp_reference(prob, branch, q_guess):
    """q = 1/P_c from 30-digit quadrature of the unduloid integrands and mpmath's root finder."""
    mp.mp.dps = 30
    rc = mp.mpf(prob.contact_radius)

    def rim_psi(q):
        m = 1 - q * q
        psi0 = mp.asin(mp.sqrt((1 - rc * rc) / m))
        k, odd = divmod(branch, 2)
        return (k + 1) * mp.pi - psi0 if odd else k * mp.pi + psi0

    def integrals(q):
        m = 1 - q * q
        end = rim_psi(q)
        nodes = [mp.mpf(0)] + [j * mp.pi / 2 for j in range(1, int(end / (mp.pi / 2)) + 1)] + [end]
        delta = lambda t: mp.sqrt(1 - m * mp.sin(t) ** 2)  # noqa: E731
        area = 2 * mp.pi * (1 + q) * mp.quad(delta, nodes)
        vol = mp.pi * mp.quad(lambda t: delta(t) ** 3 + q * delta(t), nodes)
        z = mp.quad(lambda t: delta(t) + q / delta(t), nodes)
        return area, vol, z

    available = mp.mpf(prob.rim_area) - 2 * mp.pi
    target = mp.mpf(prob.volume) - 2 * mp.pi / 3 - available / 2 + mp.mpf(prob.indent_volume)

    def g(q):
        area, vol, _ = integrals(q)
        return vol - area / 2 - target

    q = mp.findroot(g, (mp.mpf(q_guess) * (1 - mp.mpf("1e-6")), mp.mpf(q_guess) * (1 + mp.mpf("1e-6"))),
                    solver="secant", tol=mp.mpf("1e-28"))
    area, vol, z = integrals(q)
    m = 1 - q * q
    psi = rim_psi(q)
    delta = mp.sqrt(1 - m * mp.sin(psi) ** 2)
    sin_t = (delta**2 / q + 1) / (delta * (1 / q + 1))
    cos_t = -(m * mp.sin(psi) * mp.cos(psi) / delta) / (1 + q)
    lcyl = (available - area) / (2 * mp.pi)
    return {
        "p_c": float(1 / q), "length": float(1 + lcyl + z), "rim_angle": float(mp.atan2(sin_t, cos_t)),
        "free_area": float(area),
    }


@pytest.mark.parametrize("case", CASES[:3])
def test_machine_precision_against_mpmath(case):
    """P_c, L, theta_rim, theta_c, tension to 1e-12 relative against a 30-digit reference."""
    prob = problem(*case)
    for eq in cmc.solve(prob):
        ref = mp_reference(prob, eq.info["branch"], 1 / eq.internal_pressure_ratio)
        assert eq.internal_pressure_ratio == pytest.approx(ref["p_c"], rel=1e-12)
        assert eq.rim_tension == pytest.approx(ref["p_c"] + 1, rel=1e-12)
        assert eq.length == pytest.approx(ref["length"], rel=1e-12)
        assert eq.rim_angle == pytest.approx(ref["rim_angle"], rel=1e-12)
        alpha = prob.contact_half_angle
        assert eq.contact_angle == pytest.approx(math.pi - abs(ref["rim_angle"] - alpha), rel=1e-12)
        assert eq.free_area == pytest.approx(ref["free_area"], rel=1e-12)


@pytest.mark.parametrize("case", CASES)
def test_first_integral_along_profile(case):
    """Axial force balance r tau sin(theta) = P_c r^2 + 1 in the free region, to 1e-12."""
    for eq in cmc.solve(problem(*case)):
        free = eq.profile.select(FREE)
        lhs = free.r * free.tau_m * np.sin(free.theta)
        rhs = eq.internal_pressure_ratio * free.r**2 + 1
        np.testing.assert_allclose(lhs, rhs, rtol=1e-12)


@pytest.mark.parametrize("case", CASES)
def test_area_and_volume_bookkeeping(case):
    """Region areas add up to A and region volumes to V, to 1e-12; free-region integrals by
    Gauss-Legendre quadrature of the closed-form profile agree with the elliptic forms."""
    prob = problem(*case)
    for eq in cmc.solve(prob):
        area = eq.cap_area + 2 * math.pi * eq.cylinder_length + eq.free_area + prob.contact_area
        assert area == pytest.approx(prob.area, rel=1e-12)
        assert eq.total_volume == pytest.approx(prob.volume, rel=1e-12)
        assert eq.cylinder_length >= 0
        q = 1 / eq.internal_pressure_ratio
        psi_end = cmc.rim_parameter(q, prob.contact_radius, eq.info["branch"])
        edges = np.unique(np.r_[np.arange(0, psi_end, math.pi / 2), psi_end])
        x, w = np.polynomial.legendre.leggauss(60)
        a_sum = v_sum = 0.0
        for lo, hi in zip(edges[:-1], edges[1:]):
            t = 0.5 * (hi - lo) * x + 0.5 * (hi + lo)
            d = np.sqrt(1 - (1 - q * q) * np.sin(t) ** 2)
            a_sum += 0.5 * (hi - lo) * np.sum(w * 2 * math.pi * (1 + q) * d)
            v_sum += 0.5 * (hi - lo) * np.sum(w * math.pi * (d**3 + q * d))
        assert a_sum == pytest.approx(eq.free_area, rel=1e-12)
        assert v_sum == pytest.approx(eq.free_volume, rel=1e-12)


def test_multiplicity_and_ordering():
    """Every equilibrium is found: counted independently by sign changes on a 20000-point scan of
    each branch, solutions distinct and ordered by free area."""
    for case in CASES:
        prob = problem(*case)
        sols = cmc.solve(prob)
        expected = 0
        q = np.linspace(1e-6, prob.contact_radius, 20000)
        available = prob.rim_area - 2 * math.pi
        for branch in range(6):
            vol = cmc.volume_of(prob, q, branch)
            area = cmc.unduloid(q, cmc.rim_parameter(q, prob.contact_radius, branch))["area"]
            g = vol - prob.volume
            crossing = np.flatnonzero(np.sign(g[:-1]) != np.sign(g[1:]))
            expected += int(np.sum(area[crossing] <= available))
        assert len(sols) == expected
        areas = [s.free_area for s in sols]
        assert areas == sorted(areas)
        assert len({round(s.internal_pressure_ratio, 9) for s in sols}) == len(sols)
    # the two-equilibria case: rims past the first neck (theta_rim < pi/2)
    two = cmc.solve(problem(135.0, 115.0))
    assert len(two) == 2 and all(s.rim_angle < math.pi / 2 for s in two)
    # the default cell: one equilibrium, rim on the first descending part
    one = cmc.solve(problem())
    assert len(one) == 1 and one[0].rim_angle > math.pi / 2


def test_infeasible_volume_reports_the_feasible_range():
    """V = 110 um^3 in a 5.0 um pipette cannot seal; the reported range is where solutions begin."""
    prob = problem(volume=110.0)
    with pytest.raises(InfeasibleGeometry, match=r"cannot seal.*feasible range \[(\d+\.\d+), (\d+\.\d+)\]") as info:
        cmc.solve(prob)
    import re

    vmin, vmax = map(float, re.search(r"\[(\d+\.\d+), (\d+\.\d+)\]", str(info.value)).groups())
    assert vmin < vmax
    for v, feasible in ((vmin * (1 - 1e-4), False), (vmin * (1 + 1e-4), True),
                        (vmax * (1 - 1e-4), True), (vmax * (1 + 1e-4), False)):
        if feasible:
            assert cmc.solve(problem(volume=v))
        else:
            with pytest.raises(InfeasibleGeometry):
                cmc.solve(problem(volume=v))


def test_area_too_small_to_seal():
    prob = Problem(area=8.0, volume=1.0, contact_radius=0.5, sphere_radius=1.0)
    with pytest.raises(InfeasibleGeometry, match="cannot seal"):
        cmc.solve(prob)


def test_solve_through_scene_api():
    result = solve(FLUID_RED_CELL)
    assert result.method == "cmc"  # "auto" picks the exact fluid solver for mu = 0
    assert result.primary is result.solutions[0]
    d = result.primary.to_dict()
    assert d["tension_rim_bar"] == pytest.approx(d["internal_pressure_ratio"] + 1, rel=1e-14)
    assert d["tension_rim_mN_per_m"] == pytest.approx(d["tension_rim_bar"] * 10 * 2.5 / 2 * 1e-3, rel=1e-14)
    # Young-Dupre: w_f = tau_c (1 - cos theta_c)
    assert d["fracture_energy_mJ_per_m2"] == pytest.approx(
        d["tension_rim_mN_per_m"] * (1 - math.cos(math.radians(d["contact_angle_deg"]))), rel=1e-13)
    assert d["warnings"] == []


# ---- the root count is exact (issue 15, item 6) ------------------------------------------------
# Two equilibria 0.2 % apart near a fold, 1e-7 um^3 inside it: a fixed grid in q missed both and
# called the volume "outside [98.3896, 124.0133]", a range containing it.
NEAR_FOLD = (135.0, 101.87333212821122, 2.3, 6.0, 3.5)


def test_pair_near_a_fold_is_found():
    """Both equilibria, each to 1e-10 against the 30-digit mpmath reference (root finder of its own)."""
    prob = problem(*NEAR_FOLD)
    sols = cmc.solve(prob)
    assert len(sols) == 2
    assert sorted(s.internal_pressure_ratio for s in sols) == pytest.approx([2.55514384, 2.56076934], rel=1e-8)
    for eq in sols:
        ref = mp_reference(prob, eq.info["branch"], 1 / eq.internal_pressure_ratio)
        assert eq.internal_pressure_ratio == pytest.approx(ref["p_c"], rel=1e-10)
        assert eq.length == pytest.approx(ref["length"], rel=1e-10)
        assert eq.total_volume == pytest.approx(prob.volume, rel=1e-12)
        assert eq.cylinder_length > 0


def dense_extrema(prob, branch, points=400001):
    """Extrema of V along a branch from a dense sampling of the closed form (volume_of), each
    refined by the parabola through its three samples: (q, V), independent of cmc's search."""
    rc = prob.contact_radius
    # below q ~ 1e-3 rc, V is flat to rounding over a sampling step (V - V(0) ~ q^2)
    q = np.concatenate([np.geomspace(1e-3 * rc, 0.05 * rc, 4000)[:-1],
                        rc * (0.05 + 0.95 * np.sin(np.linspace(0.0, 0.5 * np.pi, points)))])
    v = cmc.volume_of(prob, q, branch)
    dv = np.diff(v)
    out = []
    for i in np.flatnonzero(dv[:-1] * dv[1:] < 0) + 1:
        x, y = q[i - 1:i + 2], v[i - 1:i + 2]
        a, b, c = np.polyfit(x - x[1], y, 2)
        out.append((x[1] - b / (2 * a), c - b * b / (4 * a)))
    return out


@pytest.mark.parametrize("case", [NEAR_FOLD, CASES[1], CASES[3], (135.0, 120.0, 2.5, 6.0, 1.6)])
def test_extrema_agree_with_a_dense_evaluation(case):
    """Every extremum of V on every branch that is sealed somewhere: the same count, q to 1e-7
    and V to 1e-12 relative (the dense parabola's own accuracy)."""
    prob = problem(*case)
    branches = {b for b, _, _ in cmc.feasible_volume_ranges(prob)}
    assert branches
    for branch in branches:
        found, dense = cmc.volume_extrema(prob, branch), dense_extrema(prob, branch)
        assert all(q > 1e-3 * prob.contact_radius for q, _ in found)
        assert len(found) == len(dense)
        for (q, v), (q_ref, v_ref) in zip(found, dense):
            assert q == pytest.approx(q_ref, rel=1e-7) and v == pytest.approx(v_ref, rel=1e-12)
            assert v == pytest.approx(float(cmc.volume_of(prob, q, branch)), rel=1e-13)


@pytest.mark.parametrize("case", [NEAR_FOLD, CASES[1], CASES[3]])
@pytest.mark.parametrize("distance", [1e-7, 1e-9, 1e-11, 1e-12])
def test_planted_pairs_next_to_a_fold(case, distance):
    """A volume `distance` (relative) inside each sealed extremum of V: two equilibria on that
    branch on either side of the extremum, each satisfying the volume constraint to rounding;
    the same distance outside: none there."""
    base = problem(*case)
    planted = 0
    available = base.rim_area - 2 * math.pi
    for branch in {b for b, _, _ in cmc.feasible_volume_ranges(base)}:
        for q_fold, v_fold in cmc.volume_extrema(base, branch):
            area = float(cmc.unduloid(q_fold, cmc.rim_parameter(q_fold, base.contact_radius, branch))["area"])
            if area > available * (1 - 1e-6):
                continue  # the fold lies on the unsealed part of the branch
            side = -1.0 if float(cmc.volume_of(base, q_fold * (1 + 1e-3), branch)) < v_fold else 1.0  # max: -1
            for inside, expected in ((1.0, 2), (-1.0, 0)):
                prob = dataclasses.replace(base, volume=v_fold * (1 + side * inside * distance))
                try:
                    sols = cmc.solve(prob)
                except InfeasibleGeometry:
                    sols = []
                # the pair lies ~ sqrt(distance) x 30 from the fold in q here: 3e-2 at 1e-7
                near = [s for s in sols if s.info["branch"] == branch
                        and abs(1 / s.internal_pressure_ratio / q_fold - 1) < 0.05]
                assert len(near) == expected, (branch, q_fold, inside)
                if expected:
                    qs = sorted(1 / s.internal_pressure_ratio for s in near)
                    assert qs[0] < q_fold < qs[1]
                    for s in near:
                        assert s.total_volume == pytest.approx(prob.volume, rel=1e-13)
            planted += 1
    assert planted >= 1


def sealed_stretches(prob, branch, points=200001):
    """(Vmin, Vmax) of each sealed stretch of a branch from a dense sampling with the exact ends:
    the branch ends, the Lcyl = 0 points (Brent on the sampled sign changes of the area) and the
    extrema of V (cmc.volume_extrema) -- independent of cmc's breakpoints and pieces."""
    from scipy.optimize import brentq

    rc = prob.contact_radius
    available = prob.rim_area - 2 * math.pi
    q = np.concatenate([np.geomspace(1e-12 * rc, 0.05 * rc, 2000)[:-1],
                        rc * (0.05 + 0.95 * np.sin(np.linspace(0.0, 0.5 * np.pi, points)))])

    def area(x):
        return cmc.unduloid(x, cmc.rim_parameter(x, rc, branch))["area"] - available

    gap = area(q)
    ends = [brentq(lambda x: float(area(x)), q[i], q[i + 1], xtol=1e-300)
            for i in np.flatnonzero(gap[:-1] * gap[1:] < 0)]
    special = np.array(sorted([q[0], q[-1], *ends, *(x for x, _ in cmc.volume_extrema(prob, branch))]))
    out = []
    for lo, hi in zip(special[:-1], special[1:]):
        mid = 0.5 * (lo + hi)
        if float(area(mid)) <= 0:
            v = [float(cmc.volume_of(prob, lo, branch)), float(cmc.volume_of(prob, hi, branch))]
            if out and out[-1][2] == lo:
                out[-1] = (min(out[-1][0], *v), max(out[-1][1], *v), hi)
            else:
                out.append((min(v), max(v), hi))
    return [(a, b) for a, b, _ in out]


@pytest.mark.parametrize("case", [NEAR_FOLD, CASES[0], CASES[1], CASES[3], (135.0, 110.0, 2.5, 6.0, 3.0)])
def test_feasible_ranges_are_the_extrema_and_ends(case):
    """Each range is the min and max of V over the extrema and ends of a sealed stretch (to
    1e-12); the near-fold geometry's branch 1 loses its seal between V 105.81 and 113.02 um^3
    and regains it: two ranges for one branch."""
    prob = problem(*case)
    ranges = cmc.feasible_volume_ranges(prob)
    for branch in {b for b, _, _ in ranges}:
        mine = [(lo, hi) for b, lo, hi in ranges if b == branch]
        np.testing.assert_allclose(mine, sealed_stretches(prob, branch), rtol=1e-12)
    if case == NEAR_FOLD:
        rp3 = 2.3**3
        assert [(b, round(lo * rp3, 4), round(hi * rp3, 4)) for b, lo, hi in ranges if b == 1] == [
            (1, 101.8733, 105.8081), (1, 113.0207, 117.0676)]


def test_messages_agree_with_the_verdict():
    """Along a volume sweep of the near-fold geometry: a volume inside a reported range has an
    equilibrium; "outside [a, b]" is said only when V < a or V > b, "in a gap" otherwise, and
    every message says the count is exact."""
    import re

    base = problem(*NEAR_FOLD)
    rp3 = 2.3**3
    ranges = [(lo * rp3, hi * rp3) for _, lo, hi in cmc.feasible_volume_ranges(base)]
    for v in np.linspace(95.0, 127.0, 321):
        inside = any(lo <= v <= hi for lo, hi in ranges)
        try:
            cmc.solve(dataclasses.replace(base, volume=v / rp3))
            assert inside, v
        except InfeasibleGeometry as exc:
            message = str(exc)
            assert not inside and message.endswith("the count of fluid equilibria is exact")
            outside = re.search(r"outside the feasible range \[([\d.]+), ([\d.]+)\]", message)
            if outside:
                lo, hi = map(float, outside.groups())
                assert v < lo or v > hi
            else:
                assert "in a gap between the feasible ranges" in message
                assert min(lo for lo, _ in ranges) < v < max(hi for _, hi in ranges)


def test_folds_in_the_contact_diameter():
    """At the near-fold volume the family at fixed V turns back in Dc next to 3.5 um: there the
    volume equals the branch's extremum (1e-12), two equilibria on one side, none on the other."""
    base = problem(*NEAR_FOLD)
    rc0 = base.contact_radius
    folds = [f for f in cmc.contact_folds(base, rc0 * 0.99, rc0 * 1.01) if f.branch == 1]
    assert len(folds) == 1
    fold = folds[0]
    assert fold.contact_radius == pytest.approx(rc0, rel=1e-5)
    at = dataclasses.replace(base, contact_radius=fold.contact_radius)
    (q, v), = cmc.volume_extrema(at, 1)
    assert v == pytest.approx(base.volume, rel=1e-12) and q == pytest.approx(fold.q, rel=1e-12)
    counts = []
    for rc in (fold.contact_radius * (1 - 1e-6), fold.contact_radius * (1 + 1e-6)):
        try:
            counts.append(sum(s.info["branch"] == 1 for s in cmc.solve(dataclasses.replace(base, contact_radius=rc))))
        except InfeasibleGeometry:
            counts.append(0)
    assert sorted(counts) == [0, 2]
