"""Solves with the bordered Jacobian [[A, B], [C, D]] of a :class:`~femcapsule.fe.system.System`.

A (the field block) is sparse and block-diagonal over regions; the few scalar unknowns border
it. A Newton step factorises A once (LAPACK ``dgbsv`` on a cached band layout,
:class:`BandLayout`; ``scipy.sparse.linalg.splu`` when the band would not be narrow) and solves
the scalars from the small Schur complement S = D - C A^-1 B. Extra border rows and columns
(:class:`Border`: e.g. a continuation parameter and its arclength equation, issue 15) enlarge B,
C and D and are solved the same way, with the same factorisation.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import scipy.linalg.lapack
from scipy.sparse.linalg import splu

from .discretization import discretization
from .system import BOUNDARY_CONDITIONS, FIRST, N_EQUATIONS, N_FIELDS, sparsity_pattern


@dataclass(frozen=True)
class Border:
    """k extra unknowns and k extra equations around [[A, B], [C, D]] (n field and m scalar
    unknowns): the system solved becomes

        [[A,       B,         field_columns ],
         [C,       D,         scalar_columns],
         [field_rows, scalar_rows, corner   ]]

    field_columns (n, k), scalar_columns (m, k): derivatives of the existing rows with respect to
    the extra unknowns; field_rows (k, n), scalar_rows (k, m), corner (k, k): of the extra rows."""

    field_columns: np.ndarray
    scalar_columns: np.ndarray
    field_rows: np.ndarray
    scalar_rows: np.ndarray
    corner: np.ndarray


@dataclass(frozen=True, eq=False)
class BandLayout:
    """The field block of a System as a band matrix (LAPACK gbsv storage) after permuting rows and
    columns: unknowns interleaved node by node along xi (r, theta, tau of node 0, node 1, ...), rows
    in the same order (a region's boundary rows at xi = 0 first, then the K, N, F rows of each test
    function along xi, then the boundary rows at xi = 1). Each row then couples only the nodes of
    one element: half-bandwidths ~ 3 (k + 1), independent of N, so the LU costs O(N) with no
    fill-in search (vs splu's ordering and symbolic analysis on every Newton step).

    Attributes: ``kl``, ``ku`` (sub-/super-diagonals), ``row_order`` (old row of every new row),
    ``column_rank`` (new column of every old column), ``n``, ``entries`` (flat position in the
    C-ordered (n, 2 kl + ku + 1) transpose of the band array of every listed entry, in
    System._layout order: duplicates sum).
    """

    kl: int
    ku: int
    row_order: np.ndarray
    column_rank: np.ndarray
    n: int
    entries: np.ndarray


@functools.lru_cache(maxsize=32)
def band_layout(order: int, elements: int, regions: tuple):
    """The :class:`BandLayout` of the field block, or None if the permuted bandwidth is not small."""
    disc = discretization(order, elements)
    nd, nt = disc.ndof, disc.ntest
    inverse, indices, indptr, _ = sparsity_pattern(order, elements, regions)
    n = N_FIELDS * nd * len(regions)
    rank = np.empty(nd, dtype=np.int64)
    rank[disc.node_order] = np.arange(nd)
    test_along = disc.vdofs.T.ravel()
    row_order, column_rank = [], np.empty(n, dtype=np.int64)
    for ireg, name in enumerate(regions):
        off = ireg * N_FIELDS * nd
        bc = off + N_EQUATIONS * nt
        conditions = BOUNDARY_CONDITIONS[name]
        left = [bc + k for k, c in enumerate(conditions) if c.end == FIRST]
        right = [bc + k for k, c in enumerate(conditions) if c.end != FIRST]
        rows = (off + np.arange(N_EQUATIONS)[None, :] * nt + test_along[:, None]).ravel()   # K, N, F of each test dof
        row_order.append(np.concatenate([left, rows, right]).astype(np.int64))
        for f in range(N_FIELDS):
            column_rank[off + f * nd + np.arange(nd)] = off + N_FIELDS * rank + f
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
    return BandLayout(kl=kl, ku=ku, row_order=row_order, column_rank=column_rank, n=n, entries=flat[inverse])


def band_solve(band: BandLayout, values: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Solve A x = rhs, A given by its entries in System._layout order (duplicates summed straight
    into the band), with LAPACK dgbsv (LU with partial pivoting) on the permuted band layout.
    Raises numpy.linalg.LinAlgError if singular."""
    ldab = 2 * band.kl + band.ku + 1
    ab_t = np.bincount(band.entries, weights=values, minlength=band.n * ldab).reshape(band.n, ldab)
    b = np.asfortranarray(rhs[band.row_order])
    _, _, x, info = scipy.linalg.lapack.dgbsv(band.kl, band.ku, ab_t.T, b, overwrite_ab=1, overwrite_b=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"singular field block (dgbsv info {info})")
    return x[band.column_rank]


def bordered_solve(ev, field=None, scalar=None, border: Border | None = None):
    """Newton correction from the bordered system [[A, B], [C, D]] (du, ds) = (R_f, R_s).

    ``field``, ``scalar`` (optional): right-hand sides (R_f, R_s) to use instead of ev's
    residuals, 1-D or with c columns ((n, c) and (m, c)), solved with the same factorisation.
    ``border``: extra rows and columns (:class:`Border`); ``scalar`` then has m + k rows (required)
    and ``ds`` returns the m scalar and then the k extra unknowns.
    Returns (du, ds). Raises numpy.linalg.LinAlgError / RuntimeError if singular.
    """
    field = ev["field"] if field is None else field
    scalar = ev["scalar"] if scalar is None else scalar
    bmat, cmat, dmat = ev["B"], ev["C"], ev["D"]
    if border is not None:
        bmat = np.hstack([bmat, border.field_columns])
        cmat = np.vstack([cmat, border.field_rows])
        dmat = np.block([[dmat, border.scalar_columns], [border.scalar_rows, border.corner]])
    columns = 1 if field.ndim == 1 else field.shape[1]
    rhs = np.empty((bmat.shape[0], columns + bmat.shape[1]))
    rhs[:, :columns] = field.reshape(bmat.shape[0], columns)
    rhs[:, columns:] = bmat
    system = ev["system"]
    band = band_layout(system.disc.order, system.disc.elements, system.regions)
    sol = band_solve(band, ev["jacobian_values"], rhs) if band is not None else splu(ev["A"]).solve(rhs)
    x_r, x_b = sol[:, :columns], sol[:, columns:]
    if dmat.size:
        schur = dmat - cmat @ x_b
        # LAPACK gesv directly (what numpy.linalg.solve calls, without its Python overhead)
        _, _, ds, info = scipy.linalg.lapack.dgesv(schur, scalar.reshape(-1, columns) - cmat @ x_r)
        if info != 0:
            raise np.linalg.LinAlgError(f"singular Schur complement (dgesv info {info})")
        du = x_r - x_b @ ds
    else:
        ds = np.zeros((0, columns))
        du = x_r
    if field.ndim == 1:
        return du[:, 0], ds[:, 0]
    return du, ds
