"""Factorising the Jacobian of :class:`femcapsule.fe.bending.BendingSystem`: a band LU with a border,
instead of a general sparse LU (SuperLU's ordering and symbolic analysis cost more than the
factorisation itself at these sizes: 1.2 ms at 128 P2 elements per region, the band LU 0.2 ms).

Split of the unknowns and rows (docs/model.md, "Finite elements with bending"): the field block A
(the 10 n field unknowns, n nodes per region, and every row except three) and a border of three rows
(the rows r(1) = 1 of the cap and r(1) = rc of the free region, and the volume row) and three columns
(a_cap, a_t, P_c): [[A, B], [C, D]]. With the unknowns interleaved node by node (r, theta, k, Q, tau
of node 0, node 1, ...) and the rows ordered along xi (a region's boundary rows at xi = 0, the 5 k
rows of each element, its boundary rows at xi = 1), every row of A couples the nodes of one element:
A is a band matrix of half-bandwidths ~ 5 (k + 1), factorised by LAPACK dgbtrf; the border by the
3 x 3 Schur complement S = D - C A^-1 B. A (with a_cap, a_t, P_c held fixed and the r(1) rows
dropped) is the linearisation of each region's boundary value problem with five conditions on five
first-order equations: regular away from its own folds. Where it is singular (dgbtrf or dgetrf report
a zero pivot), or a solve's relative residual |J x - b| / |b| exceeds :data:`CHECK`, SuperLU takes
over: the result is the same as ``scipy.sparse.linalg.splu(J).solve(b)`` to round-off either way.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg.lapack as lapack
import scipy.sparse.linalg as spla

CHECK = 1e-9          # relative residual of a band solve above which SuperLU solves instead


N_FIELDS = 5          # r, theta, k, Q, tau (femcapsule.fe.bending's unknowns, field-major per region)
_LAYOUTS: dict = {}


def layout(order: int, elements: int, indices, indptr):
    """The permutation and band positions of the Jacobian pattern of (order, elements), given by its
    CSC ``indices``, ``indptr`` (BendingSystem's own, the same for every system of (order,
    elements)), computed once per (order, elements): dict(kl, ku, n_a, ldab, a_rows (old row
    of each new row of A), a_cols (old column of each new column), border_rows, border_cols, blocks
    ({"a", "b", "c", "d"}: (CSC entries, their flat positions in the transposed band array, B (n_a x
    3), C (3 x n_a), D (3 x 3))), nnz, indices, indptr)."""
    key = (order, elements)
    if key not in _LAYOUTS:
        _LAYOUTS[key] = _layout(order, elements, np.array(indices), np.array(indptr))
    return _LAYOUTS[key]


def _layout(order: int, elements: int, indices, indptr):
    n = order * elements + 1
    size = 2 * N_FIELDS * n + 3
    nrow_region = N_FIELDS * order * elements + 6
    weak = N_FIELDS * order * elements
    left, right = {0: (0, 1, 2), 1: (0, 1, 2, 3)}, {0: (4, 5), 1: (5,)}       # boundary rows at xi = 0 / 1
    border_rows = np.array([weak + 3, nrow_region + weak + 4, 2 * nrow_region])  # r(1) = 1, r(1) = rc, volume
    e, eq, t = np.meshgrid(np.arange(elements), np.arange(N_FIELDS), np.arange(order), indexing="ij")
    a_rows, a_cols = [], []
    for ir in range(2):
        roff = ir * nrow_region
        elements_rows = (roff + eq * (order * elements) + order * e + t).ravel()       # element-major
        a_rows += [roff + weak + np.array(left[ir]), elements_rows, roff + weak + np.array(right[ir])]
        node, fld = np.meshgrid(np.arange(n), np.arange(N_FIELDS), indexing="ij")
        a_cols.append((ir * N_FIELDS * n + fld * n + node).ravel())                   # node-major
    a_rows, a_cols = np.concatenate(a_rows), np.concatenate(a_cols)
    n_a = len(a_cols)
    border_cols = np.arange(size - 3, size)
    row_rank, col_rank = np.full(size, -1), np.full(size, -1)
    row_rank[a_rows], col_rank[a_cols] = np.arange(n_a), np.arange(n_a)
    b_row, b_col = np.full(size, -1), np.full(size, -1)
    b_row[border_rows], b_col[border_cols] = np.arange(3), np.arange(3)
    cols = np.repeat(np.arange(size), np.diff(indptr))
    rows = indices.astype(np.int64)
    in_a = (row_rank[rows] >= 0) & (col_rank[cols] >= 0)
    nr, nc = row_rank[rows], col_rank[cols]
    kl = int(np.max((nr - nc)[in_a]))
    ku = int(np.max((nc - nr)[in_a]))
    ldab = 2 * kl + ku + 1
    band = nc * ldab + (kl + ku + nr - nc)
    in_b = (row_rank[rows] >= 0) & (b_col[cols] >= 0)
    in_c = (b_row[rows] >= 0) & (col_rank[cols] >= 0)
    in_d = (b_row[rows] >= 0) & (b_col[cols] >= 0)
    # (source entries, destination positions) of the four blocks
    blocks = {"a": (np.flatnonzero(in_a), band[in_a]), "b": (np.flatnonzero(in_b), (nr * 3 + b_col[cols])[in_b]),
              "c": (np.flatnonzero(in_c), (b_row[rows] * n_a + nc)[in_c]),
              "d": (np.flatnonzero(in_d), (b_row[rows] * 3 + b_col[cols])[in_d])}
    return dict(kl=kl, ku=ku, n_a=n_a, ldab=ldab, a_rows=a_rows, a_cols=a_cols, border_rows=border_rows,
                border_cols=border_cols, blocks=blocks, nnz=len(rows), indices=indices.copy(), indptr=indptr.copy())


class Factorization:
    """An LU of a bending Jacobian with ``solve(b)`` (1-D b), as scipy's SuperLU object has."""

    def __init__(self, jac, order: int, elements: int, pattern):
        self.jac = jac
        self.splu = None
        lay = layout(order, elements, *pattern)
        if not (jac.nnz == lay["nnz"] and np.array_equal(jac.indptr, lay["indptr"])
                and np.array_equal(jac.indices, lay["indices"])):
            self.splu = spla.splu(jac)       # not the pattern of BendingSystem.jacobian
            return
        self.lay = lay
        data, n_a, ldab = jac.data, lay["n_a"], lay["ldab"]
        blocks = {}
        for name, size in (("a", n_a * ldab), ("b", n_a * 3), ("c", 3 * n_a), ("d", 9)):
            src, dst = lay["blocks"][name]
            blocks[name] = np.zeros(size)
            blocks[name][dst] = data[src]
        ab_t = blocks["a"]
        # B in Fortran order: LAPACK's layout (no copy in dgbtrs)
        self.b = np.asfortranarray(blocks["b"].reshape(n_a, 3))
        self.c, self.d = blocks["c"].reshape(3, n_a), blocks["d"].reshape(3, 3)
        self.ab, self.ipiv, info = lapack.dgbtrf(ab_t.reshape(n_a, ldab).T, lay["kl"], lay["ku"], overwrite_ab=1)
        if info != 0:
            self.splu = spla.splu(jac)
            return
        self.x_b = self._band_solve(self.b)                               # A^-1 B
        self.schur, self.spiv, info = lapack.dgetrf(self.d - self.c @ self.x_b)
        if info != 0:
            self.splu = spla.splu(jac)

    def _band_solve(self, rhs):
        x, info = lapack.dgbtrs(self.ab, self.lay["kl"], self.lay["ku"], rhs, self.ipiv)
        return x

    def solve(self, b):
        """x with J x = b."""
        if self.splu is not None:
            return self.splu.solve(b)
        lay = self.lay
        x_r = self._band_solve(b[lay["a_rows"]][:, None])[:, 0]
        y, _ = lapack.dgetrs(self.schur, self.spiv, (b[lay["border_rows"]] - self.c @ x_r)[:, None])
        x = np.empty_like(b)
        x[lay["a_cols"]] = x_r - self.x_b @ y[:, 0]
        x[lay["border_cols"]] = y[:, 0]
        scale = float(np.max(np.abs(b)))
        if not float(np.max(np.abs(self.jac @ x - b))) <= CHECK * max(scale, 1e-300):
            # an ill-conditioned field block (near a fold of a region's own problem): SuperLU instead
            self.splu = spla.splu(self.jac)
            return self.splu.solve(b)
        return x


def factorize(jac, order: int, elements: int, pattern) -> Factorization:
    """The :class:`Factorization` of a Jacobian ``jac`` (CSC) of a BendingSystem of (order, elements)
    whose pattern is ``pattern`` = (indices, indptr) (SuperLU for a matrix of another pattern).
    RuntimeError (as splu) if it is singular."""
    return Factorization(jac, order, elements, pattern)
