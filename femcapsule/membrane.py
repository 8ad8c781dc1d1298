"""The membrane's constitutive law, in one place.

An area-incompressible membrane with shear modulus ``mu`` and no bending stiffness (Evans-Skalak,
seed Eqs. 7-10; ``physics.md``). With principal stretches ``lambda_m`` (meridional) and
``lambda_phi`` (circumferential), local area conservation is ``lambda_m * lambda_phi = 1`` and the
shear law is

    tau_m - tau_phi = mu (lambda_m**2 - lambda_phi**2).

It is the incompressible neo-Hookean membrane: with the strain energy per unit (reference = current)
area

    W = mu / 2 (lambda_m**2 + lambda_phi**2 - 2)

and an isotropic multiplier ``T`` of the constraint ``lambda_m lambda_phi = 1``, the tensions are
``tau_i = T + lambda_i dW/dlambda_i = T + mu lambda_i**2``. Only the difference
``tau_m - tau_phi`` is constitutive; the mean tension ``(tau_m + tau_phi) / 2`` is fixed by
equilibrium (it is the Lagrange multiplier of incompressibility).

Units: tensions and ``mu`` in the same unit (femcapsule uses the tension scale Pp Rp / 2, so
``mu = 2 mu_dim / (Pp Rp)``); stretches are dimensionless. All functions take numpy arrays (or
floats) and broadcast; stretches must be positive (no check, for speed in the assembly loops).

The finite-element solver works with ``x = lambda_phi**2 = r**2 / r0**2`` (no square roots) and
needs the derivative of the shear difference with respect to it: :func:`shear_difference_sq`.
"""

from __future__ import annotations

import numpy as np


def strain_energy(lambda_m, lambda_phi, mu):
    """Neo-Hookean strain energy per unit area, ``W = mu/2 (lambda_m^2 + lambda_phi^2 - 2)``.

    Zero in the reference state; on the incompressible path ``lambda_m = 1 / lambda_phi`` it is
    ``mu/2 (lambda_phi - 1/lambda_phi)**2 >= 0``.
    """
    lambda_m = np.asarray(lambda_m, dtype=float)
    lambda_phi = np.asarray(lambda_phi, dtype=float)
    return 0.5 * mu * (lambda_m**2 + lambda_phi**2 - 2.0)


def shear_difference(lambda_phi, mu):
    """``tau_m - tau_phi = mu (lambda_m^2 - lambda_phi^2)`` with ``lambda_m = 1 / lambda_phi``."""
    lambda_phi = np.asarray(lambda_phi, dtype=float)
    return mu * (1.0 / lambda_phi**2 - lambda_phi**2)


def shear_difference_sq(stretch_sq, mu):
    """Shear difference and its derivative in terms of ``x = lambda_phi**2``.

    Returns
    -------
    (D, dD_dx) : arrays
        ``D = mu (1/x - x)`` (= tau_m - tau_phi) and ``dD/dx = -mu (1/x**2 + 1)``.
    """
    x = np.asarray(stretch_sq, dtype=float)
    inv = 1.0 / x
    return mu * (inv - x), -mu * (inv * inv + 1.0)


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
