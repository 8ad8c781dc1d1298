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



TRIAL_ELEMENTS = {1: ElementLineP1, 2: ElementLineP2}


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

