"""Shooting solver: the shear-membrane equilibrium ODEs integrated in the material coordinate.

This is an independent reference for the finite-element solver. It integrates the equations of
``physics.md`` (dimensionless, see :mod:`femcapsule.geometry`) region by region with a
tight-tolerance explicit Runge-Kutta method (``solve_ivp``, DOP853, relative tolerance
``rtol = tol / 100``, 1e-12 by default) and solves for the unknown scalars with a damped Newton
method whose Jacobian is formed by forward differences (exactly, where it is available).

Equations (lengths / Rp, tensions / (Pp Rp / 2), pressures / Pp)
----------------------------------------------------------------
State along the meridian: ``y = (r, theta, z, T, V, s)`` with ``T = r tau_m`` (regular at the
pole), ``V`` the volume accumulated from the start of the region and ``s`` the arc length.
With ``g = ds/da = 1 / (2 pi r)``::

    dr/da = g cos(theta)       dz/da = g sin(theta)        ds/da = g
    dtheta/da = g k_m,         k_m = (2 DeltaP - tau_phi sin(theta) / r) / tau_m   (normal balance)
    dT/da = g tau_phi cos(theta)                                              (tangential balance)
    dV/da = r sin(theta) / 2
    tau_m = T / r,   lambda_phi = r / r0(a),   tau_phi = tau_m - mu (lambda_phi**-2 - lambda_phi**2)

``DeltaP = P_c + 1`` in the cap and ``P_c`` in the free region. The first integrals of the axial
force (``tau_m sin(theta) = (P_c + 1) r`` in the cap, ``r tau_m sin(theta) = P_c r**2 + 1`` in
the free region) are *not* imposed: they are a by-product, checked by the tests.

Regions and unknowns
--------------------
* cap ``[0, a_cap]``: integrated in ``u = sqrt(a)`` (which makes ``r ~ u / sqrt(pi)`` and every
  state component smooth at the pole) from ``u0 = 1e-3`` with the small-arc-length series below;
  end conditions ``r = 1``, ``theta = pi / 2``.
* cylinder ``[a_cap, a_t]``: ``r = 1``, ``theta = pi / 2``, ``tau_m = P_c + 1``; nothing to
  integrate.
* free region ``[a_t, a_rim]``: starts tangent to the wall (``r = 1, theta = pi / 2,
  T = P_c + 1``) and must end at ``r = rc``.
* volume: ``V_cap + pi Lcyl + V_free - indent_volume = V`` with ``Lcyl = (a_t - a_cap) / (2 pi)``.

Unknowns ``x = (P_c, tau_0, a_cap, a_t)`` (``tau_0``: the isotropic tension at the pole);
residuals ``(r_cap - 1, theta_cap - pi/2, r_rim - rc, (V_total - V) / V)``. With
``problem.pressureless`` ``P_c = 0`` is fixed and the volume residual dropped; with
``cap="hemisphere"`` the cap is the hemisphere of radius 1 (``a_cap = 2 pi``) and ``tau_0`` and
the two cap residuals are dropped (its profile reports ``tau_m = P_c + 1``, the exact axial
balance on a hemisphere, and ``tau_phi`` from the shear law).

Pole series
-----------
With ``s`` the arc length from the pole, ``k0 = (P_c + 1) / tau_0`` the pole curvature and
``kappa`` the pole curvature of the reference shape (``r0**2 = a/pi - kappa**2 (a/pi)**2 / 4 +
...``; ``kappa**2 = 4 pi / A`` for the sphere), the equations give::

    s     = sqrt(a/pi) (1 + k0**2 a / (24 pi))
    r     = s - k0**2 s**3 / 6
    theta = k0 s + theta3 s**3,        theta3 = -t2 k0 / tau_0,   t2 = mu (kappa**2 - k0**2) / 4
    z     = k0 s**2 / 2 + (theta3 - k0**3 / 6) s**4 / 4
    tau_m = tau_0 + t2 s**2,   tau_phi = tau_0 + 3 t2 s**2,   V = pi k0 s**4 / 4

truncated at ``O(s**5)`` (``~ 5e-17`` at the start ``a0 = 1e-6``).

Start and continuation
----------------------
The fluid solution (:mod:`femcapsule.cmc`, exact for ``mu = 0``) gives ``x``; the Newton method
is tried directly at the target ``mu`` and, if that fails, the solution is continued from
``mu = 0`` with an adaptive step (halved on failure, doubled on success, secant predictor).
When the fluid problem has no sealed equilibrium but ``mu > 0``, the volume is continued too,
from the nearest fluid-feasible volume. The pressure-less variant is reached from the
volume-constrained solution by continuing the fixed ``P_c`` to 0.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np
from numpy.polynomial import chebyshev as cheb
from scipy.integrate import solve_ivp

from . import cmc, families
from .errors import InfeasibleGeometry, NotConverged
from .geometry import HALF_PI, HEMISPHERE_AREA, HEMISPHERE_VOLUME, Problem, SphereReference
from .membrane import shear_difference_x, stretch
from .result import CAP, CYLINDER, FREE, Equilibrium, Profile

METHOD = "shooting"
POLE_START = 1e-3  # u0 = sqrt(a0): the cap integration starts at a0 = 1e-6 (series error ~ 5e-17)
MIN_RADIUS = 1e-3  # a free meridian pinching below this radius is a failed trial, not a solution
CAP_MODELS = ("free", "hemisphere")
RUNAWAY_STEPS = 10  # accepted steps with t stalled (< 1e-3) but the unknowns moving: an asymptote
STEPS_AFTER_FOLD = 10  # a family that turned back is followed this far for a second turn, no further
NEWTON_ITERATIONS = 30  # per Newton solve (one continuation step); max_iterations bounds the total
MAX_EVALUATIONS = 10000  # right-hand sides per region integration (a converged one needs ~300)


class _TrialFailed(Exception):
    """A trial point of the Newton iteration cannot be evaluated (pinch, P_c <= -1, ...)."""


class _Timeout(Exception):
    pass


class _BudgetExhausted(Exception):
    """All ``max_iterations`` Newton iterations of one start have been used."""


# --------------------------------------------------------------------------------------------
# the reference shape, as a fast scalar function
# --------------------------------------------------------------------------------------------
class ReferenceMap:
    """``r0(a)**2`` of the stress-free shape as a cheap scalar function, and its pole curvature.

    The sphere is exact: ``r0**2 = a (A - a) / (pi A)``. Any other reference is represented by a
    piecewise polynomial (64 equal pieces of ``[0, A]``, degree 12, interpolated at Chebyshev
    points and evaluated by Horner's rule in plain floats, which is ~100 times faster than a
    global Chebyshev series in a scalar ODE right-hand side) of the smooth ratio
    ``h(a) = r0(a)**2 / (a (A - a))``; this keeps the *relative* accuracy of ``r0**2`` (about
    1e-13) uniform up to the poles, where the stretch ``r / r0`` is a ratio of small numbers.

    Attributes
    ----------
    pole_curvature_squared : float
        ``kappa**2`` with ``r0**2 = a/pi - kappa**2 (a/pi)**2 / 4 + O(a**3)`` at ``a = 0``.
    """

    PIECES = 64
    DEGREE = 12

    def __init__(self, reference, area: float):
        self.area = float(area)
        if isinstance(reference, SphereReference):
            self._h0 = 1.0 / (math.pi * self.area)
            self._pieces = None
            c2 = -self._h0
        else:
            area_ = self.area

            def ratio(a):
                return reference.radius_squared(a) / (a * (area_ - a))

            self._edges = np.linspace(0.0, area_, self.PIECES + 1)
            self._pieces = []
            for lo, hi in zip(self._edges[:-1], self._edges[1:]):
                series = cheb.Chebyshev.interpolate(ratio, self.DEGREE, domain=[lo, hi])
                if lo == 0.0:
                    h0, dh0 = float(series(0.0)), float(series.deriv()(0.0))
                # monomials in the local variable t in [-1, 1], highest power first (Horner)
                self._pieces.append((float(lo), float(hi), [float(c) for c in cheb.cheb2poly(series.coef)[::-1]]))
            self._coef_table = np.array([coef for _, _, coef in self._pieces])
            self._h0 = h0
            c2 = area_ * dh0 - h0
        self.pole_curvature_squared = -4.0 * math.pi**2 * c2

    def radius_squared(self, a: float) -> float:
        """``r0(a)**2`` for a scalar ``a`` in ``[0, A]``."""
        if self._pieces is None:
            return a * (self.area - a) * self._h0
        i = min(max(int(a / self.area * self.PIECES), 0), self.PIECES - 1)
        lo, hi, coef = self._pieces[i]
        t = (2.0 * a - lo - hi) / (hi - lo)
        acc = 0.0
        for c in coef:
            acc = acc * t + c
        return a * (self.area - a) * acc

    def radius_squared_array(self, a):
        """``r0(a)**2`` for an array ``a``."""
        a = np.asarray(a, dtype=float)
        if self._pieces is None:
            return a * (self.area - a) * self._h0
        piece = np.clip((a / self.area * self.PIECES).astype(int), 0, self.PIECES - 1)
        lo, hi = self._edges[piece], self._edges[piece + 1]
        t = (2.0 * a - lo - hi) / (hi - lo)
        coef = self._coef_table[piece]
        acc = np.zeros_like(a)
        for k in range(coef.shape[-1]):
            acc = acc * t + coef[..., k]
        return a * (self.area - a) * acc


def pole_series(u: float, pressure_jump: float, pole_tension: float, mu: float, kappa2: float) -> np.ndarray:
    """State ``(r, theta, z, T, V, s)`` of the cap at ``a = u**2`` from the pole series.

    See the module docstring; truncation error ``O(s**5)``. ``pressure_jump`` is ``P_c + 1``.
    """
    k0 = pressure_jump / pole_tension
    t2 = mu * (kappa2 - k0 * k0) / 4.0
    theta3 = -t2 * k0 / pole_tension
    a = u * u
    s = math.sqrt(a / math.pi) * (1.0 + k0 * k0 * a / (24.0 * math.pi))
    r = s - k0 * k0 * s**3 / 6.0
    theta = k0 * s + theta3 * s**3
    z = 0.5 * k0 * s * s + 0.25 * (theta3 - k0**3 / 6.0) * s**4
    tension = pole_tension + t2 * s * s
    volume = 0.25 * math.pi * k0 * s**4
    return np.array([r, theta, z, r * tension, volume, s])


# --------------------------------------------------------------------------------------------
# right-hand sides (scalar math: solve_ivp calls them one point at a time)
# --------------------------------------------------------------------------------------------
def _tensions(a, r, theta, big_t, mu, ref):
    lam2 = r * r / ref.radius_squared(a)  # lambda_phi**2
    tau_m = big_t / r
    tau_phi = tau_m - shear_difference_x(lam2, mu)
    return tau_m, tau_phi


def _spend(budget):
    # a trial far from a solution can make the integrator crawl: bound its work
    budget[0] -= 1
    if budget[0] < 0:
        raise _TrialFailed("integration needs more than MAX_EVALUATIONS right-hand sides")


def _cap_rhs(u, y, pressure_jump, mu, ref, budget):
    """d y / d u in the cap, u = sqrt(a)."""
    _spend(budget)
    r, theta, _, big_t, _, _ = y
    sn, cs = math.sin(theta), math.cos(theta)
    tau_m, tau_phi = _tensions(u * u, r, theta, big_t, mu, ref)
    k_m = (2.0 * pressure_jump - tau_phi * sn / r) / tau_m
    g = u / (math.pi * r)  # ds/du = (da/du) (ds/da) = 2u / (2 pi r)
    return [g * cs, g * k_m, g * sn, g * tau_phi * cs, u * r * sn, g]


def _free_rhs(a, y, pressure_jump, mu, ref, budget):
    """d y / d a in the free region."""
    _spend(budget)
    r, theta, _, big_t, _, _ = y
    sn, cs = math.sin(theta), math.cos(theta)
    tau_m, tau_phi = _tensions(a, r, theta, big_t, mu, ref)
    k_m = (2.0 * pressure_jump - tau_phi * sn / r) / tau_m
    g = 1.0 / (2.0 * math.pi * r)
    return [g * cs, g * k_m, g * sn, g * tau_phi * cs, 0.5 * r * sn, g]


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
        ``time.monotonic()`` value after which any evaluation raises :class:`NotConverged`.
    """

    def __init__(self, problem: Problem, cap: str = "free", rtol: float = 1e-12, deadline: float = math.inf):
        if cap not in CAP_MODELS:
            raise ValueError(f"cap must be one of {CAP_MODELS}, got {cap!r}")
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
        y0 = np.array([1.0, HALF_PI, 0.0, p_c + 1.0, 0.0, 0.0])
        sol = solve_ivp(_free_rhs, (a_t, a_rim), y0, method="DOP853", rtol=self.rtol, atol=self.atol,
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
            total = cap_volume + 0.5 * (x[3] - a_cap) + free_end[4] - self.problem.indent_volume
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
    if cap not in CAP_MODELS:
        raise ValueError(f"cap must be one of {CAP_MODELS}, got {cap!r}")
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
        if any(np.allclose(x, e.info["unknowns"], rtol=1e-7, atol=1e-9) for e in equilibria):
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
def _region_profile(problem, ref, mu, a, r, z, theta, s, tau_m, code):
    lam_phi = stretch(r, ref.radius_squared_array(a))
    tau_phi = tau_m - shear_difference_x(lam_phi * lam_phi, mu)
    return Profile(a=a, s=s, r=r, z=z, theta=theta, tau_m=tau_m, tau_phi=tau_phi, lambda_m=1.0 / lam_phi,
                   lambda_phi=lam_phi, region=np.full(a.shape, code))


def _equilibrium(shooter: Shooter, x, info, points) -> Equilibrium:
    problem, ref, mu = shooter.problem, shooter.ref, shooter.params.mu
    p_c, pole_tension, a_cap, a_t = x
    _, ends = shooter.residual(x)
    parts = []
    if shooter.cap == "free":
        cap_sol = shooter.integrate_cap(p_c, pole_tension, a_cap, dense=True)
        u = np.linspace(POLE_START, math.sqrt(a_cap), points - 1)
        y = cap_sol.sol(u)
        y[:, -1] = cap_sol.y[:, -1]
        pole = np.array([[0.0], [0.0], [0.0], [0.0], [0.0], [0.0]])
        y = np.hstack([pole, y])
        a = np.concatenate([[0.0], u * u])
        with np.errstate(divide="ignore", invalid="ignore"):
            tau_m = np.where(y[0] > 0, y[3] / np.where(y[0] > 0, y[0], 1.0), pole_tension)
        cap_profile = _region_profile(problem, ref, mu, a, y[0], y[2], y[1], y[5], tau_m, CAP)
        cap_profile.lambda_phi[0] = cap_profile.lambda_m[0] = 1.0  # pole: isotropic, unstretched
        cap_profile.tau_phi[0] = pole_tension
        parts.append(cap_profile)
        cap_volume, cap_length, s_cap = float(cap_sol.y[4, -1]), float(cap_sol.y[2, -1]), float(cap_sol.y[5, -1])
    else:
        phi = np.linspace(0.0, HALF_PI, points)
        a = HEMISPHERE_AREA * (1.0 - np.cos(phi))
        parts.append(_region_profile(problem, ref, mu, a, np.sin(phi), 1.0 - np.cos(phi), phi, phi,
                                     np.full(phi.shape, p_c + 1.0), CAP))
        parts[-1].lambda_phi[0] = parts[-1].lambda_m[0] = 1.0
        parts[-1].tau_phi[0] = p_c + 1.0
        cap_volume, cap_length, s_cap = HEMISPHERE_VOLUME, 1.0, HALF_PI
    lcyl = (a_t - a_cap) / (2.0 * math.pi)
    if lcyl > 0:
        a = np.linspace(a_cap, a_t, 33)
        zc = cap_length + (a - a_cap) / (2.0 * math.pi)
        parts.append(_region_profile(problem, ref, mu, a, np.ones_like(a), zc, np.full(a.shape, HALF_PI),
                                     s_cap + (zc - cap_length), np.full(a.shape, p_c + 1.0), CYLINDER))
    free_sol = shooter.integrate_free(p_c, a_t, dense=True)
    a = np.linspace(a_t, problem.rim_area, points)
    y = free_sol.sol(a)
    y[:, 0], y[:, -1] = free_sol.y[:, 0], free_sol.y[:, -1]
    z_t, s_t = cap_length + lcyl, s_cap + lcyl
    parts.append(_region_profile(problem, ref, mu, a, y[0], z_t + y[2], y[1], s_t + y[5], y[3] / y[0], FREE))
    rim = free_sol.y[:, -1]
    turning = free_sol.y_events[2]
    free_reach = max(float(np.max(y[2])), float(rim[2]), *(float(e[2]) for e in turning))
    info = dict(info, pole_tension=float(pole_tension) if shooter.cap == "free" else None,
                unknowns=np.array(x, dtype=float), wall_exit=float(a_t))
    return Equilibrium(
        problem=problem, method=METHOD, internal_pressure_ratio=float(p_c), cap_area=float(a_cap),
        cap_volume=cap_volume, cap_length=cap_length, free_area=float(problem.rim_area - a_t),
        free_volume=float(rim[4]), free_length=float(rim[2]), free_reach=free_reach,
        rim_angle=float(rim[1]), rim_tension=float(rim[3] / rim[0]), profile=Profile.concatenate(parts),
        info=info)
