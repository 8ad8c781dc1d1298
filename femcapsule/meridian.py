"""The meridian ODE in the material coordinate: what the shooting and collocation solvers share.

:mod:`femcapsule.shooting` (Runge-Kutta + Newton) and :mod:`femcapsule.bvp` (``solve_bvp``
collocation) are two numerical methods for the same equations, written once here. Neither
shares code with the finite-element solver, whose independent check they are.

Equations (lengths / Rp, tensions / (Pp Rp / 2), pressures / Pp; :mod:`femcapsule.geometry`)
-----------------------------------------------------------------------------------------
State along the meridian: ``y = (r, theta, z, T, V, s)`` with ``T = r tau_m`` (regular at the
pole), ``V`` the volume accumulated from the start of the region and ``s`` the arc length.
With ``g = ds/da = 1 / (2 pi r)``::

    dr/da = g cos(theta)       dz/da = g sin(theta)        ds/da = g
    dtheta/da = g k_m,         k_m = (2 DeltaP - tau_phi sin(theta) / r) / tau_m   (normal balance)
    dT/da = g tau_phi cos(theta)                                              (tangential balance)
    dV/da = r sin(theta) / 2
    tau_m = T / r,   x = lambda_phi**2 = r**2 / r0(a)**2,   tau_phi = tau_m - D(x)

with ``D`` the shear law of :mod:`femcapsule.membrane` and ``r0(a)`` the stress-free shape
(:class:`ReferenceMap`). ``DeltaP = P_c + 1`` in the cap and ``P_c`` in the free region. The
first integrals of the axial force (``tau_m sin(theta) = (P_c + 1) r`` in the cap,
``r tau_m sin(theta) = P_c r**2 + 1`` in the free region) are *not* imposed: they are a
by-product, checked by the tests.

Regions and unknowns
--------------------
* cap ``[0, a_cap]``: integrated in ``u = sqrt(a)`` (which makes ``r ~ u / sqrt(pi)`` and every
  state component smooth at the pole) from ``u0 = POLE_START`` with the pole series below;
  end conditions ``r = 1``, ``theta = pi / 2``. With ``cap="hemisphere"`` (the paper's
  simplification) the cap is the hemisphere of radius 1 (``a_cap = 2 pi``) and is not solved.
* cylinder ``[a_cap, a_t]``: ``r = 1``, ``theta = pi / 2``, ``tau_m = P_c + 1``; nothing to
  integrate.
* free region ``[a_t, a_rim]``: starts tangent to the wall (``r = 1, theta = pi / 2,
  T = P_c + 1``) and must end at ``r = rc``.
* volume: ``V_cap + pi Lcyl + V_free - indent_volume = V`` with ``Lcyl = (a_t - a_cap) / (2 pi)``.

The unknowns are ``(P_c, tau_0, a_cap, a_t)`` (``tau_0``: the isotropic tension at the pole;
``P_c`` fixed at 0 for the pressure-less variant, which drops the volume condition).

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

truncated at ``O(s**5)`` (``~ 5e-17`` at the start ``a0 = POLE_START**2 = 1e-6``).
"""

from __future__ import annotations

import math
import time

import numpy as np
from numpy.polynomial import chebyshev as cheb

from .errors import NotConverged
from .geometry import HALF_PI, HEMISPHERE_AREA, HEMISPHERE_VOLUME, Problem, SphereReference
from .membrane import shear_difference_x, stretch
from .result import CAP, CYLINDER, FREE, Equilibrium, Profile

POLE_START = 1e-3  # u0 = sqrt(a0): the cap integration starts at a0 = 1e-6 (series error ~ 5e-17)
CAP_MODELS = ("free", "hemisphere")
CYLINDER_SAMPLES = 33  # profile points on the cylinder (it is straight: any number is exact)


def check_cap_model(cap: str) -> None:
    """ValueError unless ``cap`` is one of :data:`CAP_MODELS`."""
    if cap not in CAP_MODELS:
        raise ValueError(f"cap must be one of {CAP_MODELS}, got {cap!r}")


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
        # the ratio h is evaluated inside [0, A] only (held at its end value beyond)
        t = min(max((2.0 * a - lo - hi) / (hi - lo), -1.0), 1.0)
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
        t = np.clip((2.0 * a - lo - hi) / (hi - lo), -1.0, 1.0)
        coef = self._coef_table[piece]
        acc = np.zeros_like(a)
        for k in range(coef.shape[-1]):
            acc = acc * t + coef[..., k]
        return a * (self.area - a) * acc


def pole_series(u: float, pressure_jump: float, pole_tension: float, mu: float, kappa2: float) -> np.ndarray:
    """State ``(r, theta, z, T, V, s)`` of the cap at ``a = u**2`` from the pole series.

    See the module docstring; truncation error ``O(s**5)``. ``pressure_jump`` is ``P_c + 1``,
    ``kappa2`` the reference's :attr:`ReferenceMap.pole_curvature_squared`.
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


def wall_exit_state(p_c: float) -> np.ndarray:
    """State ``(r, theta, z, T, V, s)`` where the free region leaves the wall (z, V, s from 0)."""
    return np.array([1.0, HALF_PI, 0.0, p_c + 1.0, 0.0, 0.0])


# --------------------------------------------------------------------------------------------
# the right-hand side, written once for scalars (shooting) and arrays over nodes (collocation)
# --------------------------------------------------------------------------------------------
def slopes(x, y, pressure_jump, mu, r0_squared, in_u, sin=math.sin, cos=math.cos):
    """``dy/dx`` of the state ``y = (r, theta, z, T, V, s)`` (module docstring), as a list.

    ``x`` is ``u = sqrt(a)`` in the cap (``in_u``: every slope times ``da/du = 2u``) and ``a``
    in the free region; ``pressure_jump`` is ``P_c + 1`` in the cap and ``P_c`` in the free
    region. For a scalar ODE step pass ``r0_squared = ReferenceMap.radius_squared`` and the math
    module's sin and cos (the defaults, ~20 times faster than numpy's on floats); for arrays
    over nodes (``y`` of shape (6, m)) ``ReferenceMap.radius_squared_array``, ``np.sin``,
    ``np.cos``. The same operations in the same order either way, so both methods evaluate the
    same floating-point function. No checks: ``r``, ``T`` must be positive (the callers' events
    and trial checks keep them so).
    """
    r, theta, big_t = y[0], y[1], y[3]
    a = x * x if in_u else x
    tau_m = big_t / r
    tau_phi = tau_m - shear_difference_x(r * r / r0_squared(a), mu)
    sn, cs = sin(theta), cos(theta)
    k_m = (2.0 * pressure_jump - tau_phi * sn / r) / tau_m
    if in_u:
        g, dv = x / (math.pi * r), x * r * sn  # ds/du = (da/du) (ds/da) = 2u / (2 pi r)
    else:
        g, dv = 1.0 / (2.0 * math.pi * r), 0.5 * r * sn
    return [g * cs, g * k_m, g * sn, g * tau_phi * cs, dv, g]


MATCH_LAYERS = 10.0   # the outer meridian is taken this many layer widths before the rim (e^-10 of the layer left)


def apparent_angle(problem: Problem, r0_squared, p_c: float, a_match: float, state, z_centre: float):
    """(theta_app, alpha_app) of an equilibrium with bending: the one definition every method uses.

    The free meridian just outside the rim's boundary layer (``state`` = (r, theta, z, r tau_hat, V,
    s) at the material coordinate ``a_match``, MATCH_LAYERS layer widths before the rim, with
    tau_hat = tau_m - (kappa/2)(k_phi^2 - k_m^2) the in-plane tension) is continued to the sphere by
    the tension-only meridian ODE (:func:`slopes`, kappa = 0, the same P_c and shear law);
    theta_app is its angle where it meets the sphere and alpha_app the sphere's polar angle there
    (the apparent perimeter); ``z_centre`` is the sphere's centre in the frame of ``state``'s z.
    The contact angle a Young-Dupre analysis of the picture sees is pi - |theta_app - alpha_app|.
    (NaN, NaN) if the continued meridian misses the sphere."""
    from scipy.integrate import solve_ivp

    rs = problem.sphere_radius

    def hit(_, yy):
        return math.hypot(yy[0], yy[2] - z_centre) - rs

    hit.terminal, hit.direction = True, -1.0
    span = (a_match, a_match + 4.0 * (problem.rim_area - a_match) + 1.0)
    run = solve_ivp(lambda aa, yy: slopes(aa, yy, p_c, problem.mu, r0_squared, False), span, list(map(float, state)),
                    method="DOP853", rtol=1e-11, atol=1e-13, events=hit)
    if not run.t_events[0].size:
        return math.nan, math.nan
    r_e, th_e, z_e = run.y_events[0][0][:3]
    return float(th_e), float(math.atan2(r_e, z_centre - z_e))


def volume_total(problem: Problem, cap_volume: float, a_cap: float, a_t: float, free_volume: float) -> float:
    """Capsule volume from its regions: cap + cylinder ``(a_t - a_cap) / 2`` + free - sphere segment."""
    return cap_volume + 0.5 * (a_t - a_cap) + free_volume - problem.indent_volume


# --------------------------------------------------------------------------------------------
# the returned equilibrium, from sampled states
# --------------------------------------------------------------------------------------------
def region_profile(ref: ReferenceMap, mu: float, a, r, z, theta, s, tau_m, code) -> Profile:
    """Profile of one region from its samples; stretches from ``ref``, ``tau_phi`` from the law."""
    lam_phi = stretch(r, ref.radius_squared_array(a))
    tau_phi = tau_m - shear_difference_x(lam_phi * lam_phi, mu)
    return Profile(a=a, s=s, r=r, z=z, theta=theta, tau_m=tau_m, tau_phi=tau_phi, lambda_m=1.0 / lam_phi,
                   lambda_phi=lam_phi, region=np.full(np.shape(a), code))


def _unstretched_pole(profile: Profile, pole_tension: float) -> Profile:
    # the pole: isotropic and unstretched (r / r0 is 0 / 0 there)
    profile.lambda_phi[0] = profile.lambda_m[0] = 1.0
    profile.tau_phi[0] = pole_tension
    return profile


def equilibrium(problem: Problem, method: str, ref: ReferenceMap, mu: float, unknowns, cap, free, free_reach: float,
                info: dict, points: int) -> Equilibrium:
    """The Equilibrium of the unknowns ``(P_c, tau_0, a_cap, a_t)`` from sampled region states.

    Parameters
    ----------
    cap : (a, y) or None
        Samples of the solved cap without the pole (``a`` increasing to ``a_cap``, ``y`` of shape
        (6, n), the last column the end state); None for the hemisphere cap model.
    free : (a, y)
        Samples of the free region from the wall exit (first column) to the rim (last).
    free_reach : float
        Largest ``z`` of the free region beyond the wall exit (the method knows it best).
    info : dict
        The method's SolverInfo fields; ``pole_tension``, ``unknowns`` and ``wall_exit`` are added.
    points : int
        Samples of the hemisphere cap when ``cap`` is None.
    """
    p_c, pole_tension, a_cap, a_t = (float(v) for v in unknowns)
    parts = []
    if cap is not None:
        a_samples, y = cap
        y = np.hstack([np.zeros((6, 1)), y])
        a = np.concatenate([[0.0], a_samples])
        with np.errstate(divide="ignore", invalid="ignore"):
            tau_m = np.where(y[0] > 0, y[3] / np.where(y[0] > 0, y[0], 1.0), pole_tension)
        parts.append(_unstretched_pole(region_profile(ref, mu, a, y[0], y[2], y[1], y[5], tau_m, CAP), pole_tension))
        cap_volume, cap_length, s_cap = float(y[4, -1]), float(y[2, -1]), float(y[5, -1])
    else:
        phi = np.linspace(0.0, HALF_PI, points)
        a = HEMISPHERE_AREA * (1.0 - np.cos(phi))
        parts.append(_unstretched_pole(region_profile(ref, mu, a, np.sin(phi), 1.0 - np.cos(phi), phi, phi,
                                                      np.full(phi.shape, p_c + 1.0), CAP), p_c + 1.0))
        cap_volume, cap_length, s_cap = HEMISPHERE_VOLUME, 1.0, HALF_PI
    lcyl = (a_t - a_cap) / (2.0 * math.pi)
    if lcyl > 0:
        a = np.linspace(a_cap, a_t, CYLINDER_SAMPLES)
        zc = cap_length + (a - a_cap) / (2.0 * math.pi)
        parts.append(region_profile(ref, mu, a, np.ones_like(a), zc, np.full(a.shape, HALF_PI),
                                    s_cap + (zc - cap_length), np.full(a.shape, p_c + 1.0), CYLINDER))
    a, y = free
    z_t, s_t = cap_length + lcyl, s_cap + lcyl
    parts.append(region_profile(ref, mu, a, y[0], z_t + y[2], y[1], s_t + y[5], y[3] / y[0], FREE))
    rim = y[:, -1]
    info = dict(info, pole_tension=pole_tension if cap is not None else None,
                unknowns=np.array([p_c, pole_tension, a_cap, a_t], dtype=float), wall_exit=a_t)
    return Equilibrium(
        problem=problem, method=method, internal_pressure_ratio=p_c, cap_area=a_cap,
        cap_volume=cap_volume, cap_length=cap_length, free_area=float(problem.rim_area - a_t),
        free_volume=float(rim[4]), free_length=float(rim[2]), free_reach=float(free_reach),
        rim_angle=float(rim[1]), rim_tension=float(rim[3] / rim[0]), profile=Profile.concatenate(parts), info=info)


def distinct(equilibria, unknowns, rtol: float, atol: float) -> bool:
    """Whether ``unknowns`` differ from those of every equilibrium in ``equilibria``."""
    return not any(np.allclose(unknowns, e.info["unknowns"], rtol=rtol, atol=atol) for e in equilibria)


# --------------------------------------------------------------------------------------------
# several families within one time limit
# --------------------------------------------------------------------------------------------
class FamilyClock:
    """Deadlines for the families (one per fluid start) of one solve that share a time limit.

    A family that takes all the time must not cost the equilibria of the others (issue 15), so
    each family gets an equal share of the time left when it starts: ``n`` families, the first
    ``1/n`` of the limit, the last all that is left. A family stopped by its share while later
    families still had time reserved is tried again at the end, from the start, with the time
    then left (shared equally among such families); one stopped by the limit itself is
    *unfinished*: :meth:`warnings` names it in every equilibrium the other families found, and
    when none was found the solve is NotConverged, never "no equilibrium".

    Usage: ``for k, deadline in clock.families(): ...``, calling :meth:`timed_out` (k) when
    family k stopped at its deadline (the generator reads it before the next family).
    """

    def __init__(self, n: int, time_limit: float, end: float | None = None):
        self.n = n
        self.time_limit = time_limit
        self.end = time.monotonic() + time_limit if end is None else end
        self.unfinished: list[int] = []
        self._retry: list[int] = []
        self._can_retry = False
        self._detail: dict[int, str] = {}

    def families(self):
        """Yields ``(k, deadline)`` (``time.monotonic()`` values) for every family to run."""
        for k in range(self.n):
            left = max(self.end - time.monotonic(), 0.0)
            self._can_retry = k < self.n - 1
            yield k, time.monotonic() + left / (self.n - k)
        retry, self._retry = self._retry, []
        self._can_retry = False
        for i, k in enumerate(retry):
            left = self.end - time.monotonic()
            if left <= 0.0:
                self.unfinished += retry[i:]
                break
            yield k, time.monotonic() + left / (len(retry) - i)
        self.unfinished.sort()

    def timed_out(self, k: int, detail: str = "") -> None:
        """Family ``k`` stopped at the deadline it was given (``detail``: how far it got)."""
        (self._retry if self._can_retry else self.unfinished).append(k)
        self._detail[k] = detail

    def warnings(self) -> list[str]:
        """One warning per unfinished family (for the equilibria of the others)."""
        return [f"the family from fluid start {k} was not finished within the time limit of {self.time_limit:g} s"
                + (f" ({self._detail[k]})" if self._detail.get(k) else "") for k in self.unfinished]

    def not_converged(self, method: str, others=()) -> NotConverged:
        """The NotConverged of a solve that found nothing and left families unfinished; ``others``:
        the messages of how the finished families ended."""
        told = "; ".join([*self.warnings(), *others])
        return NotConverged(f"{method}: time limit of {self.time_limit:g} s reached: {told}")
