"""The weak form's pointwise math, written once: integrands of (K), (N), (F), the volume and their
derivatives.

On a region mapped to xi in [0, 1] (material coordinate a(xi), a_xi = da/dxi; arc length per
unit xi s_xi = a_xi / (2 pi r); lambda_phi^2 = x = r^2 / r0(a)^2; shear law of
:mod:`femcapsule.membrane`: D = tau_m - tau_phi = mu (1/x - x)), the rows of the discrete system
are, for every test function v of W_{k-1}:

    (K) kinematics        int ( r_xi - s_xi cos(theta) ) v dxi = 0
    (N) normal balance    int ( tau theta_xi + s_xi [ (tau - D) sin(theta)/r - p ] ) v dxi = 0
    (F) axial balance     sum_e [F v]_e - int F v_xi dxi = 0,   F = r tau sin(theta) - p r^2 / 2
    volume                V = int r sin(theta) a_xi / 2 dxi

with tau = tau_m and p twice the pressure difference across the membrane (the package docstring
derives them). The functions below give the integrands at one point and their exact partial
derivatives. They are plain arithmetic (``np.sin``/``np.cos`` and operators only, no branches, no
array calls), so that

* numpy runs them on whole arrays of quadrature points as they are (the numpy assembly,
  :mod:`femcapsule.fe.assembly`), and
* numba compiles the very same functions, called at each point inside the compiled element loops
  (:mod:`femcapsule.fe.compiled` njit-s them together with membrane's shear law).

Arguments (floats or broadcastable arrays): ``r``, ``theta``, ``tau`` and their xi-derivatives
``r_xi``, ``theta_xi``; ``a_xi``; ``r0sq`` = r0(a)^2 and ``dr0sq_da`` = d(r0^2)/da; ``mu``
(dimensionless shear modulus); ``p`` (twice the pressure difference). Units: lengths / Rp, areas /
Rp^2, tensions / (Pp Rp / 2). Failure modes: r <= 0 or r0sq <= 0 give inf/nan (no check, for
speed; the assembly replaces r <= 0 by nan so that a failed Newton iterate has a non-finite
residual in both assemblies alike).

The scikit-fem statement of the same forms (:func:`skfem_forms`) is the readable oracle the tests
check both assemblies' loops against; ``tests/test_fe.py`` also states the integrands once more,
independently (from the stretches), as the check of this file, and a finite-difference Jacobian
checks the derivatives.
"""

from __future__ import annotations

import numpy as np

from ..geometry import TWO_PI
from ..membrane import shear_difference_dx, shear_difference_x

# the unknown fields of a region, by name: nodal values fields[R], fields[THETA], fields[TAU]
FIELDS = ("r", "theta", "tau")
R, THETA, TAU = 0, 1, 2
# the weak equations of a region, by name: rows[K], rows[N], rows[F]
EQUATIONS = ("kinematics", "normal", "axial")
K, N, F = 0, 1, 2
# the scalars a region's rows depend on: its material interval [a0, a1] and p
REGION_PARAMETERS = ("a0", "a1", "p")
A0, A1, P = 0, 1, 2
# the (equation, field) blocks of the local Jacobian that are not identically zero, in the order
# the assemblies store them ((K, tau) vanishes: the kinematics do not involve the tension)
JACOBIAN_BLOCKS = ((K, R), (K, THETA), (N, R), (N, THETA), (N, TAU), (F, R), (F, THETA), (F, TAU))
KR, KTHETA, NR, NTHETA, NTAU, FR, FTHETA, FTAU = range(len(JACOBIAN_BLOCKS))
INV_TWO_PI = 1.0 / TWO_PI


def axial_force(r, theta, tau, p):
    """F = r tau_m sin(theta) - p r^2 / 2: the axial force (first integral, per 2 pi).

    (F) is its weak derivative; evaluated exactly at the element ends, F is conserved at every
    vertex to solver tolerance."""
    return _axial_force(r, np.sin(theta), tau, p)


def axial_force_derivatives(r, theta, tau, p):
    """(dF/dr, dF/dtheta, dF/dtau, dF/dp) of :func:`axial_force`."""
    return _axial_force_derivatives(r, np.sin(theta), np.cos(theta), tau, p)


# the same with sin(theta), cos(theta) given (the weak form has them already: numpy then computes
# each sine and cosine once per point)
def _axial_force(r, sin_theta, tau, p):
    return r * tau * sin_theta - 0.5 * p * r * r


def _axial_force_derivatives(r, sin_theta, cos_theta, tau, p):
    return tau * sin_theta - p * r, r * tau * cos_theta, r * sin_theta, (-0.5 * r) * r


def weak_form(r, theta, tau, r_xi, theta_xi, a_xi, r0sq, mu, p):
    """Integrands (kinematics, normal, axial, volume) at a point: of (K) and (N) (times v), the
    axial force F of (F) (its interior part is -F v_xi) and of the volume."""
    c, s = np.cos(theta), np.sin(theta)
    s_xi = a_xi / (TWO_PI * r)                                  # ds/dxi = (da/dxi) / (2 pi r)
    tau_phi = tau - shear_difference_x(r * r / r0sq, mu)       # tau_phi = tau_m - D(lambda_phi^2)
    kinematics = r_xi - s_xi * c
    normal = tau * theta_xi + s_xi * (tau_phi * s / r - p)
    return kinematics, normal, _axial_force(r, s, tau, p), 0.5 * r * s * a_xi


def weak_form_derivatives(r, theta, tau, r_xi, theta_xi, a_xi, r0sq, dr0sq_da, mu, p):
    """Exact partial derivatives of :func:`weak_form`'s integrands, as a tuple:

        k_r, k_theta, k_r_xi, k_a_xi,
        n_r, n_theta, n_tau, n_theta_xi, n_a, n_a_xi, n_p, n_mu,
        f_r, f_theta, f_tau, f_p,
        v_r, v_theta, v_a_xi

    (k, n, f, v: kinematics, normal, axial force, volume; subscripts: the variable). Omitted ones
    vanish: (K) does not depend on tau, theta_xi, a, p or mu; F not on the derivatives, a or mu; the
    volume not on tau. ``k_r_xi`` is the constant 1. ``n_mu`` uses that the law is linear in mu
    (D = mu D(x; mu = 1)): the residual is affine in mu.
    """
    # (written to need few array operations: numpy runs each one over all quadrature points)
    c, s = np.cos(theta), np.sin(theta)
    inv_r = 1.0 / r
    s_xi_a_xi = inv_r * INV_TWO_PI                              # d s_xi / d a_xi
    s_xi = a_xi * s_xi_a_xi                                     # s_xi = a_xi / (2 pi r)
    s_xi_over_r = s_xi * inv_r                                  # = -d s_xi / dr
    inv_r0sq = 1.0 / r0sq
    x = r * r * inv_r0sq                                        # lambda_phi^2
    shear_unit = shear_difference_x(x, 1.0)                     # D / mu
    tau_phi = tau - mu * shear_unit
    d_dx = shear_difference_dx(x, mu)
    tau_phi_r = (d_dx * r) * (-2.0 * inv_r0sq)                  # dx/dr = 2 r / r0^2
    tau_phi_a = (d_dx * x) * (dr0sq_da * inv_r0sq)              # dx/da = -x (r0^2)' / r0^2
    s_r = s * inv_r
    hoop = tau_phi * s_r - p                                    # normal = tau theta_xi + s_xi hoop
    s_xi_s_r = s_xi * s_r
    half_r = 0.5 * r
    f_r, f_theta, f_tau, f_p = _axial_force_derivatives(r, s, c, tau, p)
    return (
        s_xi_over_r * c, s_xi * s, 1.0, -s_xi_a_xi * c,
        s_xi_s_r * (tau_phi_r - tau_phi * inv_r) - s_xi_over_r * hoop, s_xi_over_r * tau_phi * c,
        theta_xi + s_xi_s_r, tau, s_xi_s_r * tau_phi_a, s_xi_a_xi * hoop, -s_xi, -s_xi_s_r * shear_unit,
        f_r, f_theta, f_tau, f_p,
        (0.5 * a_xi) * s, half_r * c * a_xi, half_r * s,
    )


def skfem_forms(kind, a0: float, a1: float, p: float, mu: float, reference):
    """The weak forms (K), (N), (F) and the volume as scikit-fem forms: the readable statement.

    Returns ``(kinematics, normal, axial_interior, volume)``: two ``LinearForm`` on the test space
    W_{k-1}, the interior part ``-int F v_xi`` of (F) as a ``LinearForm``, and a ``Functional``.
    Pass the fields as ``r``, ``theta``, ``tau`` (``trial.interpolate(...)``). ``kind`` is the
    region's map (:func:`femcapsule.fe.maps.material_map`). They define the same rows as the
    production assembly (unscaled: multiply by 1/h to compare), which needs the exact derivatives
    too; ``tests/test_fe.py`` checks both assemblies against ``skfem.asm`` of these forms. They call
    :func:`weak_form`, so they state the forms, not an independent copy of the integrands: the
    tests' independent check of the integrands themselves is the finite-difference Jacobian and
    the agreement with the shooting solver.
    """
    from skfem import Functional, LinearForm

    from .maps import material_map

    def integrands(w):
        a, a_xi, _, _ = material_map(kind, w.x[0], a0, a1)
        r, theta, tau = np.asarray(w["r"]), np.asarray(w["theta"]), np.asarray(w["tau"])
        return weak_form(r, theta, tau, w["r"].grad[0], w["theta"].grad[0], a_xi,
                         reference.radius_squared(a), mu, p)

    @LinearForm
    def kinematics(v, w):
        return integrands(w)[K] * v

    @LinearForm
    def normal(v, w):
        return integrands(w)[N] * v

    @LinearForm
    def axial_interior(v, w):
        return -integrands(w)[F] * v.grad[0]

    @Functional
    def volume(w):
        return integrands(w)[3]

    return kinematics, normal, axial_interior, volume
