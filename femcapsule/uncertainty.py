"""Measurement errors of a detachment experiment and their propagation to A, V and every step.

Measurement model
-----------------
Row k measures L_k, Dc_k and Pp_k with independent Gaussian errors of standard deviations
sigma_L,k, sigma_Dc,k and sigma_Pp,k (um, um, Pa: an error column of the CSV, else the fit's
option; sigma_L defaults to an estimate from the residuals, the others to 0). The model predicts
L at the *true* contact and suction, so the contact and suction errors are errors in variables.
They enter by **effective variance**: linearised about the measured values,

    L_k = L(theta, Dc_k, Pp_k) - g_k u_k - h_k w_k + e_k,   g_k = dL/dDc, h_k = dL/dPp,

(u_k, w_k the errors of Dc_k and Pp_k, e_k that of L_k), so the residual r_k = L(theta, Dc_k,
Pp_k) - L_k has variance sigma_k^2 = sigma_L,k^2 + g_k^2 sigma_Dc,k^2 + h_k^2 sigma_Pp,k^2 and the
maximum-likelihood estimate of theta = (A, V[, mu]) minimises sum r_k^2 / sigma_k^2; the slopes
are the model's at the current estimate and the weighted fit is iterated with them (the fit).
This marginalises the true Dc_k exactly for a model linear in Dc over +-sigma_Dc (the measured
contacts are known to ~0.1 um, over which L(Dc) is nearly straight), costs no extra unknowns, and
keeps one likelihood for the fit and the posterior (:mod:`femcapsule.posterior`). With sigma_L
estimated, sigma_L^2 = s^2 solves sum r_k^2 / (s^2 + v_k) = n - p (reduced chi-square 1;
s^2 = SSR / (n - p) without contact or suction errors; s^2 = 0 when the contact and suction
errors alone explain the scatter).

Propagation (delta method)
--------------------------
With J the model's dL_k/dtheta and W = diag(1 / sigma_k^2): Cov(theta) = (J^T W J)^-1, and the
estimate moves with the errors as dtheta = K (e - g u - h w), K = Cov J^T W. A per-step quantity
q_k = q(theta, Dc_k, Pp_k) (tau_c, theta_c, w_f, P_c) evaluated at the measured Dc_k, Pp_k errs by
Q dtheta + q_Dc u_k + q_Pp w_k, Q = dq/dtheta, so

    var q_k = Q Cov Q^T + q_Dc^2 sigma_Dc,k^2 + q_Pp^2 sigma_Pp,k^2
              - 2 (Q K[:, k]) (g_k q_Dc sigma_Dc,k^2 + h_k q_Pp sigma_Pp,k^2)

(the last term: the row's own contact error also moved theta), plus the second-order term of a
Gaussian theta, (1/2) tr(H Cov H Cov) with H = d^2 q / dtheta^2: where the family makes Q nearly
vanish along the A-V valley (w_f at mid contacts, P_c near a fold) the first-order term alone
understated the error several fold in the calibration runs. The fitted curve's standard error
at a row is sqrt(J_k Cov J_k^T) (with its second-order term). All derivatives come from the model
(:class:`femcapsule.rowmodel.RowModel`), never from the noisy data.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .errors import SceneError

__all__ = ["PARAMETER_UNITS", "STEP_QUANTITIES", "Propagation", "check_error_options", "estimate_length_variance",
           "propagate",
           "quantile_key", "row_errors", "se_key"]

# per-step quantity (value key) -> index into rowmodel.OBSERVABLES
STEP_QUANTITIES = {"length_fit_um": 0, "internal_pressure_ratio": 1, "tension_rim_mN_per_m": 2,
                   "contact_angle_deg": 3, "fracture_energy_mJ_per_m2": 4}
PARAMETER_UNITS = {"area": "um2", "volume": "um3", "shear_modulus": "mN_per_m"}
_UNITS = ("_um2", "_um3", "_um", "_mN_per_m", "_mJ_per_m2", "_deg", "_Pa")


def _split_unit(key: str) -> tuple[str, str]:
    for unit in _UNITS:
        if key.endswith(unit):
            return key[: -len(unit)], unit
    return key, ""


def se_key(key: str) -> str:
    """The standard-error key of a value key: ``tension_rim_mN_per_m`` -> ``tension_rim_se_mN_per_m``,
    ``internal_pressure_ratio`` -> ``internal_pressure_ratio_se`` (the unit stays last)."""
    stem, unit = _split_unit(key)
    return f"{stem}_se{unit}"


def quantile_key(key: str, q: int) -> str:
    """The posterior-quantile key: ``contact_angle_deg``, 16 -> ``contact_angle_q16_deg``."""
    stem, unit = _split_unit(key)
    return f"{stem}_q{q}{unit}"


def check_error_options(length_error=None, contact_error=0.0, suction_error=0.0):
    """SceneError naming the option for a negative or non-finite standard deviation."""
    for name, value in (("length_error", length_error), ("contact_error", contact_error),
                        ("suction_error", suction_error)):
        if value is not None and not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
            raise SceneError(f"{name} = {value!r}: a standard deviation must be a finite number >= 0", name)


def row_errors(experiment, rows, length_error=None, contact_error=0.0, suction_error=0.0):
    """(sigma_L, sigma_Dc, sigma_Pp) arrays (um, um, Pa) over ``rows`` (indices into the experiment):
    the row's error column where the CSV has one, else the option; sigma_L is NaN where it is to be
    estimated (no column, ``length_error`` None). SceneError for a negative or non-finite option."""
    check_error_options(length_error, contact_error, suction_error)
    rows = list(rows)
    out = []
    for quantity, default in (("length", length_error), ("contact_diameter", contact_error),
                              ("suction", suction_error)):
        column = experiment.errors.get(quantity)
        fill = math.nan if default is None else float(default)
        out.append(np.array([column[i] if column is not None else fill for i in rows], dtype=float))
    return tuple(out)


def estimate_length_variance(residuals, other_variance, dof: int, estimated=None) -> float:
    """s^2 >= 0 with sum r^2 / (s^2 m + v) = dof (module docstring; m = ``estimated``, the rows
    whose sigma_L is estimated, default all); 0 if the v alone give a reduced chi-square below 1;
    SSR / dof when every v is 0 and every row is estimated."""
    r2, v = np.asarray(residuals, float) ** 2, np.asarray(other_variance, float)
    m = np.ones_like(v) if estimated is None else np.asarray(estimated, float)
    if dof <= 0:
        raise ValueError("dof must be positive")
    if not np.any(v > 0) and np.all(m > 0):
        return float(r2.sum() / dof)
    chi2 = lambda s2: float(np.sum(r2 / (s2 * m + v))) - dof  # decreasing in s2
    if np.all(v > 0) and chi2(0.0) <= 0:
        return 0.0
    lo, hi = 0.0, float(r2.sum() / dof) + float(v.max())
    if np.any(v == 0):
        lo = 1e-300
    from scipy.optimize import brentq

    return float(brentq(chi2, lo, hi, xtol=1e-300, rtol=1e-12)) if chi2(hi) < 0 else hi


@dataclass
class Propagation:
    """The fit's covariance and every fitted row's standard errors (module docstring).

    ``names`` the fitted parameters; ``covariance`` (p x p, units of PARAMETER_UNITS); ``sigma``
    the effective standard deviation of each fitted row's residual (um); ``length_error`` sigma_L
    (um) where one value holds for every row (estimated, or given once), else None;
    ``length_error_estimated``; ``chi2`` = sum r^2 / sigma^2 and ``dof`` = n - p; ``step_se`` one
    dict per fitted row, {se key: value}; ``gain`` K (p x n).
    """

    names: tuple
    covariance: np.ndarray
    sigma: np.ndarray
    length_error: float | None
    length_error_estimated: bool
    chi2: float
    dof: int
    step_se: list = field(default_factory=list)
    gain: np.ndarray | None = None

    def se(self) -> dict:
        return {n: math.sqrt(self.covariance[i, i]) for i, n in enumerate(self.names)}

    def correlation(self, a: int = 0, b: int = 1) -> float:
        c = self.covariance
        return float(c[a, b] / math.sqrt(c[a, a] * c[b, b]))


def effective_variance(sigma_l2, sigma_dc, sigma_pp, derivatives, p: int) -> np.ndarray:
    """sigma_k^2 = sigma_L^2 + g^2 sigma_Dc^2 + h^2 sigma_Pp^2 per fitted row."""
    g = np.array([d[0, p] for d in derivatives])
    h = np.array([d[0, p + 1] for d in derivatives])
    return sigma_l2 + (g * sigma_dc) ** 2 + (h * sigma_pp) ** 2


def propagate(names, derivatives, residuals, sigma_l, sigma_dc, sigma_pp, hessians=None) -> Propagation | None:
    """The covariance of the fitted parameters and each row's standard errors.

    ``derivatives``: one (len(OBSERVABLES) x (p + 2)) matrix per fitted row, columns d/d(names...,
    Dc, Pp) (:meth:`femcapsule.rowmodel.RowModel.derivatives`); ``hessians`` optional, one
    (len(OBSERVABLES) x p x p) per row (:meth:`RowModel.hessians`); ``residuals`` L_model - L_meas
    (um); ``sigma_*`` from :func:`row_errors` over the same rows. None when undefined: fewer rows
    than parameters (or no more than them when sigma_L is estimated), a singular J^T W J, or a row
    without any variance.
    """
    p, n = len(names), len(derivatives)
    r = np.asarray(residuals, float)
    sigma_l, sigma_dc, sigma_pp = (np.asarray(a, float) for a in (sigma_l, sigma_dc, sigma_pp))
    estimated = bool(np.any(np.isnan(sigma_l)))
    other = effective_variance(0.0, sigma_dc, sigma_pp, derivatives, p)
    if estimated:
        if n <= p:
            return None
        known = ~np.isnan(sigma_l)
        s2 = estimate_length_variance(r, other + np.where(known, np.nan_to_num(sigma_l) ** 2, 0.0), n - p, ~known)
        sigma_l = np.where(known, sigma_l, math.sqrt(s2))
    elif n < p:
        return None
    var = sigma_l**2 + other
    if np.any(var <= 0) or not np.all(np.isfinite(var)):
        return None
    jac = np.array([d[0, :p] for d in derivatives])
    weight = 1.0 / var
    try:
        cov = np.linalg.inv(jac.T @ (weight[:, None] * jac))
    except np.linalg.LinAlgError:
        return None
    if not np.all(np.isfinite(cov)) or np.any(np.diag(cov) <= 0):
        return None
    gain = cov @ jac.T * weight[None, :]
    g = np.array([d[0, p] for d in derivatives])
    h = np.array([d[0, p + 1] for d in derivatives])
    step_se = []
    for k, d in enumerate(derivatives):
        out = {}
        for key, o in STEP_QUANTITIES.items():
            q = d[o, :p]
            v = float(q @ cov @ q)
            if hessians is not None:
                hc = hessians[k][o] @ cov
                v += 0.5 * float(np.trace(hc @ hc))
            if o:  # a per-step quantity: the row's own measurement errors too (module docstring)
                qd, qp = d[o, p], d[o, p + 1]
                v += (qd * sigma_dc[k]) ** 2 + (qp * sigma_pp[k]) ** 2
                v -= 2.0 * float(q @ gain[:, k]) * (g[k] * qd * sigma_dc[k] ** 2 + h[k] * qp * sigma_pp[k] ** 2)
            out[se_key(key)] = math.sqrt(max(v, 0.0))
        step_se.append(out)
    uniform = np.allclose(sigma_l, sigma_l[0], rtol=1e-12, atol=0.0)
    return Propagation(names=tuple(names), covariance=cov, sigma=np.sqrt(var),
                       length_error=float(sigma_l[0]) if uniform else None, length_error_estimated=estimated,
                       chi2=float(np.sum(r**2 * weight)), dof=n - p, step_se=step_se, gain=gain)
