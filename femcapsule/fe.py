"""Finite-element solver for the capsule with shear: 1D axisymmetric membrane elements (scikit-fem).

Formulation
-----------
Everything is dimensionless (:mod:`femcapsule.geometry`: lengths / Rp, areas / Rp^2, tensions /
(Pp Rp / 2), pressures / Pp). The unknown shape is described along the material coordinate ``a``
(membrane area from the pole of the cap inside the pipette). Local area incompressibility is built
in exactly by the kinematics (*kinematic elimination*): a ring keeps its area element, so

    ds/da = 1 / (2 pi r),  dr/ds = cos(theta),  dz/ds = sin(theta),
    lambda_phi = r / r0(a),  lambda_m = 1 / lambda_phi,

with ``r0(a)`` from ``problem.reference``. The shear law (:mod:`femcapsule.membrane`) gives
``tau_phi = tau_m - D``, ``D = mu (lambda_m^2 - lambda_phi^2) = mu (r0^2/r^2 - r^2/r0^2)``.

Two free-membrane regions are solved, each mapped to a fixed reference interval ``xi in [0, 1]``
(so the mesh never changes while the free boundaries move):

* cap (inside the pipette, ``p = 2 (P_c + 1)``):  ``a = a_cap xi^2``. The quadratic map makes r,
  theta and the tensions smooth (odd/even) functions of xi at the pole, where r ~ sqrt(a).
* free region (``p = 2 P_c``):  ``a = a_t + g(xi) (a_rim - a_t)`` with ``g(xi) = xi`` (uniform) or,
  when the start's radius varies by more than a factor 3 along the region (thin necks), the smooth
  monotone :class:`GradedMap` built from the start (equidistributes ``beta + r^-2`` per unit area,
  i.e. about ds / r: elements cluster where r is small, where the uniform map puts a huge arc
  length per element since ds = da / (2 pi r)).

``p`` is twice the pressure difference (the normal balance is DeltaP = (tau_m k_m + tau_phi k_phi)/2).
On each region the unknown fields are ``r(xi)``, ``theta(xi)`` and ``tau(xi) = tau_m`` in the
continuous Lagrange space V_k (``ElementLineP1``/``ElementLineP2``); the test space W_{k-1} is the
discontinuous space one degree lower (``ElementLineP0`` / ``ElementDG(ElementLineP1)``); this is
the continuous-Galerkin (cG(k)) Petrov-Galerkin method. With ``s_xi = a_xi / (2 pi r)`` (arc length
per unit xi) the weak equations are, for all ``v`` in W_{k-1},

    (K) kinematics        int ( r_xi - s_xi cos(theta) ) v dxi = 0
    (N) normal balance    int ( tau theta_xi + s_xi [ (tau - D) sin(theta)/r - p ] ) v dxi = 0
    (F) axial balance     int  dF/dxi v dxi = 0,   F = r tau sin(theta) - p r^2 / 2,

The tangential balance d(r tau_m)/ds = tau_phi cos(theta) enters through (F): with N the normal
residual and T the tangential one, dF/ds = sin(theta) T + r cos(theta) N identically, so (F) and (N)
together are equivalent to the tangential and normal balances (sin(theta) > 0 off the pole). (F) is
written in conservation form and integrated by parts element by element,
``sum_e [F v]_e - int F v_xi dxi``, with F evaluated exactly at the element ends: the axial force
(the first integral of physics.md) is then conserved exactly at every element vertex, to solver
tolerance. The constants come from the boundary conditions:

* cap:   r(0) = 0, theta(0) = 0 (pole; F(0) = 0 so tau_m sin(theta) = (P_c + 1) r), r(1) = 1 and
  theta(1) = pi/2 (meets the wall tangentially at a_cap); the pole tension tau(0) is free.
* free:  r(0) = 1, theta(0) = pi/2 (leaves the wall tangentially at a_t), tau(0) = P_c + 1
  (tau_m continuous with the cylinder, so F = 1: r tau_m sin(theta) = P_c r^2 + 1), and
  r(1) = rc at the contact perimeter (theta(1) is free: it is the rim angle).
* cylinder (a_cap <= a <= a_t): r = 1, theta = pi/2, tau_m = P_c + 1 exactly, tau_phi from the law.
* volume (multiplier P_c):  V_cap + (a_t - a_cap)/2 + V_free - V_indent = V with
  ``V_region = int r sin(theta) a_xi / 2 dxi`` (same quadrature as the weak forms).
  Pressure-less variant: P_c = 0 and no volume equation.

The discrete unknowns are the nodal values of (r, theta, tau) on each region plus the scalars
(a_cap, a_t, P_c). Equation count per region: 3 k N weak rows + 3 boundary rows = 3 (k N + 1)
nodal unknowns, where N is the number of elements *per region*; the scalar equations are theta_cap(1)
= pi/2, r_free(1) = rc and the volume. Newton's method with the exact Jacobian solves the system;
each step is a bordered solve: the sparse field block A (block-diagonal, factorised once with
``scipy.sparse.linalg.splu``) and a Schur complement for the scalars. The iteration starts from
the analytic fluid solution (:mod:`femcapsule.cmc`, interpolated onto the nodes) and, when a direct
start fails, continues in mu with adaptive steps and a secant predictor. With several fluid
equilibria each is continued in mu (a direct jump could land on another's branch); coinciding
results are merged. Pressure-less variant: direct (mu, P_c = 0), else the path
(t mu, (1 - t) P_c0) with the volume free, else mu at fixed volume followed by P_c -> 0.

Non-spherical references (Evans-Fung disc) are evaluated through a Chebyshev proxy of r0(a)^2 of
degree 128-256, verified to 1e-12 when built (:class:`ChebyshevReference`): the exact map needs
Newton iterations per call.

``cap="hemisphere"`` reproduces the seed's simplification: the cap is a hemisphere of radius 1,
a_cap = 2 pi, V_cap = 2 pi / 3; only the free region is solved (its profile reports tau_m = P_c + 1
there, tau_phi from the shear law; the cap's normal balance is then not satisfied for mu > 0).

Accuracy: cG(k) is superconvergent at the vertices; scalars (P_c, a_t, L, rim tension and angle)
converge at O(h^(2k)) (P1: 2, P2: 4), observed in ``tests/test_fe.py``; mu = 0 reproduces
:mod:`femcapsule.cmc` at that rate (on the graded map too). Every result carries an a posteriori
estimate, ``info["error_estimate"]`` (Richardson from the solution on half the elements, warm
started), and is refined (powers of two, up to ``max_elements``) until the estimate is below
``accuracy``; else ``info["warnings"]`` says so (``tests/test_fe_robustness.py``).

Ends of the families (InfeasibleGeometry, not NotConverged): the cylinder shrinking to zero (cannot
seal); P_c -> -1 along the continuation in mu (the tension in the pipette vanishes; on the red cell
near mu ~ 3.1); the pressure-less family losing its seal or turning back (fold in the volume) at
too little shear (red cell: exists for mu >~ 1.1).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace

import numpy as np
import scipy.linalg
import scipy.sparse as sp
from scipy.interpolate import CubicSpline
from scipy.sparse.linalg import splu
from skfem import CellBasis, ElementDG, ElementLineP0, ElementLineP1, ElementLineP2, MeshLine

from . import cmc
from .errors import InfeasibleGeometry, NotConverged
from .geometry import Problem, SphereReference
from .membrane import shear_difference_sq
from .result import CAP, CYLINDER, FREE, Equilibrium, Profile

TWO_PI = 2.0 * math.pi
HALF_PI = 0.5 * math.pi
HEMISPHERE_AREA = TWO_PI
HEMISPHERE_VOLUME = TWO_PI / 3.0
CAP_MODELS = ("free", "hemisphere")
TRIAL_ELEMENTS = {1: ElementLineP1, 2: ElementLineP2}

__all__ = ["solve", "Discretization", "discretization", "CAP_MODELS", "GradedMap", "graded_map_for", "richardson_estimate"]


# ---------------------------------------------------------------------------------------------
# discretisation of the reference interval xi in [0, 1]: built once per (order, elements)
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Discretization:
    """Mesh, bases and precomputed quadrature arrays on xi in [0, 1] (uniform, ``elements`` cells).

    Attributes (N = elements, nq = quadrature points per element)
    ----------
    trial, test : skfem.CellBasis
        V_k (continuous Lagrange, order k) and W_{k-1} (discontinuous, order k - 1), same quadrature.
    xi, dx : (N, nq)
        Quadrature points and weights times the element length (h); ``w = dx / h``.
    phi, dphi : (nu, N, nq)     trial values and xi-derivatives (nu = k + 1 local functions).
    psi, dpsi : (nv, N, nq)     test values and derivatives (nv = k).
    psi_ends : (nv, 2)          test functions at the element's left/right ends.
    udofs, vdofs : (nu, N), (nv, N)  global dof numbers; udofs[0]/[1] are the left/right vertices.
    ndof, ntest : int           k N + 1 and k N.
    nodes : (ndof,)             xi of every trial dof; ``node_order`` sorts them along xi.
    first, last : int           dof at xi = 0 and at xi = 1.
    """

    order: int
    elements: int
    mesh: MeshLine
    trial: CellBasis
    test: CellBasis
    xi: np.ndarray
    dx: np.ndarray
    phi: np.ndarray
    dphi: np.ndarray
    psi: np.ndarray
    dpsi: np.ndarray
    psi_ends: np.ndarray
    udofs: np.ndarray
    vdofs: np.ndarray
    ndof: int
    ntest: int
    nodes: np.ndarray
    node_order: np.ndarray
    first: int
    last: int
    h: float


@functools.lru_cache(maxsize=32)
def discretization(order: int, elements: int) -> Discretization:
    """The cached :class:`Discretization` for Lagrange order 1 or 2 and ``elements`` >= 1 cells."""
    if order not in TRIAL_ELEMENTS:
        raise ValueError(f"order must be 1 or 2, got {order!r}")
    if int(elements) != elements or elements < 1:
        raise ValueError(f"elements must be a positive integer, got {elements!r}")
    elements = int(elements)
    mesh = MeshLine(np.linspace(0.0, 1.0, elements + 1))
    trial_element = TRIAL_ELEMENTS[order]()
    test_element = ElementLineP0() if order == 1 else ElementDG(ElementLineP1())
    # k+2 Gauss points: exact for the polynomial parts, and the quadrature error of the smooth
    # nonlinear integrands stays below the O(h^(2k)) discretisation error
    trial = CellBasis(mesh, trial_element, intorder=2 * order + 3)
    test = CellBasis(mesh, test_element, quadrature=trial.quadrature)
    xi = trial.mapping.F(trial.X)[0]
    phi = np.array([np.asarray(b[0]) for b in trial.basis])
    dphi = np.array([b[0].grad[0] for b in trial.basis])
    psi = np.array([np.asarray(b[0]) for b in test.basis])
    dpsi = np.array([b[0].grad[0] for b in test.basis])
    ends = np.array([[0.0, 1.0]])
    psi_ends = np.array([test_element.lbasis(ends, j)[0] for j in range(test.Nbfun)])
    udofs = trial.element_dofs
    nodes = trial.doflocs[0]
    assert np.all(nodes[udofs[0]] < nodes[udofs[1]]), "MeshLine elements must run along xi"
    return Discretization(
        order=order, elements=elements, mesh=mesh, trial=trial, test=test, xi=xi, dx=trial.dx,
        phi=phi, dphi=dphi, psi=psi, dpsi=dpsi, psi_ends=psi_ends, udofs=udofs, vdofs=test.element_dofs,
        ndof=trial.N, ntest=test.N, nodes=nodes, node_order=np.argsort(nodes, kind="stable"),
        first=int(np.argmin(nodes)), last=int(np.argmax(nodes)), h=1.0 / elements,
    )


class ChebyshevReference:
    """Chebyshev proxy of a reference shape's ``r0(a)**2`` on [0, A] (for speed).

    The Evans-Fung disc's exact ``r0(a)`` needs Newton iterations per call; the assembly calls it
    at every quadrature point of every Newton iterate. ``r0(a)**2`` is analytic on [0, A] (smooth
    through the disc's rim), so an interpolant at Chebyshev points of degree 128-256 reproduces it
    to ~1e-14 (checked on a fine grid when built; otherwise the exact shape is used). The
    derivative is the interpolant's own, so the Newton Jacobian stays exact for the discrete
    residual.
    """

    def __init__(self, reference, degree: int):
        from numpy.polynomial import chebyshev as cheb

        self._cheb = cheb
        self.area = float(reference.area)
        self.name = getattr(reference, "name", "reference")
        x = np.cos(np.pi * (np.arange(degree + 1) + 0.5) / (degree + 1))
        self._coef = cheb.chebfit(x, reference.radius_squared(self._to_a(x)), degree)
        self._dcoef = cheb.chebder(self._coef) * (2.0 / self.area)

    def _to_a(self, x):
        return 0.5 * (x + 1.0) * self.area

    def _to_x(self, a):
        return 2.0 * np.asarray(a, dtype=float) / self.area - 1.0

    def radius_squared(self, a):
        return self._cheb.chebval(self._to_x(a), self._coef)

    def d_radius_squared(self, a):
        return self._cheb.chebval(self._to_x(a), self._dcoef)

    def radius(self, a):
        return np.sqrt(np.maximum(self.radius_squared(a), 0.0))


@functools.lru_cache(maxsize=16)
def fast_reference(reference):
    """The reference itself if it is cheap (sphere), else a verified :class:`ChebyshevReference`."""
    if isinstance(reference, SphereReference):
        return reference
    a_test = np.linspace(0.0, reference.area, 2001)
    exact = reference.radius_squared(a_test)
    for degree in (128, 256):
        proxy = ChebyshevReference(reference, degree)
        if np.max(np.abs(proxy.radius_squared(a_test) - exact)) <= 1e-12 * max(1.0, np.max(np.abs(exact))):
            return proxy
    return reference


# ---------------------------------------------------------------------------------------------
# one free-membrane region: residuals of (K), (N), (F) and their exact derivatives
# ---------------------------------------------------------------------------------------------
CAP_MAP, FREE_MAP = "cap", "free"


class GradedMap:
    """Smooth, strictly monotone map g: [0, 1] -> [0, 1] of the free region, a = a_t + (a_rim - a_t) g(xi).

    Why: with the uniform map (g = xi) an element spans equal *area*, i.e. arc length
    ds = da / (2 pi r): on a thin neck (r ~ 0.02) a few elements carry most of the meridian and
    the solution, which varies on the scale r there, is badly resolved (14-70 % errors at 64
    elements). The graded map equidistributes the monitor

        w(u) = beta + (1 - beta) r^-2 / mean(r^-2),   u = (a - a_t) / (a_rim - a_t),

    (r^-2 da is ds / r: equal steps in log r near a neck; the uniform share ``beta`` keeps
    elements where r is large), with r(u) taken from a start equilibrium (the fluid solution).

    Construction (smooth and monotone by design): h(xi) = log(du/dxi) of the equidistributing map
    is fitted by a least-squares Chebyshev series of low degree (so the map is analytic: the FE
    convergence order O(h^2k) of the scalars is kept), and g = int_0^xi e^h / int_0^1 e^h, evaluated
    through a Chebyshev interpolant of e^h of degree 256 and its exact integral (checked to 1e-13
    against the direct quadrature when built). g' > 0 holds by construction; it is verified on a
    fine grid. The map is fixed for a solve (it is not re-adapted while Newton moves a_t).

    Attributes: ``ratio`` = max / min of g' (the grading strength), ``source`` = text.
    """

    DEGREE = 256

    def __init__(self, h_coef: np.ndarray, source: str = ""):
        cheb = np.polynomial.chebyshev
        self.source = source
        x = np.cos(np.pi * (np.arange(self.DEGREE + 1) + 0.5) / (self.DEGREE + 1))
        dens = np.exp(cheb.chebval(x, h_coef))
        coef = cheb.chebfit(x, dens, self.DEGREE)
        integral = cheb.chebint(coef, lbnd=-1.0)            # int_{-1}^{x}, in x = 2 xi - 1
        total = cheb.chebval(1.0, integral)
        self._g = integral / total
        self._gx = coef * (2.0 / total)                     # dg/dxi = e^h / (int e^h d xi)
        grid = np.linspace(0.0, 1.0, 4001)
        gx = self.derivative(grid)
        if not (np.all(np.isfinite(gx)) and gx.min() > 0):
            raise ValueError("graded map is not monotone")
        # the interpolant of e^h must reproduce e^h (else the map would not be the fitted one)
        direct = np.exp(cheb.chebval(2 * grid - 1, h_coef)) * (2.0 / total)
        if np.max(np.abs(gx - direct)) > 1e-11 * direct.max():
            raise ValueError("graded map density not resolved by its interpolant")
        self.ratio = float(gx.max() / gx.min())
        self._cache = {}
        self._inverse_grid = (self.value(grid), grid)

    def value(self, xi):
        return np.polynomial.chebyshev.chebval(2.0 * np.asarray(xi, dtype=float) - 1.0, self._g)

    def derivative(self, xi):
        return np.polynomial.chebyshev.chebval(2.0 * np.asarray(xi, dtype=float) - 1.0, self._gx)

    def __call__(self, xi, cache: bool = False):
        """(g, g_xi) at ``xi`` (g(0) = 0 and g(1) = 1 exactly). ``cache``: keep the values for this
        array object (the fixed quadrature points and nodes of a cached Discretization)."""
        if cache:
            entry = self._cache.get(id(xi))
            if entry is not None and entry[0] is xi:
                return entry[1], entry[2]
        xi_arr = np.asarray(xi, dtype=float)
        g, gx = self.value(xi_arr), self.derivative(xi_arr)
        g = np.where(xi_arr <= 0.0, 0.0, np.where(xi_arr >= 1.0, 1.0, g))
        if cache:
            self._cache[id(xi)] = (xi, g, gx)
        return g, gx

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_cache"] = {}
        return state

    def inverse(self, u):
        """xi with g(xi) = u (u in [0, 1]), by Newton from a tabulated start (to ~1e-15)."""
        gv, grid = self._inverse_grid
        u = np.clip(np.asarray(u, dtype=float), 0.0, 1.0)
        xi = np.interp(u, gv, grid)
        for _ in range(4):
            xi = np.clip(xi - (self.value(xi) - u) / self.derivative(xi), 0.0, 1.0)
        return xi

    @classmethod
    def from_profile(cls, u, r, beta: float = 0.25, degree: int = 24):
        """The map for a free region sampled at u = (a - a_t) / (a_rim - a_t) in [0, 1] with radii r."""
        u, r = np.asarray(u, dtype=float), np.asarray(r, dtype=float)
        order = np.argsort(u, kind="stable")
        u, r = u[order], r[order]
        keep = np.concatenate([[True], np.diff(u) > 1e-12])
        u, r = u[keep], np.maximum(r[keep], 1e-6)
        inv = r ** -2
        mean = np.trapezoid(inv, u) / (u[-1] - u[0])
        w = beta + (1.0 - beta) * inv / mean
        xi = np.concatenate([[0.0], np.cumsum(0.5 * (w[1:] + w[:-1]) * np.diff(u))])
        total = xi[-1]
        xi /= total
        h = np.log(total) - np.log(w)                       # log(du/dxi) on the samples
        from numpy.polynomial import chebyshev as cheb

        deg = int(min(degree, max(2, u.size // 4)))
        coef = cheb.chebfit(2.0 * xi - 1.0, h, deg)
        return cls(coef, source=f"monitor beta + r^-2 from a start, r in [{r.min():.3g}, {r.max():.3g}]")


def graded_map_for(equilibrium, threshold: float = 3.0):
    """The :class:`GradedMap` for a start equilibrium's free region, or None (uniform map) when the
    radius varies by less than ``threshold`` (max r / min r) along it: there the uniform map is
    accurate and cheaper (its evaluations are shared by every problem)."""
    free = equilibrium.profile.select(FREE)
    if free.a.size < 8:
        return None
    r = np.abs(free.r)
    if r.max() <= threshold * max(r.min(), 1e-300):
        return None
    span = float(free.a[-1] - free.a[0])
    if not span > 0:
        return None
    try:
        return GradedMap.from_profile((free.a - free.a[0]) / span, r)
    except ValueError:
        return None


def material_map(kind, xi, a0: float, a1: float, cache: bool = False):
    """a(xi), a_xi and their derivatives w.r.t. a0, a1 for the region ``kind``.

    cap: a = a1 xi^2 (a0 = 0); free: a = a0 + (a1 - a0) xi; a :class:`GradedMap` g:
    a = a0 + (a1 - a0) g(xi). Returns (a, a_xi, g, g_xi) with a = a0 + (a1 - a0) g(xi).
    """
    if kind == CAP_MAP:
        g, gx = xi * xi, 2.0 * xi
    elif isinstance(kind, GradedMap):
        g, gx = kind(xi, cache=cache)
    else:
        g, gx = xi, np.ones_like(xi)
    return a0 + (a1 - a0) * g, (a1 - a0) * gx, g, gx


@dataclass
class RegionTerms:
    """Residual blocks and derivatives of one region (see :func:`region_terms`)."""

    res: np.ndarray          # (3, ntest): K, N, F rows (scaled by 1/h)
    jac: list                # jac[eq][field] -> (nv, nu, N) local matrices (quadrature part)
    f_ends: np.ndarray       # (2, 3, N): dF/d(r, theta, tau) at the left/right vertex of each element
    d_a0: np.ndarray         # (3, ntest) d res / d a0
    d_a1: np.ndarray         # (3, ntest) d res / d a1
    d_p: np.ndarray          # (3, ntest) d res / d p
    volume: float
    d_volume: np.ndarray     # (3, ndof) dV / d(r, theta, tau) nodal
    d_volume_a0: float
    d_volume_a1: float
    min_radius: float


def region_terms(disc: Discretization, kind: str, fields: np.ndarray, a0: float, a1: float, p: float,
                 mu: float, reference) -> RegionTerms:
    """Evaluate the weak forms (K), (N), (F) and the volume on one region, with exact derivatives.

    ``fields`` is (3, ndof): nodal r, theta, tau. Rows are scaled by 1/h (so residuals are
    pointwise-sized). Vectorised over elements and quadrature points; no Python loop over cells.
    """
    r_n, th_n, tau_n = fields
    ud = disc.udofs
    loc = fields[:, ud]                                   # (3, nu, N)
    val = np.einsum("fie,ieq->feq", loc, disc.phi)        # (3, N, nq)
    der = np.einsum("fie,ieq->feq", loc, disc.dphi)
    r, th, tau = val
    rx, thx = der[0], der[1]
    a, ax, g, gx = material_map(kind, disc.xi, a0, a1, cache=True)
    w = disc.dx / disc.h                                  # reference weights: rows scaled by 1/h
    min_radius = float(r.min())
    r_safe = np.where(r > 0, r, np.nan)                   # a non-positive radius is a failed iterate

    r0sq = reference.radius_squared(a)
    dr0sq = reference.d_radius_squared(a)
    x = r_safe * r_safe / r0sq                            # lambda_phi^2
    d_shear, dd_dx = shear_difference_sq(x, mu)
    tphi = tau - d_shear
    dtphi_dr = -dd_dx * 2.0 * r_safe / r0sq
    dtphi_da = dd_dx * x * dr0sq / r0sq
    inv_r = 1.0 / r_safe
    sx = ax * inv_r / TWO_PI
    dsx_dr = -sx * inv_r
    dsx_dax = inv_r / TWO_PI
    c, s = np.cos(th), np.sin(th)

    # (K) r_xi - s_xi cos(theta)
    ik = rx - sx * c
    k_r, k_rx, k_th, k_ax = -dsx_dr * c, 1.0, sx * s, -dsx_dax * c
    # (N) tau theta_xi + s_xi ((tau - D) sin(theta)/r - p)
    gn = tphi * s * inv_r - p
    i_n = tau * thx + sx * gn
    n_r = dsx_dr * gn + sx * (dtphi_dr * s * inv_r - tphi * s * inv_r * inv_r)
    n_th, n_thx, n_tau = sx * tphi * c * inv_r, tau, thx + sx * s * inv_r
    n_a, n_ax, n_p = sx * dtphi_da * s * inv_r, dsx_dax * gn, -sx
    # (F) axial force at quadrature points and at the vertices
    fq = r * tau * s - 0.5 * p * r * r
    f_r, f_th, f_tau, f_p = tau * s - p * r, r * tau * c, r * s, -0.5 * r * r

    psi, dpsi, phi, dphi = disc.psi, disc.dpsi, disc.phi, disc.dphi
    vd = disc.vdofs
    ntest = disc.ntest

    def project(integrand, basis=psi):          # sum_q w I v_j -> (nv, N)
        return np.einsum("eq,jeq->je", w * integrand, basis)

    def matrix(coef, trial_basis, test_basis=psi):   # sum_q w c phi_i v_j -> (nv, nu, N)
        return np.einsum("eq,ieq,jeq->jie", w * coef, trial_basis, test_basis)

    def full(x_):
        return np.broadcast_to(x_, disc.xi.shape)

    # vertex values of F (exact ends) and derivatives there
    f_nodes = r_n * tau_n * np.sin(th_n) - 0.5 * p * r_n * r_n
    pl, pr = disc.psi_ends[:, 0], disc.psi_ends[:, 1]      # (nv,)
    left, right = ud[0], ud[1]
    fe_right = f_nodes[right][None, :] * pr[:, None]
    fe_left = f_nodes[left][None, :] * pl[:, None]

    res = np.empty((3, ntest))
    res[0, vd] = project(ik)
    res[1, vd] = project(i_n)
    res[2, vd] = (fe_right - fe_left) / disc.h - project(fq, dpsi)

    jac = [
        [matrix(k_r, phi) + matrix(full(k_rx), dphi), matrix(k_th, phi), None],
        [matrix(n_r, phi), matrix(n_th, phi) + matrix(n_thx, dphi), matrix(n_tau, phi)],
        [-matrix(f_r, phi, dpsi), -matrix(f_th, phi, dpsi), -matrix(f_tau, phi, dpsi)],
    ]
    s_n, c_n = np.sin(th_n), np.cos(th_n)
    fn_r = tau_n * s_n - p * r_n
    fn_th = r_n * tau_n * c_n
    fn_tau = r_n * s_n
    f_ends = np.array([[fn_r[left], fn_th[left], fn_tau[left]],
                       [fn_r[right], fn_th[right], fn_tau[right]]]) / disc.h   # (2, 3, N)

    d_a0 = np.zeros((3, ntest))
    d_a1 = np.zeros((3, ntest))
    d_p = np.zeros((3, ntest))
    da0, da1, dax0, dax1 = 1.0 - g, g, -gx, gx
    d_a0[0, vd] = project(k_ax * dax0)
    d_a1[0, vd] = project(k_ax * dax1)
    d_a0[1, vd] = project(n_a * da0 + n_ax * dax0)
    d_a1[1, vd] = project(n_a * da1 + n_ax * dax1)
    d_p[1, vd] = project(n_p)
    fn_p = -0.5 * r_n * r_n
    d_p[2, vd] = (fn_p[right][None, :] * pr[:, None] - fn_p[left][None, :] * pl[:, None]) / disc.h \
        - project(f_p, dpsi)

    # volume int r sin(theta) a_xi / 2 dxi (true weights dx)
    iv = 0.5 * r * s * ax
    volume = float(np.sum(disc.dx * iv))
    dv_loc_r = np.einsum("eq,ieq->ie", disc.dx * 0.5 * s * ax, phi)
    dv_loc_th = np.einsum("eq,ieq->ie", disc.dx * 0.5 * r * c * ax, phi)
    d_volume = np.zeros((3, disc.ndof))
    np.add.at(d_volume[0], ud, dv_loc_r)
    np.add.at(d_volume[1], ud, dv_loc_th)
    dv_dax = float(np.sum(disc.dx * 0.5 * r * s * gx))   # d/d(a1 - a0) of a_xi = (a1 - a0) g_xi
    return RegionTerms(res=res, jac=jac, f_ends=f_ends, d_a0=d_a0, d_a1=d_a1, d_p=d_p, volume=volume,
                       d_volume=d_volume, d_volume_a0=-dv_dax, d_volume_a1=dv_dax, min_radius=min_radius)


def skfem_forms(kind: str, a0: float, a1: float, p: float, mu: float, reference):
    """The weak forms (K), (N) and the volume written as scikit-fem forms, close to the math.

    Returns ``(kinematics, normal, axial_interior, volume)``: two ``LinearForm`` on the test space
    W_{k-1}, the interior part ``-int F v_xi`` of (F) as a ``LinearForm``, and a ``Functional``.
    Pass the fields as ``r``, ``theta``, ``tau`` (``trial.interpolate(...)``). They define the same
    rows as :func:`region_terms` (unscaled: multiply by 1/h to compare); the production assembly
    is the vectorised one (it also needs the exact derivatives), the forms are kept as the readable
    statement and are checked against it in ``tests/test_fe.py``.
    """
    from skfem import Functional, LinearForm

    def geometry(w):
        xi = w.x[0]
        a, a_xi, _, _ = material_map(kind, xi, a0, a1)
        r, theta = np.asarray(w["r"]), np.asarray(w["theta"])
        s_xi = a_xi / (TWO_PI * r)                               # ds/dxi = (da/dxi) / (2 pi r)
        lam_phi_sq = r**2 / reference.radius_squared(a)          # lambda_phi = r / r0(a)
        shear, _ = shear_difference_sq(lam_phi_sq, mu)           # tau_m - tau_phi
        return a_xi, r, theta, s_xi, shear

    @LinearForm
    def kinematics(v, w):
        _, r, theta, s_xi, _ = geometry(w)
        return (w["r"].grad[0] - s_xi * np.cos(theta)) * v

    @LinearForm
    def normal(v, w):
        _, r, theta, s_xi, shear = geometry(w)
        tau = np.asarray(w["tau"])
        tau_phi = tau - shear
        return (tau * w["theta"].grad[0] + s_xi * (tau_phi * np.sin(theta) / r - p)) * v

    @LinearForm
    def axial_interior(v, w):
        r, theta, tau = np.asarray(w["r"]), np.asarray(w["theta"]), np.asarray(w["tau"])
        return -(r * tau * np.sin(theta) - 0.5 * p * r**2) * v.grad[0]

    @Functional
    def volume(w):
        a_xi, r, theta, _, _ = geometry(w)
        return 0.5 * r * np.sin(theta) * a_xi

    return kinematics, normal, axial_interior, volume


# ---------------------------------------------------------------------------------------------
# the global system: fields of every region + scalars, bordered Newton steps
# ---------------------------------------------------------------------------------------------
@dataclass
class State:
    """Unknowns: fields[region] (3, ndof) of nodal r, theta, tau; a_cap, a_t, pc scalars."""

    fields: dict
    a_cap: float
    a_t: float
    pc: float

    def copy(self) -> "State":
        return State({k: v.copy() for k, v in self.fields.items()}, self.a_cap, self.a_t, self.pc)


class System:
    """Residual and Jacobian of the discrete equations for one Problem and one cap model.

    ``mu`` and ``pc_fixed`` (None: P_c is an unknown with the volume constraint; a number: P_c is
    fixed and the volume is free) can be changed between Newton runs (continuation).
    """

    def __init__(self, problem: Problem, disc: Discretization, cap: str, mu: float, pc_fixed=None,
                 free_map=None):
        self.problem = problem
        self.free_map = free_map if free_map is not None else FREE_MAP   # FREE_MAP (uniform) or a GradedMap
        self.disc = disc
        self.cap = cap
        self.mu = float(mu)
        self.pc_fixed = pc_fixed
        self.regions = ("cap", "free") if cap == "free" else ("free",)
        self.reference = fast_reference(problem.reference)
        self.volume_target = float(problem.volume)

    # -- layout ------------------------------------------------------------------------------
    @property
    def scalar_names(self):
        names = ["a_cap", "a_t"] if self.cap == "free" else ["a_t"]
        return names + ([] if self.pc_fixed is not None else ["pc"])

    @property
    def field_size(self) -> int:
        return 3 * self.disc.ndof * len(self.regions)

    @property
    def size(self) -> int:
        return self.field_size + len(self.scalar_names)

    def pack(self, state: State):
        u = np.concatenate([state.fields[name].ravel() for name in self.regions])
        sc = np.array([getattr(state, n) for n in self.scalar_names])
        return u, sc

    def unpack(self, u, sc, template: State) -> State:
        nd = self.disc.ndof
        fields = {name: u[i * 3 * nd:(i + 1) * 3 * nd].reshape(3, nd).copy() for i, name in enumerate(self.regions)}
        st = State(fields, template.a_cap, template.a_t, template.pc)
        for n, v in zip(self.scalar_names, sc):
            setattr(st, n, float(v))
        if self.pc_fixed is not None:
            st.pc = float(self.pc_fixed)
        if self.cap == "hemisphere":
            st.a_cap = HEMISPHERE_AREA
        return st

    # -- evaluation --------------------------------------------------------------------------
    def evaluate(self, state: State, jacobian: bool = True):
        """Residuals (field rows, scalar rows) and, if asked, the blocks A, B, C, D of the Jacobian.

        Field rows per region: K, N, F (k N each) then 3 boundary rows; scalar rows: cap tangency
        (free cap), rim radius, volume (unless P_c is fixed). Columns: region fields, then scalars.
        """
        prob, disc = self.problem, self.disc
        nd, nt = disc.ndof, disc.ntest
        scal = {n: i for i, n in enumerate(self.scalar_names)}
        m = len(scal)
        pc = state.pc if self.pc_fixed is None else float(self.pc_fixed)
        terms = {}
        if "cap" in self.regions:
            terms["cap"] = region_terms(disc, CAP_MAP, state.fields["cap"], 0.0, state.a_cap, 2.0 * (pc + 1.0),
                                        self.mu, self.reference)
        terms["free"] = region_terms(disc, self.free_map, state.fields["free"], state.a_t, prob.rim_area, 2.0 * pc,
                                     self.mu, self.reference)
        min_radius = min(t.min_radius for t in terms.values())

        rf = np.zeros(self.field_size)
        rows, cols, vals = [], [], []
        bmat = np.zeros((self.field_size, m))
        cmat = np.zeros((m, self.field_size))
        dmat = np.zeros((m, m))
        rs = np.zeros(m)
        vd, ud = disc.vdofs, disc.udofs
        nv, nu = vd.shape[0], ud.shape[0]
        row_rep = np.broadcast_to(vd[:, None, :], (nv, nu, disc.elements))
        col_rep = np.broadcast_to(ud[None, :, :], (nv, nu, disc.elements))
        volume = 0.0
        for ireg, name in enumerate(self.regions):
            t = terms[name]
            f = state.fields[name]
            off = ireg * 3 * nd
            rf[off:off + 3 * nt] = t.res.ravel()
            bc = off + 3 * nt
            if name == "cap":
                rf[bc:bc + 3] = (f[0, disc.first], f[1, disc.first], f[0, disc.last] - 1.0)
                bc_cols = (off + disc.first, off + nd + disc.first, off + disc.last)
                a0_col, a1_col = None, scal.get("a_cap")
                dp_dpc = 2.0
            else:
                rf[bc:bc + 3] = (f[0, disc.first] - 1.0, f[1, disc.first] - HALF_PI, f[2, disc.first] - (pc + 1.0))
                bc_cols = (off + disc.first, off + nd + disc.first, off + 2 * nd + disc.first)
                a0_col, a1_col = scal.get("a_t"), None
                dp_dpc = 2.0
                if "pc" in scal:
                    bmat[bc + 2, scal["pc"]] = -1.0
            volume += t.volume
            if jacobian:
                for eq in range(3):
                    for fld in range(3):
                        blk = t.jac[eq][fld]
                        if blk is None:
                            continue
                        rows.append((off + eq * nt + row_rep).ravel())
                        cols.append((off + fld * nd + col_rep).ravel())
                        vals.append(blk.ravel())
                # exact end terms of (F): d/d(vertex value) of F(right) psi(1) - F(left) psi(0)
                pl, pr = disc.psi_ends[:, 0], disc.psi_ends[:, 1]
                for side, sign, ends in ((1, 1.0, pr), (0, -1.0, pl)):
                    vert = ud[side]
                    for fld in range(3):
                        rows.append((off + 2 * nt + vd).ravel())
                        cols.append(np.broadcast_to(off + fld * nd + vert, vd.shape).ravel())
                        vals.append((sign * ends[:, None] * t.f_ends[side, fld][None, :]).ravel())
                rows.append(np.arange(bc, bc + 3))
                cols.append(np.array(bc_cols))
                vals.append(np.ones(3))
                if a0_col is not None:
                    bmat[off:off + 3 * nt, a0_col] = t.d_a0.ravel()
                if a1_col is not None:
                    bmat[off:off + 3 * nt, a1_col] = t.d_a1.ravel()
                if "pc" in scal:
                    bmat[off:off + 3 * nt, scal["pc"]] = dp_dpc * t.d_p.ravel()

        # scalar equations
        irow = 0
        free_off = (len(self.regions) - 1) * 3 * nd
        if self.cap == "free":
            rs[irow] = state.fields["cap"][1, disc.last] - HALF_PI
            cmat[irow, nd + disc.last] = 1.0
            irow += 1
        rs[irow] = state.fields["free"][0, disc.last] - prob.contact_radius
        cmat[irow, free_off + disc.last] = 1.0
        irow += 1
        if self.pc_fixed is None:
            if self.cap == "free":
                v_cap, a_cap = terms["cap"].volume, state.a_cap
            else:
                v_cap, a_cap = HEMISPHERE_VOLUME, HEMISPHERE_AREA
            v_free = terms["free"].volume
            rs[irow] = v_cap + 0.5 * (state.a_t - a_cap) + v_free - prob.indent_volume - self.volume_target
            if jacobian:
                for ireg, name in enumerate(self.regions):
                    cmat[irow, ireg * 3 * nd:(ireg + 1) * 3 * nd] = terms[name].d_volume.ravel()
                dmat[irow, scal["a_t"]] = 0.5 + terms["free"].d_volume_a0
                if self.cap == "free":
                    dmat[irow, scal["a_cap"]] = -0.5 + terms["cap"].d_volume_a1
        out = {"field": rf, "scalar": rs, "terms": terms, "min_radius": min_radius,
               "volume": volume}
        if jacobian:
            out.update(A=self._assemble(rows, cols, vals), B=bmat, C=cmat, D=dmat)
        return out

    def _assemble(self, rows, cols, vals):
        """CSC matrix of the field block; the pattern (same every call) is sorted once and cached."""
        n = self.field_size
        pattern = getattr(self, "_pattern", None)
        if pattern is None:
            key = np.concatenate(cols).astype(np.int64) * n + np.concatenate(rows)
            unique, inverse = np.unique(key, return_inverse=True)
            indptr = np.searchsorted(unique // n, np.arange(n + 1))
            pattern = self._pattern = (inverse, (unique % n).astype(np.int32), indptr.astype(np.int32), unique.size)
        inverse, indices, indptr, nnz = pattern
        data = np.bincount(inverse, weights=np.concatenate(vals), minlength=nnz)
        return sp.csc_matrix((data, indices, indptr), shape=(n, n))

    def full_jacobian(self, ev) -> np.ndarray:
        """Dense [[A, B], [C, D]] (for tests and diagnostics)."""
        return np.block([[ev["A"].toarray(), ev["B"]], [ev["C"], ev["D"]]])


def _residual_norm(ev) -> float:
    r = max(np.max(np.abs(ev["field"])), np.max(np.abs(ev["scalar"])) if ev["scalar"].size else 0.0)
    return float(r) if np.isfinite(r) else math.inf


def bordered_solve(ev):
    """Newton correction from the bordered system [[A, B], [C, D]] (du, ds) = (R_f, R_s).

    A (the field block) is factorised once (splu); the scalars follow from the small Schur
    complement S = D - C A^-1 B. Raises numpy.linalg.LinAlgError / RuntimeError if singular.
    """
    lu = splu(ev["A"])
    rhs = np.column_stack([ev["field"], ev["B"]])
    sol = lu.solve(rhs)
    x_r, x_b = sol[:, 0], sol[:, 1:]
    if ev["scalar"].size:
        schur = ev["D"] - ev["C"] @ x_b
        ds = scipy.linalg.solve(schur, ev["scalar"] - ev["C"] @ x_r)
        du = x_r - x_b @ ds
    else:
        ds = np.zeros(0)
        du = x_r
    return du, ds


def newton(system: System, state: State, *, tol: float, max_iterations: int, history: list, stage: str,
           backtracking: int = 8):
    """Newton's method with the exact Jacobian (bordered solves) and residual backtracking.

    Converged when the max-norm of the (1/h-scaled) residual is <= tol, or when the Newton step
    has reached round-off (|du| <= 1e-14 (1 + |u|)) with a residual <= 1e3 tol, or at the round-off
    floor: residual <= 1e3 tol, |du| <= 1e-9 (1 + |u|) and a full step gains less than a factor 2
    (a converging Newton step would gain orders of magnitude there; note "round-off floor"). A step is halved
    (up to ``backtracking`` times) until the residual decreases; the run is abandoned when 8
    steps gained less than a factor 2 (stagnation near a fold). Appends one dict
    per iteration to ``history``: stage, iteration, residual (before the step), step (max-norm of
    the correction), damping (step fraction taken). Raises NotConverged.
    """
    state = system.unpack(*system.pack(state), state)   # fixed P_c / hemisphere a_cap into the state
    ev = system.evaluate(state)
    res = _residual_norm(ev)
    for it in range(max_iterations + 1):
        if res <= tol:
            history.append(dict(stage=stage, iteration=it, residual=res, step=0.0, damping=0.0))
            return state, ev, res
        if it == max_iterations or not np.isfinite(res):
            break
        try:
            du, ds = bordered_solve(ev)
        except (RuntimeError, np.linalg.LinAlgError, ValueError) as exc:
            history.append(dict(stage=stage, iteration=it, residual=res, step=math.nan, damping=0.0,
                                note=f"singular Jacobian: {exc}"))
            break
        u, sc = system.pack(state)
        step = float(max(np.max(np.abs(du)), np.max(np.abs(ds)) if ds.size else 0.0))
        if not np.isfinite(step):
            history.append(dict(stage=stage, iteration=it, residual=res, step=step, damping=0.0))
            break
        scale = 1.0 + max(np.max(np.abs(u)), np.max(np.abs(sc)) if sc.size else 0.0)
        if res <= 1e3 * tol and step <= 1e-9 * scale:
            # at the round-off floor (large tensions, many elements: the 1/h-scaled rows carry
            # cancellation errors ~ 1e-16 |terms| N): one full step, accepted if it does not
            # increase the residual -- no backtracking through noise
            trial = system.unpack(u - du, sc - ds, state)
            ev_trial = system.evaluate(trial)
            res_trial = _residual_norm(ev_trial)
            if res_trial >= 0.5 * res:
                best = (trial, ev_trial, res_trial) if res_trial < res else (state, ev, res)
                history.append(dict(stage=stage, iteration=it, residual=res, step=step, damping=1.0,
                                    note="round-off floor"))
                history.append(dict(stage=stage, iteration=it + 1, residual=best[2], step=0.0, damping=0.0))
                return best
            history.append(dict(stage=stage, iteration=it, residual=res, step=step, damping=1.0))
            state, ev, res = trial, ev_trial, res_trial
            continue
        lam = 1.0
        for _ in range(backtracking + 1):
            trial = system.unpack(u - lam * du, sc - lam * ds, state)
            ev_trial = system.evaluate(trial)
            res_trial = _residual_norm(ev_trial)
            if res_trial < res or step * lam <= 1e-14 * scale:
                break
            lam *= 0.5
        history.append(dict(stage=stage, iteration=it, residual=res, step=step, damping=lam))
        if not np.isfinite(res_trial):
            break
        state, ev, res = trial, ev_trial, res_trial
        recent = [h["residual"] for h in history[-8:] if h["stage"] == stage]
        if len(recent) == 8 and res > 0.5 * recent[0]:
            break  # stagnating (no factor 2 in 8 steps): near a fold or out of the basin; fail fast
        if step <= 1e-14 * scale and res <= 1e3 * tol:
            history.append(dict(stage=stage, iteration=it + 1, residual=res, step=0.0, damping=0.0))
            return state, ev, res
    raise NotConverged(
        f"FE Newton did not converge ({stage}): residual {res:.3g} > tol {tol:.3g} after "
        f"{sum(1 for h in history if h['stage'] == stage)} iterations",
        history=[h["residual"] for h in history],
    )


# ---------------------------------------------------------------------------------------------
# initial guesses
# ---------------------------------------------------------------------------------------------
def _hemisphere_fields(disc: Discretization, tension: float) -> np.ndarray:
    """Nodal (r, theta, tau) of the unit hemisphere with a = 2 pi xi^2 (exact)."""
    xi = disc.nodes
    cos_phi = 1.0 - xi * xi
    return np.array([xi * np.sqrt(2.0 - xi * xi), np.arccos(np.clip(cos_phi, -1.0, 1.0)),
                     np.full_like(xi, tension)])


def _interp(x_src, y_src, x_dst):
    order = np.argsort(x_src, kind="stable")
    xs, ys = np.asarray(x_src)[order], np.asarray(y_src)[order]
    keep = np.concatenate([[True], np.diff(xs) > 1e-14 * max(1.0, abs(xs[-1]))])
    xs, ys = xs[keep], ys[keep]
    if xs.size >= 4:
        return CubicSpline(xs, ys, extrapolate=True)(x_dst)
    return np.interp(x_dst, xs, ys)


def state_from_equilibrium(eq: Equilibrium, disc: Discretization, problem: Problem, free_map=None) -> State:
    """Interpolate any method's Equilibrium (profile in a) onto the FE nodes: an initial guess.

    ``free_map``: None (uniform map of the free region) or the :class:`GradedMap` of the system."""
    prof = eq.profile
    pc = float(eq.internal_pressure_ratio)
    a_cap, a_t = float(eq.cap_area), float(eq.wall_exit)
    fields = {}
    cap = prof.select(CAP)
    if cap.a.size >= 2 and a_cap > 0:
        xi_src = np.sqrt(np.clip(cap.a / a_cap, 0.0, 1.0))
        f = np.array([_interp(xi_src, cap.r, disc.nodes), _interp(xi_src, cap.theta, disc.nodes),
                      _interp(xi_src, cap.tau_m, disc.nodes)])
        f[0, disc.first], f[1, disc.first] = 0.0, 0.0
    else:
        f = _hemisphere_fields(disc, pc + 1.0)
        a_cap = HEMISPHERE_AREA
    fields["cap"] = f
    free = prof.select(FREE)
    span = problem.rim_area - a_t
    xi_src = (free.a - a_t) / span
    if isinstance(free_map, GradedMap):
        xi_src = free_map.inverse(xi_src)
    fields["free"] = np.array([_interp(xi_src, free.r, disc.nodes), _interp(xi_src, free.theta, disc.nodes),
                               _interp(xi_src, free.tau_m, disc.nodes)])
    return State(fields, a_cap, a_t, pc)


# ---------------------------------------------------------------------------------------------
# post-processing: s, z at the nodes, the Profile and the Equilibrium
# ---------------------------------------------------------------------------------------------
_GAUSS_X, _GAUSS_W = np.polynomial.legendre.leggauss(8)


def _arc_and_height(disc: Discretization, kind: str, fields, a0, a1):
    """s(xi) and z(xi) at every trial node (arrays over dofs), integrating s_xi and s_xi sin(theta).

    Each element's segment from its left vertex to each of its nodes is integrated with 8-point
    Gauss-Legendre on the element polynomials (error far below the discretisation error).
    """
    elem = disc.trial.elem
    ud = disc.udofs
    loc = fields[:, ud]                                     # (3, nu, N)
    local_nodes = (disc.nodes[ud] - disc.nodes[ud[0]][None, :]) / disc.h   # (nu, N), in [0, 1]
    targets = local_nodes[:, 0]                             # same for every element (uniform mesh)
    ds_local = np.zeros((ud.shape[0], disc.elements))
    dz_local = np.zeros((ud.shape[0], disc.elements))
    x0 = disc.nodes[ud[0]]
    for j, t_end in enumerate(targets):
        if t_end <= 0.0:
            continue
        t = 0.5 * t_end * (_GAUSS_X + 1.0)
        wts = 0.5 * t_end * _GAUSS_W * disc.h
        basis_vals = np.array([elem.lbasis(t[None, :], i)[0] for i in range(ud.shape[0])])   # (nu, ng)
        vals = np.einsum("fie,ig->feg", loc, basis_vals)
        r, th = vals[0], vals[1]
        xi = x0[:, None] + disc.h * t[None, :]
        _, ax, _, _ = material_map(kind, xi, a0, a1)
        sx = ax / (TWO_PI * r)
        ds_local[j] = np.sum(wts * sx, axis=1)
        dz_local[j] = np.sum(wts * sx * np.sin(th), axis=1)
    # cumulative along elements: value at each element's left vertex
    right = [j for j, t in enumerate(targets) if t == 1.0][0]
    s_left = np.concatenate([[0.0], np.cumsum(ds_local[right])[:-1]])
    z_left = np.concatenate([[0.0], np.cumsum(dz_local[right])[:-1]])
    s_nodes = np.zeros(disc.ndof)
    z_nodes = np.zeros(disc.ndof)
    for j in range(ud.shape[0]):
        s_nodes[ud[j]] = s_left + ds_local[j]
        z_nodes[ud[j]] = z_left + dz_local[j]
    return s_nodes, z_nodes


def _stretch(reference, a, r):
    """lambda_phi = r / r0(a), with the limit 1 at a pole (r ~ r0 ~ sqrt(a / pi))."""
    r0 = reference.radius(a)
    out = np.ones_like(r)
    ok = r0 > 1e-12
    out[ok] = r[ok] / r0[ok]
    return out


def _region_profile(problem, mu, code, a, s, z, r, theta, tau):
    lam = _stretch(problem.reference, a, r)
    d, _ = shear_difference_sq(lam * lam, mu)
    return Profile(a=a, s=s, r=r, z=z, theta=theta, tau_m=tau, tau_phi=tau - d, lambda_m=1.0 / lam,
                   lambda_phi=lam, region=np.full(a.shape, code))


def build_equilibrium(system: System, state: State, ev, info: dict, cylinder_points: int = 9) -> Equilibrium:
    """Equilibrium (scalars + Profile of cap, cylinder, free region at the FE nodes) from a solution."""
    prob, disc, mu = system.problem, system.disc, system.mu
    order = disc.node_order
    pc = state.pc
    parts = []
    if system.cap == "free":
        f = state.fields["cap"]
        s_c, z_c = _arc_and_height(disc, CAP_MAP, f, 0.0, state.a_cap)
        a_c = material_map(CAP_MAP, disc.nodes, 0.0, state.a_cap)[0]
        parts.append(_region_profile(prob, mu, CAP, a_c[order], s_c[order], z_c[order], f[0][order],
                                     f[1][order], f[2][order]))
        cap_volume = ev["terms"]["cap"].volume
        cap_length, cap_arc = float(z_c[disc.last]), float(s_c[disc.last])
        a_cap = state.a_cap
    else:
        n_cap = 2 * disc.order * disc.elements + 1
        phi = np.linspace(0.0, HALF_PI, n_cap)
        a_c = TWO_PI * (1.0 - np.cos(phi))
        parts.append(_region_profile(prob, mu, CAP, a_c, phi, 1.0 - np.cos(phi), np.sin(phi), phi,
                                     np.full_like(phi, pc + 1.0)))
        cap_volume, cap_length, cap_arc, a_cap = HEMISPHERE_VOLUME, 1.0, HALF_PI, HEMISPHERE_AREA
    lcyl = (state.a_t - a_cap) / TWO_PI
    if lcyl > 0:
        a_y = np.linspace(a_cap, state.a_t, max(2, cylinder_points))
        dz = (a_y - a_cap) / TWO_PI
        ones = np.ones_like(a_y)
        parts.append(_region_profile(prob, mu, CYLINDER, a_y, cap_arc + dz, cap_length + dz, ones,
                                     np.full_like(a_y, HALF_PI), np.full_like(a_y, pc + 1.0)))
    f = state.fields["free"]
    s_f, z_f = _arc_and_height(disc, system.free_map, f, state.a_t, prob.rim_area)
    a_f = material_map(system.free_map, disc.nodes, state.a_t, prob.rim_area)[0]
    z0, s0 = cap_length + max(lcyl, 0.0), cap_arc + max(lcyl, 0.0)
    parts.append(_region_profile(prob, mu, FREE, a_f[order], s0 + s_f[order], z0 + z_f[order], f[0][order],
                                 f[1][order], f[2][order]))
    return Equilibrium(
        problem=prob, method="fe", internal_pressure_ratio=float(pc), cap_area=float(a_cap),
        cap_volume=float(cap_volume), cap_length=cap_length, free_area=float(prob.rim_area - state.a_t),
        free_volume=float(ev["terms"]["free"].volume), free_length=float(z_f[disc.last]),
        free_reach=float(np.max(z_f)), rim_angle=float(f[1, disc.last]), rim_tension=float(f[2, disc.last]),
        profile=Profile.concatenate(parts), info=info,
    )


# ---------------------------------------------------------------------------------------------
# driver: direct Newton, continuation in mu and in P_c
# ---------------------------------------------------------------------------------------------
def _continue(system: System, state: State, set_parameter, *, tol, max_iterations, history, describe,
              first_step=0.25, min_step=1.0 / 256, max_step=1.0):
    """Follow the solution along a path t in [0, 1] (state valid at t = 0) with adaptive steps.

    ``set_parameter(system, t)`` puts the path point into the system, ``describe(t)`` names it in
    the history. Each step starts Newton from a secant predictor (linear extrapolation of the last
    two converged points); a failed step is halved, a converged one lets the next step double (up
    to ``max_step``). Raises NotConverged when the step falls below ``min_step``.
    """
    t, dt = 0.0, first_step
    prev = None  # (t, u, sc) of the previous converged point
    prev_lcyl = None
    set_parameter(system, 0.0)
    path_mu, path_pc = [system.mu], [state.pc]     # the path so far (for the P_c -> -1 end)
    ev = None
    while t < 1.0:
        t_next = min(1.0, t + dt)
        set_parameter(system, t_next)
        guess = state
        if prev is not None:
            u1, s1 = system.pack(state)
            factor = (t_next - t) / (t - prev[0])
            guess = system.unpack(u1 + factor * (u1 - prev[1]), s1 + factor * (s1 - prev[2]), state)
            if system.pc_fixed is None and guess.pc < state.pc and 1.0 + guess.pc < 0.5 * (1.0 + state.pc):
                # a secant towards P_c <= -1 (tension in the pipette < 0, where Newton cannot
                # converge): shorten the predictor to halve 1 + P_c at most
                factor *= 0.5 * (1.0 + state.pc) / (state.pc - guess.pc)
                guess = system.unpack(u1 + factor * (u1 - prev[1]), s1 + factor * (s1 - prev[2]), state)
        try:
            new_state, ev, _ = newton(system, guess, tol=tol, max_iterations=max_iterations, history=history,
                                      stage=describe(t_next))
        except NotConverged as exc:
            dt *= 0.5
            if dt < min_step:
                _raise_if_seal_lost(system, state, t, t_next, prev, prev_lcyl, describe)
                _raise_if_tension_vanishes(system, path_mu, path_pc, describe(t), final=False, next_mu=system.mu)
                raise NotConverged(
                    f"FE continuation stalled at {describe(t)} (P_c = {state.pc:.6g}; next step to "
                    f"{describe(t_next)} failed: {exc})", history=exc.history) from None
            continue
        prev = (t, *system.pack(state))
        prev_lcyl = _cylinder_length(state)
        state, t = new_state, t_next
        path_mu.append(system.mu)
        path_pc.append(state.pc)
        if system.pc_fixed is None and state.pc <= -1.0:
            _raise_if_tension_vanishes(system, path_mu, path_pc, describe(t), final=True)
        dt = min(2.0 * dt, max_step)
    return state, ev


def _raise_if_tension_vanishes(system: System, path_mu, path_pc, where: str, final: bool, next_mu=None) -> None:
    """The hard end of the model (physics.md): along a volume-constrained continuation in mu, P_c
    decreasing to -1 means the meridional tension in the pipette, (P_c + 1) Pp Rp / 2, vanishes;
    no equilibrium exists beyond. Raised when a step reaches P_c <= -1 (``final``), or when the
    continuation stalls with P_c decreasing and either 1 + P_c < 0.05 or the extrapolation reaching
    -1 before the failed step's ``next_mu``.

    The end mu* is extrapolated from the last two points assuming 1 + P_c ~ c (mu* - mu)^2 (the
    approach observed on the red cell: sqrt(1 + P_c) is linear in mu there, and mu* agrees to ~1e-2
    between continuations that stop at different distances from it)."""
    if system.pc_fixed is not None or not path_pc:
        return
    pc = path_pc[-1]
    decreasing = len(path_pc) >= 2 and path_pc[-1] < path_pc[-2]
    mu_star = path_mu[-1]
    if decreasing:
        q0, q1 = math.sqrt(max(1.0 + path_pc[-2], 0.0)), math.sqrt(max(1.0 + pc, 0.0))
        mu_star = path_mu[-1] + q1 * (path_mu[-1] - path_mu[-2]) / (q0 - q1)
    if not final:
        if not decreasing:
            return
        ahead = next_mu is not None and (next_mu - mu_star) * (next_mu - path_mu[-1]) >= 0
        if not (1.0 + pc < 0.05 or ahead):
            return
    prob = system.problem
    scale = getattr(prob, "tension_scale_mN_per_m", None)
    dim = f" (shear modulus ~ {mu_star * scale:.3g} mN/m)" if scale else ""
    raise InfeasibleGeometry(
        f"no equilibrium: the tension in the pipette vanishes (Pc/Pp -> -1, reached {pc:.4g} at {where}) at "
        f"mu ~ {mu_star:.4g}{dim}, before the target mu = {prob.mu:.4g}: following the equilibrium from the "
        f"fluid solution, the family ends there")


def _cylinder_length(state: State) -> float:
    return (state.a_t - state.a_cap) / TWO_PI


def _raise_if_seal_lost(system: System, state: State, t, t_next, prev, prev_lcyl, describe) -> None:
    """A continuation that stalls while the cylinder shrinks to nothing has met the end of the
    sealed family (Lcyl = 0): beyond it the capsule cannot seal in the pipette. Say so, as
    InfeasibleGeometry, instead of a bare convergence failure."""
    lcyl = _cylinder_length(state)
    predicted = lcyl
    if prev is not None and prev_lcyl is not None and t > prev[0]:
        predicted = lcyl + (lcyl - prev_lcyl) * (t_next - t) / (t - prev[0])
    if predicted < 0 or lcyl < 1e-2:
        rp = system.problem.pipette_radius_um
        raise InfeasibleGeometry(
            f"no equilibrium: the capsule cannot seal in the pipette: following the equilibrium from the fluid "
            f"solution, the cylinder on the pipette wall shrinks to zero length (Lcyl = {lcyl * rp:.3g} um at "
            f"{describe(t)}) before the target is reached (contact diameter "
            f"{2 * system.problem.contact_radius * rp:.4g} um)")


def _check_feasible(problem: Problem, state: State, ev) -> None:
    lcyl = (state.a_t - state.a_cap) / TWO_PI
    if lcyl < 0:
        rp = problem.pipette_radius_um
        raise InfeasibleGeometry(
            f"no equilibrium: the capsule cannot seal in the pipette (cylinder length Lcyl = {lcyl * rp:.4g} um < 0 "
            f"at contact diameter {2 * problem.contact_radius * rp:.4g} um)")
    if state.pc <= -1.0:
        raise InfeasibleGeometry(
            f"no equilibrium: internal pressure Pc/Pp = {state.pc:.6g} <= -1 (tension in the pipette vanishes)")


def _solve_from(problem: Problem, system: System, start: State, start_mu: float, *, tol, max_iterations,
                history, direct: bool = True):
    """Solve at problem.mu (and P_c = 0 if pressure-less) from ``start``, an equilibrium at ``start_mu``.

    Volume-constrained: direct Newton at the target mu (if ``direct``), else continuation in mu
    from start_mu. With several fluid starts ``direct`` is off: a direct jump can land on another
    start's branch, continuation follows each branch.

    Pressure-less, paths tried in turn (each can meet a fold of its own):
    1. direct Newton with P_c = 0 at the target mu;
    2. (mu, P_c) = (start_mu + t (mu - start_mu), (1 - t) P_c0), the volume free all along;
    3. the volume-constrained solution at the target mu (as above), then P_c -> 0 at fixed mu.
    """
    target_mu = float(problem.mu)
    stage_iterations = max(6, min(max_iterations, 12))
    system.mu, system.pc_fixed = target_mu, None
    if not problem.pressureless:
        return _reach_mu(system, start, start_mu, target_mu, tol=tol, max_iterations=max_iterations,
                         stage_iterations=stage_iterations, history=history, direct=direct)
    pc0 = start.pc
    system.pc_fixed = 0.0
    try:
        state, ev, _ = newton(system, start, tol=tol, max_iterations=max_iterations, history=history,
                              stage=f"mu={target_mu:.6g}, pc=0")
        if _cylinder_length(state) >= 0:
            return state, ev
        # an unsealed equilibrium (another family): follow the start's family instead
    except NotConverged:
        pass
    errors = []
    # path 2: the start's family, volume-constrained up to the target mu, then along the volume
    # at that mu until P_c = 0 (or the family turns back before: a minimum of P_c > 0)
    try:
        system.pc_fixed = None
        system.volume_target = _total_volume(system, start)
        state, ev = _reach_mu(system, start, start_mu, target_mu, tol=tol, max_iterations=max_iterations,
                              stage_iterations=stage_iterations, history=history, direct=direct)
        return _pressureless_along_volume(system, state, tol=tol, max_iterations=stage_iterations, history=history)
    except (NotConverged, InfeasibleGeometry) as exc:
        errors.append(exc)
    # path 3: the start at its own P_c with the volume free, then (mu, P_c) together
    try:
        system.mu, system.pc_fixed = start_mu, pc0
        state, _, _ = newton(system, start, tol=tol, max_iterations=max_iterations, history=history,
                             stage=f"mu={start_mu:.6g}, pc={pc0:.6g}")

        def set_point(sys_, t):
            sys_.mu, sys_.pc_fixed = start_mu + t * (target_mu - start_mu), (1.0 - t) * pc0

        return _continue(system, state, set_point, tol=tol, max_iterations=stage_iterations, history=history,
                         describe=lambda t: f"mu={start_mu + t * (target_mu - start_mu):.6g}, pc={(1 - t) * pc0:.6g}")
    except (NotConverged, InfeasibleGeometry) as exc:
        errors.append(exc)
    infeasible = [e for e in errors if isinstance(e, InfeasibleGeometry)]
    if infeasible:
        raise infeasible[0]
    raise NotConverged("no pressure-less equilibrium reached (both continuation paths failed): "
                       + "; ".join(str(e) for e in errors), history=[h["residual"] for h in history])


def _raise_if_volume_fold(points, v_failed, mu, rp) -> None:
    """The walk along V stalled: if the last three points show V turning back as a function of the
    cylinder length (V = V* + k (Lcyl - L*)^2, the vertex between the last point and the failed
    step), the family has a fold in V there with P_c > 0: report it as InfeasibleGeometry."""
    if len(points) < 3:
        return
    vs = np.array([p[0] for p in points[-3:]])
    ys = np.array([_cylinder_length(p[2]) for p in points[-3:]])
    pcs = np.array([p[1] for p in points[-3:]])
    if np.any(np.diff(ys) == 0):
        return
    k2, k1, _ = np.polyfit(ys, vs, 2)
    if k2 == 0:
        return
    y_star = -k1 / (2 * k2)
    v_star = float(np.polyval([k2, k1, _], y_star))
    ahead = (y_star - ys[-1]) * (ys[-1] - ys[-2]) > 0        # the vertex lies ahead on the path
    between = (v_star - vs[-1]) * (v_failed - v_star) >= 0    # ... before the failed volume
    if ahead and between and pcs[-1] > 0:
        pc_star = float(np.polyval(np.polyfit(ys, pcs, 2), y_star))
        raise InfeasibleGeometry(
            f"no equilibrium: the pressure-less family from the fluid solution turns back before mu = {mu:.4g}: "
            f"at this mu the family has a fold in the volume (V* ~ {v_star * rp**3:.4g} um^3, P_c/Pp ~ "
            f"{pc_star:.3g} > 0, Lcyl ~ {y_star * rp:.3g} um), so Pc = 0 is not reached (more shear is needed)")


def _pressureless_along_volume(system: System, state: State, *, tol, max_iterations, history, max_steps: int = 30):
    """From a volume-constrained equilibrium at the target mu, walk along the family in the
    volume V (P_c the multiplier, regular through a minimum of P_c) to P_c = 0 with secant steps
    V <- V - P_c / (dP_c/dV) (each limited to 5 % of V), then polish with P_c = 0 fixed.

    A sign change of dP_c/dV while P_c > 0 is a minimum of P_c along the family (the pressure-less
    family turns back before this mu: physics.md, the pressure-less bound needs enough shear):
    InfeasibleGeometry. The seal-loss check of the mu-continuation applies along V too."""
    mu = system.mu
    rp = system.problem.pipette_radius_um
    v0 = system.volume_target
    points = [(v0, state.pc, state)]
    dv = -0.01 * v0 if state.pc > 0 else 0.01 * v0
    slope_prev = None
    for _ in range(max_steps):
        v, pc, st = points[-1]
        if abs(pc) <= 1e-9:
            break
        if len(points) >= 2:
            (v_a, pc_a, _), (v_b, pc_b, _) = points[-2], points[-1]
            slope = (pc_b - pc_a) / (v_b - v_a)
            if slope_prev is not None and slope * slope_prev <= 0 and pc > 0:
                raise InfeasibleGeometry(
                    f"no equilibrium: the pressure-less family from the fluid solution turns back before "
                    f"mu = {mu:.4g}: at this mu, P_c along the family (volume varied) has a minimum "
                    f"P_c/Pp ~ {min(p for _, p, _ in points):.3g} > 0 near V = {v * rp**3:.4g} um^3, so Pc = 0 "
                    f"is not reached (more shear is needed)")
            slope_prev = slope
            dv = -pc / slope if slope != 0 else dv
        dv = float(np.clip(dv, -0.05 * v0, 0.05 * v0))
        guess = st
        if len(points) >= 2:   # secant predictor in V
            u_a, s_a = system.pack(points[-2][2])
            u_b, s_b = system.pack(st)
            f = dv / (v - points[-2][0])
            guess = system.unpack(u_b + f * (u_b - u_a), s_b + f * (s_b - s_a), st)
        dv_first = dv
        for _attempt in range(4):
            system.volume_target = v + dv
            try:
                new, _, _ = newton(system, guess, tol=tol, max_iterations=max_iterations, history=history,
                                   stage=f"mu={mu:.6g}, V={(v + dv) * rp**3:.6g} um^3")
                break
            except NotConverged:
                dv *= 0.5
                guess = st
        else:
            _raise_if_volume_fold(points, v + dv_first, mu, rp)
            raise NotConverged(f"FE: the walk along the volume to P_c = 0 stalled at mu = {mu:.4g}, "
                               f"P_c = {pc:.4g}", history=[h["residual"] for h in history])
        if _cylinder_length(new) < 0:
            raise InfeasibleGeometry(
                f"no equilibrium: the pressure-less family from the fluid solution loses its seal at mu = {mu:.4g} "
                f"(the cylinder on the pipette wall shrinks to zero at P_c/Pp ~ {new.pc:.3g} > 0, V = "
                f"{(v + dv) * rp**3:.4g} um^3)")
        points.append((v + dv, new.pc, new))
    system.pc_fixed = 0.0
    return newton(system, points[-1][2], tol=tol, max_iterations=max_iterations, history=history,
                  stage=f"mu={mu:.6g}, pc=0")[:2]


def _total_volume(system: System, state: State) -> float:
    """Enclosed volume of a state (cap + cylinder + free region - indent), same quadrature."""
    saved, system.pc_fixed = system.pc_fixed, state.pc
    ev = system.evaluate(state, jacobian=False)
    system.pc_fixed = saved
    a_cap = state.a_cap if system.cap == "free" else HEMISPHERE_AREA
    v_cap = 0.0 if system.cap == "free" else HEMISPHERE_VOLUME
    return v_cap + ev["volume"] + 0.5 * (state.a_t - a_cap) - system.problem.indent_volume


def _reach_mu(system: System, start: State, start_mu: float, target_mu: float, *, tol, max_iterations,
              stage_iterations, history, direct):
    """Volume-constrained (or fixed-P_c, as the system is set) solution at target_mu from start.

    The reported equilibrium is the one *continued* from ``start`` (physics.md: the family from the
    fluid solution). A Newton jump straight to target_mu from start can land on another family
    (e.g. contact diameter ~ 2 Rp at mu = 0.48: P_c = 1.51 instead of the continued 0.78), so with
    ``direct`` the path is followed cheaply on a coarse mesh (:func:`_coarse_continuation`) and its
    end state, interpolated, starts the Newton solve on ``system``'s mesh; the result is accepted if
    it agrees with the coarse end within the coarse mesh's error (:func:`_same_family`). Otherwise
    (or when the coarse path fails) the path is followed on ``system``'s mesh itself.
    """
    pc_fixed = system.pc_fixed
    system.mu = target_mu
    if target_mu == start_mu:
        try:
            return newton(system, start, tol=tol, max_iterations=max_iterations, history=history,
                          stage=f"mu={target_mu:.6g}")[:2]
        except NotConverged:
            pass
    elif direct and system.disc.elements > COARSE_ELEMENTS:
        coarse = _coarse_continuation(system, start, start_mu, target_mu, tol=tol,
                                      stage_iterations=stage_iterations, history=history)
        system.mu, system.pc_fixed = target_mu, pc_fixed
        if coarse is not None:
            coarse_system, coarse_state = coarse
            guess = _transfer(coarse_system, coarse_state, system)
            try:
                state, ev, _ = newton(system, guess, tol=tol, max_iterations=max_iterations, history=history,
                                      stage=f"mu={target_mu:.6g}")
                if _same_family(state, coarse_state, system.problem):
                    return state, ev
                history[-1]["note"] = "left the coarse continuation's family: continuing on this mesh"
            except NotConverged:
                pass
    system.mu = start_mu
    state, _, _ = newton(system, start, tol=tol, max_iterations=max_iterations, history=history,
                         stage=f"mu={start_mu:.6g}")

    def set_mu(sys_, t):
        sys_.mu, sys_.pc_fixed = start_mu + t * (target_mu - start_mu), pc_fixed

    # steps in mu no coarser than 1/256 of the path nor than 0.02 absolute: on long paths (strong
    # shear, mu = 40 and more) the family can end (P_c -> -1 near mu ~ 3 on the red cell) and
    # is followed to its end with fine steps
    min_step = min(1.0 / 256, 0.02 / max(abs(target_mu - start_mu), 1e-300))
    return _continue(system, state, set_mu, tol=tol, max_iterations=stage_iterations, history=history,
                     describe=lambda t: f"mu={start_mu + t * (target_mu - start_mu):.6g}", min_step=min_step)


# the coarse mesh of the family-following continuation (P2, elements per region) and its largest
# step in mu (absolute): small enough that the secant predictor stays on the family
COARSE_ELEMENTS = 8
COARSE_MAX_DMU = 0.125
# relative agreement of a fine solution with the coarse continuation's end (the coarse P2/8 error
# is ~1e-4 on the red cell; distinct families differ by O(0.1 - 1))
FAMILY_RTOL = 1e-2


def _coarse_continuation(system: System, start: State, start_mu: float, target_mu: float, *, tol,
                         stage_iterations, history):
    """Continue ``start`` (valid at start_mu) to target_mu on the P2 mesh of COARSE_ELEMENTS
    elements (same maps, P_c mode and volume target as ``system``), steps <= COARSE_MAX_DMU.

    Returns (coarse_system, coarse_state) or None when the coarse path fails (NotConverged or
    InfeasibleGeometry: on so coarse a mesh neither is a verdict; the caller continues on its own
    mesh). Costs a few ms (each Newton iteration on 2 x 51 unknowns is ~0.1 ms)."""
    coarse = _clone_system(system, discretization(2, COARSE_ELEMENTS))
    coarse.pc_fixed = system.pc_fixed
    pc_fixed = system.pc_fixed
    span = target_mu - start_mu
    first = min(0.25, COARSE_MAX_DMU / abs(span))
    try:
        coarse.mu = start_mu
        state, _, _ = newton(coarse, _transfer(system, start, coarse), tol=max(tol, 1e-10),
                             max_iterations=stage_iterations, history=history,
                             stage=f"coarse P2/{COARSE_ELEMENTS}, mu={start_mu:.6g}")

        def set_mu(sys_, t):
            sys_.mu, sys_.pc_fixed = start_mu + t * span, pc_fixed

        state = _continue(coarse, state, set_mu, tol=max(tol, 1e-10), max_iterations=stage_iterations,
                          history=history, describe=lambda t: f"coarse P2/{COARSE_ELEMENTS}, mu={start_mu + t * span:.6g}",
                          first_step=first, min_step=first / 16, max_step=first)[0]
    except (NotConverged, InfeasibleGeometry):
        return None
    return coarse, state


def _same_family(state: State, coarse_state: State, problem: Problem) -> bool:
    """Does the fine solution ``state`` continue the coarse one (P_c, a_cap, a_t within FAMILY_RTOL)?"""
    scale = max(float(problem.area), 1.0)
    return (abs(state.pc - coarse_state.pc) <= FAMILY_RTOL * (1.0 + abs(coarse_state.pc))
            and abs(state.a_t - coarse_state.a_t) <= FAMILY_RTOL * scale
            and abs(state.a_cap - coarse_state.a_cap) <= FAMILY_RTOL * scale)


def _fluid_starts(problem: Problem) -> list[Equilibrium]:
    """Fluid equilibria to start from (cmc). Pressure-less problems ignore the volume, so when the
    scene's volume has no fluid equilibrium the middle of the first feasible volume range is used."""
    try:
        return cmc.solve(problem)
    except InfeasibleGeometry:
        if not problem.pressureless:
            raise
        ranges = cmc.feasible_volume_ranges(problem)
        if not ranges:
            raise
        _, v_lo, v_hi = ranges[0]
        return cmc.solve(replace(problem, volume=0.5 * (v_lo + v_hi), pressureless=False))


MESH_MODES = ("auto", "uniform", "graded")
MAX_ELEMENTS = 4096
# the scalars the error estimate covers, and the floor of each relative error's scale (P_c can
# pass through 0 on a family; it is exactly 0 for the pressure-less variant)
ESTIMATED_QUANTITIES = {
    "internal_pressure_ratio": (lambda e: e.internal_pressure_ratio, 1e-3),
    "length": (lambda e: e.length, 1e-12),
    "contact_angle": (lambda e: e.contact_angle, 1e-12),
    "rim_tension": (lambda e: e.rim_tension, 1e-12),
}


def _quantities(eq: Equilibrium) -> dict:
    return {name: float(get(eq)) for name, (get, _) in ESTIMATED_QUANTITIES.items()}


def richardson_estimate(fine: dict, coarse: dict, ratio: float, order: int) -> dict:
    """Relative error estimate of each quantity of the finer solution from two meshes.

    The scalars converge at O(h^(2k)) (k = ``order``), so Q_coarse - Q_fine ~ (ratio^(2k) - 1) e_fine
    with ``ratio`` = N_fine / N_coarse: e_fine ~ |Q_fine - Q_coarse| / (ratio^(2k) - 1), divided by
    max(|Q_fine|, floor) (floors in ESTIMATED_QUANTITIES).
    """
    denom = ratio ** (2 * order) - 1.0
    out = {}
    for name, (_, floor) in ESTIMATED_QUANTITIES.items():
        out[name] = abs(fine[name] - coarse[name]) / denom / max(abs(fine[name]), floor)
    return out


def _transfer(system: System, state: State, new_system: System) -> State:
    """The state of ``system`` interpolated onto the nodes of ``new_system`` (same maps): exact
    injection when the new nodes are a subset (coarser mesh), cubic splines otherwise."""
    src, dst = system.disc, new_system.disc
    xs = src.nodes[src.node_order]
    pos = np.clip(np.searchsorted(xs, dst.nodes - 1e-12), 0, xs.size - 1)
    exact = np.all(np.abs(xs[pos] - dst.nodes) <= 1e-12)
    fields = {}
    for name, f in state.fields.items():
        if exact:
            fields[name] = f[:, src.node_order[pos]].copy()
        else:
            fields[name] = np.array([np.interp(dst.nodes, xs, row[src.node_order]) if src.order == 1
                                     else CubicSpline(xs, row[src.node_order])(dst.nodes) for row in f])
    return State(fields, state.a_cap, state.a_t, state.pc)


def _clone_system(system: System, disc: Discretization) -> System:
    new = System(system.problem, disc, system.cap, system.mu, pc_fixed=system.pc_fixed, free_map=system.free_map)
    new.volume_target = system.volume_target
    return new


def _resolve(system: System, state: State, disc: Discretization, *, tol, history, label):
    """Solve ``system``'s problem (same mu, P_c mode, maps) on ``disc`` from ``state``'s interpolant."""
    new = _clone_system(system, disc)
    guess = _transfer(system, state, new)
    new_state, ev, _ = newton(new, guess, tol=tol, max_iterations=15, history=history, stage=label)
    return new, new_state, ev


def _estimate_and_refine(system: System, state: State, ev, *, tol, accuracy, max_elements, history):
    """A posteriori error estimate of the solution (Richardson from the mesh with half the elements,
    or from the previous mesh when refining) and automatic refinement until it is <= ``accuracy``.

    Returns (system, state, ev, report, equilibrium) with report = {"error_estimate", "error_estimates",
    "refinements", "warnings"}. ``accuracy`` None: estimate only, no refinement.
    """
    order = system.disc.order
    warnings: list = []
    refinements = [system.disc.elements]
    fine_eq = build_equilibrium(system, state, ev, {})
    fine_q = _quantities(fine_eq)
    estimates = None
    n = system.disc.elements
    if n >= 2 and n % 2 == 0:
        try:
            half_system, half_state, half_ev = _resolve(system, state, discretization(order, n // 2), tol=tol,
                                                        history=history, label=f"error estimate, {n // 2} elements")
            coarse_q = _quantities(build_equilibrium(half_system, half_state, half_ev, {}))
            estimates = richardson_estimate(fine_q, coarse_q, 2.0, order)
        except NotConverged:
            estimates = None   # the coarse mesh is too coarse to solve: refine (below) to estimate
    while True:
        estimate = max(estimates.values()) if estimates is not None else math.inf
        if accuracy is None or estimate <= accuracy:
            break
        if 2 * n > max_elements:
            break
        # predicted number of elements for the target (error ~ N^-2k), a power-of-two multiple
        factor = 2
        if math.isfinite(estimate) and estimate > 0:
            need = (1.5 * estimate / accuracy) ** (1.0 / (2 * order))
            while factor < need and 2 * factor * n <= max_elements:
                factor *= 2
        try:
            new_system, new_state, new_ev = _resolve(system, state, discretization(order, factor * n), tol=tol,
                                                     history=history, label=f"refinement, {factor * n} elements")
        except NotConverged:
            warnings.append(f"FE mesh refinement to {factor * n} elements failed to converge; the error estimate "
                            f"is of the {n}-element solution")
            break
        new_eq = build_equilibrium(new_system, new_state, new_ev, {})
        new_q = _quantities(new_eq)
        estimates = richardson_estimate(new_q, fine_q, float(factor), order)
        system, state, ev, fine_q, fine_eq, n = new_system, new_state, new_ev, new_q, new_eq, factor * n
        refinements.append(n)
    estimate = max(estimates.values()) if estimates is not None else math.inf
    if accuracy is not None and estimate > accuracy:
        if math.isfinite(estimate):
            warnings.append(f"FE discretisation error estimate {estimate:.2g} (relative, on P_c, L, theta_c, tau_c) "
                            f"exceeds the target accuracy {accuracy:.2g} at {n} elements per region (cap "
                            f"{max_elements}): the result is less accurate than requested")
        else:
            warnings.append(f"FE discretisation error could not be estimated at {n} elements per region "
                            f"(the comparison mesh did not converge); accuracy target {accuracy:.2g} not verified")
    report = {"error_estimate": float(estimate) if math.isfinite(estimate) else None,
              "error_estimates": estimates, "refinements": refinements, "warnings": warnings}
    return system, state, ev, report, fine_eq


def solve(problem: Problem, *, order: int = 2, elements: int = 64, cap: str = "free", tol: float = 1e-11,
          max_iterations: int = 50, initial=None, accuracy: float | None = 1e-6, max_elements: int = MAX_ELEMENTS,
          mesh: str = "auto") -> list[Equilibrium]:
    """Equilibria of ``problem`` with shear by finite elements (method "fe").

    Parameters
    ----------
    problem : Problem
        Dimensionless problem; ``problem.mu >= 0``, ``problem.reference`` gives r0(a),
        ``problem.pressureless`` selects P_c = 0 with the volume free (needs mu > 0).
    order : {1, 2}
        Lagrange order of the trial space (``ElementLineP1``, ``ElementLineP2``).
    elements : int
        Elements per region (the cap and the free region each get ``elements`` cells) of the first
        solve; more when ``accuracy`` asks for refinement.
    cap : {"free", "hemisphere"}
        "free": the cap in the pipette is solved as a free membrane; "hemisphere": the seed's
        simplification (unit hemisphere, a_cap = 2 pi).
    tol : float
        Newton tolerance on the max-norm of the residual (weak rows scaled by 1/h, so the residual
        is pointwise-sized and dimensionless). It bounds the algebraic error only; the
        discretisation error is O(h^(2k)) in the scalars (see the module docstring).
    max_iterations : int
        Newton iterations allowed per stage (continuation stages get min(max_iterations, 12)).
    initial : Equilibrium or list of Equilibrium, optional
        Start(s) for Newton (any method's result, e.g. a neighbouring scene's). Default: every
        fluid equilibrium of :func:`femcapsule.cmc.solve`, continued in mu.
    accuracy : float or None
        Target relative discretisation error of P_c, L, theta_c and the rim tension (default 1e-6).
        Every result carries an a posteriori estimate (Richardson extrapolation from the solution on
        half the elements: e ~ |Q_N - Q_{N/2}| / (2^(2k) - 1)); above ``accuracy`` the mesh is refined
        (by powers of two, predicted from the O(h^(2k)) rate) up to ``max_elements``, then a warning
        is added to ``info["warnings"]``. None: fixed mesh (the estimate is still reported).
    max_elements : int
        Cap on the elements per region of the refinement (default 4096).
    mesh : {"auto", "uniform", "graded"}
        Map of the free region's material coordinate onto its element mesh: "uniform" (equal area
        per element), "graded" (:class:`GradedMap` built from the start: nodes clustered where r is
        small), "auto" (graded when the start's radius varies by more than a factor 3 along the free
        region, e.g. thin necks; uniform otherwise).

    Returns
    -------
    list of Equilibrium
        Every start that converged, ordered by free area (primary first), each with
        info = {iterations, residual, elements, order, dofs, cap_model, history, branch, mesh,
        grading_ratio, error_estimate, error_estimates, accuracy, refinements, warnings};
        ``history`` is a list of dicts (stage, iteration, residual, step, damping);
        ``error_estimate`` is the max relative estimate (None if it could not be formed);
        ``warnings`` is a list of strings (accuracy not reached), empty when all is well.

    Raises
    ------
    InfeasibleGeometry
        No fluid start exists (from cmc), the converged shape has Lcyl < 0 (cannot seal), or
        P_c <= -1 (also when a continuation in mu approaches P_c = -1: the tension in the pipette
        vanishes); a pressure-less family that turns back (fold) before the target mu; a
        pressure-less problem with mu = 0.
    NotConverged
        Newton (with continuation) failed from every start; ``history`` holds the residuals.
    ValueError
        Invalid ``order``, ``elements``, ``cap``, ``mesh`` or ``accuracy``.
    """
    if cap not in CAP_MODELS:
        raise ValueError(f"cap must be one of {CAP_MODELS}, got {cap!r}")
    if mesh not in MESH_MODES:
        raise ValueError(f"mesh must be one of {MESH_MODES}, got {mesh!r}")
    if accuracy is not None and not (accuracy > 0):
        raise ValueError(f"accuracy must be > 0 or None, got {accuracy!r}")
    if problem.mu < 0:
        raise ValueError(f"mu must be >= 0, got {problem.mu!r}")
    if problem.pressureless and problem.mu == 0:
        raise InfeasibleGeometry("no equilibrium: the pressure-less variant (Pc = 0) needs a shear modulus mu > 0")
    disc = discretization(order, elements)
    if initial is None:
        fluid = _fluid_starts(problem)
        starts = [(e, 0.0, e.info.get("branch")) for e in fluid]
    else:
        initial = initial if isinstance(initial, (list, tuple)) else [initial]
        starts = [(e, float(e.problem.mu), e.info.get("branch")) for e in initial]
    solutions, failures = [], []
    for eq0, mu0, branch in starts:
        free_map = None
        if mesh != "uniform":
            free_map = graded_map_for(eq0, threshold=3.0 if mesh == "auto" else 1.0)
        # with mesh="auto", a start that fails on its graded map is retried on the uniform one: the
        # map is built from the start's shape, which for a pressure-less problem (volume free) can
        # be far from the solution's and lead Newton to another, unsealed equilibrium
        maps = [free_map] + ([None] if free_map is not None and mesh == "auto" else [])
        for free_map in maps:
            history: list = []
            system = System(problem, disc, cap, mu0, free_map=free_map)
            try:
                start = state_from_equilibrium(eq0, disc, problem, free_map=free_map)
                if cap == "hemisphere":
                    start.a_cap = HEMISPHERE_AREA
                state, ev = _solve_from(problem, system, start, mu0, tol=tol, max_iterations=max_iterations,
                                        history=history, direct=len(starts) == 1)
                _check_feasible(problem, state, ev)
                solve_stage = history[-1]["stage"]
                system, state, ev, report, final_eq = _estimate_and_refine(system, state, ev, tol=tol, accuracy=accuracy,
                                                                 max_elements=max_elements, history=history)
                _check_feasible(problem, state, ev)
                break
            except (NotConverged, InfeasibleGeometry) as exc:
                failures.append(exc)
                state = None
        if state is None:
            continue
        final = [h for h in history if h["stage"] == solve_stage]
        info = {
            "iterations": len([h for h in history if h["damping"] > 0]),
            "final_stage_iterations": len(final) - 1,
            "residual": history[-1]["residual"],
            "elements": system.disc.elements,
            "order": system.disc.order,
            "dofs": system.size,
            "cap_model": cap,
            "stages": len({h["stage"] for h in history}),
            "history": history,
            "mesh": "graded" if isinstance(system.free_map, GradedMap) else "uniform",
            "grading_ratio": system.free_map.ratio if isinstance(system.free_map, GradedMap) else 1.0,
            "free_map": system.free_map if isinstance(system.free_map, GradedMap) else None,
            "accuracy": accuracy,
            **report,
        }
        if branch is not None:
            info["branch"] = branch
        solutions.append(replace(final_eq, info=info))
    if not solutions:
        infeasible = [f for f in failures if isinstance(f, InfeasibleGeometry)]
        if infeasible:
            raise infeasible[0]
        raise failures[0]
    solutions.sort(key=lambda e: e.free_area)
    return _distinct(solutions)


def _distinct(solutions: list[Equilibrium], rtol: float = 1e-8) -> list[Equilibrium]:
    """Drop equilibria that coincide with an earlier one (two starts converging to one solution).

    Two results coincide when P_c, the free area and the cap area agree to ``rtol`` or to 10 times
    the sum of their discretisation error estimates (two starts can reach one equilibrium on
    different meshes, e.g. graded and uniform); of coinciding ones the more accurate is kept."""
    kept = []
    for e in solutions:
        key = np.array([e.internal_pressure_ratio, e.free_area, e.cap_area])
        est = e.info.get("error_estimate") or 0.0
        for i, (k, other) in enumerate(kept):
            other_est = other.info.get("error_estimate") or 0.0
            if np.max(np.abs(key - k) / (1.0 + np.abs(k))) <= max(rtol, 10.0 * (est + other_est)):
                if est < other_est:
                    kept[i] = (key, e)
                break
        else:
            kept.append((key, e))
    return [e for _, e in kept]
