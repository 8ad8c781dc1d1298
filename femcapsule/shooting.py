"""Shooting solver: the meridian ODE integrated region by region, Newton on the end conditions.

An independent reference for the finite-element solver. The equations, the state
``(r, theta, z, T, V, s)``, the regions, the unknowns ``x = (P_c, tau_0, a_cap, a_t)`` and the
pole series are those of :mod:`femcapsule.meridian` (shared with the collocation solver
:mod:`femcapsule.bvp`). Here they are integrated with a tight-tolerance explicit Runge-Kutta
method (``solve_ivp``, DOP853, relative tolerance ``rtol = tol / 100``, 1e-12 by default) and the
unknowns solved for with a damped Newton method whose Jacobian is formed by forward differences
(exactly, where it is available).

Residuals: ``(r_cap - 1, theta_cap - pi/2, r_rim - rc, (V_total - V) / V)``. With
``problem.pressureless`` ``P_c = 0`` is fixed and the volume residual dropped; with
``cap="hemisphere"`` ``tau_0`` and ``a_cap`` and the two cap residuals are dropped (its profile
reports ``tau_m = P_c + 1``, the exact axial balance on a hemisphere, and ``tau_phi`` from the
shear law).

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
from dataclasses import dataclass, replace

import numpy as np
from scipy.integrate import solve_ivp

from . import cmc, families
from .errors import InfeasibleGeometry, NotConverged
from .geometry import HALF_PI, HEMISPHERE_AREA, HEMISPHERE_VOLUME, Problem
from .meridian import (POLE_START, ReferenceMap, check_cap_model, distinct, equilibrium, pole_series,
                       slopes, volume_total, wall_exit_state)
from .result import Equilibrium

METHOD = "shooting"
MIN_RADIUS = 1e-3  # a free meridian pinching below this radius is a failed trial, not a solution
RUNAWAY_STEPS = 10  # accepted steps with t stalled (< 1e-3) but the unknowns moving: an asymptote
STEPS_AFTER_FOLD = 10  # a family that turned back is followed this far for a second turn, no further
NEWTON_ITERATIONS = 30  # per Newton solve (one continuation step); max_iterations bounds the total
MAX_EVALUATIONS = 10000  # right-hand sides per region integration (a converged one needs ~300)


class _TrialFailed(Exception):
    """A trial point of the Newton iteration cannot be evaluated (pinch, P_c <= -1, ...)."""


class _Timeout(Exception):
    """The family's deadline passed (checked before every integration)."""


class _BudgetExhausted(Exception):
    """All ``max_iterations`` Newton iterations of one start have been used."""


# --------------------------------------------------------------------------------------------
# right-hand sides: the shared equations, with a bound on the work of one integration
# --------------------------------------------------------------------------------------------
def _spend(budget):
    # a trial far from a solution can make the integrator crawl: bound its work
    budget[0] -= 1
    if budget[0] < 0:
        raise _TrialFailed("integration needs more than MAX_EVALUATIONS right-hand sides")


def _cap_rhs(u, y, pressure_jump, mu, ref, budget):
    """d y / d u in the cap, u = sqrt(a)."""
    _spend(budget)
    return slopes(u, y, pressure_jump, mu, ref.radius_squared, True)


def _free_rhs(a, y, pressure_jump, mu, ref, budget):
    """d y / d a in the free region."""
    _spend(budget)
    return slopes(a, y, pressure_jump, mu, ref.radius_squared, False)


def _pinch(_, y, *args):
    return y[0] - MIN_RADIUS


_pinch.terminal = True
_pinch.direction = -1.0


def _slack(_, y, *args):
    # tau_m = T / r reaching zero makes the normal balance singular
    return y[3]


_slack.terminal = True
_slack.direction = -1.0


def _turn(_, y, *args):
    # theta = pi: the free meridian turns back (local maximum of z)
    return y[1] - math.pi


# --------------------------------------------------------------------------------------------
# the shooting problem
# --------------------------------------------------------------------------------------------
@dataclass
class _Parameters:
    """What the continuation varies: shear modulus, target volume, fixed P_c (or None)."""

    mu: float
    volume: float
    fixed_pressure: float | None


class Shooter:
    """Residuals of the shooting problem and a damped Newton method for them.

    Parameters
    ----------
    problem : Problem
    cap : "free" or "hemisphere"
    rtol : float
        Relative tolerance of the integrator (absolute tolerance ``1e-3 rtol``; all state
        components are O(1) away from the pole).
    deadline : float
        ``time.monotonic()`` value after which any integration raises ``_Timeout`` (the solver
        sets it per family).
    """

    def __init__(self, problem: Problem, cap: str = "free", rtol: float = 1e-12, deadline: float = math.inf):
        check_cap_model(cap)
        self.problem = problem
        self.cap = cap
        self.rtol = rtol
        self.atol = 1e-3 * rtol
        self.deadline = deadline
        self.ref = ReferenceMap(problem.reference, problem.area)
        self.params = _Parameters(problem.mu, problem.volume, 0.0 if problem.pressureless else None)
        self.evaluations = 0
        self.iterations_left = math.inf
        self.trace: list = []  # (t, x) of the solutions found along the last continuation path

    # ---- unknowns -------------------------------------------------------------------------
    def active(self) -> np.ndarray:
        """Mask of the unknowns (P_c, tau_0, a_cap, a_t) that are solved for."""
        return np.array([self.params.fixed_pressure is None, self.cap == "free", self.cap == "free", True])

    def _check_time(self):
        if time.monotonic() > self.deadline:
            raise _Timeout()

    # ---- integration of one region ------------------------------------------------------------
    def integrate_cap(self, p_c, pole_tension, a_cap, dense=False, mu=None):
        """Integrate the cap from the pole series to ``a_cap``; returns the solve_ivp result."""
        self._check_time()
        mu = self.params.mu if mu is None else mu
        if not (p_c > -1.0 and pole_tension > 0.0 and a_cap > 4.0 * POLE_START**2):
            raise _TrialFailed("cap parameters out of range")
        jump = p_c + 1.0
        y0 = pole_series(POLE_START, jump, pole_tension, mu, self.ref.pole_curvature_squared)
        sol = solve_ivp(_cap_rhs, (POLE_START, math.sqrt(a_cap)), y0, method="DOP853", rtol=self.rtol,
                        atol=self.atol, args=(jump, mu, self.ref, [MAX_EVALUATIONS]), events=(_pinch, _slack), dense_output=dense)
        self.evaluations += 1
        if sol.status != 0:
            raise _TrialFailed(f"cap integration stopped: {sol.message}")
        return sol

    def integrate_free(self, p_c, a_t, dense=False, mu=None):
        """Integrate the free region from the wall exit ``a_t`` to the rim."""
        self._check_time()
        mu = self.params.mu if mu is None else mu
        a_rim = self.problem.rim_area
        if not (p_c > -1.0 and a_t < a_rim):
            raise _TrialFailed("free-region parameters out of range")
        sol = solve_ivp(_free_rhs, (a_t, a_rim), wall_exit_state(p_c), method="DOP853", rtol=self.rtol, atol=self.atol,
                        args=(p_c, mu, self.ref, [MAX_EVALUATIONS]), events=(_pinch, _slack, _turn), dense_output=dense)
        self.evaluations += 1
        if sol.status != 0:
            raise _TrialFailed(f"free-region integration stopped: {sol.message}")
        return sol

    # ---- residual --------------------------------------------------------------------------------
    def _cap_end(self, x):
        if self.cap == "hemisphere":
            return None
        return self.integrate_cap(x[0], x[1], x[2]).y[:, -1]

    def _free_end(self, x):
        return self.integrate_free(x[0], x[3]).y[:, -1]

    def _assemble(self, x, cap_end, free_end):
        """Residual vector of the active equations from the end states of the regions."""
        out = []
        if self.cap == "free":
            out += [cap_end[0] - 1.0, cap_end[1] - HALF_PI]
            cap_volume, a_cap = cap_end[4], x[2]
        else:
            cap_volume, a_cap = HEMISPHERE_VOLUME, HEMISPHERE_AREA
        out.append(free_end[0] - self.problem.contact_radius)
        if self.params.fixed_pressure is None:
            total = volume_total(self.problem, cap_volume, a_cap, x[3], free_end[4])
            out.append((total - self.params.volume) / self.params.volume)
        return np.array(out)

    def full_x(self, x):
        """Fill the inactive entries of x (fixed P_c, hemisphere cap)."""
        x = np.array(x, dtype=float)
        if self.params.fixed_pressure is not None:
            x[0] = self.params.fixed_pressure
        if self.cap == "hemisphere":
            x[1], x[2] = x[0] + 1.0, HEMISPHERE_AREA
        return x

    def residual(self, x):
        """Residual of the full unknown vector ``x = (P_c, tau_0, a_cap, a_t)``."""
        x = self.full_x(x)
        cap_end, free_end = self._cap_end(x), self._free_end(x)
        return self._assemble(x, cap_end, free_end), (cap_end, free_end)

    def jacobian(self, x, ends, central=False):
        """d residual / d active unknowns: finite differences, exact in a_cap.

        Forward differences (step ``sqrt(rtol)``) by default; ``central=True`` uses central
        differences with step ``rtol**(1/3)`` (twice the integrations, error ``~rtol**(2/3)``
        instead of ``~sqrt(rtol)``). :meth:`newton` uses forward differences: near the end of
        the model (P_c -> -1) the shooting problem is ill-conditioned (cond ~ 1e6) and Newton
        converges only linearly with either; at thin necks the larger central step loses a
        branch (tested: Dc = 0.05 Rp).
        Each call is one Newton iteration and spends one unit of ``iterations_left``.
        """
        self.iterations_left -= 1
        if self.iterations_left < 0:
            raise _BudgetExhausted()
        x = self.full_x(x)
        cap_end, free_end = ends
        base = self._assemble(x, cap_end, free_end)
        cols = []
        step_scale = self.rtol ** (1.0 / 3.0) if central else math.sqrt(self.rtol)
        for j in np.flatnonzero(self.active()):
            xp = x.copy()
            if j == 2:
                # the end state moves along the cap ODE: d y / d a_cap = f(u, y) / (2 u), exact
                u = math.sqrt(x[2])
                dy = np.array(_cap_rhs(u, cap_end, x[0] + 1.0, self.params.mu, self.ref, [1])) / (2.0 * u)
                h = 1.0
                xp[2] += h
                cols.append(self._assemble(xp, cap_end + dy, free_end) - base)
                continue
            h = step_scale * max(1.0, abs(x[j]))
            xp[j] += h
            c_end = self._cap_end(xp) if j in (0, 1) else cap_end
            f_end = self._free_end(xp) if j in (0, 3) else free_end
            if not central:
                cols.append((self._assemble(xp, c_end, f_end) - base) / h)
                continue
            xm = x.copy()
            xm[j] -= h
            c_back = self._cap_end(xm) if j in (0, 1) else cap_end
            f_back = self._free_end(xm) if j in (0, 3) else free_end
            cols.append((self._assemble(xp, c_end, f_end) - self._assemble(xm, c_back, f_back)) / (2.0 * h))
        return np.column_stack(cols)

    # ---- Newton ----------------------------------------------------------------------------------
    def newton(self, x0, tol, max_iterations, history):
        """Damped Newton from ``x0``; returns (x, residual norm, iterations) or raises NotConverged.

        Converged means ``max |residual| <= tol``; ``history`` receives every accepted norm.
        """
        x = self.full_x(x0)
        mask = self.active()
        try:
            f, ends = self.residual(x)
        except _TrialFailed as exc:
            raise NotConverged(f"shooting: the initial guess cannot be integrated ({exc})", history) from None
        norm = float(np.max(np.abs(f)))
        history.append(norm)
        central = False  # forward differences: central ones did not help the ill-conditioned end (P_c -> -1)
        for iteration in range(max_iterations + 1):
            if norm <= tol:
                return x, norm, iteration
            if iteration == max_iterations:
                break
            jac = self.jacobian(x, ends, central)
            try:
                dx = np.linalg.solve(jac, -f)
            except np.linalg.LinAlgError:
                raise NotConverged("shooting: singular Jacobian (fold or bifurcation point)", history) from None
            step = np.zeros(4)
            step[mask] = dx
            damping = 1.0
            while True:
                trial = self.full_x(x + damping * step)
                try:
                    f_trial, ends_trial = self.residual(trial)
                    norm_trial = float(np.max(np.abs(f_trial)))
                    if norm_trial < (1.0 - 0.25 * damping) * norm or norm_trial <= tol:
                        break
                except _TrialFailed:
                    pass
                damping *= 0.5
                if damping < 1.0 / 128:
                    raise NotConverged(
                        f"shooting: Newton line search failed at residual {norm:.3e} after {iteration} iterations",
                        history)
            x, f, ends, norm = trial, f_trial, ends_trial, norm_trial
            history.append(norm)
        raise NotConverged(
            f"shooting: no convergence in {max_iterations} Newton iterations (residual {norm:.3e} > tol {tol:.1e})",
            history)


# --------------------------------------------------------------------------------------------
# continuation
# --------------------------------------------------------------------------------------------
class _Unreachable(Exception):
    """The continued family turns back (a fold) before the end of the parameter path."""

    def __init__(self, fold_t: float, fold_x, asymptote: bool = False):
        super().__init__(f"{'asymptote' if asymptote else 'fold'} at t = {fold_t:.6g}")
        self.fold_t = fold_t
        self.fold_x = fold_x
        self.asymptote = asymptote
        self.kind = "asymptote" if asymptote else "fold"


def _tangent(jac_aug, previous):
    """Unit null vector of the n x (n+1) Jacobian, oriented like ``previous``."""
    system = np.vstack([jac_aug, previous])
    rhs = np.zeros(system.shape[0])
    rhs[-1] = 1.0
    tangent = np.linalg.solve(system, rhs)
    return tangent / np.linalg.norm(tangent)


def _continue(shooter: Shooter, x_start, path, tol, max_iterations, history, max_steps=80, h_min=1e-4, h_max=1.0):
    """Follow the solution from ``path(0)`` (where ``x_start`` solves) to ``path(1)``.

    ``path(t)`` returns the :class:`_Parameters` at ``t``. First a direct Newton solve at t = 1
    from ``x_start``; if that fails, pseudo-arclength continuation (Keller) in ``X = (x, t)``:
    Euler predictor along the tangent, Newton corrector on the residuals plus
    ``tangent . (X - X_predicted) = 0``, step halved on failure and grown after easy steps, and
    a final Newton solve at t = 1 from the interpolated point once the predictor passes t = 1.
    A family that turns back (the t component of the tangent changes sign) and returns below
    t = 0, or does not turn again within ``STEPS_AFTER_FOLD`` steps, raises :class:`_Unreachable`
    (so a target beyond a second fold of an S-shaped family is not reached).

    Every solution found on the way is appended to ``shooter.trace`` as ``(t, x)`` (``x`` the
    full unknown vector), for :func:`path_verdict` to read the physics of a path that fails.

    Returns (x, residual norm, Newton iterations, continuation steps).
    """
    shooter.params = path(0.0)
    shooter.trace = [(0.0, shooter.full_x(x_start).copy())]
    shooter.params = path(1.0)
    try:
        x, norm, its = shooter.newton(x_start, tol, max_iterations, history)
        return x, norm, its, 1
    except NotConverged as exc:
        last_error = str(exc)
    shooter.params = path(0.0)
    mask = shooter.active()
    template = shooter.full_x(x_start)
    t_step = 1e-6

    def evaluate(big_x):
        shooter.params = path(big_x[-1])
        x = template.copy()
        x[mask] = big_x[:-1]
        x = shooter.full_x(x)
        f, ends = shooter.residual(x)
        return x, f, ends

    def jacobian(big_x, x, f, ends):
        jac_x = shooter.jacobian(x, ends)
        shifted = big_x.copy()
        shifted[-1] += t_step
        _, f_shift, _ = evaluate(shifted)
        shooter.params = path(big_x[-1])
        return np.column_stack([jac_x, (f_shift - f) / t_step])

    big_x = np.concatenate([template[mask], [0.0]])
    try:
        x, f, ends = evaluate(big_x)
        jac = jacobian(big_x, x, f, ends)
    except _TrialFailed as exc:
        raise NotConverged(f"shooting: continuation cannot start ({exc})", history) from None
    e_t = np.zeros(big_x.size)
    e_t[-1] = 1.0
    tangent = _tangent(jac, e_t)
    h, iterations, fold = 0.3, 0, None
    last_x = template.copy()
    recent_t, recent_x = [0.0], [big_x[:-1].copy()]
    for step in range(1, max_steps + 1):
        predicted = big_x + h * tangent
        if predicted[-1] >= 1.0:
            # land on t = 1 from the point interpolated between the last solution and the predictor
            frac = (1.0 - big_x[-1]) / (predicted[-1] - big_x[-1])
            guess = template.copy()
            guess[mask] = big_x[:-1] + frac * (predicted[:-1] - big_x[:-1])
            shooter.params = path(1.0)
            try:
                x, norm, its = shooter.newton(guess, tol, max_iterations, history)
                return x, norm, iterations + its, step
            except NotConverged as exc:
                last_error = str(exc)
                h *= 0.5
                if h < h_min:
                    break
                continue
        corrected, converged = predicted.copy(), False
        try:
            for k in range(min(max_iterations, 12) + 1):
                x, f, ends = evaluate(corrected)
                norm = float(np.max(np.abs(f)))
                history.append(norm)
                if norm <= tol and k > 0:
                    converged = True
                    break
                if k == min(max_iterations, 12):
                    break
                jac = jacobian(corrected, x, f, ends)
                g = np.concatenate([f, [tangent @ (corrected - predicted)]])
                corrected = corrected - np.linalg.solve(np.vstack([jac, tangent]), g)
                iterations += 1
        except (_TrialFailed, np.linalg.LinAlgError) as exc:
            last_error = str(exc)
        if not converged:
            h *= 0.5
            if h < h_min:
                break
            continue
        new_tangent = _tangent(jac, tangent)
        if new_tangent[-1] * tangent[-1] < 0.0 and fold is None:
            # the turning point lies between the last two solutions: report the farther one
            fold = (float(corrected[-1]), x.copy(), step) if corrected[-1] > big_x[-1] else \
                (float(big_x[-1]), last_x.copy(), step)
        big_x, tangent, last_x = corrected, new_tangent, x.copy()
        shooter.trace.append((float(big_x[-1]), x.copy()))
        recent_t.append(float(big_x[-1]))
        if len(recent_t) > RUNAWAY_STEPS and max(recent_t[-RUNAWAY_STEPS:]) - min(recent_t[-RUNAWAY_STEPS:]) < 1e-3 \
                and np.linalg.norm(big_x[:-1] - recent_x[-RUNAWAY_STEPS]) > 2.0:
            # the family runs off in the unknowns (e.g. P_c -> infinity) while t stalls: an asymptote
            raise _Unreachable(float(big_x[-1]), x.copy(), asymptote=True)
        recent_x.append(big_x[:-1].copy())
        if fold is not None and (big_x[-1] < 0.0 or step - fold[2] > STEPS_AFTER_FOLD):
            raise _Unreachable(fold[0], fold[1])
        if k <= 3:
            h = min(2.0 * h, h_max)
    if fold is not None:
        raise _Unreachable(fold[0], fold[1])
    raise NotConverged(
        f"shooting: continuation stalled at t = {big_x[-1]:.4g} of the parameter path "
        f"(step {h:.1e}): {last_error}", history)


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
        Wall-clock seconds for the whole call; exceeding it raises NotConverged.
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
        The capsule cannot seal (Lcyl < 0 at the solution, or no fluid start and none found),
        or the internal pressure reaches P_c <= -1.
    NotConverged
        Newton or continuation failed, or the time limit was reached (``history``: residuals).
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
            except _BudgetExhausted:
                raise NotConverged(_budget_message(max_iterations, history), history) from None
            found = [(x, norm, its, 0, history, None)]
        else:
            found = _from_fluid_starts(problem, shooter, tol, max_iterations)
    except _Timeout:
        raise NotConverged(f"shooting: time limit of {time_limit:.0f} s reached") from None
    equilibria = []
    for x, norm, its, steps, history, branch in found:
        families.check_sealed(problem, x[0], (x[3] - x[2]) / (2.0 * math.pi))
        if not distinct(equilibria, x, rtol=1e-7, atol=1e-9):
            continue
        shooter.params = _Parameters(problem.mu, problem.volume, 0.0 if problem.pressureless else None)
        equilibria.append(_equilibrium(shooter, x, dict(
            iterations=its, residual=norm, tolerance=tol, history=history, cap_model=cap,
            continuation_steps=steps, branch=branch, rtol=rtol, evaluations=shooter.evaluations),
            profile_points))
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


def _from_fluid_starts(problem: Problem, shooter: Shooter, tol, max_iterations):
    """Continue each fluid equilibrium to the target; returns the converged ones.

    Stages: (A) shear modulus 0 -> mu at the fluid start's volume; (B) if the fluid start needed
    another volume, that volume -> the target volume; (C) pressure-less problems: P_c held fixed
    (volume free) and lowered to 0. A fold in (B) or (C) means the target is out of reach of
    the family: InfeasibleGeometry, if no family reaches it.
    """
    try:
        fluid, fluid_volume = _fluid_problem(problem)
    except InfeasibleGeometry as exc:
        if problem.mu == 0.0 and not problem.pressureless:
            raise
        raise InfeasibleGeometry(f"{exc} (and no fluid start for the sheared problem)") from None
    if problem.mu == 0.0 and problem.pressureless:
        raise InfeasibleGeometry("no equilibrium: the pressure-less state (Pc = 0) needs a shear modulus mu > 0")
    mu, volume = problem.mu, problem.volume
    rp3 = problem.pipette_radius_um**3
    mu_parameter = families.shear_modulus(problem)
    results, failures, infeasible = [], [], []
    for branch, eq in enumerate(cmc.solve(fluid)):
        history: list[float] = []
        x = np.array([eq.internal_pressure_ratio, eq.internal_pressure_ratio + 1.0, HEMISPHERE_AREA, eq.wall_exit])
        its = steps = 0
        shooter.iterations_left = max_iterations
        name = "shear"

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
            stages = [("shear", lambda t: _Parameters(t * mu, fluid_volume, None))]
            if volume != fluid_volume:
                stages.append(("volume", lambda t: _Parameters(mu, fluid_volume + t * (volume - fluid_volume), None)))
            for name, path in stages:
                x, norm, i, n = _continue(shooter, x, path, tol, NEWTON_ITERATIONS, history)
                its, steps = its + i, steps + n
            if problem.pressureless:
                p_start = float(x[0])
                x, norm, i, n = _continue(shooter, x, lambda t: _Parameters(mu, volume, (1.0 - t) * p_start),
                                          tol, NEWTON_ITERATIONS, history)
                its, steps = its + i, steps + n
            results.append((x, norm, its, steps, history, branch))
        except _Unreachable as exc:
            params = shooter.params
            physics = verdict()
            origin = f"family from fluid branch {branch}"
            if physics is not None:
                infeasible.append(families.labelled(physics, origin))
            elif name == "shear" and not problem.pressureless and not exc.asymptote:
                # a genuine fold in mu with the capsule sealed: the family has no solution beyond it
                infeasible.append(families.labelled(families.fold(
                    exc.fold_t * mu, mu_parameter, f", before the target {mu_parameter.show(mu, False)}"), origin))
            elif name == "shear" and not problem.pressureless:
                failures.append(NotConverged(
                    f"shooting: the family from fluid branch {branch} runs off near "
                    f"{mu_parameter.show(exc.fold_t * mu)} before reaching {mu_parameter.show(mu, False)}", history))
            elif problem.pressureless and (name != "shear" or params.fixed_pressure is not None):
                infeasible.append(families.FamilyEnd(families.FOLD, None, (
                    f"no pressure-less equilibrium on the family from fluid branch {branch}: Pc/Pp cannot be "
                    f"lowered below about {exc.fold_x[0]:.4g} ({exc.kind} of the continued family)")))
            else:
                at = fluid_volume + exc.fold_t * (volume - fluid_volume)
                infeasible.append(families.FamilyEnd(families.FOLD, at, (
                    f"no equilibrium: the capsule cannot take the volume {volume * rp3:.4f} um^3 (the family "
                    f"from fluid branch {branch} {'approaches' if exc.asymptote else 'turns back at'} "
                    f"{at * rp3:.4f} um^3{', Pc/Pp -> infinity' if exc.asymptote else ''})")))
        except (NotConverged, _BudgetExhausted) as exc:
            physics = verdict()
            if physics is not None:
                infeasible.append(families.labelled(physics, f"family from fluid branch {branch}"))
            elif isinstance(exc, NotConverged):
                failures.append(exc)
            else:
                failures.append(NotConverged(_budget_message(max_iterations, history), history))
    if not results:
        if infeasible:
            raise families.combined_error(infeasible)
        exc = failures[0]
        raise NotConverged(str(exc), exc.history)
    return results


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
