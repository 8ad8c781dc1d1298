"""A Ritz discretisation of the energy of an equilibrium: the independent energy functional behind
femcapsule.energy (the energy E, the energy release rate G and the stability of any method's
equilibrium).

The potential energy at fixed suction Pp, area A (locally, through the material coordinate),
volume V and bonded contact (docs/model.md), in units of Pp Rp^3 (lengths / Rp, mu in units of
Pp Rp / 2 as everywhere in femcapsule):

    E = mu/4 int (x + 1/x - 2) da  -  V_cap  -  pi (Lcyl + Z_free - h),     x = r^2 / r0(a)^2,

over the whole membrane (cap, cylinder, free region, bonded contact), with Lcyl = (a_t - a_cap) /
(2 pi), Z_free the axial length of the free region and h the depth of the contact cap: the elastic
energy minus the work of the suction, Pp times the capsule's volume behind a fixed cross-section of
the bore, up to a constant.

Discretisation: on each region the meridian angle theta is a polynomial (values at m + 1
Chebyshev points) of a coordinate xi in [0, 1] -- the cap a = a_cap xi^2 (smooth at the pole), the
free region a = a_t + (a_rim - a_t) g(xi) with g a smooth monotone map built from the equilibrium
that clusters points where r is small (necks) -- and the shape follows from the kinematics of the
material coordinate, d(r^2)/da = cos(theta)/pi, dz/da = sin(theta)/(2 pi r), by spectral
quadrature. The unknowns are the theta values and the wall positions a_cap, a_t; the constraints
are the cap meeting the wall (r(a_cap) = 1), the rim (r(a_rim) = rc), the volume (unless the
variant is pressure-less), and tangency at both wall junctions (theta = pi/2, the model's boundary
condition there; without it the exchange of membrane between the fluid cap and the cylinder is a
neutral mode of the second variation, a degeneracy of the model rather than physics: a flatter cap
would meet the rigid wall at a kink; at the wall exit the neutral mode is the slide through the
mouth, at every equilibrium. The polynomial space imposes a tangency only at the price of a
boundary layer at its end nodes, so the stiffness it gives these modes falls like degree^-2:
negative eigenvalues are established, small positive ones are the discretisation's: docs/model.md,
section 13; :func:`reduced_spectrum` relaxes a constraint). Gradients are analytic (checked against
finite differences in tests/test_energy.py); the Hessian of the Lagrangian is the central
difference of its gradient, in one batched evaluation (:meth:`RitzProblem.lagrangian_hessian`).
The method shares nothing with the FE, shooting or collocation solvers.
"""

from __future__ import annotations

import functools
import math
import numpy as np
from numpy.polynomial import chebyshev as cheb
from numpy.polynomial import legendre as leg

from .geometry import (HALF_PI, HEMISPHERE_AREA, HEMISPHERE_VOLUME, TWO_PI, chebyshev_coefficients, chebyshev_points,
                       fast_reference)
from .result import CAP, FREE, Equilibrium

STATIONARITY_TOL = 1e-10      # KKT residual accepted for the polished Ritz equilibrium
FD_STEP = 1e-6                # central differences of the analytic gradient
CONTACT_GAUSS = leg.leggauss(64)   # the bonded contact's energy (smooth on the sphere); computed once


@functools.lru_cache(maxsize=8)
def basis(m: int) -> "Basis":
    """The cached :class:`Basis` of degree ``m``."""
    return Basis(m)


class Basis:
    """Chebyshev-point values -> Gauss-Legendre quadrature on [0, 1], with a spectral cumulative
    integral (exact for polynomials of degree < q) and the end values."""

    def __init__(self, m: int):
        q = 2 * m + 8
        k = np.arange(m + 1)
        self.nodes = 0.5 * (1.0 - np.cos(np.pi * (k + 0.5) / (m + 1)))
        x, w = leg.leggauss(q)
        self.xq, self.wq = 0.5 * (x + 1.0), 0.5 * w
        vander_inv = np.linalg.inv(cheb.chebvander(2 * self.nodes - 1, m))
        self.interp = cheb.chebvander(2 * self.xq - 1, m) @ vander_inv          # (q, m + 1)
        self.start = (cheb.chebvander(np.array([-1.0]), m) @ vander_inv)[0]
        self.end = (cheb.chebvander(np.array([1.0]), m) @ vander_inv)[0]
        fit = np.linalg.inv(leg.legvander(2 * self.xq - 1, q - 1))             # values -> coefficients
        antider = np.array([leg.legval(2 * self.xq - 1, leg.legint(np.eye(q)[j], lbnd=-1) * 0.5)
                            for j in range(q)]).T                            # (q points, q coefficients)
        self.cumulative = antider @ fit                                        # int_0^xq of a sampled f
        self.m = m


class FreeMap:
    """The free region's coordinate map a = a_t + (a_rim - a_t) g(xi), g(0) = 0, g(1) = 1, g' > 0:
    g' = exp(h) with h a low-degree Chebyshev series fitted to the equilibrium's profile so that xi
    is proportional to int (beta + 1/r) ds (points cluster at necks, where theta turns on the scale
    r); g is the exact antiderivative of a Chebyshev interpolant of g' (degree DEGREE)."""

    DEGREE = 96

    def __init__(self, s, r, beta: float = 1.0, degree: int = 32):
        s, r = np.asarray(s, float), np.maximum(np.asarray(r, float), 1e-6)
        keep = np.concatenate([[True], np.diff(s) > 1e-14 * max(s[-1] - s[0], 1e-300)])
        s, r = s[keep], r[keep]
        density = beta + 1.0 / r
        xi = np.concatenate([[0.0], np.cumsum(0.5 * (density[1:] + density[:-1]) * np.diff(s))])
        xi /= xi[-1]
        # da/dxi = 2 pi r ds/dxi, proportional to r / (beta + 1/r)
        h = cheb.chebfit(2 * xi - 1, np.log(r / density), min(degree, max(2, xi.size // 3)))
        gx = chebyshev_coefficients(np.exp(cheb.chebval(chebyshev_points(self.DEGREE), h)))
        g = cheb.chebint(gx, lbnd=-1.0) * 0.5                  # d/dxi = 2 d/dx
        total = cheb.chebval(1.0, g)
        self._g, self._gx = g / total, gx / total
        grid = np.linspace(0.0, 1.0, 513)
        self._table = (self.value(grid), grid)
        self._at_basis = {}

    def at_basis(self, m: int):
        """(g, g') at the Gauss points of ``basis(m)``, computed once per degree (every Ritz problem
        of one equilibrium -- the polish and the envelope derivative's two -- shares the map)."""
        if m not in self._at_basis:
            xq = basis(m).xq
            self._at_basis[m] = (self.value(xq), self.derivative(xq))
        return self._at_basis[m]

    def derivative(self, xi):
        return cheb.chebval(2 * np.asarray(xi, float) - 1, self._gx)

    def value(self, xi):
        return cheb.chebval(2 * np.asarray(xi, float) - 1, self._g)

    def inverse(self, g):
        xi = np.interp(g, *self._table)
        for _ in range(3):
            xi = np.clip(xi - (self.value(xi) - g) / self.derivative(xi), 0.0, 1.0)
        return xi


class RitzProblem:
    """The Ritz problem of one equilibrium: unknowns u = (theta_cap, theta_free, a_cap, a_t)
    (theta_cap and a_cap absent for the hemisphere cap model), energy, constraints, gradients."""

    stationarity_tol = STATIONARITY_TOL     # KKT residual at which :func:`polish` stops

    def __init__(self, eq: Equilibrium, m: int, free_map: FreeMap, problem=None):
        p = eq.problem if problem is None else problem
        self.problem, self.mu = p, float(p.mu)
        self.basis = b = basis(m)
        self.free_map = free_map
        self.g, self.gx = free_map.at_basis(m)
        # the cap is a free membrane unless the method used the hemisphere simplification (the
        # fluid solution's cap is a hemisphere because it is the equilibrium, not by assumption)
        self.cap_free = eq.info.get("cap_model", "free") == "free"
        self.n_theta = m + 1
        self.volume_constrained = not p.pressureless
        self.reference = fast_reference(p.reference)    # the disc's exact map needs Newton iterations per call

    # -- layout --
    @property
    def constraint_names(self) -> list[str]:
        """Names of the constraint rows of :meth:`evaluate`, in order."""
        return ((["cap_end", "cap_tangent"] if self.cap_free else []) + ["rim", "free_tangent"]
                + (["volume"] if self.volume_constrained else []))

    def metric(self) -> np.ndarray:
        """A degree-independent inner product of the unknowns: the L2 Gram matrix of the theta
        polynomials on [0, 1] (the nodal values' interpolant, by the basis' Gauss quadrature)
        per region, and 1 for a_cap and a_t. Eigenvalues of the reduced Hessian in this metric
        converge as the degree grows (those in the Euclidean norm of the nodal values scale with
        1 / degree for a smooth mode of theta)."""
        b = self.basis
        gram = b.interp.T @ (b.wq[:, None] * b.interp)
        regions = 2 if self.cap_free else 1
        metric = np.eye(self.size)
        for r in range(regions):
            block = slice(r * self.n_theta, (r + 1) * self.n_theta)
            metric[block, block] = gram
        return metric

    def second_variation_rows(self, jac):
        """The rows of the constraint Jacobian whose null space the second variation is taken on
        (:func:`polish`): all of them (the bending problem adds two, femcapsule.bending_ritz)."""
        return jac

    @property
    def size(self) -> int:
        return (2 if self.cap_free else 1) * self.n_theta + (2 if self.cap_free else 1)

    def split(self, u):
        k = self.n_theta
        if self.cap_free:
            return u[..., :k], u[..., k:2 * k], u[..., 2 * k], u[..., 2 * k + 1]
        return None, u[..., :k], np.full(u.shape[:-1], HEMISPHERE_AREA), u[..., k]

    # -- one region: outputs and their adjoints --
    def _region(self, theta_nodes, a_q, ax_q, r2_start):
        """Quadrature values of one region: theta, r^2 (at the points and the end), r, and the
        region integrals Z (axial length), V (volume), W (elastic energy / 1)."""
        b = self.basis
        th = theta_nodes @ b.interp.T
        c, s = np.cos(th), np.sin(th)
        f1 = c * ax_q
        r2 = r2_start + f1 @ b.cumulative.T / math.pi
        r2_end = r2_start + f1 @ b.wq / math.pi
        r = np.sqrt(np.maximum(r2, 1e-300))
        z = (s * ax_q / (TWO_PI * r)) @ b.wq
        v = (0.5 * r * s * ax_q) @ b.wq
        r0sq = self.reference.radius_squared(a_q)
        x = r2 / r0sq
        w = 0.25 * self.mu * ((x + 1.0 / x - 2.0) * ax_q) @ b.wq
        return dict(th=th, c=c, s=s, r2=r2, r2_end=r2_end, r=r, z=z, v=v, w=w, x=x, r0sq=r0sq,
                    a=a_q, ax=ax_q)

    def _region_gradient(self, q, weights):
        """d(sum_k weights[k] * output_k)/d(theta nodes, a, a_xi) for outputs z, v, w, r2_end.

        ``weights``: dict of (B,) arrays for "z", "v", "w", "r2_end". Returns (grad theta nodes,
        adjoint of a_q, adjoint of ax_q)."""
        b = self.basis
        wq = b.wq
        wz, wv, ww, we = (weights[k][..., None] for k in ("z", "v", "w", "r2_end"))
        c, s, r, ax, x = q["c"], q["s"], q["r"], q["ax"], q["x"]
        # direct dependences on theta, r^2 and a_xi at the points
        d_th = wz * wq * c * ax / (TWO_PI * r) + wv * wq * 0.5 * r * c * ax
        d_r2 = (wz * wq * (-s * ax) / (TWO_PI * 2.0 * r**3) + wv * wq * s * ax / (4.0 * r)
                + ww * wq * 0.25 * self.mu * ax * (1.0 - 1.0 / (x * x)) / q["r0sq"])
        d_ax = wz * wq * s / (TWO_PI * r) + wv * wq * 0.5 * r * s + ww * wq * 0.25 * self.mu * (x + 1.0 / x - 2.0)
        dr0 = self.reference.d_radius_squared(q["a"])
        d_a = ww * wq * 0.25 * self.mu * ax * (1.0 - 1.0 / (x * x)) * (-x * dr0 / q["r0sq"])
        # through r^2 = r2_start + C f1 / pi (and the end value), f1 = cos(theta) a_xi
        adj_f1 = (d_r2 @ b.cumulative) / math.pi + we * wq / math.pi
        d_th = d_th - adj_f1 * s * ax
        d_ax = d_ax + adj_f1 * c
        return d_th @ b.interp, d_a, d_ax

    def _state(self, u):
        """Region quantities of a batch u (B, n) shared by the energy, the constraints and their
        gradients: (free region, cap region or None, span a_rim - a_t, a_cap, a_t, Lcyl, cylinder
        energy and its derivatives)."""
        b = self.basis
        th_c, th_f, a_cap, a_t = self.split(u)
        span = self.problem.rim_area - a_t
        fq = self._region(th_f, a_t[..., None] + span[..., None] * self.g, span[..., None] * self.gx, 1.0)
        cq = None
        if self.cap_free:
            cq = self._region(th_c, a_cap[..., None] * b.xq**2, 2.0 * a_cap[..., None] * b.xq, 0.0)
        return fq, cq, span, a_cap, a_t, (a_t - a_cap) / TWO_PI, self._cylinder(a_cap, a_t)

    def evaluate(self, u, gradient: bool = True):
        """Energy, constraints and (optionally) their gradients for a batch u (B, n)."""
        p, b = self.problem, self.basis
        th_c, th_f, _, _ = self.split(u)
        fq, cq, span, a_cap, a_t, lcyl, (w_cyl, dwcyl_dcap, dwcyl_dt) = self._state(u)
        if self.cap_free:
            v_cap, w_cap = cq["v"], cq["w"]
        else:
            v_cap, w_cap = np.full(a_t.shape, HEMISPHERE_VOLUME), 0.0
        energy = w_cap + w_cyl + fq["w"] - v_cap - math.pi * (lcyl + fq["z"] - p.contact_height)
        volume = v_cap + math.pi * lcyl + fq["v"] - p.indent_volume
        cons = [fq["r2_end"] - p.contact_radius**2, th_f @ b.start - HALF_PI]
        if self.cap_free:
            cons = [cq["r2_end"] - 1.0, th_c @ b.end - HALF_PI] + cons
        if self.volume_constrained:
            cons.append(volume - p.volume)
        cons = np.stack(cons, axis=-1)
        if not gradient:
            return energy, cons, None, None
        # gradients of the energy and of each constraint: (B, n) and (B, k, n)
        grads = [self._gradient({name: 1.0}, u, fq, cq, span, dwcyl_dcap, dwcyl_dt)
                 for name in ["energy"] + self.constraint_names]
        g = np.stack(grads, axis=-2)       # (B, 1 + k, n)
        return energy, cons, g[..., 0, :], g[..., 1:, :]

    def lagrangian_gradient(self, u, multipliers):
        """Gradient (B, n) of E + multipliers . c (multipliers in the order of
        :attr:`constraint_names`) for a batch u (B, n), in one adjoint pass: the region adjoints
        are linear in the output weights, so the weighted sum of the outputs costs one gradient
        (:meth:`evaluate` gives each output's, 1 + k passes)."""
        fq, cq, span, _, _, _, (_, dwcyl_dcap, dwcyl_dt) = self._state(u)
        coefs = {"energy": 1.0, **{name: float(c) for name, c in zip(self.constraint_names, multipliers)}}
        return self._gradient(coefs, u, fq, cq, span, dwcyl_dcap, dwcyl_dt)

    def contact_energy(self) -> float:
        """Elastic energy of the bonded contact (fixed on the sphere: r = Rs sin(phi) for the polar
        angle phi in [0, alpha], a = A - 2 pi Rs^2 (1 - cos phi)); constant at fixed contact."""
        if self.mu == 0:
            return 0.0
        p = self.problem
        rs, alpha = p.sphere_radius, p.contact_half_angle
        x, w = CONTACT_GAUSS
        phi = 0.5 * alpha * (x + 1.0)
        a = p.area - 2.0 * math.pi * rs * rs * 2.0 * np.sin(0.5 * phi) ** 2
        ratio = (rs * np.sin(phi)) ** 2 / self.reference.radius_squared(a)
        density = 0.25 * self.mu * (ratio + 1.0 / ratio - 2.0)
        return float(0.5 * alpha * np.sum(w * density * 2.0 * math.pi * rs * rs * np.sin(phi)))

    def _cylinder(self, a_cap, a_t):
        """Elastic energy of the cylinder (r = 1, x = 1/r0^2) and its derivatives in a_cap, a_t."""
        if self.mu == 0:
            zero = np.zeros(np.shape(a_t))
            return zero, zero, zero
        b = self.basis
        span = a_t - a_cap
        a = a_cap[..., None] + span[..., None] * b.xq
        dens = lambda aa: 0.25 * self.mu * (1.0 / self.reference.radius_squared(aa)  # noqa: E731
                                            + self.reference.radius_squared(aa) - 2.0)
        w = span * (dens(a) @ b.wq)
        return w, -dens(a_cap), dens(a_t)

    def _gradient(self, coefs, u, fq, cq, span, dwcyl_dcap, dwcyl_dt):
        """Gradient (B, n) of sum coefs[name] * output, over the energy ("energy") and the named
        constraints (:attr:`constraint_names`; a name of neither is a KeyError)."""
        zeros = np.zeros(u.shape[:-1])
        weights_free = {"z": zeros, "v": zeros, "w": zeros, "r2_end": zeros}
        weights_cap = dict(weights_free)
        d_acap, d_at = zeros, zeros
        direct_free, direct_cap = 0.0, 0.0
        for name, c in coefs.items():
            if name == "energy":
                weights_free = {**weights_free, "z": weights_free["z"] - math.pi * c, "w": weights_free["w"] + c}
                weights_cap = {**weights_cap, "v": weights_cap["v"] - c, "w": weights_cap["w"] + c}
                d_at = d_at + c * (dwcyl_dt - 0.5)
                if self.cap_free:
                    d_acap = d_acap + c * (dwcyl_dcap + 0.5)
            elif name == "volume":
                weights_free = {**weights_free, "v": weights_free["v"] + c}
                weights_cap = {**weights_cap, "v": weights_cap["v"] + c}
                d_acap, d_at = d_acap - 0.5 * c, d_at + 0.5 * c
            elif name == "rim":
                weights_free = {**weights_free, "r2_end": weights_free["r2_end"] + c}
            elif name == "cap_end":
                weights_cap = {**weights_cap, "r2_end": weights_cap["r2_end"] + c}
            elif name == "cap_tangent":
                direct_cap = direct_cap + c * self.basis.end
            elif name == "free_tangent":
                direct_free = direct_free + c * self.basis.start
            else:
                raise KeyError(f"no output {name!r} in the Ritz problem")
        g_th_f, d_a, d_ax = self._region_gradient(fq, weights_free)
        # free map: a = a_t + span g, a_xi = span g'  (span = a_rim - a_t)
        d_at = d_at + (d_a * (1.0 - self.g)).sum(-1) - (d_ax * self.gx).sum(-1)
        g_th_f = g_th_f + direct_free
        parts = []
        if self.cap_free:
            g_th_c, d_a_c, d_ax_c = self._region_gradient(cq, weights_cap)
            xq = self.basis.xq
            d_acap = d_acap + (d_a_c * xq**2).sum(-1) + (d_ax_c * 2.0 * xq).sum(-1)
            g_th_c = g_th_c + direct_cap
            parts = [g_th_c, g_th_f, d_acap[..., None], d_at[..., None]]
        else:
            parts = [g_th_f, d_at[..., None]]
        return np.concatenate(parts, axis=-1)

    def regions(self) -> np.ndarray:
        """(n,) the region (0 cap, 1 free) each unknown belongs to: theta_cap and a_cap to the cap,
        theta_free and a_t to the free region. The Lagrangian is a sum of one term per region (its
        energy, its constraints, its part of the volume) plus terms of a_cap or a_t alone (the
        cylinder's energy and its linear terms), so its Hessian has no entry between unknowns of
        different regions."""
        k = self.n_theta
        if not self.cap_free:
            return np.ones(self.size, dtype=int)
        return np.concatenate([np.zeros(k, int), np.ones(k, int), [0, 1]])

    def lagrangian_hessian(self, u, multipliers):
        """Hessian of E + multipliers . c at u: central differences of the analytic gradient
        (:meth:`lagrangian_gradient`, steps FD_STEP max(1, |u_i|)), symmetrised.

        One batched gradient evaluation: the cap and free unknowns are perturbed together in pairs
        (the i-th of each region's unknowns), since a cap unknown moves only the cap's rows of the
        gradient and a free one only the free region's (:meth:`regions`) -- the same difference
        quotients as perturbing each unknown alone, at half the evaluations."""
        n = u.size
        h = FD_STEP * np.maximum(1.0, np.abs(u))
        region = self.regions()
        columns = [np.flatnonzero(region == r) for r in (0, 1)]
        pairs = max(c.size for c in columns)
        delta = np.zeros((pairs, n))
        for cols in columns:
            delta[np.arange(cols.size), cols] = h[cols]
        grad = self.lagrangian_gradient(np.concatenate([u + delta, u - delta]), multipliers)
        diff = grad[:pairs] - grad[pairs:]                      # (pairs, n)
        hess = np.zeros((n, n))
        for cols in columns:
            rows = cols                                          # the same region's rows
            hess[np.ix_(cols, rows)] = diff[np.arange(cols.size)][:, rows] / (2.0 * h[cols, None])
        return 0.5 * (hess + hess.T)


def initial_state(eq: Equilibrium, problem: RitzProblem):
    """The equilibrium's theta interpolated at the Ritz nodes, and its a_cap, a_t."""
    p, prof = eq.problem, eq.profile
    a_t = eq.wall_exit
    free = prof.select(FREE)
    g = (free.a - a_t) / (p.rim_area - a_t)
    xi = problem.free_map.inverse(np.clip(g, 0.0, 1.0))
    th_f = _spline(xi, free.theta)(problem.basis.nodes)
    parts = []
    if problem.cap_free:
        cap = prof.select(CAP)
        xi_c = np.sqrt(np.clip(cap.a / eq.cap_area, 0.0, 1.0))
        parts = [_spline(xi_c, cap.theta)(problem.basis.nodes), th_f, [eq.cap_area], [a_t]]
    else:
        parts = [th_f, [a_t]]
    return np.concatenate(parts)


def _spline(x, y):
    from scipy.interpolate import CubicSpline

    order = np.argsort(x, kind="stable")
    x, y = np.asarray(x)[order], np.asarray(y)[order]
    keep = np.concatenate([[True], np.diff(x) > 1e-13])
    return CubicSpline(x[keep], y[keep])


def polish(problem: RitzProblem, u, iterations: int = 8):
    """Newton's method on the KKT conditions of the Ritz problem from u; returns (u, multipliers,
    reduced-Hessian eigenvalues, residual)."""
    k = None
    lam = None
    residual = math.inf
    best = None
    for _ in range(iterations + 1):
        _, cons, g, jac = problem.evaluate(u[None])
        g, jac, cons = g[0], jac[0], cons[0]
        k = cons.size
        lam = np.linalg.solve(jac @ jac.T, -(jac @ g))    # least squares: J^T lam ~ -g
        stationarity = g + jac.T @ lam
        residual = float(max(np.abs(stationarity).max(), np.abs(cons).max()))
        if not math.isfinite(residual):
            break
        hess = problem.lagrangian_hessian(u, lam)
        if best is None or residual < best[-1]:
            best = (u, lam, jac, hess, residual)
        if residual <= problem.stationarity_tol:
            break
        kkt = np.block([[hess, jac.T], [jac, np.zeros((k, k))]])
        try:
            step = np.linalg.solve(kkt, -np.concatenate([stationarity, cons]))
        except np.linalg.LinAlgError:
            break
        u = u + step[:u.size]
    if best is None:
        raise ValueError("the Ritz problem is not finite at this equilibrium")
    u, lam, jac, hess, residual = best      # Newton can stall at the round-off floor: keep the best
    return u, lam, reduced_spectrum(hess, problem.second_variation_rows(jac))[0], residual


def reduced_spectrum(hess, jac, metric=None):
    """Eigenvalues (ascending) and eigenvectors (columns, in the Ritz unknowns) of the Hessian
    ``hess`` of the Lagrangian restricted to the null space of the constraint Jacobian ``jac``
    (rows: the constraints kept; dropping a row relaxes that constraint in the second variation).
    The eigenvalues are those of the Euclidean norm of the unknowns, or of ``metric`` (symmetric
    positive definite, e.g. :meth:`RitzProblem.metric`): their signs (the inertia) are the same
    in every metric, their sizes are not."""
    from scipy.linalg import eigh

    k = jac.shape[0]
    q, _ = np.linalg.qr(jac.T, mode="complete")
    null = q[:, k:]
    reduced = null.T @ hess @ null
    if metric is None:
        values, vectors = np.linalg.eigh(reduced)
    else:
        values, vectors = eigh(reduced, null.T @ metric @ null)
    return values, null @ vectors
