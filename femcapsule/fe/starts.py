"""Initial guesses: fluid starts (the exact fluid solution, :mod:`femcapsule.cmc`), any
equilibrium interpolated onto the FE nodes, and the transfer of a solution between meshes.

The fluid starts depend on the problem only (solution, map of the free region, nodal values), so
they are cached per problem and copied by their users.
"""

from __future__ import annotations

import functools
from dataclasses import replace

import numpy as np
from scipy.interpolate import CubicSpline

from .. import cmc
from ..errors import InfeasibleGeometry
from ..geometry import HEMISPHERE_AREA, Problem
from ..result import CAP, FREE, Equilibrium
from .discretization import Discretization, discretization
from .forms import R, TAU, THETA
from .maps import GradedMap, graded_map_for
from .system import State, System


def _hemisphere_fields(disc: Discretization, tension: float) -> np.ndarray:
    """Nodal (r, theta, tau) of the unit hemisphere with a = 2 pi xi^2 (exact)."""
    xi = disc.nodes
    fields = np.empty((3, xi.size))
    fields[R] = xi * np.sqrt(2.0 - xi * xi)
    fields[THETA] = np.arccos(np.clip(1.0 - xi * xi, -1.0, 1.0))
    fields[TAU] = tension
    return fields


def _interp(x_src, y_src, x_dst):
    """Cubic spline (linear below 4 points) through the samples, duplicates dropped."""
    order = np.argsort(x_src, kind="stable")
    xs, ys = np.asarray(x_src)[order], np.asarray(y_src)[order]
    keep = np.concatenate([[True], np.diff(xs) > 1e-14 * max(1.0, abs(xs[-1]))])
    xs, ys = xs[keep], ys[keep]
    if xs.size >= 4:
        return CubicSpline(xs, ys, extrapolate=True)(x_dst)
    return np.interp(x_dst, xs, ys)


def _nodal_fields(xi_src, part, nodes) -> np.ndarray:
    """(3, ndof) nodal r, theta, tau (= tau_m) at ``nodes`` from a Profile part sampled at xi_src."""
    fields = np.empty((3, nodes.size))
    for field, values in ((R, part.r), (THETA, part.theta), (TAU, part.tau_m)):
        fields[field] = _interp(xi_src, values, nodes)
    return fields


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
        f = _nodal_fields(xi_src, cap, disc.nodes)
        f[R, disc.first], f[THETA, disc.first] = 0.0, 0.0
    else:
        f = _hemisphere_fields(disc, pc + 1.0)
        a_cap = HEMISPHERE_AREA
    fields["cap"] = f
    free = prof.select(FREE)
    span = problem.rim_area - a_t
    xi_src = (free.a - a_t) / span
    if isinstance(free_map, GradedMap):
        xi_src = free_map.inverse(xi_src)
    fields["free"] = _nodal_fields(xi_src, free, disc.nodes)
    return State(fields, a_cap, a_t, pc)


def transfer(system: System, state: State, new_system: System) -> State:
    """The state of ``system`` interpolated onto the nodes of ``new_system`` (same maps): exact
    injection when the new nodes are a subset (coarser mesh), cubic splines otherwise (P1: linear).
    Small meshes apply the spline as a cached matrix (:func:`transfer_plan`: the spline is linear
    in the nodal values)."""
    src, dst = system.disc, new_system.disc
    kind, data = transfer_plan(src.order, src.elements, dst.order, dst.elements)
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
def transfer_plan(src_order: int, src_elements: int, dst_order: int, dst_elements: int):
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


def start_maps(eq0: Equilibrium, mesh: str) -> tuple:
    """The free-region maps to try from start ``eq0`` (None = uniform). With mesh="auto", a start
    that fails on its graded map is retried on the uniform one: the map is built from the start's
    shape, which for a pressure-less problem (volume free) can be far from the solution's and lead
    Newton to another, unsealed equilibrium."""
    free_map = None
    if mesh != "uniform":
        free_map = graded_map_for(eq0, threshold=3.0 if mesh == "auto" else 1.0)
    return (free_map,) + ((None,) if free_map is not None and mesh == "auto" else ())


@functools.lru_cache(maxsize=32)
def fluid_plan(problem: Problem, mesh: str) -> tuple:
    """((fluid equilibrium, maps to try), ...) for every fluid start of ``problem`` (cached: the
    equilibria and maps are only read)."""
    return tuple((e, start_maps(e, mesh)) for e in fluid_starts(problem))


@functools.lru_cache(maxsize=64)
def fluid_start_state(problem: Problem, mesh: str, index: int, map_index: int, order: int, elements: int) -> State:
    """The fluid start ``index`` of :func:`fluid_plan` on its map ``map_index`` and the nodes of
    discretization(order, elements) (cached: callers copy it)."""
    eq0, maps = fluid_plan(problem, mesh)[index]
    return state_from_equilibrium(eq0, discretization(order, elements), problem, free_map=maps[map_index])


def fluid_starts(problem: Problem) -> list[Equilibrium]:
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

