"""The shear law of femcapsule.membrane against the neo-Hookean energy and finite differences."""

import numpy as np
import pytest

from femcapsule import membrane

STRETCHES = np.linspace(0.4, 2.5, 43)
MODULI = (0.0, 0.48, 3.0)


@pytest.mark.parametrize("mu", MODULI)
def test_shear_law_matches_energy_derivative(mu):
    """On the incompressible path, tau_phi - tau_m = lambda_phi dW/dlambda_phi (work conjugacy).

    W(lambda_phi) = mu/2 (lambda_phi^-2 + lambda_phi^2 - 2); central differences with step 1e-6
    have truncation error ~1e-12, so the tolerance is 1e-8 (relative to mu).
    """
    step = 1e-6

    def energy(lp):
        return membrane.strain_energy(1.0 / lp, lp, mu)

    dw = (energy(STRETCHES + step) - energy(STRETCHES - step)) / (2 * step)
    expected = -STRETCHES * dw  # tau_m - tau_phi
    assert np.allclose(membrane.shear_difference(STRETCHES, mu), expected, rtol=0, atol=1e-8 * max(mu, 1.0))


@pytest.mark.parametrize("mu", MODULI)
def test_tensions_from_energy_obey_shear_law(mu):
    """tau_i = T + lambda_i dW/dlambda_i gives tau_m - tau_phi = mu (lm^2 - lp^2) for any T."""
    lam_m = 1.0 / STRETCHES
    for multiplier in (-1.0, 0.0, 2.5):
        tm, tp = membrane.tensions_from_energy(multiplier, lam_m, STRETCHES, mu)
        assert np.allclose(tm - tp, mu * (lam_m**2 - STRETCHES**2), rtol=1e-14, atol=1e-14)
        # and lambda_i dW/dlambda_i by central differences of the unconstrained W
        h = 1e-6
        w_plus = membrane.strain_energy(lam_m + h, STRETCHES, mu)
        dw_dm = (w_plus - membrane.strain_energy(lam_m - h, STRETCHES, mu)) / (2 * h)
        assert np.allclose(tm - multiplier, lam_m * dw_dm, atol=1e-8)


@pytest.mark.parametrize("mu", MODULI)
def test_squared_form_and_its_derivative(mu):
    """shear_difference_sq(x) equals shear_difference(sqrt x); its derivative matches central differences."""
    x = STRETCHES**2
    d, dd = membrane.shear_difference_sq(x, mu)
    assert np.allclose(d, membrane.shear_difference(STRETCHES, mu), rtol=1e-14, atol=1e-14)
    h = 1e-6
    fd = (membrane.shear_difference_sq(x + h, mu)[0] - membrane.shear_difference_sq(x - h, mu)[0]) / (2 * h)
    assert np.allclose(dd, fd, rtol=1e-7, atol=1e-9)


def test_reference_state_and_mean_tension():
    """No shear at lambda = 1 and zero energy there; tensions() splits around the mean exactly."""
    assert membrane.shear_difference(1.0, 0.7) == 0.0
    assert membrane.strain_energy(1.0, 1.0, 0.7) == 0.0
    tm, tp = membrane.tensions(2.0, STRETCHES, 0.7)
    assert np.allclose(0.5 * (tm + tp), 2.0, rtol=1e-15)
    assert np.allclose(tm - tp, membrane.shear_difference(STRETCHES, 0.7), rtol=1e-14, atol=1e-14)
    assert np.allclose(membrane.tau_phi_from_tau_m(tm, STRETCHES, 0.7), tp, rtol=1e-14, atol=1e-14)
    # the energy on the incompressible path is non-negative, zero only at lambda = 1
    w = membrane.strain_energy(1.0 / STRETCHES, STRETCHES, 0.7)
    assert np.all(w >= -1e-15)
    assert np.allclose(w, 0.35 * (STRETCHES - 1.0 / STRETCHES) ** 2, rtol=1e-12, atol=1e-15)
