"""Following one equilibrium family along a path of scenes (contact diameter and/or suction).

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
equilibrium by :func:`femcapsule.families.classify_end` (one rule for every method):

* ``cannot seal``: the cylinder length Lcyl reaches 0 (the capsule leaves the pipette wall);
* ``pipette tension vanishes``: P_c reaches -1 (Pc -> -Pp, the hard end of the model);
* ``fold``: the family turns back (it merges with another equilibrium; the other one continues
  towards larger contacts);
* ``solver failed``: the solver did not converge at any sub-step (methods with Newton solves).

Methods that can start from an equilibrium (``REGISTRY[name].takes_start`` in
:mod:`femcapsule.solve`: "fe" from the Equilibrium, "shooting" from its unknowns) are started
from the previous accepted equilibrium, so they follow the family themselves; the same
acceptance test still guards against jumps.

Step status strings (``Step.status``) use the outcomes of :mod:`femcapsule.errors` where they
mean the same, and two words of their own:

* ``"ok"``: an equilibrium of the family;
* ``"infeasible: <why>"``: no equilibrium here and no family started yet (InfeasibleGeometry);
* ``"not_converged: <why>"``, ``"invalid: <why>"``: the method could not be run here (the
  outcome of the exception, :func:`femcapsule.errors.outcome_of`; ``invalid`` also for a method
  not installed);
* ``"ended: <why>"``: the family followed so far ended before this step;
* ``"excluded: <why>"`` (fits only): the row is outside the model's geometric range.

``Step.reason`` is the text after the colon.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import families
from .errors import INFEASIBLE, OK, InfeasibleGeometry, NotConverged, SceneError, outcome_of
from .result import Equilibrium
from .scene import Scene
from .solve import solve

__all__ = ["ENDED", "EXCLUDED", "ENDS_REACH", "Follower", "ScenePath", "Step"]

# the sequence-specific statuses (the others are the outcomes of femcapsule.errors)
ENDED = "ended"  # the family followed so far ended before this step
EXCLUDED = "excluded"  # fits: the row is outside the model's geometric range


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
    search: str | None = None      # what solve's search said at a step without an equilibrium

    @property
    def ok(self) -> bool:
        return self.status == OK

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
        if self.search is not None:
            d["search"] = self.search
        if self.equilibrium is not None:
            d.update(self.equilibrium.to_dict())
        return d


def _state(eq: Equilibrium) -> np.ndarray:
    return np.array([eq.internal_pressure_ratio, eq.length])


def _distance(state, predicted) -> float:
    """The continuation distance max(|dP_c| / (1 + |P_c|), |dL| / Rp)."""
    dp = abs(state[0] - predicted[0]) / (1.0 + abs(predicted[0]))
    return max(dp, abs(state[1] - predicted[1]))


class ScenePath:
    """A piecewise-linear path through (contact diameter in um, suction in Pa) points of one base
    scene; the path parameter t runs over [0, n - 1] and integer t are the requested points."""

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


def annotate_steps(steps, enabled: bool = True) -> list:
    """Give the equilibrium of every ok step its energy, energy release rate and stability
    (:func:`femcapsule.energy.annotate`; once per equilibrium); returns ``steps``. ``enabled``
    False (a scene's ``[solver] stability = false``) leaves them as they are."""
    from .energy import annotate

    for step in steps if enabled else ():
        if step.ok and step.equilibrium.stability is None:
            annotate(step.equilibrium)
    return steps


class Follower:
    """Follows equilibrium families along a ScenePath (see the module docstring).

    ``events`` collects the start, branch switch, end, restart and backward events (dicts with
    ``type``, ``step``, ``contact_diameter_um``, ``suction_Pa`` and ``message``);
    ``end_equilibria`` the (end event, last accepted Equilibrium) of every end located;
    ``solves`` counts the solver calls.
    """

    def __init__(self, path: ScenePath, method: str, options: dict, *, max_jump: float = 0.05,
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
    def _candidates(self, t: float, previous: Equilibrium | None, analyse: bool = False):
        """The equilibria at path point t (from ``previous`` for methods that take a start). Only
        the start of a family is analysed (energy, stability: the primary is the stable equilibrium
        of lowest energy), and only where there are several to choose from; the continuation's
        candidates are only compared (annotate_steps analyses the accepted steps afterwards)."""
        scene = self.path.scene(t)
        self.solves += 1
        solutions = solve(scene, method=self.method, start=previous, analyse=False, **self.options).solutions
        if analyse and len(solutions) > 1:  # the analysis only decides between several (it costs 10-50 ms each)
            from .energy import annotate
            from .result import order_solutions

            for eq in solutions:
                annotate(eq)
            solutions = order_solutions(solutions)
        return solutions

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
        """One Step per point of the path, in path order (none dropped; statuses as in the module
        docstring). The first family starts at the primary equilibrium of the first point that
        has one; ``backward=True`` then also follows it back over the points before it."""
        path = self.path
        steps: list[Step] = []
        points: list = []
        phase, end_message, family = "search", "", -1
        for k in range(path.n):
            dc, pp = path.values(k)
            if phase == "follow":
                ok, end = self.advance(points, float(k), k)
                if ok:
                    steps.append(Step(dc, pp, OK, points[-1][1], family))
                    continue
                self.events.append(end)
                end_message = end["message"]
                phase = "search" if self.after_end == "restart" else "ended"
                if phase == "ended":
                    steps.append(Step(dc, pp, f"{ENDED}: {end_message}", None, family))
                    continue
            if phase == "ended":
                steps.append(Step(dc, pp, f"{ENDED}: {end_message}", None, family))
                continue
            # search: start a family at the primary equilibrium here
            try:
                candidates = self._candidates(float(k), None, analyse=True)
            except InfeasibleGeometry as exc:
                status = f"{ENDED}: {end_message}; {exc}" if end_message else f"{INFEASIBLE}: {exc}"
                steps.append(Step(dc, pp, status, None, family if end_message else None))
                continue
            except NotConverged as exc:
                steps.append(Step(dc, pp, f"{outcome_of(exc)}: {exc}", None, None))
                continue
            family += 1
            points = [(float(k), candidates[0])]
            self.events.append({
                "type": "start" if family == 0 else "restart", "step": k, **self._event_point(k),
                "branch": candidates[0].info.get("branch"),
                "message": f"family {family} starts at the primary equilibrium ({len(candidates)} found here)",
            })
            steps.append(Step(dc, pp, OK, candidates[0], family))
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
            steps[k] = Step(dc, pp, OK, points[-1][1], family)
            if k == first - 1:
                self.events.append({"type": "backward", "step": k, **self._event_point(k),
                                    "message": f"family {family} followed back from step {first}"})

