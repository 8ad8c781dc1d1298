"""Stability changes at the folds of bending families (issue 16; docs/model.md section 13, "With
bending", "At the folds of bending families").

The bending family is followed through its fold by pseudo-arclength (fe/bending_paths.py); its
points are refined (bending_paths.polish) and analysed by the bending Ritz problem
(energy.analyse), a discretisation independent of the FE. Checked against what neither computes
alone:

- the red cell, fluid, kappa = 2e-20 J (a generic fold, moved from 1.4574 um without bending to
  1.41337 um): the family comes back to Dc = 1.46 um on the other branch, whose equilibrium is the
  direct bending solve's second solution there (kappa continuation from the other branch without
  bending); the index is 0 on one side of the fold and 1 on the other, the reduced eigenvalue
  that changes sign (followed by its eigenvector) falls linearly in arclength to zero where the FE
  family turns; the stable branch has the lower energy, the gaps in E and G between the branches
  grow like delta^(3/2) and delta^(1/2) (delta the distance from the fold): a quadratic fold;
  likewise the index changes by one at every fold of the fluid red cell at 2e-19 J and of the red
  cell with shear at 2e-20 J (two folds);
- the Fig. 1 cell, kappa = 2e-20 J (its fold at 4.2449 um): not a generic fold -- the FE tangent
  at the fold is the slide of the membrane through the pipette mouth (only a_t moves), which
  solves the linearised equations where the exit's curvature gradient (and its shear resultant Q)
  vanishes, as k_m(exit) does at this fold without bending; no eigenvalue changes sign (index 0 on
  both branches), and the gaps grow like delta^(5/2) (E) and delta^(3/2) (G).
"""

import math
from pathlib import Path

import numpy as np
import pytest

from femcapsule import Scene, energy, ritz, solve
from femcapsule.fe import bending_paths as bp
from femcapsule.fe.bending import K, Q, material
from femcapsule.parameters import parameter

KAPPA = 2e-20                                  # J
RED = Scene.default().replace(shear_modulus=0.0, contact_diameter=1.46, bending_modulus=KAPPA)
RED_TARGETS = (1.4174, 1.4294)                  # um: about 4e-3 and 1.6e-2 beyond the fold (1.41337 um)
FIG1 = Scene.from_toml(Path(__file__).resolve().parent.parent / "examples" / "fig1_cell.toml")
FIG1_FOLD = 4.2449                              # um at 2e-20 J (tests/test_bending_maps.py)
FIG1_DELTAS = (2.5e-3, 1e-2, 4e-2)              # um beyond it


def _spectrum(eq, degree=64):
    """(eigenvalues ascending, eigenvectors, metric) of the reduced second variation of the polished
    bending Ritz equilibrium of ``eq``, in the degree-independent metric (ritz.RitzProblem.metric)."""
    problem = energy._ritz(eq, degree)
    u, lam, _, residual = ritz.polish(problem, ritz.initial_state(eq, problem), iterations=12)
    assert residual <= problem.stationarity_tol
    _, _, _, jac = problem.evaluate(u[None])
    metric = problem.metric()
    values, vectors = ritz.reduced_spectrum(problem.lagrangian_hessian(u, lam), problem.second_variation_rows(jac[0]),
                                            metric)
    return values, vectors, metric


def _exit(point):
    """(Q, dk_m/da) at the free region's start (where the membrane leaves the wall) of a family point."""
    system, u = point.data
    _, free, _, a_t, _ = system.split(u)
    _, der = system.evaluate_at(free, np.array([0.0]))
    _, a_xi = material("free", np.array([0.0]), system.beta, a_t, system.problem.rim_area)
    return float(free[Q, 0]), float(der[K, 0] / a_xi[0])


def _gap_exponent(deltas, gaps):
    """The exponents p of gap ~ delta^p between consecutive deltas."""
    return [math.log(gaps[i + 1] / gaps[i]) / math.log(deltas[i + 1] / deltas[i]) for i in range(len(gaps) - 1)]


# ---- the red cell's generic fold -----------------------------------------------------------------

@pytest.fixture(scope="module")
def red():
    """The red cell's bending family from its stable equilibrium at 1.46 um through the fold and back
    to 1.461 um, the direct solve at 1.46 um, and the analysed points: the targets on both branches
    and the two family points nearest the fold (0.01 to 0.06 in arclength)."""
    direct = solve(RED, method="fe", analyse=False).solutions
    start = min(direct, key=lambda e: e.internal_pressure_ratio)
    fam = bp.follow(RED, parameter("contact.diameter"), start, (1.40, 1.461), direction=-1.0, max_step=0.04,
                    targets=list(RED_TARGETS) + [1.46])
    fold = fam.events[0].point
    chosen = [p for p in fam.outputs if p.lam in RED_TARGETS]
    chosen += [p for p in fam.points if 0.01 < abs(p.s - fold.s) < 0.06]
    analysed = []
    for p in sorted(chosen, key=lambda p: p.s):
        eq = bp.polish(fam.path, p, release=False)
        analysed.append((p, eq, energy.analyse(eq), _spectrum(eq)))
    return fam, fold, direct, analysed


@pytest.mark.slow
def test_red_cell_family_turns_at_a_fold_and_returns_on_the_other_branch_of_the_same_scene(red):
    fam, fold, direct, _ = red
    assert [e.kind for e in fam.events] == ["fold"] and fam.ends[-1].kind == "range_end"
    # the fold has moved to smaller contacts than without bending (1.4574 um, tests/test_maps.py)
    assert round(fold.lam, 4) == 1.4134
    passes = sorted((p for p in fam.outputs if p.lam == 1.46), key=lambda p: p.s)
    assert len(passes) == 2 and passes[0].s < fold.s < passes[1].s
    got = [bp.polish(fam.path, p, release=False) for p in passes]
    want = sorted(direct, key=lambda e: e.internal_pressure_ratio)
    for g, w in zip(got, want):
        # the second passage is the direct solve's other equilibrium (observed 2e-8 and 1e-9 relative)
        assert g.problem == w.problem
        assert abs(g.internal_pressure_ratio - w.internal_pressure_ratio) <= 1e-6 * w.internal_pressure_ratio
    assert got[1].internal_pressure_ratio - got[0].internal_pressure_ratio > 2.0           # 3.589 and 5.914


@pytest.mark.slow
def test_red_cell_index_is_0_before_the_fold_and_1_after_it(red):
    _, fold, _, analysed = red
    assert sum(p.s < fold.s for p, *_ in analysed) >= 3 and sum(p.s > fold.s for p, *_ in analysed) >= 3
    for p, eq, an, (values, _, _) in analysed:
        before = p.s < fold.s
        assert an.stability.index == (0 if before else 1), (p.lam, p.s - fold.s)
        assert an.stability.stable is before
        assert abs(an.stability.smallest) > 1e3 * energy.MARGINAL                 # decided
        # the inertia in the metric is the same (Sylvester); the Ritz P_c is the FE's
        assert int(np.sum(values < 0)) == an.stability.index
        assert an.stability.pressure_error < 1e-6


@pytest.mark.slow
def test_red_cell_eigenvalue_through_zero_at_the_fold(red):
    """The eigenvalue that changes sign, followed by its eigenvector from the far unstable point
    (largest metric overlap with the previous point's), is positive before the fold, negative
    after and grows in magnitude away from it; a quadratic in the arclength s fits it to 2 % of its
    largest value (observed 0.6 %) and has its zero at s_fold to 0.005 (observed 3e-4; the nearest
    points are 0.03 and 0.05 away), with the slope there negative (observed -12.0 per unit s): it
    crosses zero transversally where the FE family turns."""
    _, fold, _, analysed = red
    tracked, previous = [], None
    for p, _, _, (values, vectors, metric) in reversed(analysed):
        if previous is None:
            pick = 0                                                  # the only negative one
        else:
            overlaps = np.abs(vectors.T @ metric @ previous)
            pick = int(np.argmax(overlaps))
            assert overlaps[pick] > 0.9, overlaps[pick]               # followed without ambiguity
        previous = vectors[:, pick]
        tracked.append((p.s - fold.s, values[pick]))
    tracked.reverse()
    ds = np.array([d for d, _ in tracked])
    mu = np.array([m for _, m in tracked])
    assert np.all(np.sign(mu) == -np.sign(ds))
    for side in (ds < 0, ds > 0):
        order = np.argsort(np.abs(ds[side]))
        assert np.all(np.diff(np.abs(mu[side][order])) > 0)
    fit = np.polyfit(ds, mu, 2)
    assert np.max(np.abs(np.polyval(fit, ds) - mu)) < 0.02 * np.max(np.abs(mu))
    roots = np.roots(fit).real
    zero = roots[np.argmin(np.abs(roots))]
    assert abs(zero) < 0.005, zero
    assert np.polyval(np.polyder(fit), zero) < 0


@pytest.mark.slow
def test_red_cell_stable_branch_is_lower_in_energy_and_the_gaps_are_those_of_a_quadratic_fold(red):
    """At the same contact the stable branch has the lower E (FE quadrature; the Ritz E agrees to
    1e-7, observed 1.5e-9 relative); E_unstable - E_stable grows like delta^(3/2) and G_unstable -
    G_stable (Ritz envelope derivative) like delta^(1/2) (delta = Dc - Dc_fold): the exponents to
    0.1 (observed 1.51 and 0.52)."""
    _, fold, _, analysed = red
    by_target = {t: sorted(((p.s, eq, an) for p, eq, an, _ in analysed if p.lam == t), key=lambda x: x[0])
                 for t in RED_TARGETS}
    e_gaps, g_gaps = [], []
    for t in RED_TARGETS:
        (_, stable, an_s), (_, unstable, an_u) = by_target[t]
        assert stable.problem == unstable.problem and stable.energy < unstable.energy
        for eq, an in ((stable, an_s), (unstable, an_u)):
            assert an.energy == pytest.approx(eq.energy, abs=1e-7 * abs(eq.energy))
        assert an_u.energy - an_s.energy > 0
        e_gaps.append(unstable.energy - stable.energy)
        g_gaps.append(an_u.release_rate - an_s.release_rate)
    assert all(g > 0 for g in g_gaps)                                                     # 0.80, 1.63
    deltas = [t - fold.lam for t in RED_TARGETS]
    assert _gap_exponent(deltas, e_gaps)[0] == pytest.approx(1.5, abs=0.1)
    assert _gap_exponent(deltas, g_gaps)[0] == pytest.approx(0.5, abs=0.1)


# ---- the Fig. 1 cell: the fold of the slide through the mouth ------------------------------------

@pytest.fixture(scope="module")
def fig1():
    """The Fig. 1 cell's bending family from Dc = 4.4 um through its fold, with the polished
    equilibria at FIG1_FOLD + FIG1_DELTAS on both branches {delta: (before, after)}."""
    scene = FIG1.replace(bending_modulus=KAPPA, contact_diameter=4.4)
    start = solve(scene, method="fe", analyse=False).primary
    fam = bp.follow(scene, parameter("contact.diameter"), start, (3.5, 4.4), direction=-1.0, max_step=0.1,
                    targets=[FIG1_FOLD + d for d in FIG1_DELTAS])
    fold = fam.events[0].point
    pairs = {}
    for d in FIG1_DELTAS:
        passes = sorted((p for p in fam.outputs if p.lam == FIG1_FOLD + d), key=lambda p: p.s)
        assert len(passes) == 2 and passes[0].s < fold.s < passes[1].s, d
        pairs[d] = tuple(bp.polish(fam.path, p) for p in passes)
    return fam, fold, pairs


def test_fig1_fold_tangent_is_the_slide_through_the_mouth(fig1):
    """At the fold the family's tangent moves the exit a_t only: dP_c and da_cap below 1e-6 of da_t
    (observed 2.5e-8, 4.7e-9), where on the red cell's generic fold dP_c / da_t = 2.1. The slide
    solves the linearised equations there because the exit's curvature gradient dk_m/da and its
    shear resultant Q vanish: Q(exit) at the fold below 1e-4 of its value 0.4 in arclength away
    (observed 2e-6 relative), changing sign across the fold."""
    fam, fold, _ = fig1
    assert [e.kind for e in fam.events][:1] == ["fold"] and round(fold.lam, 4) == FIG1_FOLD
    tx = fold.tx
    assert abs(tx[-1]) < 1e-6 * abs(tx[-2]) and abs(tx[-3]) < 1e-6 * abs(tx[-2])
    q_fold, k_fold = _exit(fold)
    near = [p for p in fam.points if 0.02 < abs(p.s - fold.s) < 0.45]
    exits = [(p.s - fold.s, *_exit(p)) for p in near]
    assert any(d < 0 for d, *_ in exits) and any(d > 0 for d, *_ in exits)
    q_scale = max(abs(q) for _, q, _ in exits)
    assert abs(q_fold) < 1e-4 * q_scale
    signs = {np.sign(d): set() for d, *_ in exits}
    for d, q, k in exits:
        signs[np.sign(d)].add((np.sign(q), np.sign(k)))
    assert len(signs[-1.0]) == len(signs[1.0]) == 1 and signs[-1.0] != signs[1.0]
    assert signs[-1.0] == {(1.0, 1.0)} or signs[-1.0] == {(-1.0, -1.0)}        # Q and k_a have one sign


@pytest.mark.slow
def test_red_cell_exit_does_not_flatten_at_its_fold(red):
    """The contrast: at the generic fold the exit's Q and dk_m/da keep their sign and size (Q 0.019
    .. 0.030 along the family) and the tangent has dP_c / da_t = 2.1."""
    fam, fold, _, _ = red
    exits = [_exit(p) for p in fam.points + [fold]]
    assert all(q > 0 and k > 0 for q, k in exits)
    assert _exit(fold)[0] > 0.5 * max(q for q, _ in exits)
    assert abs(fold.tx[-1]) > abs(fold.tx[-2])


def test_fig1_gaps_between_the_branches_are_those_of_the_slide(fig1):
    """E_before - E_after grows like delta^(5/2) and G_before - G_after like delta^(3/2) (observed
    2.55, 2.63 and 1.55, 1.67): the family turns along the slide, the branches' G meet with a common
    tangent (a generic fold: 3/2 and 1/2, as on the red cell). The returning branch has the lower E
    (as without bending, docs/model.md section 13)."""
    _, _, pairs = fig1
    e_gaps = [pairs[d][0].energy - pairs[d][1].energy for d in FIG1_DELTAS]
    g_gaps = [pairs[d][0].release_rate - pairs[d][1].release_rate for d in FIG1_DELTAS]
    assert all(g > 0 for g in e_gaps) and all(g > 0 for g in g_gaps)
    for p in _gap_exponent(FIG1_DELTAS, e_gaps):
        assert 2.3 < p < 2.8, p
    for p in _gap_exponent(FIG1_DELTAS, g_gaps):
        assert 1.3 < p < 1.8, p
    for before, after in pairs.values():
        assert before.problem == after.problem and after.free_area > before.free_area + 0.5


@pytest.mark.slow
def test_fig1_no_eigenvalue_changes_sign_at_the_slide_fold(fig1):
    """Both branches at 1e-2 um beyond the fold have index 0, decided, and the same low spectrum
    (the four lowest reduced eigenvalues in the metric to 1e-3 relative; observed 5e-4): none of
    them passes through zero with the family's turn."""
    _, _, pairs = fig1
    spectra = []
    for eq in pairs[1e-2]:
        an = energy.analyse(eq)
        assert an.stability.index == 0 and an.stability.stable is True
        assert an.stability.smallest > 1e3 * energy.MARGINAL
        values = _spectrum(eq)[0][:4]
        assert np.all(values > 0)
        spectra.append(values)
    np.testing.assert_allclose(spectra[0], spectra[1], rtol=1e-3)


# ---- more generic folds: a stiffer fluid membrane, and with shear a pair of folds ----------------

@pytest.mark.slow
@pytest.mark.parametrize("shear, kappa, folds, bounds", [(0.0, 2e-19, (1.3164,), (1.25, 1.47)),
                                                          (None, 2e-20, (1.2068, 1.2072), (1.15, 1.47))])
def test_index_changes_by_one_at_each_fold(shear, kappa, folds, bounds):
    """The red cell, fluid at 2e-19 J (one fold, 1.3164 um) and with its shear modulus (6e-3 mN/m)
    at 2e-20 J (two folds 4e-4 um apart, an S of the family): the index at the family point nearest
    each fold on either side (0.02 in arclength or more from any fold) is 0 before the first fold
    and changes by one at every fold (0, 1 / 0, 1, 0), decided, with the Ritz P_c the FE's to 1e-5
    (observed 4e-6 with shear)."""
    scene = Scene.default().replace(contact_diameter=1.46, bending_modulus=kappa)
    if shear is not None:
        scene = scene.replace(shear_modulus=shear)
    start = min(solve(scene, method="fe", analyse=False).solutions, key=lambda e: e.internal_pressure_ratio)
    fam = bp.follow(scene, parameter("contact.diameter"), start, bounds, direction=-1.0, max_step=0.05)
    located = [e.point for e in fam.events if e.kind == "fold"]
    assert [round(p.lam, 4) for p in located] == list(folds)
    edges = [-math.inf] + [p.s for p in located] + [math.inf]
    indices = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        inside = [p for p in fam.points if lo + 0.02 < p.s < hi - 0.02 and p.s > edges[1] - 0.15 and p.s < edges[-2] + 0.15]
        assert inside, (lo, hi)
        # nearest the fold that bounds the interval (the first interval: its upper fold; else its lower)
        point = min(inside, key=lambda p: abs(p.s - (hi if lo == -math.inf else lo)))
        an = energy.analyse(bp.polish(fam.path, point, release=False))
        assert abs(an.stability.smallest) > 1e3 * energy.MARGINAL and an.stability.pressure_error < 1e-5
        indices.append(an.stability.index)
    assert indices == [k % 2 for k in range(len(folds) + 1)], indices
