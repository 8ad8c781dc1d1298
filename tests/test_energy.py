"""femcapsule.energy and femcapsule.ritz: the energy E, the energy release rate G and stability.

References: the Young-Dupre identity G = tau_c (1 - cos theta_c) (exact without bending, fluid and
with shear: docs/model.md), a finite difference of E along a family of exact fluid equilibria,
the volume multiplier of the Ritz problem against each method's P_c, finite differences of the
Ritz gradients, and the fold structure of the fluid family (stability changes at the fold only).
"""

import math
from dataclasses import replace

import numpy as np
import pytest

from femcapsule import Scene, cmc, energy, ritz, solve
from femcapsule.result import FREE

FLUID = Scene.default().replace(shear_modulus=0.0)      # A 135, V 130, Rp 2.5, Dp 6 (the cell of docs/model.md)
SHEAR = Scene.default()                                 # mu 6e-3 mN/m, P_bar = 4.17
FOLD_DC = 1.457                                         # the fluid family's fold in Dc (um), bracketed below


def _ritz(eq, degree=24):
    free = eq.profile.select(FREE)
    return ritz.RitzProblem(eq, degree, ritz.FreeMap(free.s - free.s[0], free.r))


@pytest.mark.parametrize("scene", [FLUID, SHEAR, SHEAR.replace(solver={"cap": "hemisphere"})],
                         ids=["fluid", "shear", "hemisphere cap"])
def test_ritz_gradients_match_finite_differences(scene):
    """Analytic gradients of E and of every constraint against central differences (step 1e-6:
    truncation ~1e-12, rounding ~1e-10 relative to the O(1) values)."""
    eq = solve(scene.replace(contact_diameter=2.0)).primary
    problem = _ritz(eq)
    u = ritz.initial_state(eq, problem)
    _, _, g, jac = problem.evaluate(u[None])
    step = 1e-6
    shifts = np.concatenate([u + step * np.eye(u.size), u - step * np.eye(u.size)])
    e, c, _, _ = problem.evaluate(shifts, gradient=False)
    n = u.size
    fd_g = (e[:n] - e[n:]) / (2 * step)
    fd_jac = ((c[:n] - c[n:]) / (2 * step)).T
    assert np.max(np.abs(fd_g - g[0])) <= 1e-7 * max(1.0, np.max(np.abs(g[0])))
    assert np.max(np.abs(fd_jac - jac[0])) <= 1e-7 * max(1.0, np.max(np.abs(jac[0])))


def _lagrangian_values(problem, u, lam):
    e, c, _, _ = problem.evaluate(u, gradient=False)
    return e + c @ lam


@pytest.mark.parametrize("case", ["fluid", "shear", "hemisphere cap", "bending"])
def test_batched_lagrangian_hessian_is_the_per_unknown_difference_and_the_second_difference(case):
    """RitzProblem.lagrangian_hessian (one weighted adjoint pass, cap and free unknowns perturbed in
    pairs) against (a) the central difference of the per-output gradients of ``evaluate`` with each
    unknown perturbed alone (the same quotients up to the order of the sums: rounding amplified by
    1 / FD_STEP, observed <= 5e-10 relative to the largest entry) and (b) the second difference of
    the Lagrangian's values along random unit directions (no gradient code; step 1e-3: truncation
    ~1e-7, rounding ~1e-9 relative; observed <= 4e-7, the hemisphere cap). With bending the
    gradient is also checked against central differences of the values (1e-7 as above; observed
    1.5e-9)."""
    if case == "bending":
        eq = solve(SHEAR.replace(bending_modulus=2e-19), method="fe", analyse=False).primary
        problem = energy._ritz(eq, energy.BENDING_DEGREES[0])
    else:
        scene = {"fluid": FLUID, "shear": SHEAR, "hemisphere cap": SHEAR.replace(solver={"cap": "hemisphere"})}[case]
        eq = solve(scene.replace(contact_diameter=2.0)).primary
        problem = _ritz(eq)
    u = ritz.initial_state(eq, problem)
    _, _, g, jac = problem.evaluate(u[None])
    lam = np.linalg.solve(jac[0] @ jac[0].T, -(jac[0] @ g[0]))
    grad_l = g[0] + lam @ jac[0]
    assert np.max(np.abs(problem.lagrangian_gradient(u[None], lam)[0] - grad_l)) <= 1e-13 * max(
        1.0, np.max(np.abs(g[0])))
    n = u.size
    h = ritz.FD_STEP * np.maximum(1.0, np.abs(u))
    if case == "bending":
        shifts = np.concatenate([u + np.diag(h), u - np.diag(h)])
        fd = (_lagrangian_values(problem, shifts, lam)[:n] - _lagrangian_values(problem, shifts, lam)[n:]) / (2 * h)
        assert np.max(np.abs(fd - grad_l)) <= 1e-7 * max(1.0, np.max(np.abs(g[0])))
    hess = problem.lagrangian_hessian(u, lam)
    _, _, gs, js = problem.evaluate(np.concatenate([u + np.diag(h), u - np.diag(h)]))
    gl = gs + np.einsum("k,bkn->bn", lam, js)
    each = (gl[:n] - gl[n:]) / (2.0 * h[:, None])
    assert np.max(np.abs(hess - 0.5 * (each + each.T))) <= 1e-8 * np.max(np.abs(hess))
    rng = np.random.default_rng(3)
    eps = 1e-3
    for _ in range(3):
        d = rng.standard_normal(n)
        d /= np.linalg.norm(d)
        values = _lagrangian_values(problem, np.stack([u + eps * d, u, u - eps * d]), lam)
        second = (values[0] - 2.0 * values[1] + values[2]) / eps**2
        assert second == pytest.approx(d @ hess @ d, abs=1e-5 * np.max(np.abs(hess)))


@pytest.mark.parametrize("dc", [1.6, 2.0, 2.5, 3.0])
def test_release_rate_is_young_dupre_for_the_fluid_membrane(dc):
    """G = dE/dA_c equals tau_c (1 - cos theta_c) to 1e-8 on every exact fluid equilibrium
    (docs/model.md: measured to 1e-8 on an independent implementation; achieved ~1e-9)."""
    for eq in solve(FLUID.replace(contact_diameter=dc)).solutions:
        yd = energy.young_dupre(eq)
        assert energy.release_rate(eq) == pytest.approx(yd, rel=1e-8)


@pytest.mark.parametrize("pbar", [4.17, 20.0])
def test_release_rate_is_young_dupre_with_shear(pbar):
    """With shear (FE, P2, refined to 1e-9) at Dc = 3 um: G = tau_c (1 - cos theta_c) to 1e-8
    (achieved ~3e-10), and the Ritz volume multiplier equals FE's P_c to 1e-10."""
    scene = SHEAR.replace(shear_modulus=10.0 * 2.5e-3 / pbar, contact_diameter=3.0)
    eq = solve(scene, accuracy=1e-9).primary
    assert energy.release_rate(eq) == pytest.approx(energy.young_dupre(eq), rel=1e-8)
    assert energy.stability(eq).pressure_error <= 1e-10


def test_release_rate_is_the_derivative_of_the_energy_along_the_family():
    """G at Dc = 2.5 um against the central difference of E over exact fluid equilibria at
    Dc +- 1e-4 um on the same branch (difference error ~1e-8 relative)."""
    dc, delta = 2.5, 1e-4
    eq = solve(FLUID.replace(contact_diameter=dc)).primary

    def nearest(d):
        sols = solve(FLUID.replace(contact_diameter=d)).solutions
        return min(sols, key=lambda e: abs(e.internal_pressure_ratio - eq.internal_pressure_ratio))

    plus, minus = nearest(dc + delta), nearest(dc - delta)
    de = energy.energy(plus) - energy.energy(minus)
    da = plus.problem.contact_area - minus.problem.contact_area
    assert de / da == pytest.approx(energy.release_rate(eq), rel=1e-6)


def test_energy_of_the_fluid_capsule_is_the_suction_work():
    """For mu = 0 there is no elastic energy: E = -V_cap - pi (Lcyl + Z_free - h) from the exact
    solution's own scalars (hemisphere cap, closed-form unduloid) to 1e-10."""
    eq = solve(FLUID.replace(contact_diameter=2.0)).primary
    p = eq.problem
    exact = -eq.cap_volume - math.pi * (eq.cylinder_length + eq.free_length - p.contact_height)
    assert energy.energy(eq) == pytest.approx(exact, rel=1e-10)


def test_pressure_multiplier_equals_the_methods_pressure():
    """The Ritz equilibrium's volume multiplier is -P_c: exact fluid solution (1e-9) and FE (1e-6)."""
    for scene, tol in ((FLUID, 1e-9), (SHEAR, 1e-6)):
        for eq in solve(scene.replace(contact_diameter=2.0)).solutions:
            assert energy.stability(eq).pressure_error <= tol


def _fluid_pair(dc):
    """The two equilibria of branch 1 near the fold: (continued family, other side of the fold)."""
    sols = sorted((e for e in solve(FLUID.replace(contact_diameter=dc)).solutions if e.info.branch == 1),
                  key=lambda e: e.internal_pressure_ratio)
    assert len(sols) == 2
    return sols


def test_fluid_fold_bounds_the_stable_family():
    """Branch 1 has two equilibria for Dc above the fold (1.457 um) and none below: the lower P_c
    one is stable, the other unstable (index 1), from 1.7 um down to 1e-3 um of the fold; the
    stable one has the lower energy."""
    for dc in (1.7, 1.6, 1.5, 1.46, FOLD_DC + 1e-3):
        low, high = _fluid_pair(dc)
        s_low, s_high = energy.stability(low), energy.stability(high)
        assert s_low.stable is True and s_low.index == 0
        assert s_high.stable is False and s_high.index == 1
        assert energy.energy(low) < energy.energy(high)
    with pytest.raises(Exception):
        _fluid_pair(FOLD_DC - 1e-3)


def test_high_tension_end_is_stable():
    """The contact nearest 2 Rp (highest tension at the rim of the red cell family) is stable."""
    eq = solve(FLUID.replace(contact_diameter=3.5)).primary
    assert energy.stability(eq).stable is True


def test_analysis_runs_blas_on_one_thread_and_restores_it(monkeypatch):
    """energy.analyse limits BLAS to one thread while it runs (energy.one_blas_thread: its small
    matrices only pay for more) and restores the previous count afterwards."""
    threadpoolctl = pytest.importorskip("threadpoolctl", reason="threadpoolctl (a dependency) is not installed")

    def blas_threads():
        return [i["num_threads"] for i in threadpoolctl.threadpool_info() if i["user_api"] == "blas"]

    eq = solve(FLUID.replace(contact_diameter=2.0), analyse=False).primary
    before, seen = blas_threads(), []
    spectrum = ritz.reduced_spectrum

    def recording(*args, **kwargs):
        seen.append(blas_threads())
        return spectrum(*args, **kwargs)

    monkeypatch.setattr(ritz, "reduced_spectrum", recording)
    assert energy.analyse(eq).stability.stable
    assert seen and all(counts and set(counts) == {1} for counts in seen)
    assert blas_threads() == before
