"""The posterior of a fit's parameters by MCMC (emcee), and credible intervals of every step.

Likelihood: the fit's measurement model (:mod:`femcapsule.uncertainty`): the residual
r_k(theta) = L(theta, Dc_k, Pp_k) - L_k of every analysed row is Gaussian with the effective
standard deviation sigma_k of the fit (contact and suction errors marginalised by effective
variance; an estimated sigma_L is plugged in, not sampled). Prior: flat in theta = (A, V[, mu])
over the scenes the model accepts where every analysed row has an equilibrium of the fitted family;
zero elsewhere.

Model runs: each row's L at theta by :meth:`femcapsule.rowmodel.RowModel.length`, a direct
solve of the row's own family next to its fitted equilibrium (for the fluid model the exact root
of the volume constraint, ~0.4 ms a row), not a continuation over the rows. The posterior records
``likelihood_check_um``: the largest difference between that L and a fresh solve of the method
(every equilibrium, the nearest chosen) over every row at CHECK_POINTS posterior draws.

Sampler: ``emcee.EnsembleSampler`` (the affine-invariant stretch move: the A-V correlation of
~0.999 costs it nothing), ``walkers`` walkers started from N(theta_hat, Cov) of the delta
method, ``steps`` steps of which the first ``burn`` (default steps // 4) are discarded. Diagnostics:
mean acceptance fraction, the integrated autocorrelation time of each parameter
(``get_autocorr_time(quiet=True)``: a chain shorter than 50 times it is flagged in the summary)
and the effective samples walkers x (steps - burn) / max(tau). ``seed`` makes it reproducible.

Per-step credible intervals: for ``draws`` thinned posterior samples, every row's observables
at theta_s plus its own measurement errors: the true Dc_k, Pp_k are drawn from their Gaussian
given theta_s and the row's residual (linearised: with u the error of Dc_k,
E[u | r] = -g_k sigma_Dc^2 r_k / sigma_k^2, var = sigma_Dc^2 (1 - g_k^2 sigma_Dc^2 / sigma_k^2),
likewise for Pp) and carried by the row's slopes. Quantiles 16, 50, 84 under the keys of
:func:`femcapsule.uncertainty.quantile_key`.

emcee is an optional dependency (``pip install 'femcapsule[fit]'``): :func:`require_emcee`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from .errors import InfeasibleGeometry, SceneError
from .uncertainty import PARAMETER_UNITS, STEP_QUANTITIES, quantile_key

__all__ = ["CHECK_POINTS", "Posterior", "check_options", "require_emcee", "sample_posterior"]

CHECK_POINTS = 4
QUANTILES = (16, 50, 84)


def require_emcee():
    """The emcee module, or SceneError naming the pip command that installs it."""
    try:
        import emcee
    except ImportError:
        raise SceneError("the posterior needs emcee: pip install 'femcapsule[fit]' (or pip install emcee)",
                         "--posterior") from None
    return emcee


@dataclass
class Posterior:
    """An MCMC posterior of a fit (module docstring). ``samples`` (N x p) after burn-in, flat;
    ``step_quantiles`` {row: {quantile key: value}}; ``step_sd`` {row: {value key: sd}}."""

    names: tuple
    samples: np.ndarray
    walkers: int
    steps: int
    burn: int
    seed: int | None
    acceptance: float
    autocorrelation: dict
    effective_samples: float
    likelihood_check_um: float
    seconds: float
    step_quantiles: dict = field(default_factory=dict)
    step_sd: dict = field(default_factory=dict)
    draws: int = 0

    def parameter_stats(self) -> dict:
        out = {}
        for i, n in enumerate(self.names):
            x = self.samples[:, i]
            q16, q50, q84 = np.percentile(x, QUANTILES)
            out[n] = {"mean": float(x.mean()), "sd": float(x.std(ddof=1)), "q16": float(q16), "q50": float(q50),
                      "q84": float(q84), "unit": PARAMETER_UNITS[n]}
        return out

    def to_dict(self) -> dict:
        tau_max = max(self.autocorrelation.values())
        return {
            "sampler": "emcee", "walkers": self.walkers, "steps": self.steps, "burn": self.burn, "seed": self.seed,
            "acceptance_fraction": self.acceptance, "autocorrelation_time": dict(self.autocorrelation),
            "effective_samples": self.effective_samples,
            "chain_long_enough": bool(math.isfinite(tau_max) and self.steps - self.burn >= 50 * tau_max),
            "parameters": self.parameter_stats(),
            "correlation": float(np.corrcoef(self.samples[:, 0], self.samples[:, 1])[0, 1]),
            "draws": self.draws, "likelihood_check_um": self.likelihood_check_um, "seconds": self.seconds,
        }

    def summary_line(self) -> str:
        stats = self.parameter_stats()
        parts = [f"{n} {s['q50']:.5g} [{s['q16']:.5g}, {s['q84']:.5g}]" for n, s in stats.items()]
        tau = max(self.autocorrelation.values())
        short = "" if self.steps - self.burn >= 50 * tau else " (chain shorter than 50 tau: lengthen it)"
        return (f"posterior (emcee, {self.walkers} walkers x {self.steps} steps, burn {self.burn}): "
                f"{', '.join(parts)} (median [16 %, 84 %]); acceptance {self.acceptance:.2f}, tau {tau:.3g} steps, "
                f"{self.effective_samples:.0f} effective samples{short}")


def check_options(parameters: int, *, walkers: int = 16, steps: int = 500, burn: int | None = None, **_) -> int:
    """SceneError for ``walkers`` < max(4, 2 p), ``steps`` < 20 or ``burn`` outside [0, steps);
    returns the burn-in (default steps // 4)."""
    if walkers < max(4, 2 * parameters):
        raise SceneError(f"--walkers {walkers}: at least max(4, 2 x {parameters} parameters) are needed", "--walkers")
    if steps < 20:
        raise SceneError(f"--posterior-steps {steps}: at least 20", "--posterior-steps")
    burn = steps // 4 if burn is None else burn
    if not 0 <= burn < steps:
        raise SceneError(f"burn = {burn}: allowed range 0 <= burn < steps = {steps}", "burn")
    return burn


def sample_posterior(fit, *, walkers: int = 16, steps: int = 500, burn: int | None = None, seed: int | None = None,
                     draws: int = 200, progress: bool = False) -> Posterior:
    """Sample the posterior of ``fit``'s parameters (a :class:`femcapsule.fit.FitResult` with a
    covariance) and the credible intervals of every analysed row (module docstring).

    Raises SceneError without emcee, for ``walkers`` < 2 p or fewer than 4, ``steps`` < 20, a
    ``burn`` outside [0, steps), or a fit without covariance (fewer rows than needed).
    """
    emcee = require_emcee()
    prop = fit.propagation
    if prop is None:
        raise SceneError("the posterior needs the fit's covariance: more fitted rows than parameters", "--posterior")
    names, p = fit.names, len(fit.names)
    burn = check_options(p, walkers=walkers, steps=steps, burn=burn)
    model = fit.rowmodel
    rows = [fit.model_rows[m] for m in range(len(model))]
    analysed = [m for m, i in enumerate(rows) if i in fit.step_errors]
    measured = np.array([fit.experiment.length[rows[m]] for m in analysed])
    sigma = np.array([fit.step_errors[rows[m]]["length_sigma_um"] for m in analysed])
    theta_hat = np.array([fit.parameters()[n] for n in names])

    def log_prob(theta):
        point = dict(zip(names, theta))
        total = 0.0
        for m, lm, s in zip(analysed, measured, sigma):
            try:
                r = model.length(m, point) - lm
            except InfeasibleGeometry:
                return -math.inf
            total += (r / s) ** 2
        return -0.5 * total

    rng = np.random.default_rng(seed)
    start = []
    for _ in range(50 * walkers):
        theta = rng.multivariate_normal(theta_hat, prop.covariance)
        if math.isfinite(log_prob(theta)):
            start.append(theta)
        if len(start) == walkers:
            break
    if len(start) < walkers:
        raise SceneError("the posterior's walkers could not be started: the fitted family has no equilibrium "
                         "near most of the Gaussian approximation of the fit", "--posterior")
    tic = time.perf_counter()
    sampler = emcee.EnsembleSampler(walkers, p, log_prob)
    sampler.random_state = np.random.RandomState(None if seed is None else seed % 2**32).get_state()
    sampler.run_mcmc(np.array(start), steps, progress=progress)
    chain = sampler.get_chain(discard=burn, flat=True)
    tau = {n: float(t) for n, t in zip(names, _autocorrelation_time(sampler, burn))}
    tau_max = max(tau.values())
    ess = float(walkers * (steps - burn) / tau_max) if tau_max > 0 and math.isfinite(tau_max) else float(len(chain))

    # the likelihood's model against fresh solves at a few posterior points
    picks = chain[rng.choice(len(chain), size=min(CHECK_POINTS, len(chain)), replace=False)]
    check = 0.0
    for theta in picks:
        point = dict(zip(names, theta))
        for m in analysed:
            fresh = model.fresh(m, point)
            check = max(check, abs(model.length(m, point) - fresh.length * fresh.problem.pipette_radius_um))

    # per-step credible intervals
    thin = chain[rng.choice(len(chain), size=min(draws, len(chain)), replace=False)]
    values = {m: [] for m in analysed}
    for theta in thin:
        point = dict(zip(names, theta))
        for m, lm, s in zip(analysed, measured, sigma):
            d = fit.derivatives[rows[m]]
            obs = model.value(m, point)
            u, w = _measurement_draw(fit, rows[m], d, obs[0] - lm, s, p, rng)
            shifted = obs + d[:, p] * u + d[:, p + 1] * w
            shifted[0] = obs[0]  # the fitted curve's band: the model only
            values[m].append(shifted)
    quantiles, sds = {}, {}
    for m in analysed:
        v = np.array(values[m])
        qs = np.percentile(v, QUANTILES, axis=0)
        quantiles[rows[m]] = {quantile_key(key, q): float(qs[j, o]) for key, o in STEP_QUANTITIES.items()
                              for j, q in enumerate(QUANTILES)}
        sds[rows[m]] = {key: float(v[:, o].std(ddof=1)) for key, o in STEP_QUANTITIES.items()}
    return Posterior(names=tuple(names), samples=chain, walkers=walkers, steps=steps, burn=burn, seed=seed,
                     acceptance=float(np.mean(sampler.acceptance_fraction)), autocorrelation=tau,
                     effective_samples=ess, likelihood_check_um=float(check), seconds=time.perf_counter() - tic,
                     step_quantiles=quantiles, step_sd=sds, draws=len(thin))


def _autocorrelation_time(sampler, burn):
    """emcee's integrated autocorrelation time per parameter; its 'chain too short' notice (a
    logging warning) is not printed: the summary says it."""
    import logging

    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)
    try:
        return sampler.get_autocorr_time(discard=burn, quiet=True)
    finally:
        root.setLevel(level)


def _measurement_draw(fit, row, d, residual, sigma, p, rng):
    """(u, w): the true Dc and Pp minus the measured ones, drawn given the row's residual (module
    docstring)."""
    _, sig_dc, sig_pp = (float(e[row]) for e in fit.errors)
    g, h = d[0, p], d[0, p + 1]
    a, b = g * sig_dc**2, h * sig_pp**2
    mean = -np.array([a, b]) * residual / sigma**2
    cov = np.array([[sig_dc**2 - a * a / sigma**2, -a * b / sigma**2], [-a * b / sigma**2, sig_pp**2 - b * b / sigma**2]])
    if not np.any(cov.diagonal() > 0):
        return 0.0, 0.0
    cov = 0.5 * (cov + cov.T) + 1e-300 * np.eye(2)
    u, w = rng.multivariate_normal(mean, cov, method="eigh")
    return float(u), float(w)
