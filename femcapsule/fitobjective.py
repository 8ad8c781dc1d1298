"""The fit's objective: residuals of the measured lengths along one followed family, and the
global start grid of the fluid model (:mod:`femcapsule.fit`); and the analysis at an optimum
(the row model's derivatives and the propagation of the measurement errors).
"""

from __future__ import annotations

import numpy as np

from .errors import InfeasibleGeometry, SceneError
from .follow import Follower, ScenePath
from .geometry import sphere_volume_for_area
from .rowmodel import RowModel
from .scene import Scene
from .solve import feasible_volumes
from .uncertainty import propagate

__all__ = ["Objective", "analysis", "start_grid"]


class Objective:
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

    def scene(self, x) -> Scene:
        """The base scene at x = (A, V[, mu]) (SceneError if rejected)."""
        changes = {"area": float(x[0]), "volume": float(x[1])}
        if len(x) > 2:
            changes["shear_modulus"] = float(x[2])
        return self.base.replace(**changes)

    def follow(self, *x, resolution=None):
        """The family at x = (A, V[, mu]) along the rows (largest contact first): (steps, events,
        ends, scene), ``ends`` the located ends {"low"/"high": (Dc in um, last Equilibrium)}; None
        when the scene rejects x."""
        try:
            if len(x) > 2 and x[2] <= 0:
                raise SceneError("shear modulus must be positive", "shear_modulus")
            scene = self.scene(x)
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
        key = tuple(float(v) for v in x)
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


def analysis(objective: Objective, x, names, rows_l, errors):
    """The model at the optimum x: the family along the rows, the derivatives of every analysed
    row (:class:`RowModel`), its residuals and the propagation (:func:`propagate`).

    Returns (followed, rowmodel, analysed, derivatives, residuals, propagation): ``analysed`` the
    sorted-row indices whose derivatives exist (a row at a fold may have none: no standard
    errors), ``propagation`` None when undefined.
    """
    followed = objective.follow(*x)
    steps = followed[0]
    ok = [j for j, s in enumerate(steps) if s.ok]
    model = RowModel(objective.scene(x), objective.method, objective.options,
                     [(steps[j].contact_diameter, steps[j].suction, steps[j].equilibrium) for j in ok])
    point = {n: float(v) for n, v in zip(names, x)}
    analysed, derivatives, hessians = [], [], []
    for m, j in enumerate(ok):
        try:
            d = model.derivatives(m, point, tuple(names) + ("contact_diameter", "suction"))
            hessians.append(model.hessians(m, point, tuple(names)))
        except InfeasibleGeometry:
            continue
        derivatives.append(d)
        analysed.append(j)
    rp = objective.base.pipette_radius
    residuals = np.array([steps[j].equilibrium.length * rp - rows_l[j] for j in analysed])
    sig = [e[analysed] for e in errors]
    prop = propagate(names, derivatives, residuals, *sig, hessians=hessians) if analysed else None
    return followed, model, ok, analysed, derivatives, residuals, prop


def start_grid(fluid_base: Scene, rows_dc, a_lo, a_hi, v_lo, v_hi, grid):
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
