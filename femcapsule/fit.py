"""Fitting the capsule's area A and volume V to a detachment experiment, then analysing each row.

:func:`fit_experiment` reads an experiment (:mod:`femcapsule.experiment`), predicts the
end-to-end length L at every measured (contact, suction) by one equilibrium family followed from
the largest contact (:mod:`femcapsule.follow`), and minimises the squared length residuals over
(A, V) by least squares from a global start grid of the fluid model; with shear the fluid optimum
starts a final fit of the full model (with ``fit_shear`` also of the shear modulus). The
measurement errors of L, Dc and Pp weight the fit by effective variance and are propagated to
A, V and every row's tension, contact angle, fracture energy and P_c by the delta method with the
model's own derivatives (:mod:`femcapsule.uncertainty`, :mod:`femcapsule.rowmodel`); an MCMC
posterior is optional (:mod:`femcapsule.posterior`). :class:`FitResult` holds A, V, their
standard errors and correlation, and every row's analysis with its standard errors.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InfeasibleGeometry, SceneError
from .experiment import Experiment, read_experiment
from .fitobjective import Objective, analysis, start_grid
from .follow import EXCLUDED, Step, annotate_steps
from .geometry import sphere_volume_for_area
from .scene import Scene
from .sequences import SequenceResult, sequence, steps_table
from .solve import resolve
from .uncertainty import STEP_QUANTITIES, check_error_options, quantile_key, row_errors, se_key

__all__ = ["MAX_REWEIGHTS", "RESULT_COLUMNS", "START_COST_RATIO", "FitResult", "fit_experiment"]

RESULT_COLUMNS = (
    "status", "reason", "length_fit_um", "length_fit_se_um", "length_residual_um", "length_sigma_um",
    "internal_pressure_ratio", "internal_pressure_ratio_se", "internal_pressure_Pa",
    "tension_rim_mN_per_m", "tension_rim_se_mN_per_m", "tension_pipette_mN_per_m",
    "contact_angle_deg", "contact_angle_se_deg", "fracture_energy_mJ_per_m2", "fracture_energy_se_mJ_per_m2",
    "cylinder_length_um", "branch", "valid", "warnings",
)
POSTERIOR_COLUMNS = tuple(quantile_key(k, q) for k in STEP_QUANTITIES for q in (16, 50, 84))
MAX_REWEIGHTS = 4  # effective-variance iterations of the weighted fit at most


@dataclass
class FitResult:
    """Area and volume fitted to an experiment, and the analysis of every step.

    ``area``/``volume`` (um^2, um^3) with standard errors ``area_se``/``volume_se`` (None when the
    residual variance is undefined: fewer than 3 fitted rows) and their ``correlation``; ``steps``
    one Step per CSV row in file order (``excluded``/``ended``/``infeasible`` rows kept, with the
    reason); ``predicted_length`` (um, None where there is no equilibrium). ``propagation`` the
    :class:`femcapsule.uncertainty.Propagation` (None when undefined); ``step_errors`` {row: {se
    key: value, "length_sigma_um": sigma_k}}; ``derivatives`` {row: d OBSERVABLES / d (names, Dc,
    Pp)}; ``names`` the fitted parameters; ``posterior`` a :class:`femcapsule.posterior.Posterior`
    or None; ``rowmodel`` the :class:`femcapsule.rowmodel.RowModel` of the analysed rows (in
    ``model_rows`` order: row indices).
    """

    experiment: Experiment
    scene: Scene
    method: str
    area: float
    volume: float
    area_se: float | None
    volume_se: float | None
    correlation: float | None
    steps: list
    rms_residual: float
    fitted_rows: int
    starts: list = field(default_factory=list)
    events: list = field(default_factory=list)
    written: list = field(default_factory=list)
    names: tuple = ("area", "volume")
    propagation: object = None
    step_errors: dict = field(default_factory=dict)
    derivatives: dict = field(default_factory=dict)
    errors: tuple = ()
    posterior: object = None
    rowmodel: object = None
    model_rows: list = field(default_factory=list)
    reweights: int = 0

    def parameters(self) -> dict:
        """{name: value} of the fitted parameters (um^2, um^3, mN/m)."""
        values = {"area": self.area, "volume": self.volume, "shear_modulus": self.scene.shear_modulus}
        return {n: values[n] for n in self.names}

    def parameter_se(self) -> dict:
        """{name: standard error} (None when undefined)."""
        return self.propagation.se() if self.propagation is not None else {n: None for n in self.names}

    def predicted_length(self, i: int):
        s = self.steps[i]
        return s.equilibrium.length * s.equilibrium.problem.pipette_radius_um if s.ok else None

    def step_dicts(self) -> list[dict]:
        out = []
        for i, s in enumerate(self.steps):
            d = s.to_dict()
            d["line"] = self.experiment.lines[i]
            d["length_measured_um"] = float(self.experiment.length[i])
            if s.ok:
                d["length_fit_um"] = d["length_um"]
                d["length_residual_um"] = d["length_um"] - float(self.experiment.length[i])
                d["valid"] = not d["warnings"]
                for key in STEP_QUANTITIES:
                    d[se_key(key)] = None
                d["length_sigma_um"] = None
                d.update(self.step_errors.get(i, {}))
                if self.posterior is not None:
                    d.update(self.posterior.step_quantiles.get(i, {}))
            out.append(d)
        return out

    def to_dict(self) -> dict:
        """``{"area_um2", "area_se_um2", "volume_um3", "volume_se_um3", "correlation", "steps", ...}``."""
        s, prop = self.scene, self.propagation
        sig_l, sig_dc, sig_pp = self.errors or (None, None, None)
        doc = {
            "area_um2": self.area,
            "area_se_um2": self.area_se,
            "volume_um3": self.volume,
            "volume_se_um3": self.volume_se,
            "correlation": self.correlation,
            "parameters": list(self.names),
            "covariance": None if prop is None else prop.covariance.tolist(),
            "length_error_um": None if prop is None else prop.length_error,
            "length_error_estimated": None if prop is None else prop.length_error_estimated,
            "contact_error_um": _uniform(sig_dc),
            "suction_error_Pa": _uniform(sig_pp),
            "chi2": None if prop is None else prop.chi2,
            "dof": None if prop is None else prop.dof,
            "reweights": self.reweights,
            "rms_residual_um": self.rms_residual,
            "fitted_rows": self.fitted_rows,
            "method": self.method,
            "experiment": self.experiment.path,
            "pipette_radius_um": s.pipette_radius,
            "sphere_diameter_um": s.sphere_diameter,
            "shear_modulus_mN_per_m": s.shear_modulus,
            "reference": s.reference,
            "starts": self.starts,
            "events": [dict(e) for e in self.events],
            "steps": self.step_dicts(),
        }
        if "shear_modulus" in self.names:
            doc["shear_modulus_se_mN_per_m"] = self.parameter_se()["shear_modulus"]
        doc["posterior"] = None if self.posterior is None else self.posterior.to_dict()
        return doc

    def summary_table(self) -> str:
        se = lambda v: "n/a" if v is None else f"{v:.3g}"
        corr = "n/a" if self.correlation is None else f"{self.correlation:.4f}"
        title = [
            f"fit of {self.experiment.path} ({self.method}, {self.fitted_rows} rows): "
            f"A = {self.area:.4f} +- {se(self.area_se)} um^2, V = {self.volume:.4f} +- {se(self.volume_se)} um^3, "
            f"correlation {corr}, rms residual {self.rms_residual:.4g} um",
        ]
        if "shear_modulus" in self.names:
            title.append(f"shear modulus mu = {self.scene.shear_modulus:.5g} +- "
                         f"{se(self.parameter_se()['shear_modulus'])} mN/m")
        prop = self.propagation
        if prop is not None:
            how = "estimated from the residuals" if prop.length_error_estimated else "given"
            sl = "per row" if prop.length_error is None else f"{prop.length_error:.3g} um"
            title.append(f"length error {sl} ({how}), contact error {_shown(self.errors[1], 'um')}, suction "
                         f"error {_shown(self.errors[2], 'Pa')}; chi2 {prop.chi2:.3g} for {prop.dof} dof; "
                         "+- columns: standard errors (delta method)")
        if self.posterior is not None:
            title.append(self.posterior.summary_line())
        columns = (("#", None, "{:>3d}"), ("Pp Pa", "suction_Pa", "{:>8.4g}"),
                   ("Dc um", "contact_diameter_um", "{:>6.3f}"), ("L meas", "length_measured_um", "{:>7.3f}"),
                   ("L fit", "length_fit_um", "{:>7.3f}"), ("Pc/Pp", "internal_pressure_ratio", "{:>7.4f}"),
                   ("+-", "internal_pressure_ratio_se", "{:>6.4f}"),
                   ("tau_c mN/m", "tension_rim_mN_per_m", "{:>10.6f}"), ("+-", "tension_rim_se_mN_per_m", "{:>8.6f}"),
                   ("theta_c deg", "contact_angle_deg", "{:>11.3f}"), ("+-", "contact_angle_se_deg", "{:>6.3f}"),
                   ("w_f mJ/m2", "fracture_energy_mJ_per_m2", "{:>9.6f}"),
                   ("+-", "fracture_energy_se_mJ_per_m2", "{:>8.6f}"))
        return steps_table(self.step_dicts(), columns, title, [])

    # -- outputs --
    def results_table(self) -> tuple[list, list]:
        """(header, rows): the input columns followed by RESULT_COLUMNS, one row per CSV row."""
        columns = RESULT_COLUMNS + (POSTERIOR_COLUMNS if self.posterior is not None else ())
        header = list(self.experiment.header) + [c for c in columns if c not in self.experiment.header]
        out = []
        for cells, d in zip(self.experiment.rows, self.step_dicts()):
            extra = []
            for c in header[len(self.experiment.header):]:
                v = d.get(c)
                if c == "warnings":
                    v = "; ".join(d.get("warnings", []))
                if v is None:
                    v = ""
                elif isinstance(v, float):
                    v = repr(v)
                extra.append(v)
            out.append(list(cells) + extra)
        return header, out

    def write(self, directory, stem: str | None = None) -> list[Path]:
        """Write ``<stem>_results.csv``, ``<stem>_fit.json``, ``<stem>_length.png``,
        ``<stem>_fracture.png`` and, with a posterior, ``<stem>_corner.png`` into ``directory``
        (atomically); returns the paths."""
        from .outputs import (
            atomic_path,
            atomic_write_text,
            ensure_output_dir,
            json_text,
        )

        d = ensure_output_dir(directory)
        stem = stem or Path(self.experiment.path).stem
        header, rows = self.results_table()
        csv_path = d / f"{stem}_results.csv"
        with atomic_path(csv_path) as tmp:
            with open(tmp, "w", newline="", encoding="utf-8") as fh:
                writer = csv.writer(fh, lineterminator="\n")
                writer.writerow(header)
                writer.writerows(rows)
        written = [csv_path, atomic_write_text(d / f"{stem}_fit.json", json_text(self.to_dict()))]
        from .plotting import plot_corner, plot_fit_fracture, plot_fit_length  # matplotlib: only for plots

        written += [plot_fit_length(self, d / f"{stem}_length.png"), plot_fit_fracture(self, d / f"{stem}_fracture.png")]
        if self.posterior is not None:
            written.append(plot_corner(self.posterior, d / f"{stem}_corner.png"))
        self.written = written
        return written

    def curve(self, points: int = 60) -> SequenceResult:
        """The fitted family on ``points`` contacts evenly over the measured range (largest first;
        the rows not excluded), the suction interpolated between the measured rows."""
        dc = self.experiment.contact_diameter
        ok = [s.contact_diameter for s in self.steps if not s.status.startswith(EXCLUDED)]
        hi, lo = (max(ok), min(ok)) if ok else (dc.max(), dc.min())
        grid = np.linspace(hi, lo, points) if hi > lo else np.array([hi])
        return sequence(self.scene, grid, self.method, suctions=np.interp(grid, dc[np.argsort(dc)],
                        self.experiment.suction[np.argsort(dc)]))


def _uniform(values):
    """The one value of an array of per-row errors (None: absent or not uniform)."""
    if values is None:
        return None
    values = np.asarray(values, float)
    values = values[~np.isnan(values)]
    if not values.size or not np.allclose(values, values[0], rtol=1e-12, atol=0.0):
        return None
    return float(values[0])


def _shown(values, unit) -> str:
    one = _uniform(values)
    return "per row" if one is None else f"{one:.3g} {unit}"


START_COST_RATIO = 4.0  # further grid starts are refined only if their cost is within this factor of the best


def fit_experiment(csv_path, base: Scene, *, out=None, area_bounds=None, reduced_volume_bounds=(0.55, 0.995),
                   grid=(9, 4), starts: int = 3, max_evaluations: int = 60, start=None, length_error=None,
                   contact_error: float = 0.0, suction_error: float = 0.0, fit_shear: bool = False,
                   posterior=None) -> FitResult:
    """Estimate the capsule's area A and volume V from measured L(Dc), then analyse every step.

    Parameters
    ----------
    csv_path : path
        Experiment CSV (see :func:`femcapsule.experiment.read_experiment`).
    base : Scene
        The apparatus and the membrane: pipette radius Rp, sphere diameter Dp, shear modulus mu
        (0: the fluid model; with mu > 0 the full model is fitted), reference shape, bending
        modulus and the ``[solver]`` settings of the full model (method: "auto" is "fe" with
        shear, "shooting" also works; order, elements, ...). Its area, volume, contact diameter
        and suction are not used: the fit varies A and V and reads Dc and Pp of every row from
        the CSV. The fluid stage always uses the exact fluid solver "cmc".
    out : path, optional
        Directory for the results CSV, JSON and the two plots (:meth:`FitResult.write`); checked
        for writability before any computation.
    area_bounds : (float, float), optional
        Search range of A in um^2; default (0.6, 1.4) x 2 pi Rp L_max (a cylinder of radius Rp as
        long as the longest measured cell, a good first guess for a capsule filling a pipette).
    reduced_volume_bounds : (float, float)
        Search range of V / V_sphere(A) (V_sphere(A) = A^1.5 / (6 sqrt(pi)), the largest volume).
    grid : (int, int)
        Global start: ``grid[0]`` areas, and for each ``grid[1]`` volumes inside every band of
        volumes for which the fluid capsule seals at both the largest and the smallest measured
        contact (``start_grid``); the cost (fluid model) is evaluated there and the ``starts``
        best points (at different areas) start ``scipy.optimize.least_squares`` runs (trust region, x
        scaled by the start); the best optimum is kept. Further starts are refined only if their
        grid cost is within START_COST_RATIO (4) of the best one's. With shear the fluid optimum
        (the paper's fully pressurized limit) starts a final least-squares run of the full model.
    starts : int
        Number of grid starts refined at most.
    max_evaluations : int
        Objective evaluations per least-squares run (each is one continuation over the rows).
    start : (float, float), optional
        (A, V) in um^2, um^3 to start the least squares from instead of the grid search (a prior
        estimate); with mu > 0 the fluid stage is then skipped too.
    length_error, contact_error, suction_error : float, optional
        Standard deviations of the measured L (um), Dc (um) and Pp (Pa) for the rows without an
        error column of their own (:func:`femcapsule.experiment.read_experiment`); ``length_error``
        None: estimated from the residuals. Contact and suction errors are errors in variables,
        weighting each row by its effective variance (:mod:`femcapsule.uncertainty`), the weighted
        fit iterated with the model's slopes (at most MAX_REWEIGHTS times).
    fit_shear : bool
        Also fit the shear modulus (needs mu > 0 in ``base``: its value starts the fit).
    posterior : dict, optional
        Sample the posterior of the fitted parameters (:func:`femcapsule.posterior.sample_posterior`
        with these keyword arguments, e.g. ``{"seed": 1, "steps": 400}``; ``{}``: its defaults).

    Returns
    -------
    FitResult
        A, V with standard errors and correlation (Cov = (J^T W J)^-1 with the model's J and the
        effective variances; with sigma_L estimated and no other errors s^2 (J^T J)^-1,
        s^2 = SSR / (n - 2), n the rows the family reaches; linearised: small, independent
        errors); every row's tension, contact angle, fracture energy and P_c with standard errors
        (delta method) and validity warnings at the fitted A, V. Rows
        outside the model's range (Dc >= 2 Rp or Dc > Dp) are ``excluded``; rows the fitted family
        does not reach are ``ended``/``infeasible``; none is dropped.

    Raises
    ------
    SceneError
        Malformed CSV or arguments (one line naming the row and column or the argument), a
        negative error, ``fit_shear`` without shear, a missing emcee for ``posterior``.
    InfeasibleGeometry
        No (A, V) in the search range has an equilibrium at any measured contact, or fewer than 2
        rows can be fitted.

    The model is predicted by one equilibrium family followed by continuation from the largest
    measured contact (several equilibria exist per contact; the prediction never jumps between
    families). A (A, V) for which the family misses rows is penalised continuously (see
    ``Objective``) and never produces NaN.
    """
    from scipy.optimize import least_squares

    if not isinstance(base, Scene):
        raise SceneError(f"base: expected a Scene (pipette, sphere, membrane and solver settings), got "
                         f"{type(base).__name__}", "base")
    rp, dp, mu = base.pipette_radius, base.sphere_diameter, base.shear_modulus
    check_error_options(length_error, contact_error, suction_error)
    if fit_shear and not mu > 0:
        raise SceneError("fit_shear: the shear modulus is fitted from a starting value: give a shear modulus > 0",
                         "--fit-shear")
    if posterior is not None:
        from .posterior import check_options, require_emcee

        require_emcee()
        check_options(3 if fit_shear else 2, **posterior)
    if out is not None:
        from .outputs import ensure_output_dir

        ensure_output_dir(out)
    exp = read_experiment(csv_path)
    chosen = resolve(base)  # the full model's method ("auto": "fe" with shear)
    usable = [i for i in range(len(exp)) if exp.contact_diameter[i] < 2 * rp and exp.contact_diameter[i] <= dp]
    order = sorted(usable, key=lambda i: -exp.contact_diameter[i])  # largest contact first
    if len(order) < 2:
        raise InfeasibleGeometry(f"{Path(csv_path).name}: at least 2 rows with 0 < Dc < 2 Rp = {2 * rp:g} um "
                                 f"and Dc <= Dp = {dp:g} um are needed to fit A and V, found {len(order)}")
    l_max = float(exp.length.max())
    a_guess = 2 * math.pi * rp * l_max
    a_lo, a_hi = area_bounds or (0.6 * a_guess, 1.4 * a_guess)
    v_lo, v_hi = reduced_volume_bounds
    if not (0 < a_lo < a_hi and 0 < v_lo < v_hi <= 1):
        raise SceneError("area_bounds and reduced_volume_bounds must be increasing pairs of positive numbers "
                         "(reduced volume <= 1)", "bounds")
    # the base's own A, V, Dc and Pp are replaced: a first guess and the largest contact's row
    base = base.replace(area=a_guess, volume=0.8 * sphere_volume_for_area(a_guess),
                        suction=float(exp.suction[order[0]]), contact_diameter=float(exp.contact_diameter[order[0]]))
    fluid_base = base.replace(shear_modulus=0.0, solver={"method": "cmc", "variant": "full"})
    rows_dc, rows_pp, rows_l = exp.contact_diameter[order], exp.suction[order], exp.length[order]

    def refine(objective, x0, weights=None):
        # unbounded trust region: (A, V) the scene rejects or without equilibria are penalised by
        # the objective itself; box bounds made trf's scaled steps stall on the valley's edge
        scale = np.array(x0, dtype=float)
        w = np.ones(2 * objective.n) if weights is None else np.concatenate([weights, weights])
        res = least_squares(lambda y: objective.residuals(y * scale) * w, x0 / scale, x_scale=1.0, diff_step=1e-7,
                            ftol=1e-12, xtol=1e-10, gtol=1e-12, max_nfev=max_evaluations, method="trf")
        return res.x * scale, objective.cost(res.x * scale)

    fine = Objective(fluid_base, rows_dc, rows_pp, rows_l, "cmc", {}, resolution=1e-5)
    runs = []
    if start is not None:
        x_best = np.array([float(start[0]), float(start[1])])
        if mu == 0:
            x, cost = refine(fine, x_best)
            runs.append({"start_area_um2": float(x_best[0]), "start_volume_um3": float(x_best[1]),
                         "area_um2": float(x[0]), "volume_um3": float(x[1]), "cost": cost, "model": "fluid"})
            x_best = x
    else:
        # -- global start: the fluid model on a grid over (A, V / V_sphere(A)) --
        # the grid only ranks starts: ends of families are located coarsely (half a step)
        coarse = Objective(fluid_base, rows_dc, rows_pp, rows_l, "cmc", {}, resolution=0.5)
        hopeless = 2 * len(order) * coarse.big**2 * 0.999
        samples = [(coarse.cost((a, v)), a, v)
                   for a, v in start_grid(fluid_base, rows_dc, a_lo, a_hi, v_lo, v_hi, grid)]
        samples.sort()
        if samples[0][0] >= hopeless:
            raise InfeasibleGeometry(
                f"{Path(csv_path).name}: no (A, V) with A in [{a_lo:.4g}, {a_hi:.4g}] um^2 and V / V_sphere(A) in "
                f"[{v_lo:g}, {v_hi:g}] has an equilibrium at the measured contacts (Rp = {rp:g} um, Dp = {dp:g} um)")
        # distinct starts: skip grid points at an area next to an already chosen one's
        da = (a_hi - a_lo) / max(grid[0] - 1, 1)
        chosen_starts = []
        for c, a, v in samples:
            if c >= hopeless:
                break
            if all(abs(a - a2) > 1.5 * da for _, a2, _ in chosen_starts):
                chosen_starts.append((c, a, v))
            if len(chosen_starts) >= starts:
                break
        for c, a, v in chosen_starts:
            if runs and c > START_COST_RATIO * chosen_starts[0][0]:
                break  # not a competitive basin: refining it would only cost time
            x, cost = refine(fine, np.array([a, v]))
            runs.append({"start_area_um2": float(a), "start_volume_um3": float(v), "start_cost": float(c),
                         "area_um2": float(x[0]), "volume_um3": float(x[1]), "cost": cost, "model": "fluid"})
        best = min(runs, key=lambda r: r["cost"])
        x_best = np.array([best["area_um2"], best["volume_um3"]])
    objective = fine
    if mu > 0:
        # the full model: the scene's [solver] settings (order, elements, ...) reach the method
        full = Objective(base, rows_dc, rows_pp, rows_l, chosen, {}, resolution=1e-3)
        x_full, cost = refine(full, x_best)
        runs.append({"start_area_um2": float(x_best[0]), "start_volume_um3": float(x_best[1]),
                     "area_um2": float(x_full[0]), "volume_um3": float(x_full[1]), "cost": cost, "model": "full"})
        x_best, objective = x_full, full
        if fit_shear:
            x_mu, cost = refine(full, np.array([x_best[0], x_best[1], mu]))
            runs.append({"start_area_um2": float(x_best[0]), "start_volume_um3": float(x_best[1]),
                         "start_shear_modulus_mN_per_m": mu, "area_um2": float(x_mu[0]), "volume_um3": float(x_mu[1]),
                         "shear_modulus_mN_per_m": float(x_mu[2]), "cost": cost, "model": "full, shear fitted"})
            x_best = x_mu
    names = ("area", "volume", "shear_modulus") if fit_shear else ("area", "volume")

    # -- the measurement model: effective-variance weights, iterated with the model's slopes --
    errors = row_errors(exp, order, length_error, contact_error, suction_error)
    sig_l = errors[0]
    uniform = (not np.any(errors[1] > 0) and not np.any(errors[2] > 0)
               and (np.all(np.isnan(sig_l)) or (not np.any(np.isnan(sig_l)) and np.ptp(sig_l) == 0)))
    reweights = 0
    while True:
        followed, model, ok, analysed, derivatives, residuals, prop = analysis(objective, x_best, names, rows_l, errors)
        if uniform or prop is None or reweights >= MAX_REWEIGHTS:
            break
        weights = np.full(len(order), 1.0 / float(np.median(prop.sigma)))
        weights[analysed] = 1.0 / prop.sigma
        x_new, _ = refine(objective, x_best, weights)
        reweights += 1
        moved = np.abs(x_new - x_best) / np.sqrt(np.diag(prop.covariance))
        x_best = x_new
        if np.all(moved < 1e-3):
            followed, model, ok, analysed, derivatives, residuals, prop = analysis(objective, x_best, names, rows_l,
                                                                                    errors)
            break
    se = prop.se() if prop is not None else {}
    se_a, se_v = se.get("area"), se.get("volume")
    corr = prop.correlation() if prop is not None else None
    rp_um = base.pipette_radius
    fitted_r = np.array([followed[0][j].equilibrium.length * rp_um - rows_l[j] for j in ok])
    rms = float(np.sqrt(np.mean(fitted_r**2))) if len(ok) else float("inf")
    if len(ok) <= 2 and (prop is None or prop.length_error_estimated):
        se_a = se_v = corr = None

    # -- analysis of every row at the optimum --
    scene = objective.scene(x_best)
    steps_sorted, events = annotate_steps(followed[0]), followed[1]
    steps = [None] * len(exp)
    for j, i in enumerate(order):
        steps[i] = steps_sorted[j]
    for i in range(len(exp)):
        if steps[i] is None:
            dc = float(exp.contact_diameter[i])
            why = (f"contact diameter {dc:g} um is not smaller than the pipette diameter 2 Rp = {2 * rp:g} um"
                   if dc >= 2 * rp else f"contact diameter {dc:g} um exceeds the sphere diameter {dp:g} um")
            steps[i] = Step(dc, float(exp.suction[i]), f"{EXCLUDED}: {why}")
    events = [dict(e, step=order[e["step"]] if 0 <= e["step"] < len(order) else e["step"]) for e in events]
    step_errors, row_derivatives = {}, {}
    for m, j in enumerate(analysed):
        row_derivatives[order[j]] = derivatives[m]
        if prop is not None:
            step_errors[order[j]] = dict(prop.step_se[m], length_sigma_um=float(prop.sigma[m]))
    result = FitResult(
        experiment=exp, scene=scene, method=chosen if mu > 0 else "cmc", area=float(x_best[0]),
        volume=float(x_best[1]), area_se=se_a, volume_se=se_v, correlation=corr, steps=steps,
        rms_residual=rms, fitted_rows=sum(s.ok for s in steps), starts=runs, events=events, names=names,
        propagation=prop, step_errors=step_errors, derivatives=row_derivatives,
        errors=tuple(np.array([e[order.index(i)] if i in order else np.nan for i in range(len(exp))]) for e in errors),
        rowmodel=model, model_rows=[order[j] for j in ok], reweights=reweights,
    )
    if posterior is not None:
        from .posterior import sample_posterior

        result.posterior = sample_posterior(result, **posterior)
    if out is not None:
        result.write(out)
    return result
