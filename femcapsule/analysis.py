"""Experiment analysis: detachment sequences, suction sweeps and fitting A and V to an experiment.

Everything here is a loop over scenes that calls :func:`femcapsule.solve`; it works for every
method ("cmc" for a fluid membrane, "fe", "shooting", "bvp" with shear) and never reaches into a
solver's internals.

Continuation (how one equilibrium family is followed)
-----------------------------------------------------
Several equilibria can exist at one contact (``Equilibrium.info["branch"]`` and, on one branch,
several roots of the volume constraint). A *family* is followed along a path of scenes (the
contact diameter shrinking, or the suction changing) as follows. The state of an equilibrium is
``(P_c, L / Rp)``. At each new point the state is predicted by the secant through the last two
accepted points; among the equilibria the solver returns there, the one nearest the prediction
in the distance ``max(|dP_c| / (1 + |P_c|), |dL| / Rp)`` is accepted if

* it is within ``max_jump`` (default 0.05) of the prediction, and
* it is unambiguous: every other equilibrium is at least three times as far.

Otherwise the step is halved (sub-steps are not reported, they only help the predictor), down to
``resolution`` (default 1e-3) of a requested step. When even the smallest sub-step has no
acceptable equilibrium the family *ends* there; the end is classified from the last accepted
equilibrium:

* ``cannot seal``: the cylinder length Lcyl reaches 0 (the capsule leaves the pipette wall);
* ``pipette tension vanishes``: P_c reaches -1 (Pc -> -Pp, the hard end of the model);
* ``fold``: the family turns back (it merges with another equilibrium; the other one continues
  towards larger contacts);
* ``solver failed``: the solver did not converge at any sub-step (methods with Newton solves).

Methods whose ``solve`` accepts ``initial=`` (``fe``: an Equilibrium; ``shooting``: its unknowns
``info["unknowns"]``) are started from the previous accepted equilibrium, so they follow the
family themselves; the same acceptance test still guards against jumps.

Step status strings (``Step.status``): ``"ok"``; ``"infeasible: <why>"`` (no equilibrium and no
family started yet); ``"ended: <why>"`` (the family followed so far ended before this step);
``"failed: <why>"`` (the method could not be run); ``"excluded: <why>"`` (fit only: the row is
outside the model's geometric range). ``Step.reason`` is the text after the colon.
"""

from __future__ import annotations

import csv
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import families
from .errors import InfeasibleGeometry, NotConverged, SceneError
from .geometry import sphere_volume_for_area
from .result import Equilibrium
from .scene import Scene, SolverSettings, parse_quantity
from .solve import feasible_volumes, resolve, solve
from .solve import method as method_entry

__all__ = [
    "Experiment",
    "FitResult",
    "SequenceResult",
    "Step",
    "SweepResult",
    "fit_experiment",
    "parse_values",
    "read_experiment",
    "sequence",
    "suction_sweep",
]


# ==== parsing of value lists ===============================================================
def parse_values(text: str, key: str) -> list[float]:
    """Values from ``"start:stop:count"`` (``count`` evenly spaced values, both ends included) or
    a comma list ``"3.0,2.5,2.0"`` (a single number is a list of one).

    Returns a list of finite floats in the order given. Raises SceneError naming ``key`` (e.g.
    ``"--contact-diameters"``) for text that is neither form, a count that is not an integer >= 2,
    or a non-finite number.
    """
    if not isinstance(text, str) or not text.strip():
        raise SceneError(f"{key}: expected start:stop:count or a comma list of numbers, got {text!r}", key)
    raw = text.strip()

    def number(piece, what):
        try:
            value = float(piece)
        except ValueError:
            raise SceneError(f"{key}: {what} {piece.strip()!r} is not a number (in {raw!r})", key) from None
        if not math.isfinite(value):
            raise SceneError(f"{key}: {what} {piece.strip()!r} must be finite (in {raw!r})", key)
        return value

    if ":" in raw:
        parts = raw.split(":")
        if len(parts) != 3:
            raise SceneError(f"{key}: a range is start:stop:count (three fields), got {raw!r}", key)
        start, stop = number(parts[0], "start"), number(parts[1], "stop")
        try:
            count = int(parts[2].strip())
        except ValueError:
            raise SceneError(f"{key}: count {parts[2].strip()!r} must be an integer >= 2 (in {raw!r})", key) from None
        if count < 2:
            raise SceneError(f"{key}: count must be an integer >= 2, got {count} (in {raw!r})", key)
        return [float(v) for v in np.linspace(start, stop, count)]
    pieces = raw.split(",")
    if any(not p.strip() for p in pieces):
        raise SceneError(f"{key}: empty entry in the comma list {raw!r}", key)
    return [number(p, "value") for p in pieces]


# ==== steps and continuation ===============================================================
@dataclass
class Step:
    """One requested point of a sequence or sweep.

    ``contact_diameter`` in um, ``suction`` in Pa; ``status`` as in the module docstring;
    ``equilibrium`` is set when ``status == "ok"``; ``family`` counts the families started
    (0 for the first; only ``after_end="restart"`` starts more).
    """

    contact_diameter: float
    suction: float
    status: str
    equilibrium: Equilibrium | None = None
    family: int | None = None

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @property
    def reason(self) -> str:
        """The text after ``"<keyword>: "`` ("" for ok)."""
        return self.status.partition(": ")[2]

    def to_dict(self) -> dict:
        """``contact_diameter_um``, ``suction_Pa``, ``status``, ``reason``, ``family`` and, for an ok
        step, the solution keys of :meth:`Equilibrium.to_dict`."""
        d = {
            "contact_diameter_um": self.contact_diameter,
            "suction_Pa": self.suction,
            "status": self.status,
            "reason": self.reason,
            "family": self.family,
        }
        if self.equilibrium is not None:
            d.update(self.equilibrium.to_dict())
        return d


def _state(eq: Equilibrium) -> np.ndarray:
    return np.array([eq.internal_pressure_ratio, eq.length])


def _distance(state, predicted) -> float:
    """The continuation distance max(|dP_c| / (1 + |P_c|), |dL| / Rp)."""
    dp = abs(state[0] - predicted[0]) / (1.0 + abs(predicted[0]))
    return max(dp, abs(state[1] - predicted[1]))


def method_available(method: str) -> bool:
    """True when the method's module can be imported in this installation ("auto" always)."""
    return method == "auto" or method_entry(method).available()


class _Path:
    """A piecewise-linear path through (contact diameter, suction) points, t in [0, n-1]."""

    def __init__(self, base: Scene, diameters, suctions):
        self.base = base
        self.dc = [float(v) for v in diameters]
        self.pp = [float(v) for v in suctions]
        self.n = len(self.dc)

    def values(self, t: float) -> tuple[float, float]:
        i = int(math.floor(t + 1e-12))
        f = t - i
        if abs(f) < 1e-12 or i >= self.n - 1:
            i = min(max(i, 0), self.n - 1)
            return self.dc[i], self.pp[i]  # exactly the requested values at integer t
        return ((1 - f) * self.dc[i] + f * self.dc[i + 1], (1 - f) * self.pp[i] + f * self.pp[i + 1])

    def scene(self, t: float) -> Scene:
        dc, pp = self.values(t)
        return self.base.replace(contact_diameter=dc, suction=pp)

    def varies_contact(self) -> bool:
        return any(abs(d - self.dc[0]) > 1e-15 * max(1.0, abs(self.dc[0])) for d in self.dc)

    def value(self, t: float) -> float:
        """The quantity that varies along the path at t: Dc (um), else Pp (Pa)."""
        dc, pp = self.values(t)
        return dc if self.varies_contact() else pp

    def parameter(self) -> families.Parameter:
        if self.varies_contact():
            return families.Parameter("Dc", "contact diameter", " um")
        return families.Parameter("Pp", "suction", " Pa")

    def where(self, t_from: float, t_to: float) -> str:
        (d0, p0), (d1, p1) = self.values(t_from), self.values(t_to)
        if abs(d1 - d0) > 1e-15 * max(1.0, abs(d0)):
            return f"Dc = {d0:.6g} and {d1:.6g} um"
        return f"Pp = {p0:.6g} and {p1:.6g} Pa"


# how far beyond the failed sub-step a physical end may lie (the slopes of Lcyl and P_c come from
# the longer steps before it)
ENDS_REACH = 4.0


class _Follower:
    """Follows equilibrium families along a _Path (see the module docstring)."""

    def __init__(self, path: _Path, method: str, options: dict, *, max_jump: float = 0.05,
                 resolution: float = 1e-3, after_end: str = "stop"):
        if after_end not in ("stop", "restart"):
            raise SceneError(f"after_end = {after_end!r}: allowed values are 'stop', 'restart'", "after_end")
        if not 0 < resolution <= 1:
            raise SceneError(f"resolution = {resolution!r}: allowed range 0 < resolution <= 1", "resolution")
        self.path = path
        self.method = method
        self.options = dict(options)
        self.max_jump = max_jump
        self.resolution = resolution
        self.after_end = after_end
        self.events: list[dict] = []
        self.end_equilibria: list = []  # (end event, last accepted Equilibrium), in order
        self.solves = 0

    # -- one solver call --
    def _candidates(self, t: float, previous: Equilibrium | None):
        scene = self.path.scene(t)
        self.solves += 1
        return solve(scene, method=self.method, start=previous, **self.options).solutions

    def _select(self, candidates, predicted):
        if not candidates:
            return None
        dist = sorted(((_distance(_state(c), predicted), i) for i, c in enumerate(candidates)))
        best_d, best_i = dist[0]
        best_state = _state(candidates[best_i])
        if best_d > self.max_jump:
            return None
        for d, i in dist[1:]:
            if _distance(_state(candidates[i]), best_state) < 1e-9:
                continue  # the same equilibrium reported twice (e.g. at a branch junction)
            if d < 3.0 * best_d:
                return None  # ambiguous: another equilibrium is nearly as close
            break
        return candidates[best_i]

    @staticmethod
    def _predict(points, t):
        (t1, e1) = points[-1]
        s1 = _state(e1)
        if len(points) < 2:
            return s1
        (t0, e0) = points[-2]
        if t1 == t0:
            return s1
        return s1 + (s1 - _state(e0)) * (t - t1) / (t1 - t0)

    def _event_point(self, t):
        dc, pp = self.path.values(t)
        return {"contact_diameter_um": dc, "suction_Pa": pp}

    def advance(self, points: list, t_target: float, step_index: int):
        """Follow the family from points[-1] to t_target (either direction).

        Returns (True, None) on success (points extended), or (False, end_event) when the family
        ends on the way.
        """
        t_last, eq_last = points[-1]
        span = t_target - t_last
        if span == 0:
            return True, None
        direction = 1.0 if span > 0 else -1.0
        h = min(1.0, abs(span))
        h_min = self.resolution
        last_failure = None
        while direction * (t_target - t_last) > 1e-12:
            h = min(h, abs(t_target - t_last))
            t_try = t_last + direction * h
            if abs(t_target - t_try) < 1e-12:
                t_try = t_target
            try:
                candidates = self._candidates(t_try, eq_last)
            except (InfeasibleGeometry, NotConverged) as exc:
                candidates, last_failure = [], exc
            pick = self._select(candidates, self._predict(points, t_try))
            if pick is not None:
                b0, b1 = eq_last.info.get("branch"), pick.info.get("branch")
                if b0 is not None and b1 is not None and b0 != b1:
                    self.events.append({
                        "type": "branch_switch", "step": step_index, **self._event_point(t_try),
                        "from_branch": b0, "to_branch": b1,
                        "message": f"branch {b0} -> {b1} between {self.path.where(t_last, t_try)}",
                    })
                points.append((t_try, pick))
                del points[:-3]
                t_last, eq_last = t_try, pick
                h = min(2.0 * h, 1.0)
                continue
            if h <= h_min * (1 + 1e-9):
                return False, self._end_event(points, t_try, candidates, last_failure, step_index)
            h = max(0.5 * h, h_min)
        return True, None

    def _end_event(self, points, t_fail, candidates, failure, step_index) -> dict:
        """The end of the family between the last accepted point and ``t_fail`` (the smallest
        sub-step that found nothing), read by :func:`femcapsule.families.classify_end` along the
        path's varying quantity; a fold when no physical end is found and the solver answered,
        ``solver_failed`` when it raised NotConverged and nothing else was found."""
        t_last, eq = points[-1]
        parameter, value = self.path.parameter(), self.path.value
        where = self.path.where(t_last, t_fail)
        # the end may lie a few sub-steps beyond the failed point: the slopes come from longer steps
        reach = value(t_last) + ENDS_REACH * (value(t_fail) - value(t_last))
        track = [(value(t), e.internal_pressure_ratio, e.cylinder_length) for t, e in points]
        end = families.classify_end(track, reach, parameter, stalled_at=reach, rp_um=eq.problem.pipette_radius_um,
                                    say_target=False)
        if end is not None:
            message = f"{end.message} (followed to {where})"
        elif not candidates and isinstance(failure, NotConverged):
            end = families.FamilyEnd(families.SOLVER_FAILED, value(t_last), "")
            message = f"the solver did not converge between {where}: {failure}"
        else:
            end = families.fold(value(t_last), parameter, " (it merges with another equilibrium)")
            message = f"{end.message} (between {where})"
        event = {"type": "end", "kind": end.kind, "step": step_index, **self._event_point(t_last),
                 "bracket": [self._event_point(t_last), self._event_point(t_fail)], "message": message}
        self.end_equilibria.append((event, eq))
        return event

    def run(self, backward: bool = False) -> list[Step]:
        path = self.path
        steps: list[Step] = []
        points: list = []
        phase, end_message, family = "search", "", -1
        for k in range(path.n):
            dc, pp = path.values(k)
            if phase == "follow":
                ok, end = self.advance(points, float(k), k)
                if ok:
                    steps.append(Step(dc, pp, "ok", points[-1][1], family))
                    continue
                self.events.append(end)
                end_message = end["message"]
                phase = "search" if self.after_end == "restart" else "ended"
                if phase == "ended":
                    steps.append(Step(dc, pp, f"ended: {end_message}", None, family))
                    continue
            if phase == "ended":
                steps.append(Step(dc, pp, f"ended: {end_message}", None, family))
                continue
            # search: start a family at the primary equilibrium here
            try:
                candidates = self._candidates(float(k), None)
            except InfeasibleGeometry as exc:
                status = f"ended: {end_message}; {exc}" if end_message else f"infeasible: {exc}"
                steps.append(Step(dc, pp, status, None, family if end_message else None))
                continue
            except NotConverged as exc:
                steps.append(Step(dc, pp, f"failed: {exc}", None, None))
                continue
            family += 1
            points = [(float(k), candidates[0])]
            self.events.append({
                "type": "start" if family == 0 else "restart", "step": k, **self._event_point(k),
                "branch": candidates[0].info.get("branch"),
                "message": f"family {family} starts at the primary equilibrium ({len(candidates)} found here)",
            })
            steps.append(Step(dc, pp, "ok", candidates[0], family))
            phase, end_message = "follow", ""
        if backward:
            self._backward(steps)
        return steps

    def _backward(self, steps: list) -> None:
        """Follow the first family back towards the path's start, over steps where a fresh solve
        found nothing (a solver may reach by continuation what it cannot reach from scratch)."""
        first = next((k for k, s in enumerate(steps) if s.ok), None)
        if not first:
            return
        points = [(float(first), steps[first].equilibrium)]
        family = steps[first].family
        for k in range(first - 1, -1, -1):
            ok, end = self.advance(points, float(k), k)
            if not ok:
                self.events.append(end)
                return
            dc, pp = self.path.values(k)
            steps[k] = Step(dc, pp, "ok", points[-1][1], family)
            if k == first - 1:
                self.events.append({"type": "backward", "step": k, **self._event_point(k),
                                    "message": f"family {family} followed back from step {first}"})


# ==== sequences =============================================================================
SEQUENCE_COLUMNS = (
    ("#", None, "{:>3d}"),
    ("Dc um", "contact_diameter_um", "{:>7.4f}"),
    ("Pp Pa", "suction_Pa", "{:>9.4g}"),
    ("fam", "family", "{:>3}"),
    ("br", "branch", "{:>3}"),
    ("Pc/Pp", "internal_pressure_ratio", "{:>10.5f}"),
    ("tau_c mN/m", "tension_rim_mN_per_m", "{:>11.6f}"),
    ("theta_c deg", "contact_angle_deg", "{:>11.4f}"),
    ("w_f mJ/m2", "fracture_energy_mJ_per_m2", "{:>10.6f}"),
    ("L um", "length_um", "{:>8.4f}"),
    ("Lcyl um", "cylinder_length_um", "{:>8.4f}"),
)


def _table(steps_dicts, columns, title_lines, events) -> str:
    widths = [len(fmt.format(0)) for _, _, fmt in columns]
    lines = list(title_lines)
    lines.append("  ".join(f"{h:>{w}}" for (h, _, _), w in zip(columns, widths)))
    notes = []
    for i, d in enumerate(steps_dicts):
        cells = []
        for (_, key, fmt), w in zip(columns, widths):
            if key is None:
                cells.append(fmt.format(i))
            elif d.get(key) is None or (key not in ("contact_diameter_um", "suction_Pa", "dimensionless_suction")
                                         and d["status"] != "ok"):
                cells.append(f"{'-':>{w}}")
            else:
                cells.append(fmt.format(d[key]))
        line = "  ".join(cells)
        if d["status"] != "ok":
            line += "  " + d["status"].partition(":")[0]
            notes.append(f"  step {i}: {d['status']}")
        elif d.get("warnings"):
            line += "  (!)"
            notes += [f"  step {i}: {w}" for w in d["warnings"]]
        lines.append(line)
    if events:
        lines.append("events:")
        lines += [f"  step {e['step']}: {e['type']}: {e['message']}" for e in events]
    if notes:
        lines.append("notes:")
        # repeated 'ended' reasons are said once
        seen, unique = set(), []
        for n in notes:
            key = n.split(": ", 1)[1]
            if key not in seen:
                seen.add(key)
                unique.append(n)
        lines += unique
    return "\n".join(lines)


@dataclass
class SequenceResult:
    """A family of equilibria followed along a path (``sequence`` or one variant of a sweep)."""

    scene: Scene
    method: str
    steps: list
    events: list = field(default_factory=list)

    @property
    def equilibria(self) -> list:
        """The equilibrium of each step (None where the step is not ok)."""
        return [s.equilibrium for s in self.steps]

    def to_dict(self) -> dict:
        """``{"method", "scene", "steps": [...], "events": [...]}``; see :meth:`Step.to_dict`."""
        return {
            "method": self.method,
            "scene": self.scene.canonical(),
            "steps": [s.to_dict() for s in self.steps],
            "events": [dict(e) for e in self.events],
        }

    def summary_table(self) -> str:
        """A readable table of the steps, the events and the reasons of every non-ok step."""
        s = self.scene
        title = [
            f"sequence ({self.method}): A = {s.area:g} um^2, V = {s.volume:g} um^3, mu = {s.shear_modulus:g} mN/m "
            f"({s.reference} reference), Rp = {s.pipette_radius:g} um, Dp = {s.sphere_diameter:g} um; "
            f"{sum(st.ok for st in self.steps)} of {len(self.steps)} steps with an equilibrium",
        ]
        dicts = [st.to_dict() for st in self.steps]
        return _table(dicts, SEQUENCE_COLUMNS, title, self.events)


def _check_contacts(scene: Scene, diameters, key: str):
    values = [float(v) for v in diameters]
    if not values:
        raise SceneError(f"{key}: at least one contact diameter is needed", key)
    for v in values:
        if not (math.isfinite(v) and 0 < v < 2 * scene.pipette_radius and v <= scene.sphere_diameter):
            raise SceneError(
                f"{key}: contact diameter {v:g} um outside the allowed range 0 < Dc < 2 Rp = "
                f"{2 * scene.pipette_radius:g} um and Dc <= Dp = {scene.sphere_diameter:g} um", key)
    return values


def sequence(scene: Scene, contact_diameters, method: str | None = None, *, suctions=None,
             after_end: str = "stop", max_jump: float = 0.05, resolution: float = 1e-3,
             **options) -> SequenceResult:
    """Follow one equilibrium family as the contact diameter changes (seed Fig. 4).

    Parameters
    ----------
    scene : Scene
        Everything but the contact diameter (and, with ``suctions``, the suction).
    contact_diameters : sequence of float
        Contact diameters in um, in the order followed (normally decreasing: detachment). Each
        must satisfy 0 < Dc < 2 Rp and Dc <= Dp (else SceneError naming "contact_diameters").
    method : str, optional
        Passed to :func:`femcapsule.solve` (default: the scene's method).
    suctions : sequence of float, optional
        Suction in Pa per step (same length); default: the scene's suction at every step.
    after_end : "stop" or "restart"
        When the family ends (fold, cannot seal, Pc -> -Pp): "stop" marks every later step
        ``"ended: <why>"``; "restart" starts a new family (``family + 1``) at the primary
        equilibrium of the next step that has one.
    max_jump, resolution : float
        Continuation acceptance distance and the smallest sub-step (fraction of a step); see the
        module docstring. The end of a family is located to ``resolution`` of the step there.
    **options
        Passed to the method (e.g. ``elements`` for "fe").

    Returns
    -------
    SequenceResult
        One Step per requested contact (never dropped) and the events: "start", "branch_switch"
        (``info["branch"]`` changes, with the sub-step bracket), "end" (kind "fold",
        "cannot_seal", "pipette_tension_vanishes", "solver_failed"), "restart".

    The first step starts at the primary (smallest free area) equilibrium of the first contact
    that has one; steps before it are ``"infeasible: <solver's message>"``.
    """
    diameters = _check_contacts(scene, contact_diameters, "contact_diameters")
    if suctions is None:
        suctions = [scene.suction] * len(diameters)
    suctions = [float(v) for v in suctions]
    if len(suctions) != len(diameters) or any(not (math.isfinite(v) and v > 0) for v in suctions):
        raise SceneError("suctions: one positive, finite suction (Pa) per contact diameter is needed", "suctions")
    chosen = resolve(scene, method)
    follower = _Follower(_Path(scene, diameters, suctions), chosen, options, max_jump=max_jump,
                         resolution=resolution, after_end=after_end)
    steps = follower.run()
    return SequenceResult(scene=scene, method=chosen, steps=steps, events=follower.events)


# ==== suction sweeps (seed Fig. 6) ===========================================================
VARIANTS = ("full", "fluid", "pressureless")


@dataclass
class SweepResult:
    """Tension against dimensionless suction at a fixed contact, for each variant."""

    scene: Scene
    suctions: list
    variants: dict  # name -> SequenceResult (steps in the order of ``suctions``)

    def dimensionless_suction(self, suction: float) -> float:
        """P_bar = Pp Rp / mu (Pa um / (mN/m) = 1e-3)."""
        return suction * self.scene.pipette_radius * 1e-3 / self.scene.shear_modulus

    def _step_dict(self, step: Step) -> dict:
        d = step.to_dict()
        d["dimensionless_suction"] = self.dimensionless_suction(step.suction)
        d["tension_rim_over_mu"] = (
            d["tension_rim_mN_per_m"] / self.scene.shear_modulus if step.ok else None)
        return d

    def to_dict(self) -> dict:
        """``{"scene", "shear_modulus_mN_per_m", "contact_diameter_um", "variants": {name: {"method",
        "steps", "events"}}}``; each step adds ``dimensionless_suction`` (P_bar) and
        ``tension_rim_over_mu`` (tau_c / mu)."""
        return {
            "scene": self.scene.canonical(),
            "shear_modulus_mN_per_m": self.scene.shear_modulus,
            "contact_diameter_um": self.scene.contact_diameter,
            "variants": {
                name: {"method": res.method, "steps": [self._step_dict(s) for s in res.steps],
                       "events": [dict(e) for e in res.events]}
                for name, res in self.variants.items()
            },
        }

    def curve(self, variant: str):
        """(P_bar, tau_c / mu) arrays of the ok steps of one variant, in the order of ``suctions``."""
        res = self.variants[variant]
        xs = [self.dimensionless_suction(s.suction) for s in res.steps if s.ok]
        ys = [s.equilibrium.to_dict()["tension_rim_mN_per_m"] / self.scene.shear_modulus for s in res.steps if s.ok]
        return np.array(xs), np.array(ys)

    def summary_table(self) -> str:
        columns = (
            ("#", None, "{:>3d}"),
            ("Pp Pa", "suction_Pa", "{:>9.4g}"),
            ("P_bar", "dimensionless_suction", "{:>8.4f}"),
            ("Pc/Pp", "internal_pressure_ratio", "{:>10.5f}"),
            ("tau_c/mu", "tension_rim_over_mu", "{:>10.5f}"),
            ("theta_c deg", "contact_angle_deg", "{:>11.4f}"),
            ("L um", "length_um", "{:>8.4f}"),
        )
        out = []
        s = self.scene
        for name, res in self.variants.items():
            title = [f"variant {name} ({res.method}): A = {s.area:g} um^2, V = {s.volume:g} um^3, "
                     f"mu = {s.shear_modulus:g} mN/m, Rp = {s.pipette_radius:g} um, Dc = {s.contact_diameter:g} um"]
            out.append(_table([self._step_dict(st) for st in res.steps], columns, title, res.events))
        return "\n\n".join(out)


def suction_sweep(scene: Scene, suctions, variants=VARIANTS, method: str | None = None, *,
                  max_jump: float = 0.05, resolution: float = 1e-3, **options) -> SweepResult:
    """Tension at the rim against suction at the scene's fixed contact (seed Fig. 6).

    Parameters
    ----------
    scene : Scene
        Must have ``shear_modulus > 0`` (it defines P_bar = Pp Rp / mu), else SceneError.
    suctions : sequence of float
        Suctions in Pa (> 0). Each variant is followed by continuation from the largest suction
        (closest to the fluid limit, where shear solvers start best) downwards, starting at the
        primary equilibrium of the first suction that has one; if that is not the largest, the
        family is also followed back up (event "backward") over the suctions where a fresh solve
        found nothing. The steps are reported in the order given.
    variants : iterable of "full", "fluid", "pressureless"
        "full": shear and fixed volume (``method``, default the scene's, "fe" for "auto");
        "fluid": mu = 0 with fixed volume (method "cmc", exact); "pressureless": shear with
        Pc = 0 and free volume (``solver.variant = "pressureless"``, same method as "full").
    method : str, optional
        The shear method for "full" and "pressureless". If it is not installed (e.g. "fe" before
        femcapsule/fe.py exists) those variants' steps are ``"failed: ..."`` and no error is raised.

    Returns
    -------
    SweepResult
    """
    if scene.shear_modulus <= 0:
        raise SceneError("suction_sweep needs capsule.shear_modulus > 0 (P_bar = Pp Rp / mu)",
                         "capsule.shear_modulus")
    values = [float(v) for v in suctions]
    if not values or any(not (math.isfinite(v) and v > 0) for v in values):
        raise SceneError("suctions: positive, finite suctions in Pa are needed", "suctions")
    order = sorted(range(len(values)), key=lambda i: -values[i])
    shear_method = method or scene.solver.method
    if shear_method in ("auto", "cmc"):
        shear_method = "fe"
    results = {}
    for name in variants:
        if name not in VARIANTS:
            raise SceneError(f"variant {name!r}: allowed values are {', '.join(VARIANTS)}", "variants")
        if name == "fluid":
            base = scene.replace(shear_modulus=0.0, solver={"method": "cmc", "variant": "full"})
            chosen, opts = "cmc", {}
        else:
            base = scene.replace(solver={"method": "auto", "variant": name})
            chosen, opts = shear_method, options
        dc = [scene.contact_diameter] * len(values)
        if not method_available(chosen):
            why = (f"failed: method {chosen!r} is not available in this installation "
                   f"(femcapsule/{chosen}.py is missing)")
            steps = [Step(scene.contact_diameter, v, why) for v in values]
            results[name] = SequenceResult(base, chosen, steps, [{"type": "unavailable", "step": 0,
                                           "contact_diameter_um": scene.contact_diameter, "suction_Pa": values[0],
                                           "message": why.partition(": ")[2]}])
            continue
        follower = _Follower(_Path(base, dc, [values[i] for i in order]), chosen, opts,
                             max_jump=max_jump, resolution=resolution)
        followed = follower.run(backward=True)
        steps = [None] * len(values)
        for j, i in enumerate(order):
            steps[i] = followed[j]
        index_of = {j: i for j, i in enumerate(order)}
        events = [dict(e, step=index_of.get(e["step"], e["step"])) for e in follower.events]
        results[name] = SequenceResult(base, chosen, steps, events)
    return SweepResult(scene=scene, suctions=values, variants=results)


# ==== experiments: reading the CSV ==========================================================
# quantity -> (column prefix, canonical unit, dimension check unit, description)
EXPERIMENT_COLUMNS = {
    "suction": ("suction", "Pa", "suction pressure Pp"),
    "contact_diameter": ("contact_diameter", "um", "contact diameter Dc"),
    "length": ("length", "um", "end-to-end length L"),
}


def unit_from_suffix(suffix: str) -> str:
    """A column-name unit suffix as pint text: ``dyn_per_cm2`` -> ``dyn/cm^2``, ``kPa`` -> ``kPa``.

    ``_per_`` separates numerator and denominator, ``_`` multiplies, and trailing digits on a unit
    are a power (``cm2`` -> ``cm^2``).
    """
    def power(piece):
        return "*".join(re.sub(r"^([A-Za-z]+?)(\d+)$", r"\1^\2", p) for p in piece.split("_") if p)

    parts = [power(p) for p in suffix.split("_per_")]
    if len(parts) == 1:
        return parts[0]
    return parts[0] + "/" + "/".join(f"({p})" if "*" in p else p for p in parts[1:])


def _column_factor(name: str, header: str, suffix: str, canonical: str, where: str) -> float:
    """Factor converting values in the unit of ``suffix`` to ``canonical`` (SceneError if not)."""
    from .scene import _units

    text = unit_from_suffix(suffix)
    ureg = _units()
    try:
        q = ureg.Quantity(1.0, text)
    except Exception:
        raise SceneError(f"{where}, column {header}: unknown unit {suffix!r} (read as {text!r}); write e.g. "
                         f"{name}_{'Pa' if canonical == 'Pa' else 'um'}", header) from None
    try:
        return float(q.to(canonical).magnitude)
    except Exception:
        raise SceneError(f"{where}, column {header}: unit {text!r} is not a {EXPERIMENT_COLUMNS[name][2]} "
                         f"(expected units convertible to {canonical})", header) from None


@dataclass
class Experiment:
    """A detachment experiment read from CSV: one row per suction step.

    ``suction`` (Pa), ``contact_diameter`` (um), ``length`` (um) are float arrays (n,);
    ``header`` and ``rows`` are the original columns and cells (kept for the results CSV);
    ``lines`` the file line of each row (1-based); ``columns`` maps quantity -> header name;
    ``comments`` the ``#`` lines.
    """

    path: str
    header: list
    rows: list
    lines: list
    suction: np.ndarray
    contact_diameter: np.ndarray
    length: np.ndarray
    columns: dict
    comments: list = field(default_factory=list)

    def __len__(self):
        return len(self.rows)


def read_experiment(csv_path) -> Experiment:
    """Read an experiment CSV.

    Columns (any order, more columns allowed and kept): ``suction_<unit>`` (a pressure:
    ``suction_Pa``, ``suction_dyn_per_cm2``, ``suction_kPa``, ``suction_cmH2O``...),
    ``contact_diameter_<unit>`` and ``length_<unit>`` (lengths, normally ``_um``). Lines starting
    with ``#`` and blank lines are ignored. Every value must be a finite positive number.

    Raises SceneError, one line naming the file, the line and row and the column, for: a missing
    or unreadable file, no header, a required column missing or without a unit, a unit pint does
    not know or of the wrong dimension, a row with the wrong number of fields, an empty cell, text
    that is not a number, a non-finite, zero or negative value, no data rows.
    """
    path = Path(csv_path)
    name = path.name
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise SceneError(f"experiment file {str(path)!r} does not exist", "experiment") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneError(f"cannot read experiment file {str(path)!r}: {exc}", "experiment") from None
    comments, content = [], []
    for lineno, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped:
            continue
        if stripped.startswith("#"):
            comments.append(stripped[1:].strip())
            continue
        content.append((lineno, line))
    if not content:
        raise SceneError(f"{name}: the file is empty (expected a header line with suction_<unit>, "
                         "contact_diameter_um, length_um and one row per step)", "experiment")
    records = list(csv.reader([line for _, line in content]))
    header_line, header = content[0][0], [h.strip() for h in records[0]]
    where_header = f"{name}: line {header_line} (header)"
    columns, factors = {}, {}
    for quantity, (prefix, canonical, what) in EXPERIMENT_COLUMNS.items():
        found = []
        for h in header:
            low = h.lower()
            if low == prefix:
                raise SceneError(f"{where_header}, column {h}: no unit in the column name; name it "
                                 f"{prefix}_<unit>, e.g. {prefix}_{'Pa' if canonical == 'Pa' else 'um'}", h)
            if low.startswith(prefix + "_"):
                found.append(h)
        if not found:
            raise SceneError(f"{where_header}: missing column {prefix}_<unit> ({what}, e.g. "
                             f"{prefix}_{'Pa' if canonical == 'Pa' else 'um'}); found columns: "
                             f"{', '.join(header) or '(none)'}", prefix)
        if len(found) > 1:
            raise SceneError(f"{where_header}: more than one {what} column: {', '.join(found)}", prefix)
        h = found[0]
        columns[quantity] = h
        factors[quantity] = _column_factor(quantity, h, h[len(prefix) + 1:], canonical, where_header)
    index = {q: header.index(h) for q, h in columns.items()}
    rows, lines = [], []
    values = {q: [] for q in EXPERIMENT_COLUMNS}
    for row_number, ((lineno, _), record) in enumerate(zip(content[1:], records[1:]), start=1):
        where = f"{name}: line {lineno} (row {row_number})"
        cells = [c.strip() for c in record]
        if len(cells) != len(header):
            raise SceneError(f"{where}: {len(cells)} fields, the header has {len(header)}", "experiment")
        for quantity, col in index.items():
            cell, h = cells[col], header[col]
            if not cell:
                raise SceneError(f"{where}, column {h}: empty cell", h)
            try:
                value = float(cell)
            except ValueError:
                raise SceneError(f"{where}, column {h}: {cell!r} is not a number", h) from None
            if not math.isfinite(value):
                raise SceneError(f"{where}, column {h}: {cell!r} must be a finite number", h)
            if value <= 0:
                raise SceneError(f"{where}, column {h}: {cell} must be positive "
                                 f"({EXPERIMENT_COLUMNS[quantity][2]})", h)
            values[quantity].append(value * factors[quantity])
        rows.append(cells)
        lines.append(lineno)
    if not rows:
        raise SceneError(f"{name}: no data rows after the header (line {header_line})", "experiment")
    return Experiment(
        path=str(path), header=header, rows=rows, lines=lines,
        suction=np.array(values["suction"]), contact_diameter=np.array(values["contact_diameter"]),
        length=np.array(values["length"]), columns=columns, comments=comments,
    )


# ==== fitting A and V ========================================================================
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
        return _table(self.step_dicts(), columns, title, [])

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
        written += [plot_fit_length(self, d / f"{stem}_length.png"), plot_fit_fracture(self, d / f"{stem}_fracture.png")]
        self.written = written
        return written


def _new_figure(size=(6.0, 4.2)):
    """A matplotlib Figure on the Agg canvas (no pyplot: the user's backend is left alone)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=120)
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig, path) -> Path:
    """Save a Figure as PNG atomically (femcapsule.outputs.atomic_path)."""
    from .outputs import atomic_path

    path = Path(path)
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png")
    return path


def fit_curve(fit: FitResult, points: int = 60) -> SequenceResult:
    """The fitted family on a fine grid of contacts over the measured range (largest first)."""
    dc = fit.experiment.contact_diameter
    ok = [s.contact_diameter for s in fit.steps if not s.status.startswith("excluded")]
    hi, lo = (max(ok), min(ok)) if ok else (dc.max(), dc.min())
    grid = np.linspace(hi, lo, points) if hi > lo else np.array([hi])
    return sequence(fit.scene, grid, fit.method, suctions=np.interp(grid, dc[np.argsort(dc)],
                    fit.experiment.suction[np.argsort(dc)]))


def plot_fit_length(fit: FitResult, path) -> Path:
    """L against Dc: measured rows (flagged rows marked) and the fitted family."""
    fig = _new_figure()
    ax = fig.add_subplot(111)
    curve = fit_curve(fit)
    xs = [s.contact_diameter for s in curve.steps if s.ok]
    ys = [s.equilibrium.length * fit.scene.pipette_radius for s in curve.steps if s.ok]
    ax.plot(xs, ys, "-", color="C0",
            label=f"fit: A = {fit.area:.1f} um$^2$, V = {fit.volume:.1f} um$^3$ ({fit.method})")
    ok = np.array([s.ok for s in fit.steps])
    dc, length = fit.experiment.contact_diameter, fit.experiment.length
    ax.plot(dc[ok], length[ok], "o", color="k", label="measured")
    if (~ok).any():
        ax.plot(dc[~ok], length[~ok], "x", color="C3", label="measured, not analysable")
    for e in curve.events:
        if e["type"] == "end":
            ax.axvline(e["contact_diameter_um"], color="0.6", ls=":", lw=1)
            ax.annotate(e["kind"].replace("_", " "), (e["contact_diameter_um"], ax.get_ylim()[0]),
                        rotation=90, va="bottom", ha="right", fontsize=7, color="0.4")
    ax.set_xlabel("contact diameter Dc (um)")
    ax.set_ylabel("end-to-end length L (um)")
    ax.invert_xaxis()
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_fit_fracture(fit: FitResult, path) -> Path:
    """Fracture energy against Dc for the analysable rows (open symbols: validity warning)."""
    fig = _new_figure()
    ax = fig.add_subplot(111)
    for s in fit.steps:
        if not s.ok:
            continue
        d = s.equilibrium.to_dict()
        marker = "o" if not d["warnings"] else "s"
        ax.plot(s.contact_diameter, d["fracture_energy_mJ_per_m2"], marker, color="C1",
                mfc="C1" if not d["warnings"] else "none")
    bad = [s for s in fit.steps if not s.ok]
    title = "fracture energy (Young-Dupre)"
    if bad:
        title += f"; {len(bad)} row(s) without equilibrium"
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("contact diameter Dc (um)")
    ax.set_ylabel("fracture energy w_f (mJ/m$^2$)")
    ax.invert_xaxis()
    fig.tight_layout()
    return save_figure(fig, path)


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
        """(steps, events, end_points): the family at (A, V) along the rows (largest contact first)."""
        try:
            scene = self.base.replace(area=float(area), volume=float(volume))
        except SceneError:
            return None
        follower = _Follower(_Path(scene, self.dc, self.pp), self.method, self.options,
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


def fit_experiment(csv_path, *, pipette_radius, sphere_diameter, shear_modulus=0.0, method: str | None = None,
                   reference: str = "sphere", out=None, area_bounds=None, reduced_volume_bounds=(0.55, 0.995),
                   grid=(9, 4), starts: int = 3, max_evaluations: int = 60, start=None,
                   bending_modulus: float = 1e-19, **options) -> FitResult:
    """Estimate the capsule's area A and volume V from measured L(Dc), then analyse every step.

    Parameters
    ----------
    csv_path : path
        Experiment CSV (see :func:`read_experiment`).
    pipette_radius, sphere_diameter : float or str
        Rp and Dp: a number in um or a string with units ("2.5 um").
    shear_modulus : float or str
        mu in mN/m (0: fluid membrane, the default). With mu > 0 the full model is fitted.
    method : str, optional
        Solver for the model (default "cmc" for mu = 0, "fe" otherwise; "shooting" also works).
    reference : "sphere" or "biconcave"
        Stress-free shape (matters only with shear).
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
        (the seed's fully pressurized limit) starts a final least-squares run of the full model.
    starts : int
        Number of grid starts refined at most.
    max_evaluations : int
        Objective evaluations per least-squares run (each is one continuation over the rows).
    start : (float, float), optional
        (A, V) in um^2, um^3 to start the least squares from instead of the grid search (a prior
        estimate); with mu > 0 the fluid stage is then skipped too.
    **options
        Passed to the method (e.g. ``elements`` for "fe").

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

    rp = parse_quantity(pipette_radius, "um", "pipette_radius")
    dp = parse_quantity(sphere_diameter, "um", "sphere_diameter")
    mu = parse_quantity(shear_modulus, "mN/m", "shear_modulus")
    if out is not None:
        from .outputs import ensure_output_dir

        ensure_output_dir(out)
    exp = read_experiment(csv_path)
    chosen = method or ("cmc" if mu == 0 else "fe")
    if chosen == "cmc" and mu > 0:
        raise SceneError("method \"cmc\" is the fluid model and needs shear_modulus = 0", "method")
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
    base = Scene(area=a_guess, volume=0.8 * sphere_volume_for_area(a_guess), shear_modulus=mu,
                 pipette_radius=rp, suction=float(exp.suction[order[0]]), sphere_diameter=dp,
                 contact_diameter=float(exp.contact_diameter[order[0]]), reference=reference,
                 bending_modulus=bending_modulus, solver=SolverSettings(method="auto"))
    fluid_base = base.replace(shear_modulus=0.0)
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
        full = _Objective(base, rows_dc, rows_pp, rows_l, chosen, options, resolution=1e-3)
        x_full, cost = refine(full, x_best)
        runs.append({"start_area_um2": float(x_best[0]), "start_volume_um3": float(x_best[1]),
                     "area_um2": float(x_full[0]), "volume_um3": float(x_full[1]), "cost": cost, "model": "full"})
        x_best, objective = x_full, full
    se_a, se_v, corr, rms = _se_and_correlation(objective, x_best, x_best)

    # -- analysis of every row at the optimum --
    scene = (base if mu > 0 else fluid_base).replace(area=float(x_best[0]), volume=float(x_best[1]))
    followed = objective.follow(*x_best)
    steps_sorted, events = followed[0], followed[1]
    steps = [None] * len(exp)
    for j, i in enumerate(order):
        steps[i] = steps_sorted[j]
    for i in range(len(exp)):
        if steps[i] is None:
            dc = float(exp.contact_diameter[i])
            why = (f"contact diameter {dc:g} um is not smaller than the pipette diameter 2 Rp = {2 * rp:g} um"
                   if dc >= 2 * rp else f"contact diameter {dc:g} um exceeds the sphere diameter {dp:g} um")
            steps[i] = Step(dc, float(exp.suction[i]), f"excluded: {why}")
    events = [dict(e, step=order[e["step"]] if 0 <= e["step"] < len(order) else e["step"]) for e in events]
    result = FitResult(
        experiment=exp, scene=scene, method=chosen if mu > 0 else "cmc", area=float(x_best[0]),
        volume=float(x_best[1]), area_se=se_a, volume_se=se_v, correlation=corr, steps=steps,
        rms_residual=rms, fitted_rows=sum(s.ok for s in steps), starts=runs, events=events,
    )
    if out is not None:
        result.write(out)
    return result
