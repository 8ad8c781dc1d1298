"""The discretisation of the reference interval xi in [0, 1], built once per (order, elements).

Every region of the membrane is mapped onto xi in [0, 1] (:mod:`femcapsule.fe.maps`), so one
uniform mesh serves every region and every Newton iterate: :class:`Discretization` holds the
scikit-fem mesh and bases (trial space V_k, continuous Lagrange; test space W_{k-1},
discontinuous, one degree lower) and the quadrature arrays; :class:`Kernels` the
element-independent products of basis values and weights that the assembly multiplies by the
pointwise coefficients. Both are cached (``functools.lru_cache``) and only read.

Non-spherical references (the Evans-Fung disc) are evaluated through the verified Chebyshev proxy
of r0(a)^2 of :func:`femcapsule.geometry.fast_reference`: the exact map needs Newton iterations
per call and the assembly calls it at every quadrature point of every iterate.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from skfem import CellBasis, ElementDG, ElementLineP0, ElementLineP1, ElementLineP2, MeshLine
from skfem.element.element_h1 import ElementH1
from skfem.refdom import RefLine


class ElementLineLagrange(ElementH1):
    """Continuous Lagrange element of order ``p`` on the line, nodes equispaced in the element.

    Why not scikit-fem's ``ElementLinePp``: its interior functions are integrated Legendre
    polynomials (hierarchical), so its interior dofs are not values of the field, while the
    solver reads nodal values everywhere (boundary rows, the start's interpolation onto the
    nodes, the profile at the nodes, transfers between meshes). The same space, a nodal basis.
    Equispaced nodes: the nodes of a mesh are a subset of those of the twice finer one (a
    coarse-mesh state is an exact injection, :func:`femcapsule.fe.starts.transfer`), and for
    p <= 4 their Lebesgue constant (<= 3.1) is harmless.

    Local dofs in scikit-fem's order: the left vertex (t = 0), the right vertex (t = 1), then the
    interior nodes t = 1/p, ..., (p - 1)/p. Failure mode: ``p < 1`` raises ValueError.
    """

    nodal_dofs = 1
    refdom = RefLine

    def __init__(self, p: int):
        if int(p) != p or p < 1:
            raise ValueError(f"Lagrange order must be a positive integer, got {p!r}")
        p = int(p)
        self.p = p
        self.maxdeg = p
        self.interior_dofs = p - 1
        self.dofnames = ["u"] * (p + 1)
        self.nodes_t = np.concatenate([[0.0, 1.0], np.arange(1, p) / p])
        self.doflocs = self.nodes_t[:, None]
        # monomial coefficients of each Lagrange polynomial (exact enough for p <= 6: the
        # Vandermonde matrix of equispaced points on [0, 1] has condition number < 1e5)
        vander = np.vander(self.nodes_t, p + 1, increasing=True)
        self._coef = np.linalg.solve(vander, np.eye(p + 1))          # column i: basis i
        self._dcoef = self._coef[1:] * np.arange(1, p + 1)[:, None]

    def lbasis(self, X, i):
        if not 0 <= i <= self.p:
            self._index_error()
        x = X[0]
        phi = np.polynomial.polynomial.polyval(x, self._coef[:, i])
        dphi = np.polynomial.polynomial.polyval(x, self._dcoef[:, i])
        return phi, np.array([dphi])


def _trial_element(order: int):
    """V_k: scikit-fem's own P1 and P2 (the default path, unchanged), the nodal P_k above for k >= 3."""
    return {1: ElementLineP1, 2: ElementLineP2}[order]() if order <= 2 else ElementLineLagrange(order)


def _test_element(order: int):
    """W_{k-1}: discontinuous, one degree lower than the trial space."""
    if order == 1:
        return ElementLineP0()
    return ElementDG(ElementLineP1() if order == 2 else _trial_element(order - 1))


# the Lagrange orders the solver accepts (P1, P2: scikit-fem's elements; P3, P4: ElementLineLagrange)
ORDERS = (1, 2, 3, 4)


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
    """The cached :class:`Discretization` for Lagrange order 1 to 4 (:data:`ORDERS`) and
    ``elements`` >= 1 cells. ValueError for another order or a non-positive element count."""
    if order not in ORDERS or isinstance(order, bool):
        raise ValueError(f"order must be one of {ORDERS}, got {order!r}")
    order = int(order)
    if int(elements) != elements or elements < 1:
        raise ValueError(f"elements must be a positive integer, got {elements!r}")
    elements = int(elements)
    mesh = MeshLine(np.linspace(0.0, 1.0, elements + 1))
    trial_element = _trial_element(order)
    test_element = _test_element(order)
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
    # the assembly (femcapsule.fe.assembly) relies on this numbering: the vertices are the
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


# ---------------------------------------------------------------------------------------------
# one free-membrane region: residuals of (K), (N), (F) and their exact derivatives
# ---------------------------------------------------------------------------------------------
CAP_MAP, FREE_MAP = "cap", "free"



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
    pair_grad_value_sum : (nv nu,)   sum_q w_q phi_i' v_j: the block of a constant coefficient of a derivative.
    map_cache : dict   (g, g_xi) of region-map tuples (:func:`femcapsule.fe.maps.maps_at_quadrature`).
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
    pair_grad_value_sum: np.ndarray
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
        pair_grad_value_sum=grad_value.sum(axis=0),
        map_cache={}, psi_left=disc.psi_ends[:, 0].copy(), psi_right=disc.psi_ends[:, 1].copy(),
    )

