"""The membrane's constitutive law: the one copy every solver uses.

An area-incompressible membrane with shear modulus ``mu`` and no bending stiffness (Evans-Skalak,
Berk & Evans 1991 Eqs. 7-10; docs/model.md). With principal stretches ``lambda_m`` (meridional)
and ``lambda_phi`` (circumferential), local area conservation is ``lambda_m * lambda_phi = 1`` and
the shear law is

    tau_m - tau_phi = mu (lambda_m**2 - lambda_phi**2).

It is the incompressible neo-Hookean membrane: with the strain energy per unit (reference =
current) area

    W = mu / 2 (lambda_m**2 + lambda_phi**2 - 2)

and an isotropic multiplier ``T`` of the constraint ``lambda_m lambda_phi = 1``, the tensions are
``tau_i = T + lambda_i dW/dlambda_i = T + mu lambda_i**2``. Only the difference
``tau_m - tau_phi`` is constitutive; the mean tension ``(tau_m + tau_phi) / 2`` is fixed by
equilibrium (it is the Lagrange multiplier of incompressibility).

Every solver works with ``x = lambda_phi**2 = r**2 / r0(a)**2`` (no square roots; ``lambda_m =
1 / lambda_phi`` on the incompressible path):

    D(x)     = mu (1/x - x)               = tau_m - tau_phi     (:func:`shear_difference_x`)
    dD/dx    = -mu (1/x**2 + 1)                                 (:func:`shear_difference_dx`)
    W(x)     = mu/2 (1/x + x - 2)                               (:func:`strain_energy_x`)

These three are plain arithmetic on floats or numpy arrays, with no numpy calls, so that the
compiled FE kernels (``numba.njit`` of these very functions), the scalar right-hand sides of the
shooting and collocation solvers and the vectorised numpy code all evaluate the same law. The
functions of ``lambda_phi`` below are the readable forms, for the profiles and the tests.

Units: tensions and ``mu`` in the same unit (femcapsule uses the tension scale Pp Rp / 2, so
``mu = 2 mu_dim / (Pp Rp)``); stretches are dimensionless. Stretches must be positive (no check,
for speed in the assembly loops).
"""

from __future__ import annotations

import numpy as np


# ---- the law, in x = lambda_phi**2 (plain arithmetic: numba compiles these as they are) ------
def shear_difference_x(x, mu):
    """``tau_m - tau_phi = mu (1/x - x)`` with ``x = lambda_phi**2``."""
    return mu * (1.0 / x - x)


def shear_difference_dx(x, mu):
    """``d(tau_m - tau_phi)/dx = -mu (1/x**2 + 1)``."""
    return -mu * (1.0 / (x * x) + 1.0)


def strain_energy_x(x, mu):
    """``W = mu/2 (1/x + x - 2)`` per unit area on the incompressible path (>= 0, 0 at x = 1)."""
    return 0.5 * mu * (1.0 / x + x - 2.0)


# ---- readable forms in the stretches ----------------------------------------------------------
def strain_energy(lambda_m, lambda_phi, mu):
    """Neo-Hookean strain energy per unit area, ``W = mu/2 (lambda_m^2 + lambda_phi^2 - 2)``.

    Zero in the reference state; on the incompressible path ``lambda_m = 1 / lambda_phi`` it is
    ``mu/2 (lambda_phi - 1/lambda_phi)**2 >= 0`` (= :func:`strain_energy_x` of lambda_phi**2).
    """
    lambda_m = np.asarray(lambda_m, dtype=float)
    lambda_phi = np.asarray(lambda_phi, dtype=float)
    return 0.5 * mu * (lambda_m**2 + lambda_phi**2 - 2.0)


def shear_difference(lambda_phi, mu):
    """``tau_m - tau_phi = mu (lambda_m^2 - lambda_phi^2)`` with ``lambda_m = 1 / lambda_phi``."""
    lambda_phi = np.asarray(lambda_phi, dtype=float)
    return shear_difference_x(lambda_phi * lambda_phi, mu)


def shear_difference_sq(stretch_sq, mu):
    """Shear difference and its derivative in terms of ``x = lambda_phi**2``.

    Returns
    -------
    (D, dD_dx) : arrays
        ``D = mu (1/x - x)`` (= tau_m - tau_phi) and ``dD/dx = -mu (1/x**2 + 1)``.
    """
    x = np.asarray(stretch_sq, dtype=float)
    return shear_difference_x(x, mu), shear_difference_dx(x, mu)


def tensions(mean_tension, lambda_phi, mu):
    """Principal tensions from the mean tension ``(tau_m + tau_phi)/2`` and the circumferential stretch.

    Returns ``(tau_m, tau_phi) = (mean + D/2, mean - D/2)`` with ``D`` from :func:`shear_difference`.
    """
    d = shear_difference(lambda_phi, mu)
    mean_tension = np.asarray(mean_tension, dtype=float)
    return mean_tension + 0.5 * d, mean_tension - 0.5 * d


def tau_phi_from_tau_m(tau_m, lambda_phi, mu):
    """Circumferential tension given the meridional one: ``tau_m - mu (lambda_m^2 - lambda_phi^2)``."""
    return np.asarray(tau_m, dtype=float) - shear_difference(lambda_phi, mu)


def tensions_from_energy(isotropic_multiplier, lambda_m, lambda_phi, mu):
    """``tau_i = T + lambda_i dW/dlambda_i`` for the neo-Hookean ``W`` (at ``lambda_m lambda_phi = 1``).

    ``T`` is the multiplier of the incompressibility constraint; the result satisfies the shear law
    exactly whatever ``T`` is.
    """
    lambda_m = np.asarray(lambda_m, dtype=float)
    lambda_phi = np.asarray(lambda_phi, dtype=float)
    return isotropic_multiplier + mu * lambda_m**2, isotropic_multiplier + mu * lambda_phi**2


def stretch(r, r0_squared):
    """``lambda_phi = r / r0`` from ``r`` and ``r0**2`` (arrays), with the limit 1 at a pole, where
    ``r`` or ``r0`` vanishes (both go like sqrt(a / pi) there; a reference map evaluated at the
    pole can return r0 ~ 1e-8 instead of 0, and r = 0 / r0 would make lambda_m infinite)."""
    r, r0_squared = np.broadcast_arrays(np.asarray(r, dtype=float), np.asarray(r0_squared, dtype=float))
    out = np.ones(r.shape)
    ok = (r0_squared > 1e-24) & (r > 0)
    out[ok] = r[ok] / np.sqrt(r0_squared[ok])
    return out
