"""From a solved :class:`~femcapsule.fe.system.State` to an Equilibrium: arc length and height at
the nodes, the Profile of cap, cylinder and free region, the scalars."""

from __future__ import annotations

import functools

import numpy as np

from ..geometry import HALF_PI, HEMISPHERE_AREA, HEMISPHERE_VOLUME, TWO_PI
from ..membrane import shear_difference_x, stretch
from ..result import CAP, CYLINDER, FREE, Equilibrium, Profile
from .discretization import Discretization, discretization
from .forms import R, TAU, THETA
from .maps import CAP_MAP, material_map
from .system import State, System

_GAUSS_X, _GAUSS_W = np.polynomial.legendre.leggauss(8)
_R_THETA = slice(R, THETA + 1)      # the fields r and theta (one slice: a view, no fancy indexing)
assert THETA == R + 1


def arc_and_height(disc: Discretization, kind: str, fields, a0, a1):
    """s(xi) and z(xi) at every trial node (arrays over dofs), integrating s_xi and s_xi sin(theta).

    Each element's segment from its left vertex to each of its nodes is integrated with 8-point
    Gauss-Legendre on the element polynomials (error far below the discretisation error); all
    segments of all elements in one vectorised evaluation.
    """
    ud = disc.udofs
    nu = ud.shape[0]
    basis_t, weights, xi, nonzero, right = _arc_plan(disc.order, disc.elements)
    vals = fields[_R_THETA, ud].transpose(0, 2, 1) @ basis_t     # (2, N, n_seg * 8): r, theta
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
    nodes with a segment, local index of the right vertex) for :func:`arc_and_height` (cached)."""
    disc = discretization(order, elements)
    targets, basis, points, weights = _segment_quadrature(order, elements)
    xi = disc.nodes[disc.udofs[0]][:, None] + disc.h * points[None, :]
    xi.setflags(write=False)
    return basis, weights, xi, targets > 0.0, int(np.flatnonzero(targets == 1.0)[0])


@functools.lru_cache(maxsize=32)
def _segment_quadrature(order: int, elements: int):
    """(targets, basis, points, weights) for :func:`arc_and_height`: local coordinates (in [0, 1])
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
        s_c, z_c = arc_and_height(disc, CAP_MAP, f, 0.0, state.a_cap)
        a_c = material_map(CAP_MAP, disc.nodes, 0.0, state.a_cap)[0]
        parts.append((CAP, a_c[order], s_c[order], z_c[order], f[R][order], f[THETA][order], f[TAU][order]))
        cap_volume = ev["volumes"]["cap"]
        cap_length, cap_arc = float(z_c[disc.last]), float(s_c[disc.last])
        a_cap = state.a_cap
    else:
        n_cap = 2 * disc.order * disc.elements + 1
        phi = np.linspace(0.0, HALF_PI, n_cap)
        a_c = TWO_PI * (1.0 - np.cos(phi))
        parts.append((CAP, a_c, phi, 1.0 - np.cos(phi), np.sin(phi), phi, np.full_like(phi, pc + 1.0)))
        cap_volume, cap_length, cap_arc, a_cap = HEMISPHERE_VOLUME, 1.0, HALF_PI, HEMISPHERE_AREA
    lcyl = (state.a_t - a_cap) / TWO_PI
    if lcyl > 0:
        a_y = np.linspace(a_cap, state.a_t, max(2, cylinder_points))
        dz = (a_y - a_cap) / TWO_PI
        ones = np.ones_like(a_y)
        parts.append((CYLINDER, a_y, cap_arc + dz, cap_length + dz, ones, np.full_like(a_y, HALF_PI),
                      np.full_like(a_y, pc + 1.0)))
    f = state.fields["free"]
    s_f, z_f = arc_and_height(disc, system.free_map, f, state.a_t, prob.rim_area)
    a_f = material_map(system.free_map, disc.nodes, state.a_t, prob.rim_area)[0]
    z0, s0 = cap_length + max(lcyl, 0.0), cap_arc + max(lcyl, 0.0)
    parts.append((FREE, a_f[order], s0 + s_f[order], z0 + z_f[order], f[R][order], f[THETA][order], f[TAU][order]))
    profile = _profile_of_parts(prob, mu, parts)
    return Equilibrium(
        problem=prob, method="fe", internal_pressure_ratio=float(pc), cap_area=float(a_cap),
        cap_volume=float(cap_volume), cap_length=cap_length, free_area=float(prob.rim_area - state.a_t),
        free_volume=float(ev["volumes"]["free"]), free_length=float(z_f[disc.last]),
        free_reach=float(np.max(z_f)), rim_angle=float(f[THETA, disc.last]), rim_tension=float(f[TAU, disc.last]),
        profile=profile, info=info,
    )
