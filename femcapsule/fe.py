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
each step is a bordered solve: the sparse field block A (block-diagonal, factorised once: LAPACK
``dgbsv`` on its cached band layout, ``scipy.sparse.linalg.splu`` otherwise) and a Schur complement
for the scalars. The element loops of the
assembly are compiled with numba (:mod:`femcapsule.fe_kernels`) when it is installed; the numpy
assembly, vectorised over regions, elements and quadrature points with element-independent kernels
(:class:`Kernels`), is the fallback and the reference they are tested against (``ASSEMBLY``). The
sparsity pattern is cached; the Jacobian half of the assembly is evaluated lazily (only when a
Newton step or a tangent needs it: a converged iterate pays for its residual only).

The reported equilibrium is the family continued in mu from the fluid solution (physics.md): a
Newton jump from the fluid shape straight to the target mu can land on another family (contact
diameter ~ 2 Rp at mu = 0.48: P_c 1.51 instead of the continued 0.78). So the fluid solution
(:mod:`femcapsule.cmc`, interpolated onto the nodes; cached per problem) is first continued in mu
on a coarse mesh (Euler-Newton: exact tangent predictor, steps <= 0.5 in mu, accepted only when
the corrector converges in a few undamped iterations): half the requested P2 mesh on short paths
(<= 1 in mu, up to 64 requested elements; its end is then also the comparison solution of the error
estimate), else P2 with 8 elements. The interpolated end state starts Newton on the requested
mesh; the result is accepted if it agrees with the coarse end to 1e-2 (far above the coarse mesh's
error, far below the distance between families), else -- or when the coarse path fails -- the path
is followed on the requested mesh
(adaptive steps, secant predictor). With several fluid equilibria each is continued in mu on the
requested mesh; coinciding results are merged. Pressure-less variant: direct (mu, P_c = 0), else the path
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
import scipy.linalg.lapack
import scipy.sparse as sp
from scipy.interpolate import CubicSpline
from scipy.sparse.linalg import splu
from skfem import CellBasis, ElementDG, ElementLineP0, ElementLineP1, ElementLineP2, MeshLine

from . import cmc, families, fe_kernels
from .errors import InfeasibleGeometry, NotConverged
from .geometry import HALF_PI, HEMISPHERE_AREA, HEMISPHERE_VOLUME, TWO_PI, Problem, SphereReference
from .membrane import shear_difference_sq, shear_difference_x, stretch
from .result import CAP, CYLINDER, FREE, Equilibrium, Profile

CAP_MODELS = ("free", "hemisphere")
TRIAL_ELEMENTS = {1: ElementLineP1, 2: ElementLineP2}
# the element loops of the assembly: "compiled" (numba, femcapsule.fe_kernels) when available, else
# "numpy" (vectorised; the reference the compiled loops are tested against)
ASSEMBLY = "compiled" if fe_kernels.AVAILABLE else "numpy"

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
    # the vectorised assembly (_regions_residual) relies on this numbering: the vertices are the
    # dofs 0..N in order along xi and the test dofs are numbered element by element
    assert (np.array_equal(udofs[0], np.arange(elements)) and np.array_equal(udofs[1], np.arange(1, elements + 1))
            and np.array_equal(test.element_dofs.T.ravel(), np.arange(test.N))), \
        "unexpected dof numbering of scikit-fem's line elements"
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
    blocks: np.ndarray       # (len(JACOBIAN_BLOCKS), N, nv * nu) local matrices (quadrature part), [j, i] order
    f_ends: np.ndarray       # (2, 3, N): dF/d(r, theta, tau) at the left/right vertex of each element
    d_a0: np.ndarray         # (3, ntest) d res / d a0
    d_a1: np.ndarray         # (3, ntest) d res / d a1
    d_p: np.ndarray          # (3, ntest) d res / d p
    d_mu: np.ndarray         # (ntest,) d res_N / d mu (the residuals are affine in mu)
    volume: float
    d_volume: np.ndarray     # (3, ndof) dV / d(r, theta, tau) nodal
    d_volume_a0: float
    d_volume_a1: float
    min_radius: float


# (equation, field) of the quadrature part of the local Jacobian blocks, in RegionTerms.blocks order
# (equations K, N, F = 0, 1, 2; fields r, theta, tau = 0, 1, 2; (K, tau) is identically zero)
JACOBIAN_BLOCKS = ((0, 0), (0, 1), (1, 0), (1, 1), (1, 2), (2, 0), (2, 1), (2, 2))


@dataclass(frozen=True, eq=False)
class Kernels:
    """Element-independent quadrature kernels of a uniform :class:`Discretization` (for speed).

    On the uniform mesh every element has the same basis values at its quadrature points, so
    each local integral sum_q w_q c(x_q) phi_i(x_q) v_j(x_q) is the product of the coefficient
    values (N, nq) with a fixed (nq, nv nu) matrix: one BLAS call per group of coefficients instead
    of one einsum per block. (The per-element arrays of the Discretization agree with the first
    element's to ~1e-14 relative: round-off of the mapping.)

    Attributes (nq quadrature points, nu = k + 1 trial and nv = k test functions per element)
    ----------
    values : (nu, 2 nq)   trial values then xi-derivatives at the points (interpolation by matmul)
    pair_value_value, pair_grad_value, pair_value_grad : (nq, nv nu)
        w_q phi_i v_j, w_q phi_i' v_j, w_q phi_i v_j' (reference weights w = dx / h), [j, i] order.
    project_value, project_grad : (nq, nv)   w_q v_j and w_q v_j'.
    volume_value : (nq, nu)   dx_q phi_i (true weights: the volume integral).
    dx : (nq,)   true weights; ``w`` = dx / h.
    test_index : (N nv,)   test dof of (element, j), element-major (the order of the projections).
    trial_index : (N nu,)   trial dof of (element, i).
    xi : (N, nq)   the quadrature points (the Discretization's array).
    cap_map, uniform_map : ((N, nq), (N, nq))   g and g_xi of the cap map (xi^2) and the uniform map.
    kinematic_block : (nv nu,)   sum_q w_q phi_i' v_j: the (K, r) block of the constant coefficient 1.
    map_cache : dict   (g, g_xi) of region-map tuples (:func:`_maps_at_quadrature`).
    psi_left, psi_right : (nv,)   the test functions at the element's left / right end.
    """

    values: np.ndarray
    pair_value_value: np.ndarray
    pair_grad_value: np.ndarray
    pair_value_grad: np.ndarray
    project_value: np.ndarray
    project_grad: np.ndarray
    volume_value: np.ndarray
    dx: np.ndarray
    w: np.ndarray
    test_index: np.ndarray
    trial_index: np.ndarray
    xi: np.ndarray
    cap_map: tuple
    uniform_map: tuple
    kinematic_block: np.ndarray
    map_cache: dict
    psi_left: np.ndarray
    psi_right: np.ndarray


@functools.lru_cache(maxsize=32)
def kernels(order: int, elements: int) -> Kernels:
    """The cached :class:`Kernels` of ``discretization(order, elements)``."""
    disc = discretization(order, elements)
    phi, dphi, psi, dpsi = (np.ascontiguousarray(x[:, 0, :]) for x in (disc.phi, disc.dphi, disc.psi, disc.dpsi))
    dx = disc.dx[0].copy()
    w = dx / disc.h

    def pair(trial_basis, test_basis):
        return np.einsum("q,iq,jq->qji", w, trial_basis, test_basis).reshape(w.size, -1)

    xi = disc.xi
    grad_value = pair(dphi, psi)
    return Kernels(
        values=np.concatenate([phi, dphi], axis=1), pair_value_value=pair(phi, psi), pair_grad_value=grad_value,
        pair_value_grad=pair(phi, dpsi), project_value=(w * psi).T.copy(), project_grad=(w * dpsi).T.copy(),
        volume_value=(dx * phi).T.copy(), dx=dx, w=w, test_index=disc.vdofs.T.ravel().copy(),
        trial_index=disc.udofs.T.ravel().copy(), xi=xi,
        cap_map=(xi * xi, 2.0 * xi), uniform_map=(xi, np.ones_like(xi)),
        kinematic_block=grad_value.sum(axis=0),   # (K, r): the constant coefficient 1 of r_xi
        map_cache={}, psi_left=disc.psi_ends[:, 0].copy(), psi_right=disc.psi_ends[:, 1].copy(),
    )


@functools.lru_cache(maxsize=64)
def _volume_scatter(order: int, elements: int, n_reg: int) -> np.ndarray:
    """Flat (region, field, trial dof) index of every local volume derivative (for np.bincount)."""
    ker, nd = kernels(order, elements), discretization(order, elements).ndof
    return (np.arange(2 * n_reg)[:, None] * nd + ker.trial_index).ravel()


def region_terms(disc: Discretization, kind: str, fields: np.ndarray, a0: float, a1: float, p: float,
                 mu: float, reference) -> RegionTerms:
    """Evaluate the weak forms (K), (N), (F) and the volume on one region, with exact derivatives.

    ``fields`` is (3, ndof): nodal r, theta, tau. Rows are scaled by 1/h (so residuals are
    pointwise-sized). One region of :func:`regions_terms`.
    """
    return regions_terms(disc, (kind,), np.asarray(fields, dtype=float)[None], (a0,), (a1,), (p,), mu, reference)[0]


def _maps_at_quadrature(ker: Kernels, kinds: tuple):
    """(g, g_xi), each (R, N, nq), of the region maps ``kinds`` at the quadrature points (cached
    per tuple of map objects: the maps are fixed for a System)."""
    # GradedMap has identity equality and hash, so the tuple itself is the key (the entry keeps
    # the maps alive: an id cannot be reused while it is cached)
    key = kinds
    entry = ker.map_cache.get(key)
    if entry is not None:
        return entry[1], entry[2]
    gs, gxs = [], []
    for kind in kinds:
        if kind == CAP_MAP:
            g, gx = ker.cap_map
        elif isinstance(kind, GradedMap):
            g, gx = kind(ker.xi)
        else:
            g, gx = ker.uniform_map
        gs.append(g)
        gxs.append(gx)
    g, gx = np.array(gs), np.array(gxs)
    if len(ker.map_cache) > 16:
        ker.map_cache.clear()
    ker.map_cache[key] = (kinds, g, gx)
    return g, gx


def regions_terms(disc: Discretization, kinds: tuple, fields: np.ndarray, a0, a1, p, mu: float,
                  reference) -> list:
    """:class:`RegionTerms` of R regions at once (one numpy call per operation for all regions).

    ``kinds``: R region maps (CAP_MAP, FREE_MAP or a GradedMap); ``fields``: (R, 3, ndof) nodal r,
    theta, tau; ``a0``, ``a1``, ``p``: R numbers each (material interval and twice the pressure
    difference). Vectorised over regions, elements and quadrature points (:class:`Kernels`); no
    Python loop over cells. Returns a list of R RegionTerms (views into shared arrays).
    """
    return _region_terms_list(_regions_jacobian(_regions_residual(disc, kinds, fields, a0, a1, p, mu, reference)))


def _region_terms_list(j: dict) -> list:
    """The R RegionTerms of :func:`_regions_jacobian`'s arrays (views)."""
    derivs, dv_dax = j["derivs"], j["dv_dax"]
    return [RegionTerms(res=j["res"][i], blocks=j["blocks"][i], f_ends=j["f_ends"][i], d_a0=derivs[i, 0],
                        d_a1=derivs[i, 1], d_p=derivs[i, 2], d_mu=j["d_mu"][i], volume=float(j["volume"][i]),
                        d_volume=j["d_volume"][i], d_volume_a0=-float(dv_dax[i]), d_volume_a1=float(dv_dax[i]),
                        min_radius=float(j["min_radius"][i]))
            for i in range(len(derivs))]


def _regions_residual(disc: Discretization, kinds: tuple, fields: np.ndarray, a0, a1, p, mu: float, reference):
    """First half of :func:`regions_terms`: the residual rows ``res`` (R, 3, ntest), the volumes and
    the minimum radii, plus the quadrature values the derivatives need (a dict, the argument of
    :func:`_regions_jacobian`). Split so that an evaluation whose Jacobian is never used (a
    converged Newton iterate) does not pay for it. Relies on the dof layout checked by
    :func:`discretization` (test dofs element-major, vertices = dofs 0..N along xi)."""
    ker = kernels(disc.order, disc.elements)
    n_el, nq = ker.xi.shape
    n_reg = len(kinds)
    if ASSEMBLY == "compiled":
        return _compiled_residual(disc, ker, kinds, fields, a0, a1, p, mu, reference)
    col = (n_reg, 1, 1)
    a0 = np.asarray(a0, dtype=float).reshape(col)
    span = np.asarray(a1, dtype=float).reshape(col) - a0
    p = np.asarray(p, dtype=float).reshape(col)
    loc = fields[:, :, ker.trial_index].reshape(n_reg, 3, n_el, -1)     # (R, 3, N, nu)
    both = loc @ ker.values                                             # (R, 3, N, 2 nq)
    r, th, tau = both[:, 0, :, :nq], both[:, 1, :, :nq], both[:, 2, :, :nq]
    rx, thx = both[:, 0, :, nq:], both[:, 1, :, nq:]
    g, gx = _maps_at_quadrature(ker, tuple(kinds))
    a, ax = a0 + span * g, span * gx
    min_radius = r.min(axis=(1, 2))
    r_safe = np.where(r > 0, r, np.nan) if min_radius.min() <= 0 else r   # a non-positive radius is a failed iterate

    r0sq = reference.radius_squared(a)
    inv_r0sq = 1.0 / r0sq
    x = r_safe * r_safe * inv_r0sq                                  # lambda_phi^2
    # the law is linear in mu: D = mu D_1(x) with D_1 = 1/x - x (membrane.shear_difference_sq at
    # mu = 1, inlined: its derivative is only needed by the Jacobian)
    inv_x = 1.0 / x
    d_unit = inv_x - x
    tphi = tau - mu * d_unit
    inv_r = 1.0 / r_safe
    dsx_dax = inv_r / TWO_PI
    sx = ax * dsx_dax
    c, s = np.cos(th), np.sin(th)
    s_r = s * inv_r

    # (K) r_xi - s_xi cos(theta);  (N) tau theta_xi + s_xi ((tau - D) sin(theta)/r - p)
    gn = tphi * s_r - p
    # (F) axial force at quadrature points
    fq = r * tau * s - 0.5 * p * r * r

    # projections onto the test functions (N, nv), element-major = test dof order
    ntest = disc.ntest
    res = np.empty((n_reg, 3, ntest))
    integrands = np.empty((n_reg, 2, n_el, nq))
    integrands[:, 0] = rx - sx * c                     # (K)
    integrands[:, 1] = tau * thx + sx * gn             # (N)
    np.matmul(integrands, ker.project_value, out=res[:, :2].reshape(n_reg, 2, n_el, -1))
    proj_g = fq @ ker.project_grad                     # (R, N, nv)

    # vertex values of F (exact ends): [F psi(1) - F psi(0)]_e / h  -> (R, N, nv)
    nv1 = n_el + 1
    r_v, th_v, tau_v = fields[:, 0, :nv1], fields[:, 1, :nv1], fields[:, 2, :nv1]   # vertices 0..N
    s_v = np.sin(th_v)
    f_v = r_v * tau_v * s_v + p[:, :, 0] * (-0.5 * r_v * r_v)
    pl, pr = disc.psi_ends[:, 0], disc.psi_ends[:, 1]      # (nv,)
    inv_h = 1.0 / disc.h
    end_f = (f_v[:, 1:, None] * pr - f_v[:, :-1, None] * pl) * inv_h
    np.subtract(end_f, proj_g, out=res[:, 2].reshape(n_reg, n_el, -1))

    # volume int r sin(theta) a_xi / 2 dxi (true weights dx)
    half_s_ax = 0.5 * s * ax
    volume = ((r * half_s_ax) @ ker.dx).sum(axis=1)
    return dict(disc=disc, ker=ker, n_reg=n_reg, n_el=n_el, nq=nq, p=p, r_v=r_v, th_v=th_v, tau_v=tau_v, s_v=s_v,
                r=r, tau=tau, thx=thx, g=g, gx=gx, a=a, ax=ax, r_safe=r_safe, reference=reference,
                inv_r0sq=inv_r0sq, x=x, inv_x=inv_x, mu=mu, d_unit=d_unit, tphi=tphi, inv_r=inv_r, dsx_dax=dsx_dax,
                sx=sx, c=c, s=s, s_r=s_r, gn=gn, res=res, half_s_ax=half_s_ax, volume=volume, min_radius=min_radius)


def _compiled_residual(disc: Discretization, ker: Kernels, kinds: tuple, fields, a0, a1, p, mu: float, reference):
    """:func:`_regions_residual` by the compiled loop (:func:`femcapsule.fe_kernels.residual`)."""
    n_reg = len(kinds)
    fields = np.ascontiguousarray(fields, dtype=float)
    a0 = np.asarray(a0, dtype=float).reshape(n_reg)
    span = np.asarray(a1, dtype=float).reshape(n_reg) - a0
    p = np.asarray(p, dtype=float).reshape(n_reg)
    g, gx = _maps_at_quadrature(ker, tuple(kinds))
    a = a0[:, None, None] + span[:, None, None] * g
    r0sq = np.ascontiguousarray(reference.radius_squared(a))
    res = np.empty((n_reg, 3, disc.ntest))
    volume, min_radius = np.empty(n_reg), np.empty(n_reg)
    fe_kernels.residual(fields, ker.trial_index, ker.values, g, gx, a0, span, p, r0sq, float(mu), ker.project_value,
                        ker.project_grad, ker.psi_left, ker.psi_right, 1.0 / disc.h, ker.dx, res, volume, min_radius)
    return dict(compiled=True, disc=disc, ker=ker, fields=fields, g=g, gx=gx, a=a, span=span, p=p, r0sq=r0sq, mu=mu,
                reference=reference, res=res, volume=volume, min_radius=min_radius)


def _compiled_jacobian(q: dict) -> dict:
    """:func:`_regions_jacobian` by the compiled loop (:func:`femcapsule.fe_kernels.jacobian`)."""
    disc, ker, fields = q["disc"], q["ker"], q["fields"]
    n_reg, n_el = fields.shape[0], disc.elements
    dr0sq = np.ascontiguousarray(q["reference"].d_radius_squared(q["a"]))
    blocks = np.empty((n_reg, len(JACOBIAN_BLOCKS), n_el, ker.pair_value_value.shape[1]))
    f_ends = np.empty((n_reg, 2, 3, n_el))
    derivs = np.empty((n_reg, 3, 3, disc.ntest))
    d_mu = np.empty((n_reg, disc.ntest))
    d_volume = np.empty((n_reg, 3, disc.ndof))
    dv_dax = np.empty(n_reg)
    fe_kernels.jacobian(fields, ker.trial_index, ker.values, q["g"], q["gx"], q["span"], q["p"], q["r0sq"], dr0sq,
                        float(q["mu"]), ker.pair_value_value, ker.pair_grad_value, ker.pair_value_grad,
                        ker.kinematic_block, ker.project_value, ker.project_grad, ker.volume_value, ker.psi_left,
                        ker.psi_right, 1.0 / disc.h, ker.dx, blocks, f_ends, derivs, d_mu, d_volume, dv_dax)
    return dict(res=q["res"], blocks=blocks, f_ends=f_ends, derivs=derivs, d_mu=d_mu, volume=q["volume"],
                d_volume=d_volume, dv_dax=dv_dax, min_radius=q["min_radius"])


def _regions_jacobian(q: dict) -> dict:
    """Second half of :func:`regions_terms`: the exact derivatives, from :func:`_regions_residual`'s
    values; returns the arrays of the R RegionTerms stacked over regions (:func:`_region_terms_list`)."""
    if q.get("compiled"):
        return _compiled_jacobian(q)
    disc, ker, n_reg, n_el, nq, p = q["disc"], q["ker"], q["n_reg"], q["n_el"], q["nq"], q["p"]
    r, tau, thx = q["r"], q["tau"], q["thx"]
    g, gx, a, ax, r_safe = q["g"], q["gx"], q["a"], q["ax"], q["r_safe"]
    inv_r0sq, x, mu = q["inv_r0sq"], q["x"], q["mu"]
    d_unit, tphi, inv_r, dsx_dax, sx, c, s, s_r, gn = (q["d_unit"], q["tphi"], q["inv_r"], q["dsx_dax"], q["sx"],
                                                        q["c"], q["s"], q["s_r"], q["gn"])
    res, half_s_ax, volume, min_radius = q["res"], q["half_s_ax"], q["volume"], q["min_radius"]
    dr0sq = q["reference"].d_radius_squared(a)
    inv_x = q["inv_x"]
    dd_dx = mu * -(inv_x * inv_x + 1.0)        # dD/dx = -mu (1/x^2 + 1) (membrane.shear_difference_sq)
    dtphi_dr = -2.0 * dd_dx * r_safe * inv_r0sq
    dtphi_da = dd_dx * x * dr0sq * inv_r0sq
    dsx_dr = -sx * inv_r
    sx_s_r = sx * s_r
    n_ax = dsx_dax * gn
    n_a = sx_s_r * dtphi_da
    k_ax = -dsx_dax * c

    # coefficients of the local matrices, written into one buffer (np.stack costs more than the math)
    coef = np.empty((n_reg, 8, n_el, nq))
    np.multiply(dsx_dr, -c, out=coef[:, 0])                                             # K: r
    np.multiply(sx, s, out=coef[:, 1])                                                  # K: theta
    coef[:, 2] = dsx_dr * gn + sx_s_r * (dtphi_dr - tphi * inv_r)                       # N: r
    coef[:, 3] = sx * tphi * c * inv_r                                                  # N: theta
    np.add(thx, sx_s_r, out=coef[:, 4])                                                 # N: tau
    coef[:, 5] = tau * s - p * r                                                        # F: r
    coef[:, 6] = r * tau * c                                                            # F: theta
    np.multiply(r, s, out=coef[:, 7])                                                   # F: tau
    blocks = np.empty((n_reg, len(JACOBIAN_BLOCKS), n_el, ker.pair_value_value.shape[1]))
    np.matmul(coef[:, :5], ker.pair_value_value, out=blocks[:, :5])
    blocks[:, 0] += ker.kinematic_block                        # the constant coefficient 1 of r_xi
    blocks[:, 3] += tau @ ker.pair_grad_value                  # N: tau theta_xi
    np.matmul(coef[:, 5:], ker.pair_value_grad, out=blocks[:, 5:])
    np.negative(blocks[:, 5:], out=blocks[:, 5:])              # (F) interior: - int F v_xi

    # d/d(a0, a1, p) of the rows K, N, F: derivs[:, parameter, row]; projections element-major
    ntest = disc.ntest
    derivs = np.zeros((n_reg, 3, 3, ntest))
    integrands = np.empty((n_reg, 6, n_el, nq))
    k_ax_gx = k_ax * gx
    np.negative(k_ax_gx, out=integrands[:, 0])         # d(K)/d a0, d a1
    integrands[:, 1] = k_ax_gx
    n_ax_gx = n_ax * gx
    n_a_g = n_a * g
    integrands[:, 2] = n_a - n_a_g - n_ax_gx           # d(N)/d a0, d a1
    np.add(n_a_g, n_ax_gx, out=integrands[:, 3])
    np.negative(sx, out=integrands[:, 4])              # d(N)/d p
    integrands[:, 5] = integrands[:, 4] * d_unit * s_r    # d(N)/d mu
    proj_v = (integrands @ ker.project_value).reshape(n_reg, 6, ntest)
    derivs[:, 0:2, 0] = proj_v[:, 0:2]
    derivs[:, 0:2, 1] = proj_v[:, 2:4]
    derivs[:, 2, 1] = proj_v[:, 4]
    d_mu = proj_v[:, 5]
    # d(F row)/dp: end terms of dF/dp = -r^2/2 minus the interior projection
    r_v, th_v, tau_v, s_v = q["r_v"], q["th_v"], q["tau_v"], q["s_v"]
    pl, pr = disc.psi_ends[:, 0], disc.psi_ends[:, 1]
    inv_h = 1.0 / disc.h
    fp_v = -0.5 * r_v * r_v
    end_p = (fp_v[:, 1:, None] * pr - fp_v[:, :-1, None] * pl) * inv_h
    np.subtract(end_p, (r * (-0.5 * r)) @ ker.project_grad, out=derivs[:, 2, 2].reshape(n_reg, n_el, -1))

    # dF/d(r, theta, tau) at the vertices (dofs 0..N), scaled by 1/h, at each element's left/right end
    fn = np.empty((n_reg, 3, n_el + 1))
    fn[:, 0] = tau_v * s_v - p[:, :, 0] * r_v
    fn[:, 1] = r_v * tau_v * np.cos(th_v)
    np.multiply(r_v, s_v, out=fn[:, 2])
    f_ends = np.empty((n_reg, 2, 3, n_el))
    np.multiply(fn[:, :, :n_el], inv_h, out=f_ends[:, 0])
    np.multiply(fn[:, :, 1:], inv_h, out=f_ends[:, 1])

    dv_coef = np.empty((n_reg, 2, n_el, nq))
    dv_coef[:, 0] = half_s_ax
    dv_coef[:, 1] = 0.5 * r * c * ax
    dv_loc = dv_coef @ ker.volume_value                # (R, 2, N, nu)
    nd = disc.ndof
    d_volume = np.zeros((n_reg, 3, nd))
    index = _volume_scatter(disc.order, disc.elements, n_reg)
    d_volume[:, :2] = np.bincount(index, weights=dv_loc.ravel(), minlength=2 * n_reg * nd).reshape(n_reg, 2, nd)
    dv_dax = ((0.5 * r * s * gx) @ ker.dx).sum(axis=1)   # d/d(a1 - a0) of a_xi = (a1 - a0) g_xi
    return dict(res=res, blocks=blocks, f_ends=f_ends, derivs=derivs, d_mu=d_mu, volume=volume, d_volume=d_volume,
                dv_dax=dv_dax, min_radius=min_radius)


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
        # constants of the scene read on every evaluation (Problem computes them from the contact cap)
        self._rim_area = float(problem.rim_area)
        self._indent_volume = float(problem.indent_volume)
        self._contact_radius = float(problem.contact_radius)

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
        whole = np.array(u[:self.field_size]).reshape(len(self.regions), 3, nd)   # one copy for all regions
        fields = dict(zip(self.regions, whole))
        st = State(fields, template.a_cap, template.a_t, template.pc)
        for n, v in zip(self.scalar_names, sc.tolist()):
            setattr(st, n, v)
        if self.pc_fixed is not None:
            st.pc = float(self.pc_fixed)
        if self.cap == "hemisphere":
            st.a_cap = HEMISPHERE_AREA
        return st

    # -- evaluation --------------------------------------------------------------------------
    def evaluate(self, state: State, jacobian: bool = True):
        """Residuals (field rows, scalar rows) and the blocks A, B, C, D of the Jacobian.

        Field rows per region: K, N, F (k N each) then 3 boundary rows; scalar rows: cap tangency
        (free cap), rim radius, volume (unless P_c is fixed). Columns: region fields, then scalars.
        Returns an :class:`_Evaluation`: "field", "scalar", "volumes" (per region), "min_radius",
        "volume" at once; the Jacobian ("jacobian_values", "A_data", "A", "B", "C", "D") and the
        full "terms" (RegionTerms per region) are computed on first access, from values frozen at this call
        (later changes of mu or P_c mode do not affect them). ``jacobian`` is accepted for
        compatibility: the Jacobian is always lazy (a converged iterate never pays for it).
        """
        disc = self.disc
        nd, nt = disc.ndof, disc.ntest
        scal = {n: i for i, n in enumerate(self.scalar_names)}
        m = len(scal)
        pc = state.pc if self.pc_fixed is None else float(self.pc_fixed)
        if "cap" in self.regions:
            fc, ff = state.fields["cap"], state.fields["free"]
            partial = _regions_residual(disc, (CAP_MAP, self.free_map), np.array([fc, ff]),
                                        (0.0, state.a_t), (state.a_cap, self._rim_area), (2.0 * (pc + 1.0), 2.0 * pc),
                                        self.mu, self.reference)
        else:
            ff = state.fields["free"]
            partial = _regions_residual(disc, (self.free_map,), ff[None], (state.a_t,), (self._rim_area,),
                                        (2.0 * pc,), self.mu, self.reference)
        res_all, volumes_all = partial["res"], partial["volume"]
        volumes = {name: float(volumes_all[i]) for i, name in enumerate(self.regions)}
        min_radius = float(partial["min_radius"].min())

        rf = np.empty(self.field_size)
        rs = np.zeros(m)
        volume = 0.0
        first, last = disc.first, disc.last
        for ireg, name in enumerate(self.regions):
            f = state.fields[name]
            off = ireg * 3 * nd
            rf[off:off + 3 * nt] = res_all[ireg].ravel()
            bc = off + 3 * nt
            if name == "cap":
                rf[bc:bc + 3] = (f[0, first], f[1, first], f[0, last] - 1.0)
            else:
                rf[bc:bc + 3] = (f[0, first] - 1.0, f[1, first] - HALF_PI, f[2, first] - (pc + 1.0))
            volume += volumes[name]

        # scalar equations
        irow = 0
        if self.cap == "free":
            rs[irow] = state.fields["cap"][1, last] - HALF_PI
            irow += 1
        rs[irow] = ff[0, last] - self._contact_radius
        irow += 1
        if self.pc_fixed is None:
            if self.cap == "free":
                v_cap, a_cap = volumes["cap"], state.a_cap
            else:
                v_cap, a_cap = HEMISPHERE_VOLUME, HEMISPHERE_AREA
            v_free = volumes["free"]
            rs[irow] = v_cap + 0.5 * (state.a_t - a_cap) + v_free - self._indent_volume - self.volume_target
        out = _Evaluation(field=rf, scalar=rs, volumes=volumes, min_radius=min_radius, volume=volume, system=self)
        out.pending = (partial, scal, self.pc_fixed is None)
        return out

    def _jacobian(self, ev) -> None:
        """Fill ev's "jacobian_arrays", "jacobian_values", "B", "C", "D" (the lazy part of :meth:`evaluate`)."""
        partial, scal, pc_free = ev.pending
        ev.pending = None
        disc = self.disc
        nd, nt = disc.ndof, disc.ntest
        m = len(scal)
        jac = _regions_jacobian(partial)
        blocks, f_ends, derivs = jac["blocks"], jac["f_ends"], jac["derivs"]
        d_volume, dv_dax = jac["d_volume"], jac["dv_dax"]
        bmat = np.zeros((self.field_size, m))
        cmat = np.zeros((m, self.field_size))
        dmat = np.zeros((m, m))
        signed_ends = _signed_ends(disc.order, disc.elements)     # (2, 1, nv, 1): -psi(0), psi(1)
        pc_col = scal.get("pc")
        vals = []
        # exact end terms of (F): d/d(vertex value) of F(right) psi(1) - F(left) psi(0), all regions
        ends = signed_ends * f_ends[:, :, :, None, :]                   # (R, 2, 3, nv, N)
        for ireg, name in enumerate(self.regions):
            off = ireg * 3 * nd
            bc = off + 3 * nt
            vals.append(blocks[ireg].ravel())
            vals.append(ends[ireg].ravel())
            vals.append(_BOUNDARY_ONES)
            if name == "cap":
                if "a_cap" in scal:
                    bmat[off:bc, scal["a_cap"]] = derivs[ireg, 1].ravel()
            else:
                if "a_t" in scal:
                    bmat[off:bc, scal["a_t"]] = derivs[ireg, 0].ravel()
                if pc_col is not None:
                    bmat[bc + 2, pc_col] = -1.0
            if pc_col is not None:
                np.multiply(derivs[ireg, 2].ravel(), 2.0, out=bmat[off:bc, pc_col])   # p = 2 (P_c + 1) or 2 P_c
        irow = 0
        free_off = (len(self.regions) - 1) * 3 * nd
        if self.cap == "free":
            cmat[irow, nd + disc.last] = 1.0
            irow += 1
        cmat[irow, free_off + disc.last] = 1.0
        irow += 1
        if pc_free:
            cmat[irow] = d_volume.ravel()              # regions in order, (3, ndof) each
            free = self.regions.index("free")
            dmat[irow, scal["a_t"]] = 0.5 + -float(dv_dax[free])
            if self.cap == "free":
                dmat[irow, scal["a_cap"]] = -0.5 + float(dv_dax[self.regions.index("cap")])
        ev.update(jacobian_arrays=jac, jacobian_values=np.concatenate(vals), B=bmat, C=cmat, D=dmat)

    def _layout(self):
        """Rows and columns of the field block's entries, in the order :meth:`evaluate` lists
        their values (per region: RegionTerms.blocks, the (F) end terms, the boundary rows)."""
        disc = self.disc
        nd, nt = disc.ndof, disc.ntest
        vd, ud = disc.vdofs, disc.udofs
        test_e = vd.T[:, :, None]          # (N, nv, 1): element-major, [j, i] within an element
        trial_e = ud.T[:, None, :]         # (N, 1, nu)
        rows, cols = [], []
        for ireg, name in enumerate(self.regions):
            off = ireg * 3 * nd
            for eq, fld in JACOBIAN_BLOCKS:
                r_, c_ = np.broadcast_arrays(off + eq * nt + test_e, off + fld * nd + trial_e)
                rows.append(r_.ravel())
                cols.append(c_.ravel())
            for vert in (ud[0], ud[1]):                      # left, right vertex of each element
                for fld in range(3):
                    r_, c_ = np.broadcast_arrays(off + 2 * nt + vd, off + fld * nd + vert[None, :])
                    rows.append(r_.ravel())
                    cols.append(c_.ravel())
            bc = off + 3 * nt
            if name == "cap":
                bc_cols = (off + disc.first, off + nd + disc.first, off + disc.last)
            else:
                bc_cols = (off + disc.first, off + nd + disc.first, off + 2 * nd + disc.first)
            rows.append(np.arange(bc, bc + 3))
            cols.append(np.array(bc_cols))
        return np.concatenate(rows), np.concatenate(cols)

    def _pattern_of(self):
        pattern = getattr(self, "_pattern", None)
        if pattern is None:
            pattern = self._pattern = _sparsity_pattern(self.disc.order, self.disc.elements, self.regions)
        return pattern

    def _assemble_data(self, vals):
        """The field block's CSC data array (summed duplicates) on the cached pattern."""
        inverse, _, _, nnz = self._pattern_of()
        return np.bincount(inverse, weights=vals, minlength=nnz)

    def _assemble(self, data):
        """CSC matrix of the field block from its data array (the pattern is sorted once and cached)."""
        n = self.field_size
        _, indices, indptr, _ = self._pattern_of()
        return sp.csc_matrix((data, indices, indptr), shape=(n, n))

    def mu_derivative(self, ev) -> np.ndarray:
        """d(field residuals)/d(mu) at the evaluated state (the scalar rows do not depend on mu)."""
        nd, nt = self.disc.ndof, self.disc.ntest
        out = np.zeros(self.field_size)
        for ireg, name in enumerate(self.regions):
            off = ireg * 3 * nd
            out[off + nt:off + 2 * nt] = ev["jacobian_arrays"]["d_mu"][ireg]
        return out

    def full_jacobian(self, ev) -> np.ndarray:
        """Dense [[A, B], [C, D]] (for tests and diagnostics)."""
        return np.block([[ev["A"].toarray(), ev["B"]], [ev["C"], ev["D"]]])


_BOUNDARY_ONES = np.ones(3)        # the boundary rows' entries (d(value - target)/d(value))


@functools.lru_cache(maxsize=32)
def _signed_ends(order: int, elements: int) -> np.ndarray:
    """(2, 1, nv, 1): -psi(0) and psi(1), the signs of the (F) end terms at the left/right vertex."""
    disc = discretization(order, elements)
    return np.array([-disc.psi_ends[:, 0], disc.psi_ends[:, 1]])[:, None, :, None]


class _Evaluation(dict):
    """The dict returned by :meth:`System.evaluate`. The Jacobian ("jacobian_values": the field
    block's entries in System._layout order, "B", "C", "D") and the full RegionTerms ("terms") are
    computed on first access (:meth:`System._jacobian`); the CSC data ``"A_data"`` and the sparse
    field block ``"A"`` likewise (the banded solver of :func:`bordered_solve` needs neither)."""

    pending = None
    LAZY = ("jacobian_arrays", "jacobian_values", "B", "C", "D")

    def __missing__(self, key):
        if key in self.LAZY and self.pending is not None:
            self["system"]._jacobian(self)
            return self[key]
        if key == "A_data":
            self["A_data"] = self["system"]._assemble_data(self["jacobian_values"])
            return self["A_data"]
        if key == "terms":
            self["terms"] = dict(zip(self["system"].regions, _region_terms_list(self["jacobian_arrays"])))
            return self["terms"]
        if key == "A":
            self["A"] = self["system"]._assemble(self["A_data"])
            return self["A"]
        raise KeyError(key)


@dataclass(frozen=True, eq=False)
class BandLayout:
    """The field block of a System as a band matrix (LAPACK gbsv storage) after permuting rows and
    columns: unknowns interleaved node by node along xi (r, theta, tau of node 0, node 1, ...), rows
    in the same order (a region's boundary rows at xi = 0 first, then the K, N, F rows of each test
    function along xi, then the boundary row at xi = 1). Each row then couples only the nodes of
    one element: half-bandwidths ~ 3 (k + 1), independent of N, so the LU costs O(N) with no
    fill-in search (vs splu's ordering and symbolic analysis on every Newton step).

    Attributes: ``kl``, ``ku`` (sub-/super-diagonals), ``flat`` (position of every CSC data entry in
    the C-ordered (n, 2 kl + ku + 1) transpose of the band array), ``row_order`` (old row of every
    new row), ``column_rank`` (new column of every old column), ``n``.
    """

    kl: int
    ku: int
    flat: np.ndarray
    row_order: np.ndarray
    column_rank: np.ndarray
    n: int
    entries: np.ndarray   # flat band position of every listed entry (System._layout order): duplicates sum


@functools.lru_cache(maxsize=32)
def _band_layout(order: int, elements: int, regions: tuple):
    """The :class:`BandLayout` of the field block, or None if the permuted bandwidth is not small."""
    disc = discretization(order, elements)
    nd, nt = disc.ndof, disc.ntest
    inverse, indices, indptr, _ = _sparsity_pattern(order, elements, regions)
    n = 3 * nd * len(regions)
    rank = np.empty(nd, dtype=np.int64)
    rank[disc.node_order] = np.arange(nd)
    test_along = disc.vdofs.T.ravel()
    row_order, column_rank = [], np.empty(n, dtype=np.int64)
    for ireg, name in enumerate(regions):
        off = ireg * 3 * nd
        bc = off + 3 * nt
        left, right = ([bc, bc + 1], [bc + 2]) if name == "cap" else ([bc, bc + 1, bc + 2], [])
        rows = (off + np.arange(3)[None, :] * nt + test_along[:, None]).ravel()   # K, N, F of each test dof
        row_order.append(np.concatenate([left, rows, right]).astype(np.int64))
        for f in range(3):
            column_rank[off + f * nd + np.arange(nd)] = off + 3 * rank + f
    row_order = np.concatenate(row_order)
    row_rank = np.empty(n, dtype=np.int64)
    row_rank[row_order] = np.arange(n)
    cols = np.repeat(np.arange(n), np.diff(indptr))
    new_rows, new_cols = row_rank[indices], column_rank[cols]
    kl, ku = int(np.max(new_rows - new_cols)), int(np.max(new_cols - new_rows))
    if kl < 0 or ku < 0 or 2 * kl + ku + 1 > n // 2:
        return None
    ldab = 2 * kl + ku + 1
    flat = new_cols * ldab + (kl + ku + new_rows - new_cols)
    return BandLayout(kl=kl, ku=ku, flat=flat, row_order=row_order, column_rank=column_rank, n=n,
                      entries=flat[inverse])


@functools.lru_cache(maxsize=32)
def _sparsity_pattern(order: int, elements: int, regions: tuple):
    """(inverse, indices, indptr, nnz): the CSC pattern of the field block of a System with these
    regions, and for every listed entry (:meth:`System._layout` order) its position in the data."""
    system = System.__new__(System)
    system.disc, system.regions = discretization(order, elements), regions
    rows, cols = System._layout(system)
    n = 3 * system.disc.ndof * len(regions)
    key = cols.astype(np.int64) * n + rows
    unique, inverse = np.unique(key, return_inverse=True)
    indptr = np.searchsorted(unique // n, np.arange(n + 1))
    return inverse, (unique % n).astype(np.int32), indptr.astype(np.int32), unique.size


def _residual_norm(ev) -> float:
    r = max(np.abs(ev["field"]).max(), np.abs(ev["scalar"]).max() if ev["scalar"].size else 0.0)
    return float(r) if np.isfinite(r) else math.inf


def bordered_solve(ev, field=None, scalar=None):
    """Newton correction from the bordered system [[A, B], [C, D]] (du, ds) = (R_f, R_s).

    A (the field block) is factorised once (splu); the scalars follow from the small Schur
    complement S = D - C A^-1 B. ``field``, ``scalar`` (optional): right-hand sides (R_f, R_s) to
    use instead of ev's residuals, 1-D or with k columns ((n, k) and (m, k)), solved with the same
    factorisation. Raises numpy.linalg.LinAlgError / RuntimeError if singular.
    """
    field = ev["field"] if field is None else field
    scalar = ev["scalar"] if scalar is None else scalar
    columns = 1 if field.ndim == 1 else field.shape[1]
    bmat = ev["B"]
    rhs = np.empty((bmat.shape[0], columns + bmat.shape[1]))
    rhs[:, :columns] = field.reshape(bmat.shape[0], columns)
    rhs[:, columns:] = bmat
    system = ev.get("system")
    band = _band_layout(system.disc.order, system.disc.elements, system.regions) if system is not None else None
    if band is not None:
        sol = _band_solve(band, ev["jacobian_values"], rhs, listed=True)
    else:
        sol = splu(ev["A"]).solve(rhs)
    x_r, x_b = sol[:, :columns], sol[:, columns:]
    if ev["scalar"].size:
        schur = ev["D"] - ev["C"] @ x_b
        # LAPACK gesv directly (what numpy.linalg.solve calls, without its Python overhead)
        _, _, ds, info = scipy.linalg.lapack.dgesv(schur, scalar.reshape(-1, columns) - ev["C"] @ x_r)
        if info != 0:
            raise np.linalg.LinAlgError(f"singular Schur complement (dgesv info {info})")
        du = x_r - x_b @ ds
    else:
        ds = np.zeros((0, columns))
        du = x_r
    if field.ndim == 1:
        return du[:, 0], ds[:, 0]
    return du, ds


def _band_solve(band: BandLayout, data: np.ndarray, rhs: np.ndarray, listed: bool = False) -> np.ndarray:
    """Solve A x = rhs (A given by its CSC data on the cached pattern, or with ``listed`` by the
    entries in System._layout order, duplicates summed straight into the band) with LAPACK dgbsv
    (LU with partial pivoting) on the permuted band layout. Raises numpy.linalg.LinAlgError if singular."""
    ldab = 2 * band.kl + band.ku + 1
    if listed:
        ab_t = np.bincount(band.entries, weights=data, minlength=band.n * ldab).reshape(band.n, ldab)
    else:
        ab_t = np.zeros((band.n, ldab))
        ab_t.flat[band.flat] = data
    b = np.asfortranarray(rhs[band.row_order])
    _, _, x, info = scipy.linalg.lapack.dgbsv(band.kl, band.ku, ab_t.T, b, overwrite_ab=1, overwrite_b=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"singular field block (dgbsv info {info})")
    return x[band.column_rank]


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
        step = float(max(np.abs(du).max(), np.abs(ds).max() if ds.size else 0.0))
        if not np.isfinite(step):
            history.append(dict(stage=stage, iteration=it, residual=res, step=step, damping=0.0))
            break
        scale = 1.0 + max(np.abs(u).max(), np.abs(sc).max() if sc.size else 0.0)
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
    Gauss-Legendre on the element polynomials (error far below the discretisation error); all
    segments of all elements in one vectorised evaluation.
    """
    ud = disc.udofs
    nu = ud.shape[0]
    basis_t, weights, xi, nonzero, right = _arc_plan(disc.order, disc.elements)
    vals = fields[:2, ud].transpose(0, 2, 1) @ basis_t     # (2, N, n_seg * 8): r, theta
    r, th = vals[0], vals[1]
    _, ax, _, _ = material_map(kind, xi, a0, a1, cache=True)
    n_seg = weights.shape[0]
    integrand = np.empty((2,) + r.shape)
    np.divide(ax / TWO_PI, r, out=integrand[0])             # s_xi
    np.multiply(integrand[0], np.sin(th), out=integrand[1])  # s_xi sin(theta)
    seg = (integrand.reshape(2, disc.elements, n_seg, -1) * weights).sum(axis=3)   # (2, N, n_seg)
    local = np.zeros((2, nu, disc.elements))
    local[:, nonzero] = seg.transpose(0, 2, 1)
    # cumulative along elements: value at each element's left vertex
    left_values = np.zeros((2, disc.elements))
    np.cumsum(local[:, right, :-1], axis=1, out=left_values[:, 1:])
    nodes = np.zeros((2, disc.ndof))
    nodes[:, ud] = left_values[:, None, :] + local
    return nodes[0], nodes[1]


@functools.lru_cache(maxsize=32)
def _arc_plan(order: int, elements: int):
    """(basis^T-ready (nu, G) trial basis, (n_seg, 8) weights, (N, G) xi of the points, mask of the
    nodes with a segment, local index of the right vertex) for :func:`_arc_and_height` (cached)."""
    disc = discretization(order, elements)
    targets, basis, points, weights = _segment_quadrature(order, elements)
    xi = disc.nodes[disc.udofs[0]][:, None] + disc.h * points[None, :]
    xi.setflags(write=False)
    return basis, weights, xi, targets > 0.0, int(np.flatnonzero(targets == 1.0)[0])


@functools.lru_cache(maxsize=32)
def _segment_quadrature(order: int, elements: int):
    """(targets, basis, points, weights) for :func:`_arc_and_height`: local coordinates (in [0, 1])
    of the element's nodes (the same for every element of the uniform mesh); for the segments
    [0, target] with target > 0, the 8 Gauss points of each, concatenated (``points``, local), the
    trial basis there (nu, n_seg * 8) and the weights times h (n_seg, 8)."""
    disc = discretization(order, elements)
    ud = disc.udofs
    targets = ((disc.nodes[ud] - disc.nodes[ud[0]][None, :]) / disc.h)[:, 0]
    ends = targets[targets > 0.0]
    points = (0.5 * ends[:, None] * (_GAUSS_X + 1.0)[None, :]).ravel()
    basis = np.array([disc.trial.elem.lbasis(points[None, :], i)[0] for i in range(ud.shape[0])])
    weights = 0.5 * ends[:, None] * _GAUSS_W[None, :] * disc.h
    return targets, basis, points, weights


def _region_profile(problem, mu, code, a, s, z, r, theta, tau):
    lam = stretch(r, problem.reference.radius_squared(a))
    d = shear_difference_x(lam * lam, mu)
    region = code if isinstance(code, np.ndarray) else np.full(a.shape, code)    # code: one or per point
    return Profile(a=a, s=s, r=r, z=z, theta=theta, tau_m=tau, tau_phi=tau - d, lambda_m=1.0 / lam,
                   lambda_phi=lam, region=region)


def _profile_of_parts(problem, mu, parts) -> Profile:
    """One Profile of the regions ``parts`` = [(code, a, s, z, r, theta, tau_m), ...] in order
    (what Profile.concatenate of the :func:`_region_profile` of each gives, computed in one pass)."""
    parts = [p for p in parts if len(p[1])]
    a, s, z, r, theta, tau = (np.concatenate([p[k] for p in parts]) for k in range(1, 7))
    region = np.concatenate([np.full(p[1].shape, p[0]) for p in parts])
    return _region_profile(problem, mu, region, a, s, z, r, theta, tau)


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
        parts.append((CAP, a_c[order], s_c[order], z_c[order], f[0][order],
                                     f[1][order], f[2][order]))
        cap_volume = ev["volumes"]["cap"]
        cap_length, cap_arc = float(z_c[disc.last]), float(s_c[disc.last])
        a_cap = state.a_cap
    else:
        n_cap = 2 * disc.order * disc.elements + 1
        phi = np.linspace(0.0, HALF_PI, n_cap)
        a_c = TWO_PI * (1.0 - np.cos(phi))
        parts.append((CAP, a_c, phi, 1.0 - np.cos(phi), np.sin(phi), phi,
                                     np.full_like(phi, pc + 1.0)))
        cap_volume, cap_length, cap_arc, a_cap = HEMISPHERE_VOLUME, 1.0, HALF_PI, HEMISPHERE_AREA
    lcyl = (state.a_t - a_cap) / TWO_PI
    if lcyl > 0:
        a_y = np.linspace(a_cap, state.a_t, max(2, cylinder_points))
        dz = (a_y - a_cap) / TWO_PI
        ones = np.ones_like(a_y)
        parts.append((CYLINDER, a_y, cap_arc + dz, cap_length + dz, ones,
                                     np.full_like(a_y, HALF_PI), np.full_like(a_y, pc + 1.0)))
    f = state.fields["free"]
    s_f, z_f = _arc_and_height(disc, system.free_map, f, state.a_t, prob.rim_area)
    a_f = material_map(system.free_map, disc.nodes, state.a_t, prob.rim_area)[0]
    z0, s0 = cap_length + max(lcyl, 0.0), cap_arc + max(lcyl, 0.0)
    parts.append((FREE, a_f[order], s0 + s_f[order], z0 + z_f[order], f[0][order],
                                 f[1][order], f[2][order]))
    profile = _profile_of_parts(prob, mu, parts)
    return Equilibrium(
        problem=prob, method="fe", internal_pressure_ratio=float(pc), cap_area=float(a_cap),
        cap_volume=float(cap_volume), cap_length=cap_length, free_area=float(prob.rim_area - state.a_t),
        free_volume=float(ev["volumes"]["free"]), free_length=float(z_f[disc.last]),
        free_reach=float(np.max(z_f)), rim_angle=float(f[1, disc.last]), rim_tension=float(f[2, disc.last]),
        profile=profile, info=info,
    )


# ---------------------------------------------------------------------------------------------
# driver: direct Newton, continuation in mu and in P_c
# ---------------------------------------------------------------------------------------------
# step halvings of Newton's line search within a continuation step: a predictor that needs more
# damping is too far from the path, and a shorter continuation step (a better predictor) is
# cheaper than searching along a poor direction (failed steps cost ~50 evaluations with 8)
CONTINUATION_BACKTRACKING = 2


def _continue(system: System, state: State, set_parameter, *, tol, max_iterations, history, describe,
              first_step=0.25, min_step=1.0 / 256, max_step=1.0):
    """Follow the solution along a path t in [0, 1] (state valid at t = 0) with adaptive steps.

    ``set_parameter(system, t)`` puts the path point into the system, ``describe(t)`` names it in
    the history. Each step starts Newton from a secant predictor (linear extrapolation of the last
    two converged points); a failed step is halved, a converged one lets the next step double (up
    to ``max_step``). The path is a path in mu (the system's ``mu`` at t); where it ends for a
    physical reason (:func:`femcapsule.families.classify_end`: the seal lost, the tension in the
    pipette vanishing) that end is raised as InfeasibleGeometry; NotConverged when the step falls
    below ``min_step`` for no physical reason.
    """
    t, dt = 0.0, first_step
    prev = None  # (t, u, sc) of the previous converged point
    set_parameter(system, 1.0)
    target = system.mu
    set_parameter(system, 0.0)
    points = [_path_point(system, state)]     # (mu, P_c or None, Lcyl) of the path so far
    parameter = families.shear_modulus(system.problem)
    rp = system.problem.pipette_radius_um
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
                                      stage=describe(t_next), backtracking=CONTINUATION_BACKTRACKING)
        except NotConverged as exc:
            dt *= 0.5
            if dt < min_step:
                end = families.classify_end(points, target, parameter, stalled_at=system.mu, rp_um=rp)
                if end is not None:
                    raise end.error() from None
                raise NotConverged(
                    f"FE continuation stalled at {describe(t)} (P_c = {state.pc:.6g}; next step to "
                    f"{describe(t_next)} failed: {exc})", history=exc.history) from None
            continue
        prev = (t, *system.pack(state))
        state, t = new_state, t_next
        points.append(_path_point(system, state))
        # the family ends where the cylinder length crosses zero (a solution exists only with
        # Lcyl >= 0: following it through unsealed shapes costs most of an infeasible solve and
        # reports nothing physical) or where P_c reaches -1
        end = families.classify_end(points[-2:], target, parameter, rp_um=rp) \
            if points[-1][2] < 0.0 or (points[-1][1] is not None and points[-1][1] <= -1.0) else None
        if end is not None:
            raise end.error()
        dt = min(2.0 * dt, max_step)
    return state, ev


def _path_point(system: System, state: State) -> tuple:
    """(mu, P_c, Lcyl) of a state on a continuation path; P_c is None where it is prescribed
    (the pressure-less paths), so that no rule of the tension in the pipette applies."""
    return (system.mu, state.pc if system.pc_fixed is None else None, _cylinder_length(state))


def _cylinder_length(state: State) -> float:
    return (state.a_t - state.a_cap) / TWO_PI


# a result whose error estimate exceeds both this multiple of the requested accuracy and
# UNUSABLE_ESTIMATE (relative) after refinement is not returned: it is not an answer
UNUSABLE_ACCURACY_FACTOR = 100.0
UNUSABLE_ESTIMATE = 1e-4
def _check_feasible(problem: Problem, state: State, ev) -> None:
    families.check_sealed(problem, state.pc, _cylinder_length(state))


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
            return state, ev, None
        # an unsealed equilibrium (another family): follow the start's family instead
    except NotConverged:
        pass
    errors = []
    # path 2: the start's family, volume-constrained up to the target mu, then along the volume
    # at that mu until P_c = 0 (or the family turns back before: a minimum of P_c > 0)
    try:
        system.pc_fixed = None
        system.volume_target = _total_volume(system, start)
        state, ev, _ = _reach_mu(system, start, start_mu, target_mu, tol=tol, max_iterations=max_iterations,
                                 stage_iterations=stage_iterations, history=history, direct=direct)
        return _pressureless_along_volume(system, state, tol=tol, max_iterations=stage_iterations,
                                          history=history) + (None,)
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
                         describe=lambda t: f"mu={start_mu + t * (target_mu - start_mu):.6g}, "
                                            f"pc={(1 - t) * pc0:.6g}") + (None,)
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

    Returns (state, ev, half) with ``half`` = (system, state, residual) of the coarse path's end
    when that mesh has half of ``system``'s elements (same order: :func:`_coarse_mesh`), else None.
    It is the comparison solution of the error estimate (:func:`_estimate_and_refine`), which then
    costs no solve of its own.
    """
    pc_fixed = system.pc_fixed
    system.mu = target_mu
    if target_mu == start_mu:
        try:
            return newton(system, start, tol=tol, max_iterations=max_iterations, history=history,
                          stage=f"mu={target_mu:.6g}")[:2] + (None,)
        except NotConverged:
            pass
    elif direct and system.disc.elements > COARSE_ELEMENTS:
        coarse = _coarse_continuation(system, start, start_mu, target_mu, tol=tol,
                                      stage_iterations=stage_iterations, history=history)
        system.mu, system.pc_fixed = target_mu, pc_fixed
        if coarse is not None:
            coarse_system, coarse_state, coarse_res = coarse
            guess = _transfer(coarse_system, coarse_state, system)
            try:
                state, ev, _ = newton(system, guess, tol=tol, max_iterations=max_iterations, history=history,
                                      stage=f"mu={target_mu:.6g}")
                if _same_family(state, coarse_state, system.problem):
                    half = coarse if (coarse_system.disc.order == system.disc.order
                                      and 2 * coarse_system.disc.elements == system.disc.elements) else None
                    return state, ev, half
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
                     describe=lambda t: f"mu={start_mu + t * (target_mu - start_mu):.6g}",
                     min_step=min_step) + (None,)


# the coarse mesh of the family-following continuation (P2, elements per region), its largest
# step in mu (absolute) and its Newton tolerance (the coarse state only has to start the fine
# Newton in the right basin: its own discretisation error is ~1e-4)
COARSE_ELEMENTS = 8
COARSE_MAX_DMU = 0.5  # a step needing more than COARSE_CORRECTOR_ITERATIONS is halved
# a short path (at most this many steps of COARSE_MAX_DMU) on a P2 mesh of up to 2 FUSED_MAX_ELEMENTS
# elements is followed on half that mesh instead: its end is then also the error estimate's
# comparison solution (one solve less than P2/8 path + half-mesh re-solve)
FUSED_MAX_STEPS = 2
FUSED_MAX_ELEMENTS = 32
COARSE_TOL = 1e-4
COARSE_CORRECTOR_ITERATIONS = 4
# relative agreement of a fine solution with the coarse continuation's end (the coarse P2/8 error
# is ~1e-4 on the red cell; distinct families differ by O(0.1 - 1))
FAMILY_RTOL = 1e-2


def _coarse_continuation(system: System, start: State, start_mu: float, target_mu: float, *, tol,
                         stage_iterations, history):
    """Continue ``start`` (valid at start_mu) to target_mu on the P2 mesh of COARSE_ELEMENTS
    elements (same maps, P_c mode and volume target as ``system``): Euler-Newton, i.e. steps
    <= COARSE_MAX_DMU in mu from the tangent predictor u + dmu du/dmu (J du/dmu = -dR/dmu, exact:
    the residual is affine in mu), each corrected by Newton to COARSE_TOL.

    Step control keeps the path on its family: a step is accepted only if its corrector converges
    in at most COARSE_CORRECTOR_ITERATIONS full (undamped) Newton steps -- a predictor that is off
    the path, the way a jump reaches another family, needs more or needs damping (observed: 6-9
    iterations to the wrong family near Dc = 2 Rp, 1-2 on the path). A rejected step is halved
    (down to 1/64 of the first), an easy one (<= 1 iteration) lets the next one double.

    The mesh is :func:`_coarse_mesh`'s: P2/COARSE_ELEMENTS, or half of ``system``'s mesh on short
    paths (the end then doubles as the error estimate's comparison solution).

    Returns (coarse_system, coarse_state, residual) or None when the coarse path fails (on so coarse
    a mesh a failure is no verdict: the caller continues on its own mesh). Costs ~1-3 ms on smooth paths."""
    span = target_mu - start_mu
    steps_needed = max(1, math.ceil(abs(span) / COARSE_MAX_DMU))
    order, elements = _coarse_mesh(system.disc, steps_needed)
    coarse = _clone_system(system, discretization(order, elements))
    coarse.pc_fixed = system.pc_fixed
    loose = max(tol, COARSE_TOL)
    max_step = span / steps_needed
    step = max_step
    min_step = abs(max_step) / 64.0
    label = f"coarse P{order}/{elements}"
    try:
        coarse.mu = start_mu
        # the start is not corrected on its own: its Newton correction and the tangent share one
        # factorisation, and the step's Newton corrects both
        state = coarse.unpack(*coarse.pack(_transfer(system, start, coarse)), start)
        ev = coarse.evaluate(state)
        corrected = False
        mu = start_mu
        while mu != target_mu:
            dmu = step if abs(step) < abs(target_mu - mu) else target_mu - mu
            u, sc = coarse.pack(state)
            zeros = np.zeros(ev["scalar"].size)
            if corrected:
                du, ds = bordered_solve(ev, coarse.mu_derivative(ev), zeros)
            else:   # Newton correction and tangent from one factorisation
                du2, ds2 = bordered_solve(ev, np.column_stack([ev["field"], coarse.mu_derivative(ev)]),
                                          np.column_stack([ev["scalar"], zeros]))
                u, sc = u - du2[:, 0], sc - ds2[:, 0]
                du, ds = du2[:, 1], ds2[:, 1]
            coarse.mu = mu + dmu
            stage = f"{label}, mu={mu + dmu:.6g}"
            begin = len(history)
            try:
                new_state, new_ev, _ = newton(coarse, coarse.unpack(u - dmu * du, sc - dmu * ds, state), tol=loose,
                                              max_iterations=COARSE_CORRECTOR_ITERATIONS, history=history, stage=stage,
                                              backtracking=0)
                steps = [h["damping"] for h in history[begin:] if h["damping"] > 0]
                if any(d != 1.0 for d in steps):
                    raise NotConverged(f"damped corrector at {stage}")
            except NotConverged:
                step *= 0.5
                if abs(step) < min_step:
                    return None
                coarse.mu = mu
                continue
            state, ev = new_state, new_ev
            mu += dmu
            corrected = True
            if coarse.pc_fixed is None and state.pc <= -1.0:
                return None
            if len(steps) <= 1:
                step = max_step if abs(2.0 * step) >= abs(max_step) else 2.0 * step
        res = history[-1]["residual"]     # the last corrector's final residual
    except (NotConverged, RuntimeError, np.linalg.LinAlgError, ValueError):
        return None
    return coarse, state, res


def _coarse_mesh(disc: Discretization, steps: int) -> tuple:
    """(order, elements) of the coarse continuation for the fine mesh ``disc`` and a path of
    ``steps`` steps: half of ``disc`` (same order) when the path is short and that mesh small, else
    P2/COARSE_ELEMENTS."""
    half = disc.elements // 2
    if (steps <= FUSED_MAX_STEPS and disc.order == 2 and disc.elements % 2 == 0
            and COARSE_ELEMENTS <= half <= FUSED_MAX_ELEMENTS):
        return disc.order, half
    return 2, COARSE_ELEMENTS


def _same_family(state: State, coarse_state: State, problem: Problem) -> bool:
    """Does the fine solution ``state`` continue the coarse one (P_c, a_cap, a_t within FAMILY_RTOL)?"""
    scale = max(float(problem.area), 1.0)
    return (abs(state.pc - coarse_state.pc) <= FAMILY_RTOL * (1.0 + abs(coarse_state.pc))
            and abs(state.a_t - coarse_state.a_t) <= FAMILY_RTOL * scale
            and abs(state.a_cap - coarse_state.a_cap) <= FAMILY_RTOL * scale)


def _start_maps(eq0: Equilibrium, mesh: str) -> tuple:
    """The free-region maps to try from start ``eq0`` (None = uniform). With mesh="auto", a start
    that fails on its graded map is retried on the uniform one: the map is built from the start's
    shape, which for a pressure-less problem (volume free) can be far from the solution's and lead
    Newton to another, unsealed equilibrium."""
    free_map = None
    if mesh != "uniform":
        free_map = graded_map_for(eq0, threshold=3.0 if mesh == "auto" else 1.0)
    return (free_map,) + ((None,) if free_map is not None and mesh == "auto" else ())


@functools.lru_cache(maxsize=32)
def _fluid_plan(problem: Problem, mesh: str) -> tuple:
    """((fluid equilibrium, maps to try), ...) for every fluid start of ``problem`` (cached: the
    equilibria and maps are only read)."""
    return tuple((e, _start_maps(e, mesh)) for e in _fluid_starts(problem))


@functools.lru_cache(maxsize=64)
def _fluid_start_state(problem: Problem, mesh: str, index: int, map_index: int, order: int, elements: int) -> State:
    """The fluid start ``index`` of :func:`_fluid_plan` on its map ``map_index`` and the nodes of
    discretization(order, elements) (cached: callers copy it)."""
    eq0, maps = _fluid_plan(problem, mesh)[index]
    return state_from_equilibrium(eq0, discretization(order, elements), problem, free_map=maps[map_index])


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


def _solution_quantities(system: System, state: State) -> dict:
    """The ESTIMATED_QUANTITIES of a solution without building its Profile (same arithmetic as
    :func:`build_equilibrium` followed by the Equilibrium properties; for the comparison meshes)."""
    prob, disc = system.problem, system.disc
    if system.cap == "free":
        _, z_c = _arc_and_height(disc, CAP_MAP, state.fields["cap"], 0.0, state.a_cap)
        cap_length, a_cap = float(z_c[disc.last]), state.a_cap
    else:
        cap_length, a_cap = 1.0, HEMISPHERE_AREA
    f = state.fields["free"]
    _, z_f = _arc_and_height(disc, system.free_map, f, state.a_t, prob.rim_area)
    free_area = float(prob.rim_area - state.a_t)
    lcyl = (prob.rim_area - free_area - float(a_cap)) / TWO_PI      # as Equilibrium.cylinder_length
    if -1e-12 * prob.area < lcyl < 0.0:
        lcyl = 0.0
    return {"internal_pressure_ratio": float(state.pc),
            "length": cap_length + lcyl + max(float(np.max(z_f)), float(z_f[disc.last])),
            "contact_angle": math.pi - abs(float(f[1, disc.last]) - prob.contact_half_angle),
            "rim_tension": float(f[2, disc.last])}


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
    injection when the new nodes are a subset (coarser mesh), cubic splines otherwise (P1: linear).
    Small meshes apply the spline as a cached matrix (:func:`_transfer_plan`: the spline is linear
    in the nodal values)."""
    src, dst = system.disc, new_system.disc
    kind, data = _transfer_plan(src.order, src.elements, dst.order, dst.elements)
    if kind == "inject":
        fields = {name: f[:, data] for name, f in state.fields.items()}
    elif kind == "matrix":
        fields = {name: f @ data for name, f in state.fields.items()}
    else:
        xs = src.nodes[src.node_order]
        fields = {name: np.array([np.interp(dst.nodes, xs, row[src.node_order]) if src.order == 1
                                  else CubicSpline(xs, row[src.node_order])(dst.nodes) for row in f])
                  for name, f in state.fields.items()}
    return State(fields, state.a_cap, state.a_t, state.pc)


TRANSFER_MATRIX_MAX_DOFS = 300


@functools.lru_cache(maxsize=64)
def _transfer_plan(src_order: int, src_elements: int, dst_order: int, dst_elements: int):
    """("inject", source dof of every new node) | ("matrix", (ndof_src, ndof_dst) M with
    values_dst = values_src @ M, for meshes up to TRANSFER_MATRIX_MAX_DOFS) | ("direct", None)."""
    src, dst = discretization(src_order, src_elements), discretization(dst_order, dst_elements)
    xs = src.nodes[src.node_order]
    pos = np.clip(np.searchsorted(xs, dst.nodes - 1e-12), 0, xs.size - 1)
    if np.all(np.abs(xs[pos] - dst.nodes) <= 1e-12):
        return "inject", src.node_order[pos]
    if max(src.ndof, dst.ndof) > TRANSFER_MATRIX_MAX_DOFS:
        return "direct", None
    unit = np.eye(src.ndof)
    if src.order == 1:
        sorted_rows = np.array([np.interp(dst.nodes, xs, row) for row in unit])
    else:
        sorted_rows = CubicSpline(xs, unit, axis=1)(dst.nodes)     # row k: the spline of e_k
    matrix = np.zeros((src.ndof, dst.ndof))
    matrix[src.node_order] = sorted_rows
    return "matrix", matrix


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


def _estimate_and_refine(system: System, state: State, ev, *, tol, accuracy, max_elements, history, half=None):
    """A posteriori error estimate of the solution (Richardson from the mesh with half the elements,
    or from the previous mesh when refining) and automatic refinement until it is <= ``accuracy``.

    ``half``: (system, state, residual) already solved on the half mesh (the coarse continuation's
    end, :func:`_reach_mu`), used as the comparison solution (polished by Newton first if its
    residual is above the estimate's tolerance) instead of re-solving from ``state``.

    Returns (system, state, ev, report, equilibrium) with report = {"error_estimate", "error_estimates",
    "refinements", "warnings"}. ``accuracy`` None: estimate only, no refinement.
    """
    order = system.disc.order
    warnings: list = []
    refinements = [system.disc.elements]
    # the comparison solution only has to be accurate to a fraction of the difference it measures,
    # |Q_N - Q_N/2| = (2^2k - 1) e: an algebraic error ~ accuracy moves the estimate by < accuracy / 15
    estimate_tol = max(tol, min(accuracy, 1e-6) if accuracy is not None else 1e-9)
    fine_eq = build_equilibrium(system, state, ev, {})
    fine_q = _quantities(fine_eq)
    estimates = None
    n = system.disc.elements
    if n >= 2 and n % 2 == 0:
        try:
            label = f"error estimate, {n // 2} elements"
            if half is not None and half[0].disc.elements * 2 == n and half[0].disc.order == order:
                half_system, half_state, half_res = half
                if half_res > estimate_tol:
                    half_state = newton(half_system, half_state, tol=estimate_tol, max_iterations=15,
                                        history=history, stage=label)[0]
            else:
                half_system, half_state, _ = _resolve(system, state, discretization(order, n // 2), tol=estimate_tol,
                                                      history=history, label=label)
            coarse_q = _solution_quantities(half_system, half_state)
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
        grading_ratio, error_estimate, error_estimates, accuracy, refinements, warnings, assembly};
        ``history`` is a list of dicts (stage, iteration, residual, step, damping);
        ``error_estimate`` is the max relative estimate (None if it could not be formed);
        ``warnings`` is a list of strings (accuracy not reached), empty when all is well;
        ``assembly`` is "compiled" (numba) or "numpy" (:data:`ASSEMBLY`).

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
        # the fluid starts (cmc, maps, interpolation) depend on the problem only: cached
        plan = _fluid_plan(problem, mesh)
        starts = [(e, 0.0, e.info.get("branch"), maps, index) for index, (e, maps) in enumerate(plan)]
    else:
        initial = initial if isinstance(initial, (list, tuple)) else [initial]
        starts = [(e, float(e.problem.mu), e.info.get("branch"), _start_maps(e, mesh), None) for e in initial]
    solutions, failures = [], []
    for eq0, mu0, branch, maps, index in starts:
        for map_index, free_map in enumerate(maps):
            history: list = []
            system = System(problem, disc, cap, mu0, free_map=free_map)
            try:
                if index is None:
                    start = state_from_equilibrium(eq0, disc, problem, free_map=free_map)
                else:
                    start = _fluid_start_state(problem, mesh, index, map_index, order, elements).copy()
                if cap == "hemisphere":
                    start.a_cap = HEMISPHERE_AREA
                state, ev, half = _solve_from(problem, system, start, mu0, tol=tol, max_iterations=max_iterations,
                                              history=history, direct=len(starts) == 1)
                _check_feasible(problem, state, ev)
                solve_stage = history[-1]["stage"]
                system, state, ev, report, final_eq = _estimate_and_refine(
                    system, state, ev, tol=tol, accuracy=accuracy, max_elements=max_elements, history=history,
                    half=half)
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
            "assembly": ASSEMBLY,
            **report,
        }
        if branch is not None:
            info["branch"] = branch
        estimate = info.get("error_estimate")
        if accuracy is not None and estimate is not None and estimate > max(UNUSABLE_ACCURACY_FACTOR * accuracy,
                                                                            UNUSABLE_ESTIMATE):
            # even the finest mesh leaves an error estimate far above the target: not an answer
            failures.append(NotConverged(
                f"FE result rejected: discretisation error estimate {estimate:.2g} stays above "
                f"{max(UNUSABLE_ACCURACY_FACTOR * accuracy, UNUSABLE_ESTIMATE):.2g} at "
                f"{system.disc.elements} elements per region (P_c = {final_eq.internal_pressure_ratio:.6g})",
                history=[h["residual"] for h in history]))
            continue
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
