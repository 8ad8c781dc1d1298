"""Solution maps: every family of equilibria that crosses a range of one scene parameter.

``femcapsule map SCENE --vary contact.diameter=4.5:1.0 --out DIR`` computes, for the scene's own
shear modulus, every family of equilibria met over the range, each followed through its folds to
its ends (:func:`compute`):

1. seeds: the exact fluid equilibria (:mod:`femcapsule.cmc`, every root) at each value of a grid of
   the parameter; with shear each is continued in the shear modulus from 0 to the scene's by the
   finite-element solver (the family of the fluid solution, as ``solve`` does);
2. a seed that is not on a family already found is followed along the parameter both ways by
   pseudo-arclength continuation (:mod:`femcapsule.fe.paths` with shear,
   :mod:`femcapsule.fluid_paths` for a fluid membrane: exact), through folds, to the ends of its
   family or of the range; the family's equilibria at every grid value are solved on it exactly;
3. every grid point's equilibria are then given to a deflated Newton search
   (:func:`femcapsule.fe.deflation.search`, with shear) for equilibria on no family yet, which
   seed further families.

Each grid equilibrium of each family is refined (FE: the error estimate and refinement of every FE
result) and analysed (:mod:`femcapsule.energy`: energy, energy release rate, stability); with shear
each is also solved by the shooting method started from it, or by solve_bvp from its profile where
single shooting is ill-conditioned (an independent check, reported as the largest relative
difference of P_c, L, theta_c, tau_c, with the method). The map says what it searched and where
families fold or end (located events: folds to the continuation's tolerance; fluid folds agree
with :func:`femcapsule.cmc.contact_folds`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import families
from .energy import annotate
from .errors import FemcapsuleError, InfeasibleGeometry, NotConverged, SceneError
from .parameters import Parameter, parameter, problem_at, scene_at
from .result import Equilibrium
from .scene import Scene
from .search import fluid_seeds, shear_seed

GRID = 16                     # grid values of the parameter (seeds and reported equilibria)
SAME_FAMILY = 1e-4            # a seed this close to a family's equilibrium at its value is on it
                              # (FE seeds are on a coarse mesh; families differ by O(0.1))


@dataclass
class MapPoint:
    """One computed equilibrium of a family: the parameter ``value`` (canonical units), its
    ``kind`` ("grid": at a grid value; or the event it marks: "fold", "cannot_seal", ...), the
    Equilibrium, and its independent check (largest relative difference to a shooting solve
    started from it, or a solve_bvp one where single shooting is ill-conditioned: ``check_method``;
    None where not checked)."""

    value: float
    kind: str
    equilibrium: Equilibrium
    check: float | None = None
    check_method: str | None = None


@dataclass
class Family:
    """A family of equilibria: its points in order along it (grid equilibria and events), the
    located events (folds and the two ends) and the dense curve (value, P_c, L, theta_c, tau_c) of
    the continuation, for plots."""

    index: int
    points: list = field(default_factory=list)
    events: list = field(default_factory=list)
    curve: list = field(default_factory=list)
    seed: str = ""


@dataclass
class FamilyMap:
    """The families of ``scene`` over ``bounds`` of ``parameter`` (``method`` "cmc" or "fe")."""

    scene: Scene
    parameter: Parameter
    bounds: tuple
    method: str
    families: list
    grid: list
    searched: str = ""

    def to_dict(self) -> dict:
        """``{"parameter", "unit", "bounds", "method", "searched", "families": [{"points", "events"}]}``;
        each point has ``value``, ``kind``, ``check`` and the solution keys of the JSON contract."""
        return {
            "parameter": self.parameter.key, "unit": self.parameter.unit, "bounds": list(self.bounds),
            "method": self.method, "searched": self.searched, "scene": self.scene.canonical(),
            "families": [{"index": f.index, "seed": f.seed, "events": f.events,
                          "points": [dict(value=p.value, kind=p.kind, check=p.check, check_method=p.check_method,
                                          **p.equilibrium.to_dict())
                                     for p in f.points]} for f in self.families],
        }

    def rows(self) -> dict:
        """The CSV table: one row per computed point (column name -> list)."""
        value_column = f"{self.parameter.field}_{self.parameter.unit.replace('^', '').replace('/', '_per_')}"
        rows = []
        for fam in self.families:
            for i, p in enumerate(fam.points):
                d = p.equilibrium.to_dict()
                d["warnings"] = "; ".join(d["warnings"])
                rows.append({"family": fam.index, "index": i, value_column: p.value, "kind": p.kind,
                             "check": p.check, "check_method": p.check_method, **d})
        columns = list(dict.fromkeys(k for r in rows for k in r))
        return {c: [r.get(c) for r in rows] for c in columns}


def event_record(kind: str, value: float, param: Parameter, note: str = "") -> dict:
    """A located event of a family, with the sentence that says what it means."""
    terminal = kind not in (families.FOLD, families.PRESSURE_ZERO, families.WALL_CROSSING)
    meaning = families.MEANING.get(kind, kind.replace("_", " "))
    text = f"{kind.replace('_', ' ')} at {param.show(value)}: {meaning}"
    if kind == families.FOLD:
        text += " (beyond it, on this side, the family has no equilibrium)"
    if kind == "range_end":
        text = f"the family leaves the range at {param.show(value)}"
    return {"kind": kind, "value": float(value), "terminal": terminal, "message": text + (f" ({note})" if note else "")}


def _on_family(eq: Equilibrium, fam: Family, value: float) -> bool:
    for p in fam.points:
        if p.kind == "grid" and p.value == value:
            q = p.equilibrium
            if (abs(q.internal_pressure_ratio - eq.internal_pressure_ratio) <= SAME_FAMILY * (1 + abs(q.internal_pressure_ratio))
                    and abs(q.wall_exit - eq.wall_exit) <= SAME_FAMILY * eq.problem.area):
                return True
    return False


# ---- following ----------------------------------------------------------------------------------
def _follow_fluid(scene, param, seed, seed_value, bounds, grid, index) -> Family:
    from . import fluid_paths
    from .solve import solve

    fam_path = fluid_paths.follow(scene_at(scene, param, seed_value), param, seed, bounds, targets=grid)
    fam = Family(index)
    fluid_scene = scene.replace(shear_modulus=0.0, solver={"method": "cmc", "variant": "full"})

    def exact(value, x):
        sols = solve(scene_at(fluid_scene, param, value), analyse=False).solutions
        return min(sols, key=lambda e: abs(1.0 / e.internal_pressure_ratio - x[0]) + abs(e.info.extra["psi_rim"] - x[1]))

    items = [(p.s, "grid", p) for p in fam_path.outputs]
    items += [(e.point.s, e.kind, e.point) for e in fam_path.events]
    items += [(e.point.s, e.kind, e.point) for e in fam_path.ends
              if not any(e is x for x in fam_path.events)]
    for _, kind, point in sorted(items, key=lambda t: t[0]):
        try:
            eq = exact(point.lam, point.x) if kind == "grid" or kind == families.FOLD else None
        except (InfeasibleGeometry, SceneError):
            eq = None
        if kind != "grid":
            fam.events.append(event_record(kind, point.lam, param))
        if eq is not None:
            fam.points.append(MapPoint(float(point.lam), kind, eq))
    fam.curve = [(p.lam, *fam_path.path.quantities(p.x, p.lam)) for p in fam_path.points]
    return fam


def _follow_fe(scene, param, seed, seed_value, bounds, grid, index, progress=None) -> Family:
    """A family of the FE model without bending (:mod:`femcapsule.fe.paths`)."""
    from .fe import paths

    fam_path = paths.follow(scene_at(scene, param, seed_value), param, seed, bounds, targets=grid, progress=progress)
    return _family(fam_path, paths, "P2/128", param, bounds, index)


def _follow_bending(scene, param, seed, seed_value, bounds, grid, index, progress=None) -> Family:
    """A family with bending (:mod:`femcapsule.fe.bending_paths`)."""
    from .fe import bending_paths

    fam_path = bending_paths.follow(scene_at(scene, param, seed_value), param, seed, bounds, targets=grid,
                                    progress=progress)
    return _family(fam_path, bending_paths, f"P2/{2 * bending_paths.ELEMENTS}", param, bounds, index)


def _family(fam_path, adapter, fine_mesh: str, param, bounds, index) -> Family:
    """The Family of an FE family path: its grid equilibria and folds refined to the FE accuracy
    (``adapter.polish``; folds re-located by ``adapter.refine_fold`` on ``fine_mesh``), its events
    named by :mod:`femcapsule.families` (the same for every adapter)."""
    fam = Family(index)
    items = [(p.s, "grid", p) for p in fam_path.outputs] + [(e.point.s, e.kind, e.point) for e in fam_path.events]
    items += [(e.point.s, e.kind, e.point) for e in fam_path.ends if not any(e is x for x in fam_path.events)]
    for _, kind, point in sorted(items, key=lambda t: t[0]):
        if kind in ("stalled", "max_steps"):
            fam.events.append(event_record(kind, point.lam, param, "the continuation could not go on here"))
            continue
        if kind == "range_end" and param.key == "capsule.bending_modulus" and point.lam < max(bounds) * (1 - 1e-9):
            from .fe.bending_paths import KAPPA_FLOOR_FRACTION as floor

            fam.events.append(event_record(kind, point.lam, param, f"followed down to {floor:g} of the range's top: "
                                           f"the layers are not resolved below; kappa = 0 is the model without bending"))
            continue
        if kind == families.FOLD:
            fold = next(e for e in fam_path.events if e.point is point)
            value, error = adapter.refine_fold(fam_path, fold)
            note = (f"located on {fine_mesh}, estimated error {error:.1e} {param.unit}" if error is not None
                    else "located on the continuation mesh only")
            fam.events.append(event_record(kind, value, param, note))
            fam.events[-1]["coarse_value"] = float(point.lam)
        elif kind != "grid":
            fam.events.append(event_record(kind, point.lam, param))
        if kind in ("grid", families.FOLD):
            try:
                eq = adapter.polish(fam_path.path, point)
            except (InfeasibleGeometry, NotConverged):
                eq = fam_path.path.equilibrium(point)
            fam.points.append(MapPoint(float(point.lam), kind, eq))
    fam.curve = []
    for p in fam_path.points:
        e = fam_path.path.equilibrium(p)
        fam.curve.append((p.lam, e.internal_pressure_ratio, e.length, e.contact_angle, e.rim_tension))
    return fam


def bending_seed(scene: Scene, param: Parameter, value: float, fluid: Equilibrium, elements: int = 64):
    """The seed of a bending family at ``value``: the FE equilibrium without bending continued in
    the shear modulus from the fluid one (:func:`search.shear_seed`), then in kappa to the scene's
    (:func:`femcapsule.fe.bending_solve.reach_kappa`, P2, ``elements`` per region, not refined).
    At kappa = 0 (a bending-modulus grid value of 0) the equilibrium without bending itself. None
    where either continuation ends first."""
    from .fe import bending_solve as bs
    from .fe import solve as fe_solve
    from .geometry import TWO_PI

    at = scene_at(scene, param, value)
    try:
        plain = fe_solve(at.replace(bending_modulus=0.0).problem(), initial=fluid, accuracy=None, elements=32)[0]
    except (InfeasibleGeometry, NotConverged, SceneError):
        return None
    if at.bending_modulus <= 0:
        return plain
    problem = at.problem()
    beta = bs.grading_for(problem.kappa, min(plain.rim_tension, plain.internal_pressure_ratio + 1.0))
    try:
        system, u = bs.reach_kappa(problem, plain, 2, elements, beta, tol=1e-10, history=[])
        families.check_sealed(problem, u[-1], (u[-2] - u[-3]) / TWO_PI)
    except (InfeasibleGeometry, NotConverged):
        return None
    return bs.build(system, u, {"path": "fluid equilibrium continued in the shear modulus, then in kappa"})


def _kappa_zero_point(scene: Scene, param: Parameter, fam: Family, seed_plain: Equilibrium | None):
    """The point at kappa = 0 of a family in the bending modulus: the refined FE equilibrium without
    bending that its seed was continued from (the kappa -> 0 limit of the family)."""
    from .fe import solve as fe_solve

    if seed_plain is None:
        return
    try:
        found = fe_solve(scene_at(scene, param, 0.0).problem(), initial=seed_plain)
    except (InfeasibleGeometry, NotConverged):
        return
    eq = min(found, key=lambda e: abs(e.internal_pressure_ratio - seed_plain.internal_pressure_ratio))
    eq.info.warnings.append("kappa = 0: the model without bending (the limit of the family as kappa -> 0)")
    fam.points.insert(0, MapPoint(0.0, "grid", eq))


def _compute_bending(scene, param, values, lo, hi, bar, grid) -> tuple:
    """The families with bending over the grid ``values`` (seeds: :func:`bending_seed`)."""
    found: list[Family] = []
    kappa_path = param.key == "capsule.bending_modulus"
    for value in values:
        if kappa_path and value <= 0:
            bar.update(1)
            continue
        for fluid in fluid_seeds(scene, param, value):
            seed = bending_seed(scene, param, value, fluid)
            if seed is None or any(_on_family(seed, f, value) for f in found):
                continue
            try:
                fam = _follow_bending(scene, param, seed, value, (lo, hi), values, len(found))
            except (FemcapsuleError, ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
                fam = Family(len(found), events=[event_record("stalled", value, param, f"could not be followed: {exc}")])
            fam.seed = (f"fluid equilibrium at {param.show(value)} continued in the shear modulus and in the "
                        f"bending modulus")
            if kappa_path and lo <= 0:
                _kappa_zero_point(scene, param, fam, bending_seed(scene, param, 0.0, fluid))
            found.append(fam)
        bar.update(1)
    searched = (f"exact fluid equilibria at {grid} values of the {param.name} from {lo:g} to {hi:g} {param.unit}, "
                f"each continued in the shear modulus and in the bending modulus to the scene's, each followed "
                f"both ways through its folds to its ends (bending FE; no deflated search with bending)")
    return found, searched


def compute(scene: Scene, key: str, start: float, stop: float, *, method: str | None = None, grid: int = GRID,
            verify: bool = True, progress: bool = False) -> FamilyMap:
    """The solution map of ``scene`` over ``key`` from ``start`` to ``stop`` (canonical units).

    ``method``: "cmc" (fluid, exact) or "fe" (with shear); default by the shear modulus.
    ``grid``: grid values of the parameter (seeds and reported equilibria, both ends included).
    ``verify``: solve every FE grid equilibrium by shooting (or solve_bvp) from it (the independent
    check, :func:`independent_check`).
    Raises SceneError for a bad key or range.
    """
    from .solve import resolve

    param = parameter(key)
    lo, hi = sorted((float(start), float(stop)))
    if not hi > lo:
        raise SceneError(f"--vary {key}: the range {start:g}:{stop:g} is empty", "--vary")
    scene_at(scene, param, lo), scene_at(scene, param, hi)        # SceneError outside the range
    chosen = method or ("cmc" if scene.method == "cmc" else "fe")
    if chosen not in ("cmc", "fe"):
        raise SceneError(f"map --method {chosen!r}: maps are computed by 'cmc' (fluid) or 'fe' (shear)", "--method")
    if chosen == "cmc":
        resolve(scene, "cmc")
    values = [float(v) for v in np.linspace(lo, hi, grid)]
    if chosen == "fe" and (scene.bending_modulus > 0 or param.key == "capsule.bending_modulus"):
        # with bending: the bending FE families (fe/bending_paths.py), checked by bending_bvp
        bar = _progress(len(values), progress)
        found, searched = _compute_bending(scene, param, values, lo, hi, bar, grid)
        bar.close()
        for fam in found:
            for p in fam.points:
                annotate(p.equilibrium)
                if verify:
                    p.check, p.check_method = independent_check(p.equilibrium)
        return FamilyMap(scene, param, (lo, hi), chosen, found, values, searched)
    if param.key == "capsule.bending_modulus":
        raise SceneError("--vary capsule.bending_modulus: maps in the bending modulus are computed by 'fe'", "--vary")
    bar = _progress(len(values) * (2 if chosen == "fe" else 1), progress)
    found: list[Family] = []
    fluid_at = {}
    for value in values:
        fluid_at[value] = fluid_seeds(scene, param, value)
        for fluid in fluid_at[value]:
            seed = fluid if chosen == "cmc" else shear_seed(scene, param, value, fluid)
            if seed is None or any(_on_family(seed, f, value) for f in found):
                continue
            try:
                follow = _follow_fluid if chosen == "cmc" else _follow_fe
                fam = follow(scene, param, seed, value, (lo, hi), values, len(found))
            except (FemcapsuleError, ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
                fam = Family(len(found), events=[event_record("stalled", value, param, f"could not be followed: {exc}")])
            fam.seed = f"fluid equilibrium at {param.show(value)}" + (" continued in the shear modulus"
                                                                       if chosen == "fe" else "")
            found.append(fam)
        bar.update(1)
    if chosen == "fe":
        _deflation_pass(scene, param, values, fluid_at, found, (lo, hi), bar)
    bar.close()
    for fam in found:
        for p in fam.points:
            annotate(p.equilibrium)
            if verify and chosen == "fe":
                p.check, p.check_method = independent_check(p.equilibrium)
    searched = (f"exact fluid equilibria at {grid} values of the {param.name} from {lo:g} to {hi:g} {param.unit}"
                + (", each continued in the shear modulus to the scene's" if chosen == "fe" else "")
                + ", each followed both ways through its folds to its ends"
                + (f"; at every value, deflated Newton from the fluid equilibria of the {DEFLATION_NEIGHBOURS} nearest "
                   f"other values" if chosen == "fe" else ""))
    return FamilyMap(scene, param, (lo, hi), chosen, found, values, searched)


DEFLATION_NEIGHBOURS = 2     # grid values whose fluid equilibria start the deflated search at a value


def _confirmed(candidate: Equilibrium):
    """A deflation candidate re-solved by the FE solver from it (refinement, error estimate, the
    feasibility checks); None when that does not confirm it as a sealed equilibrium."""
    from .fe import solve as fe_solve

    try:
        found = fe_solve(candidate.problem, initial=candidate)
    except (FemcapsuleError, ValueError, ArithmeticError):
        return None
    best = min(found, key=lambda e: abs(e.internal_pressure_ratio - candidate.internal_pressure_ratio))
    close = abs(best.internal_pressure_ratio - candidate.internal_pressure_ratio) <= 1e-3 * (
        1 + abs(candidate.internal_pressure_ratio))
    return best if close else None


def _deflation_pass(scene, param, values, fluid_at, found, bounds, bar):
    """At every grid value, deflated Newton (femcapsule.fe.deflation) from the fluid equilibria of
    the nearest other grid values, away from the families' equilibria there: each equilibrium it
    finds on no family seeds a new family (followed like the others)."""
    from .fe import deflation

    for value in values:
        neighbours = sorted((v for v in values if v != value and fluid_at[v]), key=lambda v: abs(v - value))
        guesses = [e for v in neighbours[:DEFLATION_NEIGHBOURS] for e in fluid_at[v]]
        if guesses:
            known = [p.equilibrium for f in found for p in f.points if p.kind == "grid" and p.value == value]
            try:
                new = deflation.search(problem_at(scene, param, value), known, guesses)
            except (FemcapsuleError, ValueError):
                new = []
            for candidate in new:
                seed = _confirmed(candidate)
                if seed is None or any(_on_family(seed, f, value) for f in found):
                    continue
                try:
                    fam = _follow_fe(scene, param, seed, value, bounds, values, len(found))
                except (FemcapsuleError, ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
                    fam = Family(len(found), events=[event_record("stalled", value, param,
                                                                  f"could not be followed: {exc}")])
                fam.seed = f"deflated Newton at {param.show(value)}"
                found.append(fam)
        bar.update(1)


def independent_check(eq: Equilibrium) -> tuple:
    """(largest relative difference of P_c, L, theta_c, tau_c between ``eq`` and an independent
    solve started from it, the method) -- shooting (Newton from ``eq``'s unknowns), else solve_bvp
    from ``eq``'s profile where single shooting does not converge (behind a thin neck its Jacobian's
    condition number reaches 1e7); (None, None) when neither converges."""
    from . import bvp
    from .shooting import verify

    if eq.bending is not None:
        return bending_check(eq)
    # solve_bvp at tol 1e-8 agrees with the FE to 1e-8 on the thin-neck point of the default map, as
    # it does at 1e-9, in a fifth of the time (2800 nodes instead of 5900): the check needs 1e-6
    for method, check in (("shooting", verify), ("bvp", lambda e: bvp.verify(e, tol=1e-8))):
        try:
            other = check(eq)
        except (FemcapsuleError, ValueError, ArithmeticError):
            continue
        pairs = [(eq.internal_pressure_ratio, other.internal_pressure_ratio), (eq.length, other.length),
                 (eq.contact_angle, other.contact_angle), (eq.rim_tension, other.rim_tension)]
        return max(abs(a - b) / max(abs(b), 1e-12) for a, b in pairs), method
    return None, None


def bending_check(eq: Equilibrium, tol: float = 1e-8) -> tuple:
    """(largest relative difference of P_c, L, theta_c, tau_c between the bending equilibrium ``eq``
    and the nearest (in P_c) equilibrium of the independent collocation solver with bending,
    :func:`femcapsule.bending_bvp.solve_bending` at ``tol``, "bending_bvp"); (None, None) when it
    finds none (it starts from its own kappa = 0 solutions: it shares no code with the FE)."""
    from . import bending_bvp

    try:
        found = bending_bvp.solve_bending(eq.problem, tol=tol, release_rate=False)
    except (FemcapsuleError, ValueError, ArithmeticError):
        return None, None
    other = min(found, key=lambda e: abs(e.internal_pressure_ratio - eq.internal_pressure_ratio))
    pairs = [(eq.internal_pressure_ratio, other.internal_pressure_ratio), (eq.length, other.length),
             (eq.contact_angle, other.contact_angle), (eq.rim_tension, other.rim_tension)]
    return max(abs(a - b) / max(abs(b), 1e-12) for a, b in pairs), "bending_bvp"


def _progress(total: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, unit="value", desc="map", disable=not enabled, leave=False, dynamic_ncols=True)


# ---- the command line's view ---------------------------------------------------------------------
def parse_vary(text: str) -> tuple:
    """``"contact.diameter=4.5:1.0"`` (or ``...=4.5 um:1.0 um``, ``...=4.5:1.0:24`` with a grid
    count) -> (key, start, stop, grid), values in the key's canonical unit (plain numbers are in it,
    strings with units are converted as in scenes). SceneError naming --vary otherwise."""
    from .scene import parse_quantity

    key, sep, rest = (text or "").partition("=")
    if not sep or not key.strip():
        raise SceneError(f"--vary {text!r}: expected KEY=START:STOP[:COUNT], e.g. contact.diameter=4.5:1.0", "--vary")
    param = parameter(key.strip())
    parts = rest.split(":")
    if len(parts) not in (2, 3):
        raise SceneError(f"--vary {text!r}: the range is START:STOP or START:STOP:COUNT", "--vary")
    start, stop = (parse_quantity(v.strip(), param.unit, f"--vary {param.key}") for v in parts[:2])
    grid = GRID
    if len(parts) == 3:
        try:
            grid = int(parts[2])
        except ValueError:
            grid = 0
        if not 3 <= grid <= 1000:
            raise SceneError(f"--vary {text!r}: COUNT must be an integer from 3 to 1000", "--vary")
    return param.key, start, stop, grid


def write(fmap: FamilyMap, directory) -> list:
    """``map.csv``, ``map.json`` and ``map.png`` into ``directory`` (atomically); returns the paths."""
    from pathlib import Path

    from .map_figure import map_png
    from .outputs import atomic_write_text, csv_text, ensure_output_dir, json_text

    out = ensure_output_dir(directory)
    return [atomic_write_text(Path(out) / "map.csv", csv_text(fmap.rows())),
            atomic_write_text(Path(out) / "map.json", json_text(fmap.to_dict())),
            map_png(fmap, Path(out) / "map.png")]


def summary(fmap: FamilyMap) -> str:
    """A readable account of the map: what was searched, each family's span, folds and ends."""
    lines = [f"map of {fmap.parameter.name} from {fmap.bounds[0]:g} to {fmap.bounds[1]:g} {fmap.parameter.unit} "
             f"({fmap.method}): {len(fmap.families)} famil{'y' if len(fmap.families) == 1 else 'ies'}",
             f"searched: {fmap.searched}"]
    for fam in fmap.families:
        values = [c[0] for c in fam.curve] or [p.value for p in fam.points]
        span = f"{min(values):.6g} to {max(values):.6g} {fmap.parameter.unit}" if values else "no points"
        stable = sum(1 for p in fam.points if p.equilibrium.stability is not None and p.equilibrium.stability.stable)
        checks = [p.check for p in fam.points if p.check is not None]
        methods = "/".join(sorted({p.check_method for p in fam.points if p.check_method}))
        check = f"; {methods} check max {max(checks):.1e}" if checks else ""
        lines.append(f"family {fam.index}: {span}, {len(fam.points)} equilibria ({stable} stable){check}; "
                     f"seed: {fam.seed}")
        lines += [f"  {ev['message']}" for ev in fam.events]
    return "\n".join(lines)
