"""Stability of equilibria with bending (issue 16; docs/model.md, section 13, "With bending").

The inertia of the constrained second variation of E comes from the Ritz problem with the
Helfrich energy (femcapsule/bending_ritz.py), at fixed wall positions (the two slides are null
directions with bending). Checked against what it does not compute itself:

- kappa -> 0: on both branches at the red cell's fluid fold (Dc = 1.4574 um, a generic fold) the
  index equals that of the Ritz problem without bending (0 on one branch, 1 on the other);
- the bending FE equilibria continued in kappa from each branch stay distinct equilibria of one
  scene, and their indices differ by one;
- the energy: a constrained perturbation along the negative direction lowers E, and none of the
  probed directions of an index-0 equilibrium does, with E by the FE's own quadrature
  (fe.bending_solve.energies) of the perturbed shape, ~ eps^2 / 2 times the reduced eigenvalue;
- convergence: the reduced eigenvalues (degree-independent metric) agree between Ritz degrees and
  between FE meshes; the Ritz E, P_c and G equal the FE's (quadrature, five-point difference);
- the null directions without the wall rows are the slides of the membrane between the cylinder
  and the cap or free region, computed from the equilibrium's k_m.
"""

import math
from dataclasses import replace

import numpy as np
import pytest
from numpy.polynomial import chebyshev as cheb

from femcapsule import Scene, energy, fe, ritz, solve
from femcapsule.fe import bending_solve as bs
from femcapsule.fe.bending import K, R, THETA, BendingSystem, material
from femcapsule.geometry import TWO_PI

FLUID_FOLD = 1.4574               # the red cell's fluid fold in Dc (um; tests/test_maps.py)
DC = 1.46                          # 2.6e-3 um beyond it: both branches exist
KAPPA = 2e-20                      # J: lambda = sqrt(kappa_bar / tau) ~ 0.01 Rp at the rim


def _continued(problem, eq0, accuracy=1e-6):
    """(system, u, Equilibrium) of the bending FE continued in kappa from ``eq0`` (no bending) and
    refined to ``accuracy`` (fe.bending_solve.solve), its system rebuilt on the final mesh."""
    eq = bs.solve(problem, initial=eq0, accuracy=accuracy)[0]
    beta = bs.grading_for(problem.kappa, min(eq0.rim_tension, eq0.internal_pressure_ratio + 1.0))
    system, u = bs.reach_kappa(problem, eq0, 2, eq.info["elements"], beta, tol=1e-10, history=[])
    assert u[-1] == pytest.approx(eq.internal_pressure_ratio, abs=1e-10)
    return system, u, eq


@pytest.fixture(scope="module")
def fold_pair():
    """Both branches at Dc = DC: [(eq without bending, its Ritz analysis, (system, u, eq with
    bending), its bending analysis)] by decreasing P_c without bending."""
    problem = Scene.default().replace(shear_modulus=0.0, contact_diameter=DC, bending_modulus=KAPPA).problem()
    plain = fe.solve(replace(problem, kappa=0.0))
    assert len(plain) == 2
    out = []
    for eq0 in sorted(plain, key=lambda e: -e.internal_pressure_ratio):
        bent = _continued(problem, eq0)
        out.append((eq0, energy.analyse(eq0), bent, energy.analyse(bent[2])))
    return out


@pytest.mark.slow
def test_index_agrees_with_the_model_without_bending_at_a_fluid_fold(fold_pair):
    (a0, an_a0, _, an_a), (b0, an_b0, _, an_b) = fold_pair
    # without bending: the branch of larger P_c is the unstable one (tests/test_energy.py)
    assert (an_a0.stability.index, an_b0.stability.index) == (1, 0)
    assert (an_a.stability.index, an_b.stability.index) == (1, 0)
    assert an_a.stability.stable is False and an_b.stability.stable is True
    # the smallest eigenvalue is decided: far from MARGINAL
    assert abs(an_a.stability.smallest) > 1e3 * energy.MARGINAL and an_b.stability.smallest > 1e3 * energy.MARGINAL


@pytest.mark.slow
def test_branches_stay_distinct_equilibria_of_one_scene_with_indices_differing_by_one(fold_pair):
    (_, _, (_, _, a), an_a), (_, _, (_, _, b), an_b) = fold_pair
    assert a.problem == b.problem
    assert abs(a.internal_pressure_ratio - b.internal_pressure_ratio) > 0.5      # observed 2.33
    assert abs(a.free_area - b.free_area) > 0.1
    assert an_a.stability.index - an_b.stability.index == 1
    # the stable branch has the lower energy (E by the FE's quadrature)
    assert b.energy < a.energy
    # the Ritz P_c is the FE's (an identity: -volume multiplier), E and G too
    for eq, an in ((a, an_a), (b, an_b)):
        assert an.stability.pressure_error < 1e-6                                  # observed 1e-7
        assert an.energy == pytest.approx(eq.energy, abs=1e-7 * (1 + abs(eq.energy)))   # observed 3e-9


def test_release_rate_of_the_bending_ritz_is_the_fe_difference_and_the_contact_curvature():
    problem = Scene.default().replace(bending_modulus=2e-19).problem()
    eq0 = fe.solve(replace(problem, kappa=0.0))[0]
    system, u, eq = _continued(problem, eq0, accuracy=1e-8)
    fe_rate = bs.release_rate(system, u, tol=1e-10)
    found = energy.analyse(eq)
    w = 0.25 * problem.kappa * eq.bending.curvature_jump ** 2        # kappa_bar Dk^2 / 4, units Pp Rp
    assert found.release_rate == pytest.approx(fe_rate, rel=1e-6)
    assert found.release_rate == pytest.approx(w, rel=1e-6)
    assert found.stability.index == 0 and found.stability.stable


# ---- the energy check: perturbed shapes evaluated by the FE quadrature ------------------------

EPS = (1e-2, 5e-3)                 # perturbation sizes in the Ritz metric (theta in rad)


def _ritz_state(eq, degree):
    """(problem, u, multipliers, Hessian, constraint Jacobian) of the polished bending Ritz
    equilibrium of ``eq``."""
    problem = energy._ritz(eq, degree)
    u, lam, _, residual = ritz.polish(problem, ritz.initial_state(eq, problem), iterations=12)
    assert residual <= problem.stationarity_tol
    _, _, _, jac = problem.evaluate(u[None])
    return problem, u, lam, problem.lagrangian_hessian(u, lam), jac[0]


def _restore(problem, u):
    """u moved back onto the constraints (and the wall positions of u) by Gauss-Newton steps."""
    walls = np.zeros((2, u.size))
    walls[0, -2] = walls[1, -1] = 1.0
    v = u.copy()
    for _ in range(20):
        _, cons, _, jac = problem.evaluate(v[None])
        cons = np.concatenate([cons[0], [0.0, 0.0]])
        if np.max(np.abs(cons)) < 1e-13:
            break
        j = np.concatenate([jac[0], walls])
        v = v - j.T @ np.linalg.solve(j @ j.T, cons)
    return v


def _chebyshev_values(m, xi):
    """(values, xi-derivatives) matrices (len(xi), m + 1) of the Ritz interpolant of nodal values."""
    b = ritz.basis(m)
    inv = np.linalg.inv(cheb.chebvander(2 * b.nodes - 1, m))
    val = cheb.chebvander(2 * np.asarray(xi) - 1, m) @ inv
    der = np.stack([2 * cheb.chebval(2 * np.asarray(xi) - 1, cheb.chebder(np.eye(m + 1)[j])) for j in range(m + 1)], -1)
    return val, der @ inv


def _fe_vector(problem, system, u_fe, v):
    """The FE unknown vector of the Ritz state ``v`` (r, theta, k_m at the FE nodes from the Ritz
    polynomials and the kinematics d(r^2)/da = cos(theta) / pi; Q, tau kept from ``u_fe``: the energy
    does not depend on them)."""
    m = problem.basis.m
    th_c, th_f, a_cap, a_t = problem.split(v)
    prob = system.problem
    out = []
    x, w = np.polynomial.legendre.leggauss(24)
    for region, th, a0, a1, r2_0 in (("cap", th_c, 0.0, a_cap, 0.0), ("free", th_f, a_t, prob.rim_area, 1.0)):
        a_nodes = material(region, system.xi_nodes, system.beta, a0, a1)[0]
        if region == "cap":
            to_xi = lambda a: np.sqrt(np.clip(a / a_cap, 0.0, 1.0))             # noqa: E731
            a_of = lambda xi: (a_cap * xi * xi, 2.0 * a_cap * xi)               # noqa: E731
        else:
            to_xi = lambda a: problem.free_map.inverse(np.clip((a - a_t) / (a1 - a_t), 0.0, 1.0))   # noqa: E731
            a_of = lambda xi: (a_t + (a1 - a_t) * problem.free_map.value(xi),                    # noqa: E731
                               (a1 - a_t) * problem.free_map.derivative(xi))
        xi_n = to_xi(a_nodes)
        # r^2 at the nodes: Gauss quadrature of cos(theta) a_xi / pi between consecutive nodes
        left, right = xi_n[:-1], xi_n[1:]
        pts = (0.5 * (left + right)[:, None] + 0.5 * (right - left)[:, None] * x[None, :])
        val, _ = _chebyshev_values(m, pts.ravel())
        _, ax = a_of(pts.ravel())
        inc = ((np.cos(val @ th) * ax).reshape(pts.shape) * w).sum(1) * 0.5 * (right - left) / math.pi
        r2 = r2_0 + np.concatenate([[0.0], np.cumsum(inc)])
        r = np.sqrt(np.maximum(r2, 0.0))
        val, der = _chebyshev_values(m, np.maximum(xi_n, 1e-7))
        _, ax = a_of(np.maximum(xi_n, 1e-7))
        theta = val @ th
        r_k = np.where(r > 0, r, np.sqrt(np.maximum(a_of(np.maximum(xi_n, 1e-7))[0] / math.pi, 0.0)))
        k = TWO_PI * r_k * (der @ th) / ax
        fields = system.split(u_fe)[0 if region == "cap" else 1].copy()
        fields[R], fields[THETA], fields[K] = r, theta, k
        out.append(fields.ravel())
    return np.concatenate(out + [[a_cap, a_t, u_fe[-1]]])


def _fe_lagrangian(system, u_fe, w):
    """E - P_c (V - V0) of the FE vector ``w`` (E by fe.bending_solve.energies; units Pp Rp^3)."""
    e, _ = bs.energies(system, w)
    volume_row = system.residual(w)[0][-1]
    return e - u_fe[-1] * volume_row


def _lowest(problem, hess, jac, count):
    values, vectors = ritz.reduced_spectrum(hess, problem.second_variation_rows(jac), problem.metric())
    return values[:count], vectors[:, :count]


@pytest.mark.slow
def test_negative_direction_lowers_the_fe_energy_and_stable_directions_do_not(fold_pair):
    for (_, _, (system, u_fe, eq), an) in fold_pair:
        problem, u, lam, hess, jac = _ritz_state(eq, 64)
        values, vectors = _lowest(problem, hess, jac, 3)
        # E on 4 times the equilibrium's elements: on its own mesh the P2 interpolant of a Ritz mode
        # (which has structure near the Ritz end nodes) gives the quadratic term 4 % off; 2 and 4 times
        # finer 1.5 % and 0.3 % (the error of the FE quadrature of the perturbed shape, not of the
        # second variation: the Ritz energy along the same curves matches it to 2e-4)
        fine = BendingSystem(system.problem, system.order, 4 * system.elements, system.beta, system.kappa)
        u_fine = bs.transfer(system, u_fe, fine)
        base = _fe_lagrangian(fine, u_fine, _fe_vector(problem, fine, u_fine, _restore(problem, u)))
        rng = np.random.default_rng(5)
        probes = [vectors[:, i] for i in range(3)] + [vectors @ rng.standard_normal(3)]
        for i, direction in enumerate(probes):
            direction = direction / math.sqrt(direction @ problem.metric() @ direction)
            curvature = direction @ hess @ direction           # the reduced Hessian's quadratic form
            changes = []
            for eps in EPS:
                moved = _restore(problem, u + eps * direction)
                changes.append(_fe_lagrangian(fine, u_fine, _fe_vector(problem, fine, u_fine, moved)) - base)
            # E(eps) - E(0) = q eps^2 + c eps^3 + ...: q from the two steps (the cubic term removed)
            # is half the reduced Hessian's quadratic form (the second variation)
            quadratic = (8.0 * changes[1] - changes[0]) / (4.0 * EPS[1] ** 2)
            # observed within 0.3 %
            scale = 0.5 * np.max(np.abs(values))
            assert quadratic == pytest.approx(0.5 * curvature, rel=0.01, abs=0.005 * scale), (an.stability.index, i,
                                                                                              changes)
            if an.stability.index == 0:
                assert min(changes) > 0
            elif i == 0:
                assert values[0] < 0 and max(changes) < 0          # the negative direction lowers E


@pytest.mark.slow
def test_reduced_eigenvalues_converge_in_degree_and_mesh(fold_pair):
    problem = fold_pair[0][2][2].problem
    for (eq0, _, (_, _, eq), _) in fold_pair:
        spectra = []
        for degree in (64, 96):
            p, _, _, hess, jac = _ritz_state(eq, degree)
            spectra.append(_lowest(p, hess, jac, 3)[0])
        # a coarser FE equilibrium of the same family (accuracy 1e-4 against 1e-6)
        coarse = _continued(problem, eq0, accuracy=1e-4)[2]
        assert coarse.info["elements"] < eq.info["elements"]
        p, _, _, hess, jac = _ritz_state(coarse, 64)
        spectra.append(_lowest(p, hess, jac, 3)[0])
        assert np.allclose(spectra[0], spectra[1], rtol=1e-3), spectra      # observed 1e-5
        assert np.allclose(spectra[0], spectra[2], rtol=1e-3), spectra


def test_without_the_wall_rows_the_null_directions_are_the_slides():
    problem = Scene.default().replace(bending_modulus=2e-19).problem()
    eq = solve(Scene.default().replace(bending_modulus=2e-19), method="fe", analyse=False).primary
    p, u, lam, hess, jac = _ritz_state(eq, 64)
    values, vectors = ritz.reduced_spectrum(hess, jac, p.metric())
    assert abs(values[0]) < 1e-5 and abs(values[1]) < 1e-5 and values[2] > 1e-3      # observed 1e-6, 0.1
    # the slides: a junction moves by da along the unchanged surface, theta(a) kept: at fixed xi,
    # d theta = theta_a (d a at fixed xi), theta_a = theta_xi / a_xi
    m = p.basis.m
    th_c, th_f, a_cap, a_t = p.split(u)
    xi = p.basis.nodes
    _, der = _chebyshev_values(m, xi)
    cap = np.zeros(u.size)
    cap[:m + 1] = (der @ th_c) / (2.0 * a_cap * xi) * xi * xi
    cap[-2] = 1.0
    free = np.zeros(u.size)
    g, gx = p.free_map.value(xi), p.free_map.derivative(xi)
    free[m + 1:2 * m + 2] = (der @ th_f) / ((problem.rim_area - a_t) * gx) * (1.0 - g)
    free[-1] = 1.0
    null = vectors[:, :2]
    metric = p.metric()
    for slide in (cap, free):
        coef = np.linalg.solve(null.T @ metric @ null, null.T @ metric @ slide)
        rest = slide - null @ coef
        assert math.sqrt(rest @ metric @ rest / (slide @ metric @ slide)) < 1e-2


@pytest.mark.slow
def test_solve_reports_stability_with_bending_and_picks_the_stable_primary():
    scene = Scene.default().replace(shear_modulus=0.0, contact_diameter=DC, bending_modulus=KAPPA)
    result = solve(scene, method="fe")
    assert len(result.solutions) == 2
    primary = result.primary
    assert primary.stability is not None and primary.stability.stable is True
    assert result.primary_rule.startswith("stable")
    other = result.solutions[1]
    assert other.stability.index == 1 and other.energy > primary.energy
    assert not any("stability not established" in w for e in result.solutions for w in e.info.warnings)
    d = primary.to_dict()
    assert d["stable"] is True and d["stability_index"] == 0


@pytest.mark.parametrize("shear", [True, False], ids=["shear", "fluid"])
def test_fe_and_collocation_equilibria_give_the_same_stability(shear):
    """The Ritz analysis of two methods' equilibria of one scene (FE and bvp share no code): the
    same index and smallest eigenvalue (observed 1e-6 relative on the red cell at 2e-19 J)."""
    scene = Scene.default().replace(bending_modulus=2e-19, **({} if shear else {"shear_modulus": 0.0}))
    a = solve(scene, "fe").primary.stability
    b = solve(scene, "bvp").primary.stability
    assert a.index == b.index == 0 and a.stable and b.stable
    assert a.smallest == pytest.approx(b.smallest, rel=1e-4)
