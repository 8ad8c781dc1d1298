"""The shear + Helfrich bending equilibrium by finite elements: a mixed cG(k) formulation with the
meridional curvature k and the transverse shear Q as extra fields (docs/model.md, "Bending").

Dimensionless as the rest of :mod:`femcapsule.fe` (lengths / Rp, tensions / (Pp Rp / 2),
kappa_bar = 2 kappa / (Pp Rp^3) = ``problem.kappa``). On each region (the cap in the pipette and
the free region, each mapped to xi in [0, 1]) the fields r, theta, k (= dtheta/ds), Q (= kappa_bar
d(k + k_phi)/ds, the transverse shear) and tau (= tau_m, the meridional stress resultant) are in
the continuous Lagrange space V_k (k = 1 to 4, equispaced nodes), tested with the discontinuous space one degree lower
(Legendre polynomials per element): the cG(k) Petrov-Galerkin method of the package, now for five
first-order equations in s (s_xi = a_xi / (2 pi r)):

    r'  = cos(theta)
    theta' = k
    k'  = Q / kappa_bar - cos(theta) (k - k_phi) / r                 (M = kappa_bar (k + k_phi), Q = M')
    Q'  = tau k + tau_phi k_phi - p - Q cos(theta) / r              (normal balance)
    cap:  F' = 0,  F = r (tau sin(theta) - Q cos(theta)) - p r^2 / 2  (axial balance, conservation form)
    free: (r tau)' = tau_phi cos(theta) - r k Q                       (tangential balance)

with k_phi = sin(theta) / r, tau_phi = tau - D(lambda_phi^2) - kappa_bar (k_phi^2 - k^2) (the shear law
of :mod:`femcapsule.membrane` plus the Helfrich in-plane stress) and p = 2 (P_c + 1) in the cap,
2 P_c in the free region. The two forms of the last equation are equivalent (dF/ds = sin(theta) times
the tangential residual, given the normal balance); the axial one is regular at the pole, the
tangential one where the meridian is horizontal (theta = pi, inside the rim layer whenever the
tangent turns past pi towards pi + alpha), where F does not determine tau: with F in the free region
the isotropic tension of a fluid membrane drifted by 1e-5 to 1e-3 in the rim layer and converged
erratically; with the tangential form it is uniform to 4e-9 (256 P2 elements), falling as O(h^4).
Boundary conditions (physics.md): cap: r(0) = 0, theta(0) = 0, Q(0) = 0
(regular pole), r(1) = 1, theta(1) = pi/2, k(1) = 0 (meets the wall, curvature continuous); free:
r(0) = 1, theta(0) = pi/2, k(0) = 0, tau(0) = P_c + 1 (leaves the wall; the wall's line reaction is
radial so the axial force, here tau_m, is continuous; Q may jump), r(1) = rc, theta(1) = pi + alpha
(tangent to the sphere; k(1) is free: the curvature jump is an output). Scalars a_cap, a_t, P_c
with the volume constraint. Count per region: 5 k N weak rows + 6 boundary rows = 5 (k N + 1) + 1.

The Jacobian is exact: each element's rows depend only on its own nodal values and the region's
scalars, through the integrands at the quadrature points (:meth:`BendingSystem.pointwise`), so the
integrands' derivatives with respect to the five field values and the two scalars there (one batch
of seven complex steps on all elements at once; the u_xi terms analytically), mapped to the nodes
through the basis, give every element Jacobian to round-off (:meth:`BendingSystem.region_derivatives`).
Its LU: :mod:`femcapsule.fe.bending_linear` (band LU with a border).
Everything here is plain arithmetic (complex-safe); r0(a)^2 of the reference is extended to complex
a by its exact derivative. Failure modes: r <= 0 at a quadrature point gives a non-finite
residual (Newton backtracks); kappa_bar <= 0 is refused (ValueError).

Mesh: a_cap g_c(xi)^2 in the cap, g_c = xi + beta sin(pi xi) / pi (clustered at the wall end),
a_t + g_f(xi) (a_rim - a_t) in the free region, g_f = xi - beta sin(2 pi xi) / (2 pi) (clustered at both
ends): end elements 1 - beta times the mean, for the boundary layers of width sqrt(kappa_bar / tau).
"""

from __future__ import annotations

import functools
import math

import numpy as np
import scipy.sparse as sp

from ..errors import NotConverged
from ..geometry import HALF_PI, TWO_PI, Problem, fast_reference
from ..membrane import shear_difference_x
from .bending_linear import factorize

N_FIELDS = 5
R, THETA, K, Q, TAU = range(N_FIELDS)
REGIONS = ("cap", "free")
COMPLEX_STEP = 1e-30
# a residual within this factor of the tolerance that Newton cannot reduce further is round-off (the
# curvature rows carry Q / kappa_bar: their round-off is ~1e-16 / kappa_bar): accepted as converged
ROUND_OFF = 100.0


def axial_force(r, theta, q, tau, p):
    """F = r (tau sin(theta) - Q cos(theta)) - p r^2 / 2, the cap's conserved axial force (complex-safe)."""
    return r * (tau * np.sin(theta) - q * np.cos(theta)) - 0.5 * p * r * r


@functools.lru_cache(maxsize=8)
def element_plan(order: int):
    """Local nodes eta_j = j / order, Gauss points (order + 2) and weights on [0, 1], the Lagrange
    trial basis and its eta-derivative there (n_nodes, G), the Legendre test basis (order, G), its
    derivative, and its values at eta = 0 and 1 (order,)."""
    eta = np.linspace(0.0, 1.0, order + 1)
    x, w = np.polynomial.legendre.leggauss(order + 2)
    g, wg = 0.5 * (x + 1.0), 0.5 * w
    basis, dbasis = lagrange(eta, g)
    tests = [np.polynomial.legendre.Legendre.basis(j, domain=[0.0, 1.0]) for j in range(order)]
    v = np.array([t(g) for t in tests])
    dv = np.array([t.deriv()(g) for t in tests])
    ends = np.array([[t(0.0), t(1.0)] for t in tests])
    return eta, g, wg, basis, dbasis, v, dv, ends


def lagrange(nodes, x):
    """Lagrange basis on ``nodes`` and its derivative at the points ``x``: two (len(nodes), len(x))."""
    x = np.asarray(x, dtype=float)
    n = len(nodes)
    val, der = np.ones((n, x.size)), np.zeros((n, x.size))
    for i in range(n):
        others = [j for j in range(n) if j != i]
        denom = np.prod([nodes[i] - nodes[j] for j in others])
        val[i] = np.prod([x - nodes[j] for j in others], axis=0) / denom if others else 1.0
        for m in others:
            der[i] += np.prod([x - nodes[j] for j in others if j != m], axis=0) / denom
    return val, der


def grading(xi, beta: float, kind: str):
    """(g, g') of the graded maps of the module docstring (kind "cap": clustered at xi = 1; "free":
    at both ends). beta in [0, 1): 0 is uniform."""
    if kind == "cap":
        return xi + beta * np.sin(math.pi * xi) / math.pi, 1.0 + beta * np.cos(math.pi * xi)
    return xi - beta * np.sin(TWO_PI * xi) / TWO_PI, 1.0 - beta * np.cos(TWO_PI * xi)


def material(kind: str, xi, beta: float, a0, a1, graded=None):
    """a(xi), a_xi for a region (cap: a = a1 g^2 with a0 = 0; free: a = a0 + g (a1 - a0)). ``graded``:
    grading(xi, beta, kind) when already known (it depends on the mesh only, not on a0, a1)."""
    g, gx = grading(xi, beta, kind) if graded is None else graded
    if kind == "cap":
        return a1 * g * g, 2.0 * a1 * g * gx
    return a0 + g * (a1 - a0), gx * (a1 - a0)


class BendingSystem:
    """Residual and exact sparse Jacobian of the bending equilibrium of ``problem`` on ``elements``
    elements of order ``order`` per region, mesh grading ``beta``, bending modulus ``kappa``
    (kappa_bar; can be changed between solves for continuation).

    Unknown vector: cap fields (5, n) then free fields (5, n) (n = order elements + 1 nodes, field
    major), then a_cap, a_t, P_c. Rows: per region 5 (order elements) weak rows (equation major)
    then its 6 boundary rows; last the volume row."""

    def __init__(self, problem: Problem, order: int, elements: int, beta: float, kappa: float):
        if order not in (1, 2, 3, 4):
            raise ValueError(f"order must be 1, 2, 3 or 4, got {order!r}")
        if not kappa > 0:
            raise ValueError(f"kappa_bar must be > 0, got {kappa!r}")
        self.problem, self.order, self.elements, self.beta, self.kappa = problem, order, elements, beta, kappa
        self.nodes_per_region = order * elements + 1
        self.size = 2 * N_FIELDS * self.nodes_per_region + 3
        self.h = 1.0 / elements
        self.plan = element_plan(order)
        g = self.plan[1]
        self.xi_q = (np.arange(elements)[:, None] + g[None, :]) * self.h        # (N, G)
        self.xi_nodes = np.linspace(0.0, 1.0, self.nodes_per_region)
        # the grading at the quadrature points, per region: every residual, Jacobian and integral needs it
        self.graded_q = _graded_q(order, elements, beta)
        self.alpha = problem.contact_half_angle
        self.reference = _fast_reference(problem.reference)

    # ---- layout ------------------------------------------------------------------------------
    def split(self, u):
        n = self.nodes_per_region
        cap = u[: N_FIELDS * n].reshape(N_FIELDS, n)
        free = u[N_FIELDS * n: 2 * N_FIELDS * n].reshape(N_FIELDS, n)
        return cap, free, u[-3], u[-2], u[-1]

    def element_values(self, fields):
        """(N, 5, order + 1) nodal values of each element from (5, n) region fields."""
        idx = self.order * np.arange(self.elements)[:, None] + np.arange(self.order + 1)[None, :]
        return fields[:, idx].transpose(1, 0, 2)

    def region_scalars(self, region, a_cap, a_t, pc):
        if region == "cap":
            return 0.0, a_cap, 2.0 * (pc + 1.0)
        return a_t, self.problem.rim_area, 2.0 * pc

    def r0sq(self, a):
        """r0(a)^2, extended to complex a by its derivative (exact for a complex step)."""
        ref = self.reference
        if np.iscomplexobj(a):
            ar = a.real
            return ref.radius_squared(ar) + 1j * a.imag * ref.d_radius_squared(ar)
        return ref.radius_squared(a)

    # ---- the element residual ----------------------------------------------------------------
    def geometry(self, region, a0, a1):
        """(a_xi, r0(a)^2) at the quadrature points of a region (they depend on its scalars only)."""
        a, a_xi = material(region, self.xi_q, self.beta, a0, a1, self.graded_q[region])
        return a_xi, self.r0sq(a)

    def pointwise(self, region, u, u_xi, a_xi, r0sq, p):
        """The integrands at the quadrature points: (..., 5, G) weak-row integrands from field values
        ``u`` and xi-derivatives ``u_xi`` (..., 5, G) there (row i is int I_i v dxi; the cap's fifth
        is the axial force F, integrated against v' by parts in :meth:`element_residual`) and the
        volume density (..., G). Rows 0 to 3 (and the free region's tau row) are u_xi_i minus a
        function of u; the free region's tau row also has tau u_xi[R] / r: :meth:`jacobian` relies on
        that (the u_xi dependence it does not complex-step)."""
        kap, mu = self.kappa, self.problem.mu
        r, th, k, q, tau = (u[..., i, :] for i in range(N_FIELDS))
        s_xi = a_xi / (TWO_PI * r)
        c, s = np.cos(th), np.sin(th)
        kphi = s / r
        tau_phi = tau - shear_difference_x(r * r / r0sq, mu) - kap * (kphi * kphi - k * k)
        f = (c, k, q / kap - c * (k - kphi) / r, tau * k + tau_phi * kphi - p - q * c / r)
        out = np.empty(np.broadcast_shapes(u.shape, u_xi.shape),
                       dtype=np.result_type(u, u_xi, a_xi, r0sq, p))
        for i in range(4):
            out[..., i, :] = u_xi[..., i, :] - s_xi * f[i]
        if region == "free":
            # tangential balance (r tau)' = tau_phi cos(theta) - r k Q, divided by r: regular where the
            # meridian is horizontal (theta = pi inside the rim layer), where the axial force
            # F = r (tau sin(theta) - Q cos(theta)) - p r^2 / 2 no longer determines tau
            out[..., 4, :] = u_xi[..., TAU, :] + tau * u_xi[..., R, :] / r - s_xi * (tau_phi * c / r - k * q)
        else:
            out[..., 4, :] = axial_force(r, th, q, tau, p)
        return out, 0.5 * r * s * a_xi

    def element_residual(self, region, ue, a0, a1, p, geometry=None):
        """Weak rows (..., N, 5, order) and volume contributions (..., N) of every element of a region
        from nodal values ``ue`` (..., N, 5, order + 1): leading axes are a batch. ``geometry``:
        :meth:`geometry` of the same scalars, when already known."""
        _, _, wg, basis, dbasis, v, dv, ends = self.plan
        u = ue @ basis                                  # (..., N, 5, G)
        u_xi = (ue @ dbasis) / self.h
        a_xi, r0sq = self.geometry(region, a0, a1) if geometry is None else geometry
        integrands, density = self.pointwise(region, u, u_xi, a_xi, r0sq, p)
        rows = (integrands * wg) @ v.T
        if region == "cap":
            # axial balance in conservation form (regular at the pole, where F = 0), F evaluated at the
            # element's ends from the end nodes: conserved exactly at the vertices
            fe = [axial_force(ue[..., R, j], ue[..., THETA, j], ue[..., Q, j], ue[..., TAU, j], p) for j in (0, -1)]
            rows[..., 4, :] = (fe[1][..., None] * ends[:, 1] - fe[0][..., None] * ends[:, 0]
                               - (integrands[..., 4, :] * wg) @ dv.T) / self.h
        volume = (density * wg).sum(axis=-1) * self.h
        return rows, volume

    def region_derivatives(self, region, ue, a0, a1, p):
        """The exact derivatives of a region's weak rows and volume, in four arrays: with respect to
        the nodal values, (5, order + 1, N, 5, order) (field, local node, element, equation, test
        function) and (5, order + 1, N); with respect to the region's two scalars (its free boundary,
        a1 for the cap and a0 for the free region, then P_c), (2, N, 5, order) and (2,).

        The integrands' derivatives at the quadrature points with respect to the five field values and
        the two scalars come from one batch of seven complex steps (not one per local unknown: 5
        (order + 1) + 2), their derivatives with respect to u_xi analytically (:meth:`pointwise`);
        the field derivatives are then mapped to the nodes through the basis."""
        _, _, wg, basis, dbasis, v, dv, ends = self.plan
        h, nf, step = self.h, N_FIELDS, 1j * COMPLEX_STEP
        u = ue @ basis                                  # (N, 5, G), real
        u_xi = (ue @ dbasis) / h
        a_xi, r0sq = self.geometry(region, a0, a1)
        moved = self.geometry(region, a0, a1 + step) if region == "cap" else self.geometry(region, a0 + step, a1)
        batch = nf + 2
        pert = np.broadcast_to(u, (batch,) + u.shape).astype(complex)
        for fld in range(nf):
            pert[fld, :, fld, :] += step
        a_xi_b = np.broadcast_to(a_xi, (batch,) + a_xi.shape).astype(complex)
        r0sq_b = np.broadcast_to(r0sq, (batch,) + r0sq.shape).astype(complex)
        a_xi_b[nf], r0sq_b[nf] = moved
        p_b = np.full((batch, 1, 1), p, dtype=complex)
        p_b[nf + 1] += 2.0 * step                       # p = 2 (P_c + 1) or 2 P_c: dp / dP_c = 2
        integrands, density = self.pointwise(region, pert, u_xi, a_xi_b, r0sq_b, p_b)
        d_all = integrands.imag * (wg / COMPLEX_STEP)                    # (entry, N, equation, G)
        d_u = d_all[:nf]
        # int (dI/du_f) phi_j v_t: (field, j, N, equation, test)
        drows = np.einsum("feig,jg->fjeig", d_u, basis) @ v.T
        m = (wg * dbasis / h) @ v.T                                      # int phi_j' v_t, (k + 1, k)
        for i in range(4):
            drows[i, :, :, i, :] += m[:, None, :]
        dscal = d_all[nf:] @ v.T                                         # (2, N, equation, test)
        if region == "free":
            drows[TAU, :, :, 4, :] += m[:, None, :]
            coef = u[:, TAU, :] / u[:, R, :] * wg                        # d I_4 / d u_xi[R] = tau / r
            drows[R, :, :, 4, :] += np.einsum("eg,jg,tg->jet", coef, dbasis / h, v)
        else:
            # the axial row: (F(end 1) e_1 - F(end 0) e_0 - int F v') / h, F a function of u and p only
            drows[:, :, :, 4, :] = -np.einsum("feg,jg,tg->fjet", d_u[:, :, 4, :], basis, dv) / h
            dscal[:, :, 4, :] = -(d_all[nf:, :, 4, :] @ dv.T) / h
            for j, end in ((0, 0), (self.order, 1)):
                node = np.broadcast_to(ue[:, :, j], (batch,) + ue.shape[:2]).astype(complex)
                for fld in range(nf):
                    node[fld, :, fld] += step
                d_end = axial_force(node[..., R], node[..., THETA], node[..., Q], node[..., TAU],
                                    p_b[:, :, 0]).imag / COMPLEX_STEP     # (entry, N)
                sign = 1.0 if end == 1 else -1.0
                drows[:, j, :, 4, :] += sign * d_end[:nf, :, None] * ends[None, None, :, end] / h
                dscal[:, :, 4, :] += sign * d_end[nf:, :, None] * ends[None, None, :, end] / h
        dens = density.imag * (wg / COMPLEX_STEP)
        dvol = np.einsum("feg,jg->fje", dens[:nf], basis) * h
        return drows, dvol, dscal, dens[nf:].sum(axis=(-1, -2)) * h

    # ---- global residual and Jacobian --------------------------------------------------------
    def boundary_rows(self, cap, free, pc):
        rc = self.problem.contact_radius
        return np.array([cap[R, 0], cap[THETA, 0], cap[Q, 0], cap[R, -1] - 1.0, cap[THETA, -1] - HALF_PI, cap[K, -1],
                         free[R, 0] - 1.0, free[THETA, 0] - HALF_PI, free[K, 0], free[TAU, 0] - pc - 1.0,
                         free[R, -1] - rc, free[THETA, -1] - math.pi - self.alpha])

    def residual(self, u, jacobian: bool = False):
        """(residual vector, sparse Jacobian or None, region volumes dict)."""
        res, volumes = self._residual(u)
        return res, (self.jacobian(u) if jacobian else None), {k: float(v) for k, v in volumes.items()}

    def _residual(self, u):
        """(residual vector, {region: volume}), complex-safe (real in, real out; tests take complex steps
        of it)."""
        cap, free, a_cap, a_t, pc = self.split(u)
        bc = self.boundary_rows(cap, free, pc)
        parts, volumes = [], {}
        for ir, (region, fields) in enumerate(zip(REGIONS, (cap, free))):
            a0, a1, p = self.region_scalars(region, a_cap, a_t, pc)
            rows, vol = self.element_residual(region, self.element_values(fields), a0, a1, p)
            volumes[region] = vol.sum()
            parts.append(rows.transpose(1, 0, 2).reshape(-1))
            parts.append(bc[6 * ir: 6 * ir + 6])
        prob = self.problem
        parts.append(np.array([volumes["cap"] + 0.5 * (a_t - a_cap) + volumes["free"] - prob.indent_volume
                               - prob.volume]))
        return np.concatenate(parts), volumes

    def volumes(self, u) -> dict:
        """The region volumes of :meth:`residual` (units of Rp^3) without the rest of the residual."""
        cap, free, a_cap, a_t, pc = self.split(u)
        _, _, wg, basis, *_ = self.plan
        out = {}
        for region, fields in zip(REGIONS, (cap, free)):
            a0, a1, _ = self.region_scalars(region, a_cap, a_t, pc)
            a_xi, _ = self.geometry(region, a0, a1)
            r, th = (self.element_values(fields)[:, i] @ basis for i in (R, THETA))
            out[region] = float(((0.5 * r * np.sin(th) * a_xi) * wg).sum() * self.h)
        return out

    def jacobian(self, u):
        """The exact Jacobian (:meth:`region_derivatives`), CSC.

        The entries come in an order fixed by (order, elements): their CSC pattern (and the sum of the
        volume row's duplicates at shared nodes) is computed on the first call and reused."""
        cap, free, a_cap, a_t, pc = self.split(u)
        vals = []
        for region, fields in zip(REGIONS, (cap, free)):
            a0, a1, p = self.region_scalars(region, a_cap, a_t, pc)
            drows, dvol, dscal, dvol_scal = self.region_derivatives(region, self.element_values(fields), a0, a1, p)
            vals += [drows.ravel(), dvol.ravel()]
            # the region's scalars: its free boundary (a_cap or a_t), then P_c
            for i in range(2):
                vals += [dscal[i].ravel(), dvol_scal[i:i + 1]]
        values = np.concatenate(vals)
        inverse, indices, indptr, constants = self._pattern()
        data = np.bincount(inverse, weights=np.concatenate([values, constants]), minlength=len(indices))
        # copies: the matrix must not share (and scipy must not sort in place) the cached pattern
        return sp.csc_matrix((data, indices.copy(), indptr.copy()), shape=(self.size, self.size))

    def factorize(self, jac):
        """An LU of a Jacobian of this system (:mod:`femcapsule.fe.bending_linear`) with ``solve(b)``.
        RuntimeError if singular."""
        _, indices, indptr, _ = self._pattern()
        return factorize(jac, self.order, self.elements, (indices, indptr))

    def _pattern(self):
        """(position in the CSC data of every entry of :meth:`jacobian` in its order, CSC indices,
        indptr, the values of the constant entries: boundary rows and the cylinder's volume)."""
        return _jacobian_pattern(self.order, self.elements)

    # ---- values anywhere ---------------------------------------------------------------------
    def evaluate_at(self, fields, xi):
        """Field values (5, len(xi)) and their xi-derivatives at points xi of [0, 1]."""
        xi = np.atleast_1d(np.asarray(xi, dtype=float))
        el = np.minimum((xi * self.elements).astype(int), self.elements - 1)
        eta = xi * self.elements - el
        b, db = lagrange(self.plan[0], eta)                                   # (k + 1, M)
        ue = self.element_values(fields)[el]                                  # (M, 5, k + 1)
        val = np.einsum("mfj,jm->fm", ue, b)
        der = np.einsum("mfj,jm->fm", ue, db) / self.h
        return val, der


@functools.lru_cache(maxsize=32)
def _graded_q(order: int, elements: int, beta: float) -> dict:
    """{region: grading at the quadrature points} of a mesh (shared by the systems of one mesh, e.g.
    the release rate's neighbours)."""
    xi_q = (np.arange(elements)[:, None] + element_plan(order)[1][None, :]) * (1.0 / elements)   # as self.xi_q
    return {region: grading(xi_q, beta, region) for region in REGIONS}


@functools.lru_cache(maxsize=16)
def _jacobian_pattern(order: int, elements: int):
    """:meth:`BendingSystem._pattern` (it depends on the order and the element count only)."""
    n, N, kk = order * elements + 1, elements, order
    size = 2 * N_FIELDS * n + 3
    nrow_region = N_FIELDS * kk * N + 6
    vol_row = 2 * nrow_region
    col_a_cap, col_a_t, col_pc = size - 3, size - 2, size - 1
    e = np.arange(N)
    # row index of (element, equation, test) in the region block
    row_of = (np.arange(N_FIELDS)[None, :, None] * (kk * N) + kk * e[:, None, None]
              + np.arange(kk)[None, None, :])
    rows_i, cols_i = [], []
    for ir, region in enumerate(REGIONS):
        roff, coff = ir * nrow_region, ir * N_FIELDS * n
        # (field, node j, element): the column of the perturbed unknown
        col = (coff + np.arange(N_FIELDS)[:, None, None] * n + kk * e[None, None, :]
               + np.arange(kk + 1)[None, :, None])
        shape = (N_FIELDS, kk + 1) + row_of.shape
        rows_i += [np.broadcast_to(roff + row_of, shape).ravel(), np.full(col.size, vol_row)]
        cols_i += [np.broadcast_to(col[..., None, None], shape).ravel(), col.ravel()]
        for c in ((col_a_cap if region == "cap" else col_a_t), col_pc):
            rows_i += [(roff + row_of).ravel(), [vol_row]]
            cols_i += [np.full(row_of.size, c), [c]]
    # boundary rows (linear)
    bc_cols = [(0, R, 0), (0, THETA, 0), (0, Q, 0), (0, R, -1), (0, THETA, -1), (0, K, -1),
               (1, R, 0), (1, THETA, 0), (1, K, 0), (1, TAU, 0), (1, R, -1), (1, THETA, -1)]
    c_rows = [ir * nrow_region + N_FIELDS * kk * N + i % 6 for i, (ir, _, _) in enumerate(bc_cols)]
    c_cols = [ir * N_FIELDS * n + fld * n + (node % n) for ir, fld, node in bc_cols]
    c_vals = [1.0] * len(bc_cols)
    c_rows.append(nrow_region + N_FIELDS * kk * N + 3)                   # tau(0) - P_c - 1
    c_cols.append(col_pc)
    c_vals.append(-1.0)
    c_rows += [vol_row, vol_row]                                          # the cylinder's (a_t - a_cap) / 2
    c_cols += [col_a_t, col_a_cap]
    c_vals += [0.5, -0.5]
    rows = np.concatenate([np.asarray(x, dtype=np.int64) for x in rows_i + [c_rows]])
    cols = np.concatenate([np.asarray(x, dtype=np.int64) for x in cols_i + [c_cols]])
    # CSC order is column-major: sort by (column, row); duplicates (the volume row at nodes shared
    # by two elements) get one position and are summed by bincount
    keys, inverse = np.unique(cols * size + rows, return_inverse=True)
    indices = (keys % size).astype(np.int32)
    indptr = np.searchsorted(keys // size, np.arange(size + 1)).astype(np.int32)
    return inverse.ravel(), indices, indptr, np.array(c_vals)


@functools.lru_cache(maxsize=8)
def _fast_reference(reference):
    """The verified Chebyshev proxy of a costly reference shape (geometry.fast_reference), once per shape."""
    return fast_reference(reference)


def newton(system: BendingSystem, u0, *, tol: float = 1e-10, max_iterations: int = 40, history=None,
           reuse: bool = False):
    """Newton's method (:func:`_newton`), with floating-point warnings silenced: a failed trial step is
    non-finite, and the line search tells it."""
    with np.errstate(all="ignore"):
        return _newton(system, u0, tol=tol, max_iterations=max_iterations, history=history, reuse=reuse)


# chord steps (reuse=True): tried once a full step has cut the residual by this factor (the quadratic
# regime), kept while each cuts it by CHORD_CONTRACTION
CHORD_START = 1e-2
CHORD_CONTRACTION = 0.1


def _newton(system: BendingSystem, u0, *, tol: float, max_iterations: int, history, reuse: bool = False):
    """Newton's method with the exact Jacobian and backtracking on the max-norm of the residual.

    Returns (u, residual norms, volumes). NotConverged (with the residual history) if the norm does not
    fall below ``tol`` (or below ``ROUND_OFF * tol`` where Newton stagnates at round-off); a step that
    does not decrease the residual is halved (up to 2^-10). ``reuse``: once a full step has cut the
    residual by CHORD_START, the next steps reuse its factorisation (chord steps, a residual
    evaluation and a triangular solve each, against a Jacobian and a factorisation) while each cuts
    the residual by CHORD_CONTRACTION, else a Newton step follows: the same tolerance, a linear
    instead of a quadratic tail, about three times cheaper per step (history marks them "chord")."""
    u = np.array(u0, dtype=float)
    res, _, vols = system.residual(u)
    norm = float(np.max(np.abs(res))) if np.all(np.isfinite(res)) else math.inf
    norms = [norm]
    lu, chord = None, False
    for _ in range(max_iterations):
        if norm < tol:
            break
        if chord:
            trial = u - lu.solve(res)
            res_t, _, vols_t = system.residual(trial)
            norm_t = float(np.max(np.abs(res_t))) if np.all(np.isfinite(res_t)) else math.inf
            if norm_t < CHORD_CONTRACTION * norm:
                u, res, vols, norm = trial, res_t, vols_t, norm_t
                norms.append(norm)
                if history is not None:
                    history.append({"stage": f"kappa {system.kappa:.6g}", "iteration": len(norms) - 1,
                                    "residual": norm, "damping": 1.0, "chord": True})
                continue
            chord = False                        # too slow: a Newton step from the same iterate
        jac = system.jacobian(u)
        try:
            lu = system.factorize(jac)
            du = lu.solve(-res)
        except RuntimeError as exc:              # singular Jacobian
            raise NotConverged(f"bending FE: singular Jacobian ({exc})", history=norms) from None
        if not np.all(np.isfinite(du)):
            raise NotConverged("bending FE: singular Jacobian", history=norms)
        t = 1.0
        while t > 2.0 ** -10:
            trial = u + t * du
            res_t, _, vols_t = system.residual(trial)
            norm_t = float(np.max(np.abs(res_t))) if np.all(np.isfinite(res_t)) else math.inf
            if norm_t < (1.0 - 1e-4 * t) * norm or (t == 1.0 and norm_t < 10 * norm and norm < 1e-6):
                break
            t *= 0.5
        else:
            if norm < ROUND_OFF * tol:          # at the round-off floor (the Q / kappa rows): converged
                break
            raise NotConverged(f"bending FE: line search failed at residual {norm:.3g}", history=norms)
        if norm < ROUND_OFF * tol and norm_t > 0.5 * norm:
            # no progress at the round-off floor: the iterate is converged (keep the better one)
            if norm_t < norm:
                u, res, vols, norm = trial, res_t, vols_t, norm_t
            norms.append(norm)
            break
        chord = reuse and t == 1.0 and norm_t < CHORD_START * norm
        u, res, vols, norm = trial, res_t, vols_t, norm_t
        norms.append(norm)
        if history is not None:
            history.append({"stage": f"kappa {system.kappa:.6g}", "iteration": len(norms) - 1, "residual": norm,
                            "damping": t})
    if not norm < ROUND_OFF * tol or (norm >= tol and len(norms) < 2):
        raise NotConverged(f"bending FE: Newton did not converge (residual {norm:.3g})", history=norms)
    return u, norms, vols
