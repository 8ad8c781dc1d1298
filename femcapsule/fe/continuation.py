"""Following a solution along a path in mu (and in P_c): the family continued from the fluid
solution.

The reported equilibrium is the family continued in mu from the fluid solution (docs/model.md):
a Newton jump from the fluid shape straight to the target mu can land on another family
(contact diameter ~ 2 Rp at mu = 0.48: P_c 1.51 instead of the continued 0.78). So the start is
first continued in mu on a coarse mesh (:func:`coarse_continuation`: Euler-Newton, exact tangent
predictor, steps accepted only when the corrector converges in a few undamped iterations); its
interpolated end starts Newton on the requested mesh, and the result is accepted if it agrees
with the coarse end (:func:`same_family`); else -- or when the coarse path fails -- the path is
followed on the requested mesh (:func:`follow`: adaptive steps, secant predictor).

Where a path ends for a physical reason (the seal lost, the tension in the pipette vanishing:
:func:`femcapsule.families.classify_end`) the end is raised as InfeasibleGeometry, not
NotConverged.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .. import families
from ..errors import NotConverged
from ..geometry import Problem
from .bordered import bordered_solve
from .discretization import Discretization, discretization
from .newton import newton
from .starts import transfer
from .system import State, System

# step halvings of Newton's line search within a continuation step: a predictor that needs more
# damping is too far from the path, and a shorter continuation step (a better predictor) is
# cheaper than searching along a poor direction (failed steps cost ~50 evaluations with 8)
CONTINUATION_BACKTRACKING = 2
# the coarse mesh of the family-following continuation (P2, elements per region), its largest
# step in mu (absolute) and its Newton tolerance (the coarse state only has to start the fine
# Newton in the right basin: its own discretisation error is ~1e-4)
COARSE_ELEMENTS = 8
COARSE_MAX_DMU = 0.5  # a step needing more than COARSE_CORRECTOR_ITERATIONS is halved
# a short path (at most this many steps of COARSE_MAX_DMU) on a P2 mesh of up to 2 FUSED_MAX_ELEMENTS
# elements is followed on half that mesh instead: its end is then also the error estimate's
# comparison solution (one solve less than P2/8 path + half-mesh re-solve)
FUSED_MAX_STEPS = 2
FUSED_MAX_ELEMENTS = 32
COARSE_TOL = 1e-4
COARSE_CORRECTOR_ITERATIONS = 4
# relative agreement of a fine solution with the coarse continuation's end (the coarse P2/8 error
# is ~1e-4 on the red cell; distinct families differ by O(0.1 - 1))
FAMILY_RTOL = 1e-2


class PathPoint(NamedTuple):
    """An equilibrium on a continuation path, as :func:`femcapsule.families.classify_end` reads it."""

    mu: float
    pc: float | None         # None where the path prescribes P_c (no rule of the pipette tension applies)
    cylinder_length: float


def follow(system: System, state: State, set_parameter, *, tol, max_iterations, history, describe,
           first_step=0.25, min_step=1.0 / 256, max_step=1.0):
    """Follow the solution along a path t in [0, 1] (state valid at t = 0) with adaptive steps.

    ``set_parameter(system, t)`` puts the path point into the system, ``describe(t)`` names it in
    the history. Each step starts Newton from a secant predictor (linear extrapolation of the last
    two converged points); a failed step is halved, a converged one lets the next step double (up
    to ``max_step``). The path is a path in mu (the system's ``mu`` at t); where it ends for a
    physical reason (:func:`femcapsule.families.classify_end`: the seal lost, the tension in the
    pipette vanishing) that end is raised as InfeasibleGeometry; NotConverged when the step falls
    below ``min_step`` for no physical reason.
    """
    t, dt = 0.0, first_step
    prev = None  # (t, field unknowns, scalar unknowns) of the previous converged point
    set_parameter(system, 1.0)
    target, pc_at_end = system.mu, system.pc_fixed
    set_parameter(system, 0.0)
    # a path in mu alone (not the pressure-less paths in P_c) can hand over to arclength in mu
    in_mu_only = target != system.mu and pc_at_end == system.pc_fixed
    points = [path_point(system, state)]     # the path so far
    parameter = families.shear_modulus(system.problem)
    rp = system.problem.pipette_radius_um
    ev = None
    resolved = (state, t)   # the last point with P_c + 1 >= TENSION_END (or the start)
    while t < 1.0:
        t_next = min(1.0, t + dt)
        set_parameter(system, t_next)
        guess = state
        if prev is not None:
            t0, u0, s0 = prev
            u1, s1 = system.pack(state)
            factor = (t_next - t) / (t - t0)
            guess = system.unpack(u1 + factor * (u1 - u0), s1 + factor * (s1 - s0), state)
            if system.pc_fixed is None and guess.pc < state.pc and 1.0 + guess.pc < 0.5 * (1.0 + state.pc):
                # a secant towards P_c <= -1 (tension in the pipette < 0, where Newton cannot
                # converge): shorten the predictor to halve 1 + P_c at most
                factor *= 0.5 * (1.0 + state.pc) / (state.pc - guess.pc)
                guess = system.unpack(u1 + factor * (u1 - u0), s1 + factor * (s1 - s0), state)
        try:
            new_state, ev, _ = newton(system, guess, tol=tol, max_iterations=max_iterations, history=history,
                                      stage=describe(t_next), backtracking=CONTINUATION_BACKTRACKING)
        except NotConverged as exc:
            dt *= 0.5
            if dt < min_step:
                if (in_mu_only and len(points) >= 2 and points[-1].pc is not None and points[-2].pc is not None
                        and points[-1].pc < points[-2].pc and state.pc + 1.0 < families.TENSION_END
                        and TENSION_REFINE * system.disc.elements <= TENSION_MAX_ELEMENTS):
                    # the tension in the pipette is vanishing and the cap's layer at the wall is no
                    # longer resolved (Newton stagnates at residuals ~1e-4 on P2/64 near P_c + 1 =
                    # 2e-3): follow the rest of the path on a finer mesh
                    # (from the last point with P_c + 1 >= TENSION_END: closer to the end the coarse
                    # solution is too far from the fine one to start Newton)
                    return _follow_finer(system, *resolved, set_parameter, tol=tol, max_iterations=max_iterations,
                                         history=history, describe=describe, min_step=min_step)
                end = families.classify_end(points, target, parameter, stalled_at=system.mu, rp_um=rp)
                if end is not None:
                    raise end.error() from None
                set_parameter(system, t)
                # steps in mu stalled for no reason the path shows: follow the family by arclength
                # from here (a fold in mu, or an end approached tangentially, is located and named)
                reached = _by_arclength(system, state, target, parameter, tol=tol, max_iterations=max_iterations,
                                        history=history) if in_mu_only else None
                if reached is not None:
                    return reached
                scale = system.problem.tension_scale_mN_per_m
                raise NotConverged(
                    f"FE continuation stalled at shear modulus {system.mu * scale:.4g} mN/m ({describe(t)}, "
                    f"Pc/Pp = {state.pc:.6g}; next step to {describe(t_next)} failed: {exc})",
                    history=exc.history) from None
            continue
        prev = (t, *system.pack(state))
        state, t = new_state, t_next
        points.append(path_point(system, state))
        if system.pc_fixed is None and state.pc + 1.0 >= families.TENSION_END:
            resolved = (state, t)
        # the family ends where the cylinder length crosses zero (a solution exists only with
        # Lcyl >= 0: following it through unsealed shapes costs most of an infeasible solve and
        # reports nothing physical) or where P_c reaches -1
        last = points[-1]
        if last.cylinder_length < 0.0 <= points[-2].cylinder_length:
            mu_end = _locate_seal_loss(system, set_parameter, prev, state, points[-2], last, tol=tol,
                                       max_iterations=max_iterations, history=history)
            raise families.cannot_seal(mu_end, parameter, target).error()
        if last.pc is not None and last.pc + 1.0 <= families.TENSION_FLOOR < points[-2].pc + 1.0:
            # the tension in the pipette falls through the floor of the model: a located event
            # (P_c + 1 - TENSION_FLOOR crosses zero transversally), not an extrapolation
            mu_end = locate_tension_floor(system, prev, state, points[-2].mu, last.mu, tol=tol,
                                          max_iterations=max_iterations, history=history)
            raise families.tension_vanishes(mu_end, parameter, target).error()
        end = families.classify_end(points[-2:], target, parameter, rp_um=rp) \
            if last.pc is not None and last.pc <= -1.0 else None
        if end is not None:
            raise end.error()
        dt = min(2.0 * dt, max_step)
    return state, ev


TENSION_REFINE = 4        # a path stalled as the tension vanishes goes on with this many times the elements


def _follow_finer(system: System, state: State, t: float, set_parameter, *, tol, max_iterations, history, describe,
                  min_step):
    """The rest of a path (from ``t``, where ``state`` is converged on ``system``) followed on a
    mesh of TENSION_REFINE times the elements (same order and maps): returns (state, ev) at the
    path's end on ``system``'s own mesh (a Newton solve from the finer solution), or raises what
    the finer path raises (its located end: InfeasibleGeometry); NotConverged when the finer
    solution cannot be brought back to ``system``'s mesh."""
    fine = system.like(discretization(system.disc.order, TENSION_REFINE * system.disc.elements))
    set_parameter(fine, t)
    start, _, _ = newton(fine, transfer(system, state, fine), tol=tol, max_iterations=max_iterations, history=history,
                         stage=f"{describe(t)} on P{fine.disc.order}/{fine.disc.elements}")
    span = 1.0 - t

    def rest(sys_, tau):
        set_parameter(sys_, t + tau * span)

    fine_state, _ = follow(fine, start, rest, tol=tol, max_iterations=max_iterations, history=history,
                           describe=lambda tau: f"{describe(t + tau * span)} on P{fine.disc.order}/{fine.disc.elements}",
                           min_step=min(0.5, min_step / span))
    set_parameter(system, 1.0)
    return newton(system, transfer(fine, fine_state, system), tol=tol, max_iterations=max_iterations,
                  history=history, stage=f"{describe(1.0)} (from P{fine.disc.order}/{fine.disc.elements})")[:2]


SEAL_LOSS_TOL = 1e-10     # mu of a located seal loss, relative
ARCLENGTH_ENDS = (families.CANNOT_SEAL, families.TENSION_VANISHES, families.NECK_CLOSING, families.TENSION_DIVERGES)


def _by_arclength(system: System, state: State, target: float, parameter, *, tol, max_iterations, history):
    """Continue ``state`` (converged at ``system.mu``) towards ``target`` by pseudo-arclength in mu
    (:class:`femcapsule.fe.paths.MuPath`). Raises the InfeasibleGeometry of a fold in mu (the family
    turns back before the target) or of a located end; returns (state, ev) at the target when the
    family reaches it; None when the arclength continuation stalls too (the caller reports that)."""
    from .. import arclength
    from .paths import MuPath

    start_mu = system.mu
    span = target - start_mu
    path = MuPath(system, state, lam_scale=max(abs(span), 1e-3))
    try:
        branch = arclength.continue_family(path, path.pack(state), start_mu, direction=math.copysign(1.0, span),
                                           bounds=(min(start_mu, target), max(start_mu, target)), targets=[target],
                                           first_step=0.01, max_step=0.2, min_step=1e-7, max_steps=400)
    except (ValueError, ArithmeticError, np.linalg.LinAlgError, RuntimeError):
        return None
    history.append({"stage": f"pseudo-arclength in mu from mu={start_mu:.6g}", "iteration": len(branch.points),
                    "residual": float("nan"), "step": float("nan"), "damping": 0.0,
                    "note": f"{len(branch.points)} points; end: {branch.end.kind if branch.end else None}"})
    folds = [e for e in branch.events if e.kind == families.FOLD]
    if folds:
        at = _refined_fold(path, branch, folds[0], target, tol=tol, max_iterations=max_iterations)
        raise families.fold(at, parameter, f", before the target {parameter.show(target, False)}").error()
    end = branch.end
    if end is not None and end.kind in ARCLENGTH_ENDS:
        raise families.from_event(end.kind, float(end.point.lam), parameter, target).error()
    hits = [point for _, point in branch.outputs if point.lam == target]
    if not hits:
        return None
    system.mu = target
    guess = path.state(hits[0].x, target)
    new_state, ev, _ = newton(system, guess, tol=tol, max_iterations=max_iterations, history=history,
                              stage=f"mu={target:.6g} (reached by arclength)")
    return new_state, ev


FOLD_REFINEMENTS = (2, 4)   # a fold in mu is located again on meshes of these multiples of the elements


def _refined_fold(path, branch, fold, target: float, *, tol, max_iterations) -> float:
    """The fold in mu of ``branch`` located again on finer meshes (FOLD_REFINEMENTS times the
    elements, same order and maps), each continued by arclength from the branch's point before the
    fold; the finest value (the fold location converges like the scalars, O(h^2k): on a thin neck
    the solve's mesh puts it 2e-4 off, the refined one 1e-6). The coarse value where a refinement fails."""
    from .. import arclength
    from .paths import MuPath

    before = [p for p in branch.points if p.s < fold.point.s - 1e-12]
    if not before:
        return float(fold.point.lam)
    start = before[-2] if len(before) >= 2 else before[-1]
    coarse = path.template
    state = path.state(start.x, start.lam)
    located = float(fold.point.lam)
    for factor in FOLD_REFINEMENTS:
        fine = coarse.like(discretization(coarse.disc.order, factor * coarse.disc.elements))
        fine.mu = float(start.lam)
        try:
            fine_state, _, _ = newton(fine, transfer(coarse, state, fine), tol=tol, max_iterations=max_iterations,
                                      history=[], stage="fold refinement")
            fine_path = MuPath(fine, fine_state, path.lam_scale)
            span = abs(fold.point.lam - start.lam)
            refined = arclength.continue_family(
                fine_path, fine_path.pack(fine_state), float(start.lam), direction=math.copysign(1.0, target - start.lam),
                bounds=(min(start.lam, target), max(start.lam, target)), first_step=0.1 * span / path.lam_scale,
                max_step=0.5 * span / path.lam_scale + 1e-3, min_step=1e-9, max_steps=200)
        except (NotConverged, ValueError, ArithmeticError, np.linalg.LinAlgError, RuntimeError):
            break
        found = [e for e in refined.events if e.kind == families.FOLD]
        if not found:
            break
        located = float(found[0].point.lam)
    return located


def _locate_seal_loss(system: System, set_parameter, prev, state1: State, p0: PathPoint, p1: PathPoint, *, tol,
                      max_iterations, history) -> float:
    """mu where the cylinder length crosses zero between two converged path points (p0 sealed,
    p1 not): the Illinois method on Lcyl(mu), each evaluation a Newton solve at fixed mu from the
    state interpolated between the two (the crossing is transversal: Lcyl varies linearly there).
    Returns the located mu (to SEAL_LOSS_TOL relative, or the best bracket after 40 solves)."""
    t0, u0, s0 = prev
    u1, s1 = system.pack(state1)
    mu0, mu1 = p0.mu, p1.mu
    f0, f1 = p0.cylinder_length, p1.cylinder_length
    a, fa, b, fb, side = 0.0, f0, 1.0, f1, 0
    x = 0.0
    for _ in range(40):
        x = b - fb * (b - a) / (fb - fa) if fb != fa else 0.5 * (a + b)
        if not 0.0 < x < 1.0:
            x = 0.5 * (a + b)
        mu = mu0 + x * (mu1 - mu0)
        system.mu = mu
        guess = system.unpack(u0 + x * (u1 - u0), s0 + x * (s1 - s0), state1)
        try:
            found, _, _ = newton(system, guess, tol=tol, max_iterations=max_iterations, history=history,
                                 stage=f"locating the seal loss, mu={mu:.10g}")
        except NotConverged:
            break
        f = found.cylinder_length
        if abs(b - a) * abs(mu1 - mu0) <= SEAL_LOSS_TOL * max(abs(mu), 1e-12) or f == 0.0:
            break
        if (f > 0) == (fb > 0):
            b, fb = x, f
            if side == -1:
                fa *= 0.5
            side = -1
        else:
            a, fa = b, fb
            b, fb = x, f
            side = 1
    return mu0 + x * (mu1 - mu0)


# locating the end where the tension in the pipette vanishes (P_c + 1 = families.TENSION_FLOOR):
# the secant on mu stops at this relative step; the location is repeated on meshes of twice the
# elements until two successive meshes agree to TENSION_MESH_RTOL (relative, in mu), up to
# TENSION_MAX_ELEMENTS. Why refine: P_c + 1 ~ c (mu* - mu)^2 approaches the floor with a small
# slope (dP_c/dmu ~ 0.024 on the red cell at P_c + 1 = 1e-3), so P_c's discretisation error is
# magnified ~40 times in mu: P2/64 puts the event 1.6e-3 off, P2/256 ~6e-6, P2/512 ~4e-7.
TENSION_LOCATE_RTOL = 1e-11
TENSION_MESH_RTOL = 1e-7
TENSION_MAX_ELEMENTS = 2048
TENSION_LOCATE_SOLVES = 30


def _secant_on_floor(system: System, states, *, tol, max_iterations, history):
    """mu where P_c + 1 = TENSION_FLOOR on ``system``'s mesh, by the secant method from the two
    (mu, state) pairs ``states`` (converged on this mesh, any side of the event), each iterate a
    Newton solve at fixed mu from the state extrapolated along the secant of the two latest.
    Returns (mu, state at mu) or raises NotConverged (a solve failed, or no convergence in
    TENSION_LOCATE_SOLVES solves)."""
    (m0, x0), (m1, x1) = states
    g0, g1 = x0.pc + 1.0 - families.TENSION_FLOOR, x1.pc + 1.0 - families.TENSION_FLOOR
    for _ in range(TENSION_LOCATE_SOLVES):
        if g1 == g0:
            raise NotConverged("locating the tension floor: two equal pressures (no secant)")
        m2 = m1 - g1 * (m1 - m0) / (g1 - g0)
        if abs(m2 - m1) <= TENSION_LOCATE_RTOL * max(abs(m2), 1e-12):
            return m2, x1
        u0, s0 = system.pack(x0)
        u1, s1 = system.pack(x1)
        f = (m2 - m1) / (m1 - m0)
        guess = system.unpack(u1 + f * (u1 - u0), s1 + f * (s1 - s0), x1)
        system.mu = m2
        x2, _, _ = newton(system, guess, tol=tol, max_iterations=max_iterations, history=history,
                          stage=f"locating Pc/Pp + 1 = {families.TENSION_FLOOR:g}, mu={m2:.10g}")
        (m0, x0, g0), (m1, x1, g1) = (m1, x1, g1), (m2, x2, x2.pc + 1.0 - families.TENSION_FLOOR)
    raise NotConverged("locating the tension floor: the secant did not converge")


def locate_tension_floor(system: System, prev, state1: State, mu0: float, mu1: float, *, tol, max_iterations,
                         history) -> float:
    """mu where the family's P_c + 1 falls through families.TENSION_FLOOR, between the converged
    path points at ``mu0`` (``prev`` = (t, field unknowns, scalar unknowns), above the floor) and
    ``mu1`` (``state1``, at or below it): :func:`locate_floor_from` with these two."""
    _, u0, s0 = prev
    return locate_floor_from(system, (mu0, system.unpack(u0, s0, state1)), (mu1, state1), tol=tol,
                             max_iterations=max_iterations, history=history)


def locate_floor_from(system: System, first, second, *, tol, max_iterations, history) -> float:
    """mu where P_c + 1 = families.TENSION_FLOOR on the family through the two (mu, state) pairs
    ``first`` and ``second`` (converged on ``system``'s mesh, near the event, either side),
    located on ``system``'s mesh and then on meshes of 2, 4 ... times its elements (same order and
    maps) until two agree to TENSION_MESH_RTOL or the mesh reaches TENSION_MAX_ELEMENTS (see
    there). Returns the finest mesh's value; when a refinement fails, the last mesh's (and when
    even the first secant fails, the linear interpolation of P_c + 1 between the two pairs).
    ``system`` is left at its own mesh, at the second pair's mu."""
    (mu0, state0), (mu1, state1) = first, second
    floor = families.TENSION_FLOOR
    g0, g1 = state0.pc + 1.0 - floor, state1.pc + 1.0 - floor
    located = mu0 + (mu1 - mu0) * g0 / (g0 - g1) if g0 != g1 else mu1
    mesh, pairs = system, [(mu0, state0), (mu1, state1)]
    before = None
    try:
        while True:
            at, near = _secant_on_floor(mesh, pairs, tol=tol, max_iterations=max_iterations, history=history)
            before, located = located if mesh is not system else None, at
            if before is not None and abs(located - before) <= TENSION_MESH_RTOL * abs(located):
                break
            elements = 2 * mesh.disc.elements
            if elements > TENSION_MAX_ELEMENTS:
                break
            fine = mesh.like(discretization(mesh.disc.order, elements))
            # two starts on the finer mesh, at the located value and 1e-4 of it below
            pairs = []
            for m in (located * (1.0 - 1e-4), located):
                fine.mu = m
                solved, _, _ = newton(fine, transfer(mesh, near, fine), tol=tol, max_iterations=max_iterations,
                                      history=history, stage=f"tension floor on P{fine.disc.order}/{elements}, mu={m:.10g}")
                pairs.append((m, solved))
            mesh = fine
    except (NotConverged, ValueError, ArithmeticError, np.linalg.LinAlgError, RuntimeError):
        pass
    system.mu = mu1
    return located


def path_point(system: System, state: State) -> PathPoint:
    """The :class:`PathPoint` of a state on a continuation path (P_c None where it is prescribed:
    the pressure-less paths)."""
    return PathPoint(system.mu, state.pc if system.pc_fixed is None else None, state.cylinder_length)


def reach_mu(system: System, start: State, start_mu: float, target_mu: float, *, tol, max_iterations,
             stage_iterations, history, direct):
    """Volume-constrained (or fixed-P_c, as the system is set) solution at target_mu from start.

    The reported equilibrium is the one *continued* from ``start`` (docs/model.md: the family from the
    fluid solution). A Newton jump straight to target_mu from start can land on another family
    (e.g. contact diameter ~ 2 Rp at mu = 0.48: P_c = 1.51 instead of the continued 0.78), so with
    ``direct`` the path is followed cheaply on a coarse mesh (:func:`coarse_continuation`) and its
    end state, interpolated, starts the Newton solve on ``system``'s mesh; the result is accepted if
    it agrees with the coarse end within the coarse mesh's error (:func:`same_family`). Otherwise
    (or when the coarse path fails) the path is followed on ``system``'s mesh itself.

    Returns (state, ev, half) with ``half`` = (system, state, residual) of the coarse path's end
    when that mesh has half of ``system``'s elements (same order: :func:`coarse_mesh`), else None.
    It is the comparison solution of the error estimate
    (:func:`femcapsule.fe.estimate.estimate_and_refine`), which then costs no solve of its own.
    """
    pc_fixed = system.pc_fixed
    system.mu = target_mu
    if target_mu == start_mu:
        try:
            return newton(system, start, tol=tol, max_iterations=max_iterations, history=history,
                          stage=f"mu={target_mu:.6g}")[:2] + (None,)
        except NotConverged:
            pass
    elif direct and system.disc.elements > COARSE_ELEMENTS:
        coarse = coarse_continuation(system, start, start_mu, target_mu, tol=tol,
                                     stage_iterations=stage_iterations, history=history)
        system.mu, system.pc_fixed = target_mu, pc_fixed
        if coarse is not None:
            coarse_system, coarse_state, coarse_res = coarse
            guess = transfer(coarse_system, coarse_state, system)
            try:
                state, ev, _ = newton(system, guess, tol=tol, max_iterations=max_iterations, history=history,
                                      stage=f"mu={target_mu:.6g}")
                if state.cylinder_length < 0.0 <= start.cylinder_length:
                    # the family loses its seal on the way: follow it on this mesh to locate where
                    history[-1]["note"] = "the seal is lost before the target: locating where on this mesh"
                elif pc_fixed is None and state.pc + 1.0 <= families.TENSION_FLOOR < start.pc + 1.0:
                    # the tension in the pipette falls through the floor on the way: likewise
                    history[-1]["note"] = "the tension vanishes before the target: locating where on this mesh"
                elif same_family(state, coarse_state, system.problem):
                    half = coarse if (coarse_system.disc.order == system.disc.order
                                      and 2 * coarse_system.disc.elements == system.disc.elements) else None
                    return state, ev, half
                history[-1]["note"] = "left the coarse continuation's family: continuing on this mesh"
            except NotConverged:
                pass
    system.mu = start_mu
    state, _, _ = newton(system, start, tol=tol, max_iterations=max_iterations, history=history,
                         stage=f"mu={start_mu:.6g}")

    def set_mu(sys_, t):
        sys_.mu, sys_.pc_fixed = start_mu + t * (target_mu - start_mu), pc_fixed

    # steps in mu no coarser than 1/256 of the path nor than 0.02 absolute: on long paths (strong
    # shear, mu = 40 and more) the family can end (P_c -> -1 near mu ~ 3 on the red cell) and
    # is followed to its end with fine steps
    min_step = min(1.0 / 256, 0.02 / max(abs(target_mu - start_mu), 1e-300))
    return follow(system, state, set_mu, tol=tol, max_iterations=stage_iterations, history=history,
                  describe=lambda t: f"mu={start_mu + t * (target_mu - start_mu):.6g}",
                  min_step=min_step) + (None,)


def coarse_continuation(system: System, start: State, start_mu: float, target_mu: float, *, tol,
                        stage_iterations, history):
    """Continue ``start`` (valid at start_mu) to target_mu on the P2 mesh of COARSE_ELEMENTS
    elements (same maps, P_c mode and volume target as ``system``): Euler-Newton, i.e. steps
    <= COARSE_MAX_DMU in mu from the tangent predictor u + dmu du/dmu (J du/dmu = -dR/dmu, exact:
    the residual is affine in mu), each corrected by Newton to COARSE_TOL.

    Step control keeps the path on its family: a step is accepted only if its corrector converges
    in at most COARSE_CORRECTOR_ITERATIONS full (undamped) Newton steps -- a predictor that is off
    the path, the way a jump reaches another family, needs more or needs damping (observed: 6-9
    iterations to the wrong family near Dc = 2 Rp, 1-2 on the path). A rejected step is halved
    (down to 1/64 of the first), an easy one (<= 1 iteration) lets the next one double.

    The mesh is :func:`coarse_mesh`'s: P2/COARSE_ELEMENTS, or half of ``system``'s mesh on short
    paths (the end then doubles as the error estimate's comparison solution).

    Returns (coarse_system, coarse_state, residual) or None when the coarse path fails (on so coarse
    a mesh a failure is no verdict: the caller continues on its own mesh). Costs ~1-3 ms on smooth paths."""
    span = target_mu - start_mu
    steps_needed = max(1, math.ceil(abs(span) / COARSE_MAX_DMU))
    order, elements = coarse_mesh(system.disc, steps_needed)
    coarse = system.like(discretization(order, elements))
    loose = max(tol, COARSE_TOL)
    max_step = span / steps_needed
    step = max_step
    min_step = abs(max_step) / 64.0
    label = f"coarse P{order}/{elements}"
    try:
        coarse.mu = start_mu
        # the start is not corrected on its own: its Newton correction and the tangent share one
        # factorisation, and the step's Newton corrects both
        state = coarse.unpack(*coarse.pack(transfer(system, start, coarse)), start)
        ev = coarse.evaluate(state)
        corrected = False
        mu = start_mu
        while mu != target_mu:
            dmu = step if abs(step) < abs(target_mu - mu) else target_mu - mu
            u, sc = coarse.pack(state)
            zeros = np.zeros(ev["scalar"].size)
            if corrected:
                du, ds = bordered_solve(ev, coarse.mu_derivative(ev), zeros)
            else:   # Newton correction and tangent from one factorisation
                du2, ds2 = bordered_solve(ev, np.column_stack([ev["field"], coarse.mu_derivative(ev)]),
                                          np.column_stack([ev["scalar"], zeros]))
                u, sc = u - du2[:, 0], sc - ds2[:, 0]
                du, ds = du2[:, 1], ds2[:, 1]
            coarse.mu = mu + dmu
            stage = f"{label}, mu={mu + dmu:.6g}"
            begin = len(history)
            try:
                new_state, new_ev, _ = newton(coarse, coarse.unpack(u - dmu * du, sc - dmu * ds, state), tol=loose,
                                              max_iterations=COARSE_CORRECTOR_ITERATIONS, history=history, stage=stage,
                                              backtracking=0)
                steps = [h["damping"] for h in history[begin:] if h["damping"] > 0]
                if any(d != 1.0 for d in steps):
                    raise NotConverged(f"damped corrector at {stage}")
            except NotConverged:
                step *= 0.5
                if abs(step) < min_step:
                    return None
                coarse.mu = mu
                continue
            state, ev = new_state, new_ev
            mu += dmu
            corrected = True
            if coarse.pc_fixed is None and state.pc <= -1.0:
                return None
            if len(steps) <= 1:
                step = max_step if abs(2.0 * step) >= abs(max_step) else 2.0 * step
        res = history[-1]["residual"]     # the last corrector's final residual
    except (NotConverged, RuntimeError, np.linalg.LinAlgError, ValueError):
        return None
    return coarse, state, res


def coarse_mesh(disc: Discretization, steps: int) -> tuple:
    """(order, elements) of the coarse continuation for the fine mesh ``disc`` and a path of
    ``steps`` steps: half of ``disc`` (same order) when the path is short and that mesh small, else
    P2/COARSE_ELEMENTS."""
    half = disc.elements // 2
    if (steps <= FUSED_MAX_STEPS and disc.order == 2 and disc.elements % 2 == 0
            and COARSE_ELEMENTS <= half <= FUSED_MAX_ELEMENTS):
        return disc.order, half
    return 2, COARSE_ELEMENTS


def same_family(state: State, coarse_state: State, problem: Problem) -> bool:
    """Does the fine solution ``state`` continue the coarse one (P_c, a_cap, a_t within FAMILY_RTOL)?"""
    scale = max(float(problem.area), 1.0)
    return (abs(state.pc - coarse_state.pc) <= FAMILY_RTOL * (1.0 + abs(coarse_state.pc))
            and abs(state.a_t - coarse_state.a_t) <= FAMILY_RTOL * scale
            and abs(state.a_cap - coarse_state.a_cap) <= FAMILY_RTOL * scale)

