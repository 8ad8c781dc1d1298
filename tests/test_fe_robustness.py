"""femcapsule.fe on the hard cases of the stability matrix: thin necks (graded map), the a
posteriori error estimate and automatic refinement, the hard end P_c -> -1 and the fold of the
pressure-less family.

References: the exact fluid solution (femcapsule.cmc, ~1e-13) at mu = 0; the independent shooting
solver (femcapsule.shooting, tol 1e-11: ~1e-10) at mu > 0.
"""

import dataclasses

import numpy as np
import pytest

from femcapsule import cmc, fe, shooting, studies
from femcapsule.fe import continuation, estimate
from femcapsule.errors import InfeasibleGeometry
from femcapsule.result import FREE
from femcapsule.scene import Scene

DEFAULT = Scene.default().problem()   # red cell, mu = 0.48


def scalars(e):
    """P_c, L, theta_c, rim tension."""
    return np.array([e.internal_pressure_ratio, e.length, e.contact_angle, e.rim_tension])


def rel_error(e, ref):
    """Max relative difference (P_c = 0 exactly in both for the pressure-less variant: 0)."""
    return float(np.max(np.abs(scalars(e) - scalars(ref)) / np.maximum(np.abs(scalars(ref)), 1e-12)))


def thin_neck(fraction_of_rp):
    """Contact diameter = fraction * Rp, volume at 90 % of its feasible range (the stability
    matrix's 'thin neck'): the free region narrows to r ~ rc = fraction / 2."""
    scene = Scene.default().replace(contact_diameter=fraction_of_rp * Scene.default().pipette_radius)
    return scene.replace(volume=studies._feasible_volume(scene, 0.9)).problem()


@pytest.fixture(scope="module", params=[0.1, 0.05], ids=["Dc=0.1Rp", "Dc=0.05Rp"])
def neck(request):
    return thin_neck(request.param)


def test_thin_neck_fluid_limit_matches_cmc(neck):
    """mu = 0: the graded map with the default accuracy target reproduces cmc to 1e-6 (observed
    ~1e-7), where the uniform map with 64 elements is off by more than 1 %."""
    fluid = dataclasses.replace(neck, mu=0.0)
    exact = cmc.solve(fluid)[0]
    e = fe.solve(fluid)[0]
    assert e.info["mesh"] == "graded" and e.info["grading_ratio"] > 10
    assert rel_error(e, exact) <= 1e-6
    assert e.info["error_estimate"] <= 1e-6 and e.info["warnings"] == []
    uniform = fe.solve(fluid, mesh="uniform", accuracy=None)[0]
    assert rel_error(uniform, exact) > 1e-2


def test_thin_neck_with_shear_matches_shooting(neck):
    """mu = 0.48: FE (graded, accuracy 1e-6) against the independent shooting solver: <= 1e-6."""
    reference = shooting.solve(neck, tol=1e-11)[0]
    e = fe.solve(neck)[0]
    assert rel_error(e, reference) <= 1e-6
    assert e.info["error_estimate"] <= 1e-6


def test_graded_map_is_smooth_monotone_and_keeps_the_order():
    """The map is monotone with g(0) = 0, g(1) = 1, its inverse is exact to 1e-13, and P2 on it
    converges at order 4 (3.7-4.3) against cmc on the thin neck."""
    fluid = dataclasses.replace(thin_neck(0.1), mu=0.0)
    exact = cmc.solve(fluid)[0]
    gmap = fe.graded_map_for(exact)
    xi = np.linspace(0, 1, 1001)
    g, gx = gmap(xi)
    assert g[0] == 0.0 and g[-1] == 1.0 and np.all(np.diff(g) > 0) and np.all(gx > 0)
    assert np.max(np.abs(gmap.inverse(g) - xi)) <= 1e-13
    errs = [rel_error(fe.solve(fluid, elements=n, accuracy=None)[0], exact) for n in (32, 64, 128)]
    rates = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all((rates > 3.7) & (rates < 4.3)), rates


@pytest.mark.parametrize("case", ["red cell", "thin neck mu=0", "thin neck"])
def test_error_estimate_bounds_the_true_error(case):
    """info["error_estimate"] (Richardson from N/2) is within a factor 3 of the true max relative
    error, on fixed meshes (accuracy=None) where the error is well above the reference's."""
    if case == "red cell":
        problem, reference, meshes = DEFAULT, shooting.solve(DEFAULT, tol=1e-11)[0], (8, 16)
    elif case == "thin neck mu=0":
        problem = dataclasses.replace(thin_neck(0.1), mu=0.0)
        reference, meshes = cmc.solve(problem)[0], (16, 32, 64)
    else:
        problem = thin_neck(0.1)
        reference, meshes = shooting.solve(problem, tol=1e-11)[0], (16, 32)
    for n in meshes:
        e = fe.solve(problem, elements=n, accuracy=None)[0]
        true, est = rel_error(e, reference), e.info["error_estimate"]
        assert true > 1e-8  # well above the reference's error
        assert true / 3 <= est <= 3 * true, (n, true, est)
        assert set(e.info["error_estimates"]) == {"internal_pressure_ratio", "length", "contact_angle", "rim_tension"}


@pytest.mark.parametrize("elements,accuracy", [(16, None), (32, None), (64, None), (32, 1e-6)])
def test_fused_estimate_equals_a_separate_half_mesh_solve(elements, accuracy):
    """On short paths the coarse continuation runs on half the mesh and its end is the error
    estimate's comparison solution. The estimate equals the one from an independent re-solve on
    that half mesh (the solution interpolated down, Newton to 1e-12) within the algebraic error
    the comparison solve is allowed: 1e-9 absolute on a fixed mesh (comparison Newton to 1e-9),
    accuracy / 15 with an accuracy target (comparison Newton to the accuracy: its error enters
    the estimate divided by 2^4 - 1). The fine solution equals the one guarded by the P2/8 coarse
    continuation (used otherwise) to 1e-10."""
    e = fe.solve(DEFAULT, elements=elements, accuracy=accuracy)[0]
    assert e.info["elements"] == elements       # no refinement: the estimate is of this mesh
    stages = {h["stage"] for h in e.info["history"]}
    assert f"coarse P2/{elements // 2}, mu={DEFAULT.mu:.6g}" in stages
    # no separate estimate solve: at most one polishing Newton step of the coarse end (when the
    # estimate asks for a tighter residual than the continuation's corrector reached)
    assert len([h for h in e.info["history"] if h["stage"].startswith("error estimate")]) <= 2
    system = fe.System(DEFAULT, fe.discretization(2, elements), "free", DEFAULT.mu, free_map=e.info["free_map"])
    state = fe.state_from_equilibrium(e, system.disc, DEFAULT)
    state, _, _ = fe.newton(system, state, tol=1e-12, max_iterations=10, history=[], stage="fine")
    half, half_state, _ = estimate.resolve(system, state, fe.discretization(2, elements // 2), tol=1e-12, history=[],
                                           label="half")
    estimates = fe.richardson_estimate(estimate.solution_quantities(system, state),
                                       estimate.solution_quantities(half, half_state), 2.0, 2)
    allowed = 1e-9 if accuracy is None else accuracy / 15
    for name, value in estimates.items():
        assert abs(e.info["error_estimates"][name] - value) <= allowed, (name, value, e.info["error_estimates"][name])
    # the guard on the P2/8 mesh leads to the same fine solution
    fused_max = continuation.FUSED_MAX_ELEMENTS
    try:
        continuation.FUSED_MAX_ELEMENTS = 0
        plain = fe.solve(DEFAULT, elements=elements, accuracy=accuracy)[0]
    finally:
        continuation.FUSED_MAX_ELEMENTS = fused_max
    assert any(s.startswith("coarse P2/8,") for s in {h["stage"] for h in plain.info["history"]}) or elements == 16
    for name in ("internal_pressure_ratio", "length", "contact_angle", "rim_tension"):
        assert getattr(plain, name) == pytest.approx(getattr(e, name), rel=1e-10), name


def test_refinement_reaches_the_accuracy_or_warns():
    """From 8 elements the default target 1e-6 is reached by refinement (true error <= 1e-6 against
    shooting); with a cap below what is needed, the result carries an honest warning."""
    reference = shooting.solve(DEFAULT, tol=1e-11)[0]
    e = fe.solve(DEFAULT, elements=8)[0]
    assert e.info["elements"] > 8 and e.info["refinements"][0] == 8
    assert e.info["error_estimate"] <= 1e-6 and rel_error(e, reference) <= 1e-6
    assert e.info["warnings"] == []
    capped = fe.solve(DEFAULT, elements=8, accuracy=1e-12, max_elements=32)[0]
    assert capped.info["elements"] == 32
    assert len(capped.info["warnings"]) == 1 and "exceeds the target accuracy" in capped.info["warnings"][0]
    with pytest.raises(ValueError):
        fe.solve(DEFAULT, accuracy=0.0)
    with pytest.raises(ValueError):
        fe.solve(DEFAULT, mesh="adaptive")


def test_pipette_tension_vanishes_is_infeasible():
    """Strong shear (P_bar = 0.05, mu = 40): the family from the fluid solution ends where P_c -> -1
    (near mu ~ 3.1 on the red cell): InfeasibleGeometry naming it, with the end mu* between a
    converged FE equilibrium (P_c > -1) and the target; at mu = 2.0 (P_c ~ -0.56) FE agrees with shooting."""
    with pytest.raises(InfeasibleGeometry, match=r"tension in the pipette vanishes \(Pc/Pp -> -1") as info:
        fe.solve(dataclasses.replace(DEFAULT, mu=40.0))
    mu_star = info.value.family_end.at
    near = fe.solve(dataclasses.replace(DEFAULT, mu=3.0))[0]
    assert -1.0 < near.internal_pressure_ratio < -0.99
    assert 3.0 < mu_star < 3.5
    moderate = dataclasses.replace(DEFAULT, mu=2.0)
    e, s = fe.solve(moderate)[0], shooting.solve(moderate, tol=1e-11)[0]
    assert rel_error(e, s) <= 1e-6 and e.internal_pressure_ratio < -0.5


def test_pressureless_needs_enough_shear():
    """Pressure-less (P_c = 0, volume free) on the red cell exists only above mu ~ 1.1 (as the
    shooting solver also finds): mu = 1.2 agrees with shooting to 1e-6 (this start used to land on
    an unsealed equilibrium and be reported as 'cannot seal'); mu = 1.0 and 0.48 are plain
    InfeasibleGeometry (the family turns back / loses its seal), not NotConverged."""
    p = dataclasses.replace(DEFAULT, pressureless=True)
    ok = dataclasses.replace(p, mu=1.2)
    assert rel_error(fe.solve(ok)[0], shooting.solve(ok, tol=1e-11)[0]) <= 1e-6
    with pytest.raises(InfeasibleGeometry, match="pressure-less family from the fluid solution turns back"):
        fe.solve(dataclasses.replace(p, mu=1.0))
    with pytest.raises(InfeasibleGeometry, match="pressure-less family"):
        fe.solve(dataclasses.replace(p, mu=0.48))


def test_direct_start_stays_on_the_family_from_the_fluid_solution():
    """Contact diameter 0.999 * 2 Rp at mu = 0.48 (stability matrix case 'Dc=1.998Rp'): a Newton
    jump from the fluid solution (P_c = 1.004) straight to mu = 0.48 lands on another family
    (P_c ~ 1.51); the reported equilibrium must be the one continued in mu (P_c ~ 0.78), as found
    by the independent shooting solver (tol 1e-11): agreement <= 1e-6 on P_c, L, theta_c, tau_c,
    and the same as FE continued by hand through mu = 0.05 ... 0.4 (<= 1e-9)."""
    base = Scene.default()
    case = next(c for c in studies.stability_cases(base) if c.name == "Dc=1.998Rp")
    problem = studies._case_scene(base, case).problem()
    reference = shooting.solve(problem, tol=1e-11)[0]
    e = fe.solve(problem)[0]
    assert rel_error(e, reference) <= 1e-6
    assert abs(e.internal_pressure_ratio - cmc.solve(dataclasses.replace(problem, mu=0.0))[0].internal_pressure_ratio) < 0.3
    by_hand = fe.solve(dataclasses.replace(problem, mu=0.05))[0]
    for mu in (0.1, 0.2, 0.3, 0.4, problem.mu):
        by_hand = fe.solve(dataclasses.replace(problem, mu=mu), initial=by_hand)[0]
    assert rel_error(e, by_hand) <= 1e-9


def narrow_neck_case():
    """The stability matrix's Dc = 0.05 Rp (volume mid-range): two equilibria, one of them
    (P_c ~ 199) through a neck of radius ~0.005 just before the rim."""
    base = Scene.default()
    case = next(c for c in studies.stability_cases(base) if c.name == "Dc=0.05Rp")
    return studies._case_scene(base, case).problem()


def test_narrow_neck_start_gets_a_graded_map():
    """The cause of the rejected narrow-neck equilibrium: the fluid start's profile (uniform in arc
    length) has 8 samples across the neck that the map gives half of its elements; fitted from
    them the log-density oscillates and the map is refused (ValueError), so the start fell back to
    the uniform map, which puts ~1 of 4096 elements in the neck. Resampled along the arc length
    (maps._resampled) the map is built: monotone, exact inverse (1e-13), grading ratio > 1000, and
    about half of the elements where r < 0.05."""
    fluid = dataclasses.replace(narrow_neck_case(), mu=0.0)
    start = cmc.solve(fluid)[0]
    free = start.profile.select(FREE)
    assert free.r.min() < 0.006 and np.sum(free.r < 0.05) <= 10
    with pytest.raises(ValueError):
        fe.GradedMap.from_profile((free.a - free.a[0]) / (free.a[-1] - free.a[0]), free.r)
    gmap = fe.graded_map_for(start)
    assert isinstance(gmap, fe.GradedMap) and gmap.ratio > 1000
    xi = np.linspace(0, 1, 2001)
    g, gx = gmap(xi)
    assert g[0] == 0.0 and g[-1] == 1.0 and np.all(np.diff(g) > 0) and np.all(gx > 0)
    assert np.max(np.abs(gmap.inverse(g) - xi)) <= 1e-13
    # the fraction of xi (of elements) given to the part of the region where the start is narrow
    u = (free.a - free.a[0]) / (free.a[-1] - free.a[0])
    narrow_from = u[np.argmax(free.r < 0.05)]
    assert 0.3 < 1.0 - gmap.inverse(narrow_from) < 0.7


def test_narrow_neck_equilibrium_matches_shooting_and_cmc():
    """Dc = 0.05 Rp: FE (defaults: P2, accuracy 1e-6) returns both equilibria, each matching one of
    the independent shooting solver's (tol 1e-10) to 1e-6 (observed 5.9e-8 on the narrow neck,
    4.3e-7 on the other) with estimates <= 1e-6; at mu = 0 the narrow neck against the exact fluid
    solution: P2 converges at order 4 (3.7-4.3) and P3 reaches 1e-8 at 128 elements (observed
    4.0e-9; P2 needs 1024 for 3.2e-9)."""
    problem = narrow_neck_case()
    found = fe.solve(problem)
    reference = shooting.solve(problem, tol=1e-10)
    assert len(found) == 2 and len(reference) == 2
    for e in found:
        ref = min(reference, key=lambda s: rel_error(e, s))
        assert rel_error(e, ref) <= 1e-6 and e.info["error_estimate"] <= 1e-6 and e.info["warnings"] == []
    neck = max(found, key=lambda e: e.internal_pressure_ratio)
    assert 190 < neck.internal_pressure_ratio < 210 and neck.info["mesh"] == "graded"
    assert neck.profile.select(FREE).r.min() < 0.01
    fluid = dataclasses.replace(problem, mu=0.0)
    exact = max(cmc.solve(fluid), key=lambda e: e.internal_pressure_ratio)

    def neck_error(order, n):
        out = fe.solve(fluid, order=order, elements=n, accuracy=None)
        return min(rel_error(e, exact) for e in out)

    errs = [neck_error(2, n) for n in (64, 128, 256)]
    rates = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all((rates > 3.7) & (rates < 4.3)), rates
    assert neck_error(3, 128) <= 1e-8
