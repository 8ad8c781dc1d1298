"""The shooting problem: integrate the regions, residuals of the end conditions, Newton, paths.

The engine of :mod:`femcapsule.shooting`. The equations are those of
:mod:`femcapsule.meridian`, integrated with ``solve_ivp`` (DOP853) region by region:
:class:`Shooter` turns the unknowns ``x = (P_c, tau_0, a_cap, a_t)`` into the residuals
``(r_cap - 1, theta_cap - pi/2, r_rim - rc, (V_total - V) / V)`` (the active ones: ``P_c`` is
fixed for the pressure-less variant, the cap residuals and unknowns are dropped for the
hemisphere cap) and solves them by a damped Newton method with a forward-difference Jacobian
(exact in ``a_cap``). :class:`Family` is the shooting problem along a one-parameter path as an
adapter of :mod:`femcapsule.arclength`, the one pseudo-arclength continuation (through folds,
with located folds and family ends).

Where the tension in the pipette vanishes this single-shooting problem is exponentially
ill-conditioned; :mod:`femcapsule.multishoot` subclasses :class:`Shooter` with both regions split
into segments (the unknowns' first four entries keep their meaning).

Failure modes are exceptions the caller turns into physics or numerics: :class:`TrialFailed`
(a trial point cannot be integrated; a RuntimeError, so that a continuation step that meets one is
rejected and retried shorter), :class:`DeadlinePassed` (the shooter's deadline) and
:class:`IterationsExhausted` (the Newton budget of one family), both
:class:`femcapsule.arclength.Interrupted` (a continuation returns what it followed so far),
NotConverged (Newton failed).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp

from . import arclength, families
from .errors import NotConverged
from .geometry import HALF_PI, HEMISPHERE_AREA, HEMISPHERE_VOLUME, Problem
from .meridian import POLE_START, ReferenceMap, check_cap_model, pole_series, slopes, volume_total, wall_exit_state

MIN_RADIUS = 1e-3  # a free meridian pinching below this radius is a failed trial, not a solution
# the neck closing: the free meridian's smallest radius falls to this (or to half the contact
# radius, if smaller): a terminal event of a continued family (the next trials would pinch)
NECK_CLOSING = 2e-3
NEWTON_ITERATIONS = 30  # per Newton solve; max_iterations bounds the total of one family
MAX_EVALUATIONS = 10000  # right-hand sides per region integration (a converged one needs ~300)
# weight of the wall positions a_cap, a_t (relative to the area A) in the continuation's metric,
# against P_c / (1 + |P_c|), tau_0 / (1 + |tau_0|) and the parameter / its scale
AREA_WEIGHT = 10.0
CENTRAL = False  # forward differences: central ones converge no faster here and cost twice
# the corrector's budget per continuation step and what counts as an easy step: Newton with the
# finite-difference Jacobian converges linearly (rate ~0.1) where the cap problem is ill-conditioned
# (P_c -> -1), so steps there need more iterations than arclength's defaults allow
CORRECTOR_ITERATIONS, EASY_ITERATIONS = 12, 3


class TrialFailed(RuntimeError):
    """A trial point of the Newton iteration cannot be evaluated (pinch, P_c <= -1, ...)."""


class DeadlinePassed(arclength.Interrupted):
    """The family's deadline passed (checked before every integration)."""


class IterationsExhausted(arclength.Interrupted):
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
        self._refs = {(id(problem.reference), problem.area): self.ref}
        self.params = Parameters(problem.mu, problem.volume, 0.0 if problem.pressureless else None)
        self.evaluations = 0
        self.iterations_left = math.inf
        self.free_min_radius = math.nan  # smallest r of the last free-region integration of _free_end

    def set_problem(self, problem: Problem) -> None:
        """Shoot ``problem`` from now on (a continuation in a scene parameter): its geometry, shear
        modulus, volume and variant; the reference map is rebuilt only for a new reference/area."""
        key = (id(problem.reference), problem.area)
        ref = self._refs.get(key)
        if ref is None:
            if len(self._refs) > 8:
                self._refs.clear()
            ref = self._refs[key] = ReferenceMap(problem.reference, problem.area)
        self.problem, self.ref = problem, ref
        self.params = Parameters(problem.mu, problem.volume, 0.0 if problem.pressureless else None)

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

    def cap_samples(self, x, points: int):
        """(a, y): the cap's states at ``points - 1`` values of u = sqrt(a) from u0 to sqrt(a_cap)
        (without the pole; the last column the end state), from one dense integration."""
        p_c, pole_tension, a_cap = x[0], x[1], x[2]
        cap_sol = self.integrate_cap(p_c, pole_tension, a_cap, dense=True)
        u = np.linspace(POLE_START, math.sqrt(a_cap), points - 1)
        y = cap_sol.sol(u)
        y[:, -1] = cap_sol.y[:, -1]
        return u * u, y

    def free_samples(self, x, points: int):
        """(a, y, reach): the free region's states at ``points`` values of a from the wall exit to the
        rim (first and last columns exact) and its farthest reach in z (the samples, the rim and
        every point where the meridian turns back)."""
        free_sol = self.integrate_free(x[0], x[3], dense=True)
        a = np.linspace(x[3], self.problem.rim_area, points)
        y = free_sol.sol(a)
        y[:, 0], y[:, -1] = free_sol.y[:, 0], free_sol.y[:, -1]
        reach = max(float(np.max(y[2])), float(free_sol.y[2, -1]), *(float(e[2]) for e in free_sol.y_events[2]))
        return a, y, reach

    # ---- residual --------------------------------------------------------------------------------
    def _cap_end(self, x):
        if self.cap == "hemisphere":
            return None
        return self.integrate_cap(x[0], x[1], x[2]).y[:, -1]

    def _free_end(self, x):
        sol = self.integrate_free(x[0], x[3])
        self.free_min_radius = float(np.min(sol.y[0]))
        return sol.y[:, -1]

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
            step = np.zeros(x.size)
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
# the shooting problem along a path, for the one continuation (femcapsule.arclength)
# --------------------------------------------------------------------------------------------
@dataclass
class Solution:
    """A point of a continued family: the path's value ``lam``, the full unknowns ``x``
    ``(P_c, tau_0, a_cap, a_t)``, the Problem shot there, the smallest radius of its free
    meridian ``neck`` (units of Rp), the shooter's cap model and integrator tolerance."""

    lam: float
    x: np.ndarray
    problem: Problem
    neck: float
    cap: str = "free"
    rtol: float = 1e-12

    @property
    def pressure(self) -> float:
        return float(self.x[0])

    @property
    def cylinder_length(self) -> float:
        """Lcyl / Rp = (a_t - a_cap) / (2 pi)."""
        return float((self.x[3] - self.x[2]) / (2.0 * math.pi))


class Family(arclength.Problem):
    """The shooting problem F(x, lam) = Shooter.residual along a path, as an arclength adapter.

    Parameters
    ----------
    shooter : Shooter
    at : callable
        ``at(lam)`` puts the path's value into ``shooter`` (its :class:`Parameters`, or a new
        Problem by :meth:`Shooter.set_problem`); SceneError/ValueError outside the path's range.
    template : array of 4
        Full unknowns ``(P_c, tau_0, a_cap, a_t)`` whose inactive entries are kept (fixed P_c,
        hemisphere cap); ``x`` of the continuation are the active ones (:meth:`Shooter.active`).
    lam_scale : float
        The parameter's scale in the continuation's metric (observed coordinates
        ``P_c / (1 + |P_c|)``, ``tau_0 / (1 + |tau_0|)``, ``AREA_WEIGHT a / A`` and ``lam / lam_scale``).
    tolerance : float
        The corrector's tolerance on the max-norm of the residual (as Newton's ``tol``).
    history : list, optional
        Receives the residual norm of every evaluation.
    pressure_event : bool
        Report the P_c = 0 crossings (``pressure_zero``); never on a fixed-P_c path.

    The Jacobian is the Shooter's forward-difference one (one unit of the shooter's
    ``iterations_left`` per evaluation), solved densely; dF/dlam is a central difference (step
    ``rtol**(1/3)`` times the parameter's size). Events (docs/model.md, section 14):
    ``cannot_seal`` (Lcyl = 0, terminal), ``pipette_tension_vanishes`` (P_c + 1 =
    families.TENSION_FLOOR, terminal), ``neck_closing`` (the free meridian's smallest radius at
    NECK_CLOSING, terminal) and ``pressure_zero`` (P_c = 0, recorded; not on a fixed-P_c path).
    """

    corrector_iterations = CORRECTOR_ITERATIONS
    easy_iterations = EASY_ITERATIONS

    def __init__(self, shooter: Shooter, at, template, *, lam_scale: float, tolerance: float = 1e-10,
                 history: list | None = None, pressure_event: bool = True):
        self.shooter, self.at = shooter, at
        self.pressure_event = pressure_event
        self.history = history if history is not None else []
        self.template = np.array(template, dtype=float)
        self.lam_scale = float(lam_scale)
        self.tolerance = tolerance
        self._cache: dict = {}
        self._lam = None

    # ---- the path ------------------------------------------------------------------------------
    def set(self, lam: float) -> None:
        if lam != self._lam:
            self._lam = None
            self.at(lam)
            self._lam = lam

    def mask(self) -> np.ndarray:
        return self.shooter.active()

    def full(self, x) -> np.ndarray:
        """The full unknowns from the active ones ``x`` (after :meth:`set`)."""
        full = self.template.copy()
        full[self.mask()] = x
        return self.shooter.full_x(full)

    def start(self, lam: float, unknowns) -> np.ndarray:
        """The active part of the full ``unknowns`` at ``lam`` (a continuation's x0)."""
        self.set(lam)
        self.template = self.shooter.full_x(np.array(unknowns, dtype=float))
        return self.template[self.mask()].copy()

    def _residual(self, x, lam):
        self.set(lam)
        full = self.full(x)
        f, ends = self.shooter.residual(full)
        return f, ends, full

    # ---- arclength.Problem ----------------------------------------------------------------------
    def linearize(self, x, lam):
        key = (np.asarray(x, dtype=float).tobytes(), float(lam))
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        f, ends, full = self._residual(x, lam)
        neck = self.shooter.free_min_radius
        self.history.append(float(np.max(np.abs(f))))
        jac = self.shooter.jacobian(full, ends, CENTRAL)
        if not np.all(np.isfinite(jac)):
            raise TrialFailed("non-finite Jacobian")
        data = Solution(float(lam), full, self.shooter.problem, neck if math.isfinite(neck) else math.inf,
                        self.shooter.cap, self.shooter.rtol)
        out = (f, lambda rhs: np.linalg.solve(jac, rhs), data)
        if len(self._cache) > 8:
            self._cache.clear()
        self._cache[key] = out
        return out

    def parameter_derivative(self, x, lam):
        h = self.shooter.rtol ** (1.0 / 3.0) * max(abs(lam), self.lam_scale)
        forward = self._residual(x, lam + h)[0]
        backward = self._residual(x, lam - h)[0]
        self.set(lam)
        return (forward - backward) / (2.0 * h)

    def observe(self, dx, dlam, x, lam):
        # only (P_c, tau_0, a_cap, a_t) are observed: the node states of a segmented cap
        # (femcapsule.multishoot) are functions of them on the family
        d = np.zeros(self.template.size)
        mask = self.mask()
        d[mask] = dx
        base = self.template.copy()
        base[mask] = x
        area = self.shooter.problem.area
        y = np.array([d[0] / (1.0 + abs(base[0])), d[1] / (1.0 + abs(base[1])),
                      AREA_WEIGHT * d[2] / area, AREA_WEIGHT * d[3] / area])
        return np.append(y[mask[:4]], dlam / self.lam_scale)

    def events(self, x, lam, data) -> dict:
        x = data.x if data is not None else self.full(x)
        lcyl = (x[3] - x[2]) / (2.0 * math.pi)
        neck = data.neck if data is not None else math.nan
        threshold = min(NECK_CLOSING, 0.5 * data.problem.contact_radius) if data is not None else NECK_CLOSING
        out = {families.CANNOT_SEAL: (lcyl, True),
               families.TENSION_VANISHES: (x[0] + 1.0 - families.TENSION_FLOOR, True),
               families.NECK_CLOSING: (neck - threshold, True)}
        if self.pressure_event and self.shooter.params.fixed_pressure is None:
            out[families.PRESSURE_ZERO] = (x[0], False)
        return out
