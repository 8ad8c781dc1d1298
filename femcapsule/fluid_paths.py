"""Families of exact fluid equilibria followed in a scene parameter, through folds.

For a fluid membrane the free region is an unduloid and every equilibrium is given by two numbers
(:mod:`femcapsule.cmc`): q = 1 / P_c and the unduloid parameter psi of the rim (psi increases
continuously through the necks, so a family that moves its rim past a neck -- from one of cmc's
branches to the next -- stays one smooth curve). The equilibrium equations are

    r(psi; q) - rc = 0,      V_total(q, psi) - V = 0,
    V_total = 2 pi / 3 + pi Lcyl + V_f(q, psi) - V_indent,   2 pi Lcyl = A - A_cap - A_contact - A_f(q, psi),

closed form in elliptic integrals, and :class:`FluidPath` is their adapter for the one
pseudo-arclength continuation (:func:`femcapsule.arclength.continue_family`) in the contact
diameter, the sphere diameter, the volume or the area (the fluid shape does not depend on the
suction or the shear modulus). The 2 x 2 Jacobian is a central difference of the closed forms
(step 1e-7: error ~1e-12 on O(1) entries), so points are exact to the corrector's tolerance
(1e-13) and folds are located to rounding. Events (all terminal): ``cannot_seal`` (Lcyl = 0),
``neck_closing`` (P_c -> infinity with the rim past a neck: the neck radius q -> 0) and
``tension_diverges`` (P_c -> infinity before the first neck: the free region tends to a sphere of
radius Rp), both where P_c passes families.TENSION_CEILING (1000).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import arclength, cmc, families
from .errors import SceneError
from .geometry import HEMISPHERE_AREA, HEMISPHERE_VOLUME, TWO_PI
from .parameters import Parameter, problem_at

FLUID_PARAMETERS = ("contact.diameter", "sphere.diameter", "capsule.volume", "capsule.area")
STEP = 1e-7


def branch_of(psi: float) -> int:
    """cmc's branch index of a rim at unduloid parameter psi (0: before the first neck, ...)."""
    return int(max(psi, 0.0) // (0.5 * math.pi))


class FluidPath(arclength.Problem):
    """F(x, lam) with x = (q, psi) of the exact fluid equilibrium of ``scene`` at parameter value
    lam (canonical units); ``lam_scale`` the parameter's unit length in the observed metric."""

    tolerance = 1e-13

    def __init__(self, scene, param: Parameter, lam_scale: float):
        if param.key not in FLUID_PARAMETERS:
            raise SceneError(f"--vary {param.key}: a fluid capsule's shape depends only on "
                             f"{', '.join(FLUID_PARAMETERS)}", "--vary")
        self.scene, self.param, self.lam_scale = scene, param, float(lam_scale)
        self.base = scene.replace(shear_modulus=0.0).problem()
        self._problems: dict = {}

    def problem(self, lam: float):
        found = self._problems.get(lam)
        if found is None:
            try:
                found = problem_at(self.scene.replace(shear_modulus=0.0), self.param, lam, base=self.base)
            except SceneError as exc:
                raise ValueError(str(exc)) from None
            if len(self._problems) > 16:
                self._problems.clear()
            self._problems[lam] = found
        return found

    def residual(self, x, lam) -> np.ndarray:
        q, psi = float(x[0]), float(x[1])
        if not 0.0 < q < 1.0:
            raise ValueError("q = 1/P_c outside (0, 1)")
        p = self.problem(lam)
        und = cmc.unduloid(q, psi)
        lcyl = (p.rim_area - HEMISPHERE_AREA - float(und["area"])) / TWO_PI
        volume = HEMISPHERE_VOLUME + math.pi * lcyl + float(und["volume"]) - p.indent_volume
        return np.array([float(und["r"]) - p.contact_radius, volume - p.volume])

    def cylinder_length(self, x, lam) -> float:
        p = self.problem(lam)
        return (p.rim_area - HEMISPHERE_AREA - float(cmc.unduloid(float(x[0]), float(x[1]))["area"])) / TWO_PI

    def linearize(self, x, lam):
        f = self.residual(x, lam)
        jac = np.empty((2, 2))
        for j in range(2):
            h = STEP * max(1.0, abs(float(x[j])))
            e = np.zeros(2)
            e[j] = h
            jac[:, j] = (self.residual(x + e, lam) - self.residual(x - e, lam)) / (2.0 * h)
        return f, (lambda rhs: np.linalg.solve(jac, rhs)), None

    def parameter_derivative(self, x, lam):
        h = STEP * max(abs(lam), self.lam_scale)
        return (self.residual(x, lam + h) - self.residual(x, lam - h)) / (2.0 * h)

    def observe(self, dx, dlam, x, lam):
        q = float(x[0])
        dpc = -float(dx[0]) / (q * q)          # P_c = 1/q
        return np.array([dpc / (1.0 + 1.0 / q), float(dx[1]) / math.pi, dlam / self.lam_scale])

    def quantities(self, x, lam) -> tuple:
        """(P_c, L, theta_c, tau_c) of the equilibrium (q, psi) at lam, from the closed forms
        (as :class:`femcapsule.result.Equilibrium` derives them; lengths / Rp)."""
        q, psi = float(x[0]), float(x[1])
        p = self.problem(lam)
        und = cmc.unduloid(q, psi)
        lcyl = (p.rim_area - HEMISPHERE_AREA - float(und["area"])) / TWO_PI
        theta_c = math.pi - abs(float(und["theta"]) - p.contact_half_angle)
        return 1.0 / q, 1.0 + lcyl + float(und["z"]), theta_c, 1.0 / q + 1.0

    def stall_kind(self, point) -> str | None:
        """A stall at P_c > TENSION_CEILING / 10 is that end (steps shrink as the family runs off)."""
        if float(point.x[0]) < 10.0 / families.TENSION_CEILING:
            return families.NECK_CLOSING if float(point.x[1]) > 0.5 * math.pi else families.TENSION_DIVERGES
        return None

    def events(self, x, lam, data):
        # q -> 0 (P_c -> infinity): with the rim past a neck the neck closes (r_min = q), else the
        # free region tends to a sphere of radius Rp; both end the family
        q, past_neck = float(x[0]), float(x[1]) > 0.5 * math.pi
        ceiling = q - 1.0 / families.TENSION_CEILING
        return {families.CANNOT_SEAL: (self.cylinder_length(x, lam), True),
                families.NECK_CLOSING: (ceiling if past_neck else 1.0, True),
                families.TENSION_DIVERGES: (1.0 if past_neck else ceiling, True)}


@dataclass
class FluidFamily:
    """A fluid family followed in one parameter (points, located events, end events, outputs at the
    requested values) and its adapter."""

    path: FluidPath
    points: list
    events: list
    ends: list
    outputs: list


def start_of(eq) -> np.ndarray:
    """x = (q, psi_rim) of a cmc equilibrium."""
    return np.array([1.0 / eq.internal_pressure_ratio, float(eq.info.extra["psi_rim"])])


def follow(scene, param: Parameter, start, bounds, *, direction: float = 0.0, targets=(),
           max_steps: int = 2000) -> FluidFamily:
    """The fluid family of the cmc equilibrium ``start`` in ``param`` within ``bounds`` (canonical
    units), both ways (direction 0) or one way; see :func:`femcapsule.fe.paths.follow`."""
    lo, hi = min(bounds), max(bounds)
    path = FluidPath(scene, param, lam_scale=param.scale(scene))
    x0, lam0 = start_of(start), param.value(scene)
    ways = [d for d in (-1.0, 1.0) if direction == 0 or d * direction > 0]
    branches = {w: arclength.continue_family(path, x0, lam0, direction=w, bounds=bounds, targets=targets,
                                             first_step=0.02, max_step=0.1, min_step=1e-9, max_steps=max_steps)
                for w in ways}
    if len(branches) == 2:
        back, fwd = branches[-1.0], branches[1.0]
        arclength.negate_arclength(back)     # the arc length signed: negative backward
        points = list(reversed(back.points[1:])) + fwd.points
        events = list(reversed(back.events)) + fwd.events
        outputs = [p for _, p in list(reversed(back.outputs)) + fwd.outputs]
    else:
        only = next(iter(branches.values()))
        points, events, outputs = only.points, only.events, [p for _, p in only.outputs]
    unique, seen = [], set()
    for p in outputs:
        key = (round(p.lam, 12), round(float(p.x[0]), 12))
        if key not in seen:
            seen.add(key)
            unique.append(p)
    return FluidFamily(path, points, events, [b.end for b in branches.values() if b.end is not None], unique)
