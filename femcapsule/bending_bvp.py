"""Collocation solver with bending stiffness: the shear + Helfrich equilibrium by ``solve_bvp``.

The independent method of issue 16 (docs/model.md section 15 gives the derivation): the
Euler-Lagrange (Pontryagin) equations of the energy E = W_el - Pp V_bore - Pc (V - V0) in the
material coordinate ``a``, shear law from :mod:`femcapsule.membrane`, Helfrich energy
``(kappa/2) K**2`` with ``K = k_m + k_phi``. Shares no code with ``femcapsule/fe``; the kappa = 0
start is :func:`femcapsule.bvp.solve` (collocation without bending).

State of a region (lengths / Rp, tensions / (Pp Rp / 2), kappa = 2 kappa_dim / (Pp Rp^3)):
``y = (r, theta, K, R, z, V, s)``, ``R`` the radial ring force / (pi Rp^2 Pp), and with
``g = ds/da = 1/(2 pi r)``, ``F_z = P r**2 + c`` the axial ring force (``P = P_c + 1, c = 0`` in
the cap, ``P = P_c, c = 1`` in the free region)::

    r' = g cos(theta)      theta' = g k_m,  k_m = K - sin(theta)/r      K' = g Q / kappa
    Q  = (R sin(theta) - F_z cos(theta)) / r                          (transverse shear, = dM/ds)
    R' = g [-D(x) + (c sin(theta) + R cos(theta))/r + kappa K (k_m - k_phi) - P r sin(theta)]
    z' = g sin(theta)      V' = r sin(theta) / 2      s' = g

Boundary conditions: pole regular (series below, unknowns ``k0, tau0``); ``r = 1, theta = pi/2,
K = 1`` (k_m = 0) at both wall junctions; ``r = rc, theta = pi + alpha`` at the rim; the volume.
Unknowns ``p = (P_c, k0, tau0, a_cap, a_t)``. The bending moment jump at the rim is an output.

Failure modes: InfeasibleGeometry (no kappa = 0 start, or the family loses its seal), NotConverged
(solve_bvp fails along the kappa continuation, or the time limit), SceneError (pressure-less
variant or the hemisphere cap with bending).
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np
from scipy.integrate import solve_bvp
from scipy.optimize import brentq

from . import bvp, families
from .errors import InfeasibleGeometry, NotConverged, SceneError
from .geometry import HALF_PI, Problem
from .membrane import shear_difference_x, strain_energy_x
from .meridian import CYLINDER_SAMPLES, POLE_START, FamilyClock, ReferenceMap, distinct, region_profile
from .result import CAP, CYLINDER, FREE, Bending, Equilibrium, Profile

METHOD = "bvp"
ROWS = 7
MAX_STEPS = 40            # solve_bvp calls of one kappa continuation
STEP_MIN_NODES = 4000     # mesh cap of a continuation step: max(4 x its start mesh, this)
DIRECT_MAX_NODES = 12000  # mesh cap of a solve from the kappa = 0 shape (the solutions found need 2000-6000;
# a failing solve grows its mesh to the cap first, which costs minutes at 50000)
MAX_JUMP = 0.25           # a continuation step may change P_c by at most this fraction of P_c + 1 (else a
# branch jump is suspected: the step is halved, and near a fold in kappa the continuation stalls)
DEFAULT_TIME_LIMIT = 60.0
GAUSS = np.polynomial.legendre.leggauss(4)   # per collocation interval, for the energy quadrature
GAUSS_FINE = np.polynomial.legendre.leggauss(96)  # cylinder and contact (smooth) integrals


class _Timeout(Exception):
    pass


def _slopes(x, y, pressure, axial, mu, kappa, r0sq, in_u):
    """dy/dx of one region (module docstring); x = u = sqrt(a) in the cap (``in_u``), else a."""
    r, th, big_k, big_r = y[0], y[1], y[2], y[3]
    a = x * x if in_u else x
    sn, cs = np.sin(th), np.cos(th)
    k_phi = sn / r
    k_m = big_k - k_phi
    q = (big_r * sn - (pressure * r * r + axial) * cs) / r
    d = shear_difference_x(r * r / r0sq(a), mu)
    d_big_r = -d + (axial * sn + big_r * cs) / r + kappa * big_k * (k_m - k_phi) - pressure * r * sn
    if in_u:
        g, dv = x / (math.pi * r), x * r * sn
    else:
        g, dv = 1.0 / (2.0 * math.pi * r), 0.5 * r * sn
    return np.vstack([g * cs, g * k_m, g * q / kappa, g * d_big_r, g * sn, dv, g])


def pole_state(u, pressure, k0, tau0, kappa):
    """State at ``a = u**2`` of the regular solution near the pole: ``K = 2 k0 + K2 s**2`` with
    ``K2 = (tau0 k0 - P) / (2 kappa)`` (from K' = Q / kappa, Q = (tau0 k0 - P) s), theta = k0 s +
    K2 s**3 / 4; truncation O(s**3) in R and r, O(s**4) in K (s ~ 6e-4 at POLE_START)."""
    a = u * u
    s = math.sqrt(a / math.pi) * (1.0 + k0 * k0 * a / (24.0 * math.pi))
    k2 = (tau0 * k0 - pressure) / (2.0 * kappa)
    th3 = 0.25 * k2
    r = s - k0 * k0 * s**3 / 6.0
    return np.array([r, k0 * s + th3 * s**3, 2.0 * k0 + k2 * s * s, tau0 * s,
                     0.5 * k0 * s * s + 0.25 * (th3 - k0**3 / 6.0) * s**4, 0.25 * math.pi * k0 * s**4, s])


class _System:
    """The stacked BVP: cap rows 0-6 (in u), free region rows 7-13 (in a), t in [0, 1]."""

    def __init__(self, problem: Problem, kappa: float, deadline: float = math.inf):
        self.problem, self.kappa, self.deadline = problem, kappa, deadline
        self.ref = ReferenceMap(problem.reference, problem.area)
        self.u0 = POLE_START
        self.rim_angle = math.pi + problem.contact_half_angle

    def cap_u(self, t, a_cap):
        return self.u0 + (math.sqrt(max(a_cap, 4.0 * self.u0**2)) - self.u0) * t

    def rhs(self, t, y, p):
        if time.monotonic() > self.deadline:
            raise _Timeout()
        p_c, _, _, a_cap, a_t = p
        mu, r0sq = self.problem.mu, self.ref.radius_squared_array
        big_u = math.sqrt(max(a_cap, 4.0 * self.u0**2))
        u = self.u0 + (big_u - self.u0) * t
        cap = _slopes(u, y[:ROWS], p_c + 1.0, 0.0, mu, self.kappa, r0sq, True) * (big_u - self.u0)
        a = a_t + (self.problem.rim_area - a_t) * t
        free = _slopes(a, y[ROWS:], p_c, 1.0, mu, self.kappa, r0sq, False) * (self.problem.rim_area - a_t)
        return np.vstack([cap, free])

    def bc(self, ya, yb, p):
        p_c, k0, tau0, a_cap, a_t = p
        pb = self.problem
        cap_a = ya[:ROWS] - pole_state(self.u0, p_c + 1.0, k0, tau0, self.kappa)
        cap_b = [yb[0] - 1.0, yb[1] - HALF_PI, yb[2] - 1.0]
        free_a = [ya[7] - 1.0, ya[8] - HALF_PI, ya[9] - 1.0, ya[11], ya[12], ya[13]]
        free_b = [yb[7] - pb.contact_radius, yb[8] - self.rim_angle]
        volume = yb[5] + 0.5 * (a_t - a_cap) + yb[12] - pb.indent_volume
        return np.concatenate([cap_a, cap_b, free_a, free_b, [(volume - pb.volume) / pb.volume]])


def _mesh(system: _System, a_cap, a_t, layer, base=80):
    """t nodes: uniform plus geometric clusters at the three layers (cap end, wall exit, rim)."""
    pb = system.problem
    span_u = math.sqrt(a_cap) - system.u0
    widths = [2.0 * math.pi * layer / (2.0 * math.sqrt(a_cap)) / span_u,      # cap end, in u
              2.0 * math.pi * layer / (pb.rim_area - a_t),                    # wall exit
              2.0 * math.pi * pb.contact_radius * layer / (pb.rim_area - a_t)]  # rim
    steps = np.geomspace(1e-2, 12.0, 40)
    t = [np.linspace(0.0, 1.0, base), 1.0 - widths[0] * steps, widths[1] * steps, 1.0 - widths[2] * steps]
    t = np.unique(np.clip(np.concatenate(t), 0.0, 1.0))
    return t[np.concatenate([[True], np.diff(t) > 1e-9])]


def _guess(system: _System, eq0: Equilibrium, kappa: float):
    """Mesh, state and parameters for ``kappa`` from the kappa = 0 equilibrium ``eq0`` (free cap),
    with the boundary layers put in by hand: the elastica layer theta_out + 4 atan(tan(phi0/4)
    e^(-sigma/lambda)) at the rim, curvature relaxing to K = 1 at the wall junctions."""
    pb = system.problem
    p_c, a_cap, a_t = eq0.internal_pressure_ratio, eq0.cap_area, eq0.wall_exit
    tau_c = max(eq0.rim_tension, 1e-3)
    layer = math.sqrt(kappa / tau_c)
    t = _mesh(system, a_cap, a_t, layer)
    rows = []
    for region, a in ((CAP, system.cap_u(t, a_cap) ** 2), (FREE, a_t + (pb.rim_area - a_t) * t)):
        pr = eq0.profile.select(region)
        x, src = (np.sqrt(a), np.sqrt(pr.a)) if region == CAP else (a, pr.a)
        r, th = np.interp(x, src, pr.r), np.interp(x, src, pr.theta)
        z, s = np.interp(x, src, pr.z - pr.z[0]), np.interp(x, src, pr.s - pr.s[0])
        tau = np.interp(x, src, pr.tau_m)
        k_m = np.interp(x, src, np.gradient(pr.theta, pr.s))
        dv = 0.5 * r * np.sin(th)
        vol = np.concatenate([[0.0], np.cumsum(0.5 * (dv[1:] + dv[:-1]) * np.diff(a))])
        end = s[-1] if region == CAP else s[0]
        sigma = np.abs(s - end)
        big_k = k_m + np.sin(th) / np.maximum(r, 1e-12)
        if region == CAP:
            big_k[0] = 2.0 * k_m[0]
        big_k += (1.0 - big_k[-1 if region == CAP else 0]) * np.exp(-sigma / layer)
        if region == FREE:
            phi0 = system.rim_angle - th[-1]
            sig = s[-1] - s
            damp = math.tan(phi0 / 4.0) * np.exp(-sig / layer)
            th = th + 4.0 * np.arctan(damp)
            big_k += 4.0 * damp / (layer * (1.0 + damp * damp))
        rows.append(np.vstack([r, th, big_k, r * tau * np.cos(th), z, vol, s]))
    cap_prof = eq0.profile.select(CAP)
    k0 = float(np.gradient(cap_prof.theta, cap_prof.s)[0])
    tau0 = float(cap_prof.tau_m[0])
    return t, np.vstack(rows), np.array([p_c, k0, tau0, a_cap, a_t])


def _run(system, t, y, p, tol, max_nodes):
    if time.monotonic() > system.deadline:
        raise _Timeout()
    with np.errstate(all="ignore"):
        sol = solve_bvp(system.rhs, system.bc, t, y, p=p, tol=tol, bc_tol=tol / 10.0, max_nodes=max_nodes)
    ok = sol.status == 0 and np.all(np.isfinite(sol.y)) and np.all(np.isfinite(sol.p)) and np.all(sol.y[[0, 7]] > 0)
    return sol, ok


def continue_kappa(system: _System, sol, kappa_from: float, kappa_to: float, tol, max_nodes, history):
    """Move kappa from ``kappa_from`` (solved: ``sol``) to ``kappa_to`` by geometric steps (at most a
    decade; halved on failure or on a suspected branch jump, |Delta P_c| > MAX_JUMP (P_c + 1);
    doubled on success), each solve started from the last solution on a fresh graded mesh.
    NotConverged when the step falls below 1e-3 decades (e.g. at a fold of the family in kappa,
    which this natural-parameter continuation cannot pass) or after MAX_STEPS solves."""
    log_now, log_to = math.log(kappa_from), math.log(kappa_to)
    # at most a decade per step; a step that needs the mesh refined more than 4 times over is too
    # long: it fails cheaply (capped mesh) and is halved
    step = math.copysign(min(abs(log_to - log_now), math.log(10.0)), log_to - log_now)
    for _ in range(MAX_STEPS):
        last = abs(step) >= abs(log_to - log_now)
        trial_log = log_to if last else log_now + step
        system.kappa = kappa_to if last else math.exp(trial_log)
        # a fresh mesh graded for the new layer width (solve_bvp only adds nodes: the old
        # layer's nodes would be kept and the mesh would grow at every step)
        mesh = _mesh(system, sol.p[3], sol.p[4], math.sqrt(system.kappa / max(sol.p[0] + 1.0, 1e-3)))
        nodes = min(max_nodes, max(4 * sol.x.size, STEP_MIN_NODES))
        trial, ok = _run(system, mesh, sol.sol(mesh), sol.p, tol, nodes)
        history.append(float(np.max(trial.rms_residuals)) if trial.rms_residuals.size else math.nan)
        if ok and abs(trial.p[0] - sol.p[0]) > MAX_JUMP * abs(sol.p[0] + 1.0):
            ok = False
        if ok:
            log_now, sol = trial_log, trial
            if last:
                return sol
            step *= 2.0
        else:
            step *= 0.5
            if abs(step) < 1e-3 * math.log(10.0):
                break
    system.kappa = math.exp(log_now)
    raise NotConverged(f"bvp (bending): kappa continuation stalled at kappa_bar = {math.exp(log_now):.4g} on the way "
                       f"to {kappa_to:.4g} ({trial.message})", history)


def _from_zero(system: _System, eq0: Equilibrium, tol, max_nodes, history):
    """The solution at ``system.kappa`` from the kappa = 0 equilibrium: a direct solve from the
    layered guess; else the guess at kappa_target / 10**k (k = 1, 2) and kappa continued up. A
    solve that moves P_c by more than MAX_JUMP (P_c + 1) from its start is taken for a jump to
    another branch and not accepted."""
    target = system.kappa
    for start in (target, target / 10.0, target / 100.0):
        system.kappa = start
        t, y, p = _guess(system, eq0, start)
        sol, ok = _run(system, t, y, p, tol, min(max_nodes, DIRECT_MAX_NODES))
        history.append(float(np.max(sol.rms_residuals)) if sol.rms_residuals.size else math.nan)
        if ok and abs(sol.p[0] - p[0]) > MAX_JUMP * abs(p[0] + 1.0):
            ok = False          # another branch, suspected: approach by a smaller kappa and continuation
        if ok:
            return sol if start == target else continue_kappa(system, sol, start, target, tol, max_nodes, history)
    system.kappa = target
    raise NotConverged(f"bvp (bending): no convergence from the kappa = 0 equilibrium ({sol.message})", history)


def solve(problem: Problem, **options) -> list[Equilibrium]:
    """Equilibria of ``problem`` by collocation: method "bvp" of the registry.

    ``problem.kappa == 0``: exactly :func:`femcapsule.bvp.solve` (``options`` passed unchanged).
    ``problem.kappa > 0``: :func:`solve_bending` (its keywords: ``tol``, ``cap``, ``max_nodes``,
    ``time_limit``, ``profile_points``, ``release_rate``).
    """
    if problem.kappa <= 0.0:
        return bvp.solve(problem, **options)
    return solve_bending(problem, **options)


def solve_bending(problem: Problem, *, tol: float = 1e-8, cap: str = "free", max_nodes: int = 50000,
                  time_limit: float = DEFAULT_TIME_LIMIT, profile_points: int = 201,
                  release_rate: bool = True) -> list[Equilibrium]:
    """Equilibria with bending stiffness (``problem.kappa > 0``), one per kappa = 0 equilibrium.

    Each kappa = 0 equilibrium of :func:`femcapsule.bvp.solve` (free cap) is continued in kappa
    (:func:`_from_zero`). Every equilibrium gets its Bending record, the curvature profile
    (``Profile.k_m``; ``tau_m``, ``tau_phi`` are the in-plane elastic tensions, without the bending
    stresses), ``energy`` E (:func:`potential_energy`, units Pp Rp^3, up to a constant: compare
    equilibria of this method only) and, with ``release_rate``, G = dE/dA_c (units Pp Rp) by a
    Richardson-extrapolated central difference of E in rc (:func:`release_rate_of`: four extra
    solves). ``tol``: solve_bvp's relative collocation residual (boundary conditions tol / 10).
    ``time_limit``: seconds for the kappa = 0 start (:func:`femcapsule.bvp.solve`) and again for the bending stage. Families that
    could not be continued are named in the warnings of the equilibria found.

    Raises SceneError (pressure-less variant, hemisphere cap), InfeasibleGeometry (no kappa = 0
    start; or every solution found is unsealed, Lcyl < 0, or has P_c + 1 <= 0), NotConverged
    (solve_bvp fails on every family, or the time limit).
    """
    if cap != "free":
        raise SceneError(f"solver.cap = {cap!r}: with bending the cap must be solved (\"free\"): a hemisphere "
                         "meets the wall with a curvature jump", "solver.cap")
    if problem.pressureless:
        raise SceneError("solver.variant = \"pressureless\" is not solved with bending", "solver.variant")
    starts = bvp.solve(replace(problem, kappa=0.0), tol=tol, cap="free", time_limit=time_limit)
    # the bending stage gets its own time limit, shared by the families as in bvp (FamilyClock: an
    # equal share each, and a family stopped by its share is tried again with the time left at the end)
    clock = FamilyClock(len(starts), time_limit)
    out, failures, lost = [], [], []
    for family, deadline in clock.families():
        eq0 = starts[family]
        history: list[float] = []
        system = _System(problem, problem.kappa, deadline)
        try:
            sol = _from_zero(system, eq0, tol, max_nodes, history)
            families.check_sealed(problem, sol.p[0], (sol.p[4] - sol.p[3]) / (2.0 * math.pi))
        except _Timeout:
            clock.timed_out(family, "bending stage")
            continue
        except (NotConverged, InfeasibleGeometry) as exc:
            failures.append(exc)
            lost.append(f"the family from kappa = 0 equilibrium {family} (smallest free area first) was not "
                        f"continued to the bending modulus: {exc}")
            continue
        if not distinct([e for e, _ in out], [sol.p[0], sol.p[2], sol.p[3], sol.p[4]], rtol=1e-6, atol=1e-8):
            continue
        system.deadline = math.inf
        eq = equilibrium(system, sol, dict(
            iterations=len(history), residual=float(np.max(sol.rms_residuals)), tolerance=tol,
            nodes=int(sol.x.size), history=history, cap_model="free", family=eq0.info.get("family"),
            branch=eq0.info.get("branch"), path="kappa = 0 collocation solution continued in the bending modulus"),
            profile_points)
        if release_rate:
            try:
                eq.release_rate = release_rate_of(system, sol, tol, max_nodes)
            except NotConverged as exc:
                eq.info.warnings.append(f"energy release rate not established ({exc})")
        out.append((eq, eq0))
    lost += clock.warnings()
    if not out:
        if clock.unfinished:
            raise clock.not_converged("bvp (bending)", [str(e) for e in failures])
        infeasible = [e for e in failures if isinstance(e, InfeasibleGeometry)]
        raise infeasible[0] if infeasible else failures[0]
    for eq, eq0 in out:          # what the kappa = 0 start and the other families left undone
        eq.info.warnings.extend(w for w in [*eq0.info.warnings, *lost] if w not in eq.info.warnings)
    out = [eq for eq, _ in out]
    out.sort(key=lambda e: e.free_area)
    return out


def _at_contact(system, sol, rc, tol, max_nodes):
    """The solution of the same problem at contact radius ``rc``, started from ``sol``."""
    moved = _System(replace(system.problem, contact_radius=rc), system.kappa)
    new, ok = _run(moved, sol.x, sol.sol(sol.x), sol.p, tol, max_nodes)
    if not ok:
        raise NotConverged(f"bvp (bending): no solution at rc = {rc:.6g} next to the equilibrium ({new.message})")
    return moved, new


def release_rate_of(system, sol, tol, max_nodes, step: float = 1e-3) -> float:
    """G = dE/dA_c (units Pp Rp) from :func:`potential_energy` at fixed Pp, A, V: the central
    quotient D(h) = (E(rc (1 + h)) - E(rc (1 - h))) / (A_c(rc (1 + h)) - A_c(rc (1 - h))) at h = step
    and 2 step, Richardson-extrapolated, (4 D(step) - D(2 step)) / 3 (D's error is even in h: the
    extrapolation leaves O(step^4)). Four extra solves; D(step) alone was 6e-7 to 9e-7 off
    (tests/test_bending_xcheck.py), too much for a 1e-6 cross-check of the FE's G."""
    rc = system.problem.contact_radius

    def quotient(h):
        values = []
        for sign in (1.0, -1.0):
            moved, new = _at_contact(system, sol, rc * (1.0 + sign * h), tol, max_nodes)
            values.append((potential_energy(moved, new), moved.problem.contact_area))
        return (values[0][0] - values[1][0]) / (values[0][1] - values[1][1])

    return (4.0 * quotient(step) - quotient(2.0 * step)) / 3.0


def _quadrature(fun, nodes, rule=GAUSS):
    """int fun(x) dx over [nodes[0], nodes[-1]], Gauss-Legendre on every interval of ``nodes``."""
    x, w = rule
    lo, hi = nodes[:-1, None], nodes[1:, None]
    pts = 0.5 * (hi - lo) * x[None, :] + 0.5 * (hi + lo)
    return float(np.sum(fun(pts.ravel()).reshape(pts.shape) * w[None, :] * 0.5 * (hi - lo)))


def potential_energy(system: _System, sol) -> float:
    """E = W_el - Pp V_bore + const (units Pp Rp^3; physics.md), by quadrature of the solution:
    shear + bending energy over cap, cylinder, free region and the bonded contact, minus
    f (Lcyl + z_free - h) + Pp V_cap. Independent of the ODE (only the shape r, theta, K is used)."""
    pb, kappa, mu = system.problem, system.kappa, system.problem.mu
    p_c, k0, tau0, a_cap, a_t = sol.p
    r0sq = system.ref.radius_squared_array
    t = sol.x
    big_u = math.sqrt(a_cap)

    def density(a, y):
        x = y[0] ** 2 / r0sq(a)
        return strain_energy_x(x, mu) + 0.5 * kappa * y[2] ** 2

    def cap(tt):
        u = system.cap_u(tt, a_cap)
        return density(u * u, sol.sol(tt)[:ROWS]) * 2.0 * u * (big_u - system.u0)

    def free(tt):
        a = a_t + (pb.rim_area - a_t) * tt
        return density(a, sol.sol(tt)[ROWS:]) * (pb.rim_area - a_t)

    w_el = _quadrature(cap, t) + _quadrature(free, t) + 0.5 * kappa * (2.0 * k0) ** 2 * system.u0 ** 2
    if a_t > a_cap:                      # the cylinder: r = 1, K = 1
        w_el += _quadrature(lambda a: strain_energy_x(1.0 / r0sq(a), mu) + 0.5 * kappa, np.array([a_cap, a_t]),
                            GAUSS_FINE)
    rs, alpha = pb.sphere_radius, pb.contact_half_angle

    def contact(phi):                    # polar angle on the sphere from its pole; K = -2 / Rs
        a = pb.area - 2.0 * math.pi * rs * rs * (1.0 - np.cos(phi))
        x = (rs * np.sin(phi)) ** 2 / r0sq(a)
        return (strain_energy_x(x, mu) + 0.5 * kappa * 4.0 / rs**2) * 2.0 * math.pi * rs * rs * np.sin(phi)

    w_el += _quadrature(contact, np.array([0.0, alpha]), GAUSS_FINE)
    end = sol.y[:, -1]
    lcyl = (a_t - a_cap) / (2.0 * math.pi)
    return 0.5 * w_el - math.pi * (lcyl + end[ROWS + 4] - pb.contact_height) - end[5]


def _tensions(y, pressure, axial, kappa):
    """k_m, the in-plane meridional tension tau_hat = N_m - (kappa/2)(k_phi^2 - k_m^2) (N_m the
    tangential ring force per length), Q."""
    r, th, big_k, big_r = y[0], y[1], y[2], y[3]
    sn, cs = np.sin(th), np.cos(th)
    fz = pressure * r * r + axial
    k_phi = sn / r
    k_m = big_k - k_phi
    n_m = (big_r * cs + fz * sn) / r
    return k_m, n_m - 0.5 * kappa * (k_phi**2 - k_m**2)


def apparent_angle(system: _System, sol, p_c: float, layer: float):
    """(theta_app, alpha_app) by :func:`femcapsule.meridian.apparent_angle` from the collocation
    solution's free meridian MATCH_LAYERS layer widths before the rim; (NaN, NaN) if the free
    region is shorter than that."""
    from .meridian import MATCH_LAYERS, apparent_angle as continued

    pb = system.problem
    p_c, _, _, a_cap, a_t = sol.p
    t = np.linspace(0.0, 1.0, 4001)
    fy = sol.sol(t)[ROWS:]
    a = a_t + (pb.rim_area - a_t) * t
    s_m = fy[6, -1] - MATCH_LAYERS * layer
    if s_m <= 0.5 * fy[6, -1] or not np.all(np.diff(fy[6]) > 0):
        return math.nan, math.nan
    a_m = float(np.interp(s_m, fy[6], a))
    tm = (a_m - a_t) / (pb.rim_area - a_t)
    y = sol.sol(tm)[ROWS:]
    _, tau_hat = _tensions(y[:, None], p_c, 1.0, system.kappa)
    start = [y[0], y[1], y[4], y[0] * float(tau_hat[0]), y[5], y[6]]
    z_centre = float(sol.y[ROWS + 4, -1]) + pb.sphere_radius * math.cos(pb.contact_half_angle)
    return continued(pb, system.ref.radius_squared, p_c, a_m, start, z_centre)


def equilibrium(system: _System, sol, info: dict, points: int) -> Equilibrium:
    """The Equilibrium (with its Bending record and energy) of a collocation solution."""
    pb, kappa = system.problem, system.kappa
    p_c, k0, tau0, a_cap, a_t = (float(v) for v in sol.p)
    ref = system.ref
    # samples: uniform in t plus the final mesh near the rim (the layer)
    t = np.unique(np.concatenate([np.linspace(0.0, 1.0, points), sol.x[sol.x > 1.0 - 10.0 / points]]))
    y = sol.sol(t)
    y[:, 0], y[:, -1] = sol.y[:, 0], sol.y[:, -1]
    u = system.cap_u(t, a_cap)
    cy, fy = y[:ROWS], y[ROWS:]
    ck, ctau = _tensions(cy, p_c + 1.0, 0.0, kappa)
    fk, ftau = _tensions(fy, p_c, 1.0, kappa)
    # the pole (r = 0): isotropic
    a_cap_s = np.concatenate([[0.0], u * u])
    cap = region_profile(ref, pb.mu, a_cap_s, np.concatenate([[0.0], cy[0]]), np.concatenate([[0.0], cy[4]]),
                         np.concatenate([[0.0], cy[1]]), np.concatenate([[0.0], cy[6]]),
                         np.concatenate([[tau0], ctau]), CAP)
    cap.lambda_phi[0] = cap.lambda_m[0] = 1.0
    cap.tau_phi[0] = cap.tau_m[0]
    cap.k_m = np.concatenate([[k0], ck])
    cap_len, s_cap, cap_vol = float(cy[4, -1]), float(cy[6, -1]), float(cy[5, -1])
    parts = [cap]
    lcyl = (a_t - a_cap) / (2.0 * math.pi)
    sigma = p_c + 1.0 - 0.5 * kappa          # elastic meridional tension on the cylinder (axial balance)
    if lcyl > 0:
        a = np.linspace(a_cap, a_t, CYLINDER_SAMPLES)
        zc = cap_len + (a - a_cap) / (2.0 * math.pi)
        cyl = region_profile(ref, pb.mu, a, np.ones_like(a), zc, np.full(a.shape, HALF_PI), s_cap + zc - cap_len,
                             np.full(a.shape, sigma), CYLINDER)
        cyl.k_m = np.zeros_like(a)
        parts.append(cyl)
    a = a_t + (pb.rim_area - a_t) * t
    free = region_profile(ref, pb.mu, a, fy[0], cap_len + lcyl + fy[4], fy[1], s_cap + lcyl + fy[6], ftau, FREE)
    free.k_m = fk
    parts.append(free)
    tau_c, k_rim = float(ftau[-1]), float(fk[-1])
    layer = math.sqrt(kappa / tau_c) if tau_c > 0 else math.nan
    th_app, alpha_app = apparent_angle(system, sol, p_c, layer)
    energy = potential_energy(system, sol)
    bend = Bending(curvature_jump=k_rim + 1.0 / pb.sphere_radius, rim_curvature=k_rim,
                   apparent_rim_angle=th_app - alpha_app + pb.contact_half_angle, outer_rim_tension=tau_c,
                   bending_energy=_bending_energy(system, sol), layer_width=layer)
    info = dict(info, pole_tension=tau0, unknowns=np.array([p_c, tau0, a_cap, a_t]), wall_exit=a_t,
                pole_curvature=k0)
    eq = Equilibrium(problem=pb, method=METHOD, internal_pressure_ratio=p_c, cap_area=a_cap, cap_volume=cap_vol,
                     cap_length=cap_len, free_area=float(pb.rim_area - a_t), free_volume=float(fy[5, -1]),
                     free_length=float(fy[4, -1]), free_reach=_free_reach(sol, points),
                     rim_angle=float(fy[1, -1]), rim_tension=tau_c, profile=Profile.concatenate(parts), info=info,
                     bending=bend)
    eq.energy = energy
    return eq


def _free_reach(sol, points: int) -> float:
    """The largest z of the free region (units Rp): at an interior maximum the point where
    theta = pi, located by brentq on the collocation interpolant, bracketed by samples uniform in t
    plus the final mesh. Samples alone (uniform in t) were 2.5e-5 Rp low on a narrow neck (Dc = 0.2 Rp,
    tests/test_bending_xcheck.py), where the rim layer, which holds the maximum, is a tiny interval of t."""
    t = np.unique(np.concatenate([np.linspace(0.0, 1.0, 20 * points + 1), sol.x]))
    z = sol.sol(t)[ROWS + 4]
    i = int(np.argmax(z))
    if i in (0, len(t) - 1):
        return float(max(z[i], sol.y[ROWS + 4, -1]))

    def theta_minus_pi(x):
        return float(sol.sol(x)[ROWS + 1] - math.pi)

    lo, hi = t[i - 1], t[i + 1]
    if theta_minus_pi(lo) * theta_minus_pi(hi) > 0:
        return float(z[i])
    top = brentq(theta_minus_pi, lo, hi, xtol=1e-15)
    return float(max(z[i], sol.sol(top)[ROWS + 4]))


def _bending_energy(system, sol) -> float:
    """(kappa_bar / 4) int K^2 da over the whole membrane (units Pp Rp^3)."""
    pb, kappa = system.problem, system.kappa
    p_c, k0, tau0, a_cap, a_t = sol.p
    big_u = math.sqrt(a_cap)

    def cap(tt):
        u = system.cap_u(tt, a_cap)
        return sol.sol(tt)[2] ** 2 * 2.0 * u * (big_u - system.u0)

    def free(tt):
        return sol.sol(tt)[ROWS + 2] ** 2 * (pb.rim_area - a_t)

    total = _quadrature(cap, sol.x) + _quadrature(free, sol.x) + (2.0 * k0) ** 2 * system.u0 ** 2
    total += max(a_t - a_cap, 0.0) + 4.0 / pb.sphere_radius**2 * pb.contact_area
    return 0.25 * kappa * total
