"""The Ritz discretisation of the energy with Helfrich bending: :class:`femcapsule.ritz.RitzProblem`
plus the bending energy, for the energy, the energy release rate and the stability of bending
equilibria (docs/model.md, section 13, "Stability with bending").

In units of Pp Rp^3 (lengths / Rp, kappa_bar = 2 kappa / (Pp Rp^3) = ``problem.kappa``) the energy
of :mod:`femcapsule.ritz` gains

    W_b = kappa_bar / 4  int (k_m + sin(theta) / r)^2 da   over cap, cylinder, free region, contact,

with k_m = dtheta/ds = 2 pi r theta_xi / a_xi, theta the region's polynomial (exact derivative of
the Chebyshev interpolant). On the cylinder k_m + k_phi = 1 (W_b = kappa_bar (a_t - a_cap) / 4),
on the bonded contact -2 / Rs (a constant at fixed contact). Two constraints join those of the
Ritz problem, both boundary conditions of the bending model (physics.md, "Bending"): the pole is
regular (theta = 0 at xi = 0 of the cap; without it sin(theta) / r makes W_b diverge like log)
and the membrane is tangent to the sphere at the perimeter (theta = pi + alpha: with bending a
kink has infinite energy). The curvature conditions k_m = 0 where the membrane meets and leaves
the wall are natural: the wall positions a_cap, a_t are free unknowns, and their stationarity
(with the tangency theta = pi / 2) is the continuity of the curvature (checked: the polished Ritz
equilibrium of an FE bending equilibrium keeps P_c to the discretisation error, tests).

The volume constraint stays the last (its multiplier is -P_c, as in the Ritz problem without
bending). Failure modes: as :class:`~femcapsule.ritz.RitzProblem` (a non-finite evaluation where r
<= 0); the boundary layers of width sqrt(kappa_bar / tau) must be resolved by the polynomial degree
(energy.py raises it until the KKT residual is met; tests check the spectrum's convergence in the
degree).
"""

from __future__ import annotations

import functools
import math

import numpy as np
from numpy.polynomial import chebyshev as cheb

from . import ritz
from .geometry import TWO_PI


@functools.lru_cache(maxsize=8)
def derivative_matrix(m: int) -> np.ndarray:
    """(q, m + 1): d/dxi at the Gauss points of ``ritz.basis(m)`` of the interpolant of the values at
    its Chebyshev nodes."""
    b = ritz.basis(m)
    vander_inv = np.linalg.inv(cheb.chebvander(2 * b.nodes - 1, m))
    dvander = np.stack([2.0 * cheb.chebval(2 * b.xq - 1, cheb.chebder(np.eye(m + 1)[j])) for j in range(m + 1)],
                       axis=-1)
    return dvander @ vander_inv


class BendingRitzProblem(ritz.RitzProblem):
    """The Ritz problem of one equilibrium with the bending energy (module docstring); the same
    unknowns, with the constraints ``pole`` and ``rim_tangent`` before ``volume``."""

    # Newton on the KKT conditions converges only linearly here: along the two slides (below) the
    # gradient is quadratic in the distance, so each step halves it and the residual falls by 4 per
    # iteration (observed on the red cell's fluid fold pair); 1e-8 is reached in 3 to 7 iterations,
    # and the slide distance it leaves (~1e-4) changes E at third order only
    stationarity_tol = 1e-8

    def __init__(self, eq, m, free_map, problem=None):
        super().__init__(eq, m, free_map, problem)
        if not self.cap_free:
            raise ValueError("the bending model has a free cap (no hemisphere cap model)")
        self.kappa = float(self.problem.kappa)
        self.dinterp = derivative_matrix(m)
        self._inner = False

    @property
    def constraint_names(self) -> list[str]:
        names = super().constraint_names
        if self._inner:          # inside RitzProblem.evaluate: its own rows
            return names
        at = len(names) - 1 if self.volume_constrained else len(names)
        return names[:at] + ["pole", "rim_tangent"] + names[at:]

    def _region(self, theta_nodes, a_q, ax_q, r2_start):
        q = super()._region(theta_nodes, a_q, ax_q, r2_start)
        th_xi = theta_nodes @ self.dinterp.T
        big_k = TWO_PI * q["r"] * th_xi / ax_q + q["s"] / q["r"]        # k_m + k_phi
        q.update(th_xi=th_xi, K=big_k, w=q["w"] + 0.25 * self.kappa * (big_k * big_k * ax_q) @ self.basis.wq)
        return q

    def _region_gradient(self, q, weights):
        """The Ritz problem's adjoints plus those of the bending energy (weight ``w``)."""
        if not np.any(weights["w"]):         # a constraint's gradient: no bending energy in it
            return super()._region_gradient(q, weights)
        b = self.basis
        ww = weights["w"][..., None]
        kap, big_k, r, ax, th_xi = self.kappa, q["K"], q["r"], q["ax"], q["th_xi"]
        two_k = ww * b.wq * 0.5 * kap * big_k          # d(kappa/4 K^2 ax)/dK / ax, weighted
        # K = 2 pi r th_xi / ax + sin(theta) / r
        d_th = two_k * ax * q["c"] / r
        d_thxi = two_k * TWO_PI * r
        d_r2 = two_k * ax * (TWO_PI * th_xi / ax - q["s"] / (r * r)) / (2.0 * r)
        d_ax = ww * b.wq * 0.25 * kap * big_k * big_k - two_k * TWO_PI * r * th_xi / ax
        # r^2 = r2_start + C (cos(theta) a_xi) / pi: the same adjoint as the Ritz problem's
        adj_f1 = (d_r2 @ b.cumulative) / math.pi
        d_th = d_th - adj_f1 * q["s"] * ax
        d_ax = d_ax + adj_f1 * q["c"]
        g_th, d_a, d_ax0 = super()._region_gradient(q, weights)
        return g_th + d_th @ b.interp + d_thxi @ self.dinterp, d_a, d_ax0 + d_ax

    def _cylinder(self, a_cap, a_t):
        w, d_cap, d_t = super()._cylinder(a_cap, a_t)
        quarter = 0.25 * self.kappa
        return w + quarter * (a_t - a_cap), d_cap - quarter, d_t + quarter

    def contact_energy(self) -> float:
        p = self.problem
        return super().contact_energy() + 0.25 * self.kappa * (2.0 / p.sphere_radius) ** 2 * p.contact_area

    def _gradient(self, coefs, u, *state):
        """The Ritz problem's weighted gradient plus the rows of the linear constraints ``pole``
        (theta_cap at xi = 0) and ``rim_tangent`` (theta_free at xi = 1)."""
        coefs = dict(coefs)
        pole, rim = coefs.pop("pole", 0.0), coefs.pop("rim_tangent", 0.0)
        g = super()._gradient(coefs, u, *state)
        k, b = self.n_theta, self.basis
        g[..., :k] += pole * b.start
        g[..., k:2 * k] += rim * b.end
        return g

    def evaluate(self, u, gradient: bool = True):
        self._inner = True       # the Ritz problem's gradients are looked up by its constraint names
        try:
            energy, cons, g, jac = super().evaluate(u, gradient)
        finally:
            self._inner = False
        b = self.basis
        th_c, th_f, _, _ = self.split(u)
        extra = np.stack([th_c @ b.start, th_f @ b.end - math.pi - self.problem.contact_half_angle], axis=-1)
        at = cons.shape[-1] - 1 if self.volume_constrained else cons.shape[-1]
        cons = np.concatenate([cons[..., :at], extra, cons[..., at:]], axis=-1)
        if not gradient:
            return energy, cons, None, None
        rows = np.zeros(u.shape[:-1] + (2, self.size))
        k = self.n_theta
        rows[..., 0, :k] = b.start
        rows[..., 1, k:2 * k] = b.end
        jac = np.concatenate([jac[..., :at, :], rows, jac[..., at:, :]], axis=-2)
        return energy, cons, g, jac

    def second_variation_rows(self, jac):
        """The constraint rows plus a_cap and a_t held fixed: with bending the curvature is continuous
        where the membrane meets the wall (k_m = 0 on both sides), so moving a junction along the
        surface -- the membrane relabelled between cap or free region and cylinder, the shape
        unchanged -- changes E at third order only: two null directions of the second variation at
        every equilibrium (docs/model.md, section 13). Its inertia is that on any complement of
        them; fixing the wall positions gives one (the slides move them)."""
        walls = np.zeros((2, self.size))
        walls[0, -2] = walls[1, -1] = 1.0
        return np.concatenate([jac, walls])
