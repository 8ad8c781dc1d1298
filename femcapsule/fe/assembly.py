"""Element loops of the assembly: the rows (K), (N), (F), the volume and their exact derivatives on
every region at once, from the pointwise math of :mod:`femcapsule.fe.forms`.

Two implementations of the same loops, selected per call by ``assembly``:

* "numpy": vectorised over regions, elements and quadrature points. The pointwise functions run
  on (R, N, nq) arrays; the projections onto the test functions are products with the
  element-independent :class:`~femcapsule.fe.discretization.Kernels` (one BLAS call per group of
  coefficients instead of one einsum per block).
* "compiled": numba loops (:mod:`femcapsule.fe.compiled`) calling the same pointwise functions
  compiled; imported only when selected (:mod:`femcapsule.fe.numba_policy` says when).

The two agree to round-off (``tests/test_fe.py``: 1e-13 on every array). An evaluation is split
in two: :func:`residual` (rows, volumes, smallest radius) and :func:`jacobian` (derivatives),
so that a converged Newton iterate, whose Jacobian is never used, pays for its residual only.
Both rely on the dof numbering :func:`~femcapsule.fe.discretization.discretization` checks
(test dofs element by element, the vertices are dofs 0..N along xi).

Units: as the package (lengths / Rp, areas / Rp^2, tensions / (Pp Rp / 2)); rows are scaled by
1/h, so residuals are pointwise-sized. Failure modes: a non-positive radius at a quadrature point
(a failed Newton iterate) makes the rows and the volume NaN in both loops alike, and
``min_radius`` reports it; nothing raises.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from . import forms, numba_policy
from .discretization import Discretization, discretization, kernels
from .forms import (A0, A1, FIELDS, FR, FTAU, FTHETA, JACOBIAN_BLOCKS, KR, KTHETA, NR, NTAU, NTHETA, TAU, THETA, F, K,
                    N, P, R)
from .maps import maps_at_quadrature

N_FIELDS = len(FIELDS)
assert THETA == R + 1      # the volume's derivatives are stored as one slice of (r, theta)
# the numpy assembly multiplies the blocks before FR by value kernels, from FR on by gradient kernels
assert JACOBIAN_BLOCKS[FR:] == ((F, R), (F, THETA), (F, TAU)) and all(eq != F for eq, _ in JACOBIAN_BLOCKS[:FR])


@dataclass
class RegionTerms:
    """Residual rows of one region and their derivatives (see :func:`regions_terms`)."""

    res: np.ndarray          # (3, ntest): K, N, F rows (scaled by 1/h)
    blocks: np.ndarray       # (len(JACOBIAN_BLOCKS), N, nv * nu) local matrices (quadrature part), [j, i] order
    f_ends: np.ndarray       # (2, 3, N): dF/d(r, theta, tau) / h at the left/right vertex of each element
    d_a0: np.ndarray         # (3, ntest) d res / d a0
    d_a1: np.ndarray         # (3, ntest) d res / d a1
    d_p: np.ndarray          # (3, ntest) d res / d p
    d_mu: np.ndarray         # (ntest,) d res_N / d mu (the residuals are affine in mu)
    volume: float
    d_volume: np.ndarray     # (3, ndof) dV / d(r, theta, tau) nodal
    d_volume_a0: float
    d_volume_a1: float
    min_radius: float


def region_terms(disc: Discretization, kind, fields: np.ndarray, a0: float, a1: float, p: float, mu: float,
                 reference, assembly: str | None = None) -> RegionTerms:
    """:class:`RegionTerms` of one region (``fields``: (3, ndof) nodal r, theta, tau): one region of
    :func:`regions_terms`."""
    return regions_terms(disc, (kind,), np.asarray(fields, dtype=float)[None], (a0,), (a1,), (p,), mu, reference,
                         assembly=assembly)[0]


def regions_terms(disc: Discretization, kinds: tuple, fields: np.ndarray, a0, a1, p, mu: float, reference,
                  assembly: str | None = None) -> list:
    """:class:`RegionTerms` of R regions at once.

    ``kinds``: R region maps (CAP_MAP, FREE_MAP or a GradedMap); ``fields``: (R, 3, ndof) nodal r,
    theta, tau; ``a0``, ``a1``, ``p``: R numbers each (material interval and twice the pressure
    difference); ``assembly``: "numpy" or "compiled" (default: :func:`numba_policy.choose`). Rows are
    scaled by 1/h (so residuals are pointwise-sized). Returns R RegionTerms (views into shared arrays).
    """
    assembly = assembly or numba_policy.choose()
    return region_terms_list(jacobian(residual(disc, kinds, fields, a0, a1, p, mu, reference, assembly)))


def region_terms_list(j: dict) -> list:
    """The R RegionTerms of :func:`jacobian`'s arrays (views)."""
    derivs, dv_dax = j["derivs"], j["dv_dax"]
    return [RegionTerms(res=j["res"][i], blocks=j["blocks"][i], f_ends=j["f_ends"][i], d_a0=derivs[i, A0],
                        d_a1=derivs[i, A1], d_p=derivs[i, P], d_mu=j["d_mu"][i], volume=float(j["volume"][i]),
                        d_volume=j["d_volume"][i], d_volume_a0=-float(dv_dax[i]), d_volume_a1=float(dv_dax[i]),
                        min_radius=float(j["min_radius"][i]))
            for i in range(len(derivs))]


def residual(disc: Discretization, kinds: tuple, fields: np.ndarray, a0, a1, p, mu: float, reference,
             assembly: str) -> dict:
    """The residual rows ``res`` (R, 3, ntest), ``volume`` (R,) and ``min_radius`` (R,) of R regions
    (arguments as :func:`regions_terms`), in a dict that is also the argument of :func:`jacobian`
    (it keeps what the derivatives need)."""
    numba_policy.account(assembly, len(kinds) * disc.elements, jacobian=False)
    ker = kernels(disc.order, disc.elements)
    n_reg = len(kinds)
    fields = np.ascontiguousarray(fields, dtype=float)
    a0 = np.array(a0, dtype=float).reshape(n_reg)
    span = np.array(a1, dtype=float).reshape(n_reg) - a0
    p = np.array(p, dtype=float).reshape(n_reg)
    g, gx = maps_at_quadrature(ker, tuple(kinds))
    a = a0.reshape(n_reg, 1, 1) + span.reshape(n_reg, 1, 1) * g
    q = dict(assembly=assembly, disc=disc, ker=ker, fields=fields, g=g, gx=gx, a=a, span=span, p=p, mu=float(mu),
             r0sq=reference.radius_squared(a), reference=reference)
    if assembly == "compiled":
        _compiled_residual(q)
    else:
        _numpy_residual(q)
    return q


def jacobian(q: dict) -> dict:
    """The exact derivatives of :func:`residual`'s rows and volumes: the arrays of the R
    RegionTerms stacked over regions ("res", "blocks", "f_ends", "derivs" (R, parameter A0/A1/P,
    row, ntest), "d_mu", "volume", "d_volume", "dv_dax", "min_radius"; :func:`region_terms_list`)."""
    numba_policy.account(q["assembly"], len(q["fields"]) * q["disc"].elements, jacobian=True)
    q["dr0sq"] = q["reference"].d_radius_squared(q["a"])
    out = _compiled_jacobian(q) if q["assembly"] == "compiled" else _numpy_jacobian(q)
    out.update(res=q["res"], volume=q["volume"], min_radius=q["min_radius"])
    return out


# ---- numpy ---------------------------------------------------------------------------------
def _numpy_residual(q: dict) -> None:
    disc, ker, fields, p, mu = q["disc"], q["ker"], q["fields"], q["p"], q["mu"]
    n_reg = fields.shape[0]
    n_el, nq = ker.xi.shape
    loc = fields[:, :, ker.trial_index].reshape(n_reg, N_FIELDS, n_el, -1)    # (R, 3, N, nu)
    both = loc @ ker.values                                                   # (R, 3, N, 2 nq)
    values, grads = both[..., :nq], both[..., nq:]
    r = values[:, R]
    min_radius = r.min(axis=(1, 2))
    if min_radius.min() <= 0:
        r = np.where(r > 0, r, np.nan)      # a non-positive radius is a failed iterate
    p_q = p[:, None, None]
    point = (r, values[:, THETA], values[:, TAU], grads[:, R], grads[:, THETA], q["span"][:, None, None] * q["gx"],
             q["r0sq"])
    kinematics, normal, axial, volume = forms.weak_form(*point, mu, p_q)

    # projections onto the test functions (N, nv), element-major = test dof order
    res = np.empty((n_reg, 3, disc.ntest))
    by_element = res.reshape(n_reg, 3, n_el, -1)
    np.matmul(kinematics, ker.project_value, out=by_element[:, K])
    np.matmul(normal, ker.project_value, out=by_element[:, N])
    # (F): [F psi]_e / h at the exact vertex values (vertices = dofs 0..N) minus int F v_xi
    vertex = fields[:, :, :n_el + 1]
    f_v = forms.axial_force(vertex[:, R], vertex[:, THETA], vertex[:, TAU], p[:, None])
    np.subtract(_ends(f_v, ker, disc.h), axial @ ker.project_grad, out=by_element[:, F])
    q.update(point=point, vertex=vertex, res=res, volume=(volume @ ker.dx).sum(axis=1), min_radius=min_radius)


def _ends(f_v: np.ndarray, ker, h: float) -> np.ndarray:
    """(R, N, nv): [f psi_j]_e / h = (f(right) psi_j(1) - f(left) psi_j(0)) / h from vertex values f_v (R, N + 1)."""
    return (f_v[:, 1:, None] * ker.psi_right - f_v[:, :-1, None] * ker.psi_left) * (1.0 / h)


def _add_gradient_term(block: np.ndarray, coefficient, ker) -> None:
    """block += int c phi_i' v_j (a constant c: its element-independent kernel)."""
    if np.ndim(coefficient) == 0:
        block += ker.pair_grad_value_sum if coefficient == 1.0 else coefficient * ker.pair_grad_value_sum
    else:
        block += coefficient @ ker.pair_grad_value


def _numpy_jacobian(q: dict) -> dict:
    disc, ker, fields, p = q["disc"], q["ker"], q["fields"], q["p"]
    n_reg = fields.shape[0]
    n_el, nq = ker.xi.shape
    g, gx = q["g"], q["gx"]
    (k_r, k_th, k_rxi, k_axi, n_r, n_th, n_tau, n_thxi, n_a, n_axi, n_p, n_mu,
     f_r, f_th, f_tau, f_p, v_r, v_th, v_axi) = forms.weak_form_derivatives(*q["point"], q["dr0sq"], q["mu"],
                                                                            p[:, None, None])
    # local matrices: value coefficients times the kernels, written into one buffer
    coef = np.empty((n_reg, len(JACOBIAN_BLOCKS), n_el, nq))
    for block, c in ((KR, k_r), (KTHETA, k_th), (NR, n_r), (NTHETA, n_th), (NTAU, n_tau), (FR, f_r),
                     (FTHETA, f_th), (FTAU, f_tau)):
        coef[:, block] = c
    blocks = np.empty((n_reg, len(JACOBIAN_BLOCKS), n_el, ker.pair_value_value.shape[1]))
    np.matmul(coef[:, :FR], ker.pair_value_value, out=blocks[:, :FR])
    _add_gradient_term(blocks[:, KR], k_rxi, ker)
    _add_gradient_term(blocks[:, NTHETA], n_thxi, ker)
    np.matmul(coef[:, FR:], ker.pair_value_grad, out=blocks[:, FR:])
    np.negative(blocks[:, FR:], out=blocks[:, FR:])              # (F) interior: - int F v_xi

    # d/d(a0, a1, p) of the rows K, N, F (a = a0 + (a1 - a0) g, a_xi = (a1 - a0) g_xi), d/d mu of N
    ntest = disc.ntest
    integrands = np.empty((n_reg, 6, n_el, nq))
    np.multiply(k_axi, gx, out=integrands[:, 1])
    np.negative(integrands[:, 1], out=integrands[:, 0])
    n_a_g, n_axi_gx = n_a * g, n_axi * gx
    integrands[:, 2] = n_a - n_a_g - n_axi_gx
    np.add(n_a_g, n_axi_gx, out=integrands[:, 3])
    integrands[:, 4] = n_p
    integrands[:, 5] = n_mu
    proj = (integrands @ ker.project_value).reshape(n_reg, 6, ntest)
    derivs = np.zeros((n_reg, 3, 3, ntest))
    derivs[:, A0, K], derivs[:, A1, K] = proj[:, 0], proj[:, 1]
    derivs[:, A0, N], derivs[:, A1, N], derivs[:, P, N] = proj[:, 2], proj[:, 3], proj[:, 4]
    vertex = q["vertex"]
    fv_r, fv_th, fv_tau, fv_p = forms.axial_force_derivatives(vertex[:, R], vertex[:, THETA], vertex[:, TAU],
                                                              p[:, None])
    np.subtract(_ends(fv_p, ker, disc.h), f_p @ ker.project_grad, out=derivs[:, P, F].reshape(n_reg, n_el, -1))

    # dF/d(r, theta, tau) at the vertices, scaled by 1/h, at each element's left/right end
    inv_h = 1.0 / disc.h
    f_v = np.empty((n_reg, N_FIELDS, n_el + 1))
    f_v[:, R], f_v[:, THETA], f_v[:, TAU] = fv_r, fv_th, fv_tau
    f_ends = np.empty((n_reg, 2, N_FIELDS, n_el))
    np.multiply(f_v[:, :, :n_el], inv_h, out=f_ends[:, 0])
    np.multiply(f_v[:, :, 1:], inv_h, out=f_ends[:, 1])

    # the volume: d/d(nodal r, theta) (scattered onto the trial dofs) and d/d(a1 - a0)
    dv_coef = np.empty((n_reg, 2, n_el, nq))
    dv_coef[:, 0], dv_coef[:, 1] = v_r, v_th
    dv_loc = dv_coef @ ker.volume_value                # (R, 2, N, nu)
    nd = disc.ndof
    d_volume = np.zeros((n_reg, N_FIELDS, nd))
    index = _volume_scatter(disc.order, disc.elements, n_reg)
    scattered = np.bincount(index, weights=dv_loc.ravel(), minlength=2 * n_reg * nd)
    d_volume[:, R:THETA + 1] = scattered.reshape(n_reg, 2, nd)
    dv_dax = ((v_axi * gx) @ ker.dx).sum(axis=1)
    return dict(blocks=blocks, f_ends=f_ends, derivs=derivs, d_mu=proj[:, 5], d_volume=d_volume, dv_dax=dv_dax)


@functools.lru_cache(maxsize=64)
def _volume_scatter(order: int, elements: int, n_reg: int) -> np.ndarray:
    """Flat (region, field r/theta, trial dof) index of every local volume derivative (for np.bincount;
    the volume does not depend on tau, and r, theta are adjacent fields)."""
    ker, nd = kernels(order, elements), discretization(order, elements).ndof
    return (np.arange(2 * n_reg)[:, None] * nd + ker.trial_index).ravel()


# ---- compiled ------------------------------------------------------------------------------
@functools.cache
def _compiled():
    """The module of the compiled loops (imported on first use: it imports numba)."""
    from . import compiled

    return compiled


def _compiled_residual(q: dict) -> None:
    compiled = _compiled()
    disc, ker, fields = q["disc"], q["ker"], q["fields"]
    n_reg = fields.shape[0]
    q["r0sq"] = np.ascontiguousarray(q["r0sq"])
    res = np.empty((n_reg, 3, disc.ntest))
    volume, min_radius = np.empty(n_reg), np.empty(n_reg)
    compiled.residual(fields, ker.trial_index, ker.values, q["g"], q["gx"], q["span"], q["p"],
                      q["r0sq"], q["mu"], ker.project_value, ker.project_grad, ker.psi_left, ker.psi_right,
                      1.0 / disc.h, ker.dx, res, volume, min_radius)
    q.update(res=res, volume=volume, min_radius=min_radius)


def _compiled_jacobian(q: dict) -> dict:
    compiled = _compiled()
    disc, ker, fields = q["disc"], q["ker"], q["fields"]
    n_reg, n_el = fields.shape[0], disc.elements
    blocks = np.empty((n_reg, len(JACOBIAN_BLOCKS), n_el, ker.pair_value_value.shape[1]))
    f_ends = np.empty((n_reg, 2, N_FIELDS, n_el))
    derivs = np.empty((n_reg, 3, 3, disc.ntest))
    d_mu = np.empty((n_reg, disc.ntest))
    d_volume = np.empty((n_reg, N_FIELDS, disc.ndof))
    dv_dax = np.empty(n_reg)
    compiled.jacobian(fields, ker.trial_index, ker.values, q["g"], q["gx"], q["span"], q["p"], q["r0sq"],
                      np.ascontiguousarray(q["dr0sq"]), q["mu"], ker.pair_value_value, ker.pair_grad_value,
                      ker.pair_value_grad, ker.project_value, ker.project_grad, ker.volume_value, ker.psi_left,
                      ker.psi_right, 1.0 / disc.h, ker.dx, blocks, f_ends, derivs, d_mu, d_volume, dv_dax)
    return dict(blocks=blocks, f_ends=f_ends, derivs=derivs, d_mu=d_mu, d_volume=d_volume, dv_dax=dv_dax)
