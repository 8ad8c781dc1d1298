"""Fuzzing: generate scenes across the whole input space, run them under a time limit, classify.

A solver people trust never returns a wrong number quietly. Every scene, however malformed, must
end in exactly one of

* a *verified* solution: every equilibrium passes :func:`check_equilibrium` (area and volume
  bookkeeping, the axial force balance along the free-region profile, Lcyl >= 0, the rim at
  r = rc, finite numbers everywhere in ``to_dict()``, the profile table and the JSON text), or
* a documented error: :class:`~femcapsule.errors.SceneError` (rejected, with the offending
  key), :class:`~femcapsule.errors.InfeasibleGeometry` or
  :class:`~femcapsule.errors.NotConverged`,

within a time limit. Anything else -- another exception type, a hang, a NaN or infinity, a
violated constraint, an empty solution list -- is a BUG.

Scenes are the TOML-level nested dicts of :meth:`femcapsule.Scene.from_dict` (strings with units
and numbers). :func:`generate_scene` builds one from a *chooser* (an object with ``choice``,
``real`` and ``chance`` methods), so the same generator serves a seeded
:class:`RandomChooser` here and a hypothesis-driven chooser in ``tests/test_fuzz.py`` (where
hypothesis shrinks failing scenes). A case starts from a physically plausible fluid capsule and
is then mutated with some probability: a value replaced by zero, a negative, NaN, infinity, a
huge or tiny number, the wrong unit, a bool, a list or a table; a key dropped or an unknown one
added; a whole table replaced; a value rescaled by up to 1e+-12 (valid input far from the
usual range); the solver and output tables filled with valid or invalid settings.

Command line (prints a markdown table of outcomes)::

    python -m femcapsule.fuzzing --cases 2000 --seed 0 [--time-limit 20] [--show 10]
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import math
import random
import signal
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from .errors import InfeasibleGeometry, NotConverged, SceneError

OUTCOMES = ("solved", "rejected", "infeasible", "not_converged", "unavailable", "bug")
# relative tolerances per method: (bookkeeping of area and volume, pointwise balances at the
# solver's nodes, pointwise balances at every profile sample)
TOLERANCES = {
    "cmc": (1e-9, 1e-9, 1e-9),        # closed form, exact to ~1e-13
    "shooting": (1e-8, 1e-8, 1e-8),   # Newton tol 1e-10, integrator rtol 1e-12
    "bvp": (1e-7, 1e-7, 1e-7),
    # fe: the volume is the discrete constraint (exact to Newton tolerance) and the axial force is
    # conserved exactly at element vertices (fe.py docstring); between vertices the profile carries
    # the discretisation error (seen up to 5e-2 with 32 P2 elements next to a small contact), so
    # only gross errors are caught there
    "fe": (1e-9, 1e-8, 1e-1),
}
FLUID_TOLERANCE = TOLERANCES["cmc"][0]
PLANTED_TOLERANCE = 1e-6  # relative distance of a planted P_c from a returned one
SHEAR_METHODS = ("fe", "shooting", "bvp")


# ----------------------------------------------------------------------------------------------
# choosers: where the random decisions come from
# ----------------------------------------------------------------------------------------------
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


# ----------------------------------------------------------------------------------------------
# scene generation
# ----------------------------------------------------------------------------------------------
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
# nonsense of every type; TOML-representable unless noted in NOT_TOML
NONSENSE = (0, 0.0, -1.0, -2.5, float("nan"), float("inf"), float("-inf"), 1e300, -1e300, 1e-300, 1e-320,
            1e30, 1e-30, 2**63 - 1, -(2**63), True, False, [1, 2], [], {"value": 1}, "", "abc", "nan um",
            "inf um", "-3 um", "1e400 um", "0", "1 2 3", "2**2**40", "um", "3 parsec", None, 10**400)


def _not_toml(value) -> bool:
    """Values a TOML document cannot hold (tested through from_dict only)."""
    if value is None:
        return True
    if isinstance(value, int) and not isinstance(value, bool):
        return not -(2**63) <= value < 2**63
    if isinstance(value, (list, tuple)):
        return any(_not_toml(v) for v in value)
    if isinstance(value, dict):
        return any(_not_toml(v) for v in value.values())
    return False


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
    ``kind`` = "planted" or "box" forces the kind (default: chosen at random).
    """
    radius = chooser.real(0.8, 4.0)
    planted = None
    if kind == "planted" or kind is None and chooser.chance(0.5):
        from .cmc import rim_parameter, unduloid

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
        area = 2 * math.pi + 2 * math.pi * lcyl + float(rim["area"]) + 2 * math.pi * rs * h
        volume = 2 * math.pi / 3 + math.pi * lcyl + float(rim["volume"]) - math.pi * h * h * (3 * rs - h) / 3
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
    if chooser.chance(0.2):
        scene["capsule"]["bending_modulus"] = _spell(chooser, 10.0 ** chooser.real(-21.0, -17.0), "J")
    if solver:
        scene["solver"] = solver
    return scene, planted


SOLVER_VALUES = {
    "method": ("auto", "cmc", "fe", "shooting", "bvp", "newton", "", 1, True),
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
        magnitude = _magnitude(current, unit)
        if magnitude is None:
            magnitude = 1.0
        exponent = chooser.choice((-12, -9, -6, -3, -1, 1, 3, 6, 9, 12, 100, -100, 300, -300))
        scaled = magnitude * 10.0**exponent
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
    cap, pip, sph, con = (scene.get(t) for t in ("capsule", "pipette", "sphere", "contact"))
    if not all(isinstance(t, dict) for t in (cap, pip, sph, con)):
        return "edge (skipped)"
    rp = _magnitude(pip.get("radius"), "um")
    dp = _magnitude(sph.get("diameter"), "um")
    area = _magnitude(cap.get("area"), "um^2")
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


def _magnitude(value, unit: str):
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
        Methods allowed for mu > 0 (only those importable should be passed).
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
    """The numerical methods whose module exists in this installation."""
    from .solve import REGISTRY

    return tuple(m for m in SHEAR_METHODS if REGISTRY[m].available())


# ----------------------------------------------------------------------------------------------
# TOML text of a scene dict (tomllib only reads)
# ----------------------------------------------------------------------------------------------
def toml_text(scene: dict) -> str | None:
    """The TOML document of ``scene``, or None if TOML cannot represent it (None, huge ints...)."""
    if not isinstance(scene, dict) or _not_toml(scene):
        return None
    lines = []
    for table, body in scene.items():
        if isinstance(body, dict):
            lines.append(f"[{_toml_key(table)}]")
            lines += [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in body.items()]
        else:
            lines.insert(0, f"{_toml_key(table)} = {_toml_value(body)}")  # top-level keys first
    return "\n".join(lines) + "\n"


def _toml_key(key) -> str:
    key = str(key)
    if key and all(c.isascii() and (c.isalnum() or c in "_-") for c in key):
        return key
    return json.dumps(key)


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        text = repr(value)
        return text if any(c in text for c in ".en") else text + ".0"
    if isinstance(value, str):
        return json.dumps(value)  # JSON string escapes are valid TOML basic-string escapes
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in value.items()) + "}"
    raise TypeError(f"no TOML form for {type(value).__name__}")


# ----------------------------------------------------------------------------------------------
# verification of a returned solution
# ----------------------------------------------------------------------------------------------
def non_finite_paths(document, path: str = "") -> list[str]:
    """Paths (``a.b[3]``) of NaN or infinite numbers anywhere in a nested dict/list/array."""
    bad = []
    if isinstance(document, dict):
        for k, v in document.items():
            bad += non_finite_paths(v, f"{path}.{k}" if path else str(k))
    elif isinstance(document, (list, tuple)):
        for i, v in enumerate(document):
            bad += non_finite_paths(v, f"{path}[{i}]")
    elif isinstance(document, np.ndarray):
        if document.dtype.kind in "fc" and not np.all(np.isfinite(document)):
            bad.append(f"{path}[{int(np.flatnonzero(~np.isfinite(document))[0])}]")
        elif document.dtype.kind == "O":
            bad += non_finite_paths(list(document), path)
    elif isinstance(document, (float, np.floating)) and not isinstance(document, bool):
        if not math.isfinite(document):
            bad.append(path)
    return bad


def check_equilibrium(eq, tol: float, node_tol: float | None = None, sample_tol: float | None = None) -> list[str]:
    """Violated constraints of one Equilibrium (empty list: verified).

    ``tol`` is the relative tolerance of the bookkeeping identities; the pointwise balances hold
    to ``node_tol`` at the solver's nodes (for "fe": the element vertices, recognised when the
    free region has ``elements * order + 1`` samples) and to ``sample_tol`` at every sample
    (both default to ``tol``).

    Checks (dimensionless, scales in brackets):

    * area: cap_area + 2 pi Lcyl + free_area + contact_area = A [A]; the profile's material
      coordinate ends the cap at a_cap, starts the free region at a_t and ends it at a_rim [A];
    * volume: cap + pi Lcyl + free - indent = V [sum of the magnitudes of the terms];
    * Lcyl >= -tol A, P_c > -1 (else no equilibrium exists);
    * axial force balance: r tau_m sin(theta) = P_c r^2 + 1 at every free-region sample and
      tau_m sin(theta) = (P_c + 1) r at every cap sample [|P_c| r^2 + 1, |P_c + 1| (r + 1)];
    * the free region starts on the wall (r = 1, theta = pi/2) and ends at r = rc with the
      reported rim angle and rim tension [1, 1 + |tau_rim|];
    * kinematics: lambda_m lambda_phi = 1, lambda_phi = r / r0(a) where r0 > 1e-3;
    * shear law on the free region: tau_m - tau_phi = mu (lambda_m^2 - lambda_phi^2);
    * every number in to_dict() and profile_table() finite, json_text() succeeds.
    """
    from .outputs import json_text
    from .result import CAP, FREE

    p = eq.problem
    bad = []

    def close(name, value, target, scale):
        value, target = float(value), float(target)
        if not (math.isfinite(value) and abs(value - target) <= tol * max(float(scale), 1e-300)):
            bad.append(f"{name}: {value!r} != {target!r} (tolerance {tol:g} x {float(scale):.3g})")

    try:
        doc = eq.to_dict()
        bad += [f"non-finite to_dict() value at {k}" for k in non_finite_paths(doc)]
        json_text(doc)
    except Exception as exc:  # a bug by definition: report it, keep checking the rest
        bad.append(f"to_dict()/json_text() raised {type(exc).__name__}: {exc}")
    try:
        bad += [f"non-finite profile_table() value at {k}" for k in non_finite_paths(eq.profile_table())]
    except Exception as exc:
        bad.append(f"profile_table() raised {type(exc).__name__}: {exc}")

    area = p.area
    lcyl = eq.cylinder_length
    close("area bookkeeping", eq.cap_area + 2 * math.pi * lcyl + eq.free_area + p.contact_area, area, area)
    vol_terms = (eq.cap_volume, math.pi * lcyl, eq.free_volume, p.indent_volume, p.volume)
    close("volume bookkeeping", eq.total_volume, p.volume, sum(abs(v) for v in vol_terms))
    if not lcyl >= -tol * area:
        bad.append(f"Lcyl = {lcyl!r} < 0: the capsule does not seal")
    pc = eq.internal_pressure_ratio
    if not pc > -1.0:
        bad.append(f"P_c = {pc!r} <= -1: no equilibrium exists there")

    prof = eq.profile
    free = prof.select(FREE)
    cap = prof.select(CAP)
    if free.a.size < 2:
        bad.append("profile has fewer than 2 free-region samples")
        return bad
    node_tol = tol if node_tol is None else node_tol
    sample_tol = tol if sample_tol is None else sample_tol
    elements, order = eq.info.get("elements"), eq.info.get("order")
    step = order if (isinstance(elements, int) and isinstance(order, int) and order > 0
                     and free.a.size == elements * order + 1) else 1

    def balance(name, residual, scale_):
        ratio = np.abs(residual) / scale_
        for where, limit, picked in (("nodes", node_tol, ratio[::step]), ("samples", sample_tol, ratio)):
            if not np.all(picked <= limit):
                i = int(np.nanargmax(np.where(np.isfinite(ratio), ratio, np.inf)))
                bad.append(f"axial force balance in the {name} violated at the {where}: relative residual "
                           f"{ratio[i]:.3g} > {limit:g} at sample {i} of {ratio.size}")
                return

    with np.errstate(all="ignore"):
        axial = free.r * free.tau_m * np.sin(free.theta) - (pc * free.r**2 + 1.0)
        balance("free region", axial, np.abs(pc) * free.r**2 + 1.0)
        if cap.a.size:
            axial_cap = cap.tau_m * np.sin(cap.theta) - (pc + 1.0) * cap.r
            balance("cap", axial_cap, abs(pc + 1.0) * (cap.r + 1.0))
            close("a at the end of the cap", cap.a[-1], eq.cap_area, area)
        close("a where the free region leaves the wall", free.a[0], eq.wall_exit, area)
        close("a at the rim", free.a[-1], p.rim_area, area)
        close("r where the free region leaves the wall", free.r[0], 1.0, 1.0)
        close("theta where the free region leaves the wall", free.theta[0], math.pi / 2, 1.0)
        close("r at the rim", free.r[-1], p.contact_radius, 1.0)
        close("theta at the rim", free.theta[-1], eq.rim_angle, 1.0)
        close("tau_m at the rim", free.tau_m[-1], eq.rim_tension, 1.0 + abs(eq.rim_tension))
        close("z at the rim", free.z[-1], eq.cap_length + lcyl + eq.free_length,
              1.0 + abs(eq.cap_length) + abs(lcyl) + abs(eq.free_length))
        if not np.all(np.abs(prof.lambda_m * prof.lambda_phi - 1.0) <= tol):
            bad.append("lambda_m lambda_phi != 1 (area incompressibility)")
        r0 = p.reference.radius(free.a)
        ok = r0 > 1e-3
        if np.any(ok) and not np.all(np.abs(free.lambda_phi[ok] - free.r[ok] / r0[ok]) <= tol * free.lambda_phi[ok]):
            bad.append("lambda_phi != r / r0(a) in the free region")
        shear = free.tau_m - free.tau_phi - p.mu * (free.lambda_m**2 - free.lambda_phi**2)
        shear_scale = np.abs(free.tau_m) + p.mu * (free.lambda_m**2 + free.lambda_phi**2)
        if not np.all(np.abs(shear) <= node_tol * shear_scale):
            bad.append(f"shear law violated in the free region: max residual {np.max(np.abs(shear)):.3g}")
    return bad


def check_result(result) -> list[str]:
    """Violations of every equilibrium in ``result`` (tolerance by method), plus list invariants."""
    from .outputs import json_text

    if not result.solutions:
        return ["solve() returned no equilibria instead of raising InfeasibleGeometry"]
    tols = TOLERANCES.get(result.method, (1e-7, 1e-7, 1e-7))
    bad = []
    for i, eq in enumerate(result.solutions):
        bad += [f"solution {i}: {v}" for v in check_equilibrium(eq, *tols)]
    areas = [eq.free_area for eq in result.solutions]
    if areas != sorted(areas):
        bad.append("solutions not ordered by free area")
    try:
        doc = result.to_dict()
        bad += [f"non-finite Result.to_dict() value at {k}" for k in non_finite_paths(doc)]
        json_text(doc)
    except Exception as exc:
        bad.append(f"Result.to_dict()/json_text() raised {type(exc).__name__}: {exc}")
    return bad


# ----------------------------------------------------------------------------------------------
# running and classifying
# ----------------------------------------------------------------------------------------------
class CaseTimeout(BaseException):
    """Raised inside a case that overran its time limit (a BaseException so solvers' broad
    ``except Exception`` handlers cannot swallow it)."""


@contextlib.contextmanager
def time_limit(seconds: float | None):
    """Raise CaseTimeout in the block after ``seconds`` of wall time (SIGALRM; POSIX main thread).

    Where SIGALRM is unavailable (Windows, non-main thread) the block runs without a limit.
    A C routine that never returns to Python cannot be interrupted this way.
    """
    usable = (seconds and hasattr(signal, "setitimer")
              and threading.current_thread() is threading.main_thread())
    if not usable:
        yield
        return

    def expire(signum, frame):
        raise CaseTimeout(f"time limit of {seconds:g} s exceeded")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


@dataclass
class Outcome:
    """How one case ended.

    kind : one of OUTCOMES; key : the SceneError key (rejected) or the bug's exception type;
    message : first line of the error or of the first violation; method : the solver used (solved);
    solutions : number of equilibria; violations : failed checks (kind "bug" if any);
    seconds : wall time.
    """

    kind: str
    key: str | None = None
    error: str | None = None
    message: str = ""
    method: str | None = None
    solutions: int = 0
    violations: list = field(default_factory=list)
    seconds: float = 0.0
    planted: str | None = None   # "found" / "missed" for a planted fluid case, else None


def classify(exc: BaseException) -> Outcome:
    """The Outcome of a case that raised ``exc``."""
    name = type(exc).__name__
    text = (str(exc).splitlines() or [""])[0]
    if isinstance(exc, SceneError):
        return Outcome("rejected", key=exc.key, error=name, message=text)
    if isinstance(exc, InfeasibleGeometry):
        return Outcome("infeasible", error=name, message=text)
    if isinstance(exc, NotConverged):
        return Outcome("not_converged", error=name, message=text)
    if isinstance(exc, ModuleNotFoundError) and (exc.name or "").startswith("femcapsule."):
        # a method listed in scene.METHODS whose module is not written yet
        return Outcome("unavailable", key=exc.name, error=name, message=text)
    if isinstance(exc, CaseTimeout):
        return Outcome("bug", key="timeout", error=name, message=text)
    return Outcome("bug", key=name, error=name, message=text)


def run_case(scene_dict: dict, time_limit_s: float | None = 20.0, planted: float | None = None) -> Outcome:
    """``Scene.from_dict`` then ``solve`` then :func:`check_result`, under a time limit.

    With ``planted`` (the known P_c of a planted fluid scene) the outcome records whether an
    equilibrium with that P_c (relative PLANTED_TOLERANCE) was returned. Never raises (except
    KeyboardInterrupt); every ending is an Outcome.
    """
    from .scene import Scene
    from .solve import solve

    start = time.perf_counter()
    try:
        with time_limit(time_limit_s):
            result = solve(Scene.from_dict(copy.deepcopy(scene_dict)))
            violations = check_result(result)
    except KeyboardInterrupt:
        raise
    except BaseException as exc:  # noqa: BLE001 -- classifying every ending is the point
        out = classify(exc)
        out.seconds = time.perf_counter() - start
        out.planted = None if planted is None else "missed"
        return out
    seconds = time.perf_counter() - start
    found = None
    if planted is not None:
        found = "found" if any(abs(eq.internal_pressure_ratio - planted) <= PLANTED_TOLERANCE * planted
                               for eq in result.solutions) else "missed"
    if violations:
        return Outcome("bug", key="wrong result", error="violation", message=violations[0], method=result.method,
                       solutions=len(result.solutions), violations=violations, seconds=seconds, planted=found)
    return Outcome("solved", method=result.method, solutions=len(result.solutions), seconds=seconds, planted=found)


def run_cases(cases, time_limit_s: float | None = 20.0, progress=None) -> list[Outcome]:
    """:func:`run_case` over ``cases`` (dicts from :func:`generate_cases`)."""
    outcomes = []
    for i, case in enumerate(cases):
        outcomes.append(run_case(case["scene"], time_limit_s, case.get("planted")))
        if progress:
            progress(i, case, outcomes[-1])
    return outcomes


def markdown_table(outcomes, cases=None, show: int = 10) -> str:
    """Markdown summary: counts per outcome, rejections by key, bugs by kind with examples."""
    n = len(outcomes)
    counts = Counter(o.kind for o in outcomes)
    pct = lambda k: f"{100.0 * k / n:.1f} %" if n else "-"  # noqa: E731
    lines = ["| outcome | detail | cases | share |", "| --- | --- | ---: | ---: |",
             f"| **tried** | | {n} | 100 % |"]
    solved = [o for o in outcomes if o.kind == "solved"]
    lines.append(f"| **solved** (all checks passed) | | {len(solved)} | {pct(len(solved))} |")
    for method, k in sorted(Counter(o.method for o in solved).items()):
        eqs = sum(o.solutions for o in solved if o.method == method)
        lines.append(f"| | method {method} ({eqs} equilibria) | {k} | {pct(k)} |")
    rejected = [o for o in outcomes if o.kind == "rejected"]
    lines.append(f"| **rejected** (SceneError) | | {len(rejected)} | {pct(len(rejected))} |")
    for key, k in sorted(Counter(o.key for o in rejected).items(), key=lambda kv: (-kv[1], str(kv[0]))):
        lines.append(f"| | key `{key}` | {k} | {pct(k)} |")
    for kind, title in (("infeasible", "InfeasibleGeometry"), ("not_converged", "NotConverged"),
                        ("unavailable", "method module not written yet")):
        lines.append(f"| **{kind}** ({title}) | | {counts[kind]} | {pct(counts[kind])} |")
    bugs = [o for o in outcomes if o.kind == "bug"]
    lines.append(f"| **BUG** | | {len(bugs)} | {pct(len(bugs))} |")
    for key, k in sorted(Counter(o.key for o in bugs).items(), key=lambda kv: -kv[1]):
        lines.append(f"| | {key} | {k} | {pct(k)} |")
    if bugs and show:
        lines += ["", "First bug cases (index: kind: message):", ""]
        shown = 0
        for i, o in enumerate(outcomes):
            if o.kind == "bug" and shown < show:
                mutations = f" [{'; '.join(cases[i]['mutations'])}]" if cases else ""
                lines.append(f"- {cases[i]['index'] if cases else i}: {o.key}: {o.message[:160]}{mutations}")
                shown += 1
    planted = [o for o in outcomes if o.planted]
    if planted:
        found = sum(o.planted == "found" for o in planted)
        lines += ["", f"Planted fluid equilibria (unmutated planted scenes, P_c known): {found} of {len(planted)} "
                      f"recovered to {PLANTED_TOLERANCE:g} relative."]
        missed = [(i, o) for i, o in enumerate(outcomes) if o.planted == "missed"]
        for i, o in missed[:show]:
            lines.append(f"- missed {cases[i]['index'] if cases else i}: planted P_c = "
                         f"{cases[i]['planted'] if cases else '?'}: {o.kind} {o.message[:120]}")
    slow = max(outcomes, key=lambda o: o.seconds) if outcomes else None
    if slow is not None:
        lines += ["", f"Slowest case: {slow.seconds:.2f} s ({slow.kind}); total "
                      f"{sum(o.seconds for o in outcomes):.1f} s."]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m femcapsule.fuzzing", description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=2000, help="number of generated scenes")
    parser.add_argument("--seed", type=int, default=0, help="seed of the generator (same seed, same cases)")
    parser.add_argument("--time-limit", type=float, default=20.0, help="seconds per case before it counts as a hang")
    parser.add_argument("--show", type=int, default=10, help="bug cases to list under the table")
    parser.add_argument("--no-shear", action="store_true", help="generate fluid scenes only")
    parser.add_argument("--dump", help="write the bug cases (scene dicts, as JSON lines) to this file")
    args = parser.parse_args(argv)
    methods = () if args.no_shear else available_shear_methods()
    cases = generate_cases(args.cases, args.seed, methods)
    outcomes = run_cases(cases, args.time_limit)
    print(f"femcapsule fuzzing: {args.cases} cases, seed {args.seed}, time limit {args.time_limit:g} s per case, "
          f"shear methods: {', '.join(methods) or 'none'}\n")
    print(markdown_table(outcomes, cases, args.show))
    if args.dump:
        with open(args.dump, "w", encoding="utf-8") as fh:
            for case, o in zip(cases, outcomes):
                if o.kind == "bug":
                    fh.write(json.dumps({"case": case, "outcome": o.__dict__}, default=repr) + "\n")
    return 1 if any(o.kind == "bug" for o in outcomes) else 0


if __name__ == "__main__":
    sys.exit(main())
