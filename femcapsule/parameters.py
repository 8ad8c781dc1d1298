"""The scene parameters a family of equilibria can be followed in, and the Problem at each value.

A map (``femcapsule map SCENE --vary contact.diameter=4.5:1.0``), a sequence or the search of
``solve`` follow families in one scene quantity. Every method's continuation works on the
dimensionless Problem; this module is the one place that says how a change of the scene quantity
changes the Problem, so the FE and the shooting continuations follow the same path:

=======================  ======  =========================================================
key                      unit    what changes in the Problem (lengths / Rp, pressures / Pp)
=======================  ======  =========================================================
contact.diameter         um      rc (and the contact cap: rim area, indent volume, alpha)
sphere.diameter          um      Rs (the contact cap)
capsule.volume           um^3    V
capsule.area             um^2    A and the reference shape r0(a) scaled to it
capsule.shear_modulus    mN/m    mu = mu_dim / (Pp Rp / 2)
pipette.suction          Pa      mu and the pressure scale (the shape depends on Pp only through mu)
capsule.bending_modulus  J       kappa_bar = 2 kappa / (Pp Rp^3) (bending FE paths only)
=======================  ======  =========================================================

Values are in the canonical units of scenes. A value the scene rejects (a contact at or beyond
2 Rp, a volume above the sphere's) is outside the parameter's range: :func:`problem_at` raises
the SceneError, which a continuation reads as the end of the range.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from .errors import SceneError
from .scene import Scene

# scene key -> (Scene field, unit, name)
PARAMETERS = {
    "contact.diameter": ("contact_diameter", "um", "contact diameter"),
    "sphere.diameter": ("sphere_diameter", "um", "sphere diameter"),
    "capsule.volume": ("volume", "um^3", "volume"),
    "capsule.area": ("area", "um^2", "area"),
    "capsule.shear_modulus": ("shear_modulus", "mN/m", "shear modulus"),
    "pipette.suction": ("suction", "Pa", "suction"),
    "capsule.bending_modulus": ("bending_modulus", "J", "bending modulus"),
}
# short names a user may write (as in sweeps)
ALIASES = {"contact": "contact.diameter", "volume": "capsule.volume", "area": "capsule.area",
           "shear_modulus": "capsule.shear_modulus", "suction": "pipette.suction",
           "sphere": "sphere.diameter", "bending_modulus": "capsule.bending_modulus",
           "kappa": "capsule.bending_modulus"}


@dataclass(frozen=True)
class Parameter:
    """A scene quantity to follow families in: ``key`` (e.g. "contact.diameter"), the Scene
    ``field``, its canonical ``unit`` and a readable ``name``."""

    key: str
    field: str
    unit: str
    name: str

    def scale(self, scene: Scene) -> float:
        """The parameter's natural unit of change at ``scene`` (canonical units): the length of a
        unit step of the parameter in a continuation's metric. A quarter of the pipette radius
        for diameters, 2 % of the volume or area, a quarter of the shear modulus (or of the
        tension scale Pp Rp / 2 for a fluid scene), of the suction and of the bending modulus (or
        of 1e-19 J, about a red cell's, for a scene without bending)."""
        if self.field in ("contact_diameter", "sphere_diameter"):
            return 0.25 * scene.pipette_radius
        if self.field in ("volume", "area"):
            return 0.02 * getattr(scene, self.field)
        if self.field == "shear_modulus":
            return 0.25 * (scene.shear_modulus or 0.5e-3 * scene.suction * scene.pipette_radius)
        if self.field == "bending_modulus":
            return 0.25 * (scene.bending_modulus or 1e-19)
        return 0.25 * scene.suction

    def value(self, scene: Scene) -> float:
        return float(getattr(scene, self.field))

    def show(self, value: float) -> str:
        return f"{self.name} {value:.6g} {self.unit}"


def parameter(key: str) -> Parameter:
    """The Parameter for a scene key (or its short name); SceneError naming the allowed keys."""
    full = ALIASES.get(key, key)
    if full not in PARAMETERS:
        raise SceneError(f"--vary {key!r}: a family can be followed in {', '.join(PARAMETERS)}", "--vary")
    field, unit, name = PARAMETERS[full]
    return Parameter(full, field, unit, name)


def scene_at(scene: Scene, param: Parameter, value: float) -> Scene:
    """``scene`` with the parameter set to ``value`` (canonical units); SceneError outside its range."""
    return scene.replace(**{param.field: float(value)})


def problem_at(scene: Scene, param: Parameter, value: float, base=None):
    """The dimensionless Problem of ``scene`` with the parameter at ``value``.

    ``base``: the Problem of ``scene`` itself; its reference shape (whose fast proxies the solvers
    cache) is reused whenever the area is unchanged. SceneError outside the parameter's range.
    """
    problem = scene_at(scene, param, value).problem()
    if base is not None and problem.area == base.area and problem.reference_kind == base.reference_kind:
        problem = replace(problem, reference=base.reference)
    return problem
