"""How a family of equilibria ends: one rule and one wording for every method.

A *family* is a continuous curve of equilibria followed in one parameter (the shear modulus from
the fluid solution, the volume, the contact diameter, the suction ...). Where a continuation
cannot go on, the physics of the model (docs/model.md) says why, and every method -- the FE
continuation, the shooting and collocation solvers, the sequences of :mod:`femcapsule.follow` --
asks :func:`classify_end` and reports the same :class:`FamilyEnd`:

``cannot_seal``
    the cylinder on the pipette wall shrinks to zero length (Lcyl = 0): beyond, the capsule
    does not seal in the pipette and the model has no equilibrium;
``pipette_tension_vanishes``
    Pc -> -Pp: the meridional tension in the pipette, (Pc + Pp) Rp / 2, vanishes -- the hard
    end of the model;
``neck_closing``
    the free meridian pinches (its smallest radius falls to zero along the family): beyond, the
    capsule would split;
``fold``
    the family turns back in the parameter (a turning point; it continues as another equilibrium
    towards where it came from);
``solver_failed``
    a numerical failure with no physical reason found (never reported as "no equilibrium").

Rules (``points`` are the equilibria found along the path, in path order, as (value, P_c, Lcyl);
``stalled_at`` the value the path could not reach):

1. Lcyl changes sign from >= 0 to < 0 between two points: ``cannot_seal`` at the value
   interpolated linearly to Lcyl = 0;
2. a point with P_c <= -1: ``pipette_tension_vanishes``;
3. P_c falls along the path and the end of the tension, extrapolated from the last two points,
   lies before the target, with either P_c + 1 < ``TENSION_END`` or (stalled) the end before
   ``stalled_at``: ``pipette_tension_vanishes``. P_c + 1 falls to 0 tangentially, like
   (mu_end - mu)**2 on the red cell, so sqrt(P_c + 1) is extrapolated linearly;
4. (stalled) Lcyl below ``SEAL_NEAR`` (units of Rp), or falling and extrapolated linearly to 0
   before ``stalled_at``: ``cannot_seal``;
5. otherwise no physical reason: None (the caller reports a fold or a numerical failure).

Equal values or pressures on a path (a repeated point) never divide by zero: such pairs give no
slope and no extrapolation.

A pseudo-arclength continuation (:mod:`femcapsule.arclength`) *locates* these ends as events
(Lcyl = 0, P_c + 1 = TENSION_FLOOR, the neck closing, by the secant method along the arc length);
:func:`from_event` gives the FamilyEnd of such an event in the same words. ``pressure_zero``
(P_c = 0, where shapes start to be flagged as buckling) is an event that does not end a family.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .errors import InfeasibleGeometry

CANNOT_SEAL = "cannot_seal"
TENSION_VANISHES = "pipette_tension_vanishes"
FOLD = "fold"
SOLVER_FAILED = "solver_failed"
NECK_CLOSING = "neck_closing"            # the free region's neck pinches (its smallest radius -> 0)
TENSION_DIVERGES = "tension_diverges"    # Pc/Pp -> infinity: the free region tends to a sphere of radius Rp
KINDS = (CANNOT_SEAL, TENSION_VANISHES, FOLD, SOLVER_FAILED, NECK_CLOSING, TENSION_DIVERGES)
# events a family passes through without ending (docs/model.md: validity, not existence)
PRESSURE_ZERO = "pressure_zero"          # Pc = 0: below, the membrane would buckle (flagged unphysical)
WALL_CROSSING = "wall_crossing"          # the free membrane starts to cross the pipette wall
# P_c beyond this on a family: the tension has diverged for all practical purposes (the free region
# is then a sphere of radius Rp to ~1e-3, and the tension Pp Rp (P_c + 1) / 2 is beyond the lysis
# tension of a red cell, ~10 mN/m, at any experimental suction)
TENSION_CEILING = 1e3
# what each kind means, in the words every message uses
MEANING = {
    CANNOT_SEAL: "the capsule cannot seal in the pipette (the cylinder on the wall shrinks to zero length)",
    TENSION_VANISHES: "the tension in the pipette vanishes (Pc/Pp -> -1)",
    FOLD: "the family turns back",
    SOLVER_FAILED: "the solver did not converge",
    NECK_CLOSING: "the neck of the free region closes",
    TENSION_DIVERGES: "the tension grows without bound (Pc/Pp -> infinity)",
    PRESSURE_ZERO: "the internal pressure crosses zero (below it the membrane would buckle)",
    WALL_CROSSING: "the free membrane starts to cross the pipette wall",
}

# P_c + 1 below this (Pc/Pp < -0.75) and falling on a path that cannot go on: the tension in the
# pipette is vanishing (single shooting gets ill-conditioned there as the cap's tension vanishes,
# cond 9e4 at P_c + 1 = 0.09 on the red cell; shooting.solve goes on by multiple shooting from it,
# femcapsule.multishoot)
TENSION_END = 0.25
# P_c + 1 at or below this on a converged equilibrium: the tension has vanished for all practical
# purposes. It is also where FE and bvp *locate* that end (the crossing of P_c + 1 = TENSION_FLOOR,
# transversal although P_c + 1 ~ c (mu* - mu)^2 touches 0 tangentially: red cell mu = 3.0337685;
# beyond, the FE solutions with P_c + 1 < 1e-5 are mesh-limited, the cap's tension vanishing)
TENSION_FLOOR = 1e-3
# Lcyl / Rp below this on a path that stalled: the sealed family ends there
SEAL_NEAR = 1e-2


@dataclass(frozen=True)
class Parameter:
    """How to print the value of a continued parameter: physical value first, the path's
    dimensionless value in brackets (``scale`` converts it to ``unit``; a path in a physical
    quantity has scale 1 and no brackets)."""

    name: str                 # dimensionless symbol on the path, e.g. "mu", "V"
    label: str = ""           # physical name, e.g. "shear modulus"
    unit: str = ""
    scale: float = 1.0

    def show(self, value: float, approximate: bool = True) -> str:
        sign = "~ " if approximate else "= "
        if not self.label:
            return f"{self.name} {sign}{value * self.scale:.4g}{self.unit}"
        shown = f"{self.label} {sign}{value * self.scale:.4g}{self.unit}"
        return shown if self.scale == 1.0 else f"{shown} ({self.name} = {value:.4g})"


MU = Parameter("mu")


def shear_modulus(problem) -> Parameter:
    """The shear modulus of ``problem`` as the continued parameter: mN/m, with mu in brackets."""
    return Parameter("mu", "shear modulus", " mN/m", problem.tension_scale_mN_per_m)


@dataclass(frozen=True)
class FamilyEnd:
    """Where and why a family ends: ``kind`` (one of KINDS), ``at`` the parameter value (the path's
    dimensionless value; None when not located) and the one-line ``message``."""

    kind: str
    at: float | None
    message: str

    def error(self) -> InfeasibleGeometry:
        """The InfeasibleGeometry this end means (for a physical end)."""
        exc = InfeasibleGeometry(self.message)
        exc.family_end = self
        return exc


def _before(parameter: Parameter, target: float | None) -> str:
    return "" if target is None else f" before the target {parameter.show(target, False)}"


def cannot_seal(at: float | None, parameter: Parameter, target: float | None, detail: str = "") -> FamilyEnd:
    """The ``cannot_seal`` end near ``at`` (before ``target``, if given)."""
    where = f" near {parameter.show(at)}" if at is not None else ""
    return FamilyEnd(CANNOT_SEAL, at, (
        f"no equilibrium: the capsule cannot seal in the pipette: following the family, the cylinder on the "
        f"pipette wall shrinks to zero length{where}{detail}{_before(parameter, target)}"))


def tension_vanishes(at: float | None, parameter: Parameter, target: float | None, detail: str = "") -> FamilyEnd:
    """The ``pipette_tension_vanishes`` end near ``at`` (before ``target``, if given)."""
    where = f" at {parameter.show(at)}" if at is not None else ""
    return FamilyEnd(TENSION_VANISHES, at, (
        f"no equilibrium: the tension in the pipette vanishes (Pc/Pp -> -1){where}{detail}"
        f"{_before(parameter, target)}: the family ends there"))


def neck_closes(at: float | None, parameter: Parameter, target: float | None, detail: str = "") -> FamilyEnd:
    """The ``neck_closing`` end near ``at`` (before ``target``, if given)."""
    where = f" near {parameter.show(at)}" if at is not None else ""
    return FamilyEnd(NECK_CLOSING, at, (
        f"no equilibrium: the neck of the free membrane closes{where}{detail}{_before(parameter, target)}: "
        f"the family ends there"))


def tension_diverges(at: float | None, parameter: Parameter, target: float | None, detail: str = "") -> FamilyEnd:
    """The ``tension_diverges`` end near ``at`` (before ``target``, if given)."""
    where = f" near {parameter.show(at)}" if at is not None else ""
    return FamilyEnd(TENSION_DIVERGES, at, (
        f"no equilibrium: {MEANING[TENSION_DIVERGES]}{where}{detail}{_before(parameter, target)}: "
        f"the family ends there"))


def from_event(kind: str, at: float, parameter: Parameter, target: float | None = None,
               detail: str = "") -> FamilyEnd:
    """The FamilyEnd of a continuation's terminal event ``kind`` (one of cannot_seal,
    pipette_tension_vanishes, neck_closing, tension_diverges, fold) located at ``at``; ValueError
    for other kinds."""
    if kind == CANNOT_SEAL:
        return cannot_seal(at, parameter, target, detail)
    if kind == TENSION_VANISHES:
        return tension_vanishes(at, parameter, target, detail)
    if kind == NECK_CLOSING:
        return neck_closes(at, parameter, target, detail)
    if kind == TENSION_DIVERGES:
        return tension_diverges(at, parameter, target, detail)
    if kind == FOLD:
        shown = "" if target is None else f", before the target {parameter.show(target, False)}"
        return fold(at, parameter, f"{detail}{shown}")
    raise ValueError(f"{kind!r} is not a family end")


def fold(at: float | None, parameter: Parameter, detail: str = "") -> FamilyEnd:
    """The ``fold`` end: the family turns back at ``at``."""
    where = f" at {parameter.show(at)}" if at is not None else ""
    return FamilyEnd(FOLD, at, f"fold: the family turns back{where}{detail}; no continuous equilibrium beyond")


def combined_error(ends) -> InfeasibleGeometry:
    """One InfeasibleGeometry for the ends of several families (messages joined by "; ");
    ``family_end`` is the first, ``family_ends`` all of them."""
    ends = list(ends)
    exc = InfeasibleGeometry("; ".join(e.message for e in ends))
    exc.family_end, exc.family_ends = ends[0], ends
    return exc


def labelled(end: FamilyEnd, label: str) -> FamilyEnd:
    """``end`` with `` [label]`` appended to its message (e.g. which fluid start the family came from)."""
    return FamilyEnd(end.kind, end.at, f"{end.message} [{label}]")


def check_sealed(problem, p_c: float, lcyl: float) -> None:
    """Raise the InfeasibleGeometry of a *converged* state outside the model: Lcyl < 0 (beyond
    round-off, as :attr:`femcapsule.result.Equilibrium.cylinder_length` reads it) or
    P_c + 1 <= TENSION_FLOOR. ``problem``: the dimensionless Problem; ``lcyl`` in units of Rp."""
    rp = problem.pipette_radius_um
    if lcyl < -1e-12 * max(problem.area, 1.0):
        raise FamilyEnd(CANNOT_SEAL, None, (
            f"no equilibrium: the capsule cannot seal in the pipette at contact diameter "
            f"{2 * problem.contact_radius * rp:.4g} um (the equilibrium found needs a cylinder length "
            f"Lcyl = {lcyl * rp:.4g} um < 0)")).error()
    if p_c + 1.0 <= TENSION_FLOOR:
        raise FamilyEnd(TENSION_VANISHES, None, (
            f"no equilibrium: the tension in the pipette vanishes (Pc/Pp = {p_c:.6g}, not above -1 + {TENSION_FLOOR:g}: "
            f"the hard end of the model)")).error()


def _pairs(points):
    return zip(points[:-1], points[1:])


def classify_end(points, target: float, parameter: Parameter = MU, *, stalled_at: float | None = None,
                 tension_end: float = TENSION_END, rp_um: float | None = None,
                 say_target: bool = True) -> FamilyEnd | None:
    """The physical end of a family followed along ``points`` towards ``target``, or None.

    Parameters
    ----------
    points : sequence of (value, P_c, Lcyl)
        The equilibria found along the path, in path order (dimensionless: the path's parameter
        value, Pc / Pp, Lcyl / Rp). P_c is None where the path prescribes it (no tension rule).
    target : float
        The value the path was meant to reach.
    parameter : Parameter
        How to print values in the message.
    stalled_at : float, optional
        The value the continuation failed to reach (the step it could not take), when the path
        stopped there; enables rules 3 (stalled) and 4 of the module docstring.
    tension_end : float
        P_c + 1 below which a falling pressure reads as the vanishing tension (rule 3).
    rp_um : float, optional
        The pipette radius in um, to print lengths in um.
    say_target : bool
        Name the target in the message ("... before the target mu = 40").

    Returns
    -------
    FamilyEnd or None
        ``cannot_seal`` or ``pipette_tension_vanishes`` (module docstring), None when the path
        gives no physical reason (the caller then reports a fold or a numerical failure).
    """
    shown = target if say_target else None
    pts = [(float(v), None if p is None else float(p), float(l)) for v, p, l in points]
    if not pts:
        return None
    sign = 1.0 if target >= pts[0][0] else -1.0
    for (v0, _, l0), (v1, _, l1) in _pairs(pts):
        if l0 >= 0.0 > l1:
            return cannot_seal(v0 + (v1 - v0) * l0 / (l0 - l1), parameter, shown)
    v1, p1, l1 = pts[-1]
    followed = f" (followed to {parameter.show(v1, False)}, where Pc/Pp = {p1:.4g})" if p1 is not None else ""
    if p1 is not None and p1 <= -1.0:
        return tension_vanishes(v1, parameter, shown, followed)
    if len(pts) >= 2 and p1 is not None and pts[-2][1] is not None:
        v0, p0, l0 = pts[-2]
        if p1 < p0 and sign * (v1 - v0) > 0.0:
            w0, w1 = math.sqrt(max(p0 + 1.0, 0.0)), math.sqrt(max(p1 + 1.0, 0.0))
            v_end = v1 + w1 * (v1 - v0) / (w0 - w1) if w0 > w1 else None
            if v_end is not None and sign * (target - v_end) > 0.0:
                visible = stalled_at is not None and sign * (stalled_at - v_end) >= 0.0
                if p1 + 1.0 < tension_end or visible:
                    return tension_vanishes(v_end, parameter, shown, followed)
    if stalled_at is None:
        return None
    lcyl_zero = None
    if len(pts) >= 2:
        v0, _, l0 = pts[-2]
        if l1 < l0 and v1 != v0:
            lcyl_zero = v1 + l1 * (v1 - v0) / (l0 - l1)
    near = l1 < SEAL_NEAR
    crossing = lcyl_zero is not None and sign * (stalled_at - lcyl_zero) >= 0.0
    if near or crossing:
        at = lcyl_zero if crossing else v1
        length = f"{l1 * rp_um:.3g} um" if rp_um else f"{l1:.3g} Rp"
        return cannot_seal(at, parameter, shown, f" (Lcyl = {length} at {parameter.show(v1, False)})")
    return None
