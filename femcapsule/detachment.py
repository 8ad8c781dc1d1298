"""A detachment sequence with shear (and bending), followed by pseudo-arclength continuation in the contact.

:func:`femcapsule.sequences.sequence` with the FE method and one suction for every step follows
the family here instead of scene by scene: the family of the first step's primary equilibrium
(the stable equilibrium of lowest energy; ``solve`` with its wider search) is continued in the
contact diameter through the requested values (:func:`femcapsule.fe.paths.follow`; every value's
equilibrium solved on the family at that exact value and refined to the FE accuracy). Where the
family folds or ends before a requested contact, that is an event -- never "did not converge":

* a fold: "fold at Dc = 4.2166 um: the family turns back; at smaller contacts this cell has no
  equilibrium on it, so the detachment jumps";
* an end (the seal lost, the tension vanishing or diverging, the neck closing), named by
  :mod:`femcapsule.families`.

With bending (``capsule.bending_modulus`` > 0) the family is that of the bending FE system
(:mod:`femcapsule.fe.bending_paths`), from ``solve``'s bending equilibrium at the first step.

With ``after_end="restart"`` the next requested contact that has an equilibrium (``solve`` there,
with its wider search) starts the next family.
"""

from __future__ import annotations

from . import families
from .errors import OK, FemcapsuleError, outcome_of
from .follow import ENDED, Step
from .parameters import parameter, scene_at

DIRECTIONS = {True: "smaller", False: "larger"}


def _end_message(kind: str, value: float, shrinking: bool) -> str:
    if kind == families.FOLD:
        return (f"fold at Dc = {value:.6g} um: the family turns back; at {DIRECTIONS[shrinking]} contacts this cell "
                f"has no equilibrium on it, so the detachment jumps")
    meaning = families.MEANING.get(kind, kind.replace("_", " "))
    return f"{kind.replace('_', ' ')} at Dc = {value:.6g} um: {meaning}; the family ends there"


def follow_sequence(scene, diameters, *, after_end: str = "stop", options=None, progress=None):
    """(steps, events) of the sequence over ``diameters`` (um, monotone) at the scene's suction,
    FE with shear: see the module docstring. ``options`` are FE options (elements, ...)."""
    from .fe import bending_paths, paths
    from .solve import solve

    if scene.bending_modulus > 0:
        # with bending: the bending FE family (fe/bending_paths.py), its mesh re-graded along it
        paths = bending_paths

    options = dict(options or {})
    param = parameter("contact.diameter")
    n = len(diameters)
    steps: list = [None] * n
    events: list = []
    family, k, pp = -1, 0, scene.suction
    pending_end = ""
    lo, hi = min(diameters), max(diameters)
    while k < n:
        dc = diameters[k]
        at = scene_at(scene, param, dc)
        try:
            result = solve(at, method="fe", analyse=True, **options)
        except FemcapsuleError as exc:
            # after an end, every step until the next family says the same: the end, and that the
            # search found nothing here (its details are in the JSON of each step: "search")
            status = (f"{ENDED}: {pending_end}; no equilibrium here on any family (solve's search)" if pending_end
                      else f"{outcome_of(exc)}: {exc}")
            steps[k] = Step(dc, pp, status, None, family if pending_end else None)
            steps[k].search = str(exc)
            k += 1
            continue
        family += 1
        start = result.primary
        events.append({"type": "start" if family == 0 else "restart", "step": k, "contact_diameter_um": dc,
                       "suction_Pa": pp, "branch": start.info.get("branch"),
                       "message": f"family {family} starts at the primary equilibrium ({result.primary_rule}; "
                                  f"{len(result.solutions)} found here; {start.info.path})"})
        steps[k] = Step(dc, pp, OK, start, family)
        pending_end = ""
        if k == n - 1:
            break
        shrinking = diameters[k + 1] < dc
        try:
            fam = paths.follow(at, param, start, (lo, hi), direction=-1.0 if shrinking else 1.0,
                               targets=diameters[k + 1:], progress=progress)
        except (FemcapsuleError, ValueError, ArithmeticError) as exc:
            fam, stop_s = None, 0.0
            end_kind, end_value = families.SOLVER_FAILED, dc
            end_text = f"the family could not be followed from Dc = {dc:.6g} um: {exc}"
        else:
            folds = [e for e in fam.events if e.kind == families.FOLD]
            end = folds[0] if folds else fam.ends[0]
            stop_s = end.point.s
            end_kind, end_value = end.kind, float(end.point.lam)
            end_text = _end_message(end_kind, end_value, shrinking) if end.kind not in ("stalled", "range_end") else (
                f"the continuation of the family stalled at Dc = {end_value:.6g} um")
        hits = {}
        if fam is not None:
            for point in fam.outputs:
                if point.s <= stop_s and round(point.lam, 12) not in hits:
                    hits[round(point.lam, 12)] = point
        j = k + 1
        while j < n and round(diameters[j], 12) in hits:
            point = hits[round(diameters[j], 12)]
            try:
                eq = paths.polish(fam.path, point)
            except FemcapsuleError:
                eq = fam.path.equilibrium(point)
            eq.info.path = f"family {family} followed in the contact diameter by pseudo-arclength"
            steps[j] = Step(diameters[j], pp, OK, eq, family)
            j += 1
        if j == n:
            break
        kind = end_kind if end_kind != "range_end" else families.SOLVER_FAILED
        events.append({"type": "end", "kind": kind, "step": j, "contact_diameter_um": end_value, "suction_Pa": pp,
                       "message": end_text})
        pending_end = end_text
        if after_end == "stop":
            for i in range(j, n):
                steps[i] = Step(diameters[i], pp, f"{ENDED}: {end_text}", None, family)
            break
        k = j
    return steps, events


def monotone(values) -> bool:
    """True when the values strictly decrease or strictly increase."""
    diffs = [b - a for a, b in zip(values[:-1], values[1:])]
    return all(d < 0 for d in diffs) or all(d > 0 for d in diffs)
