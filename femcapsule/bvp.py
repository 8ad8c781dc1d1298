"""Collocation solver: the shear-membrane equilibrium as one ``scipy.integrate.solve_bvp`` problem.

The baseline a user would reach for, kept as a second independent check of the shooting and
finite-element solvers. The equations, state variables, pole series and unknowns are those of
:mod:`femcapsule.meridian` (shared with :mod:`femcapsule.shooting`; dimensionless as in
:mod:`femcapsule.geometry`); what differs is the numerics: 4th-order Lobatto IIIA collocation
with adaptive mesh refinement (``solve_bvp``) instead of Runge-Kutta shooting, with the
right-hand side evaluated on all nodes at once.

Formulation
-----------
Each region is mapped to ``t in [0, 1]`` and the regions are stacked into one system:

* cap (rows 0-5, ``(r, theta, z, T, V, s)``): ``u = u0 + (sqrt(a_cap) - u0) t`` with
  ``u = sqrt(a)`` and ``u0 = meridian.POLE_START``; at ``t = 0`` the state equals the pole series,
  at ``t = 1`` ``r = 1``, ``theta = pi/2``;
* free region (rows 6-11, same variables): ``a = a_t + (a_rim - a_t) t``; at ``t = 0``
  ``r = 1, theta = pi/2, z = V = s = 0, T = P_c + 1``, at ``t = 1`` ``r = rc``;
* volume: ``V_cap + (a_t - a_cap)/2 + V_free - indent_volume = V`` (relative).

Unknown parameters ``p = (P_c, tau_0, a_cap, a_t)`` (``P_c`` dropped for ``pressureless``,
``tau_0, a_cap`` and the cap rows dropped for ``cap="hemisphere"``), so there are always
``n + k`` boundary conditions. The initial guess is the fluid solution (:mod:`femcapsule.cmc`)
interpolated on a uniform mesh; if the direct solve at the target ``mu`` fails (or finds an
unsealed shape), ``mu`` is continued from 0 in up to ``MAX_CONTINUATION_STEPS`` halving steps, each
started from the previous solution; where the cylinder length changes sign between two steps the
lost seal is located by the secant method on mu (:func:`_locate_crossing`). The pressure-less
variant is reached from the volume-constrained solution by lowering the fixed ``P_c`` to 0 the
same way.

Accuracy: ``solve_bvp``'s relative collocation residual ``tol`` (default 1e-8) and boundary
residual ``bc_tol = tol / 10``; the scalars are then accurate to about ``10 tol`` relative.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np
from scipy.integrate import solve_bvp

from . import cmc, families
from .errors import InfeasibleGeometry, NotConverged
from .geometry import HALF_PI, HEMISPHERE_AREA, HEMISPHERE_VOLUME, Problem
from .meridian import (POLE_START, FamilyClock, ReferenceMap, check_cap_model, distinct, equilibrium, pole_series, slopes,
                       volume_total, wall_exit_state)
from .result import CAP, FREE, Equilibrium

METHOD = "bvp"
INITIAL_NODES = 41
MAX_CONTINUATION_STEPS = 30  # solve_bvp calls per continuation (accepted and rejected steps)
MIN_CONTINUATION_STEP = 1e-4  # a step below this fraction of the path: the continuation has stalled
DIRECT_MAX_NODES = 1500  # mesh cap of the direct attempt at the target (failing is cheap: mu is continued)
FLUID_MAX_NODES = 5000  # mesh cap of the solve at mu = 0 that starts the continuation (thin necks need it)
DEFAULT_TIME_LIMIT = 15.0
STEP_MIN_NODES = 1500  # mesh cap of a continuation step: max(4 x its start mesh, this), <= max_nodes (a
# step that needs more is too long: it fails cheaply and is halved)
# locating where the seal is lost (Lcyl = 0) between two continuation steps: stop at |Lcyl| below
# LOCATE_LCYL (units of Rp; about solve_bvp's own accuracy at tol 1e-8) or a bracket narrower
# than LOCATE_WIDTH of the path, after at most LOCATE_SOLVES solve_bvp calls
LOCATE_LCYL, LOCATE_WIDTH, LOCATE_SOLVES = 1e-9, 1e-11, 30
# P_c + 1 below this and falling towards -1 before the target: the continuation hands over to
# :func:`_approach_tension_floor` (the continuation's own meshes grow to ~1e4 nodes as the cap's
# tension vanishes: each step starts from the last mesh and solve_bvp only adds nodes)
EARLY_TENSION_END = 0.1
TENSION_NODES = 401       # nodes of the fresh uniform mesh each solve of that approach starts from
TENSION_SOLVES = 20       # its budget of solve_bvp calls before the location starts


class _Timeout(Exception):
    """The wall-clock deadline passed inside a solve_bvp call (raised from the right-hand side)."""


def _region_rhs(x, y, pressure_jump, mu, ref, in_u):
    """d y / d x for one region on all nodes (y: (6, m)); x is u (cap) or a (free)."""
    return np.vstack(slopes(x, y, pressure_jump, mu, ref.radius_squared_array, in_u, np.sin, np.cos))


class _System:
    """The stacked BVP for one problem, cap model and parameter set."""

    def __init__(self, problem: Problem, cap: str, mu: float, fixed_pressure, deadline: float = math.inf):
        self.problem = problem
        self.deadline = deadline
        self.cap = cap
        self.mu = mu
        self.fixed_pressure = fixed_pressure
        self.ref = ReferenceMap(problem.reference, problem.area)
        self.u0 = POLE_START
        self.n_rows = 12 if cap == "free" else 6

    # p <-> (P_c, tau_0, a_cap, a_t)
    def unpack(self, p):
        p = list(p)
        p_c = self.fixed_pressure if self.fixed_pressure is not None else p.pop(0)
        if self.cap == "free":
            pole_tension, a_cap = p.pop(0), p.pop(0)
        else:
            pole_tension, a_cap = p_c + 1.0, HEMISPHERE_AREA
        return p_c, pole_tension, a_cap, p.pop(0)

    def pack(self, p_c, pole_tension, a_cap, a_t):
        p = [] if self.fixed_pressure is not None else [p_c]
        if self.cap == "free":
            p += [pole_tension, a_cap]
        return np.array(p + [a_t])

    def rhs(self, t, y, p):
        # one solve_bvp call on a growing mesh can take minutes: check the clock where it works
        if time.monotonic() > self.deadline:
            raise _Timeout()
        p_c, _, a_cap, a_t = self.unpack(p)
        a_rim = self.problem.rim_area
        free_rows = slice(6, 12) if self.cap == "free" else slice(0, 6)
        parts = []
        if self.cap == "free":
            big_u = math.sqrt(max(a_cap, 4.0 * self.u0**2))
            u = self.u0 + (big_u - self.u0) * t
            parts.append(_region_rhs(u, y[0:6], p_c + 1.0, self.mu, self.ref, True) * (big_u - self.u0))
        a = a_t + (a_rim - a_t) * t
        parts.append(_region_rhs(a, y[free_rows], p_c, self.mu, self.ref, False) * (a_rim - a_t))
        return np.vstack(parts)

    def bc(self, ya, yb, p):
        p_c, pole_tension, a_cap, a_t = self.unpack(p)
        out = []
        if self.cap == "free":
            start = pole_series(self.u0, p_c + 1.0, pole_tension, self.mu, self.ref.pole_curvature_squared)
            out += list(ya[0:6] - start) + [yb[0] - 1.0, yb[1] - HALF_PI]
            free_a, free_b = ya[6:12], yb[6:12]
            cap_volume = yb[4]
        else:
            free_a, free_b = ya[0:6], yb[0:6]
            cap_volume = HEMISPHERE_VOLUME
        out += list(free_a - wall_exit_state(p_c))
        out.append(free_b[0] - self.problem.contact_radius)
        if self.fixed_pressure is None:
            total = volume_total(self.problem, cap_volume, a_cap, a_t, free_b[4])
            out.append((total - self.problem.volume) / self.problem.volume)
        return np.array(out)


def _fluid_guess(system: _System, fluid_eq: Equilibrium, nodes: int):
    """Mesh, state and parameters of a fluid equilibrium, interpolated (the user's natural start)."""
    p_c = fluid_eq.internal_pressure_ratio
    tension = p_c + 1.0
    t = np.linspace(0.0, 1.0, nodes)
    rows = []
    if system.cap == "free":
        u = system.u0 + (math.sqrt(HEMISPHERE_AREA) - system.u0) * t
        cos_phi = 1.0 - u * u / HEMISPHERE_AREA  # hemisphere of radius 1: a = 2 pi (1 - cos phi)
        phi = np.arccos(np.clip(cos_phi, -1.0, 1.0))
        z = 1.0 - cos_phi
        rows.append(np.vstack([np.sin(phi), phi, z, np.sin(phi) * tension, math.pi * z * z * (1.0 - z / 3.0), phi]))
    free = fluid_eq.profile.select(FREE)
    a_t = fluid_eq.wall_exit
    a = a_t + (system.problem.rim_area - a_t) * t
    r = np.interp(a, free.a, free.r)
    theta = np.interp(a, free.a, free.theta)
    z = np.interp(a, free.a, free.z - free.z[0])
    s = np.interp(a, free.a, free.s - free.s[0])
    dv = 0.5 * r * np.sin(theta)
    volume = np.concatenate([[0.0], np.cumsum(0.5 * (dv[1:] + dv[:-1]) * np.diff(a))])
    rows.append(np.vstack([r, theta, z, r * tension, volume, s]))
    return t, np.vstack(rows), system.pack(p_c, tension, HEMISPHERE_AREA, a_t)


def _run(system, mesh, y, p, tol, max_nodes, deadline):
    if time.monotonic() > deadline:
        raise _Timeout()
    with np.errstate(all="ignore"):
        sol = solve_bvp(system.rhs, system.bc, mesh, y, p=p, tol=tol, bc_tol=tol / 10.0, max_nodes=max_nodes)
    ok = sol.status == 0 and np.all(np.isfinite(sol.y)) and np.all(np.isfinite(sol.p))
    return sol, ok


def _continue(system: _System, setter, sol_start, tol, max_nodes, deadline, history, first_step=1.0, trace=None,
              stop=None, seal_end=None, tension_end=None):
    """Move a parameter from its start value (s = 0) to the target (s = 1) by adaptive steps.

    ``setter(s)`` sets the parameter of ``system``; each step starts from the last solution with
    the parameters extrapolated along the secant of the last two. The step is halved on failure
    and doubled on success; at most ``MAX_CONTINUATION_STEPS`` solve_bvp calls, and a step below
    ``MIN_CONTINUATION_STEP`` means the continuation has stalled (NotConverged). Every solution
    found is appended to ``trace`` as ``(s, P_c, Lcyl)`` (the start included); ``stop(trace, sol)``,
    called after each accepted step, may return the FamilyEnd (femcapsule.families) that ends
    the path there (the family has visibly reached the end of the model), or raise.

    ``seal_end(s)``: when given, a step across which the cylinder length changes sign (Lcyl >= 0
    to < 0) is not interpolated: the zero is located by :func:`_locate_crossing` (secant /
    Illinois on s, each iterate a solve_bvp) and the FamilyEnd ``seal_end(s*)`` is raised there.
    ``tension_end(s)``: likewise where P_c + 1 falls through families.TENSION_FLOOR (the end of the
    family where the tension in the pipette vanishes, located the same way).
    """
    s_done, step, sol = 0.0, first_step, sol_start
    previous = None  # (s, p) of the solution before the last one: the secant predictor
    if trace is not None:
        trace.append((0.0, *_pressure_and_cylinder(system, sol.p)))
    trial_message = "no step tried"
    for _ in range(MAX_CONTINUATION_STEPS):
        s_new = min(1.0, s_done + step)
        setter(s_new)
        p_guess = sol.p
        if previous is not None:
            p_guess = sol.p + (sol.p - previous[1]) * (s_new - s_done) / (s_done - previous[0])
        # a step that needs the mesh refined more than 4 times over is too long: fail it cheaply
        nodes = min(max_nodes, max(4 * sol.x.size, STEP_MIN_NODES))
        trial, ok = _run(system, sol.x, sol.sol(sol.x), p_guess, tol, nodes, deadline)
        trial_message = trial.message
        history.append(float(np.max(trial.rms_residuals)) if trial.rms_residuals.size else math.nan)
        if ok and seal_end is not None:
            lcyl_before = _pressure_and_cylinder(system, sol.p)[1]
            lcyl_after = _pressure_and_cylinder(system, trial.p)[1]
            if lcyl_before >= 0.0 > lcyl_after:
                # both ends are on the family: the solves in between get the full mesh budget
                located = _locate_crossing(system, setter, (s_done, sol, lcyl_before), (s_new, trial, lcyl_after), tol,
                                            max_nodes, deadline, history)
                raise seal_end(located).error()
        if ok and tension_end is not None:
            floor = families.TENSION_FLOOR
            above = _pressure_and_cylinder(system, sol.p)[0] + 1.0 - floor
            below = _pressure_and_cylinder(system, trial.p)[0] + 1.0 - floor
            if above > 0.0 >= below:
                located = _locate_crossing(system, setter, (s_done, sol, above), (s_new, trial, below), tol,
                                            max_nodes, deadline, history,
                                            value=lambda p: _pressure_and_cylinder(system, p)[0] + 1.0 - floor)
                raise tension_end(located).error()
        if ok:
            previous = (s_done, sol.p)
            s_done, sol = s_new, trial
            if trace is not None:
                trace.append((s_done, *_pressure_and_cylinder(system, sol.p)))
                end = stop(trace, sol) if stop is not None and s_done < 1.0 else None
                if end is not None:
                    raise end.error()
            if s_done >= 1.0:
                return sol
            step *= 2.0
        else:
            step = 0.5 * (s_new - s_done)  # the step actually tried (it may have been cut at s = 1)
            if step < MIN_CONTINUATION_STEP:
                break
    raise NotConverged(f"bvp: continuation stalled at {s_done:.4g} of the parameter path ({trial_message})", history)


def _locate_crossing(system: _System, setter, sealed, unsealed, tol, max_nodes, deadline, history,
                      max_solves: int = LOCATE_SOLVES, value=None) -> float:
    """The path value s* in (s_a, s_b) where Lcyl (or ``value``) crosses zero, from a sealed solution
    ``(s_a, sol_a, Lcyl_a >= 0)`` and an unsealed one ``(s_b, sol_b, Lcyl_b < 0)`` of consecutive steps.

    Illinois (a secant that keeps the bracket shrinking from both sides), each iterate a solve_bvp
    started from the bracket end nearer in s with the parameters interpolated linearly; an iterate
    that fails is replaced by the bisection point. Stops when |Lcyl| <= LOCATE_LCYL or the bracket
    is narrower than LOCATE_WIDTH (relative); after ``max_solves`` solves, when a solve fails at
    both the secant and the bisection point, or when the deadline passes, it returns the secant of
    the last bracket (the seal is lost inside it). The system is left at s*.

    ``value(p)``: the function whose zero is located instead of Lcyl (>= 0 on the ``sealed`` side,
    < 0 on the other; the same stopping rules), e.g. P_c + 1 - families.TENSION_FLOOR.
    """
    value = value or (lambda p: _pressure_and_cylinder(system, p)[1])
    (sa, sol_a, la), (sb, sol_b, lb) = sealed, unsealed
    fa, fb = la, lb  # Illinois weights of the bracket's values (la, lb: the values themselves)
    side = 0
    for _ in range(max_solves):
        s = sb - fb * (sb - sa) / (fb - fa) if fb != fa else 0.5 * (sa + sb)
        if not (min(sa, sb) < s < max(sa, sb)):
            s = 0.5 * (sa + sb)
        got = None
        for trial_s in (s, 0.5 * (sa + sb)):
            near, s_near = (sol_a, sa) if abs(trial_s - sa) <= abs(trial_s - sb) else (sol_b, sb)
            other, s_other = (sol_b, sb) if near is sol_a else (sol_a, sa)
            p_guess = near.p + (other.p - near.p) * (trial_s - s_near) / (s_other - s_near)
            setter(trial_s)
            try:
                trial, ok = _run(system, near.x, near.sol(near.x), p_guess, tol, max_nodes, deadline)
            except _Timeout:
                break               # out of time: the bracket so far gives the end
            history.append(float(np.max(trial.rms_residuals)) if trial.rms_residuals.size else math.nan)
            if ok:
                got, s = trial, trial_s
                break
        if got is None:
            break
        lcyl = value(got.p)
        if abs(lcyl) <= LOCATE_LCYL:
            return s
        if lcyl >= 0.0:
            sa, sol_a, la, fa = s, got, lcyl, lcyl
            if side == 1:
                fb *= 0.5
            side = 1
        else:
            sb, sol_b, lb, fb = s, got, lcyl, lcyl
            if side == -1:
                fa *= 0.5
            side = -1
        if abs(sb - sa) <= LOCATE_WIDTH * max(abs(s), 1.0):
            break
    return sb - lb * (sb - sa) / (lb - la) if lb != la else 0.5 * (sa + sb)


class _TensionNear(Exception):
    """The shear continuation reached P_c + 1 < EARLY_TENSION_END, falling: ``sol`` the last
    solution, ``path`` its last two (s, P_c, Lcyl)."""

    def __init__(self, sol, path):
        super().__init__("the tension in the pipette is vanishing")
        self.sol, self.path = sol, path


def _fresh(sol, nodes: int = TENSION_NODES):
    """(mesh, y) of ``sol`` resampled on a uniform mesh of ``nodes`` nodes (solve_bvp refines from there)."""
    mesh = np.linspace(0.0, 1.0, nodes)
    return mesh, sol.sol(mesh)


def _approach_tension_floor(system: _System, sol, path, target_mu: float, tol, max_nodes, deadline, history,
                            trace):
    """Go on from the continuation's last solution ``sol`` (``path``: its last two (s, P_c, Lcyl),
    s = mu / target_mu, P_c + 1 falling) to where P_c + 1 falls through families.TENSION_FLOOR.

    Steps in mu aimed just beyond the floor, predicted by extrapolating sqrt(P_c + 1) linearly
    (P_c + 1 ~ c (mu* - mu)^2 near the end), no further than the target, each a solve_bvp started
    from the last solution resampled on a fresh uniform mesh (:func:`_fresh`); a failed step is
    halved; solutions are appended to ``trace``. Once a solution is at or below the floor, the
    crossing is located by :func:`_locate_crossing` on P_c + 1 - TENSION_FLOOR (Illinois,
    solve_bvp solves) and raised as the ``pipette_tension_vanishes`` FamilyEnd (InfeasibleGeometry).
    Returns the solution at the target when the family reaches it above the floor; NotConverged
    when neither happens within TENSION_SOLVES solves."""
    floor = families.TENSION_FLOOR
    pressure = lambda p: _pressure_and_cylinder(system, p)[0] + 1.0 - floor

    def set_mu(s):
        system.mu = s * target_mu

    (s0, p0, _), (s1, _, _) = path
    s_prev, g_prev = s0, p0 + 1.0 - floor
    s_done, g_done = s1, pressure(sol.p)
    step = None
    for _ in range(TENSION_SOLVES):
        if step is None:
            w0, w1 = math.sqrt(max(g_prev + floor, 0.0)), math.sqrt(max(g_done + floor, 0.0))
            if not w0 > w1:
                raise NotConverged("bvp: P_c + 1 is not falling towards the tension floor", history)
            s_floor = s_done + (w1 - math.sqrt(floor)) * (s_done - s_prev) / (w0 - w1)
            step = 1.1 * (s_floor - s_done)
        s_new = min(1.0, s_done + step)
        set_mu(s_new)
        mesh, y = _fresh(sol)
        trial, ok = _run(system, mesh, y, sol.p, tol, max_nodes, deadline)
        history.append(float(np.max(trial.rms_residuals)) if trial.rms_residuals.size else math.nan)
        if not ok:
            step *= 0.5
            continue
        g_new = pressure(trial.p)
        trace.append((s_new, *_pressure_and_cylinder(system, trial.p)))
        if g_new <= 0.0:
            located = _locate_crossing(system, set_mu, (s_done, sol, g_done), (s_new, trial, g_new), tol, max_nodes,
                                        deadline, history, value=pressure)
            parameter = families.shear_modulus(system.problem)
            raise families.tension_vanishes(located * target_mu, parameter, target_mu).error()
        if s_new >= 1.0:
            return trial
        s_prev, g_prev, s_done, g_done, sol, step = s_done, g_done, s_new, g_new, trial, None
    raise NotConverged("bvp: no solution below the tension floor found", history)


def _pressure_and_cylinder(system, p):
    p_c, _, a_cap, a_t = system.unpack(p)
    return float(p_c), float((a_t - a_cap) / (2.0 * math.pi))


def solve(problem: Problem, *, tol: float = 1e-8, cap: str = "free", max_nodes: int = 20000,
          time_limit: float = DEFAULT_TIME_LIMIT, profile_points: int = 201) -> list[Equilibrium]:
    """Equilibria of ``problem`` by collocation (``scipy.integrate.solve_bvp``).

    Parameters
    ----------
    problem : Problem
        Dimensionless problem (any ``mu >= 0``, reference shape, ``pressureless`` flag).
    tol : float
        ``solve_bvp`` relative residual tolerance (boundary conditions: ``tol / 10``).
    cap : "free" or "hemisphere"
        As in :func:`femcapsule.shooting.solve`.
    max_nodes : int
        Mesh size limit of ``solve_bvp``.
    time_limit : float
        Wall-clock seconds for the whole call, shared by the fluid starts as in
        :func:`femcapsule.shooting.solve`: equilibria found are returned with a warning naming a
        family that was not finished; NotConverged only when nothing was found.
    profile_points : int
        Samples of the cap and of the free region in the returned profile.

    Returns
    -------
    list of Equilibrium
        One per fluid equilibrium it could be continued from, distinct, ordered by free area.
        ``info``: iterations (solve_bvp calls), residual (max rms collocation residual), tolerance,
        nodes, history, cap_model, pole_tension, branch (the unduloid branch of the fluid start, as
        cmc and fe report it), family (the index of the fluid start), path, warnings.

    Raises
    ------
    InfeasibleGeometry
        No fluid start (mu = 0 without a sealed equilibrium), or every family ended without an
        equilibrium at the target (Lcyl < 0, P_c <= -1; ``family_end``, ``family_ends``).
    NotConverged
        Nothing found and solve_bvp failed on a family, or a family was not finished within the
        time limit.

    Where a family loses its seal on the way (Lcyl = 0 between two continuation steps) the value of
    mu is located by the secant method with solve_bvp solves (:func:`_locate_crossing`), so the
    end agrees with the shooting and FE continuations' to about 1e-7 relative.
    """
    check_cap_model(cap)
    end = time.monotonic() + time_limit
    if problem.pressureless and problem.mu == 0.0:
        raise InfeasibleGeometry("no equilibrium: the pressure-less state (Pc = 0) needs a shear modulus mu > 0")
    fluid = replace(problem, mu=0.0, pressureless=False, reference=problem.reference)
    starts = cmc.solve(fluid)  # InfeasibleGeometry propagates: no fluid start
    found, failures, infeasible = {}, {}, {}
    clock = FamilyClock(len(starts), time_limit, end)
    for family, deadline in clock.families():
        try:
            kind, outcome = _follow(problem, cap, starts[family], family, tol, max_nodes, deadline)
        except _Timeout as exc:
            clock.timed_out(family, str(exc))
            continue
        failures.pop(family, None)
        infeasible.pop(family, None)
        {"ok": found, "infeasible": infeasible, "failed": failures}[kind][family] = outcome
    equilibria, unsealed = [], []
    for family in sorted(found):
        system, sol, calls, history, path = found[family]
        x = system.unpack(sol.p)
        try:
            families.check_sealed(problem, x[0], (x[3] - x[2]) / (2.0 * math.pi))
        except InfeasibleGeometry as exc:
            unsealed.append(exc)  # outside the model; the other families' equilibria still count
            continue
        if not distinct(equilibria, x, rtol=1e-6, atol=1e-8):
            continue
        equilibria.append(_equilibrium(system, sol, dict(
            iterations=calls, residual=float(np.max(sol.rms_residuals)), tolerance=tol, nodes=int(sol.x.size),
            history=history, cap_model=cap, branch=starts[family].info.get("branch"), family=family, path=path,
            warnings=clock.warnings()), profile_points))
    if not equilibria:
        ends = [infeasible[k] for k in sorted(infeasible)]
        if clock.unfinished:
            raise clock.not_converged(METHOD, [e.message for e in ends])
        if ends:
            raise families.combined_error(ends)
        if unsealed:
            raise unsealed[0]
        exc = failures[min(failures)]
        raise NotConverged(str(exc), exc.history)
    equilibria.sort(key=lambda e: e.free_area)
    return equilibria


def _follow(problem: Problem, cap: str, fluid_eq: Equilibrium, family: int, tol, max_nodes, deadline):
    """The family from the fluid equilibrium ``fluid_eq`` (fluid start ``family``) at the target.

    A direct solve at the target shear modulus from the interpolated fluid shape; if that fails,
    mu continued from 0, stopping where the family visibly ends (where it loses its seal: located);
    then, for the pressure-less variant, P_c lowered to 0. Returns ``("ok", (system, sol, solve_bvp
    calls, history, path))``,
    ``("infeasible", FamilyEnd)`` or ``("failed", NotConverged)``; raises ``_Timeout`` when the
    deadline passed before the family showed how it ends.
    """
    history: list[float] = []
    trace: list = []  # (s, P_c, Lcyl) along the shear continuation, s = mu / problem.mu
    mu_parameter = families.shear_modulus(problem)
    origin = f"family from fluid start {family}"
    system = _System(problem, cap, problem.mu, None, deadline)
    stage = "direct"
    try:
        mesh, y, p = _fluid_guess(system, fluid_eq, INITIAL_NODES)
        # the direct attempt may fail by mesh growth: cap it so that failing is cheap
        sol, ok = _run(system, mesh, y, p, tol, min(max_nodes, DIRECT_MAX_NODES), deadline)
        calls = 1
        path = "fluid start, solved directly at the target"
        if ok and _pressure_and_cylinder(system, sol.p)[1] < -1e-12 * max(problem.area, 1.0):
            # the direct solve found an unsealed shape: where the family loses its seal is found
            # (and located) by the continuation
            ok = False
        if not ok:
            system.mu = 0.0
            sol, ok = _run(system, mesh, y, p, tol, min(max_nodes, FLUID_MAX_NODES), deadline)
            if not ok:
                raise NotConverged(f"bvp: no convergence even at mu = 0 ({sol.message})", history)

            def set_mu(s):
                system.mu = s * problem.mu

            def physical_end(path, sol):
                # stop where the family visibly ends: the seal lost, or P_c + 1 < 0.1 and falling to
                # -1, where the end is approached and located by fresh solves (_TensionNear)
                end = families.classify_end([(s * problem.mu, p_c, lcyl) for s, p_c, lcyl in path],
                                            problem.mu, mu_parameter, tension_end=EARLY_TENSION_END,
                                            rp_um=problem.pipette_radius_um)
                if end is not None and end.kind == families.TENSION_VANISHES and path[-1][1] > -1.0:
                    raise _TensionNear(sol, path[-2:])
                return end

            def seal_end(s):
                return families.cannot_seal(s * problem.mu, mu_parameter, problem.mu)

            def tension_end(s):
                return families.tension_vanishes(s * problem.mu, mu_parameter, problem.mu)

            stage = "shear"
            try:
                sol = _continue(system, set_mu, sol, tol, max_nodes, deadline, history,
                                first_step=0.5, trace=trace, stop=physical_end, seal_end=seal_end,
                                tension_end=tension_end)
            except _TensionNear as near:
                # the solution at the target, or the located end raised (InfeasibleGeometry);
                # NotConverged: the end as the continuation extrapolates it (below)
                sol = _approach_tension_floor(system, near.sol, near.path, problem.mu, tol, max_nodes, deadline,
                                              history, trace)
            path = "fluid start continued in mu"
        if problem.pressureless:
            stage = "pressure"
            start_pressure = system.unpack(sol.p)[0]
            system.fixed_pressure = start_pressure
            sol = _as_fixed_pressure(system, sol)

            def set_pressure(s):
                system.fixed_pressure = (1.0 - s) * start_pressure

            sol = _continue(system, set_pressure, sol, tol, max_nodes, deadline, history)
            path += ", then in Pc to 0"
        calls += len(history)
    except InfeasibleGeometry as exc:
        end = getattr(exc, "family_end", None) or families.FamilyEnd(families.FOLD, None, str(exc))
        return "infeasible", families.labelled(end, origin)
    except (NotConverged, _Timeout) as exc:
        # the physics of the path followed so far (the same verdict as the shooting solver's)
        physics = families.classify_end([(s * problem.mu, p_c, lcyl) for s, p_c, lcyl in trace], problem.mu,
                                        mu_parameter, rp_um=problem.pipette_radius_um) if stage == "shear" else None
        if physics is not None:
            return "infeasible", families.labelled(physics, origin)
        if isinstance(exc, _Timeout):
            reached = f"followed to {mu_parameter.show(trace[-1][0] * problem.mu, False)}" if trace else "not started"
            raise _Timeout(f"{stage} stage, {reached}") from None
        return "failed", exc
    system.deadline = math.inf  # the solution is found: sampling its profile is not timed
    return "ok", (system, sol, calls, history, path)


VERIFY_NODES = 401   # initial collocation nodes per region of a solve started from an equilibrium


def verify(eq: Equilibrium, tol: float = 1e-8, *, max_nodes: int = 20000, time_limit: float = 60.0,
           profile_points: int = 201) -> Equilibrium:
    """The collocation solution of ``eq``'s own Problem, solve_bvp started from ``eq``'s profile.

    The independent check of an equilibrium found by another method where single shooting is
    ill-conditioned (behind a thin neck the shooting Jacobian's condition number reaches 1e7):
    same Problem and cap model (``eq.info.cap_model``, default "free"), the guess interpolated from
    ``eq``'s meridian (r, theta, z, r tau_m, the volume and arc length so far) and its scalars.
    NotConverged when solve_bvp does not converge."""
    problem = eq.problem
    cap = eq.info.get("cap_model") or "free"
    check_cap_model(cap)
    system = _System(problem, cap, problem.mu, 0.0 if problem.pressureless else None,
                     deadline=time.monotonic() + time_limit)
    t = np.linspace(0.0, 1.0, VERIFY_NODES)
    rows = []
    a_cap = float(eq.cap_area)
    if cap == "free":
        u = system.u0 + (math.sqrt(a_cap) - system.u0) * t
        rows.append(_rows_from_profile(eq.profile.select(CAP), u * u, in_u=True))
    a_t = float(eq.wall_exit)
    rows.append(_rows_from_profile(eq.profile.select(FREE), a_t + (problem.rim_area - a_t) * t))
    cap_profile = eq.profile.select(CAP)
    pole = float(cap_profile.tau_m[0]) if cap_profile.a.size else eq.internal_pressure_ratio + 1.0
    p = system.pack(eq.internal_pressure_ratio, pole, a_cap, a_t)
    try:
        sol, ok = _run(system, t, np.vstack(rows), p, tol, max_nodes, system.deadline)
    except _Timeout:
        raise NotConverged(f"bvp: solve_bvp from the {eq.method} equilibrium not finished within {time_limit:g} s",
                           []) from None
    if not ok:
        raise NotConverged(f"bvp: solve_bvp from the {eq.method} equilibrium did not converge ({sol.message})", [])
    return _equilibrium(system, sol, dict(
        iterations=1, residual=float(np.max(sol.rms_residuals)), tolerance=tol, nodes=int(sol.x.size), cap_model=cap,
        branch=eq.info.get("branch"), path=f"solve_bvp from the {eq.method} equilibrium's profile"), profile_points)


def _rows_from_profile(region, a, in_u: bool = False) -> np.ndarray:
    """The six state rows (r, theta, z, r tau_m, volume, s) of a region's profile at the material
    coordinates ``a`` (z, volume and s counted from the region's start). ``in_u``: interpolate in
    u = sqrt(a) (the cap: r, theta and s are linear in u at the pole, not in a)."""
    x, src = (np.sqrt(a), np.sqrt(region.a)) if in_u else (a, region.a)
    r = np.interp(x, src, region.r)
    theta = np.interp(x, src, region.theta)
    z = np.interp(x, src, region.z - region.z[0])
    s = np.interp(x, src, region.s - region.s[0])
    tension = np.interp(x, src, region.r * region.tau_m)
    dv = 0.5 * r * np.sin(theta)            # dV/da = pi r^2 dz/da
    volume = np.concatenate([[0.0], np.cumsum(0.5 * (dv[1:] + dv[:-1]) * np.diff(a))])
    return np.vstack([r, theta, z, tension, volume, s])


def _as_fixed_pressure(system, sol):
    """The same solution with P_c moved from the parameters into the (now fixed) system."""

    class _Shifted:
        pass

    shifted = _Shifted()
    shifted.x, shifted.p, shifted.sol = sol.x, sol.p[1:], sol.sol
    return shifted


def _equilibrium(system: _System, sol, info, points) -> Equilibrium:
    """The Equilibrium of a collocation solution, sampled on ``points`` nodes per region."""
    p_c, pole_tension, a_cap, a_t = system.unpack(sol.p)
    t = np.linspace(0.0, 1.0, points)
    y = sol.sol(t)
    y[:, 0], y[:, -1] = sol.y[:, 0], sol.y[:, -1]
    cap = None
    if system.cap == "free":
        u = system.u0 + (math.sqrt(a_cap) - system.u0) * t
        cap, free_y = (u * u, y[0:6]), y[6:12]
    else:
        free_y = y[0:6]
    a = a_t + (system.problem.rim_area - a_t) * t
    # the farthest reach: the largest z on a fine resampling of the collocation polynomial
    fine = sol.sol(np.linspace(0.0, 1.0, 20 * points + 1))[(6 if system.cap == "free" else 0) + 2]
    free_reach = max(float(np.max(fine)), float(free_y[2, -1]))
    return equilibrium(system.problem, METHOD, system.ref, system.mu, (p_c, pole_tension, a_cap, a_t), cap,
                       (a, free_y), free_reach, info, points)
