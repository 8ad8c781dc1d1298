"""Solving the bending equilibrium (:mod:`femcapsule.fe.bending`): the start from the model without
bending, the continuation in kappa, the Richardson estimate and refinement, the energy E and the
Equilibrium with its :class:`~femcapsule.result.Bending` record.

Start (continuation from kappa = 0): the FE equilibrium without bending (today's code path,
``fe.solve`` at kappa = 0) is interpolated onto the nodes (k from its normal balance, Q = 0) and
the leading-order boundary layers of width lambda = sqrt(kappa_bar / tau) are added to it: at the
rim theta -> pi + alpha (the tangent jump of the model without bending spread over lambda, with
its k and Q = tau dtheta), at the two wall junctions k -> 0. This is the kappa -> 0 asymptotic
solution; Newton starts from it at the target kappa_bar, or, if that fails, at kappa_bar / 4^j
(j <= 4), and the solution is continued up to the target in steps of a factor 2 (the factor
square-rooted on a failed step, down to 1.01).
"""

from __future__ import annotations

import functools
import math
from dataclasses import replace

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.optimize import brentq

from .. import families
from ..errors import InfeasibleGeometry, NotConverged
from ..geometry import HALF_PI, TWO_PI, Problem
from ..membrane import shear_difference_x, strain_energy_x
from ..result import CAP, CYLINDER, FREE, Bending, Equilibrium, Profile
from .bending import K, N_FIELDS, Q, R, TAU, THETA, BendingSystem, grading, lagrange, material, newton

# 1 - beta = 3 lambda (clipped): on the red cell the rim curvature's error is then ~17 times smaller
# than with 8 lambda at the same number of elements (both converge at O(h^4) with P2)
GRADING_PER_LAYER = 3.0
# the clip: at 0.02 a layer thinner than ~7e-3 Rp got no stronger grading, and at lambda = 2.2e-4 Rp
# (kappa 1e-23 J on the red cell) P2 was rejected with an estimate of 1.4e-5 at 1024 elements (1.2e-3
# at lambda = 7e-5); at 0.002 both reach 1e-6 at P2 (9.5e-7 at 512, 2.1e-7 at 1024 elements) and P3
# (tests/test_bending_failures.py). Layers of 7e-3 Rp and thicker (the red cell's, the study's) keep their mesh
MIN_END_FRACTION = 0.002


def grading_for(kappa: float, tension: float) -> float:
    """beta of the graded maps for boundary layers of width sqrt(kappa / tension)."""
    lam = math.sqrt(kappa / max(tension, 1e-3))
    return 1.0 - min(1.0, max(MIN_END_FRACTION, GRADING_PER_LAYER * lam))


def layer_start(system: BendingSystem, eq0: Equilibrium) -> np.ndarray:
    """The unknown vector of the kappa -> 0 asymptotic start from ``eq0`` (an equilibrium without
    bending of the same problem; module docstring)."""
    kap, prob = system.kappa, system.problem
    prof = eq0.profile
    a_cap, a_t, pc = eq0.cap_area, prob.rim_area - eq0.free_area, eq0.internal_pressure_ratio
    out = []
    for region, code, a0, a1, p in (("cap", CAP, 0.0, a_cap, 2.0 * (pc + 1.0)), ("free", FREE, a_t, prob.rim_area, 2.0 * pc)):
        sel = prof.region == code
        a_p = prof.a[sel]
        keep = np.concatenate([[True], np.diff(a_p) > 0])
        a_p = a_p[keep]
        # the cap in sqrt(a) (r, theta ~ sqrt(a) at the pole), the free region in a
        var = np.sqrt(a_p) if region == "cap" else a_p
        # one spline through the five (the same per column as five splines)
        spl = CubicSpline(var, np.stack([getattr(prof, n)[sel][keep] for n in ("r", "theta", "tau_m", "tau_phi", "s")]),
                          axis=1)
        a_n = material(region, system.xi_nodes, system.beta, a0, a1)[0]
        x = np.sqrt(a_n) if region == "cap" else a_n
        r, th, tau, tphi, s = spl(x)
        if region == "cap":
            r[0], th[0] = 0.0, 0.0
        with np.errstate(divide="ignore", invalid="ignore"):
            kphi = np.where(r > 0, np.sin(th) / np.where(r > 0, r, 1.0), 0.0)
            k = np.where(r > 0, (p - tphi * kphi) / tau, p / (tau + tphi))      # normal balance without bending
        q = np.zeros_like(r)
        s = s - s[0]
        # the layer widths from the tension there (its magnitude: a start, not a claim)
        if region == "cap":
            lam = math.sqrt(kap / max(abs(tau[-1]), 1e-6))
            layer = np.exp(-(s[-1] - s) / lam)
            k0 = k[-1]
            k, q = k - k0 * layer, q - kap * k0 / lam * layer
        else:
            lam = math.sqrt(kap / max(abs(tau[0]), 1e-6))
            layer = np.exp(-s / lam)
            k0 = k[0]
            k, q = k - k0 * layer, q + kap * k0 / lam * layer
            lam = math.sqrt(kap / max(abs(tau[-1]), 1e-6))
            layer = np.exp(-(s[-1] - s) / lam)
            jump = math.pi + system.alpha - th[-1]
            th, k, q = th + jump * layer, k + jump / lam * layer, q + tau * jump * layer
        fields = np.zeros((N_FIELDS, len(r)))
        fields[R], fields[THETA], fields[K], fields[Q], fields[TAU] = r, th, k, q, tau
        out.append(fields.ravel())
    return np.concatenate(out + [[a_cap, a_t, pc]])


START_ELEMENTS = 64
START_TRIALS = 5           # Newton from the layer start at kappa_bar / 4^j, j < START_TRIALS


@functools.lru_cache(maxsize=8)
def _gauss(n: int):
    """Gauss-Legendre points and weights on [-1, 1] (cached: numpy computes them by an eigensolve)."""
    return np.polynomial.legendre.leggauss(n)


def reach_kappa(problem: Problem, eq0: Equilibrium, order: int, elements: int, beta: float, *, tol: float,
                history: list):
    """(system, u) at problem.kappa on ``elements`` elements by continuation from the start of
    :func:`layer_start`.

    The continuation runs on at most :data:`START_ELEMENTS` elements, and the solution is then carried
    to finer meshes by doubling (interpolated start, Newton): Newton started from the layer start
    directly on a fine mesh can converge to a spurious discrete solution (seen at 256 P2 elements on
    the red cell: residual 1e-12, curvature jump 7 % off, gone on refinement), which the mesh
    continuation avoids."""
    target = float(problem.kappa)
    kap, failure = target, None
    start_elements = min(elements, START_ELEMENTS)
    where = f"P{order}, {start_elements} elements per region, grading 1 - beta = {1.0 - beta:.3g}"
    for _ in range(START_TRIALS):
        system = BendingSystem(problem, order, start_elements, beta, kap)
        try:
            start = layer_start(system, eq0)
        except ValueError as exc:           # a profile the splines cannot take (too few points)
            raise NotConverged(f"bending FE: no start from the equilibrium without bending ({exc})") from None
        try:
            u, _, _ = newton(system, start, tol=tol, history=history, max_iterations=25, reuse=True)
            break
        except NotConverged as exc:
            failure, kap = exc, kap / 4.0
    else:
        raise NotConverged(f"bending FE: Newton from the kappa -> 0 layer start converged at none of kappa_bar = "
                           f"{target:.3g} / 4^j, j = 0..{START_TRIALS - 1} ({where}; last: {failure})",
                           history=failure.history)
    step = 2.0
    while kap < target:
        trial = min(target, kap * step)
        system.kappa = trial
        if u[-1] + 1.0 <= families.TENSION_FLOOR:
            # the family has left the model (as the continuation in mu stops there): at 25 dyn/cm^2
            # with 1e-18 J the continuation went on to P_c = -1.26 and stalled at half the target,
            # a NotConverged that hid this end
            raise families.FamilyEnd(families.TENSION_VANISHES, kap, (
                f"no equilibrium: the tension in the pipette vanishes (Pc/Pp = {u[-1]:.4g}) at bending modulus "
                f"kappa_bar ~ {kap:.3g}, before the target kappa_bar = {target:.3g} (continuation in kappa from "
                f"the equilibrium without bending, {where})")).error()
        try:
            # a step from a neighbouring kappa converges in a few iterations or not at all
            u, _, _ = newton(system, u, tol=tol, history=history, max_iterations=12, reuse=True)
            kap = trial
        except NotConverged as exc:
            step = math.sqrt(step)
            if step < 1.01:
                raise NotConverged(f"bending FE: continuation in kappa stalled at kappa_bar = {kap:.3g} on the way "
                                   f"to {target:.3g} (step factors 2 down to {step:.4g} failed; {where}; "
                                   f"last: {exc})", history=exc.history) from None
    system.kappa = target
    while system.elements < elements:
        finer = BendingSystem(problem, order, min(elements, 2 * system.elements), beta, target)
        try:
            u, _, _ = newton(finer, transfer(system, u, finer), tol=tol, history=history, reuse=True)
        except NotConverged as exc:
            raise NotConverged(f"bending FE: converged at kappa_bar = {target:.3g} on {system.elements} elements, "
                               f"but not on {finer.elements} (P{order}, from the coarser solution; {exc})",
                               history=exc.history) from None
        system = finer
    return system, u


def transfer(system: BendingSystem, u, new: BendingSystem) -> np.ndarray:
    """u of ``system`` evaluated at the nodes of ``new`` (same maps; exact for a coarser mesh)."""
    cap, free, a_cap, a_t, pc = system.split(u)
    parts = [system.evaluate_at(f, new.xi_nodes)[0].ravel() for f in (cap, free)]
    return np.concatenate(parts + [[a_cap, a_t, pc]])


@functools.lru_cache(maxsize=16)
def _interval_plan(order: int, elements: int):
    """Gauss points (8 per interval between consecutive nodes), their element, and the element basis
    there ((k + 1, M)): the same for every system of (order, elements), so evaluated once."""
    x, _ = _gauss(8)
    xn = np.linspace(0.0, 1.0, order * elements + 1)
    left, width = xn[:-1], np.diff(xn)
    pts = (left[:, None] + 0.5 * width[:, None] * (x[None, :] + 1.0)).ravel()
    # interval i lies in element i // order (its points are interior: no boundary ambiguity)
    el = np.repeat(np.arange(order * elements) // order, len(x))
    basis, _ = lagrange(np.linspace(0.0, 1.0, order + 1), pts * elements - el)
    return pts, el, basis


@functools.lru_cache(maxsize=32)
def _interval_grading(order: int, elements: int, beta: float, region: str):
    """grading(pts, beta, region) at the points of :func:`_interval_plan`, once per mesh."""
    return grading(_interval_plan(order, elements)[0], beta, region)


def arc_and_height(system: BendingSystem, region: str, fields, a0, a1):
    """s and z at the nodes of a region from its start (Gauss quadrature between consecutive nodes)."""
    x, w = _gauss(8)
    width = np.diff(system.xi_nodes)
    pts, el, basis = _interval_plan(system.order, system.elements)
    val = np.einsum("mfj,jm->fm", system.element_values(fields)[el], basis)
    _, a_xi = material(region, pts, system.beta, a0, a1, _interval_grading(system.order, system.elements,
                                                                           system.beta, region))
    s_xi = a_xi / (TWO_PI * val[R])
    ds = (s_xi.reshape(len(width), -1) * w).sum(axis=1) * 0.5 * width
    dz = ((s_xi * np.sin(val[THETA])).reshape(len(width), -1) * w).sum(axis=1) * 0.5 * width
    return np.concatenate([[0.0], np.cumsum(ds)]), np.concatenate([[0.0], np.cumsum(dz)])


def reach(system: BendingSystem, fields, a0, a1, z) -> float:
    """The largest z of the free region (from its start): at an interior maximum, the point where
    theta = pi, located on the element polynomials (brentq) and its z integrated there; a node
    maximum alone would converge at O(h^2) only."""
    i = int(np.argmax(z))
    if i in (0, len(z) - 1):
        return float(z[i])
    xn = system.xi_nodes
    # the bracket lies between two consecutive nodes, inside one element: theta there is the element's
    # polynomial in its local coordinate, evaluated directly (brentq calls it some 10 to 40 times)
    lo, hi = (i - 1, i) if fields[THETA, i] - math.pi > 0 else (i, i + 1)
    el = min(lo // system.order, system.elements - 1)
    nodes = slice(system.order * el, system.order * el + system.order + 1)
    coef = np.polynomial.polynomial.polyfit(system.plan[0], fields[THETA, nodes] - math.pi, system.order)

    def theta_minus_pi(x):
        return float(np.polynomial.polynomial.polyval(x * system.elements - el, coef))

    lo, hi = xn[lo], xn[hi]
    if theta_minus_pi(lo) * theta_minus_pi(hi) > 0:
        return float(z[i])
    top = brentq(theta_minus_pi, lo, hi, xtol=1e-15)
    x, w = _gauss(8)
    base = int(np.searchsorted(xn, lo))
    pts = lo + 0.5 * (top - lo) * (x + 1.0)
    val, _ = system.evaluate_at(fields, pts)
    _, a_xi = material("free", pts, system.beta, a0, a1)
    return float(z[base] + 0.5 * (top - lo) * np.sum(w * a_xi / (TWO_PI * val[R]) * np.sin(val[THETA])))


def region_integral(system: BendingSystem, region: str, fields, a0, a1, integrand):
    """int integrand(a, values) da over a region by the system's Gauss quadrature."""
    _, g, wg, basis, *_ = system.plan
    ue = system.element_values(fields)
    u = ue @ basis
    a, a_xi = material(region, system.xi_q, system.beta, a0, a1, system.graded_q[region])
    vals = [u[:, i] for i in range(N_FIELDS)]
    return float(((integrand(a, vals) * a_xi) * wg).sum() * system.h)


def energies(system: BendingSystem, u):
    """(E, bending energy) in units of Pp Rp^3 (physics.md, "Energy"): E = W_el - Pp V_bore up to a
    constant = shear + bending energy of cap, cylinder, free region and contact, minus V_cap minus
    pi (Lcyl + free length - h). Bending energy (kappa_bar / 4) int (k_m + k_phi)^2 da."""
    prob, kap, mu = system.problem, system.kappa, system.problem.mu
    cap, free, a_cap, a_t, pc = system.split(u)
    ref = system.reference

    def shear(a, v):
        return 0.5 * strain_energy_x(v[R] ** 2 / system.r0sq(a), mu)

    def bend(a, v):
        return 0.25 * kap * (v[K] + np.sin(v[THETA]) / v[R]) ** 2

    w_shear = w_bend = 0.0
    for region, f, a0, a1 in (("cap", cap, 0.0, a_cap), ("free", free, a_t, prob.rim_area)):
        w_shear += region_integral(system, region, f, a0, a1, shear)
        w_bend += region_integral(system, region, f, a0, a1, bend)
    x, w = _gauss(64)
    # cylinder: r = 1, k_m = 0, k_phi = 1
    a = a_cap + 0.5 * (a_t - a_cap) * (x + 1.0)
    w_shear += 0.5 * (a_t - a_cap) * float(np.sum(w * 0.5 * strain_energy_x(1.0 / ref.radius_squared(a), mu)))
    w_bend += 0.25 * kap * (a_t - a_cap)
    # contact: the ring at a lies on the sphere at polar angle phi, A - a = 2 pi Rs^2 (1 - cos phi)
    rs, area = prob.sphere_radius, prob.area
    a = prob.rim_area + 0.5 * prob.contact_area * (x + 1.0)
    cos_phi = 1.0 - (area - a) / (TWO_PI * rs * rs)
    r2 = rs * rs * (1.0 - cos_phi * cos_phi)
    w_shear += 0.5 * prob.contact_area * float(np.sum(w * 0.5 * strain_energy_x(r2 / ref.radius_squared(a), mu)))
    w_bend += 0.25 * kap * (2.0 / rs) ** 2 * prob.contact_area
    _, z_free = arc_and_height(system, "free", free, a_t, prob.rim_area)
    lcyl = (a_t - a_cap) / TWO_PI
    work = system.volumes(u)["cap"] + math.pi * (lcyl + z_free[-1] - prob.contact_height)
    return w_shear + w_bend - work, w_bend


CONTACT_STEP = 1e-4        # relative step in rc of the central difference of E
# ... at most this fraction of lambda / rc: with 1e-4 rc the neighbours of a thin layer (kappa 1e-23 J on
# the red cell, lambda = 3.7e-4 rc) were half a layer width away and Newton from u did not reach them
LAYER_STEP = 0.02
UNUSABLE_FACTOR = 10.0     # a result whose estimate exceeds this times the accuracy is rejected


def release_rate(system: BendingSystem, u, *, tol: float, step: float | None = None) -> float:
    """G = dE/dA_c along the family at fixed Pp, A, V (units of Pp Rp): dE/drc divided by dA_c/drc =
    2 pi Rs tan(alpha). At equilibrium it equals the contact-curvature value kappa_bar Dk^2 / 4
    (tests/test_fe_bending.py).

    dE/drc is the derivative of the discrete family's energy E(u(rc), rc) (:func:`energies`), by the
    chain rule along its tangent: u' = -J^-1 dR/drc (J the Jacobian at ``u``, dR/drc of the residual
    at fixed u, both on the same mesh), and dE/drc = d/dt E(u + t u', rc + t) at t = 0, by the
    five-point central difference at t = j h, h = step rc, j = -2..2 (error O(h^4); dR/drc by the
    same stencil). No neighbouring equilibrium is solved: the points on the tangent are not
    equilibria, but E along the tangent line and along the family have the same derivative at rc.
    (Solving the four neighbours by chord iterations gave the same G to 1e-11 on the red cell, at
    twice the cost, and failed to converge where the family is steep in rc.) ``step`` (relative to
    rc): default :data:`CONTACT_STEP`, at most :data:`LAYER_STEP` lambda / rc, so that the stencil
    stays well inside a thin boundary layer. ``tol`` is unused (kept for callers). NotConverged if
    the Jacobian is singular or the result is not finite."""
    prob = system.problem
    if step is None:
        _, free, *_ = system.split(u)
        k_rim, kphi = free[K, -1], math.sin(free[THETA, -1]) / prob.contact_radius
        outer = free[TAU, -1] - 0.5 * system.kappa * (kphi ** 2 - k_rim ** 2)
        lam = math.sqrt(system.kappa / outer) if outer > 0 else math.inf
        step = min(CONTACT_STEP, LAYER_STEP * lam / prob.contact_radius)
    return _five_point_rate(system, u, prob, step)


def _five_point_rate(system, u, prob, step) -> float:
    """G of :func:`release_rate` at one relative step."""
    h = prob.contact_radius * step
    others, res = {}, {}
    for j in (-2, -1, 1, 2):
        others[j] = BendingSystem(replace(prob, contact_radius=prob.contact_radius + j * h), system.order,
                                  system.elements, system.beta, system.kappa)
        res[j] = others[j].residual(u)[0]
    dres = (8.0 * (res[1] - res[-1]) - (res[2] - res[-2])) / (12.0 * h)
    try:
        tangent = -system.factorize(system.jacobian(u)).solve(dres)
    except RuntimeError as exc:                                  # singular Jacobian
        raise NotConverged(f"bending FE: singular Jacobian in the energy release rate ({exc})") from None
    with np.errstate(all="ignore"):                              # a broken state is non-finite, told below
        values = {j: energies(others[j], u + (j * h) * tangent)[0] for j in others}
    de_drc = (8.0 * (values[1] - values[-1]) - (values[2] - values[-2])) / (12.0 * h)
    rate = de_drc / (TWO_PI * prob.sphere_radius * math.tan(prob.contact_half_angle))
    if not math.isfinite(rate):
        raise NotConverged("bending FE: the energy along the family's tangent is not finite")
    return rate


def apparent_rim_angle(prob: Problem, r0_squared, pc: float, kap: float, lam: float, a, s, z, free) -> float:
    """theta_app - alpha_app + alpha (Bending.apparent_rim_angle) by the one definition of
    :func:`femcapsule.meridian.apparent_angle`: the free meridian MATCH_LAYERS layer widths before
    the rim (the nodal fields interpolated by cubic splines in s) continued to the sphere without
    bending. NaN if the free region is shorter than twice that or the continuation misses."""
    from ..meridian import MATCH_LAYERS, apparent_angle

    s_m = s[-1] - MATCH_LAYERS * lam
    if not (math.isfinite(lam) and s_m > 0.5 * s[-1]) or not np.all(np.diff(s) > 0):
        return math.nan
    # one spline through all six (the same per column as six separate splines)
    r, th, k, tau, z_m, a_m = CubicSpline(s, np.stack([free[R], free[THETA], free[K], free[TAU], z, a]), axis=1)(s_m)
    tau_hat = tau - 0.5 * kap * ((math.sin(th) / r) ** 2 - k * k)
    z_centre = float(z[-1]) + prob.sphere_radius * math.cos(prob.contact_half_angle)
    th_app, alpha_app = apparent_angle(prob, r0_squared, pc, float(a_m), (float(r), float(th), float(z_m),
                                                                         float(r * tau_hat), 0.0, s_m), z_centre)
    return th_app - alpha_app + prob.contact_half_angle


SCALARS = ("P_c", "L", "curvature_jump", "outer_rim_tension")


def build(system: BendingSystem, u, info: dict) -> Equilibrium:
    """The Equilibrium (with its Bending record and k_m profile) of a solution ``u``."""
    prob, kap, mu = system.problem, system.kappa, system.problem.mu
    cap, free, a_cap, a_t, pc = system.split(u)
    lcyl = (a_t - a_cap) / TWO_PI
    parts = []
    s_cap, z_cap = arc_and_height(system, "cap", cap, 0.0, a_cap)
    s_free, z_free = arc_and_height(system, "free", free, a_t, prob.rim_area)
    _, _, vols = system.residual(u)
    z0, s0 = z_cap[-1] + max(lcyl, 0.0), s_cap[-1] + max(lcyl, 0.0)
    for code, f, a0, a1, s, z in ((CAP, cap, 0.0, a_cap, s_cap, z_cap), (FREE, free, a_t, prob.rim_area, s0 + s_free, z0 + z_free)):
        region = "cap" if code == CAP else "free"
        a = material(region, system.xi_nodes, system.beta, a0, a1)[0]
        parts.append((code, a, s, z, f[R], f[THETA], f[K], f[TAU], f[Q]))
        if code == CAP and lcyl > 0:
            a_y = np.linspace(a_cap, a_t, 9)
            dz = (a_y - a_cap) / TWO_PI
            one = np.ones_like(a_y)
            parts.append((CYLINDER, a_y, s_cap[-1] + dz, z_cap[-1] + dz, one, np.full_like(a_y, HALF_PI), 0.0 * a_y,
                          np.full_like(a_y, pc + 1.0), 0.0 * a_y))
    code = np.concatenate([np.full(p[1].shape, p[0]) for p in parts])
    a, s, z, r, th, k, tau, q = (np.concatenate([p[i] for p in parts]) for i in range(1, 9))
    r[0], th[0] = 0.0, 0.0            # the pole's boundary values (satisfied to round-off by Newton)
    with np.errstate(divide="ignore", invalid="ignore"):
        lam_phi = np.sqrt(r * r / system.reference.radius_squared(a))
    lam_phi[0] = lam_phi[1]           # the pole: r / r0 -> its limit, taken from the next node (0/0 here)
    with np.errstate(divide="ignore", invalid="ignore"):
        kphi = np.where(r > 0, np.sin(th) / np.where(r > 0, r, 1.0), k)
    tau_phi = tau - shear_difference_x(lam_phi ** 2, mu) - kap * (kphi ** 2 - k ** 2)
    profile = Profile(a=a, s=s, r=r, z=z, theta=th, tau_m=tau, tau_phi=tau_phi, lambda_m=1.0 / lam_phi,
                      lambda_phi=lam_phi, region=code, k_m=k, q=q)
    rc = prob.contact_radius
    k_rim, th_rim, tau_rim = free[K, -1], free[THETA, -1], free[TAU, -1]
    kphi_rim = math.sin(th_rim) / rc
    outer = tau_rim - 0.5 * kap * (kphi_rim ** 2 - k_rim ** 2)
    lam = math.sqrt(kap / outer) if outer > 0 else math.inf
    warnings = list(info.get("warnings", []))
    a_free = material("free", system.xi_nodes, system.beta, a_t, prob.rim_area)[0]
    apparent = apparent_rim_angle(prob, system.reference.radius_squared, pc, kap, lam, a_free, s_free, z_free, free)
    if not math.isfinite(apparent):
        warnings.append("apparent contact angle not defined: the free meridian outside the boundary layer, "
                        "continued without bending, does not meet the sphere")
    energy, w_bend = energies(system, u)
    bending = Bending(curvature_jump=float(k_rim + 1.0 / prob.sphere_radius), rim_curvature=float(k_rim),
                      apparent_rim_angle=apparent, outer_rim_tension=float(outer), bending_energy=float(w_bend),
                      layer_width=lam)
    info = {**info, "potential_energy": float(energy), "warnings": warnings}
    return Equilibrium(
        problem=prob, method="fe", internal_pressure_ratio=float(pc), cap_area=float(a_cap),
        cap_volume=float(vols["cap"]), cap_length=float(z_cap[-1]), free_area=float(prob.rim_area - a_t),
        free_volume=float(vols["free"]), free_length=float(z_free[-1]), free_reach=reach(system, free, a_t, prob.rim_area, z_free),
        rim_angle=float(th_rim), rim_tension=float(outer), profile=profile, info=info, bending=bending,
        # E and G of the bending model are the method's own (energy.annotate leaves them with bending)
        energy=float(energy), release_rate=info.get("release_rate"))


def scalars(eq: Equilibrium) -> np.ndarray:
    """The quantities the Richardson estimate watches (:data:`SCALARS`)."""
    return np.array([eq.internal_pressure_ratio, eq.length, eq.bending.curvature_jump, eq.bending.outer_rim_tension])


def solution_scalars(system: BendingSystem, u) -> np.ndarray:
    """:func:`scalars` of ``build(system, u, ...)`` without building it (no profile, energy or apparent
    angle: those cost 5 to 10 ms, and the estimate needs two of these per mesh). The same formulas as
    :func:`build` and Equilibrium.length (tests/test_fe_bending.py checks the two agree)."""
    prob, kap = system.problem, system.kappa
    cap, free, a_cap, a_t, pc = system.split(u)
    _, z_cap = arc_and_height(system, "cap", cap, 0.0, a_cap)
    _, z_free = arc_and_height(system, "free", free, a_t, prob.rim_area)
    lcyl = (a_t - a_cap) / TWO_PI
    lcyl = 0.0 if -1e-12 * prob.area < lcyl < 0.0 else lcyl          # as Equilibrium.cylinder_length
    length = z_cap[-1] + lcyl + max(reach(system, free, a_t, prob.rim_area, z_free), z_free[-1])
    k_rim, th_rim, tau_rim = free[K, -1], free[THETA, -1], free[TAU, -1]
    kphi_rim = math.sin(th_rim) / prob.contact_radius
    outer = tau_rim - 0.5 * kap * (kphi_rim ** 2 - k_rim ** 2)
    return np.array([pc, length, k_rim + 1.0 / prob.sphere_radius, outer])


def richardson(system: BendingSystem, u, *, tol: float, half=None):
    """(relative estimate, the half-mesh solution) of the discretisation error: the larger of the
    Richardson estimate of :data:`SCALARS`, max |Q_N - Q_{N/2}| / ((2^(2k) - 1) (1 + |Q_N|)), and the
    :func:`axial_defect`; the half-mesh solution by Newton from ``u``
    restricted to its nodes (``half``: (system, u) already solved there). (None, None) if it fails."""
    if half is None:
        coarse = BendingSystem(system.problem, system.order, system.elements // 2, system.beta, system.kappa)
        try:
            uc, _, _ = newton(coarse, transfer(system, u, coarse), tol=tol, reuse=True)
        except NotConverged:
            return None, None
        half = (coarse, uc)
    fine_q, coarse_q = solution_scalars(system, u), solution_scalars(*half)
    rate = 2.0 ** (2 * system.order) - 1.0          # the nodal rate O(h^2k), observed for all four
    richardson_estimate = float(np.max(np.abs(fine_q - coarse_q) / (rate * (1.0 + np.abs(fine_q)))))
    return max(richardson_estimate, axial_defect(system, u)), half


def axial_defect(system: BendingSystem, u) -> float:
    """max over the free region's vertices of |F - 1| / (|P_c| r^2 + 1), F = r (tau sin(theta) -
    Q cos(theta)) - P_c r^2 the axial force (exactly 1 in the continuum; with the tangential form of
    the tau equation it carries the discretisation error, largest in the rim layer): a direct error
    indicator, part of the estimate so that a result within ``accuracy`` passes the checks'
    axial-force test (femcapsule.checks) too."""
    _, free, _, _, pc = system.split(u)
    r, th, q, tau = (free[i, ::system.order] for i in (R, THETA, Q, TAU))
    axial = r * (tau * np.sin(th) - q * np.cos(th)) - pc * r * r - 1.0
    return float(np.max(np.abs(axial) / (abs(pc) * r * r + 1.0)))


def solve(problem: Problem, *, order: int = 2, elements: int = 64, cap: str = "free", tol: float = 1e-10,
          accuracy: float | None = 1e-6, max_elements: int = 1024, initial=None, **_ignored) -> list[Equilibrium]:
    """Equilibria of ``problem`` with shear and bending (``problem.kappa`` > 0) by finite elements.

    Each equilibrium without bending (``fe.solve`` at kappa = 0, or ``initial`` when it is one)
    is continued in kappa (:func:`reach_kappa`) on the graded mesh for its boundary layers, then
    refined (elements doubled, up to ``max_elements``) until the Richardson estimate of P_c, L, the
    curvature jump and tau_hat_c is below ``accuracy`` (else a warning in ``info["warnings"]``).
    A start that fails at ``order`` < 4 (NotConverged: the continuation, or a result rejected by its
    estimate) is solved again at ``order`` + 1 (:data:`HIGHER_ORDER_RETRY`; the result says so in
    its warnings). Units and outputs as :func:`femcapsule.fe.solve`, plus ``Equilibrium.bending``.

    Raises InfeasibleGeometry when the start without bending has none or every converged state has
    Lcyl < 0 or P_c <= -1 (:func:`femcapsule.families.check_sealed`); NotConverged when no start
    reaches the target kappa, or the error estimate of every result stays above 10 accuracy
    (:data:`UNUSABLE_FACTOR`) at ``max_elements``, at both orders (the message names each order's
    failure); ValueError for ``cap`` other than "free" (Berk & Evans' hemisphere has no bending
    model) or an invalid ``order``.
    """
    from . import solve as fe_solve

    if cap != "free":
        raise ValueError("the bending model solves the cap as a free membrane (cap = \"free\")")
    from . import _distinct

    plain = replace(problem, kappa=0.0)
    if initial is not None:
        initial = [e for e in (initial if isinstance(initial, (list, tuple)) else [initial]) if e.bending is None]
    starts = initial or fe_solve(plain, order=order, accuracy=accuracy)
    results, failures = [], []
    options = dict(elements=elements, tol=tol, accuracy=accuracy, max_elements=max_elements)
    for eq0 in starts:
        eq0 = replace(eq0, problem=plain) if eq0.problem != plain else eq0
        try:
            results.append(_from_start(problem, eq0, order, **options))
            continue
        except InfeasibleGeometry as exc:
            failures.append(exc)
            continue
        except NotConverged as exc:
            first = exc
        if not HIGHER_ORDER_RETRY or order >= 4:
            failures.append(first)
            continue
        try:
            eq = _from_start(problem, eq0, order + 1, **options)
        except (NotConverged, InfeasibleGeometry) as exc:
            told = type(exc)(f"{exc} (at order {order + 1}; at order {order}: {first})")
            told.__dict__.update(exc.__dict__)
            failures.append(told)
            continue
        eq.info.warnings.append(f"bending FE: solved at order {order + 1}; at order {order}: {first}")
        results.append(eq)
    if not results:
        infeasible = [f for f in failures if isinstance(f, InfeasibleGeometry)]
        raise (infeasible or failures)[0]
    distinct = _distinct(results)
    if len(distinct) < len(results):
        # two starts reached one equilibrium (seen at 200 dyn/cm^2, Dc 1.5 um on the red cell: the
        # stable and the index-1 equilibrium without bending both end at P_c 2.48822): the index-1
        # start's continuation left its family or that family ends before the target kappa; which of
        # the two is not established, so the result says so instead of counting it twice
        for eq in distinct:
            eq.info.warnings.append(
                f"bending FE: {len(results)} equilibria without bending were continued in kappa, "
                f"{len(results) - len(distinct)} of them to an equilibrium already found (the family of "
                "the other may end before this kappa, or its continuation left it: not established)")
    distinct.sort(key=lambda e: e.free_area)
    return distinct


# On a failure at the order asked for, try once at the next order. Seen at 25 dyn/cm^2, Dc 2.25 um
# (docs/bending.md): P2 from the layer start converges to a discrete solution near P_c = -0.59 whose
# P_c moves at O(h) (estimate 1.5e-4 at 1024 elements: rejected), while P3 and P4 both converge at
# their orders to P_c = -1.13246 (agreeing to 1e-8): below -1, the tension in the pipette vanishes.
HIGHER_ORDER_RETRY = True


def _from_start(problem: Problem, eq0: Equilibrium, order: int, *, elements: int, tol: float,
                accuracy: float | None, max_elements: int) -> Equilibrium:
    """The equilibrium with bending continued from ``eq0`` at ``order`` (:func:`solve`); raises
    NotConverged or InfeasibleGeometry (:func:`solve`'s failure modes for one start)."""
    history: list = []
    beta = grading_for(problem.kappa, min(eq0.rim_tension, eq0.internal_pressure_ratio + 1.0))
    system, u = reach_kappa(problem, eq0, order, elements, beta, tol=tol, history=history)
    families.check_sealed(problem, u[-1], (u[-2] - u[-3]) / TWO_PI)
    estimate, half = richardson(system, u, tol=tol)
    meshes, warnings = [system.elements], []
    while accuracy is not None and (estimate is None or estimate > accuracy) and system.elements * 2 <= max_elements:
        finer = BendingSystem(problem, order, system.elements * 2, beta, system.kappa)
        try:
            uf, _, _ = newton(finer, transfer(system, u, finer), tol=tol, history=history, reuse=True)
        except NotConverged as exc:
            # the refinement stops here; the result is judged on the meshes reached
            warnings.append(f"bending FE: Newton failed on {finer.elements} elements ({exc})")
            break
        estimate, _ = richardson(finer, uf, tol=tol, half=(system, u))
        system, u = finer, uf
        meshes.append(system.elements)
    families.check_sealed(problem, u[-1], (u[-2] - u[-3]) / TWO_PI)
    # stricter than without bending (100 accuracy): the free region's axial force is conserved only
    # to the discretisation error here, so an estimate far above the target is a wrong profile
    unusable = UNUSABLE_FACTOR * accuracy if accuracy is not None else None
    if unusable is not None and (estimate is None or estimate > unusable):
        # no usable estimate, or the finest mesh is still far from the target: not an answer
        raise NotConverged(f"bending FE result rejected: discretisation error estimate {estimate} "
                           f"at {system.elements} elements per region (P{order}, meshes {meshes}, "
                           f"P_c = {u[-1]:.6g})", history=[h["residual"] for h in history])
    if accuracy is not None and estimate > accuracy:
        warnings.append(f"bending FE: discretisation error estimate {estimate} above the accuracy {accuracy:g} "
                        f"at {system.elements} elements per region")
    info = {"iterations": len(history), "residual": history[-1]["residual"] if history else None,
            "elements": system.elements, "order": order, "dofs": system.size, "cap_model": "free",
            "history": history, "mesh": "graded", "grading_ratio": (1.0 + beta) / (1.0 - beta),
            "error_estimate": estimate, "accuracy": accuracy, "refinements": meshes, "warnings": warnings,
            "assembly": "numpy", "path": "equilibrium without bending continued in the bending modulus",
            "kappa_start": history[0]["stage"] if history else None}
    try:
        info["release_rate"] = float(release_rate(system, u, tol=tol))
    except NotConverged as exc:
        warnings.append(f"energy release rate not established ({exc})")
        info["release_rate"] = None
    return build(system, u, info)
