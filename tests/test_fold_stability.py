"""Stability at the fold of the Fig. 1 cell's family (issue 15; docs/model.md, section 13).

The family in Dc of the paper's Fig. 1 cell with shear (examples/fig1_cell.toml) folds at
Dc = 4.2165 um, and the Ritz stability gives index 0 on both branches, its smallest eigenvalue
touching zero quadratically. These tests pin why, each from a quantity independent of the one it
explains:

- FE alone (no Ritz): the energy release rate G = tau_c (1 - cos theta_c) / 2 of the FE
  equilibria is stationary along the family at the fold, so the branches' G at one Dc differ like
  delta^(3/2) (delta = Dc - Dc_fold), not delta^(1/2) as at a generic fold (the red cell's fluid
  fold, same test). By the fold identity mu(s) (phi . x') = -(phi . L_x,lam) lam'(s) this is
  what makes the eigenvalue through zero touch instead of cross; the energies of the branches
  differ like delta^(5/2).
- Ritz: without the tangency at the wall exit (a point condition on theta, which the energy of a
  membrane without bending does not control) the second variation has an exact zero mode, here
  and on the fluid red cell: the slide through the mouth, which turns the exit angle by
  k_m(exit) da / (2 pi Rp). With the tangency imposed, the smallest eigenvalue is the stiffness
  the polynomial space gives that mode, falling like degree^-2.
- FE: the fold is where k_m(exit) vanishes (for three shear moduli), and the FE family's tangent
  there is the Ritz null vector: the family turns along a direction in which E does not change to
  second order, so no eigenvalue changes sign. The fluid fold, by contrast, leaves the wall curved
  and keeps a degree-independent negative eigenvalue on its unstable branch.
- The third Ritz critical point near branch A (index 1) tends to A like degree^-2: an artefact
  of the same stiffness; FE Newton started between the branches returns one of them.
"""

import numpy as np
import pytest

from femcapsule import Scene, arclength, energy, ritz, solve
from femcapsule.fe import paths
from femcapsule.parameters import parameter
from femcapsule.result import FREE

FIG1 = Scene.default().replace(area=135.0, volume=115.0, pipette_radius=2.3, sphere_diameter=6.56,
                               contact_diameter=4.4)
FLUID = Scene.default().replace(shear_modulus=0.0)
FOLD = 4.2164964                  # the Fig. 1 fold in Dc (um; tests/test_maps.py locates it to 2e-7)
DELTAS = (1.5e-3, 6e-3)           # um above the fold; the second is 4x the first
FLUID_FOLD = 1.4574               # the red cell's fluid fold (um; tests/test_maps.py, cmc.contact_folds)


@pytest.fixture(scope="module")
def fig1():
    """The Fig. 1 family through its fold (P2, 64 elements per region): the fold point and, for
    each delta, the pair (first branch, returning branch) at Dc = FOLD + delta."""
    start = solve(FIG1, analyse=False).primary
    targets = [FOLD + d for d in DELTAS]
    fam = paths.follow(FIG1, parameter("contact.diameter"), start, (4.0, 4.5), direction=-1.0, elements=64,
                       targets=targets)
    fold = next(e.point for e in fam.events if e.kind == "fold")
    pairs = {}
    for d, t in zip(DELTAS, targets):
        found = sorted((p for p in fam.outputs if abs(p.lam - t) < 1e-9), key=lambda p: p.s)
        assert len(found) == 2, d
        pairs[d] = [fam.path.equilibrium(p) for p in found]
    return fam, fold, pairs


def _ritz_state(eq, degree):
    """The polished Ritz equilibrium of ``eq``: (problem, u, multipliers, Hessian, Jacobian)."""
    free = eq.profile.select(FREE)
    problem = ritz.RitzProblem(eq, degree, ritz.FreeMap(free.s - free.s[0], free.r))
    u, lam, _, residual = ritz.polish(problem, ritz.initial_state(eq, problem), iterations=20)
    assert residual <= 1e-9
    _, _, _, jac = problem.evaluate(u[None])
    return problem, u, lam, problem.lagrangian_hessian(u, lam), jac[0]


def _spectrum(eq, degree, relax=()):
    """Reduced-Hessian eigenvalues and vectors of the Ritz equilibrium of ``eq`` in the degree-
    independent metric, with the constraints named in ``relax`` left out of the second variation."""
    problem, u, lam, hess, jac = _ritz_state(eq, degree)
    keep = [i for i, name in enumerate(problem.constraint_names) if name not in relax]
    return ritz.reduced_spectrum(hess, jac[keep], problem.metric())


def test_fold_is_located(fig1):
    _, fold, _ = fig1
    assert fold.lam == pytest.approx(FOLD, abs=2e-6)         # 64 elements: ~1e-7 from the 128-element fold


def test_fe_release_rate_is_stationary_at_the_fig1_fold(fig1):
    """FE only: |G_first - G_returning| (Young-Dupre from the FE equilibria) grows like delta^(3/2)
    between delta and 4 delta (ratio 8; a generic fold gives 2), and the branches' Ritz energies
    differ like delta^(5/2) (ratio 32), the returning branch lower. Measured ratios 8.2 and 32.6;
    the red cell's fluid fold gives 2.02 (next test)."""
    _, _, pairs = fig1
    dg = [abs(energy.young_dupre(a) - energy.young_dupre(b)) for a, b in (pairs[d] for d in DELTAS)]
    de = [energy.energy(a) - energy.energy(b) for a, b in (pairs[d] for d in DELTAS)]
    assert dg[1] / dg[0] == pytest.approx(8.0, rel=0.15)
    assert all(x > 0 for x in de)
    assert de[1] / de[0] == pytest.approx(32.0, rel=0.15)


def test_fluid_fold_is_generic_in_the_release_rate():
    """The contrast: at the red cell's fluid fold the branches' G differ like delta^(1/2)
    (ratio 2 between delta and 4 delta), and the index changes there (tests/test_energy.py)."""
    dg = []
    for d in (1e-3, 4e-3):
        sols = [e for e in solve(FLUID.replace(contact_diameter=FLUID_FOLD + d), analyse=False).solutions
                if e.info.branch == 1]
        assert len(sols) == 2
        dg.append(abs(energy.young_dupre(sols[0]) - energy.young_dupre(sols[1])))
    assert dg[1] / dg[0] == pytest.approx(2.0, rel=0.1)


def test_exit_tangency_hides_a_neutral_mode(fig1):
    """Without the wall-exit tangency the reduced Hessian has an exact zero eigenvalue (FD noise,
    <= 1e-9 of the largest; measured <= 8e-13) on both branches; with it, the smallest eigenvalue
    falls like degree^-2 (ratio 4 from 24 to 48; measured 3.9) and is positive on both branches,
    while the largest is the same at both degrees (the metric is degree-independent)."""
    _, _, pairs = fig1
    for eq in pairs[DELTAS[1]]:
        values, _ = _spectrum(eq, 24, relax=("free_tangent",))
        assert abs(values[0]) <= 1e-9 * values[-1] and values[1] > 1e-5 * values[-1]
        coarse, fine = _spectrum(eq, 24)[0], _spectrum(eq, 48)[0]
        assert coarse[0] > 0 and fine[0] > 0
        assert coarse[0] / fine[0] == pytest.approx(4.0, rel=0.15)
        assert coarse[-1] == pytest.approx(fine[-1], rel=1e-3)


def test_fig1_fold_tangent_is_the_neutral_mode(fig1):
    """The FE family's own tangent at the fold (the continuation's unit tangent, carried into the
    Ritz unknowns by interpolating the FE states fold +- 1e-4 tangent) is the null vector of the
    Ritz reduced Hessian, with the exit tangency and without it, to 1e-6 rad (measured <= 2e-8,
    the resolution of the arccos); the next eigenvalue is not small."""
    fam, fold, _ = fig1
    at = fam.path.equilibrium(fold)
    free = at.profile.select(FREE)
    problem = ritz.RitzProblem(at, 24, ritz.FreeMap(free.s - free.s[0], free.r))
    moved = []
    for sign in (1.0, -1.0):
        x = fold.x + sign * 1e-4 * fold.tx
        moved.append(ritz.initial_state(fam.path.equilibrium(arclength.Point(x, fold.lam, None, 0.0, 0.0)), problem))
    tangent = moved[0] - moved[1]
    tangent /= np.linalg.norm(tangent)
    u, lam, _, residual = ritz.polish(problem, ritz.initial_state(at, problem), iterations=20)
    assert residual <= 1e-9
    _, _, _, jac = problem.evaluate(u[None])
    hess = problem.lagrangian_hessian(u, lam)
    for relax in ((), ("free_tangent",)):
        keep = [i for i, name in enumerate(problem.constraint_names) if name not in relax]
        values, vectors = ritz.reduced_spectrum(hess, jac[0][keep])      # Euclidean: the angle
        assert abs(values[0]) <= 1e-9 * values[-1] and values[1] > 1e-5 * values[-1]
        assert np.arccos(min(1.0, abs(vectors[:, 0] @ tangent))) <= 1e-6


def test_index_is_zero_on_both_branches_and_degree_independent(fig1):
    """energy.analyse: index 0 on both branches at both deltas; the relaxed problem (no exit
    tangency) has no negative eigenvalue either, at degree 24 and 48."""
    _, _, pairs = fig1
    for d in DELTAS:
        for eq in pairs[d]:
            assert energy.stability(eq).index == 0
    for eq in pairs[DELTAS[1]]:
        for degree in (24, 48):
            values, _ = _spectrum(eq, degree, relax=("free_tangent",))
            assert np.sum(values < -1e-9 * values[-1]) == 0


def test_fluid_unstable_branch_keeps_its_negative_eigenvalue():
    """The contrast: on the fluid fold's unstable branch (Dc = 1.46 um) the negative eigenvalue
    (degree-independent metric) is -0.8873 without the exit tangency at degree 24 and 48 (1e-6),
    and with it at degree 48 within 1 % of that (measured 0.6 %): the fold mode there is not the
    neutral one, and the tangency changes it only by the stiffness that vanishes with the degree.
    Without the tangency the slide is the next eigenvalue, zero here too."""
    sols = sorted((e for e in solve(FLUID.replace(contact_diameter=1.46), analyse=False).solutions
                   if e.info.branch == 1), key=lambda e: e.internal_pressure_ratio)
    unstable = sols[1]
    relaxed = [_spectrum(unstable, degree, ("free_tangent",))[0] for degree in (24, 48)]
    imposed = _spectrum(unstable, 48)[0]
    assert relaxed[0][0] < 0 and imposed[0] < 0 < imposed[1]
    assert abs(relaxed[0][1]) <= 1e-9 * relaxed[0][-1] < relaxed[0][2]      # the slide (measured 4e-11)
    assert relaxed[1][0] == pytest.approx(relaxed[0][0], rel=1e-6)
    assert imposed[0] == pytest.approx(relaxed[1][0], rel=1e-2)


def test_third_ritz_critical_point_is_an_artefact(fig1):
    """At Dc = fold + 6e-3 um the Ritz problem (tangency imposed, branch A's map) has a third
    critical point C of index 1 between the branches, next to A; from degree 24 to 48 its distance
    to A in a_t shrinks like degree^-2 (ratio 4; measured 3.8) and its energy above A by more than
    10x: it merges with A as the degree grows -- the artefact of the exit-mode stiffness."""
    _, _, pairs = fig1
    first, returning = pairs[DELTAS[1]]
    free = first.profile.select(FREE)
    fmap = ritz.FreeMap(free.s - free.s[0], free.r)
    gaps, barriers = [], []
    for degree in (24, 48):
        problem = ritz.RitzProblem(first, degree, fmap)
        ends = []
        for eq in (first, returning):
            u, lam, values, residual = ritz.polish(problem, ritz.initial_state(eq, problem), iterations=20)
            assert residual <= 1e-9 and values[0] > 0
            ends.append(u)
        u, lam, values, residual = ritz.polish(problem, ends[0] + 0.03 * (ends[1] - ends[0]), iterations=30)
        assert residual <= 1e-9 and values[0] < 0 < values[1]
        energies = [float(problem.evaluate(v[None], gradient=False)[0][0]) for v in (ends[0], u)]
        gaps.append(abs(u[-1] - ends[0][-1]))
        barriers.append(energies[1] - energies[0])
    assert all(b > 0 for b in barriers) and barriers[1] < 0.1 * barriers[0]
    assert gaps[0] / gaps[1] == pytest.approx(4.0, rel=0.15)


def test_fe_has_no_third_equilibrium_between_the_branches(fig1):
    """FE Newton (tol 1e-10) started on the segment between the two branches' FE states at
    Dc = fold + 6e-3 um (t = 0.03 is where the Ritz C lies in a_t at degree 24) converges to one of
    the two branches (1e-8), never to a third equilibrium."""
    from femcapsule.fe.newton import newton

    fam, _, _ = fig1
    target = FOLD + DELTAS[1]
    ends = sorted((p for p in fam.outputs if abs(p.lam - target) < 1e-9), key=lambda p: p.s)
    system = fam.path.system(target)
    for t in (0.03, 0.1, 0.3, 0.7, 0.97):
        x = ends[0].x + t * (ends[1].x - ends[0].x)
        state, _, _ = newton(system, fam.path.state(x, target), tol=1e-10, max_iterations=40, history=[],
                             stage="between")
        found = fam.path.pack(state)
        assert min(np.max(np.abs(found - e.x)) for e in ends) <= 1e-8, t


def _exit_curvature(eq):
    """k_m of the free region where it leaves the wall (1/Rp), from the FE's own normal balance
    there (r = Rp, theta = pi/2: P_c = (tau_m k_m + tau_phi) / 2 in units of Pp and Pp Rp / 2)."""
    free = eq.profile.select(FREE)
    return (2.0 * eq.internal_pressure_ratio - free.tau_phi[0]) / free.tau_m[0]


def test_neutral_mode_is_the_slide_through_the_mouth(fig1):
    """The zero mode without the exit tangency moves the wall exit (a_t) and turns the exit angle
    by k_m(exit) delta a_t / (2 pi Rp): the free region keeps its shape in space while membrane
    slides through the mouth, leaving a kink set by its meridional curvature there. Checked on
    both branches against k_m(exit) from the FE's normal balance (1e-4 relative; measured 1e-6),
    and against the profile's own d(theta)/ds at the exit (1e-3; a polynomial fit of the FE's
    first nodes)."""
    _, _, pairs = fig1
    for eq in pairs[DELTAS[1]]:
        problem, u, lam, hess, jac = _ritz_state(eq, 24)
        keep = [i for i, name in enumerate(problem.constraint_names) if name != "free_tangent"]
        values, vectors = ritz.reduced_spectrum(hess, jac[keep], problem.metric())
        mode = vectors[:, 0]
        n = problem.n_theta
        turn = (problem.basis.start @ mode[n:2 * n]) / mode[-1]      # d theta_exit / d a_t
        km = _exit_curvature(eq)
        assert abs(km) > 1e-2
        assert turn == pytest.approx(km / (2.0 * np.pi), rel=1e-4)
        free = eq.profile.select(FREE)
        slope = np.polyfit(free.s[:6] - free.s[0], free.theta[:6], 3)[-2]
        assert slope == pytest.approx(km, rel=1e-3)


@pytest.mark.parametrize("mu", [4e-3, 6e-3, 8e-3])
def test_fig1_fold_is_where_the_exit_curvature_vanishes(mu):
    """Where k_m(exit) = 0 the slide satisfies the tangency, so the constrained second variation is
    singular: the Fig. 1 family's fold in Dc is such a point for mu 4e-3, 6e-3, 8e-3 mN/m (the
    fold is not a coincidence of the scene): |k_m(exit)| <= 1e-5 / Rp at the located fold
    (measured 5e-9, 2e-8, 1e-6), against 3e-2 to 4e-2 at 0.3 arclength either side, of opposite
    signs."""
    scene = FIG1.replace(shear_modulus=mu)
    fam = paths.follow(scene, parameter("contact.diameter"), solve(scene, analyse=False).primary, (4.0, 4.5),
                       direction=-1.0, elements=64)
    fold = next(e.point for e in fam.events if e.kind == "fold")
    assert abs(_exit_curvature(fam.path.equilibrium(fold))) <= 1e-5
    sides = [min(fam.points, key=lambda p: abs(p.s - (fold.s + d))) for d in (-0.3, 0.3)]
    km = [_exit_curvature(fam.path.equilibrium(p)) for p in sides]
    assert km[0] * km[1] < 0 and min(abs(k) for k in km) > 1e-2


def test_fluid_fold_is_not_at_zero_exit_curvature():
    """The contrast: at the red cell's fluid fold the free region leaves the wall curved
    (|k_m(exit)| > 0.1 / Rp on both equilibria 1e-3 um above it; measured 0.63 and 0.65), so the slide is excluded by
    the tangency and the fold's mode is another one (the index changes there)."""
    sols = [e for e in solve(FLUID.replace(contact_diameter=FLUID_FOLD + 1e-3), analyse=False).solutions
            if e.info.branch == 1]
    assert len(sols) == 2 and all(abs(_exit_curvature(e)) > 0.1 for e in sols)
