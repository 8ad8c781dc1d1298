"""Shooting solver: the meridian ODE integrated region by region, Newton on the end conditions.

An independent reference for the finite-element solver. The equations, the state
``(r, theta, z, T, V, s)``, the regions, the unknowns ``x = (P_c, tau_0, a_cap, a_t)`` and the
pole series are those of :mod:`femcapsule.meridian` (shared with the collocation solver
:mod:`femcapsule.bvp`). Here they are integrated with a tight-tolerance explicit Runge-Kutta
method (``solve_ivp``, DOP853, relative tolerance ``rtol = tol / 100``, 1e-12 by default) and the
unknowns solved for with a damped Newton method whose Jacobian is formed by forward differences
(exactly, where it is available).

The shooting problem itself (integration, residuals, Newton, the arclength adapter) is
:mod:`femcapsule.shooter`; this module starts it from the fluid equilibria, says how each family
ends (:mod:`femcapsule.families`) and returns the equilibria. With ``cap="hemisphere"`` the
profile reports ``tau_m = P_c + 1`` in the cap, the exact axial balance on a hemisphere, and
``tau_phi`` from the shear law.

Start and continuation
----------------------
The fluid solution (:mod:`femcapsule.cmc`, exact for ``mu = 0``) gives ``x``; it is continued in
``mu`` from 0 to the target by the one pseudo-arclength continuation
(:func:`femcapsule.arclength.continue_family` with :class:`femcapsule.shooter.Family`), so the
result belongs to the fluid start's family (a Newton jump straight to the target can land on
another one). Where the tension in the pipette is vanishing (P_c + 1 < families.TENSION_END and
falling) the continuation goes on with both regions by multiple shooting
(:class:`femcapsule.multishoot.SegmentedShooter`; single shooting is exponentially
ill-conditioned there). Where the family ends before the target, the end is *located* along the
arc length (the secant method on Lcyl, P_c + 1 - families.TENSION_FLOOR or the neck radius, to
1e-10 in mu), not interpolated between steps; a fold before the target is located the same way and reported. When the fluid
problem has no sealed equilibrium but ``mu > 0``, the volume is continued too, from the nearest
fluid-feasible volume. The pressure-less variant is reached from the volume-constrained solution
by continuing the fixed ``P_c`` to 0. Each fluid start is one *family*; the families share the
time limit (:class:`femcapsule.meridian.FamilyClock`): one that runs out of time is reported in
the warnings of the equilibria the others found.

Other entry points: :func:`follow` continues any equilibrium (of any method) in a scene parameter
(:mod:`femcapsule.parameters`) through folds and returns the :class:`femcapsule.arclength.Branch`;
:func:`verify` re-solves an equilibrium of another method by Newton from its own unknowns (the
independent check of a map's points); :func:`equilibrium_at` builds the Equilibrium of a point.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np

from . import arclength, cmc, families, parameters
from .errors import InfeasibleGeometry, NotConverged
from .geometry import HEMISPHERE_AREA, Problem
from .meridian import POLE_START, FamilyClock, check_cap_model, distinct, equilibrium
from .result import CAP, Equilibrium
from .multishoot import SegmentedShooter
from .shooter import (NEWTON_ITERATIONS, DeadlinePassed, Family, IterationsExhausted, Parameters, Shooter, Solution,
                      TrialFailed)

METHOD = "shooting"
# the continuation of the internal paths (observed metric of shooter.Family: the parameter's
# path is LAM_SPAN long, so a smooth family is followed in a few steps and a hard one in many)
FIRST_STEP, MAX_STEP, MIN_STEP, MAX_STEPS = 2.0, 2.0, 1e-6, 200
# folds and ends of the internal paths located to this (relative, in the parameter)
LOCATE_TOL = 1e-9
LAM_SPAN = 2.0
# the continuation in a scene parameter (follow): the parameter's scale is SCENE_SCALE times its value
SCENE_SCALE = 0.1
ENDS = (families.CANNOT_SEAL, families.TENSION_VANISHES, families.NECK_CLOSING)
# a family that turned back is followed this many steps for a second turn (an S-shaped family
# can still reach the target), no further
STEPS_AFTER_FOLD = 3
# RUNAWAY_STEPS accepted steps in which the parameter moves by less than RUNAWAY_SPAN of its path
# while P_c grows by more than RUNAWAY_GROWTH: the family runs off to P_c -> infinity at an asymptote
RUNAWAY_STEPS, RUNAWAY_SPAN, RUNAWAY_GROWTH = 6, 1e-3, 1.5


class TurnedBack(arclength.Interrupted):
    """An internal path turned back (a fold) and did not turn again within STEPS_AFTER_FOLD steps."""


class RunsAway(arclength.Interrupted):
    """The family runs off to P_c -> infinity while its parameter stalls (an asymptote)."""


class TensionEnding(arclength.Interrupted):
    """P_c + 1 fell below families.TENSION_END and is falling: the tension in the pipette is
    vanishing. Single shooting gets ill-conditioned there (cond 9e4 at P_c + 1 = 0.09 on the red
    cell, the cap cannot be integrated at 2e-3: :mod:`femcapsule.multishoot`). :func:`solve`'s
    internal paths go on from the last point by multiple shooting (which locates the end);
    :func:`follow` ends there, the end extrapolated like sqrt(P_c + 1)
    (:func:`femcapsule.families.classify_end`, rule 3); ``at`` is that extrapolated value."""

    def __init__(self, message: str, at: float):
        super().__init__(message)
        self.at = at


def _watch(fixed_pressure: bool, span: float, direction: float | None = None, target: float | None = None,
           tension: bool = True):
    """The ``progress`` callback of a continuation ``span`` long in its parameter: raises RunsAway
    (RUNAWAY_STEPS steps within RUNAWAY_SPAN of the span while P_c grows by RUNAWAY_GROWTH) or TensionEnding
    (P_c + 1 < TENSION_END and falling, its end extrapolated like sqrt(P_c + 1) before ``target``
    if one is given); with a ``direction`` (an internal path towards ``target``) also TurnedBack."""
    state = {"back": 0}
    recent: list = []

    def watch(point):
        if direction is not None:
            state["back"] = state["back"] + 1 if point.tlam * direction < 0 else 0
            if state["back"] > STEPS_AFTER_FOLD:
                raise TurnedBack(f"turned back and followed {STEPS_AFTER_FOLD} steps without turning again")
        p_c = point.data.pressure
        recent.append((point.lam, p_c))
        del recent[:-RUNAWAY_STEPS]
        if fixed_pressure:
            return
        lams = [lam for lam, _ in recent]
        if len(recent) == RUNAWAY_STEPS and max(lams) - min(lams) < RUNAWAY_SPAN * span \
                and p_c > RUNAWAY_GROWTH * abs(recent[0][1]) + 1.0:
            raise RunsAway(f"Pc/Pp = {p_c:.4g} growing while the parameter stalls near {point.lam:.6g}")
        if tension and len(recent) >= 2 and p_c + 1.0 < families.TENSION_END:
            (lam0, p0), (lam1, p1) = recent[-2], recent[-1]
            w0, w1 = math.sqrt(max(p0 + 1.0, 0.0)), math.sqrt(max(p1 + 1.0, 0.0))
            if p1 < p0 and w0 > w1 and lam1 != lam0:
                end = lam1 + w1 * (lam1 - lam0) / (w0 - w1)
                if target is None or (lam1 - lam0) * (target - end) > 0:
                    raise TensionEnding(f"Pc/Pp = {p_c:.4g} and falling", end)

    return watch


def rtol_for(tol: float) -> float:
    """The integrator's relative tolerance for a Newton tolerance ``tol``: clip(tol / 100, 3e-14, 1e-6)."""
    return min(max(tol / 100.0, 3e-14), 1e-6)


# --------------------------------------------------------------------------------------------
# public entry point
# --------------------------------------------------------------------------------------------
def solve(problem: Problem, *, tol: float = 1e-10, cap: str = "free", max_iterations: int = 400,
          time_limit: float = 15.0, initial=None, profile_points: int = 201) -> list[Equilibrium]:
    """Equilibria of ``problem`` by shooting, continued from the fluid (cmc) equilibria.

    Parameters
    ----------
    problem : Problem
        Dimensionless problem (any ``mu >= 0``, reference shape, ``pressureless`` flag).
    tol : float
        Newton tolerance on the max-norm of the residuals (lengths / Rp, angle in rad, relative
        volume). The integrator runs at ``rtol = clip(tol / 100, 3e-14, 1e-6)``. With the default
        1e-10 the scalars (P_c, L, theta_rim, tau_rim) are accurate to about 1e-10 relative.
    cap : "free" or "hemisphere"
        "free": the cap is solved with shear; "hemisphere": the seed's simplification, a
        hemisphere of radius 1 with ``a_cap = 2 pi`` and only the free region solved with shear.
    max_iterations : int
        Jacobian evaluations allowed for each fluid start, summed over every corrector iteration
        and tangent of its continuation, rejected steps and located events included.
    time_limit : float
        Wall-clock seconds for the whole call, shared by the fluid starts (each family an equal
        share of the time left; one stopped by its share is retried with what is left at the
        end). Equilibria found are returned even if another family was not finished (the warning
        "the family from fluid start k was not finished within the time limit of T s" in their
        ``info.warnings``); NotConverged only when nothing was found. Where the tension in the
        pipette vanishes the family is followed by multiple shooting, about 30 times the work of a
        single-shooting step (the red cell from mu = 2.23 to its end at 3.0338: 4 min of wall time
        on a 2-core machine at load 7); a family that runs out of time there ends with the
        end extrapolated like sqrt(P_c + 1) from the points found ("~" and "followed to ..." in
        the message), located only when the time suffices.
    initial : sequence of 4 floats, optional
        Start ``(P_c, tau_0, a_cap, a_t)`` for a Newton solve at the target parameters instead of
        the fluid start (``tau_0``: pole tension).
    profile_points : int
        Samples of the cap and of the free region in the returned profile (>= 3).

    Returns
    -------
    list of Equilibrium
        Every equilibrium reached from a fluid equilibrium (or from ``initial``), distinct, ordered
        by free area. ``info`` holds iterations, residual, tolerance, history, cap_model,
        pole_tension, continuation_steps, path, branch (the unduloid branch of the fluid start,
        as cmc and fe report it) and family (the index of the fluid start).

    Raises
    ------
    InfeasibleGeometry
        Every family ended without an equilibrium at the target (the capsule cannot seal, the
        tension in the pipette vanishes, the neck closes, a fold before the target;
        ``family_end`` and ``family_ends`` name the ends, located along the arc length), or
        there is no fluid start.
    NotConverged
        Nothing found and a family failed numerically or was not finished within the time
        limit (``history``: residuals).
    """
    check_cap_model(cap)
    if profile_points < 3:
        raise ValueError("profile_points must be >= 3")
    rtol = rtol_for(tol)
    deadline = time.monotonic() + time_limit
    shooter = Shooter(problem, cap=cap, rtol=rtol, deadline=deadline)
    try:
        if initial is not None:
            history: list[float] = []
            shooter.iterations_left = max_iterations
            try:
                x, norm, its = shooter.newton(np.asarray(initial, dtype=float), tol, NEWTON_ITERATIONS, history)
            except IterationsExhausted:
                raise NotConverged(_budget_message(max_iterations, history), history) from None
            found = [(x, norm, its, 0, history, dict(path="Newton from the given unknowns"))]
            warnings = []
        else:
            found, warnings = _from_fluid_starts(problem, shooter, tol, max_iterations, deadline, time_limit)
    except DeadlinePassed:
        raise NotConverged(f"shooting: time limit of {time_limit:g} s reached") from None
    shooter.deadline = math.inf
    shooter.set_problem(problem)
    equilibria, unsealed = [], []
    for x, norm, its, steps, history, origin in found:
        try:
            families.check_sealed(problem, x[0], (x[3] - x[2]) / (2.0 * math.pi))
        except InfeasibleGeometry as exc:
            unsealed.append(exc)  # outside the model; the other families' equilibria still count
            continue
        if not distinct(equilibria, x[:4], rtol=1e-7, atol=1e-9):
            continue
        equilibria.append(_equilibrium(shooter if len(x) == 4 else _shooter_for(x, problem, cap, rtol), x, dict(
            iterations=its, residual=norm, tolerance=tol, history=history, cap_model=cap,
            continuation_steps=steps, rtol=rtol, evaluations=shooter.evaluations,
            warnings=list(warnings), **origin), profile_points))
    if not equilibria:
        raise unsealed[0]
    equilibria.sort(key=lambda e: e.free_area)
    return equilibria


def _shooter_for(x, problem: Problem, cap: str, rtol: float) -> Shooter:
    """The shooter whose unknowns ``x`` are: single shooting (4 unknowns) or the segmented cap
    (:mod:`femcapsule.multishoot` with its default segments)."""
    if len(x) == 4:
        return Shooter(problem, cap=cap, rtol=rtol)
    if len(x) != SegmentedShooter(problem, cap=cap, rtol=rtol).size:
        raise ValueError(f"{len(x)} unknowns: not those of a SegmentedShooter with the default segments")
    return SegmentedShooter(problem, cap=cap, rtol=rtol)


def _budget_message(max_iterations, history):
    last = f"{history[-1]:.3e}" if history else "n/a"
    return f"shooting: not converged within max_iterations = {max_iterations} Newton iterations (last residual {last})"


def _fluid_problem(problem: Problem) -> tuple[Problem, float]:
    """A mu = 0, volume-constrained problem with a sealed equilibrium: (problem, its volume).

    The target volume if it is fluid-feasible, else the nearest feasible volume moved 1 % into
    the feasible range of its branch.
    """
    fluid = replace(problem, mu=0.0, pressureless=False, reference=problem.reference)
    try:
        cmc.solve(fluid)
        return fluid, problem.volume
    except InfeasibleGeometry:
        if problem.mu == 0.0 and not problem.pressureless:
            raise  # the fluid problem is the problem: cmc's verdict is exact
        ranges = cmc.feasible_volume_ranges(fluid)
        if not ranges:
            raise
    best = min(ranges, key=lambda r: min(abs(problem.volume - r[1]), abs(problem.volume - r[2])))
    _, lo, hi = best
    volume = lo + 0.01 * (hi - lo) if abs(problem.volume - lo) < abs(problem.volume - hi) else hi - 0.01 * (hi - lo)
    return replace(fluid, volume=volume), volume


def _from_fluid_starts(problem: Problem, shooter: Shooter, tol, max_iterations, clock_end, time_limit):
    """Continue each fluid equilibrium to the target; returns (converged ones, warnings).

    Each fluid start is one family (:func:`_follow`), run within its share of the time limit
    (:class:`femcapsule.meridian.FamilyClock`). Raises the InfeasibleGeometry of the families'
    ends when none converged and all ended physically, NotConverged otherwise.
    """
    try:
        fluid, fluid_volume = _fluid_problem(problem)
    except InfeasibleGeometry as exc:
        if problem.mu == 0.0 and not problem.pressureless:
            raise
        raise InfeasibleGeometry(f"{exc} (and no fluid start for the sheared problem)") from None
    if problem.mu == 0.0 and problem.pressureless:
        raise InfeasibleGeometry("no equilibrium: the pressure-less state (Pc = 0) needs a shear modulus mu > 0")
    starts = cmc.solve(fluid)
    results, failures, infeasible = {}, {}, {}
    clock = FamilyClock(len(starts), time_limit, clock_end)
    for family, deadline in clock.families():
        shooter.deadline = deadline
        try:
            kind, outcome = _follow(problem, shooter, starts[family], family, fluid_volume, tol, max_iterations)
        except DeadlinePassed as exc:
            clock.timed_out(family, str(exc))
            continue
        failures.pop(family, None)
        infeasible.pop(family, None)
        {"ok": results, "infeasible": infeasible, "failed": failures}[kind][family] = outcome
    shooter.deadline = math.inf  # what was found is kept: building its profile is not timed
    if results:
        return [results[k] for k in sorted(results)], clock.warnings()
    ends = [infeasible[k] for k in sorted(infeasible)]
    if clock.unfinished:
        raise clock.not_converged(METHOD, [e.message for e in ends])
    if ends:
        raise families.combined_error(ends)
    exc = failures[min(failures)]
    raise NotConverged(str(exc), exc.history)


# --------------------------------------------------------------------------------------------
# one family: the internal paths (shear modulus, volume, fixed P_c), each by the one continuation
# --------------------------------------------------------------------------------------------
def _setter(shooter: Shooter, params):
    """``at(lam)`` of a path: puts ``params(lam)`` into ``shooter``."""
    def at(lam):
        shooter.params = params(lam)
    return at


def _segmented(shooter: Shooter) -> SegmentedShooter:
    """A SegmentedShooter of the same problem, tolerance, deadline and Newton budget."""
    out = SegmentedShooter(shooter.problem, cap=shooter.cap, rtol=shooter.rtol, deadline=shooter.deadline)
    out.params, out.iterations_left, out.evaluations = shooter.params, shooter.iterations_left, shooter.evaluations
    return out


def _continue(shooter: Shooter, x, at, start: float, target: float, tol, history, targets=(), tension_watch=True):
    """Continue the solution ``x`` (full unknowns, solving at ``lam = start``) along ``at(lam)``
    towards ``target``: the :class:`femcapsule.arclength.Branch`, bounded by [start, target]
    (a family that turns back and returns to ``start`` ends there as "range_end")."""
    family = Family(shooter, at, x, lam_scale=max(abs(target - start), 1e-300) / LAM_SPAN, tolerance=tol,
                    history=history, pressure_event=False)
    x0 = family.start(start, x)
    direction = 1.0 if target >= start else -1.0
    watch = _watch(shooter.params.fixed_pressure is not None, abs(target - start), direction, target,
                   tension=tension_watch)
    return arclength.continue_family(family, x0, start, direction=direction, bounds=(start, target), targets=targets,
                                     first_step=FIRST_STEP, max_step=MAX_STEP, min_step=MIN_STEP, max_steps=MAX_STEPS,
                                     fold_tol=LOCATE_TOL, progress=watch)


def _reached(branch, target: float) -> bool:
    """Whether ``branch`` ended at ``target`` (its range end, solved at exactly that value)."""
    end = branch.end
    return end is not None and end.kind == "range_end" and end.point.lam == target


def _path_points(branch):
    """(lam, P_c, Lcyl) of the accepted points of a branch (P_c None on a fixed-P_c path)."""
    return [(p.lam, p.data.pressure, p.data.cylinder_length) for p in branch.points if p.data is not None]


def _follow(problem: Problem, shooter: Shooter, eq: Equilibrium, family: int, fluid_volume: float, tol,
            max_iterations):
    """The family from the fluid equilibrium ``eq`` (fluid start ``family``), followed to the target.

    Stages, each one continuation (:func:`_continue`): (A) shear modulus 0 -> mu at the fluid
    start's volume; (B) if the fluid start needed another volume, that volume -> the target
    volume; (C) pressure-less problems: P_c held fixed (volume free) and lowered to 0. Where a
    stage ends before its target the end is the family's: a located event (Lcyl = 0, P_c + 1 ->
    0, the neck closing), the first fold, or what :func:`femcapsule.families.classify_end` reads
    from the points of a stage that stalled. Returns ``("ok", (x, norm, iterations, steps,
    history, origin))``, ``("infeasible", FamilyEnd)`` or ``("failed", NotConverged)``; raises
    ``DeadlinePassed`` when the deadline passed before the family showed how it ends.
    """
    mu, volume = problem.mu, problem.volume
    rp3 = problem.pipette_radius_um**3
    mu_parameter = families.shear_modulus(problem)
    volume_parameter = families.Parameter("V", "volume", " um^3", rp3)
    origin = f"family from fluid start {family}"
    history: list[float] = []
    x = np.array([eq.internal_pressure_ratio, eq.internal_pressure_ratio + 1.0, HEMISPHERE_AREA, eq.wall_exit])
    steps = 0
    shooter.iterations_left = max_iterations
    # each stage's path: ``params(lam)`` what the shooter solves at the path's value lam
    stages = [("shear", lambda lam: Parameters(lam, fluid_volume, None), 0.0, mu, mu_parameter)]
    if volume != fluid_volume:
        stages.append(("volume", lambda lam: Parameters(mu, lam, None), fluid_volume, volume, volume_parameter))
    if problem.pressureless:
        stages.append(("pressure", lambda lam: Parameters(mu, volume, lam), None, 0.0, None))
    path = []
    for name, params, start, target, parameter in stages:
        if name == "pressure":
            start = float(x[0])
        if start == target:
            continue
        try:
            branch = _continue(shooter, x, _setter(shooter, params), start, target, tol, history)
            steps += len(branch.points) - 1
            cause = branch.end.cause if branch.end is not None else None
            single = None
            if isinstance(cause, TensionEnding) and shooter.cap == "free" and len(x) == 4:
                # the cap gets ill-conditioned as the tension vanishes: go on from the last point
                # with both regions by multiple shooting, which locates the end (or reaches the target)
                single, shooter = branch, _segmented(shooter)
                last = branch.points[-1]
                x = shooter.extend(last.data.x)
                branch = _continue(shooter, x, _setter(shooter, params), last.lam, target, tol, history,
                                   tension_watch=False)
                steps += len(branch.points) - 1
                if isinstance(branch.end.cause, (DeadlinePassed, IterationsExhausted)):
                    # out of time or iterations on the way: the end as the points so far show it
                    # (sqrt(P_c + 1) extrapolated, families.classify_end rule 3), as before
                    points = _path_points(single) + _path_points(branch)[1:]
                    physics = families.classify_end(points, target, parameter, stalled_at=points[-1][0],
                                                    rp_um=problem.pipette_radius_um)
                    if physics is not None:
                        # say that the end was extrapolated, not located, and why (a longer time
                        # limit or more iterations locate it)
                        ran_out = ("time limit" if isinstance(branch.end.cause, DeadlinePassed)
                                   else "max_iterations")
                        note = (f"extrapolated, not located: the {ran_out} was reached while multiple shooting "
                                f"followed the family to its end; {origin}")
                        return "infeasible", families.labelled(physics, note)
        except (TrialFailed, IterationsExhausted, np.linalg.LinAlgError) as exc:
            return "failed", NotConverged(f"shooting: the {name} continuation of the {origin} cannot start ({exc})",
                                          history)
        if _reached(branch, target):
            x = branch.end.point.data.x
            path.append(name)
            continue
        end = _stage_end(name, branch, target, parameter, problem, family)
        if end is not None:
            return "infeasible", end
        cause = branch.end.cause if branch.end is not None else None
        last = branch.points[-1]
        reached = _show_reached(name, last, parameter, target)
        if isinstance(cause, DeadlinePassed):
            raise DeadlinePassed(reached) from None
        if isinstance(cause, IterationsExhausted):
            # the iterations ran out on the way: say how far the family got, not the residual of
            # whichever corrector step was interrupted (it is no measure of the answer)
            return "failed", NotConverged(
                f"shooting: the {origin} was not followed to the target within max_iterations = "
                f"{max_iterations} Newton iterations ({reached})", history)
        note = branch.end.note if branch.end is not None else ""
        return "failed", NotConverged(
            f"shooting: the {name} continuation of the {origin} stalled ({reached}; {note})", history)
    shooter.params = Parameters(mu, volume, 0.0 if problem.pressureless else None)
    f, _ = shooter.residual(x)
    norm = float(np.max(np.abs(f)))
    done = {"shear": "in mu", "volume": "in the volume", "pressure": "in Pc to 0"}
    how = "fluid start continued " + ", then ".join(done[n] for n in path) if path else "fluid start"
    return "ok", (x, norm, max_iterations - shooter.iterations_left, steps, history,
                  dict(branch=eq.info.get("branch"), family=family, path=how))


def _show_reached(name: str, point, parameter, target) -> str:
    """How far a stage got (its last accepted point), for messages."""
    if name == "pressure":
        return f"followed to Pc/Pp = {point.lam:.4g} of 0"
    return f"followed to {parameter.show(point.lam, False)} of {parameter.show(target, False)}"


def _stage_end(name, branch, target, parameter, problem, family):
    """The FamilyEnd of a stage that did not reach its target, or None (a numerical failure)."""
    origin = f"family from fluid start {family}"
    end = branch.end
    folds = [e for e in branch.events if e.kind == "fold"]
    if end is not None and isinstance(end.cause, RunsAway):
        at = float(end.point.lam)
        if name == "volume":
            rp3 = problem.pipette_radius_um**3
            return families.FamilyEnd(families.FOLD, at, (
                f"no equilibrium: the capsule cannot take the volume {target * rp3:.4f} um^3 (the family "
                f"from fluid start {family} approaches {at * rp3:.4f} um^3, Pc/Pp -> infinity)"))
        return None
    if end is not None and end.kind in ENDS and not folds:
        if name == "pressure":
            return families.FamilyEnd(end.kind, None, (
                f"no pressure-less equilibrium on the {origin}: lowering Pc/Pp, the family ends at "
                f"Pc/Pp = {end.point.lam:.4g} ({end.kind.replace('_', ' ')})"))
        return families.labelled(families.from_event(end.kind, float(end.point.lam), parameter, target), origin)
    if folds:
        at = float(folds[0].point.lam)
        if name == "shear":
            return families.labelled(families.from_event(families.FOLD, at, parameter, target), origin)
        if name == "pressure":
            return families.FamilyEnd(families.FOLD, None, (
                f"no pressure-less equilibrium on the {origin}: Pc/Pp cannot be lowered below about "
                f"{at:.4g} (fold of the continued family)"))
        rp3 = problem.pipette_radius_um**3
        return families.FamilyEnd(families.FOLD, at, (
            f"no equilibrium: the capsule cannot take the volume {target * rp3:.4f} um^3 (the family "
            f"from fluid start {family} turns back at {at * rp3:.4f} um^3)"))
    if name == "pressure":
        return None
    # the stage stalled (or was interrupted): what its points say
    physics = families.classify_end(_path_points(branch), target, parameter, stalled_at=branch.points[-1].lam,
                                    rp_um=problem.pipette_radius_um)
    return families.labelled(physics, origin) if physics is not None else None


# --------------------------------------------------------------------------------------------
# any equilibrium: continued in a scene parameter, or verified
# --------------------------------------------------------------------------------------------
def unknowns_of(eq: Equilibrium) -> np.ndarray:
    """The shooting unknowns ``(P_c, tau_0, a_cap, a_t)`` of an equilibrium of any method
    (``tau_0``: the cap's pole tension tau_m(0), from the profile where the method does not
    report it; P_c + 1 on a hemisphere cap)."""
    pole = eq.info.get("pole_tension")
    if pole is None:
        cap = eq.profile.select(CAP)
        pole = float(cap.tau_m[0]) if cap.a.size and cap.a[0] == 0.0 else eq.internal_pressure_ratio + 1.0
    return np.array([eq.internal_pressure_ratio, pole, eq.cap_area, eq.wall_exit], dtype=float)


def verify(eq: Equilibrium, tol: float = 1e-10, *, max_iterations: int = NEWTON_ITERATIONS,
           profile_points: int = 201) -> Equilibrium:
    """The shooting solution of ``eq``'s own Problem by Newton from ``eq``'s unknowns.

    The independent check of an equilibrium found by another method (every point of an FE map):
    same Problem, same cap model (``eq.info.cap_model``, default "free"), Newton to ``tol``
    (max-norm of the shooting residuals) from :func:`unknowns_of`. The result is returned as
    found, sealed or not (compare it with ``eq``). NotConverged if Newton does not converge within
    ``max_iterations`` iterations.
    """
    cap = eq.info.get("cap_model") or "free"
    shooter = Shooter(eq.problem, cap=cap, rtol=rtol_for(tol))
    history: list[float] = []
    try:
        try:
            x, norm, its = shooter.newton(unknowns_of(eq), tol, max_iterations, history)
        except (NotConverged, TrialFailed):
            if cap != "free" or eq.internal_pressure_ratio + 1.0 >= families.TENSION_END:
                raise
            # where the tension vanishes the whole cap cannot be integrated (femcapsule.multishoot):
            # the node states of the segmented shooter from eq's profile
            shooter = SegmentedShooter(eq.problem, cap=cap, rtol=rtol_for(tol))
            history.clear()
            x, norm, its = shooter.newton(shooter.unknowns_from(unknowns_of(eq), eq.profile), tol, max_iterations,
                                          history)
    except TrialFailed as exc:      # a Jacobian trial that cannot be integrated (a neck pinching)
        raise NotConverged(f"shooting: Newton from the {eq.method} equilibrium failed: {exc}", history) from None
    return _equilibrium(shooter, x, dict(
        iterations=its, residual=norm, tolerance=tol, history=history, cap_model=cap, rtol=shooter.rtol,
        evaluations=shooter.evaluations, branch=eq.info.get("branch"), family=eq.info.get("family"),
        path=f"Newton from the {eq.method} equilibrium's unknowns"), profile_points)


def follow(scene, key: str, start: Equilibrium, *, bounds, direction: float, targets=(), tol: float = 1e-10,
           cap: str | None = None, max_steps: int = 400, max_step: float = MAX_STEP, progress=None):
    """Follow the family of ``start`` in the scene parameter ``key`` through folds.

    Parameters
    ----------
    scene : Scene
        The scene ``start`` is an equilibrium of (at the parameter's value in the scene).
    key : str
        A key of :data:`femcapsule.parameters.PARAMETERS` (contact.diameter, sphere.diameter,
        capsule.volume, capsule.area, capsule.shear_modulus, pipette.suction) or its short name.
    start : Equilibrium
        An equilibrium of ``scene`` by any method; its unknowns (:func:`unknowns_of`) start a
        Newton solve by shooting at the scene's value (NotConverged if it fails).
    bounds : (float, float)
        The parameter's range, in its canonical unit (um, um^3, um^2, mN/m, Pa).
    direction : float
        Sign of the first change of the parameter.
    targets : sequence of float
        Values at which every passage of the family gives an output point (``Branch.outputs``).
    tol : float
        Newton / corrector tolerance (integrator ``rtol = tol / 100``).
    cap : "free" or "hemisphere", optional
        Default: the scene's ``[solver] cap``.
    progress : callable, optional
        ``progress(point)`` after each accepted step.

    Returns
    -------
    femcapsule.arclength.Branch
        Points with ``lam`` the parameter value and ``data`` a :class:`femcapsule.shooter.Solution`
        (:func:`equilibrium_at` builds the Equilibrium); located events: "fold", "cannot_seal",
        "pipette_tension_vanishes", "neck_closing" (terminal), "pressure_zero"; the end
        ("range_end", a terminal event, "stalled", "max_steps", "interrupted"). Two ends are
        read rather than located: P_c + 1 < families.TENSION_END and falling ends the branch as
        "pipette_tension_vanishes" at its last point, the note giving the extrapolated value
        (:class:`TensionEnding` its ``cause``); P_c running off to infinity while the parameter
        stalls ends it as "interrupted" (cause :class:`RunsAway`).
    """
    param = parameters.parameter(key)
    base = scene.problem()
    cap = cap or scene.solver.cap
    check_cap_model(cap)
    shooter = Shooter(base, cap=cap, rtol=rtol_for(tol))
    lam0 = param.value(scene)
    history: list[float] = []
    x, _, _ = shooter.newton(unknowns_of(start), tol, NEWTON_ITERATIONS, history)

    def at(lam):
        shooter.set_problem(base if lam == lam0 else parameters.problem_at(scene, param, lam, base))

    scale = SCENE_SCALE * max(abs(lam0), *(abs(b) for b in bounds), 1e-300)
    family = Family(shooter, at, x, lam_scale=scale, tolerance=tol)
    watch = _watch(shooter.params.fixed_pressure is not None, abs(bounds[1] - bounds[0]))

    def step(point):
        watch(point)
        if progress is not None:
            progress(point)

    branch = arclength.continue_family(family, family.start(lam0, x), lam0, direction=direction, bounds=bounds,
                                       targets=targets, first_step=0.05, max_step=max_step, min_step=MIN_STEP,
                                       max_steps=max_steps, progress=step)
    cause = branch.end.cause if branch.end is not None else None
    if isinstance(cause, TensionEnding):
        point = branch.end.point
        branch.end = arclength.Event(families.TENSION_VANISHES, point, True, (
            f"not located: Pc/Pp = {point.data.pressure:.4g} and falling at {param.show(point.lam)}, the end "
            f"extrapolated like sqrt(Pc/Pp + 1) to {param.show(cause.at)} (the shooting problem is ill-conditioned "
            f"as the tension vanishes)"), cause=cause)
    elif isinstance(cause, RunsAway):
        branch.end.note = f"Pc/Pp -> infinity: {cause}"
    return branch


def equilibrium_at(point, *, profile_points: int = 201, info=None) -> Equilibrium:
    """The Equilibrium of a continued point (an :class:`femcapsule.arclength.Point` of a shooting
    branch, or its :class:`femcapsule.shooter.Solution`): both regions re-integrated at the
    integrator tolerance the point was found with."""
    solution: Solution = getattr(point, "data", point)
    shooter = _shooter_for(solution.x, solution.problem, solution.cap, solution.rtol)
    return _equilibrium(shooter, solution.x, dict(info or {}, cap_model=solution.cap), profile_points)


# --------------------------------------------------------------------------------------------
# the returned equilibrium
# --------------------------------------------------------------------------------------------
def _equilibrium(shooter: Shooter, x, info, points) -> Equilibrium:
    """The Equilibrium of the solution ``x``: both regions re-integrated with dense output (the cap
    segment by segment for a :class:`femcapsule.multishoot.SegmentedShooter`)."""
    problem = shooter.problem
    cap = shooter.cap_samples(x, points) if shooter.cap == "free" else None
    a, y, free_reach = shooter.free_samples(x, points)
    if isinstance(shooter, SegmentedShooter):
        info = dict(info, segments=[shooter.segments, shooter.free_segments])
    return equilibrium(problem, METHOD, shooter.ref, shooter.params.mu, x[:4], cap, (a, y), free_reach, info, points)
