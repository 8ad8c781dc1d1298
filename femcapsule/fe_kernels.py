"""Compiled (numba) element loops of the FE assembly: the same arithmetic as the vectorised numpy
assembly in :mod:`femcapsule.fe` (``_regions_residual`` / ``_regions_jacobian``), written as loops
over regions, elements and quadrature points.

Why: on the meshes that reach 1e-6 (P2, 16-64 elements per region) the numpy assembly spends its
time in the per-call overhead of ~100 small array operations, not in arithmetic; one compiled loop
per evaluation takes a fraction of that (at P2/32: residual ~80 -> ~30 us, Jacobian ~115 -> ~45 us
per call including the Python around it): an FE solve at 1e-6 takes ~40 % less time. The numpy
path stays the reference (``tests/test_fe.py`` checks the two agree to round-off, and scikit-fem's
forms check both).

``AVAILABLE`` is False when numba is not installed or the environment sets ``FEMCAPSULE_NUMBA=0``;
:mod:`femcapsule.fe` then uses numpy. The kernels are compiled on first use and cached on disk by
numba (``cache=True``: later processes load them in well under a second). Division by zero gives
inf/nan as in numpy (``error_model="numpy"``): a non-positive radius makes the residual non-finite,
which Newton treats as a failed iterate.

Array conventions (R regions, N elements, nq quadrature points, nu = k + 1 trial and nv = k test
functions per element, ndof = k N + 1 nodal values): see :class:`femcapsule.fe.Kernels`.
"""

from __future__ import annotations

import math
import os

import numpy as np

try:  # pragma: no cover - exercised by whichever environment runs the tests
    if os.environ.get("FEMCAPSULE_NUMBA", "1") == "0":
        raise ImportError("disabled by FEMCAPSULE_NUMBA=0")
    import numba
except ImportError:
    numba = None

AVAILABLE = numba is not None
INV_TWO_PI = 1.0 / (2.0 * math.pi)


def _jit(fn):
    if numba is None:
        return fn
    try:
        return numba.njit(cache=True, error_model="numpy", fastmath=False)(fn)
    except RuntimeError:
        # no writable cache location (read-only install, no writable home): compile per process
        return numba.njit(cache=False, error_model="numpy", fastmath=False)(fn)


@_jit
def residual(fields, trial_index, values, g, gx, a0, span, p, r0sq, mu, project_value, project_grad,
             psi_left, psi_right, inv_h, dx, res, volume, min_radius):
    """Rows K, N, F (scaled by 1/h) into ``res`` (R, 3, N nv, zeroed here), the region volumes
    into ``volume`` (R,) and the smallest quadrature-point radius into ``min_radius`` (R,).

    fields (R, 3, ndof); trial_index (N nu,); values (nu, 2 nq); g, gx, r0sq (R, N, nq); a0, span,
    p (R,); project_value, project_grad (nq, nv); psi_left, psi_right (nv,); dx (nq,)."""
    n_reg = fields.shape[0]
    n_el, nq = g.shape[1], g.shape[2]
    nu, nv = values.shape[0], project_value.shape[1]
    for i in range(n_reg):
        vol = 0.0
        rmin = np.inf
        pi = p[i]
        for e in range(n_el):
            base = e * nv
            for j in range(nv):
                res[i, 0, base + j] = 0.0
                res[i, 1, base + j] = 0.0
                res[i, 2, base + j] = 0.0
            for q in range(nq):
                r = th = tau = rx = thx = 0.0
                for k in range(nu):
                    d = trial_index[e * nu + k]
                    phi, dphi = values[k, q], values[k, nq + q]
                    r += fields[i, 0, d] * phi
                    th += fields[i, 1, d] * phi
                    tau += fields[i, 2, d] * phi
                    rx += fields[i, 0, d] * dphi
                    thx += fields[i, 1, d] * dphi
                if r < rmin:
                    rmin = r
                r_safe = r if r > 0.0 else np.nan
                ax = span[i] * gx[i, e, q]
                x = r_safe * r_safe / r0sq[i, e, q]
                tphi = tau - mu * (1.0 / x - x)
                inv_r = 1.0 / r_safe
                sx = ax * (inv_r * INV_TWO_PI)
                c, s = math.cos(th), math.sin(th)
                kin = rx - sx * c
                nor = tau * thx + sx * (tphi * (s * inv_r) - pi)
                fq = r * tau * s - 0.5 * pi * r * r
                for j in range(nv):
                    res[i, 0, base + j] += kin * project_value[q, j]
                    res[i, 1, base + j] += nor * project_value[q, j]
                    res[i, 2, base + j] -= fq * project_grad[q, j]
                vol += r * (0.5 * s * ax) * dx[q]
            # exact end values of F at the element's vertices (dofs e, e + 1)
            f_left = (fields[i, 0, e] * fields[i, 2, e] * math.sin(fields[i, 1, e])
                      + pi * (-0.5 * fields[i, 0, e] * fields[i, 0, e]))
            f_right = (fields[i, 0, e + 1] * fields[i, 2, e + 1] * math.sin(fields[i, 1, e + 1])
                       + pi * (-0.5 * fields[i, 0, e + 1] * fields[i, 0, e + 1]))
            for j in range(nv):
                res[i, 2, base + j] += (f_right * psi_right[j] - f_left * psi_left[j]) * inv_h
        volume[i] = vol
        min_radius[i] = rmin


@_jit
def jacobian(fields, trial_index, values, g, gx, span, p, r0sq, dr0sq, mu, pair_value_value, pair_grad_value,
             pair_value_grad, kinematic_block, project_value, project_grad, volume_value, psi_left, psi_right,
             inv_h, dx, blocks, f_ends, derivs, d_mu, d_volume, dv_dax):
    """Exact derivatives of :func:`residual`'s rows and volume (the arrays of fe.RegionTerms):

    blocks (R, 8, N, nv nu) local matrices of fe.JACOBIAN_BLOCKS in [j, i] order; f_ends (R, 2, 3, N)
    dF/d(r, theta, tau) / h at the left/right vertex; derivs (R, 3, 3, N nv) d(row K, N, F)/d(a0, a1,
    p) as derivs[:, parameter, row]; d_mu (R, N nv) d(row N)/d mu; d_volume (R, 3, ndof) dV/d(nodal
    r, theta, tau); dv_dax (R,) dV/d(a1 - a0). All outputs are overwritten."""
    n_reg = fields.shape[0]
    n_el, nq = g.shape[1], g.shape[2]
    nu, nv = values.shape[0], project_value.shape[1]
    npair = nv * nu
    # the quadrature-point values (r, theta, tau, ...) are recomputed here rather than kept from
    # :func:`residual`: in compiled code that is cheaper than storing and passing them
    for i in range(n_reg):
        pi = p[i]
        for a_ in range(3):
            for b_ in range(3):
                for t in range(derivs.shape[3]):
                    derivs[i, a_, b_, t] = 0.0
        for f_ in range(3):
            for t in range(d_volume.shape[2]):
                d_volume[i, f_, t] = 0.0
        dvdax = 0.0
        for e in range(n_el):
            base = e * nv
            for b in range(8):
                for m in range(npair):
                    blocks[i, b, e, m] = 0.0
            for m in range(npair):
                blocks[i, 0, e, m] = kinematic_block[m]
            for j in range(nv):
                d_mu[i, base + j] = 0.0
            for q in range(nq):
                r = th = tau = thx = 0.0
                for k in range(nu):
                    d = trial_index[e * nu + k]
                    phi = values[k, q]
                    r += fields[i, 0, d] * phi
                    th += fields[i, 1, d] * phi
                    tau += fields[i, 2, d] * phi
                    thx += fields[i, 1, d] * values[k, nq + q]
                r_safe = r if r > 0.0 else np.nan
                gq, gxq = g[i, e, q], gx[i, e, q]
                ax = span[i] * gxq
                inv_r0sq = 1.0 / r0sq[i, e, q]
                x = r_safe * r_safe * inv_r0sq
                inv_x = 1.0 / x
                d_unit = inv_x - x
                tphi = tau - mu * d_unit
                inv_r = 1.0 / r_safe
                dsx_dax = inv_r * INV_TWO_PI
                sx = ax * dsx_dax
                c, s = math.cos(th), math.sin(th)
                s_r = s * inv_r
                gn = tphi * s_r - pi
                dd_dx = mu * -(inv_x * inv_x + 1.0)
                dtphi_dr = -2.0 * dd_dx * r_safe * inv_r0sq
                dtphi_da = dd_dx * x * dr0sq[i, e, q] * inv_r0sq
                dsx_dr = -sx * inv_r
                sx_s_r = sx * s_r
                n_ax = dsx_dax * gn
                n_a = sx_s_r * dtphi_da
                k_ax = -dsx_dax * c
                coef0 = dsx_dr * -c
                coef1 = sx * s
                coef2 = dsx_dr * gn + sx_s_r * (dtphi_dr - tphi * inv_r)
                coef3 = sx * tphi * c * inv_r
                coef4 = thx + sx_s_r
                coef5 = tau * s - pi * r
                coef6 = r * tau * c
                coef7 = r * s
                for m in range(npair):
                    pvv = pair_value_value[q, m]
                    pvg = pair_value_grad[q, m]
                    blocks[i, 0, e, m] += coef0 * pvv
                    blocks[i, 1, e, m] += coef1 * pvv
                    blocks[i, 2, e, m] += coef2 * pvv
                    blocks[i, 3, e, m] += coef3 * pvv + tau * pair_grad_value[q, m]
                    blocks[i, 4, e, m] += coef4 * pvv
                    blocks[i, 5, e, m] -= coef5 * pvg
                    blocks[i, 6, e, m] -= coef6 * pvg
                    blocks[i, 7, e, m] -= coef7 * pvg
                k_ax_gx = k_ax * gxq
                n_ax_gx = n_ax * gxq
                n_a_g = n_a * gq
                dn_da0 = n_a - n_a_g - n_ax_gx
                dn_da1 = n_a_g + n_ax_gx
                dn_dp = -sx
                dn_dmu = dn_dp * d_unit * s_r
                half_r2 = r * (-0.5 * r)
                for j in range(nv):
                    pv = project_value[q, j]
                    derivs[i, 0, 0, base + j] -= k_ax_gx * pv
                    derivs[i, 1, 0, base + j] += k_ax_gx * pv
                    derivs[i, 0, 1, base + j] += dn_da0 * pv
                    derivs[i, 1, 1, base + j] += dn_da1 * pv
                    derivs[i, 2, 1, base + j] += dn_dp * pv
                    d_mu[i, base + j] += dn_dmu * pv
                    derivs[i, 2, 2, base + j] -= half_r2 * project_grad[q, j]
                dv0 = 0.5 * s * ax
                dv1 = 0.5 * r * c * ax
                for k in range(nu):
                    d = trial_index[e * nu + k]
                    d_volume[i, 0, d] += dv0 * volume_value[q, k]
                    d_volume[i, 1, d] += dv1 * volume_value[q, k]
                dvdax += 0.5 * r * s * gxq * dx[q]
            # d(row F)/dp end terms: dF/dp = -r^2 / 2 at the vertices
            fp_left = -0.5 * fields[i, 0, e] * fields[i, 0, e]
            fp_right = -0.5 * fields[i, 0, e + 1] * fields[i, 0, e + 1]
            for j in range(nv):
                derivs[i, 2, 2, base + j] += (fp_right * psi_right[j] - fp_left * psi_left[j]) * inv_h
        dv_dax[i] = dvdax
        # dF/d(r, theta, tau) at the vertices (dofs 0..N), at each element's left (0) / right (1) end
        for v in range(n_el + 1):
            rv, thv, tauv = fields[i, 0, v], fields[i, 1, v], fields[i, 2, v]
            sv = math.sin(thv)
            f0 = (tauv * sv - pi * rv) * inv_h
            f1 = (rv * tauv * math.cos(thv)) * inv_h
            f2 = (rv * sv) * inv_h
            if v < n_el:
                f_ends[i, 0, 0, v] = f0
                f_ends[i, 0, 1, v] = f1
                f_ends[i, 0, 2, v] = f2
            if v > 0:
                f_ends[i, 1, 0, v - 1] = f0
                f_ends[i, 1, 1, v - 1] = f1
                f_ends[i, 1, 2, v - 1] = f2
