"""The discrete system of one Problem: unknowns (:class:`State`), residual and exact Jacobian
(:class:`System`), and the sparsity pattern of its field block.

Unknowns: per region (the cap, unless it is Berk & Evans' hemisphere, and the free region) the
nodal values of the fields r, theta, tau (:data:`~femcapsule.fe.forms.FIELDS`), plus the scalars
a_cap, a_t and P_c (P_c is prescribed in the pressure-less variant and along some continuation paths).
Rows per region: the weak rows K, N, F (k N each) then one row per boundary condition
(:data:`BOUNDARY_CONDITIONS`); scalar rows: the cap's tangency at the wall (free cap), the rim
radius, the volume (unless P_c is prescribed). The Jacobian is bordered: [[A, B], [C, D]] with A
the field block (block-diagonal over regions, sparse), B and C the scalar columns and rows.

For continuation in a scene parameter (issue 15: contact diameter, suction, ..., through folds)
and for added fields (issue 16: bending), the pieces are exposed separately: :meth:`System.evaluate`
(residuals, lazily the Jacobian), :meth:`System.parameter_derivative` (dR/d parameter) and
:func:`femcapsule.fe.bordered.bordered_solve`, which accepts extra border rows and columns.
"""

from __future__ import annotations

import math

import functools
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..geometry import HALF_PI, HEMISPHERE_AREA, HEMISPHERE_VOLUME, TWO_PI, Problem
from . import assembly as assembly_loops
from . import numba_policy
from ..geometry import fast_reference
from .discretization import Discretization, discretization
from .forms import A0, A1, EQUATIONS, FIELDS, JACOBIAN_BLOCKS, TAU, THETA, F, N, P, R
from .maps import CAP_MAP, FREE_MAP

N_FIELDS, N_EQUATIONS = len(FIELDS), len(EQUATIONS)
FIRST, LAST = "first", "last"


@dataclass(frozen=True)
class BoundaryCondition:
    """field(end) = value + pc_coefficient * P_c, one row of a region's field block."""

    field: int
    end: str           # FIRST (xi = 0) or LAST (xi = 1)
    value: float
    pc_coefficient: float = 0.0


BOUNDARY_CONDITIONS = {
    # the pole on the axis, r(0) = 0 and theta(0) = 0 (its tension free); the cap meets the wall at r(1) = 1
    "cap": (BoundaryCondition(R, FIRST, 0.0), BoundaryCondition(THETA, FIRST, 0.0), BoundaryCondition(R, LAST, 1.0)),
    # leaves the wall tangentially, r(0) = 1, theta(0) = pi/2, tau_m continuous with the cylinder's P_c + 1
    "free": (BoundaryCondition(R, FIRST, 1.0), BoundaryCondition(THETA, FIRST, HALF_PI),
             BoundaryCondition(TAU, FIRST, 1.0, 1.0)),
}


@dataclass
class State:
    """Unknowns: fields[region] (3, ndof) of nodal r, theta, tau; a_cap, a_t, pc scalars."""

    fields: dict
    a_cap: float
    a_t: float
    pc: float

    def copy(self) -> "State":
        return State({k: v.copy() for k, v in self.fields.items()}, self.a_cap, self.a_t, self.pc)

    @property
    def cylinder_length(self) -> float:
        """Length of the membrane on the pipette wall, (a_t - a_cap) / (2 pi); < 0: not sealed."""
        return (self.a_t - self.a_cap) / TWO_PI


class System:
    """Residual and Jacobian of the discrete equations for one Problem and one cap model.

    ``mu``, ``pc_fixed`` (None: P_c is an unknown with the volume constraint; a number: P_c is
    fixed and the volume is free) and ``volume_target`` can be changed between Newton runs
    (continuation). ``free_map``: FREE_MAP (uniform) or a GradedMap; ``assembly``: "numpy" or
    "compiled" (default: :func:`femcapsule.fe.numba_policy.choose`).
    """

    def __init__(self, problem: Problem, disc: Discretization, cap: str, mu: float, pc_fixed=None,
                 free_map=None, assembly: str | None = None):
        self.problem = problem
        self.free_map = free_map if free_map is not None else FREE_MAP
        self.disc = disc
        self.cap = cap
        self.mu = float(mu)
        self.pc_fixed = pc_fixed
        self.assembly = assembly or numba_policy.choose()
        self.regions = ("cap", "free") if cap == "free" else ("free",)
        self._kinds = tuple(CAP_MAP if name == "cap" else self.free_map for name in self.regions)   # maps: fixed
        self.reference = fast_reference(problem.reference)
        self.volume_target = float(problem.volume)
        # constants of the scene read on every evaluation (Problem computes them from the contact cap)
        self._rim_area = float(problem.rim_area)
        self._indent_volume = float(problem.indent_volume)
        self._contact_radius = float(problem.contact_radius)
        # the layout, fixed with the mesh and the cap model (the scalars also depend on the P_c mode)
        self.field_size = N_FIELDS * disc.ndof * len(self.regions)
        self._tangency_column = self.field_column("cap", THETA, disc.last) if cap == "free" else None
        self._rim_column = self.field_column("free", R, disc.last)

    def like(self, disc: Discretization) -> "System":
        """The same problem, maps, mu, P_c mode, volume target and assembly on another mesh."""
        new = System(self.problem, disc, self.cap, self.mu, pc_fixed=self.pc_fixed, free_map=self.free_map,
                     assembly=self.assembly)
        new.volume_target = self.volume_target
        return new

    # -- layout ------------------------------------------------------------------------------
    @property
    def scalar_names(self) -> tuple:
        """The scalar unknowns in order: a_cap (free cap), a_t, pc (unless P_c is prescribed)."""
        return _SCALAR_NAMES[self.cap, self.pc_fixed is None]

    @property
    def size(self) -> int:
        return self.field_size + len(self.scalar_names)

    def field_column(self, region: str, field: int, dof: int) -> int:
        """Column (and unknown index) of nodal value ``dof`` of ``field`` in ``region``."""
        return (self.regions.index(region) * N_FIELDS + field) * self.disc.ndof + dof

    def pack(self, state: State):
        u = np.concatenate([state.fields[name].ravel() for name in self.regions])
        sc = np.array([getattr(state, n) for n in self.scalar_names])
        return u, sc

    def unpack(self, u, sc, template: State) -> State:
        nd = self.disc.ndof
        whole = np.array(u[:self.field_size]).reshape(len(self.regions), N_FIELDS, nd)   # one copy for all regions
        st = State(dict(zip(self.regions, whole)), template.a_cap, template.a_t, template.pc)
        for n, v in zip(self.scalar_names, sc.tolist()):
            setattr(st, n, v)
        if self.pc_fixed is not None:
            st.pc = float(self.pc_fixed)
        if self.cap == "hemisphere":
            st.a_cap = HEMISPHERE_AREA
        return st

    # -- evaluation --------------------------------------------------------------------------
    def evaluate(self, state: State):
        """Residuals and, on first access, the Jacobian at ``state``: an :class:`Evaluation`.

        Keys: "field" (field rows), "scalar" (scalar rows), "volumes" (per region), "volume",
        "min_radius" at once; lazily, from values frozen at this call (later changes of mu or of
        the P_c mode do not affect them): "jacobian_values" (the field block's entries in
        :func:`_layout` order), "B", "C", "D", "jacobian_arrays", "terms" (RegionTerms per
        region), "A_data", "A" (sparse field block). A converged iterate never pays for the Jacobian.
        Does not raise for a bad state: a non-positive radius gives non-finite rows (a failed iterate).
        """
        disc = self.disc
        n_reg = len(self.regions)
        pc = state.pc if self.pc_fixed is None else float(self.pc_fixed)
        # material interval [a0, a1] and p (twice the pressure difference) of each region
        if self.cap == "free":
            a0, a1, p = (0.0, state.a_t), (state.a_cap, self._rim_area), (2.0 * (pc + 1.0), 2.0 * pc)
        else:
            a0, a1, p = (state.a_t,), (self._rim_area,), (2.0 * pc,)
        fields = np.array([state.fields[name] for name in self.regions])      # (R, 3, ndof): the field unknowns
        partial = assembly_loops.residual(disc, self._kinds, fields, a0, a1, p, self.mu, self.reference,
                                          self.assembly)
        volumes = dict(zip(self.regions, partial["volume"].tolist()))

        rf = np.empty(self.field_size)
        rf.reshape(n_reg, -1)[:, :N_EQUATIONS * disc.ntest] = partial["res"].reshape(n_reg, -1)   # weak rows
        boundary = _boundary_plan(disc.order, disc.elements, self.regions)
        rf[boundary.rows] = fields.ravel()[boundary.columns] - (boundary.values + boundary.pc_coefficients * pc)

        rs = []
        if self.cap == "free":
            rs.append(state.fields["cap"][THETA, disc.last] - HALF_PI)      # tangent to the wall at a_cap
        rs.append(state.fields["free"][R, disc.last] - self._contact_radius)   # the rim on the contact circle
        if self.pc_fixed is None:
            if self.cap == "free":
                v_cap, a_cap = volumes["cap"], state.a_cap
            else:
                v_cap, a_cap = HEMISPHERE_VOLUME, HEMISPHERE_AREA
            rs.append(v_cap + 0.5 * (state.a_t - a_cap) + volumes["free"] - self._indent_volume - self.volume_target)
        out = Evaluation(field=rf, scalar=np.array(rs), volumes=volumes, min_radius=float(partial["min_radius"].min()),
                         volume=sum(volumes.values()), system=self)
        out.pending = (partial, _SCALAR_INDEX[self.cap, self.pc_fixed is None])
        return out

    def _jacobian(self, ev) -> None:
        """Fill ev's "jacobian_arrays", "jacobian_values", "B", "C", "D" (the lazy part of :meth:`evaluate`)."""
        partial, scal = ev.pending
        ev.pending = None
        disc = self.disc
        nd, nt = disc.ndof, disc.ntest
        m = len(scal)
        jac = assembly_loops.jacobian(partial)
        derivs = jac["derivs"]
        bmat = np.zeros((self.field_size, m))
        cmat = np.zeros((m, self.field_size))
        dmat = np.zeros((m, m))
        pc_col = scal.get("pc")
        vals = []
        # exact end terms of (F): d/d(vertex value) of F(right) psi(1) - F(left) psi(0), all regions
        ends = _signed_ends(disc.order, disc.elements) * jac["f_ends"][:, :, :, None, :]    # (R, 2, 3, nv, N)
        for ireg, name in enumerate(self.regions):
            off = ireg * N_FIELDS * nd
            bc = off + N_EQUATIONS * nt
            vals += [jac["blocks"][ireg].ravel(), ends[ireg].ravel(), _BOUNDARY_ENTRIES[name]]
            moving_end = "a_cap" if name == "cap" else "a_t"    # the free boundary of the region
            if moving_end in scal:
                bmat[off:bc, scal[moving_end]] = derivs[ireg, A1 if name == "cap" else A0].ravel()
            if pc_col is not None:
                np.multiply(derivs[ireg, P].ravel(), 2.0, out=bmat[off:bc, pc_col])   # p = 2 (P_c + 1) or 2 P_c
        if pc_col is not None:
            boundary = _boundary_plan(disc.order, disc.elements, self.regions)
            bmat[boundary.rows, pc_col] = -boundary.pc_coefficients
        irow = 0
        if self.cap == "free":
            cmat[irow, self._tangency_column] = 1.0
            irow += 1
        cmat[irow, self._rim_column] = 1.0
        irow += 1
        if pc_col is not None:
            cmat[irow] = jac["d_volume"].ravel()              # regions in order, (3, ndof) each
            dv_dax = jac["dv_dax"]
            dmat[irow, scal["a_t"]] = 0.5 - float(dv_dax[self.regions.index("free")])
            if self.cap == "free":
                dmat[irow, scal["a_cap"]] = -0.5 + float(dv_dax[self.regions.index("cap")])
        ev.update(jacobian_arrays=jac, jacobian_values=np.concatenate(vals), B=bmat, C=cmat, D=dmat)

    # -- derivatives in parameters -------------------------------------------------------------
    PARAMETERS = ("mu", "volume", "contact_radius")

    def parameter_derivative(self, ev, name: str):
        """(d field rows, d scalar rows) / d ``name`` at the evaluated state, for continuation.

        "mu": the shear modulus (only the normal rows N depend on it, affinely); "volume": the
        volume target (the volume row, when P_c is an unknown); "contact_radius": rc, which moves
        the rim (the free region's map ends at a_rim = A - 2 pi Rs^2 (1 - cos alpha), so
        da_rim/drc = -2 pi Rs tan(alpha)), the rim condition r(1) = rc and the indent volume
        (dV_indent/drc = pi rc^2 tan(alpha)). Other parameters: ValueError (a continuation
        differentiates the residual numerically then)."""
        field, scalar = np.zeros(self.field_size), np.zeros(ev["scalar"].size)
        if name == "mu":
            nd, nt = self.disc.ndof, self.disc.ntest
            d_mu = ev["jacobian_arrays"]["d_mu"]
            for ireg in range(len(self.regions)):
                start = ireg * N_FIELDS * nd + N * nt          # the normal rows of region ireg
                field[start:start + nt] = d_mu[ireg]
        elif name == "volume":
            if self.pc_fixed is None:
                scalar[-1] = -1.0
        elif name == "contact_radius":
            p = self.problem
            tan_alpha = math.tan(p.contact_half_angle)
            da_rim = -2.0 * math.pi * p.sphere_radius * tan_alpha
            free = self.regions.index("free")
            nd, nt = self.disc.ndof, self.disc.ntest
            off = free * N_FIELDS * nd
            field[off:off + N_EQUATIONS * nt] = ev["jacobian_arrays"]["derivs"][free, A1].ravel() * da_rim
            rim_row = 1 if self.cap == "free" else 0
            scalar[rim_row] = -1.0
            if self.pc_fixed is None:
                dv_dax = float(ev["jacobian_arrays"]["dv_dax"][free])
                scalar[-1] = dv_dax * da_rim - math.pi * p.contact_radius**2 * tan_alpha
        else:
            raise ValueError(f"parameter must be one of {self.PARAMETERS}, got {name!r}")
        return field, scalar

    def mu_derivative(self, ev) -> np.ndarray:
        """d(field residuals)/d(mu) at the evaluated state (the scalar rows do not depend on mu)."""
        return self.parameter_derivative(ev, "mu")[0]

    def full_jacobian(self, ev) -> np.ndarray:
        """Dense [[A, B], [C, D]] (for tests and diagnostics)."""
        return np.block([[ev["A"].toarray(), ev["B"]], [ev["C"], ev["D"]]])


class Evaluation(dict):
    """The dict returned by :meth:`System.evaluate`. The Jacobian ("jacobian_values": the field
    block's entries in :func:`_layout` order, "B", "C", "D") and the full RegionTerms ("terms") are
    computed on first access (:meth:`System._jacobian`); the CSC data ``"A_data"`` and the sparse
    field block ``"A"`` likewise (the banded solver of :func:`~femcapsule.fe.bordered.bordered_solve`
    needs neither)."""

    pending = None
    LAZY = ("jacobian_arrays", "jacobian_values", "B", "C", "D")

    def __missing__(self, key):
        system = self["system"]
        if key in self.LAZY and self.pending is not None:
            system._jacobian(self)
            return self[key]
        if key == "A_data":
            inverse, _, _, nnz = sparsity_pattern(system.disc.order, system.disc.elements, system.regions)
            self["A_data"] = np.bincount(inverse, weights=self["jacobian_values"], minlength=nnz)
            return self["A_data"]
        if key == "terms":
            self["terms"] = dict(zip(system.regions, assembly_loops.region_terms_list(self["jacobian_arrays"])))
            return self["terms"]
        if key == "A":
            _, indices, indptr, _ = sparsity_pattern(system.disc.order, system.disc.elements, system.regions)
            n = system.field_size
            self["A"] = sp.csc_matrix((self["A_data"], indices, indptr), shape=(n, n))
            return self["A"]
        raise KeyError(key)


# the scalar unknowns and their index, by (cap model, P_c an unknown)
_SCALAR_NAMES = {(cap, pc_free): (("a_cap", "a_t") if cap == "free" else ("a_t",)) + (("pc",) if pc_free else ())
                 for cap in ("free", "hemisphere") for pc_free in (True, False)}
_SCALAR_INDEX = {key: {n: i for i, n in enumerate(names)} for key, names in _SCALAR_NAMES.items()}
# the boundary rows' entries in the field block: d(value - target)/d(value)
_BOUNDARY_ENTRIES = {name: np.ones(len(conditions)) for name, conditions in BOUNDARY_CONDITIONS.items()}


@dataclass(frozen=True, eq=False)
class _BoundaryPlan:
    """Every boundary row of a System: its row, the unknown it constrains (column), the value and
    the coefficient of P_c of its target (:data:`BOUNDARY_CONDITIONS`)."""

    rows: np.ndarray
    columns: np.ndarray
    values: np.ndarray
    pc_coefficients: np.ndarray


@functools.lru_cache(maxsize=32)
def _boundary_plan(order: int, elements: int, regions: tuple) -> _BoundaryPlan:
    disc = discretization(order, elements)
    nd, nt = disc.ndof, disc.ntest
    rows, columns, values, pc = [], [], [], []
    for ireg, name in enumerate(regions):
        off = ireg * N_FIELDS * nd
        for k, cond in enumerate(BOUNDARY_CONDITIONS[name]):
            rows.append(off + N_EQUATIONS * nt + k)
            columns.append(off + cond.field * nd + (disc.first if cond.end == FIRST else disc.last))
            values.append(cond.value)
            pc.append(cond.pc_coefficient)
    return _BoundaryPlan(np.array(rows), np.array(columns), np.array(values), np.array(pc))


@functools.lru_cache(maxsize=32)
def _signed_ends(order: int, elements: int) -> np.ndarray:
    """(2, 1, nv, 1): -psi(0) and psi(1), the signs of the (F) end terms at the left/right vertex."""
    disc = discretization(order, elements)
    return np.array([-disc.psi_ends[:, 0], disc.psi_ends[:, 1]])[:, None, :, None]


def _layout(disc: Discretization, regions: tuple):
    """Rows and columns of the field block's entries, in the order :meth:`System._jacobian` lists
    their values (per region: RegionTerms.blocks, the (F) end terms, the boundary rows)."""
    nd, nt = disc.ndof, disc.ntest
    vd, ud = disc.vdofs, disc.udofs
    test_e = vd.T[:, :, None]          # (N, nv, 1): element-major, [j, i] within an element
    trial_e = ud.T[:, None, :]         # (N, 1, nu)
    rows, cols = [], []
    for ireg, name in enumerate(regions):
        off = ireg * N_FIELDS * nd
        for eq, fld in JACOBIAN_BLOCKS:
            r_, c_ = np.broadcast_arrays(off + eq * nt + test_e, off + fld * nd + trial_e)
            rows.append(r_.ravel())
            cols.append(c_.ravel())
        for vert in (ud[0], ud[1]):                      # left, right vertex of each element
            for fld in range(N_FIELDS):
                r_, c_ = np.broadcast_arrays(off + F * nt + vd, off + fld * nd + vert[None, :])
                rows.append(r_.ravel())
                cols.append(c_.ravel())
        boundary = _boundary_plan(disc.order, disc.elements, (name,))
        rows.append(off + boundary.rows)
        cols.append(off + boundary.columns)
    return np.concatenate(rows), np.concatenate(cols)


@functools.lru_cache(maxsize=32)
def sparsity_pattern(order: int, elements: int, regions: tuple):
    """(inverse, indices, indptr, nnz): the CSC pattern of the field block of a System with these
    regions, and for every listed entry (:func:`_layout` order) its position in the data."""
    disc = discretization(order, elements)
    rows, cols = _layout(disc, regions)
    n = N_FIELDS * disc.ndof * len(regions)
    key = cols.astype(np.int64) * n + rows
    unique, inverse = np.unique(key, return_inverse=True)
    indptr = np.searchsorted(unique // n, np.arange(n + 1))
    return inverse, (unique % n).astype(np.int32), indptr.astype(np.int32), unique.size
