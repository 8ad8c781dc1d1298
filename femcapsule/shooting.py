"""Shooting solver: the meridian ODE integrated region by region, Newton on the end conditions.

An independent reference for the finite-element solver. The equations, the state
``(r, theta, z, T, V, s)``, the regions, the unknowns ``x = (P_c, tau_0, a_cap, a_t)`` and the
pole series are those of :mod:`femcapsule.meridian` (shared with the collocation solver
:mod:`femcapsule.bvp`). Here they are integrated with a tight-tolerance explicit Runge-Kutta
method (``solve_ivp``, DOP853, relative tolerance ``rtol = tol / 100``, 1e-12 by default) and the
unknowns solved for with a damped Newton method whose Jacobian is formed by forward differences
(exactly, where it is available).

The shooting problem itself (integration, residuals, Newton, pseudo-arclength paths) is
:mod:`femcapsule.shooter`; this module starts it from the fluid equilibria, says how each family
ends (:mod:`femcapsule.families`) and returns the equilibria. With ``cap="hemisphere"`` the
profile reports ``tau_m = P_c + 1`` in the cap, the exact axial balance on a hemisphere, and
``tau_phi`` from the shear law.

Start and continuation
----------------------
The fluid solution (:mod:`femcapsule.cmc`, exact for ``mu = 0``) gives ``x``; the Newton method
is tried directly at the target ``mu`` and, if that fails, the solution is continued from
``mu = 0`` by pseudo-arclength continuation (through folds, which are reported). When the fluid
problem has no sealed equilibrium but ``mu > 0``, the volume is continued too, from the nearest
fluid-feasible volume. The pressure-less variant is reached from the volume-constrained solution
by continuing the fixed ``P_c`` to 0. Each fluid start is one *family*; the families share the
time limit (:class:`femcapsule.meridian.FamilyClock`): one that runs out of time is reported in
the warnings of the equilibria the others found.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np

from . import cmc, families
from .errors import InfeasibleGeometry, NotConverged
from .geometry import HEMISPHERE_AREA, Problem
from .meridian import POLE_START, FamilyClock, check_cap_model, distinct, equilibrium
from .result import Equilibrium
from .shooter import (NEWTON_ITERATIONS, DeadlinePassed, IterationsExhausted, Parameters, Shooter, TurnsBack,
                      follow_path)

METHOD = "shooting"


def _trace_points(trace, value_of):
    """(value, P_c, Lcyl) of the solutions of a shooting continuation trace."""
    return [(value_of(t), x[0], (x[3] - x[2]) / (2.0 * math.pi)) for t, x in trace]


# --------------------------------------------------------------------------------------------
# public entry point
# --------------------------------------------------------------------------------------------
def solve(problem: Problem, *, tol: float = 1e-10, cap: str = "free", max_iterations: int = 100,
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
        Newton iterations (Jacobian evaluations) allowed for each fluid start, summed over the
        direct attempt and all continuation steps, rejected ones included.
    time_limit : float
        Wall-clock seconds for the whole call, shared by the fluid starts (each family an equal
        share of the time left; one stopped by its share is retried with what is left at the
        end). Equilibria found are returned even if another family was not finished (the warning
        "the family from fluid start k was not finished within the time limit of T s" in their
        ``info.warnings``); NotConverged only when nothing was found.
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
        pole_tension, continuation_steps, branch (index of the fluid start).

    Raises
    ------
    InfeasibleGeometry
        Every family ended without an equilibrium at the target (the capsule cannot seal, the
        tension in the pipette vanishes, a fold before the target; ``family_end`` and
        ``family_ends`` name the ends), or there is no fluid start.
    NotConverged
        Nothing found and a family failed numerically or was not finished within the time
        limit (``history``: residuals).
    """
    check_cap_model(cap)
    if profile_points < 3:
        raise ValueError("profile_points must be >= 3")
    rtol = min(max(tol / 100.0, 3e-14), 1e-6)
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
            found = [(x, norm, its, 0, history, None)]
            warnings = []
        else:
            found, warnings = _from_fluid_starts(problem, shooter, tol, max_iterations, deadline, time_limit)
    except DeadlinePassed:
        raise NotConverged(f"shooting: time limit of {time_limit:g} s reached") from None
    shooter.deadline = math.inf
    shooter.params = Parameters(problem.mu, problem.volume, 0.0 if problem.pressureless else None)
    equilibria, unsealed = [], []
    for x, norm, its, steps, history, branch in found:
        try:
            families.check_sealed(problem, x[0], (x[3] - x[2]) / (2.0 * math.pi))
        except InfeasibleGeometry as exc:
            unsealed.append(exc)  # outside the model; the other families' equilibria still count
            continue
        if not distinct(equilibria, x, rtol=1e-7, atol=1e-9):
            continue
        equilibria.append(_equilibrium(shooter, x, dict(
            iterations=its, residual=norm, tolerance=tol, history=history, cap_model=cap,
            continuation_steps=steps, branch=branch, rtol=rtol, evaluations=shooter.evaluations,
            warnings=list(warnings)), profile_points))
    if not equilibria:
        raise unsealed[0]
    equilibria.sort(key=lambda e: e.free_area)
    return equilibria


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
    for branch, deadline in clock.families():
        shooter.deadline = deadline
        try:
            kind, outcome = _follow(problem, shooter, starts[branch], branch, fluid_volume, tol, max_iterations)
        except DeadlinePassed as exc:
            clock.timed_out(branch, str(exc))
            continue
        failures.pop(branch, None)
        infeasible.pop(branch, None)
        {"ok": results, "infeasible": infeasible, "failed": failures}[kind][branch] = outcome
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


def _follow(problem: Problem, shooter: Shooter, eq: Equilibrium, branch: int, fluid_volume: float, tol,
            max_iterations):
    """The family from the fluid equilibrium ``eq`` (fluid start ``branch``), followed to the target.

    Stages: (A) shear modulus 0 -> mu at the fluid start's volume; (B) if the fluid start needed
    another volume, that volume -> the target volume; (C) pressure-less problems: P_c held fixed
    (volume free) and lowered to 0. A fold in (B) or (C) means the target is out of reach of
    the family. Returns ``("ok", (x, norm, iterations, steps, history, branch))``,
    ``("infeasible", FamilyEnd)`` or ``("failed", NotConverged)``; raises ``DeadlinePassed`` when the
    deadline passed before the family showed how it ends.
    """
    mu, volume = problem.mu, problem.volume
    rp3 = problem.pipette_radius_um**3
    mu_parameter = families.shear_modulus(problem)
    origin = f"family from fluid start {branch}"
    history: list[float] = []
    x = np.array([eq.internal_pressure_ratio, eq.internal_pressure_ratio + 1.0, HEMISPHERE_AREA, eq.wall_exit])
    its = steps = 0
    shooter.iterations_left = max_iterations
    name = "shear"

    def reached() -> str:
        # how far the current stage got: its last solution
        if not shooter.trace:
            return "not started"
        t, x_reached = shooter.trace[-1]
        return "followed to " + {
            "shear": f"{mu_parameter.show(t * mu, False)} of {mu_parameter.show(mu, False)}",
            "volume": f"volume {(fluid_volume + t * (volume - fluid_volume)) * rp3:.4f} um^3 of {volume * rp3:.4f} um^3",
            "pressure": f"Pc/Pp = {x_reached[0]:.4g} of 0"}[name]

    def verdict():
        # the physics of a path that could not be followed to its end (None: numerical failure)
        if name == "shear" and shooter.params.fixed_pressure is None:
            return families.classify_end(_trace_points(shooter.trace, lambda t: t * mu), mu, mu_parameter,
                                         rp_um=problem.pipette_radius_um)
        if name == "volume" and shooter.params.fixed_pressure is None:
            return families.classify_end(
                _trace_points(shooter.trace, lambda t: fluid_volume + t * (volume - fluid_volume)), volume,
                families.Parameter("V", "volume", " um^3", rp3), rp_um=problem.pipette_radius_um)
        return None

    try:
        stages = [("shear", lambda t: Parameters(t * mu, fluid_volume, None))]
        if volume != fluid_volume:
            stages.append(("volume", lambda t: Parameters(mu, fluid_volume + t * (volume - fluid_volume), None)))
        if problem.pressureless:
            stages.append(("pressure", None))
        for name, path in stages:
            if name == "pressure":
                p_start = float(x[0])
                path = lambda t: Parameters(mu, volume, (1.0 - t) * p_start)  # noqa: E731
            x, norm, i, n = follow_path(shooter, x, path, tol, NEWTON_ITERATIONS, history)
            its, steps = its + i, steps + n
        return "ok", (x, norm, its, steps, history, branch)
    except TurnsBack as exc:
        physics = verdict()
        if physics is not None:
            return "infeasible", families.labelled(physics, origin)
        if name == "shear" and not exc.asymptote:
            # a genuine fold in mu with the capsule sealed: the family has no solution beyond it
            return "infeasible", families.labelled(families.fold(
                exc.fold_t * mu, mu_parameter, f", before the target {mu_parameter.show(mu, False)}"), origin)
        if name == "shear":
            return "failed", NotConverged(
                f"shooting: the family from fluid start {branch} runs off near "
                f"{mu_parameter.show(exc.fold_t * mu)} before reaching {mu_parameter.show(mu, False)}", history)
        if problem.pressureless:
            return "infeasible", families.FamilyEnd(families.FOLD, None, (
                f"no pressure-less equilibrium on the family from fluid start {branch}: Pc/Pp cannot be "
                f"lowered below about {exc.fold_x[0]:.4g} ({exc.kind} of the continued family)"))
        at = fluid_volume + exc.fold_t * (volume - fluid_volume)
        return "infeasible", families.FamilyEnd(families.FOLD, at, (
            f"no equilibrium: the capsule cannot take the volume {volume * rp3:.4f} um^3 (the family "
            f"from fluid start {branch} {'approaches' if exc.asymptote else 'turns back at'} "
            f"{at * rp3:.4f} um^3{', Pc/Pp -> infinity' if exc.asymptote else ''})"))
    except (NotConverged, IterationsExhausted, DeadlinePassed) as exc:
        physics = verdict()
        if physics is not None:
            return "infeasible", families.labelled(physics, origin)
        if isinstance(exc, DeadlinePassed):
            raise DeadlinePassed(reached()) from None
        if isinstance(exc, NotConverged):
            return "failed", exc
        # the iterations ran out on the way: say how far the family got, not the residual of
        # whichever corrector step was interrupted (it is no measure of the answer)
        return "failed", NotConverged(
            f"shooting: the family from fluid start {branch} was not followed to the target within "
            f"max_iterations = {max_iterations} Newton iterations ({reached()})", history)


# --------------------------------------------------------------------------------------------
# the returned equilibrium
# --------------------------------------------------------------------------------------------
def _equilibrium(shooter: Shooter, x, info, points) -> Equilibrium:
    """The Equilibrium of the solution ``x``: both regions re-integrated with dense output."""
    problem = shooter.problem
    p_c, pole_tension, a_cap, a_t = x
    cap = None
    if shooter.cap == "free":
        cap_sol = shooter.integrate_cap(p_c, pole_tension, a_cap, dense=True)
        u = np.linspace(POLE_START, math.sqrt(a_cap), points - 1)
        y = cap_sol.sol(u)
        y[:, -1] = cap_sol.y[:, -1]
        cap = (u * u, y)
    free_sol = shooter.integrate_free(p_c, a_t, dense=True)
    a = np.linspace(a_t, problem.rim_area, points)
    y = free_sol.sol(a)
    y[:, 0], y[:, -1] = free_sol.y[:, 0], free_sol.y[:, -1]
    # the farthest reach: the samples, the rim and every point where the meridian turns back
    free_reach = max(float(np.max(y[2])), float(free_sol.y[2, -1]), *(float(e[2]) for e in free_sol.y_events[2]))
    return equilibrium(problem, METHOD, shooter.ref, shooter.params.mu, x, cap, (a, y), free_reach, info, points)
