"""Family ends agree across methods (issue 15, item 4) and the Fig. 1 cell's fold (issue 15, item 2).

Every method follows the family of a fluid start in mu and, where it ends before the target,
names the end with :mod:`femcapsule.families` (one kind, one wording). Shooting follows it by the
one pseudo-arclength continuation (:mod:`femcapsule.arclength`) and *locates* the end (the secant
method on Lcyl along the arc length, to 1e-9 relative); bvp follows it by natural-parameter steps
in mu and locates Lcyl = 0 by the secant method with solve_bvp solves. The two share the equations
(:mod:`femcapsule.meridian`) but no numerics, and agree on the located ends to 1e-10 - 1e-7 here;
the test asks 1e-5 in the parameter. FE (``femcapsule.fe.solve``) locates a lost seal by a secant
on mu between its continuation steps and a fold in mu by pseudo-arclength (where its steps in mu
stall), re-located on finer meshes: the same ends to 1e-5.

Why the methods disagreed (issue 15, item 4: shooting 0.0923, FE and bvp 0.0658 on the biconcave
cell): the same family, the same fluid start, but each method interpolated Lcyl linearly across
its last continuation step, and Lcyl(mu) is far from linear there (it falls from 0.34 at mu = 0
and 0.21 at mu = 0.055 to -0.09 at mu = 0.100, with a fold at mu = 0.105 just beyond): FE and bvp
both took one step from mu = 0 to 0.104 (1/32 of the target 3.33) and interpolated Lcyl to zero
at 0.0658; shooting's last steps were shorter (0.087 to 0.100) and gave 0.0923. The end is at
mu = 0.0938170 (the sealed equilibrium at mu = 0.08 is found by all three methods alike, Lcyl =
0.108 Rp).
"""

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from femcapsule import Scene, bvp, cmc, fe, parameters, shooting
from femcapsule.errors import InfeasibleGeometry
from femcapsule.geometry import Problem, SphereReference
from femcapsule.result import CAP, FREE
from femcapsule.shooter import Shooter

AGREE = 1e-5  # relative agreement of located ends in the parameter
# solve_bvp's tolerance: its default (1e-8, what `femcapsule solve --method bvp` uses) on the
# biconcave cell, 1e-7 on the red cells (3 times faster; at 1e-6 the early end agrees to only 3.5e-6)
BVP_TOL = {"red cell, lost seal": 1e-7, "red cell, early end": 1e-7}

# issue 15, item 4: all three methods lose the seal before the target (mu = 3.33)
BICONCAVE = dict(area=139.3878, volume=108.2144, shear_modulus=0.002512103, pipette_radius=2.1878,
                 suction=0.68893949, sphere_diameter=4.6194, contact_diameter=3.4447, reference="biconcave")
BICONCAVE_END_MU = 0.0938170  # located by shooting and bvp (agreeing to 1.4e-10)

RED_CELL = dict(area=135 / 6.25, volume=130 / 15.625, contact_radius=0.6, sphere_radius=1.2,
                pipette_radius_um=2.5, suction_Pa=10)
RED_CELL_MU = 2 * 6e-3 / (10 * 2.5 * 1e-3)

# the paper's Fig. 1 cell (examples/fig1_cell.toml) followed in contact.diameter from 4.4 um down:
# the family turns back at FIG1_FOLD_DC_UM and loses its seal at FIG1_SEAL_LOST_DC_UM on the way
# back. The FE map of the lead should give the same fold to 1e-6 (relative): point at this constant.
FIG1_FOLD_DC_UM = 4.2164964       # shooting.follow, located to 1e-10 (4.21649644)
FIG1_FOLD_FE_PROTOTYPE_UM = 4.2164962  # FE P2/32 pseudo-arclength prototype (the lead's)
FIG1_SEAL_LOST_DC_UM = 4.3831958  # shooting.follow, on the returning part of the family
FIG1_SCENE = Path(__file__).resolve().parent.parent / "examples" / "fig1_cell.toml"


def end_of(solve, problem, **options):
    """The FamilyEnd a method reports for ``problem`` (it must raise InfeasibleGeometry)."""
    with pytest.raises(InfeasibleGeometry) as info:
        solve(problem, **options)
    return info.value.family_end


def unlabelled(message: str) -> str:
    """A family end's message without the " [family from fluid start k]" label."""
    return message.split(" [family from fluid start")[0]


def lost_seal_red_cell() -> Problem:
    """The red cell with its volume 0.1 % of the fluid-feasible range above the minimum: the
    family loses its seal near mu = 0.404 < 0.48 (the fold at mu ~ 0.44 is on the unsealed part)."""
    _, lo, hi = cmc.feasible_volume_ranges(Problem(mu=0.0, **RED_CELL))[0]
    return Problem(mu=RED_CELL_MU, **dict(RED_CELL, volume=lo + 0.001 * (hi - lo)))


def early_end_red_cell() -> Problem:
    """The red cell at Dc = 3.5 um with the volume 0.39 % of its fluid-feasible range above the
    minimum, where the fluid equilibrium's cylinder vanishes: the family exists up to P_bar ~ 209
    (mu = 0.00956) and loses its seal there, far below the target mu = 3.0."""
    cell = dict(RED_CELL, contact_radius=0.7)
    _, lo, hi = cmc.feasible_volume_ranges(Problem(mu=0.0, **cell))[0]
    return Problem(mu=3.0, **dict(cell, volume=lo + 0.0039 * (hi - lo)))


SCENES = {
    "biconcave": lambda: Scene(**BICONCAVE).problem(),
    "red cell, lost seal": lost_seal_red_cell,
    "red cell, early end": early_end_red_cell,
}


@pytest.fixture(scope="module")
def ends():
    """{scene: (shooting end, bvp end)}: each computed once for the module."""
    return {name: (end_of(shooting.solve, make()), end_of(bvp.solve, make(), tol=BVP_TOL.get(name, 1e-8),
                                                           time_limit=120.0))
            for name, make in SCENES.items()}


@pytest.mark.parametrize("name", list(SCENES))
def test_shooting_and_bvp_locate_the_same_end(ends, name):
    """Shooting (arclength, secant on Lcyl) and bvp (natural steps in mu, secant with solve_bvp
    solves at tol 1e-8 or 1e-7) put the lost seal at the same mu to 1e-5 (achieved: 1.6e-10 on the
    biconcave cell, 7e-11 on the lost seal, 1.3e-7 on the early end, where Lcyl varies slowly) and
    word it the same way, label included."""
    shot, colloc = ends[name]
    assert shot.kind == colloc.kind == "cannot_seal"
    assert colloc.at == pytest.approx(shot.at, rel=AGREE)
    assert shot.message == colloc.message


def test_the_located_end_is_where_the_seal_is_lost(ends):
    """The biconcave cell: at mu 1e-3 below the located end the family is still sealed, with the
    cylinder length the slope of Lcyl(mu) predicts (-10.8 Rp per unit mu, from the solution at
    mu = 0.0938: Lcyl = 1.83e-4 Rp), and just beyond it every method that follows the family says
    it ends at the same place; the value the issue's FE and bvp gave (0.0658) is not an end: at
    mu = 0.08 shooting and FE find the same sealed equilibrium (P_c to 1e-6, Lcyl = 0.1084 Rp)."""
    at = ends["biconcave"][0].at
    assert at == pytest.approx(BICONCAVE_END_MU, rel=1e-6)
    problem = Scene(**BICONCAVE).problem()
    below = shooting.solve(dataclasses.replace(problem, mu=at - 1e-3))[0]
    assert below.cylinder_length == pytest.approx(10.8e-3, rel=0.05)
    assert end_of(shooting.solve, dataclasses.replace(problem, mu=at + 1e-4)).at == pytest.approx(at, rel=1e-9)
    sealed = [m.solve(dataclasses.replace(problem, mu=0.08))[0] for m in (shooting, fe)]
    for eq in sealed:
        assert eq.cylinder_length == pytest.approx(0.1084, abs=1e-3)
        assert eq.internal_pressure_ratio == pytest.approx(sealed[0].internal_pressure_ratio, rel=1e-6)


@pytest.mark.parametrize("name", list(SCENES))
def test_fe_locates_the_same_end(ends, name):
    """FE locates the same end, of the same kind, in the same words (it used to interpolate Lcyl
    across its last step: biconcave 0.0658 instead of 0.0938, red cell 0.3974 instead of 0.4038,
    early end 0.0056 instead of 0.0096; now a secant on mu between its steps)."""
    shot, _ = ends[name]
    end = end_of(fe.solve, SCENES[name]())
    assert end.kind == shot.kind
    assert end.at == pytest.approx(shot.at, rel=AGREE)
    assert unlabelled(end.message) == unlabelled(shot.message)


TENSION_END_MU = 3.0337685   # FE, located on P2/64 ... P2/2048 (3.03376848); bvp 3.03376849


@pytest.fixture(scope="module")
def tension_ends():
    """(FE end, bvp end, shooting end) of the red cell followed towards mu = 40 (shooting given the
    time and Newton budget of its multiple-shooting stretch: 4 min on a 2-core machine at load 7)."""
    problem = Problem(mu=40.0, **RED_CELL)
    return (end_of(fe.solve, problem), end_of(bvp.solve, problem, tol=1e-6, time_limit=120.0),
            end_of(shooting.solve, problem, time_limit=600.0, max_iterations=4000))


@pytest.mark.slow
def test_tension_vanishing_end_is_located_alike(tension_ends):
    """mu = 40 on the red cell: the family ends where the tension in the pipette vanishes, near
    mu ~ 3. P_c + 1 falls like c (mu* - mu)^2 (sqrt(P_c + 1) linear in mu to 1e-2 on P2/64 from
    mu = 2.96 to 3.07), a tangential approach, so the end is *located* as an event, the crossing
    of P_c + 1 = families.TENSION_FLOOR (1e-3: a transversal root, dP_c/dmu = -0.030 there), not
    extrapolated. FE locates it by the secant method on mu between its continuation steps, on
    P2/64 and again on 128 ... 2048 elements (3.0363, 3.0342, 3.03380, 3.033767, 3.0337684,
    3.03376848: the slope magnifies the error of P_c by 1/0.030 in mu, so the coarse mesh is 1e-3
    off); bvp (solve_bvp at tol 1e-6, its own continuation from the fluid start to P_c + 1 < 0.1,
    then fresh solves aimed at the floor and the Illinois method on P_c + 1 - 1e-3) puts it at
    3.03376849. Shooting: single shooting follows the family to P_c + 1 < families.TENSION_END
    (mu = 2.23), where its cap gets ill-conditioned (growth of a perturbation over the cap
    ~exp(integral sqrt(4 mu / tau_m) sin(theta) / r ds), cond 9e4 at P_c + 1 = 0.09, e^100 at
    2e-3: femcapsule.multishoot), then goes on with both regions by multiple shooting (32 cap and
    12 free segments) and locates the event on the arc length: 3.03376849 (2e-9 from FE). Asked
    1e-5 of all three; same kind, same words."""
    finite, colloc, shot = tension_ends
    assert finite.kind == colloc.kind == shot.kind == "pipette_tension_vanishes"
    assert finite.at == pytest.approx(TENSION_END_MU, rel=1e-6)
    assert colloc.at == pytest.approx(finite.at, rel=AGREE)
    assert shot.at == pytest.approx(finite.at, rel=AGREE)
    tail = "before the target shear modulus = 0.5 mN/m (mu = 40): the family ends there"
    for end in tension_ends:
        message = unlabelled(end.message)
        assert message.startswith("no equilibrium: the tension in the pipette vanishes (Pc/Pp -> -1)")
        assert message.endswith(tail)
    assert unlabelled(colloc.message) == unlabelled(finite.message) == unlabelled(shot.message)


def test_tension_vanishing_end_is_where_the_floor_is_crossed():
    """The located end is where P_c + 1 = TENSION_FLOOR, checked by an independent solve: FE
    (accuracy 1e-9: P2/1024, estimate 9e-10) 1e-3 below the located mu has P_c + 1 = 1.02487e-3,
    the slope's prediction (1e-3 + 0.0249 * 1e-3 from the located end), and solve_bvp (tol 1e-6)
    started from it agrees (P_c to 3e-9, asked 1e-8). At targets beyond the end FE reports the
    same end at the same value (asked 1e-7, achieved 1e-13): 1e-4 beyond (where only the refined
    mesh falls below the floor: located from the refined solution, fe.check_refined), 0.01 beyond
    (P2/64 Newton stagnates near the end: the path goes on with 4 times the elements), 0.5 beyond."""
    below = Problem(mu=TENSION_END_MU - 1e-3, **RED_CELL)
    eq = fe.solve(below, accuracy=1e-9)[0]
    assert eq.info["error_estimate"] < 1e-8
    check = bvp.verify(eq, tol=1e-6)
    assert eq.internal_pressure_ratio + 1.0 == pytest.approx(1.02487e-3, rel=1e-4)
    assert check.internal_pressure_ratio == pytest.approx(eq.internal_pressure_ratio, abs=1e-8)
    for mu in (TENSION_END_MU + 1e-4, TENSION_END_MU + 0.01, TENSION_END_MU + 0.5):
        beyond = end_of(fe.solve, Problem(mu=mu, **RED_CELL))
        assert beyond.kind == "pipette_tension_vanishes"
        assert beyond.at == pytest.approx(TENSION_END_MU, rel=1e-7)


# ---- a family that folds back at P_bar ~ 208 (issue 15, item 4: "FE answers 'continuation stalled
# at mu=0' for a family that exists up to P_bar ~ 209 and ends there") -------------------------------
def thin_neck_fold_cell(mu: float) -> Problem:
    """The red cell at Dc = 4.0 um on the branch past the first neck, its volume 3 % of that
    branch's fluid-feasible range below the maximum (100.0321 um^3; P_c = 35.7 at mu = 0): the family
    turns back at mu = 0.0096117 (P_bar = 208)."""
    cell = dict(RED_CELL, contact_radius=0.8)
    _, lo, hi = cmc.feasible_volume_ranges(Problem(mu=0.0, **dict(cell, volume=8.0)))[1]
    return Problem(mu=mu, **dict(cell, volume=hi - 0.03 * (hi - lo)))


THIN_NECK_FOLD_MU = 0.0096117


@pytest.mark.slow
def test_thin_neck_family_ends_at_a_fold_far_below_the_target():
    """Shooting follows the family from its fluid start towards mu = 3 (shear modulus 0.0375 mN/m)
    and names its end: a fold at mu = 0.0096117 (P_bar = 208), located on the tangent. FE's first
    natural step, to mu = 0.0117, is beyond the fold (it then continues by arclength:
    test_fe_names_the_thin_neck_fold); FE and shooting agree on the family just below the fold (mu = 0.009: P_c = 39.38855,
    achieved 2e-7 relative, asked 1e-6): the family exists there, the fold is its end."""
    end = end_of(shooting.solve, thin_neck_fold_cell(3.0), time_limit=300.0)
    assert end.kind == "fold" and end.at == pytest.approx(THIN_NECK_FOLD_MU, rel=1e-5)
    below = thin_neck_fold_cell(0.009)
    shot, finite = shooting.solve(below, time_limit=120.0)[0], fe.solve(below)[0]
    assert shot.internal_pressure_ratio == pytest.approx(39.38855, rel=1e-6)
    assert finite.internal_pressure_ratio == pytest.approx(shot.internal_pressure_ratio, rel=1e-6)
    assert finite.cylinder_length == pytest.approx(shot.cylinder_length, rel=1e-6)


def test_fe_names_the_thin_neck_fold():
    """FE on the same scene: the fold at mu = 0.0096117, named as shooting names it (FE's steps in
    mu cannot go below 1/256 of the path, beyond the fold: it hands over to pseudo-arclength in mu,
    which turns at the fold; located on the solve's mesh 1.8e-4 off, on 2 and 4 times the elements
    2.6e-6)."""
    end = end_of(fe.solve, thin_neck_fold_cell(3.0))
    assert end.kind == "fold" and end.at == pytest.approx(THIN_NECK_FOLD_MU, rel=AGREE)


# ---- the Fig. 1 cell followed in the contact diameter (issue 15, item 2) -----------------------
@pytest.fixture(scope="module")
def fig1():
    """(scene, branch) of the Fig. 1 cell followed from its shooting equilibrium at Dc = 4.4 um
    towards smaller contacts."""
    scene = Scene.from_toml(FIG1_SCENE)
    start = shooting.solve(scene.problem())[0]
    return scene, shooting.follow(scene, "contact.diameter", start, bounds=(1.0, 4.5), direction=-1.0)


def fold_vertex(scene, key, fold, neighbour, offsets=(2e-4, 5e-4, 1e-3, 2e-3)):
    """The fold's parameter value from natural-parameter Newton solves only: at lam_fold + d (on
    the side where the family exists) both solutions, started on either side of the fold along
    its tangent, then the extremum of a cubic fit of lam against Lcyl. Independent of the
    continuation's fold location (secant on the tangent's parameter component)."""
    param, base = parameters.parameter(key), scene.problem()
    side = math.copysign(1.0, neighbour.lam - fold.lam)
    kappa = (neighbour.lam - fold.lam) / (neighbour.s - fold.s) ** 2
    samples = []
    for d in offsets:
        shooter = Shooter(parameters.problem_at(scene, param, fold.lam + side * d, base), rtol=1e-12)
        for sign in (-1.0, 1.0):
            x0 = fold.data.x + sign * math.sqrt(d / abs(kappa)) * np.asarray(fold.tx)
            x, _, _ = shooter.newton(x0, 1e-11, 30, [])
            samples.append((fold.lam + side * d, (x[3] - x[2]) / (2 * math.pi)))
    lam, lcyl = np.array(samples).T
    coef = np.polyfit(lcyl, lam, 3)
    roots = np.roots(np.polyder(coef))
    root = roots[np.argmin(np.abs(roots - fold.data.cylinder_length))].real
    return float(np.polyval(coef, root))


def test_fig1_fold_is_located_to_1e_6(fig1):
    """The family of the Fig. 1 cell turns back near Dc = 4.2165 um. Located by shooting.follow:
    4.21649644 um; against the FE P2/32 prototype (4.2164962, an independent discretisation)
    achieved 6e-8 relative, against the vertex of natural-parameter Newton solves 1.2e-7 (the
    cubic fit's own error); the test asks 1e-6 for both."""
    scene, branch = fig1
    folds = [e for e in branch.events if e.kind == "fold"]
    assert len(folds) == 1
    fold = folds[0].point
    assert fold.lam == pytest.approx(FIG1_FOLD_DC_UM, rel=1e-7)
    assert fold.lam == pytest.approx(FIG1_FOLD_FE_PROTOTYPE_UM, rel=1e-6)
    index = next(i for i, p in enumerate(branch.points) if p.s > fold.s)
    assert fold_vertex(scene, "contact.diameter", fold, branch.points[index - 1]) == pytest.approx(fold.lam, rel=1e-6)
    # the fold is on the sealed part of the family: it is an equilibrium of the scene at that contact
    eq = shooting.equilibrium_at(fold)
    assert eq.cylinder_length > 0.4 and eq.problem.contact_radius * 2 * scene.pipette_radius == pytest.approx(fold.lam)


def test_fig1_family_loses_its_seal_on_the_way_back(fig1):
    """Past the fold the family returns towards larger contacts and its cylinder shrinks to zero
    near Dc = 4.3832 um: a located terminal event (Lcyl = 0 to 1e-9 Rp); just before it (in arc
    length) the family is sealed; the value agrees with the issue's 4.3832."""
    scene, branch = fig1
    end = branch.end
    assert end.kind == "cannot_seal" and end.terminal
    assert end.point.lam == pytest.approx(FIG1_SEAL_LOST_DC_UM, rel=1e-7)
    assert end.point.lam == pytest.approx(4.3832, abs=1e-4)
    assert abs(end.point.data.cylinder_length) < 1e-9
    fold = next(e for e in branch.events if e.kind == "fold")
    returning = [p for p in branch.points if fold.point.s < p.s < end.point.s]
    assert returning and all(p.data.cylinder_length > 0 and p.tlam > 0 for p in returning)


def test_fig1_follow_from_an_fe_equilibrium():
    """follow() starts from an equilibrium of any method: from the FE solution (P2, error estimate
    ~1e-6) it is first solved by shooting, and the same fold is found (1e-8)."""
    scene = Scene.from_toml(FIG1_SCENE)
    start = fe.solve(scene.problem())[0]
    branch = shooting.follow(scene, "contact.diameter", start, bounds=(4.0, 4.5), direction=-1.0)
    fold = next(e for e in branch.events if e.kind == "fold")
    assert fold.point.lam == pytest.approx(FIG1_FOLD_DC_UM, rel=1e-7)


# ---- where the membrane first goes into compression (for the lead's decision on issue 15) -------
HOOP_COMPRESSION_MU = 1.2057103   # the cylinder's smallest hoop tension crosses zero (FE and bvp alike)


def cylinder_hoop_minimum(eq) -> float:
    """The smallest hoop tension on the cylinder, exactly (units of Pp Rp / 2): tau_m = P_c + 1
    there and tau_phi = tau_m - mu (r0^2 - 1 / r0^2) with r = 1 (the shear law,
    femcapsule.membrane), smallest where r0 is largest on [a_cap, a_t] (the equator of the
    reference sphere, a = A / 2, when the cylinder holds it)."""
    ref = SphereReference(eq.problem.area)
    a = np.clip(eq.problem.area / 2, eq.cap_area, eq.wall_exit)
    r0sq = float(ref.radius_squared(a))
    return eq.internal_pressure_ratio + 1.0 - eq.problem.mu * (r0sq - 1.0 / r0sq)


def test_hoop_tension_turns_compressive_long_before_the_end():
    """On the red cell the hoop tension on the cylinder, tau_phi = P_c + 1 - mu (r0^2 - r0^-2),
    crosses zero at mu = 1.2057103 (P_bar = 1.66), far before the tension in the pipette vanishes
    (mu = 3.034): from there on the membrane on the wall is compressed around its circumference
    (wrinkling, outside a model without bending stiffness), and the free region follows at mu ~
    1.22 (its sampled minimum 0.027 at mu = 1.2068, 0.0077 at 1.215), the cap near mu ~ 1.9. The
    crossing, by a secant on FE solutions (accuracy 1e-8) and on solve_bvp solutions started from
    them (tol 1e-8), agrees to 1e-6 (achieved 1.2e-10); the cap and the free region are still in
    tension there. Not an end of the family in the model of physics.md (compression is not listed
    among its ends; Pc < 0 buckling is a flag): recorded for the lead's decision."""
    def hoop(method, mu):
        eq = fe.solve(Problem(mu=mu, **RED_CELL), accuracy=1e-8)[0]
        return cylinder_hoop_minimum(bvp.verify(eq, tol=1e-8) if method == "bvp" else eq)

    crossings = {}
    for method in ("fe", "bvp"):
        (m0, g0), (m1, g1) = [(mu, hoop(method, mu)) for mu in (1.20, 1.21)]
        assert g0 > 0.0 > g1
        while abs(m1 - m0) > 1e-9:      # the secant method on the hoop minimum (smooth in mu)
            m0, g0, m1 = m1, g1, m1 - g1 * (m1 - m0) / (g1 - g0)
            g1 = hoop(method, m1)
        crossings[method] = m1
    assert crossings["fe"] == pytest.approx(HOOP_COMPRESSION_MU, rel=1e-5)
    assert crossings["bvp"] == pytest.approx(crossings["fe"], rel=1e-6)
    at = fe.solve(Problem(mu=HOOP_COMPRESSION_MU, **RED_CELL), accuracy=1e-8)[0]
    prof = at.profile
    assert abs(cylinder_hoop_minimum(at)) < 1e-4
    assert prof.select(CAP).tau_phi.min() > 0.5 and prof.select(FREE).tau_phi.min() > 0.01
    assert prof.tau_m.min() > 1.0 and at.internal_pressure_ratio + 1.0 > 1.3


def test_compression_is_a_validity_warning_from_the_located_crossing():
    """The warning "compressive hoop tension" appears from the located crossing on (mu = 1.2057103,
    test above), not before: 1e-4 below it the equilibrium has no warning, 1e-4 above it has it, on
    the cylinder, where the profile's few wall points would miss the minimum."""
    below, above = (fe.solve(Problem(mu=HOOP_COMPRESSION_MU * (1 + d), **RED_CELL))[0] for d in (-1e-4, 1e-4))
    assert not [w for w in below.warnings if "compressive" in w]
    assert [w for w in above.warnings if w.startswith("compressive hoop tension")]
    assert np.min(above.profile.tau_phi) > 0  # the sampled profile itself is still in tension
