"""The element loops of the FE assembly compiled with numba: the same pointwise math as the numpy
assembly (:mod:`femcapsule.fe.forms`, njit-ed as it is), looped over regions, elements and
quadrature points.

Importing this module imports numba (0.12-0.2 s) and the first call of each loop loads it from
numba's on-disk cache (0.12-0.19 s; compiling it when the cache is cold takes a few seconds, once
per installation): :mod:`femcapsule.fe.numba_policy` decides when a process is worth that.

The pointwise functions are njit-ed *copies* of :mod:`~femcapsule.fe.forms`' functions: the same
code object, with globals in which the functions they call (membrane's shear law,
:func:`~femcapsule.fe.forms.axial_force`, ...) are their compiled versions, so there is one
written copy of the math. Numba's cache checks only the source file of a cached function, not the
files of the functions it calls; the loops are therefore closures over a digest of the sources
of this module, forms.py and membrane.py (numba keys its cache on the closure's values): an edit
of the law or the forms recompiles them instead of loading stale code.

Division by zero gives inf/nan as in numpy (``error_model="numpy"``): a non-positive radius makes
the residual non-finite, which Newton treats as a failed iterate.

Array conventions (R regions, N elements, nq quadrature points, nu = k + 1 trial and nv = k test
functions per element, ndof = k N + 1): :class:`femcapsule.fe.discretization.Kernels` and
:class:`femcapsule.fe.assembly.RegionTerms`.
"""

from __future__ import annotations

import hashlib
import types
from pathlib import Path

import numba
import numpy as np

from .. import membrane
from . import forms
from .forms import A0, A1, FR, FTAU, FTHETA, KR, KTHETA, NR, NTAU, NTHETA, TAU, THETA, F, K, N, P, R

_OPTIONS = dict(error_model="numpy", fastmath=False)


def _cached_jit(fn):
    try:
        return numba.njit(cache=True, **_OPTIONS)(fn)
    except RuntimeError:
        # no writable cache location (read-only install, no writable home): compile per process
        return numba.njit(cache=False, **_OPTIONS)(fn)


def _compiled_copy(fn, compiled: dict):
    """numba.njit of ``fn``'s own code with the names in ``compiled`` bound to compiled functions."""
    names = dict(fn.__globals__)
    names.update(compiled)
    copy = types.FunctionType(fn.__code__, names, fn.__name__, fn.__defaults__, fn.__closure__)
    copy.__qualname__, copy.__module__, copy.__doc__ = fn.__qualname__, fn.__module__, fn.__doc__
    return numba.njit(**_OPTIONS)(copy)


_LAW = {name: numba.njit(**_OPTIONS)(getattr(membrane, name)) for name in ("shear_difference_x", "shear_difference_dx")}
_AXIAL = {name: _compiled_copy(getattr(forms, name), {}) for name in ("_axial_force", "_axial_force_derivatives")}
axial_force = _compiled_copy(forms.axial_force, _AXIAL)
axial_force_derivatives = _compiled_copy(forms.axial_force_derivatives, _AXIAL)
_POINTWISE = dict(_LAW, **_AXIAL)
weak_form = _compiled_copy(forms.weak_form, _POINTWISE)
weak_form_derivatives = _compiled_copy(forms.weak_form_derivatives, _POINTWISE)

# the sources the compiled loops are made of (see the module docstring: cache invalidation)
SOURCES_DIGEST = int(hashlib.sha256(b"".join(
    Path(m.__file__).read_bytes() for m in (membrane, forms)) + Path(__file__).read_bytes()).hexdigest()[:15], 16)


def _loops(digest: int):
    """The compiled loops (residual, jacobian), closures over ``digest`` (their cache key)."""

    def residual(fields, trial_index, values, g, gx, span, p, r0sq, mu, project_value, project_grad,
                 psi_left, psi_right, inv_h, dx, res, volume, min_radius):
        """Rows K, N, F (scaled by 1/h) into ``res`` (R, 3, N nv, zeroed here), the region volumes
        into ``volume`` (R,) and the smallest quadrature-point radius into ``min_radius`` (R,).

        fields (R, 3, ndof); trial_index (N nu,); values (nu, 2 nq); g, gx, r0sq (R, N, nq); span,
        p (R,); project_value, project_grad (nq, nv); psi_left, psi_right (nv,); dx (nq,)."""
        sources = digest  # noqa: F841 - the cache key (module docstring)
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
                    res[i, K, base + j] = 0.0
                    res[i, N, base + j] = 0.0
                    res[i, F, base + j] = 0.0
                for q in range(nq):
                    r = th = tau = rx = thx = 0.0
                    for k in range(nu):
                        d = trial_index[e * nu + k]
                        phi, dphi = values[k, q], values[k, nq + q]
                        r += fields[i, R, d] * phi
                        th += fields[i, THETA, d] * phi
                        tau += fields[i, TAU, d] * phi
                        rx += fields[i, R, d] * dphi
                        thx += fields[i, THETA, d] * dphi
                    if r < rmin:
                        rmin = r
                    r_safe = r if r > 0.0 else np.nan
                    a_xi = span[i] * gx[i, e, q]
                    kin, nor, axial, vol_q = weak_form(r_safe, th, tau, rx, thx, a_xi, r0sq[i, e, q], mu, pi)
                    for j in range(nv):
                        res[i, K, base + j] += kin * project_value[q, j]
                        res[i, N, base + j] += nor * project_value[q, j]
                        res[i, F, base + j] -= axial * project_grad[q, j]
                    vol += vol_q * dx[q]
                # exact end values of F at the element's vertices (dofs e, e + 1)
                f_left = axial_force(fields[i, R, e], fields[i, THETA, e], fields[i, TAU, e], pi)
                f_right = axial_force(fields[i, R, e + 1], fields[i, THETA, e + 1], fields[i, TAU, e + 1], pi)
                for j in range(nv):
                    res[i, F, base + j] += (f_right * psi_right[j] - f_left * psi_left[j]) * inv_h
            volume[i] = vol
            min_radius[i] = rmin

    def jacobian(fields, trial_index, values, g, gx, span, p, r0sq, dr0sq, mu, pair_value_value, pair_grad_value,
                 pair_value_grad, project_value, project_grad, volume_value, psi_left, psi_right, inv_h, dx,
                 blocks, f_ends, derivs, d_mu, d_volume, dv_dax):
        """Exact derivatives of :func:`residual`'s rows and volume (the arrays of RegionTerms):

        blocks (R, 8, N, nv nu) local matrices of JACOBIAN_BLOCKS in [j, i] order; f_ends (R, 2, 3,
        N) dF/d(r, theta, tau) / h at the left/right vertex; derivs (R, 3, 3, N nv) d(row K, N,
        F)/d(a0, a1, p) as derivs[:, parameter, row]; d_mu (R, N nv) d(row N)/d mu; d_volume (R,
        3, ndof) dV/d(nodal r, theta, tau); dv_dax (R,) dV/d(a1 - a0). All outputs are overwritten."""
        sources = digest  # noqa: F841 - the cache key (module docstring)
        n_reg = fields.shape[0]
        n_el, nq = g.shape[1], g.shape[2]
        nu, nv = values.shape[0], project_value.shape[1]
        npair = nv * nu
        # the quadrature-point values are recomputed here rather than kept from residual(): in
        # compiled code that is cheaper than storing and passing them
        for i in range(n_reg):
            pi = p[i]
            derivs[i] = 0.0
            d_volume[i] = 0.0
            dvdax = 0.0
            for e in range(n_el):
                base = e * nv
                for b in range(blocks.shape[1]):
                    for m in range(npair):
                        blocks[i, b, e, m] = 0.0
                for j in range(nv):
                    d_mu[i, base + j] = 0.0
                for q in range(nq):
                    r = th = tau = rx = thx = 0.0
                    for k in range(nu):
                        d = trial_index[e * nu + k]
                        phi, dphi = values[k, q], values[k, nq + q]
                        r += fields[i, R, d] * phi
                        th += fields[i, THETA, d] * phi
                        tau += fields[i, TAU, d] * phi
                        rx += fields[i, R, d] * dphi
                        thx += fields[i, THETA, d] * dphi
                    r_safe = r if r > 0.0 else np.nan
                    gq, gxq = g[i, e, q], gx[i, e, q]
                    (k_r, k_th, k_rxi, k_axi, n_r, n_th, n_tau, n_thxi, n_a, n_axi, n_p, n_mu,
                     f_r, f_th, f_tau, f_p, v_r, v_th, v_axi) = weak_form_derivatives(
                        r_safe, th, tau, rx, thx, span[i] * gxq, r0sq[i, e, q], dr0sq[i, e, q], mu, pi)
                    for m in range(npair):
                        pvv, pgv, pvg = pair_value_value[q, m], pair_grad_value[q, m], pair_value_grad[q, m]
                        blocks[i, KR, e, m] += k_r * pvv + k_rxi * pgv
                        blocks[i, KTHETA, e, m] += k_th * pvv
                        blocks[i, NR, e, m] += n_r * pvv
                        blocks[i, NTHETA, e, m] += n_th * pvv + n_thxi * pgv
                        blocks[i, NTAU, e, m] += n_tau * pvv
                        blocks[i, FR, e, m] -= f_r * pvg          # (F): - int F v_xi
                        blocks[i, FTHETA, e, m] -= f_th * pvg
                        blocks[i, FTAU, e, m] -= f_tau * pvg
                    k_a0, k_a1 = -k_axi * gxq, k_axi * gxq                     # a = a0 + (a1 - a0) g
                    n_a0, n_a1 = n_a * (1.0 - gq) - n_axi * gxq, n_a * gq + n_axi * gxq
                    for j in range(nv):
                        pv = project_value[q, j]
                        derivs[i, A0, K, base + j] += k_a0 * pv
                        derivs[i, A1, K, base + j] += k_a1 * pv
                        derivs[i, A0, N, base + j] += n_a0 * pv
                        derivs[i, A1, N, base + j] += n_a1 * pv
                        derivs[i, P, N, base + j] += n_p * pv
                        d_mu[i, base + j] += n_mu * pv
                        derivs[i, P, F, base + j] -= f_p * project_grad[q, j]
                    for k in range(nu):
                        d = trial_index[e * nu + k]
                        d_volume[i, R, d] += v_r * volume_value[q, k]
                        d_volume[i, THETA, d] += v_th * volume_value[q, k]
                    dvdax += v_axi * gxq * dx[q]
                # d(row F)/dp end terms: dF/dp at the vertices
                fp_left = axial_force_derivatives(fields[i, R, e], fields[i, THETA, e], fields[i, TAU, e], pi)[3]
                fp_right = axial_force_derivatives(fields[i, R, e + 1], fields[i, THETA, e + 1],
                                                   fields[i, TAU, e + 1], pi)[3]
                for j in range(nv):
                    derivs[i, P, F, base + j] += (fp_right * psi_right[j] - fp_left * psi_left[j]) * inv_h
            dv_dax[i] = dvdax
            # dF/d(r, theta, tau) at the vertices (dofs 0..N), at each element's left (0) / right (1) end
            for v in range(n_el + 1):
                fr, fth, ftau, _ = axial_force_derivatives(fields[i, R, v], fields[i, THETA, v], fields[i, TAU, v], pi)
                if v < n_el:
                    f_ends[i, 0, R, v] = fr * inv_h
                    f_ends[i, 0, THETA, v] = fth * inv_h
                    f_ends[i, 0, TAU, v] = ftau * inv_h
                if v > 0:
                    f_ends[i, 1, R, v - 1] = fr * inv_h
                    f_ends[i, 1, THETA, v - 1] = fth * inv_h
                    f_ends[i, 1, TAU, v - 1] = ftau * inv_h

    return _cached_jit(residual), _cached_jit(jacobian)


residual, jacobian = _loops(SOURCES_DIGEST)
