"""Scene generation for the fuzzer: plausible scenes, then mutated.

Scenes are the TOML-level nested dicts of :meth:`femcapsule.Scene.from_dict` (strings with units
and numbers). :func:`generate_scene` builds one from a *chooser* (an object with ``choice``,
``real`` and ``chance`` methods), so the same generator serves a seeded :class:`RandomChooser`
(the report, ``python -m tests.fuzz``) and a hypothesis-driven chooser in ``tests/test_fuzz.py``
(where hypothesis shrinks failing scenes). A case starts from a physically plausible fluid
capsule (:func:`physical_scene`) and is then mutated with some probability (:func:`mutate`): a
value replaced by zero, a negative, NaN, infinity, a huge or tiny number, the wrong unit, a bool,
a list or a table; a key dropped or an unknown one added; a whole table replaced; a value
rescaled by up to 1e+-300 (valid input far from the usual range); the solver and output tables
filled with valid or invalid settings; valid values at the edges of the allowed ranges.
"""

from __future__ import annotations

import math
import random

from femcapsule.cmc import rim_parameter, unduloid
from femcapsule.geometry import HEMISPHERE_AREA, HEMISPHERE_VOLUME, TWO_PI
from femcapsule.scene import METHODS
from femcapsule.solve import REGISTRY


# ---- choosers: where the random decisions come from -------------------------------------------
class RandomChooser:
    """Seeded decisions for :func:`generate_scene` (``random.Random``; reproducible per seed)."""

    def __init__(self, seed):
        self.rng = random.Random(seed)

    def choice(self, options):
        """One element of the sequence ``options``."""
        return options[self.rng.randrange(len(options))]

    def real(self, low: float, high: float) -> float:
        """A float in [low, high]."""
        return self.rng.uniform(low, high)

    def chance(self, probability: float) -> bool:
        """True with ``probability``."""
        return self.rng.random() < probability


# ---- plausible scenes, then mutations -----------------------------------------------------------
# canonical unit -> equivalent spellings: (format, factor from the canonical magnitude)
UNIT_SPELLINGS = {
    "um": (("{} um", 1.0), ("{} micron", 1.0), ("{} nm", 1e3), ("{} mm", 1e-3), ("{} µm", 1.0), ("{}", 1.0)),
    "um^2": (("{} um^2", 1.0), ("{} um**2", 1.0), ("{} nm^2", 1e6), ("{} mm^2", 1e-6)),
    "um^3": (("{} um^3", 1.0), ("{} fL", 1.0), ("{} pL", 1e-3), ("{} mm^3", 1e-9)),
    "Pa": (("{} Pa", 1.0), ("{} dyn/cm^2", 10.0), ("{} kPa", 1e-3), ("{} mmHg", 1.0 / 133.322387415)),
    "mN/m": (("{} mN/m", 1.0), ("{} dyn/cm", 1.0), ("{} N/m", 1e-3), ("{} uN/m", 1e3)),
    "J": (("{} J", 1.0), ("{} erg", 1e7), ("{} dyn*cm", 1e7)),
}
# a quantity of the wrong dimension, for each canonical unit (a unit mismatch)
WRONG_UNIT = {"um": "2.5 Pa", "um^2": "135 um", "um^3": "130 um^2", "Pa": "10 um", "mN/m": "6e-3 Pa",
              "J": "1e-19 N"}
QUANTITIES = {
    ("capsule", "area"): "um^2", ("capsule", "volume"): "um^3", ("capsule", "shear_modulus"): "mN/m",
    ("capsule", "bending_modulus"): "J", ("pipette", "radius"): "um", ("pipette", "suction"): "Pa",
    ("sphere", "diameter"): "um", ("contact", "diameter"): "um",
}
# nonsense of every type; all TOML-representable except None and the integers beyond 64 bits
# (toml_writer.toml_text returns None for those: they reach Scene.from_dict only)
NONSENSE = (0, 0.0, -1.0, -2.5, float("nan"), float("inf"), float("-inf"), 1e300, -1e300, 1e-300, 1e-320,
            1e30, 1e-30, 2**63 - 1, -(2**63), True, False, [1, 2], [], {"value": 1}, "", "abc", "nan um",
            "inf um", "-3 um", "1e400 um", "0", "1 2 3", "2**2**40", "um", "3 parsec", None, 10**400)


def _spell(chooser, value: float, unit: str):
    """``value`` (canonical ``unit``) as a number or a string in an equivalent unit."""
    if chooser.chance(0.25):
        return value
    fmt, factor = chooser.choice(UNIT_SPELLINGS[unit])
    return fmt.format(repr(value * factor))


def physical_scene(chooser, shear_methods=(), kind: str | None = None) -> tuple[dict, float | None]:
    """A plausible scene (red cell, micropipette, sphere) and its planted P_c (or None).

    Two kinds, half each:

    * *planted*: a fluid equilibrium is built first and the scene is read off it, so the scene
      is solvable by construction and ``P_c`` is known: rc = Dc / (2 Rp) in [0.05, 0.95], Rs in
      [rc, 4], q = 1/P_c in (0, rc), rim on branch 0 or 1, Lcyl in [0, 3] (all / Rp); A and V
      follow from the closed-form unduloid (:func:`femcapsule.cmc.unduloid`: the hemisphere cap,
      the cylinder, the free region and the sphere segment). Rp in [0.8, 4] um.
    * *box*: A in [60, 300] um^2, reduced volume in [0.55, 1], Rp in [0.8, 4] um, Dp in
      [1.5, 12] um, 0 < Dc < min(2 Rp, Dp) (mostly infeasible for a fluid: the model is strict).

    Pp in [1, 1000] Pa. With ``shear_methods`` non-empty a quarter of the scenes get a shear
    modulus in [1e-4, 1e-1] mN/m and one of those methods (the planted P_c is then None).
    ``kind`` = "planted" or "box" forces the kind (default: chosen at random). A fifth of the
    scenes get a bending modulus in [1e-21, 1e-17] J (dropping the plant), never a forced planted one.
    """
    radius = chooser.real(0.8, 4.0)
    planted = None
    if kind == "planted" or kind is None and chooser.chance(0.5):
        rc = chooser.real(0.05, 0.95)
        # not Rs = rc exactly: at a hemispherical contact alpha = asin(rc / Rs) amplifies a rounding
        # error of 1e-16 in the written scene to 1e-8, and P_c moves far more than the planted check allows
        rs = rc * (1.0 + 1e-6) + (4.0 - rc) * chooser.real(0.0, 1.0) ** 2
        q = rc * chooser.real(0.02, 0.98)
        branch = chooser.choice((0, 0, 1))
        # not exactly 0: at Lcyl = 0 the rounding of the scene's numbers (unit conversions) decides
        # whether the equilibrium seals, amplified by the conditioning of the volume constraint
        lcyl = chooser.real(1e-6, 3.0)
        rim = unduloid(q, float(rim_parameter(q, rc, branch)))
        alpha = math.asin(rc / rs)
        h = rs * 2.0 * math.sin(alpha / 2.0) ** 2
        # the hemisphere cap, the cylinder, the free region (unduloid), the sphere segment
        area = HEMISPHERE_AREA + TWO_PI * lcyl + float(rim["area"]) + TWO_PI * rs * h
        volume = HEMISPHERE_VOLUME + math.pi * lcyl + float(rim["volume"]) - math.pi * h * h * (3 * rs - h) / 3
        area, volume = area * radius**2, volume * radius**3
        sphere, contact = 2 * rs * radius, 2 * rc * radius
        planted = 1.0 / q
    else:
        area = chooser.real(60.0, 300.0)
        vmax = _sphere_volume(area)
        volume = chooser.real(0.55, 1.0) * vmax
        sphere = chooser.real(1.5, 12.0)
        contact = chooser.real(0.01, 0.99) * min(2.0 * radius, sphere)
    values = {
        ("capsule", "area"): area, ("capsule", "volume"): volume, ("capsule", "shear_modulus"): 0.0,
        ("pipette", "radius"): radius, ("pipette", "suction"): 10.0 ** chooser.real(0.0, 3.0),
        ("sphere", "diameter"): sphere, ("contact", "diameter"): contact,
    }
    solver = {}
    if shear_methods and chooser.chance(0.25):
        values[("capsule", "shear_modulus")] = 10.0 ** chooser.real(-4.0, -1.0)
        solver["method"] = chooser.choice(tuple(shear_methods))
        planted = None
    scene = {}
    for (table, key), value in values.items():
        scene.setdefault(table, {})[key] = _spell(chooser, value, QUANTITIES[(table, key)])
    if chooser.chance(0.3):
        scene["capsule"]["reference"] = chooser.choice(("sphere", "biconcave"))
    if kind != "planted" and chooser.chance(0.2):
        # a bending stiffness changes the model (and the method): a planted fluid equilibrium is
        # then no longer known, so the plant is dropped (never when a planted scene was asked for)
        scene["capsule"]["bending_modulus"] = _spell(chooser, 10.0 ** chooser.real(-21.0, -17.0), "J")
        planted = None
    if solver:
        scene["solver"] = solver
    return scene, planted


SOLVER_VALUES = {
    "method": METHODS + ("newton", "", 1, True),
    "order": (1, 2, 3, 0, 2.0, "2", True),
    "elements": (2, 8, 64, 1, 0, -5, 10**6, 64.0, "64"),
    "cap": ("free", "hemisphere", "round", 0),
    "tolerance": (1e-10, 1e-3, 0.0, -1e-10, 1e-2, float("nan"), float("inf"), "1e-10", True),
    "variant": ("full", "pressureless", "none", 1),
    "colour": ("red",),
}
OUTPUT_VALUES = {
    "directory": ("out", "", 3, [1]), "profile": (True, False, "yes", 1), "summary": (True, 0),
    "mesh": ("", "m.vtu", 5), "divisions": (8, 64, 7, 10**6, "64", 64.5), "cell": ("quad", "triangle", "hex"),
    "png": ("", 1), "profile_png": ("", None), "format": ("csv",),
}


def _table(scene: dict, name: str) -> dict:
    """The table ``name`` of ``scene`` for editing (a throw-away dict if it is not a table)."""
    body = scene.setdefault(name, {})
    return body if isinstance(body, dict) else {}


def mutate(chooser, scene: dict, shear_methods=()) -> str:
    """Apply one random mutation to ``scene`` in place; returns a short description."""
    kind = chooser.choice(("nonsense", "nonsense", "scale", "scale", "scale", "unit", "missing", "unknown_key",
                           "unknown_table", "table_type", "reference", "solver", "solver", "output", "edge",
                           "edge", "shear"))
    table, key = chooser.choice(tuple(QUANTITIES))
    unit = QUANTITIES[(table, key)]
    if kind == "nonsense":
        _table(scene, table)[key] = chooser.choice(NONSENSE)
        return f"nonsense {table}.{key}"
    if kind == "scale":
        current = _table(scene, table).get(key)
        size = magnitude(current, unit)
        if size is None:
            size = 1.0
        exponent = chooser.choice((-12, -9, -6, -3, -1, 1, 3, 6, 9, 12, 100, -100, 300, -300))
        scaled = size * 10.0**exponent
        _table(scene, table)[key] = _spell(chooser, scaled, unit) if math.isfinite(scaled) else scaled
        return f"scale {table}.{key} by 1e{exponent}"
    if kind == "unit":
        _table(scene, table)[key] = WRONG_UNIT[unit]
        return f"unit mismatch {table}.{key}"
    if kind == "missing":
        _table(scene, table).pop(key, None)
        return f"missing {table}.{key}"
    if kind == "unknown_key":
        _table(scene, table)[chooser.choice(("colour", "Area", "diameter ", "radius"))] = 1.0
        return f"unknown key in [{table}]"
    if kind == "unknown_table":
        scene[chooser.choice(("cell", "Capsule", "pipete", "bead"))] = {"x": 1}
        return "unknown table"
    if kind == "table_type":
        scene[table] = chooser.choice((3, "capsule", [1, 2], True))
        return f"[{table}] not a table"
    if kind == "reference":
        _table(scene, "capsule")["reference"] = chooser.choice(("sphere", "biconcave", "cube", "", 1, True,
                                                                        ["sphere"]))
        return "reference"
    if kind in ("solver", "output"):
        values = SOLVER_VALUES if kind == "solver" else OUTPUT_VALUES
        setting = chooser.choice(tuple(values))
        _table(scene, kind)[setting] = chooser.choice(values[setting])
        return f"{kind}.{setting}"
    if kind == "shear":
        _table(scene, "capsule")["shear_modulus"] = _spell(chooser, 10.0 ** chooser.real(-5.0, 1.0), "mN/m")
        _table(scene, "solver")["method"] = chooser.choice(("cmc",) + tuple(shear_methods))
        return "shear modulus > 0"
    # edge: valid input at the boundary of the allowed ranges
    return _edge(chooser, scene)


def _edge(chooser, scene: dict) -> str:
    """Valid values at the edges of the allowed ranges: Dc just below 2 Rp or equal to Dp, a
    vanishing contact, V at or just above the sphere's volume for A, a tiny V, a huge sphere."""
    cap, pip, sph, con = (scene.get(t) for t in ("capsule", "pipette", "sphere", "contact"))
    if not all(isinstance(t, dict) for t in (cap, pip, sph, con)):
        return "edge (skipped)"
    rp = magnitude(pip.get("radius"), "um")
    dp = magnitude(sph.get("diameter"), "um")
    area = magnitude(cap.get("area"), "um^2")
    which = chooser.choice(("contact_at_pipette", "contact_at_sphere", "contact_tiny", "volume_sphere",
                            "volume_over", "volume_tiny", "sphere_flat"))
    if which == "contact_at_pipette" and rp:
        con["diameter"] = 2.0 * rp * (1.0 - 10.0 ** chooser.choice((-1.0, -3.0, -6.0, -9.0, -13.0, -16.0)))
    elif which == "contact_at_sphere" and dp and rp:
        con["diameter"] = min(dp, 2.0 * rp * (1 - 1e-9))
    elif which == "contact_tiny":
        con["diameter"] = 10.0 ** chooser.choice((-3.0, -6.0, -9.0, -12.0, -15.0))
    elif which == "volume_sphere" and area:
        cap["volume"] = _sphere_volume(area)
    elif which == "volume_over" and area:
        cap["volume"] = _sphere_volume(area) * (1.0 + 10.0 ** chooser.choice((-14.0, -12.0, -9.0)))
    elif which == "volume_tiny":
        cap["volume"] = 10.0 ** chooser.choice((-3.0, -9.0, -30.0))
    elif which == "sphere_flat":
        sph["diameter"] = 10.0 ** chooser.choice((3.0, 6.0, 12.0))
    return f"edge {which}"


def _sphere_volume(area: float) -> float:
    """A^(3/2) / (6 sqrt(pi)), inf instead of OverflowError for a huge area."""
    return area * math.sqrt(area) / (6.0 * math.sqrt(math.pi))


def magnitude(value, unit: str):
    """Canonical magnitude of a generated value (None if it is not a finite quantity)."""
    if isinstance(value, bool) or value is None:
        return None
    if isinstance(value, (int, float)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, str):
        for fmt, factor in UNIT_SPELLINGS.get(unit, ()):
            head, _, tail = fmt.partition("{}")
            if value.startswith(head) and value.endswith(tail) and len(value) > len(head) + len(tail):
                number = value[len(head):len(value) - len(tail)] if tail else value[len(head):]
                try:
                    x = float(number) / factor
                except ValueError:
                    continue
                return x if math.isfinite(x) else None
    return None


def generate_scene(chooser, shear_methods=(), mutation_probability: float = 0.6, kind: str | None = None) -> dict:
    """A case ``{"scene": dict, "mutations": [str], "planted": P_c or None}``.

    ``mutations`` lists what was done to the physical scene (empty: a plausible scene);
    ``planted`` is the known P_c of a fluid equilibrium of the unmutated planted scene.

    Parameters
    ----------
    chooser : RandomChooser or any object with ``choice(seq)``, ``real(lo, hi)``, ``chance(p)``
    shear_methods : tuple of str
        Methods allowed for mu > 0 (only available ones: :func:`available_shear_methods`).
    mutation_probability : float
        Chance of each further mutation (so 1, 2, 3 ... mutations with geometric odds).
    kind : "planted", "box" or None
        The kind of physical scene (:func:`physical_scene`); None: either, at random.
    """
    scene, planted = physical_scene(chooser, shear_methods, kind)
    applied = []
    while len(applied) < 4 and chooser.chance(mutation_probability):
        applied.append(mutate(chooser, scene, shear_methods))
    return {"scene": scene, "mutations": applied, "planted": None if applied else planted}


def generate_cases(count: int, seed: int = 0, shear_methods=None) -> list[dict]:
    """``count`` reproducible cases (see :func:`generate_scene`, plus ``"index"``) from ``seed``."""
    if shear_methods is None:
        shear_methods = available_shear_methods()
    cases = []
    for i in range(count):
        case = generate_scene(RandomChooser(f"{seed}:{i}"), shear_methods)
        cases.append({"index": i, **case})
    return cases


def available_shear_methods() -> tuple[str, ...]:
    """The registry's methods for a membrane with shear whose module this installation has."""
    return tuple(name for name, entry in REGISTRY.items() if not entry.fluid_only and entry.available())
