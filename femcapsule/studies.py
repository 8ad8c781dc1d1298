"""Numerical studies: convergence (error against cost) and the stability matrix.

Both are loops over scenes and methods that call the same solvers as ``femcapsule.solve``;
they never reach into a solver's internals.

Convergence (``converge``): each method and setting (FE orders 1, 2 and 3 over element counts,
shooting and solve_bvp over tolerances) is timed (the fastest of ``repeats`` runs, after one
untimed warm-up run of the first setting) and its relative
error on P_c, L, theta_c and the rim tension measured against a reference: the exact fluid
solution when mu = 0, otherwise a P2 finite-element solution with ``reference_elements``
elements (checked against the shooting solver, the difference is reported). Its two log-log
plots are drawn by :func:`femcapsule.plotting.plot_convergence`.

Stability (``stability``): a documented matrix of stiff and extreme cases (``stability_cases``);
each method either converges to an answer verified against an independent check or raises a
named, explained error. Each run's status is an outcome of :mod:`femcapsule.errors` ("ok",
"invalid", "infeasible", "not_converged"; a per-run wall-clock limit turns a hang into
"time_limit", any other exception is an "internal_error").
"""

from __future__ import annotations

import math
import multiprocessing as mp
import time
import traceback
from dataclasses import dataclass, field

import numpy as np

from .errors import INTERNAL_ERROR, NAMED_ERRORS, OK, TIME_LIMIT, FemcapsuleError, outcome_of
from .scene import Scene
from .solve import feasible_volumes, solve_problem

QUANTITIES = {
    "internal_pressure_ratio": lambda e: e.internal_pressure_ratio,
    "length": lambda e: e.length,
    "contact_angle": lambda e: e.contact_angle,
    "tension": lambda e: e.rim_tension,
}
CONVERGENCE_COLUMNS = (
    "method", "order", "elements", "tolerance", "dofs", "seconds",
    "err_internal_pressure_ratio", "err_length", "err_contact_angle", "err_tension", "status",
)


def relative_errors(eq, ref) -> dict:
    """Relative error of each reported quantity of ``eq`` against ``ref`` (floored at 1e-16)."""
    out = {}
    for name, get in QUANTITIES.items():
        r = get(ref)
        out[f"err_{name}"] = max(abs(get(eq) - r) / max(abs(r), 1e-300), 1e-16)
    return out


def _dofs(eq) -> int:
    info = eq.info
    for key in ("dofs", "nodes", "evaluations", "steps"):
        if info.get(key):
            return int(info[key])
    return int(len(eq.profile.a))


@dataclass
class ConvergenceStudy:
    """Rows of a convergence study plus its reference and observed orders."""

    rows: list
    reference_method: str
    reference_note: str
    orders: dict = field(default_factory=dict)

    def table(self) -> dict:
        return {c: [row.get(c) for row in self.rows] for c in CONVERGENCE_COLUMNS}


# the FE orders of a convergence study (P4 adds little: P3 already meets the reference's 1e-13 floor at 64)
FE_ORDERS = (1, 2, 3)


def default_settings(quick: bool = False) -> list[tuple[str, dict]]:
    """The (method, options) runs of a convergence study."""
    elements = [4, 8, 16, 32] if quick else [4, 8, 16, 32, 64, 128, 256]
    runs = [("fe", {"order": k, "elements": n}) for k in FE_ORDERS for n in elements]
    tols = [1e-4, 1e-6, 1e-8] if quick else [1e-4, 1e-5, 1e-6, 1e-7, 1e-8, 1e-9, 1e-10, 1e-11]
    runs += [("shooting", {"tol": t}) for t in tols]
    btols = [1e-3, 1e-5] if quick else [1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8]
    runs += [("bvp", {"tol": t}) for t in btols]
    return runs


def _timed(fn, repeats):
    """(result, seconds): the fastest of ``repeats`` runs -- the cost of the computation itself,
    free of the load of the machine and of one-off costs (caches filled, code compiled) that a
    median of few runs still catches."""
    times, out = [], None
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return out, min(times)


def observed_orders(rows, quantity="err_tension") -> dict:
    """Least-squares slope of log(error) against log(elements) per FE order, on the points above
    the round-off floor (error > 1e-12) -- the observed convergence order."""
    orders = {}
    for k in FE_ORDERS:
        pts = [(r["elements"], r[quantity]) for r in rows
               if r["method"] == "fe" and r["order"] == k and r["status"] == "ok" and r[quantity] > 1e-12]
        if len(pts) >= 3:
            n, e = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
            orders[f"fe_p{k}"] = float(-np.polyfit(n, e, 1)[0])
    return orders


def converge(scene: Scene, runs=None, *, reference_elements: int = 1024, repeats: int = 3,
             progress: bool = True, assembly: str = "compiled") -> ConvergenceStudy:
    """Error against degrees of freedom and run time for every method and setting in ``runs``.

    Parameters
    ----------
    scene : Scene
    runs : list of (method, options), optional
        Default: :func:`default_settings`.
    reference_elements : int
        Elements of the P2 reference solution used when mu > 0.
    repeats : int
        Timing repeats (the fastest is reported).
    assembly : {"compiled", "numpy", "auto"}
        The FE element loops of every timed run (:mod:`femcapsule.fe.numba_policy`): one kind for
        the whole study, so that its times compare ("compiled", what long runs use, falls back to
        numpy where numba is not installed); "auto" lets the policy switch mid-study.

    Returns
    -------
    ConvergenceStudy
        One row per run with the columns of CONVERGENCE_COLUMNS; a run that raised is kept with
        ``status`` = the error's class name and message and no errors.
    """
    from .fe import numba_policy

    with numba_policy.using(assembly if assembly != "compiled" or numba_policy.compiled_available() else "numpy"):
        return _converge(scene, runs, reference_elements, repeats, progress)


def _converge(scene, runs, reference_elements, repeats, progress) -> ConvergenceStudy:
    problem = scene.problem()
    runs = runs if runs is not None else default_settings()
    if problem.mu == 0 and not problem.pressureless:
        reference = solve_problem(problem, "cmc")[0]
        ref_method, note = "cmc", "exact fluid solution"
    else:
        reference = solve_problem(problem, "fe", order=2, elements=reference_elements)[0]
        ref_method = "fe"
        note = f"P2 finite elements, {reference_elements} elements per region"
        try:
            shoot = solve_problem(problem, "shooting", tol=1e-12)[0]
            diff = max(relative_errors(shoot, reference).values())
            note += f" (differs from shooting at tol 1e-12 by {diff:.1e})"
        except FemcapsuleError as exc:
            note += f" (shooting check failed: {exc})"
    rows = []
    iterator = runs
    if runs:
        # one untimed run first: fills the per-problem caches (the fluid starts) and lets the
        # element loops settle on their assembly, so no timed setting pays a one-off cost
        method, options = runs[0]
        try:
            solve_problem(problem, method, **({"accuracy": None} if method == "fe" else {}), **options)
        except FemcapsuleError:
            pass
    if progress:
        from tqdm import tqdm

        iterator = tqdm(runs, desc="converge", unit="run", leave=False)
    for method, options in iterator:
        row = {"method": method, "order": options.get("order"), "elements": options.get("elements"),
               "tolerance": options.get("tol"), "status": "ok"}
        if method == "fe":
            # a fixed mesh: the study measures the error of each element count, so no refinement
            options = {"accuracy": None, **options}
        try:
            sols, seconds = _timed(lambda: solve_problem(problem, method, **options), repeats)
            eq = _closest(sols, reference)
            row.update(relative_errors(eq, reference), dofs=_dofs(eq), seconds=seconds)
        except FemcapsuleError as exc:
            row.update(status=f"{type(exc).__name__}: {exc}", dofs=None, seconds=None)
        rows.append(row)
    study = ConvergenceStudy(rows=rows, reference_method=ref_method, reference_note=note)
    study.orders = observed_orders(rows)
    return study


def _closest(solutions, reference):
    """The equilibrium of ``solutions`` nearest the reference (same family)."""
    return min(solutions, key=lambda e: abs(e.internal_pressure_ratio - reference.internal_pressure_ratio))


# ---- stability matrix ------------------------------------------------------------------
@dataclass(frozen=True)
class StabilityCase:
    """One stiff or extreme configuration: changes applied to the base scene."""

    name: str
    description: str
    changes: dict


def _feasible_volume(scene: Scene, where: float) -> float:
    """A volume inside the fluid model's feasible range of the lowest branch for the scene's
    contact: ``where`` = 0 at its lower end, 1 at its upper end."""
    ranges = feasible_volumes(scene)
    if not ranges:
        return scene.volume
    _, lo, hi = ranges[0]  # the lowest branch: the rim before or just past the first neck
    return lo + where * (hi - lo)


def stability_cases(base: Scene, quick: bool = False) -> list[StabilityCase]:
    """The documented matrix (docs/accuracy/stability.md): P_bar 0.05 .. 1e6, Dc 0.05 Rp ..
    0.999 * 2 Rp, volume within 0.1 % of the feasible limits, thin necks, a nearly flat test
    surface, Dp close to Dc, the biconcave reference, mu 1e-9 .. 1 mN/m."""
    rp, pp = base.pipette_radius, base.suction
    cases = []
    pbars = [0.05, 1.0, 4.0, 1e3, 1e6] if not quick else [0.05, 4.0, 1e6]
    for pbar in pbars:
        cases.append(StabilityCase(f"P_bar={pbar:g}", "dimensionless suction Pp Rp / mu",
                                   {"shear_modulus": pp * rp * 1e-3 / pbar}))
    dcs = [0.05, 0.5, 1.0, 1.6, 1.998] if not quick else [0.05, 1.998]
    for f in dcs:
        cases.append(StabilityCase(f"Dc={f:g}Rp", "contact diameter / Rp (volume mid-range)",
                                   {"contact_diameter": f * rp, "volume": ("feasible", 0.5)}))
    for where, label in ((0.001, "Vmin+0.1%"), (0.999, "Vmax-0.1%")):
        cases.append(StabilityCase(f"V={label}", "volume within 0.1 % of the feasible limits",
                                   {"volume": ("feasible", where)}))
    cases.append(StabilityCase("thin neck", "Dc = 0.1 Rp, volume near the top of its range",
                               {"contact_diameter": 0.1 * rp, "volume": ("feasible", 0.9)}))
    cases.append(StabilityCase("flat sphere", "nearly flat test surface, Dp = 1000 um",
                               {"sphere_diameter": 1000.0, "volume": ("feasible", 0.5)}))
    cases.append(StabilityCase("Dp~Dc", "Dp = 1.001 Dc (contact nearly a hemisphere)",
                               {"sphere_diameter": 1.001 * base.contact_diameter, "volume": ("feasible", 0.5)}))
    cases.append(StabilityCase("biconcave", "Evans-Fung biconcave reference shape", {"reference": "biconcave"}))
    mus = [1e-9, 1e-6, 1e-3, 1e-1, 1.0] if not quick else [1e-9, 1.0]
    for mu in mus:
        cases.append(StabilityCase(f"mu={mu:g}", "shear modulus in mN/m", {"shear_modulus": mu}))
    return cases


def _case_scene(base: Scene, case: StabilityCase) -> Scene:
    changes = dict(case.changes)
    volume = changes.pop("volume", None)
    scene = base.replace(**changes)
    if volume is not None:
        scene = scene.replace(volume=_feasible_volume(scene, volume[1]))
    return scene


def _run_one(queue, method, scene_dict, options):
    """Child process: solve and send back the scalars (or the outcome of the error)."""
    try:
        scene = Scene(**scene_dict)
        t0 = time.perf_counter()
        sols = solve_problem(scene.problem(), method, **options)
        seconds = time.perf_counter() - t0
        eq = sols[0]
        queue.put({"status": OK, "seconds": seconds, "n": len(sols),
                   "values": {k: float(f(eq)) for k, f in QUANTITIES.items()},
                   "all_values": [{k: float(f(e)) for k, f in QUANTITIES.items()} for e in sols],
                   "iterations": eq.info.get("iterations"), "residual": eq.info.get("residual"),
                   "warnings": list(eq.warnings)})
    except FemcapsuleError as exc:
        queue.put({"status": outcome_of(exc), "message": str(exc)})
    except Exception as exc:  # a bug: report it as such, never hide it
        queue.put({"status": INTERNAL_ERROR, "message": f"{type(exc).__name__}: {exc}",
                   "trace": traceback.format_exc(limit=3)})


def _run_limited(method, scene, options, time_limit):
    """:func:`_run_one` in a forked child; no answer within ``time_limit`` seconds is the outcome
    "time_limit" and the child is killed."""
    ctx = mp.get_context("fork")
    queue = ctx.Queue()
    proc = ctx.Process(target=_run_one, args=(queue, method, _scene_fields(scene), options))
    t0 = time.perf_counter()
    proc.start()
    try:
        out = queue.get(timeout=time_limit)
    except Exception:
        out = {"status": TIME_LIMIT, "message": f"no answer within {time_limit:g} s (stopped)"}
    proc.join(1.0)
    if proc.is_alive():
        proc.kill()
        proc.join()
    out.setdefault("seconds", time.perf_counter() - t0)
    return out


def _distance(a: dict, b: dict) -> float:
    """Largest relative difference of the reported quantities of two equilibria."""
    return max(abs(a[k] - b[k]) / max(abs(b[k]), 1e-300) for k in QUANTITIES)


def _scene_fields(scene: Scene) -> dict:
    import dataclasses

    return {f.name: getattr(scene, f.name) for f in dataclasses.fields(scene)}


STABILITY_METHODS = {"cmc": {}, "fe": {"order": 2, "elements": 64}, "shooting": {"tol": 1e-10},
                     "bvp": {"tol": 1e-6, "time_limit": 20.0}}


def stability(base: Scene, *, quick: bool = False, methods=None, time_limit: float = 60.0,
              progress: bool = True, cases=None) -> list[dict]:
    """Run every case of the stability matrix with every applicable method.

    Each row: case, description, method, status (an outcome of :mod:`femcapsule.errors`:
    "ok", "invalid", "infeasible", "not_converged", "time_limit" or "internal_error"), message
    (the error's message), iterations, residual, seconds, and for a converged run ``check``: the
    largest relative difference of (P_c, L, theta_c, tau_c) against the independent check -- the
    exact fluid solution when mu = 0, otherwise the other methods that converged (FE against
    shooting, shooting against FE, bvp against shooting) -- with ``check_against`` naming it and
    ``verified`` ("k of n") how many of the equilibria have a counterpart within 1e-5.
    """
    methods = methods or list(STABILITY_METHODS)
    cases = stability_cases(base, quick=quick) if cases is None else cases
    rows = []
    iterator = cases
    if progress:
        from tqdm import tqdm

        iterator = tqdm(cases, desc="stability", unit="case", leave=False)
    for case in iterator:
        try:
            scene = _case_scene(base, case)
        except FemcapsuleError as exc:
            rows.append({"case": case.name, "description": case.description, "method": "-",
                         "status": outcome_of(exc), "message": str(exc)})
            continue
        results = {}
        for method in methods:
            if method == "cmc" and scene.shear_modulus > 0:
                continue
            results[method] = _run_limited(method, scene, STABILITY_METHODS[method], time_limit)
        check_order = {"cmc": [], "fe": ["cmc", "shooting"], "shooting": ["cmc", "fe"], "bvp": ["cmc", "shooting", "fe"]}
        for method, out in results.items():
            row = {"case": case.name, "description": case.description, "method": method,
                   "status": out["status"], "iterations": out.get("iterations"),
                   "residual": out.get("residual"), "seconds": out.get("seconds"),
                   "message": out.get("message", "")}
            if out["status"] == OK:
                for other in check_order[method]:
                    ref = results.get(other)
                    if ref and ref["status"] == OK:
                        # each equilibrium against the nearest of the other method's (same family);
                        # check: the primary's distance; verified: how many have a counterpart
                        distances = [min(_distance(mine, theirs) for theirs in ref["all_values"])
                                     for mine in out["all_values"]]
                        row["check"] = distances[0]
                        row["verified"] = f"{sum(d <= 1e-5 for d in distances)} of {len(distances)}"
                        row["check_against"] = other
                        break
                row["warnings"] = "; ".join(out.get("warnings", []))
            rows.append(row)
    return rows


def stability_table(rows) -> str:
    """Markdown table of a stability run: one line per row of :func:`stability` (status as the
    outcome word; check: the distance to the independent method; detail: the error's message
    or the solution's warnings, whole)."""
    head = "| case | method | status | iterations | residual | time (s) | check | detail |\n|---|---|---|---|---|---|---|---|"
    lines = [head]
    for r in rows:
        check = f"{r['check']:.1e} vs {r['check_against']}" if r.get("check") is not None else ""
        if r.get("verified") and not r["verified"].startswith("1 of 1"):
            check += f" ({r['verified']} equilibria matched)"
        detail = (r.get("message") or r.get("warnings") or "").replace("|", "/")
        res = r.get("residual")
        seconds = "" if r.get("seconds") is None else f"{r['seconds']:.3f}"
        lines.append(
            f"| {r['case']} | {r['method']} | {r['status']} | {r.get('iterations') or ''} | "
            f"{'' if res is None else f'{res:.1e}'} | "
            f"{seconds} | {check} | {' '.join(detail.split())} |"
        )
    return "\n".join(lines)


def stability_summary(rows, tolerance: float = 1e-5) -> str:
    """What a stability run found, in one paragraph of whole sentences: how many runs converged
    and were verified against an independent method (within ``tolerance``), which converged runs
    were not (and by how much they differ), how many ended in each named error, and the runs
    outside the contract (:func:`is_acceptable`: a time limit or an internal error), if any."""
    from .errors import INFEASIBLE, INVALID, NOT_CONVERGED

    converged = [r for r in rows if r["status"] == OK]
    unchecked = [r for r in converged if r.get("check") is None]
    unverified = [r for r in converged if r.get("check") is not None and not is_acceptable(r, tolerance)]
    verified = len(converged) - len(unchecked) - len(unverified)
    count = {s: sum(r["status"] == s for r in rows) for s in (INFEASIBLE, NOT_CONVERGED, INVALID, TIME_LIMIT,
                                                                INTERNAL_ERROR)}
    first = (f"{len(rows)} runs ({len({r['case'] for r in rows})} cases): {len(converged)} converged, {verified} "
             f"of them verified against an independent method to {tolerance:g}")
    if unchecked:
        first += f", {len(unchecked)} with no independent method to check against"
    if unverified:
        first += "; not verified: " + "; ".join(
            f"{r['case']} by {r['method']} (differs from {r['check_against']} by {r['check']:.2g}"
            + (f"; {r['verified']} equilibria matched" if r.get("verified") else "") + ")" for r in unverified)
    sentences = [first]
    named = [f"{count[s]} {what}" for s, what in (
        (INFEASIBLE, "ended in InfeasibleGeometry (no equilibrium; the message says why)"),
        (NOT_CONVERGED, "in NotConverged"), (INVALID, "in SceneError")) if count[s]]
    if named:
        sentences.append(", ".join(named))
    outside = [f"{count[s]} {what}" for s, what in (
        (TIME_LIMIT, "stopped at the time limit"),
        (INTERNAL_ERROR, "ended in an internal error (a bug: please report it)")) if count[s]]
    sentences.append("Outside the contract: " + ", ".join(outside) if outside
                     else "No run hung or ended in an unexplained error")
    return ". ".join(sentences) + "."


def is_acceptable(row, tolerance: float = 1e-5) -> bool:
    """The stability contract: converged and verified, or a named femcapsule error.

    "ok" with no independent check, or one within ``tolerance`` (relative); or an outcome of
    NAMED_ERRORS ("invalid", "infeasible", "not_converged"). "time_limit" and
    "internal_error" never are.
    """
    if row["status"] == OK:
        return row.get("check") is None or (math.isfinite(row["check"]) and row["check"] <= tolerance)
    return row["status"] in NAMED_ERRORS
