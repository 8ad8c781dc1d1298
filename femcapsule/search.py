"""The wider search of ``solve`` with shear: families from fluid equilibria at other contacts and
volumes, followed to the scene.

With shear, ``solve`` first continues every fluid equilibrium of the scene in the shear modulus
(the family of the fluid solution). A sealed equilibrium with shear can exist where the fluid
capsule has none (the sealed family with shear runs far below the fluid family's fold). When that
first search finds nothing, :func:`search` looks further:

* along the contact diameter: at each value of a grid of contact diameters where the fluid capsule
  seals (the nearest ones on either side of the scene's first), the fluid equilibria continued in
  the shear modulus, then followed in the contact diameter to the scene's (pseudo-arclength,
  through folds: :mod:`femcapsule.fe.paths`);
* along the volume: in each range of volumes for which the fluid capsule seals at the scene's
  contact (:func:`femcapsule.cmc.feasible_volume_ranges`), a fluid equilibrium continued in the
  shear modulus, then followed in the volume to the scene's.

Every equilibrium found says how it was reached (``SolverInfo.path``). When nothing is found the
error says what was searched.
"""

from __future__ import annotations

import numpy as np

from .errors import FemcapsuleError, InfeasibleGeometry, NotConverged, SceneError
from .parameters import Parameter, parameter, problem_at, scene_at
from .result import Equilibrium
from .scene import Scene

CONTACT_GRID = 24             # contact diameters scanned for fluid-feasible seeds, 0 < Dc < min(2 Rp, Dp)
SEEDS_PER_SIDE = 1            # nearest fluid-feasible grid contacts used on each side of the scene's
INSIDE = 0.02                 # a volume seed sits this fraction inside its fluid-feasible range


def fluid_seeds(scene: Scene, param: Parameter, value: float) -> list:
    """Every exact fluid equilibrium of ``scene`` (shear modulus 0) with the parameter at ``value``
    ([] where the fluid capsule does not seal there)."""
    from . import cmc

    try:
        fluid = scene_at(scene, param, value).replace(shear_modulus=0.0, solver={"method": "cmc", "variant": "full"})
        return cmc.solve(fluid.problem())
    except (InfeasibleGeometry, SceneError):
        return []


def shear_seed(scene: Scene, param: Parameter, value: float, fluid: Equilibrium, elements: int = 32):
    """The FE equilibrium at ``value`` continued in the shear modulus from the fluid one (None if
    that family ends before the scene's shear modulus)."""
    from .fe import solve as fe_solve

    try:
        found = fe_solve(problem_at(scene, param, value), initial=fluid, accuracy=None, elements=elements)
    except (InfeasibleGeometry, NotConverged, SceneError):
        return None
    return found[0] if found else None


def _contact_seeds(scene: Scene, param: Parameter):
    """(value, fluid equilibrium) on a grid of contact diameters where the fluid capsule seals:
    the SEEDS_PER_SIDE nearest to the scene's contact on each side."""
    top = min(2.0 * scene.pipette_radius, scene.sphere_diameter)
    grid = np.linspace(top / CONTACT_GRID, top * (1.0 - 0.5 / CONTACT_GRID), CONTACT_GRID)
    here = scene.contact_diameter
    below = sorted((v for v in grid if v < here), key=lambda v: here - v)
    above = sorted((v for v in grid if v > here), key=lambda v: v - here)
    seeds = []
    for side in (below, above):
        taken = 0
        for value in side:
            eqs = fluid_seeds(scene, param, float(value))
            if eqs:
                seeds += [(float(value), e) for e in eqs]
                taken += 1
                if taken == SEEDS_PER_SIDE:
                    break
    return seeds, (float(grid[0]), float(grid[-1]))


def _volume_seeds(scene: Scene):
    """(volume, fluid equilibrium) inside each fluid-feasible volume range at the scene's contact."""
    from . import cmc

    rp3 = scene.pipette_radius**3
    fluid = scene.replace(shear_modulus=0.0, solver={"method": "cmc", "variant": "full"})
    ranges = [(lo * rp3, hi * rp3) for _, lo, hi in cmc.feasible_volume_ranges(fluid.problem())]
    seeds = []
    for lo, hi in ranges:
        value = hi - INSIDE * (hi - lo) if abs(scene.volume - hi) < abs(scene.volume - lo) else lo + INSIDE * (hi - lo)
        seeds += [(value, e) for e in fluid_seeds(scene, parameter("capsule.volume"), value)]
    return seeds, ranges


def _followed(scene: Scene, param: Parameter, seeds: list, target: float) -> list:
    """FE equilibria at the scene's value ``target`` of ``param`` on the families of ``seeds``
    ((value, fluid equilibrium) pairs), each continued in the shear modulus, followed towards the
    target and polished to the FE accuracy. A seed whose shear equilibrium is a point of a family
    already followed (its start, or a passage at the seed's value: every seed value is an output
    of every family) is not followed again -- it would give the same equilibria."""
    from .fe import paths

    values = sorted({float(v) for v, _ in seeds})
    families, found = [], []
    for value, fluid in seeds:
        shear = shear_seed(scene, param, value, fluid)
        if shear is None:
            continue
        if any(paths.same_point(fam.path, point, shear) for fam in families for point in fam.outputs
               if point.lam == value and _close(point, fam.path, shear)):
            continue
        bounds = (min(value, target), max(value, target))
        fam = paths.follow(scene_at(scene, param, value), param, shear, bounds,
                           direction=1.0 if target > value else -1.0, targets=[target] + values)
        families.append(fam)
        for point in fam.outputs:
            if point.lam != target:
                continue
            try:
                found.append((value, paths.polish(fam.path, point)))
            except (InfeasibleGeometry, NotConverged):
                continue
    return found


def _close(point, path, eq: Equilibrium, rel: float = 1e-3) -> bool:
    """A cheap first test before :func:`femcapsule.fe.paths.same_point`: P_c within ``rel``."""
    pc = path.scalars(point.x).get("pc", eq.internal_pressure_ratio)
    return abs(pc - eq.internal_pressure_ratio) <= rel * (1.0 + abs(pc))


def search(scene: Scene, first_error: Exception | None = None) -> list[Equilibrium]:
    """FE equilibria of ``scene`` on families from fluid equilibria at other contacts and volumes
    (module docstring), each with its ``info.path``; InfeasibleGeometry saying what was searched
    when there is none."""
    found, tried = [], []
    contact = parameter("contact.diameter")
    seeds, span = _contact_seeds(scene, contact)
    for value, eq in _followed(scene, contact, seeds, scene.contact_diameter):
        eq.info.path = (f"fluid equilibrium at contact diameter {value:.4g} um continued in the shear modulus, "
                        f"then in the contact diameter to {scene.contact_diameter:.4g} um")
        found.append(eq)
    tried.append(f"contact diameters {span[0]:.3g} to {span[1]:.3g} um")
    volume = parameter("capsule.volume")
    seeds, ranges = _volume_seeds(scene)
    for value, eq in _followed(scene, volume, seeds, scene.volume):
        eq.info.path = (f"fluid equilibrium at volume {value:.5g} um^3 continued in the shear modulus, "
                        f"then in the volume to {scene.volume:.5g} um^3")
        found.append(eq)
    if ranges:
        tried.append("volumes " + ", ".join(f"{lo:.4g} to {hi:.4g}" for lo, hi in ranges) + " um^3")
    unique = _distinct(found)
    if unique:
        return unique
    why = f" ({first_error})" if first_error is not None else ""
    raise InfeasibleGeometry(
        f"no sealed equilibrium on any family continued from fluid equilibria at this scene or at "
        f"{' and '.join(tried)}{why}")


def _distinct(equilibria: list) -> list:
    kept = []
    for eq in sorted(equilibria, key=lambda e: e.free_area):
        if all(abs(eq.internal_pressure_ratio - k.internal_pressure_ratio) > 1e-6 * (1 + abs(k.internal_pressure_ratio))
               or abs(eq.free_area - k.free_area) > 1e-6 * eq.problem.area for k in kept):
            kept.append(eq)
    return kept
