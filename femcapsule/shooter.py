"""The shooting problem: integrate the regions, residuals of the end conditions, Newton, paths.

The engine of :mod:`femcapsule.shooting`. The equations are those of
:mod:`femcapsule.meridian`, integrated with ``solve_ivp`` (DOP853) region by region:
:class:`Shooter` turns the unknowns ``x = (P_c, tau_0, a_cap, a_t)`` into the residuals
``(r_cap - 1, theta_cap - pi/2, r_rim - rc, (V_total - V) / V)`` (the active ones: ``P_c`` is
fixed for the pressure-less variant, the cap residuals and unknowns are dropped for the
hemisphere cap) and solves them by a damped Newton method with a forward-difference Jacobian
(exact in ``a_cap``). :func:`follow_path` continues a solution in one parameter by
pseudo-arclength continuation, through folds, which it reports (:class:`TurnsBack`).

Failure modes are exceptions the caller turns into physics or numerics: :class:`TrialFailed`
(a trial point cannot be integrated), :class:`DeadlinePassed` (the shooter's deadline),
:class:`IterationsExhausted` (the Newton budget of one family), :class:`TurnsBack` (a fold or an
asymptote before the end of the path), NotConverged (Newton or the continuation stalled).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp

from .errors import NotConverged
from .geometry import HALF_PI, HEMISPHERE_AREA, HEMISPHERE_VOLUME, Problem
from .meridian import POLE_START, ReferenceMap, check_cap_model, pole_series, slopes, volume_total, wall_exit_state

MIN_RADIUS = 1e-3  # a free meridian pinching below this radius is a failed trial, not a solution
RUNAWAY_STEPS = 10  # accepted steps with t stalled (< 1e-3) but the unknowns moving: an asymptote
STEPS_AFTER_FOLD = 10  # a family that turned back is followed this far for a second turn, no further
NEWTON_ITERATIONS = 30  # per Newton solve (one continuation step); max_iterations bounds the total
MAX_EVALUATIONS = 10000  # right-hand sides per region integration (a converged one needs ~300)


class TrialFailed(Exception):
    """A trial point of the Newton iteration cannot be evaluated (pinch, P_c <= -1, ...)."""


class DeadlinePassed(Exception):
    """The family's deadline passed (checked before every integration)."""


class IterationsExhausted(Exception):
    """All ``max_iterations`` Newton iterations of one start have been used."""


# --------------------------------------------------------------------------------------------
# right-hand sides: the shared equations, with a bound on the work of one integration
# --------------------------------------------------------------------------------------------
def _spend(budget):
    # a trial far from a solution can make the integrator crawl: bound its work
    budget[0] -= 1
    if budget[0] < 0:
        raise TrialFailed("integration needs more than MAX_EVALUATIONS right-hand sides")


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
class Parameters:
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
        ``time.monotonic()`` value after which any integration raises ``DeadlinePassed`` (the solver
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
        self.params = Parameters(problem.mu, problem.volume, 0.0 if problem.pressureless else None)
        self.evaluations = 0
        self.iterations_left = math.inf
        self.trace: list = []  # (t, x) of the solutions found along the last continuation path

    # ---- unknowns -------------------------------------------------------------------------
    def active(self) -> np.ndarray:
        """Mask of the unknowns (P_c, tau_0, a_cap, a_t) that are solved for."""
        return np.array([self.params.fixed_pressure is None, self.cap == "free", self.cap == "free", True])

    def _check_time(self):
        if time.monotonic() > self.deadline:
            raise DeadlinePassed()

    # ---- integration of one region ------------------------------------------------------------
    def integrate_cap(self, p_c, pole_tension, a_cap, dense=False, mu=None):
        """Integrate the cap from the pole series to ``a_cap``; returns the solve_ivp result."""
        self._check_time()
        mu = self.params.mu if mu is None else mu
        if not (p_c > -1.0 and pole_tension > 0.0 and a_cap > 4.0 * POLE_START**2):
            raise TrialFailed("cap parameters out of range")
        jump = p_c + 1.0
        y0 = pole_series(POLE_START, jump, pole_tension, mu, self.ref.pole_curvature_squared)
        sol = solve_ivp(_cap_rhs, (POLE_START, math.sqrt(a_cap)), y0, method="DOP853", rtol=self.rtol,
                        atol=self.atol, args=(jump, mu, self.ref, [MAX_EVALUATIONS]), events=(_pinch, _slack), dense_output=dense)
        self.evaluations += 1
        if sol.status != 0:
            raise TrialFailed(f"cap integration stopped: {sol.message}")
        return sol

    def integrate_free(self, p_c, a_t, dense=False, mu=None):
        """Integrate the free region from the wall exit ``a_t`` to the rim."""
        self._check_time()
        mu = self.params.mu if mu is None else mu
        a_rim = self.problem.rim_area
        if not (p_c > -1.0 and a_t < a_rim):
            raise TrialFailed("free-region parameters out of range")
        sol = solve_ivp(_free_rhs, (a_t, a_rim), wall_exit_state(p_c), method="DOP853", rtol=self.rtol, atol=self.atol,
                        args=(p_c, mu, self.ref, [MAX_EVALUATIONS]), events=(_pinch, _slack, _turn), dense_output=dense)
        self.evaluations += 1
        if sol.status != 0:
            raise TrialFailed(f"free-region integration stopped: {sol.message}")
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
            raise IterationsExhausted()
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
        except TrialFailed as exc:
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
                except TrialFailed:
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
class TurnsBack(Exception):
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


def follow_path(shooter: Shooter, x_start, path, tol, max_iterations, history, max_steps=80, h_min=1e-4, h_max=1.0):
    """Follow the solution from ``path(0)`` (where ``x_start`` solves) to ``path(1)``.

    ``path(t)`` returns the :class:`Parameters` at ``t``. First a direct Newton solve at t = 1
    from ``x_start``; if that fails, pseudo-arclength continuation (Keller) in ``X = (x, t)``:
    Euler predictor along the tangent, Newton corrector on the residuals plus
    ``tangent . (X - X_predicted) = 0``, step halved on failure and grown after easy steps, and
    a final Newton solve at t = 1 from the interpolated point once the predictor passes t = 1.
    A family that turns back (the t component of the tangent changes sign) and returns below
    t = 0, or does not turn again within ``STEPS_AFTER_FOLD`` steps or before the family's Newton
    iterations run out, raises :class:`TurnsBack` at its fold (so a target beyond a second fold
    of an S-shaped family is not reached).

    Every solution found on the way is appended to ``shooter.trace`` as ``(t, x)`` (``x`` the
    full unknown vector), for the caller to read the physics of a path that fails
    (:func:`femcapsule.families.classify_end`).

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
    except TrialFailed as exc:
        raise NotConverged(f"shooting: continuation cannot start ({exc})", history) from None
    e_t = np.zeros(big_x.size)
    e_t[-1] = 1.0
    tangent = _tangent(jac, e_t)
    h, iterations, fold = 0.3, 0, None
    last_x = template.copy()
    recent_t, recent_x = [0.0], [big_x[:-1].copy()]
    try:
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
            except (TrialFailed, np.linalg.LinAlgError) as exc:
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
                raise TurnsBack(float(big_x[-1]), x.copy(), asymptote=True)
            recent_x.append(big_x[:-1].copy())
            if fold is not None and (big_x[-1] < 0.0 or step - fold[2] > STEPS_AFTER_FOLD):
                raise TurnsBack(fold[0], fold[1])
            if k <= 3:
                h = min(2.0 * h, h_max)
    except IterationsExhausted:
        if fold is not None:
            # the family already turned back: the iterations ran out searching for a second turn,
            # the same verdict as STEPS_AFTER_FOLD steps without one
            raise TurnsBack(fold[0], fold[1]) from None
        raise
    if fold is not None:
        raise TurnsBack(fold[0], fold[1])
    raise NotConverged(
        f"shooting: continuation stalled at t = {big_x[-1]:.4g} of the parameter path "
        f"(step {h:.1e}): {last_error}", history)
