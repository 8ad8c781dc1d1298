"""Tests of the shooting solver against independent references.

References: the exact fluid solution (cmc, ~1e-13), the axial-force first integrals (not
imposed by the solver: it integrates the tangential balance), quadratures of the returned
profile, self-convergence in the integrator tolerance, FE solutions (verify) and shooting's own
solves from fluid starts (follow in a scene parameter). The agreement with the collocation solver
is tested in test_bvp.py, the located ends of families against bvp and FE and the Fig. 1 fold in
test_family_ends.py, the shared equations (reference map, pole series) in test_meridian.py.
"""

import dataclasses
import math

import numpy as np
import pytest
from scipy.integrate import simpson

from femcapsule import cmc, shooting
from femcapsule.errors import InfeasibleGeometry, NotConverged
from femcapsule.geometry import Problem
from femcapsule.result import CAP, FREE

RED_CELL = dict(area=135 / 6.25, volume=130 / 15.625, contact_radius=0.6, sphere_radius=1.2,
                pipette_radius_um=2.5, suction_Pa=10)
RED_CELL_MU = 2 * 6e-3 / (10 * 2.5 * 1e-3)


def scalars(eq):
    """P_c, L, theta_c, rim tension."""
    return np.array([eq.internal_pressure_ratio, eq.length, eq.contact_angle, eq.rim_tension])


def unknowns_of(eq):
    return np.array([eq.internal_pressure_ratio, eq.internal_pressure_ratio + 1.0, eq.cap_area, eq.wall_exit])


@pytest.fixture(scope="module")
def red_cell():
    problem = Problem(mu=RED_CELL_MU, **RED_CELL)
    return problem, shooting.solve(problem)


# ---- mu = 0: the exact fluid solution ----------------------------------------------------------
def test_fluid_residual_vanishes_at_the_exact_solution():
    problem = Problem(mu=0.0, **RED_CELL)
    exact = cmc.solve(problem)[0]
    residual, _ = shooting.Shooter(problem, rtol=1e-12).residual(unknowns_of(exact))
    assert np.max(np.abs(residual)) < 2e-12


@pytest.mark.parametrize("cap", ["free", "hemisphere"])
def test_fluid_solution_from_a_perturbed_start(cap):
    problem = Problem(mu=0.0, **RED_CELL)
    exact = cmc.solve(problem)[0]
    start = unknowns_of(exact) * np.array([1.1, 0.9, 1.05, 0.97])
    eq = shooting.solve(problem, cap=cap, initial=start)[0]
    assert eq.info["iterations"] >= 3  # it did have to converge
    np.testing.assert_allclose(scalars(eq), scalars(exact), rtol=1e-9)
    assert eq.info["pole_tension"] == (pytest.approx(exact.rim_tension, rel=1e-9) if cap == "free" else None)
    assert eq.cap_area == pytest.approx(2 * math.pi, rel=1e-9)
    assert eq.cap_length == pytest.approx(1.0, rel=1e-9)
    assert eq.free_area == pytest.approx(exact.free_area, rel=1e-9)
    assert eq.free_volume == pytest.approx(exact.free_volume, rel=1e-9)
    assert eq.free_length == pytest.approx(exact.free_length, rel=1e-9)
    assert eq.rim_angle == pytest.approx(exact.rim_angle, rel=1e-9)


def test_fluid_finds_every_equilibrium():
    """rc = 0.3: two fluid equilibria past the first neck; both are found and ordered."""
    problem = Problem(mu=0.0, **dict(RED_CELL, contact_radius=0.3))
    exact = cmc.solve(problem)
    found = shooting.solve(problem)
    assert len(found) == len(exact) == 2
    for eq, ref in zip(found, exact):
        np.testing.assert_allclose(scalars(eq), scalars(ref), rtol=1e-9)


# ---- mu > 0: bookkeeping along the profile ---------------------------------------------------------
def check_profile(problem, eq, tol):
    p_c = eq.internal_pressure_ratio
    prof = eq.profile
    cap, free = prof.select(CAP), prof.select(FREE)
    # axial-force first integrals: not imposed, they follow from the integrated balances
    np.testing.assert_allclose(cap.tau_m[1:] * np.sin(cap.theta[1:]), (p_c + 1) * cap.r[1:], rtol=0, atol=tol)
    np.testing.assert_allclose(free.r * free.tau_m * np.sin(free.theta), p_c * free.r**2 + 1, rtol=0, atol=tol)
    # the shear law and incompressibility in the reported fields
    np.testing.assert_allclose(prof.tau_m - prof.tau_phi, problem.mu * (prof.lambda_m**2 - prof.lambda_phi**2),
                               rtol=0, atol=1e-12)
    np.testing.assert_allclose(prof.lambda_m * prof.lambda_phi, 1.0, rtol=1e-13)
    # conditions at the junctions and at the rim
    assert free.r[0] == pytest.approx(1.0, abs=tol) and free.theta[0] == pytest.approx(math.pi / 2, abs=tol)
    assert free.r[-1] == pytest.approx(problem.contact_radius, abs=tol)
    assert cap.r[-1] == pytest.approx(1.0, abs=tol) and cap.theta[-1] == pytest.approx(math.pi / 2, abs=tol)
    assert eq.rim_tension == pytest.approx(free.tau_m[-1], rel=1e-14)
    # volume constraint and the region volumes recomputed by quadrature of r sin(theta)/2 over a
    if not problem.pressureless:
        assert eq.total_volume == pytest.approx(problem.volume, rel=tol)
    assert simpson(free.r * np.sin(free.theta) / 2, x=free.a) == pytest.approx(eq.free_volume, rel=1e-8)
    # arc length: ds/da = 1 / (2 pi r) checked through the area, int 2 pi r ds = a
    assert simpson(2 * math.pi * free.r, x=free.s) == pytest.approx(eq.free_area, rel=1e-8)
    # lengths: L from the profile's extreme points
    assert eq.length == pytest.approx(prof.z.max() - prof.z.min(), rel=1e-6)


@pytest.mark.parametrize("mu, kind", [(0.05, "sphere"), (RED_CELL_MU, "sphere"), (2.0, "sphere"),
                                      (RED_CELL_MU, "biconcave")])
def test_sheared_equilibrium_bookkeeping(mu, kind):
    problem = Problem(mu=mu, reference_kind=kind, **RED_CELL)
    eq = shooting.solve(problem, profile_points=2001)[0]
    assert eq.info["residual"] <= 1e-10
    check_profile(problem, eq, 1e-9)


def test_red_cell_self_convergence(red_cell):
    """tol 1e-10 (rtol 1e-12) against tol 1e-12 (rtol 3e-14): the scalars agree to 1e-9."""
    problem, eqs = red_cell
    assert len(eqs) == 1
    tight = shooting.solve(problem, tol=1e-12)[0]
    np.testing.assert_allclose(scalars(eqs[0]), scalars(tight), rtol=1e-9)
    assert eqs[0].info["cap_model"] == "free" and eqs[0].info["tolerance"] == 1e-10
    assert eqs[0].warnings == []


def test_red_cell_shear_moves_away_from_fluid(red_cell):
    """Shear lowers P_c and raises theta_c here (physics.md): a check that mu enters at all."""
    problem, eqs = red_cell
    fluid = cmc.solve(Problem(mu=0.0, **RED_CELL))[0]
    assert eqs[0].internal_pressure_ratio < fluid.internal_pressure_ratio - 0.1
    assert eqs[0].contact_angle > fluid.contact_angle


def test_pressureless():
    problem = Problem(mu=2.0, pressureless=True, **RED_CELL)
    eq = shooting.solve(problem, profile_points=2001)[0]
    assert eq.internal_pressure_ratio == 0.0
    check_profile(problem, eq, 1e-9)


def test_hemisphere_cap_keeps_cap_fixed():
    problem = Problem(mu=RED_CELL_MU, **RED_CELL)
    eq = shooting.solve(problem, cap="hemisphere", profile_points=2001)[0]
    assert eq.cap_area == 2 * math.pi and eq.cap_volume == pytest.approx(2 * math.pi / 3, rel=1e-15)
    assert eq.info["cap_model"] == "hemisphere"
    check_profile(problem, eq, 1e-9)


# ---- errors ------------------------------------------------------------------------------------
def test_infeasible_fluid_volume():
    with pytest.raises(InfeasibleGeometry, match="cannot seal"):
        shooting.solve(Problem(mu=0.0, **dict(RED_CELL, volume=10.0)))


def test_infeasible_sheared_volume():
    # the verdict needs the family followed in volume (about 6 s on a quiet machine): a time limit
    # above the default 15 s keeps the test about the verdict on a loaded machine
    with pytest.raises(InfeasibleGeometry, match="cannot take the volume"):
        shooting.solve(Problem(mu=RED_CELL_MU, **dict(RED_CELL, volume=10.0)), time_limit=120.0)


def test_pressureless_needs_shear():
    with pytest.raises(InfeasibleGeometry, match="shear modulus"):
        shooting.solve(Problem(mu=0.0, pressureless=True, **RED_CELL))


def test_one_iteration_is_not_enough():
    problem = Problem(mu=RED_CELL_MU, **RED_CELL)
    with pytest.raises(NotConverged) as info:
        shooting.solve(problem, max_iterations=1)
    assert info.value.history and "max_iterations" in str(info.value)
    with pytest.raises(NotConverged):
        shooting.solve(problem, max_iterations=1, initial=[1.5, 2.5, 6.0, 11.0])


def test_bad_cap_model():
    with pytest.raises(ValueError, match="cap"):
        shooting.solve(Problem(mu=0.0, **RED_CELL), cap="cone")


# ---- where a family ends (the stability matrix's hard cases) ------------------------------------
def lowest_branch_volume(where, **changes):
    """A volume at fraction ``where`` of the fluid-feasible range of the lowest branch."""
    _, lo, hi = cmc.feasible_volume_ranges(Problem(mu=0.0, **dict(RED_CELL, **changes)))[0]
    return lo + where * (hi - lo)


def test_tension_vanishes_before_strong_shear():
    """mu = 40 (P_bar = 0.05): P_c falls to -1 along the family at mu ~ 3 (physics.md: the hard
    end of the model). Independent check: the FE solution (P2, 64 elements) has P_c = -0.982 at
    mu = 2.8 and P_c + 1 < 1e-5 beyond mu = 3.15; the estimate must lie in [2.6, 3.3]."""
    with pytest.raises(InfeasibleGeometry, match=r"tension in the pipette vanishes \(Pc/Pp -> -1\)") as info:
        shooting.solve(Problem(mu=40.0, **RED_CELL))
    end = info.value.family_end
    assert end.kind == "pipette_tension_vanishes" and 2.6 < end.at < 3.3
    # within the default 15 s the multiple-shooting stretch (mu 2.23 -> 3.03) may not finish: then
    # the end is extrapolated and the message says so; else it is the located end (FE: 3.0337685)
    if "extrapolated, not located: the time limit was reached" not in end.message:
        assert end.at == pytest.approx(3.0337685, rel=1e-5), end.message


def test_lost_seal_is_cannot_seal():
    """Volume 0.1 % above the fluid minimum: Lcyl shrinks to 0 at mu ~ 0.40 < 0.48 (the fold at
    mu = 0.44 lies on the unsealed part, Lcyl < 0). Independent check: the sealed solution at
    mu = 0.3 exists with 0 < Lcyl, and at mu = 0.42 the Newton solution has Lcyl < 0."""
    volume = lowest_branch_volume(0.001)
    with pytest.raises(InfeasibleGeometry, match="cannot seal") as info:
        shooting.solve(Problem(mu=RED_CELL_MU, **dict(RED_CELL, volume=volume)))
    end = info.value.family_end.at
    assert info.value.family_end.kind == "cannot_seal" and 0.3 < end < 0.42
    assert shooting.solve(Problem(mu=0.3, **dict(RED_CELL, volume=volume)))[0].cylinder_length > 0
    with pytest.raises(InfeasibleGeometry, match="cannot seal"):
        shooting.solve(Problem(mu=0.42, **dict(RED_CELL, volume=volume)))


@pytest.mark.parametrize("rc, where", [(0.025, 0.5), (0.05, 0.9)])
def test_thin_neck_fluid_matches_cmc(rc, where):
    """Thin necks (Dc = 0.05 Rp and 0.1 Rp) at mu = 0: every equilibrium matches cmc (achieved
    <= 1.4e-10 relative; residual <= 1e-10 at the exact solution)."""
    problem = Problem(mu=0.0, **dict(RED_CELL, contact_radius=rc, volume=lowest_branch_volume(where, contact_radius=rc)))
    exact, found = cmc.solve(problem), shooting.solve(problem)
    assert len(found) == len(exact)
    for eq, ref in zip(found, exact):
        np.testing.assert_allclose(scalars(eq), scalars(ref), rtol=1e-9)


# ---- several families within one time limit (issue 15, item 5) ---------------------------------
# A biconcave cell with two fluid starts: the first family turns back in mu (at mu ~ 0.153 of the
# target 0.178) and takes most of the time and Newton iterations; the second reaches the target.
# FE (P2, 256 elements, estimated error 1e-10) finds Pc/Pp = 2.61266420; the issue quotes 2.6126632
# for the unrounded scene.
TWO_FAMILIES = dict(area=144.0754, volume=119.4286, shear_modulus=0.0037753, pipette_radius=1.8914, suction=22.4785,
                    sphere_diameter=6.4813, contact_diameter=1.2372, reference="biconcave")
FE_PRESSURE = 2.6126642


def two_families():
    from femcapsule import Scene

    return Scene(**TWO_FAMILIES).problem()


def test_a_family_out_of_time_keeps_the_others(monkeypatch):
    """The first family stopped by the time limit: the second family's equilibrium is returned
    with a warning naming the unfinished family; with every family stopped, NotConverged."""
    from femcapsule.shooter import DeadlinePassed

    real = shooting._follow

    def first_out_of_time(problem, shooter, eq, branch, *args):
        if branch == 0:
            raise DeadlinePassed("followed to mu = 0.1")
        return real(problem, shooter, eq, branch, *args)

    monkeypatch.setattr(shooting, "_follow", first_out_of_time)
    problem = two_families()
    eqs = shooting.solve(problem)
    assert len(eqs) == 1 and eqs[0].internal_pressure_ratio == pytest.approx(FE_PRESSURE, rel=1e-6)
    assert eqs[0].info["family"] == 1 and eqs[0].info["branch"] == 1   # fluid start 1, past the first neck
    assert eqs[0].warnings == ["the family from fluid start 0 was not finished within the time limit of 15 s "
                                 "(followed to mu = 0.1)"]

    def all_out_of_time(problem, shooter, eq, branch, *args):
        raise DeadlinePassed("")

    monkeypatch.setattr(shooting, "_follow", all_out_of_time)
    with pytest.raises(NotConverged, match=r"time limit of 15 s reached: the family from fluid start 0 was not "
                                           r"finished .*; the family from fluid start 1 was not finished"):
        shooting.solve(problem)


def test_time_limit_shared_by_the_families():
    """A real time limit shorter than the first family needs (~4 s alone): it gets half, the
    second family the rest, and the first is retried with what is left."""
    eqs = shooting.solve(two_families(), time_limit=6.0)
    assert [e.info["family"] for e in eqs] == [1]
    assert eqs[0].internal_pressure_ratio == pytest.approx(FE_PRESSURE, rel=1e-6)
    assert all("fluid start 0 was not finished within the time limit of 6 s" in w for w in eqs[0].warnings)


def test_iterations_running_out_after_a_fold_is_the_fold(monkeypatch):
    """The first family turns back at mu ~ 0.1532 and is then searched for a second turn; when its
    Newton iterations run out in that search the family ends at its fold, never "NotConverged at
    residual 3e-9" (the residual of an interrupted corrector step): the issue's report. The fold is
    located (secant on the tangent's mu component), so it is where the full search puts it, to
    1e-9 (forward- and central-difference Jacobians put it 1e-8 apart); a family followed to a
    target just below the fold reaches it."""
    from femcapsule import arclength

    real, ends = shooting._follow, []

    def first_only(problem, shooter, eq, branch, *args):
        if branch == 1:
            return "failed", NotConverged("not tried")
        return real(problem, shooter, eq, branch, *args)

    real_continue = arclength.continue_family

    def recording(*args, **kwargs):
        branch = real_continue(*args, **kwargs)
        ends.append(branch.end)
        return branch

    monkeypatch.setattr(shooting, "_follow", first_only)
    monkeypatch.setattr(shooting.arclength, "continue_family", recording)
    with pytest.raises(InfeasibleGeometry, match="fold: the family turns back") as info:
        shooting.solve(two_families(), max_iterations=66, time_limit=120.0)
    end = info.value.family_end
    assert type(ends[0].cause).__name__ == "IterationsExhausted"   # the budget did cut the search
    # the full search (max_iterations 400) ends by TurnedBack with the fold at 0.15319609773
    assert end.kind == "fold" and end.at == pytest.approx(0.15319609773, abs=1e-9)
    below = dataclasses.replace(two_families(), mu=end.at - 2e-4)
    assert [e.info["family"] for e in shooting.solve(below, time_limit=120.0)] == [0]


def test_branch_is_the_unduloid_branch_and_family_the_fluid_start():
    """issue 14 item 10: ``branch`` means the unduloid branch of the fluid start in every method
    (both fluid starts of the two-family cell are on branch 1, past the first neck), ``family``
    the index of the fluid start (``fluid_start`` in the JSON)."""
    problem = Problem(mu=0.0, **dict(RED_CELL, contact_radius=0.3))
    exact = cmc.solve(problem)
    found = shooting.solve(dataclasses.replace(problem, mu=0.05))
    assert [e.info["family"] for e in found] == [0, 1]
    assert [e.info["branch"] for e in found] == [e.info["branch"] for e in exact] == [1, 1]
    assert found[0].info["path"] == "fluid start continued in mu"
    assert found[0].to_dict()["fluid_start"] == 0 and found[0].to_dict()["branch"] == 1


# ---- any equilibrium: verified, or followed in a scene parameter (issue 15) ---------------------
def test_verify_an_fe_equilibrium():
    """shooting.verify re-solves an FE equilibrium of the red cell by Newton from its own unknowns
    (the FE pole tension tau_m(0) is 3e-5 off the shooting one): a few iterations, the shooting
    solution of the same problem to 1e-9, and the FE scalars to 1e-6 (FE's accuracy target);
    NotConverged when Newton has too few iterations from a disturbed start."""
    from femcapsule import fe

    problem = Problem(mu=RED_CELL_MU, **RED_CELL)
    found = fe.solve(problem)[0]
    checked = shooting.verify(found)
    assert checked.method == "shooting" and checked.info["iterations"] <= 5
    assert checked.info["path"] == "Newton from the fe equilibrium's unknowns"
    np.testing.assert_allclose(scalars(checked), scalars(shooting.solve(problem)[0]), rtol=1e-9)
    np.testing.assert_allclose(scalars(checked), scalars(found), rtol=1e-6)
    disturbed = dataclasses.replace(found, internal_pressure_ratio=found.internal_pressure_ratio * 1.3)
    with pytest.raises(NotConverged):
        shooting.verify(disturbed, max_iterations=1)


FOLLOWED = [  # (key, target, bounds) around the default scene (with shear)
    ("capsule.volume", 131.0, (129.0, 131.2)),
    ("pipette.suction", 12.0, (9.0, 12.2)),
    ("capsule.shear_modulus", 0.008, (0.005, 0.0082)),
    ("capsule.area", 136.0, (134.0, 136.2)),
    ("sphere.diameter", 6.5, (5.0, 6.52)),
    ("contact.diameter", 2.5, (2.45, 3.5)),
]


@pytest.fixture(scope="module")
def default_start():
    from femcapsule import Scene

    scene = Scene.default()
    return scene, shooting.solve(scene.problem())[0]


@pytest.mark.parametrize("key, target, bounds", FOLLOWED)
def test_follow_any_scene_parameter(default_start, key, target, bounds):
    """shooting.follow in each scene parameter of femcapsule.parameters: the family's point at the
    target (an output, solved at that exact value) is the equilibrium shooting.solve finds for the
    scene with that value, continued from its own fluid start (achieved <= 1e-10; asked 1e-8), and
    the branch ends at the range end beyond the target."""
    from femcapsule import parameters

    scene, start = default_start
    param = parameters.parameter(key)
    direction = 1.0 if target > param.value(scene) else -1.0
    branch = shooting.follow(scene, key, start, bounds=bounds, direction=direction, targets=[target],
                             max_steps=40)
    assert branch.end.kind == "range_end" and branch.end.point.lam == (bounds[1] if direction > 0 else bounds[0])
    [(_, point)] = branch.outputs
    assert point.lam == target
    eq = shooting.equilibrium_at(point)
    reference = shooting.solve(parameters.scene_at(scene, param, target).problem())[0]
    np.testing.assert_allclose(scalars(eq), scalars(reference), rtol=1e-8)


def test_a_deadline_inside_a_continuation_keeps_the_branch(default_start, monkeypatch):
    """The shooter's deadline passing in the middle of a continuation (arclength.Interrupted) ends
    the branch where it is, with what was followed so far and the DeadlinePassed as its cause."""
    from femcapsule import arclength
    from femcapsule.shooter import DeadlinePassed, Shooter

    scene, start = default_start
    calls = {"n": 0}

    def deadline_after(self):
        calls["n"] += 1
        if calls["n"] > 150:
            raise DeadlinePassed("time is up")

    monkeypatch.setattr(Shooter, "_check_time", deadline_after)
    branch = shooting.follow(scene, "contact.diameter", start, bounds=(1.0, 3.5), direction=-1.0)
    assert branch.end.kind == "interrupted" and isinstance(branch.end.cause, DeadlinePassed)
    assert isinstance(branch.end.cause, arclength.Interrupted) and branch.end.note == "time is up"
    assert len(branch.points) >= 2 and branch.end.point is branch.points[-1]
    assert all(p.lam < 3.0 for p in branch.points[1:])


@pytest.mark.slow
def test_follow_reads_the_vanishing_tension_and_the_runaway(default_start):
    """Ends that follow() reads rather than locates: in the shear modulus the red cell's tension in
    the pipette vanishes; the branch ends as "pipette_tension_vanishes" with the end extrapolated
    like sqrt(P_c + 1) from P_c + 1 < 0.25 (follow does not go on by multiple shooting, as solve
    does): mu ~ 2.9, i.e. 0.036 mN/m, within 5 % before the end that FE, bvp and solve locate
    (mu = 3.0337685, test_family_ends.py). In the volume the family runs off to P_c -> infinity
    near 133.08 um^3, where solve() says the capsule cannot take a larger volume (133.085 um^3)."""
    scene, start = default_start
    branch = shooting.follow(scene, "capsule.shear_modulus", start, bounds=(0.001, 0.6), direction=1.0)
    assert branch.end.kind == "pipette_tension_vanishes" and branch.end.point.data.pressure + 1 < 0.25
    located = 3.0337685 * scene.problem().tension_scale_mN_per_m
    assert 0.95 * located < branch.end.cause.at < located and "extrapolated" in branch.end.note
    volume = shooting.follow(scene, "capsule.volume", start, bounds=(125.0, 140.0), direction=1.0)
    assert volume.end.kind == "interrupted" and "Pc/Pp -> infinity" in volume.end.note
    assert volume.end.point.lam == pytest.approx(133.08, abs=0.01)
