"""Fitting the capsule's area A and volume V to a detachment experiment, then analysing each row.

:func:`fit_experiment` reads an experiment (:mod:`femcapsule.experiment`), predicts the
end-to-end length L at every measured (contact, suction) by one equilibrium family followed from
the largest contact (:mod:`femcapsule.follow`), and minimises the squared length residuals over
(A, V) by least squares from a global start grid of the fluid model; with shear the fluid optimum
starts a final fit of the full model. :class:`FitResult` holds A, V, their standard errors and
correlation, and every row's tension, contact angle and fracture energy at the optimum.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InfeasibleGeometry, SceneError
from .experiment import Experiment, read_experiment
from .follow import EXCLUDED, Follower, ScenePath, Step, annotate_steps
from .geometry import sphere_volume_for_area
from .scene import Scene
from .sequences import SequenceResult, sequence, steps_table
from .solve import feasible_volumes, resolve

__all__ = ["RESULT_COLUMNS", "START_COST_RATIO", "FitResult", "fit_experiment"]

RESULT_COLUMNS = (
    "status", "reason", "length_fit_um", "length_residual_um", "internal_pressure_ratio", "internal_pressure_Pa",
    "tension_rim_mN_per_m", "tension_pipette_mN_per_m", "contact_angle_deg", "fracture_energy_mJ_per_m2",
    "cylinder_length_um", "branch", "valid", "warnings",
)


@dataclass
class FitResult:
    """Area and volume fitted to an experiment, and the analysis of every step.

    ``area``/``volume`` (um^2, um^3) with standard errors ``area_se``/``volume_se`` (None when the
    residual variance is undefined: fewer than 3 fitted rows) and their ``correlation``; ``steps``
    one Step per CSV row in file order (``excluded``/``ended``/``infeasible`` rows kept, with the
    reason); ``predicted_length`` (um, None where there is no equilibrium).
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
            out.append(d)
        return out

    def to_dict(self) -> dict:
        """``{"area_um2", "area_se_um2", "volume_um3", "volume_se_um3", "correlation", "steps", ...}``."""
        s = self.scene
        return {
            "area_um2": self.area,
            "area_se_um2": self.area_se,
            "volume_um3": self.volume,
            "volume_se_um3": self.volume_se,
            "correlation": self.correlation,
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

    def summary_table(self) -> str:
        se = lambda v: "n/a" if v is None else f"{v:.3g}"
        corr = "n/a" if self.correlation is None else f"{self.correlation:.4f}"
        title = [
            f"fit of {self.experiment.path} ({self.method}, {self.fitted_rows} rows): "
            f"A = {self.area:.4f} +- {se(self.area_se)} um^2, V = {self.volume:.4f} +- {se(self.volume_se)} um^3, "
            f"correlation {corr}, rms residual {self.rms_residual:.4g} um",
        ]
        columns = (("#", None, "{:>3d}"), ("Pp Pa", "suction_Pa", "{:>9.4g}"),
                   ("Dc um", "contact_diameter_um", "{:>7.4f}"), ("L meas", "length_measured_um", "{:>8.4f}"),
                   ("L fit", "length_fit_um", "{:>8.4f}"), ("Pc/Pp", "internal_pressure_ratio", "{:>9.4f}"),
                   ("tau_c mN/m", "tension_rim_mN_per_m", "{:>11.6f}"), ("theta_c deg", "contact_angle_deg", "{:>11.4f}"),
                   ("w_f mJ/m2", "fracture_energy_mJ_per_m2", "{:>10.6f}"))
        return steps_table(self.step_dicts(), columns, title, [])

    # -- outputs --
    def results_table(self) -> tuple[list, list]:
        """(header, rows): the input columns followed by RESULT_COLUMNS, one row per CSV row."""
        header = list(self.experiment.header) + [c for c in RESULT_COLUMNS if c not in self.experiment.header]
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
        """Write ``<stem>_results.csv``, ``<stem>_fit.json``, ``<stem>_length.png`` and
        ``<stem>_fracture.png`` into ``directory`` (atomically); returns the paths."""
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
        from .plotting import plot_fit_fracture, plot_fit_length  # matplotlib: only when plots are written

        written += [plot_fit_length(self, d / f"{stem}_length.png"), plot_fit_fracture(self, d / f"{stem}_fracture.png")]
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


class _Objective:
    """Residuals of the measured lengths for (A, V), continuous across infeasible (A, V).

    Rows follow one family by continuation from the largest measured contact. A row the family
    does not reach (it ends before it, or starts after it) gets the residual of the family's end
    point (L_end - L_meas) and a penalty ``slope * |Dc_row - Dc_end|`` in a second residual, so
    the cost is continuous where the family's end crosses a row. (A, V) the scene rejects
    (V above the sphere volume of A) or without any equilibrium give a constant large residual.
    """

    PENALTY_SLOPE = 10.0  # um of length per um of contact diameter beyond the family's end

    def __init__(self, base: Scene, dc, pp, length, method, options, resolution, max_jump=0.1):
        self.base, self.dc, self.pp, self.length = base, np.asarray(dc), np.asarray(pp), np.asarray(length)
        self.method, self.options, self.resolution = method, options, resolution
        self.max_jump = max_jump
        self.n = len(self.dc)
        self.big = 10.0 * base.pipette_radius
        self.cache = {}
        self.evaluations = 0

    def follow(self, area, volume, resolution=None):
        """The family at (A, V) along the rows (largest contact first): (steps, events, ends, scene),
        ``ends`` the located ends {"low"/"high": (Dc in um, last Equilibrium)}; None when the scene
        rejects (A, V)."""
        try:
            scene = self.base.replace(area=float(area), volume=float(volume))
        except SceneError:
            return None
        follower = Follower(ScenePath(scene, self.dc, self.pp), self.method, self.options,
                             resolution=resolution or self.resolution, max_jump=self.max_jump)
        steps = follower.run()
        events = follower.events
        ends = {}
        ok = [k for k, s in enumerate(steps) if s.ok]
        if not ok:
            return steps, events, ends, scene
        # the family's end towards small contacts
        for e, eq in follower.end_equilibria:
            if e in events:
                ends["low"] = (e["contact_diameter_um"], eq)
                break
        # towards large contacts: if the family starts after row 0, locate where it begins
        first = min(ok)
        if first > 0:
            points = [(float(first), steps[first].equilibrium)]
            done, end = follower.advance(points, float(first - 1), first)
            if not done:
                ends["high"] = (end["contact_diameter_um"], follower.end_equilibria[-1][1])
        return steps, events, ends, scene

    def residuals(self, x):
        key = (float(x[0]), float(x[1]))
        if key in self.cache:
            return self.cache[key]
        self.evaluations += 1
        out = np.full(2 * self.n, self.big)
        followed = self.follow(*key)
        if followed is not None:
            steps, _, ends, _ = followed
            ok = [k for k, s in enumerate(steps) if s.ok]
            if ok:
                first, last = min(ok), max(ok)
                rp = self.base.pipette_radius
                for k, s in enumerate(steps):
                    if s.ok:
                        out[k], out[self.n + k] = s.equilibrium.length * rp - self.length[k], 0.0
                        continue
                    side = "high" if k < first else "low"
                    if side in ends:
                        dc_end, eq_end = ends[side]
                    else:  # the family's end was not located (e.g. gap inside): use the nearest row
                        near = first if k < first else last
                        dc_end, eq_end = self.dc[near], steps[near].equilibrium
                    out[k] = eq_end.length * rp - self.length[k]
                    out[self.n + k] = self.PENALTY_SLOPE * abs(self.dc[k] - dc_end) + 0.1 * rp
        self.cache[key] = out
        return out

    def cost(self, x):
        r = self.residuals(x)
        return float(r @ r)


def _se_and_correlation(objective: _Objective, x, scales):
    """Standard errors of (A, V) and their correlation from the central-difference Jacobian.

    cov = s^2 (J^T J)^-1 with s^2 = SSR / (n - 2), over the rows the family reaches. Returns
    (se_A, se_V, corr, rms), None entries when undefined (n <= 2 or singular J).
    """
    r0 = objective.residuals(x)[: objective.n]
    fitted = np.abs(objective.residuals(x)[objective.n:]) == 0
    n = int(fitted.sum())
    jac = np.zeros((objective.n, 2))
    for j in range(2):
        h = 1e-5 * scales[j]
        xp, xm = np.array(x, float), np.array(x, float)
        xp[j] += h
        xm[j] -= h
        jac[:, j] = (objective.residuals(xp)[: objective.n] - objective.residuals(xm)[: objective.n]) / (2 * h)
    rms = float(np.sqrt(np.mean(r0[fitted] ** 2))) if n else float("inf")
    if n <= 2:
        return None, None, None, rms
    j = jac[fitted]
    ssr = float(r0[fitted] @ r0[fitted])
    try:
        cov = np.linalg.inv(j.T @ j) * ssr / (n - 2)
    except np.linalg.LinAlgError:
        return None, None, None, rms
    if not np.all(np.isfinite(cov)) or cov[0, 0] <= 0 or cov[1, 1] <= 0:
        return None, None, None, rms
    se_a, se_v = math.sqrt(cov[0, 0]), math.sqrt(cov[1, 1])
    return se_a, se_v, float(cov[0, 1] / (se_a * se_v)), rms


def _start_grid(fluid_base: Scene, rows_dc, a_lo, a_hi, v_lo, v_hi, grid):
    """(A, V) samples for the global start of the fluid model.

    The fluid capsule has a sealed equilibrium at a contact only for volumes in the ranges
    :func:`femcapsule.solve.feasible_volumes` gives (one per branch), and these bands are narrow (a few um^3
    for a red cell), so a plain grid over V would miss them. For each of ``grid[0]`` areas the
    volumes feasible at both the largest and the smallest measured contact are intersected and
    ``grid[1]`` volumes are placed inside each resulting interval; areas with none are skipped. If
    no area has any, the plain grid over V / V_sphere(A) in [v_lo, v_hi] is used.
    """
    samples = []
    for a in np.linspace(a_lo, a_hi, grid[0]):
        vmax = sphere_volume_for_area(a)
        window = (v_lo * vmax, v_hi * vmax)
        bands = None
        for dc in (float(np.max(rows_dc)), float(np.min(rows_dc))):
            try:
                scene = fluid_base.replace(area=float(a), volume=0.5 * vmax, contact_diameter=dc)
                ranges = [(lo, hi) for _, lo, hi in feasible_volumes(scene)]
            except (SceneError, InfeasibleGeometry, ValueError):
                ranges = []
            ranges = [(max(lo, window[0]), min(hi, window[1])) for lo, hi in ranges if hi > lo]
            ranges = [r for r in ranges if r[1] > r[0]]
            bands = ranges if bands is None else [
                (max(l1, l2), min(h1, h2)) for l1, h1 in bands for l2, h2 in ranges if min(h1, h2) > max(l1, l2)]
        for lo, hi in bands or []:
            for k in range(grid[1]):
                samples.append((float(a), lo + (hi - lo) * (k + 0.5) / grid[1]))
    if not samples:
        for a in np.linspace(a_lo, a_hi, grid[0]):
            vmax = sphere_volume_for_area(a)
            samples += [(float(a), float(v * vmax)) for v in np.linspace(v_lo, v_hi, grid[1])]
    return samples


START_COST_RATIO = 4.0  # further grid starts are refined only if their cost is within this factor of the best


def fit_experiment(csv_path, base: Scene, *, out=None, area_bounds=None, reduced_volume_bounds=(0.55, 0.995),
                   grid=(9, 4), starts: int = 3, max_evaluations: int = 60, start=None) -> FitResult:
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
        contact (``_start_grid``); the cost (fluid model) is evaluated there and the ``starts``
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

    Returns
    -------
    FitResult
        A, V with standard errors from the Jacobian at the optimum and the residual variance
        (s^2 = SSR / (n - 2), n the rows the family reaches; linearised, so they assume small,
        independent, equal errors in L and exact Dc and Pp) and their correlation; every row's
        tension, contact angle, fracture energy and validity warnings at the fitted A, V. Rows
        outside the model's range (Dc >= 2 Rp or Dc > Dp) are ``excluded``; rows the fitted family
        does not reach are ``ended``/``infeasible``; none is dropped.

    Raises
    ------
    SceneError
        Malformed CSV or arguments (one line naming the row and column or the argument).
    InfeasibleGeometry
        No (A, V) in the search range has an equilibrium at any measured contact, or fewer than 2
        rows can be fitted.

    The model is predicted by one equilibrium family followed by continuation from the largest
    measured contact (several equilibria exist per contact; the prediction never jumps between
    families). A (A, V) for which the family misses rows is penalised continuously (see
    ``_Objective``) and never produces NaN.
    """
    from scipy.optimize import least_squares

    if not isinstance(base, Scene):
        raise SceneError(f"base: expected a Scene (pipette, sphere, membrane and solver settings), got "
                         f"{type(base).__name__}", "base")
    rp, dp, mu = base.pipette_radius, base.sphere_diameter, base.shear_modulus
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

    def refine(objective, x0):
        # unbounded trust region: (A, V) the scene rejects or without equilibria are penalised by
        # the objective itself; box bounds made trf's scaled steps stall on the valley's edge
        scale = np.array([x0[0], x0[1]])
        res = least_squares(lambda y: objective.residuals(y * scale), x0 / scale, x_scale=1.0, diff_step=1e-7,
                            ftol=1e-12, xtol=1e-10, gtol=1e-12, max_nfev=max_evaluations, method="trf")
        return res.x * scale, objective.cost(res.x * scale)

    fine = _Objective(fluid_base, rows_dc, rows_pp, rows_l, "cmc", {}, resolution=1e-5)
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
        coarse = _Objective(fluid_base, rows_dc, rows_pp, rows_l, "cmc", {}, resolution=0.5)
        hopeless = 2 * len(order) * coarse.big**2 * 0.999
        samples = [(coarse.cost((a, v)), a, v)
                   for a, v in _start_grid(fluid_base, rows_dc, a_lo, a_hi, v_lo, v_hi, grid)]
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
        full = _Objective(base, rows_dc, rows_pp, rows_l, chosen, {}, resolution=1e-3)
        x_full, cost = refine(full, x_best)
        runs.append({"start_area_um2": float(x_best[0]), "start_volume_um3": float(x_best[1]),
                     "area_um2": float(x_full[0]), "volume_um3": float(x_full[1]), "cost": cost, "model": "full"})
        x_best, objective = x_full, full
    se_a, se_v, corr, rms = _se_and_correlation(objective, x_best, x_best)

    # -- analysis of every row at the optimum --
    scene = (base if mu > 0 else fluid_base).replace(area=float(x_best[0]), volume=float(x_best[1]))
    followed = objective.follow(*x_best)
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
    result = FitResult(
        experiment=exp, scene=scene, method=chosen if mu > 0 else "cmc", area=float(x_best[0]),
        volume=float(x_best[1]), area_se=se_a, volume_se=se_v, correlation=corr, steps=steps,
        rms_residual=rms, fitted_rows=sum(s.ok for s in steps), starts=runs, events=events,
    )
    if out is not None:
        result.write(out)
    return result
