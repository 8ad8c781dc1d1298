"""Scenes: one configuration of capsule, pipette, sphere and contact, with units.

A scene is a TOML file::

    [capsule]
    area = "135 um^2"
    volume = "130 um^3"
    shear_modulus = "0 mN/m"     # 0 = fluid membrane
    reference = "sphere"          # stress-free shape: "sphere" or "biconcave"
    [pipette]
    radius = "2.5 um"
    suction = "100 dyn/cm^2"
    [sphere]
    diameter = "6.0 um"
    [contact]
    diameter = "3.0 um"

Every dimensional value is a number in the canonical unit or a string with units parsed by pint.
Canonical units: um, um^2, um^3, Pa, mN/m (and J for the optional bending modulus). Optional
tables: ``[solver]`` (method, discretisation) and ``[output]`` (what to write, where); see
``SOLVER_KEYS`` and ``OUTPUT_KEYS``. Every malformed input raises :class:`SceneError` with a
one-line message naming the key and the allowed range.
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from .errors import SceneError
from .geometry import Problem, sphere_volume_for_area

# key -> (canonical unit, pint dimensionality, description)
QUANTITY_KEYS = {
    ("capsule", "area"): ("um^2", "membrane area A"),
    ("capsule", "volume"): ("um^3", "enclosed volume V"),
    ("capsule", "shear_modulus"): ("mN/m", "membrane shear modulus mu"),
    ("capsule", "bending_modulus"): ("J", "bending modulus kappa (0: no bending stiffness)"),
    ("pipette", "radius"): ("um", "pipette inner radius Rp"),
    ("pipette", "suction"): ("Pa", "suction pressure Pp"),
    ("sphere", "diameter"): ("um", "test sphere diameter Dp"),
    ("contact", "diameter"): ("um", "contact diameter Dc"),
}
REQUIRED = [k for k in QUANTITY_KEYS if k != ("capsule", "bending_modulus")] + [("capsule", "shear_modulus")]
OPTIONAL_CAPSULE = {"reference": "sphere", "bending_modulus": 0.0}
# a scene without bending stiffness (bending_modulus 0) still has its validity checked against the
# bending stiffness of a red cell: the "bending not negligible" warning uses this modulus
CHECK_BENDING_MODULUS = 1e-19
METHODS = ("auto", "cmc", "fe", "shooting", "bvp")
SOLVER_KEYS = {
    "method": METHODS,
    "order": (1, 2, 3, 4),    # the Lagrange orders of femcapsule.fe (fe.discretization.ORDERS)
    "elements": "integer >= 2",
    "cap": ("free", "hemisphere"),
    "tolerance": "number in (0, 1e-3]",
    "variant": ("full", "pressureless"),
    "stability": "true/false: energy, energy release rate and stability of every equilibrium",
}
OUTPUT_KEYS = {
    "directory": "path",
    "profile": "true/false: write profile CSV",
    "summary": "true/false: write summary JSON",
    "mesh": "file name of a VTK/XDMF mesh (vtu, vtk, xdmf) or empty",
    "divisions": "integer >= 8",
    "cell": ("quad", "triangle"),
    "png": "file name of a 3D rendering or empty",
    "profile_png": "file name of a meridian plot or empty",
}
TABLES = {"capsule", "pipette", "sphere", "contact", "solver", "output"}

_ureg = None


def _units():
    """The pint registry, created on first use (pint takes ~0.3 s to import)."""
    global _ureg
    if _ureg is None:
        import pint

        _ureg = pint.UnitRegistry()
        _ureg.define("micron = micrometer")
    return _ureg


def unit_registry():
    """The package's pint UnitRegistry (for Quantities returned by ``Equilibrium.quantity``)."""
    return _units()


def convert_quantity(value: float, unit: str, to: str, key: str) -> float:
    """``value`` in ``unit`` converted to the unit ``to`` (pint); SceneError naming ``key`` for an
    unknown unit or one of another dimension."""
    if _BAD_POWER.search(to) or len(to) > 60:
        raise SceneError(f"{key}: cannot read the unit {to!r} (use small integer powers, e.g. um^2)", key)
    ureg = _units()
    try:
        return float(ureg.Quantity(value, unit).to(to.replace("µ", "u").replace("μ", "u")).magnitude)
    except Exception as exc:
        if type(exc).__name__ == "DimensionalityError":
            raise SceneError(f"{key}: cannot express {unit} in {to!r} (another dimension)", key) from None
        raise SceneError(f"{key}: unknown unit {to!r} (example: \"{unit}\")", key) from None


def parse_quantity(value, unit: str, key: str) -> float:
    """``value`` (number in ``unit`` or string with units) as a float in ``unit``.

    Raises SceneError naming ``key`` for text that is not a quantity, a wrong dimension, or a
    non-finite value.
    """
    if isinstance(value, bool) or not isinstance(value, (int, float, str)):
        raise SceneError(f"{key}: expected a number in {unit} or a string with units, got {value!r}", key)
    if isinstance(value, str):
        number = _parse_text(value, unit, key)
        plain = _NUMBER.match(value) is not None and not _NUMBER.match(value).group(2)
    else:
        try:
            number = float(value)
        except OverflowError:
            raise SceneError(f"{key}: value {value!r} is out of the floating-point range", key) from None
        plain = True
    if not math.isfinite(number):
        raise SceneError(f"{key}: value must be finite, got {value!r}", key)
    if plain:
        check_plain_number(number, unit, key)
    return number


# a plain number for a length-like key whose length scale is below this (um) is not a size of
# this model (0.1 nm); if it reads as a plausible size in SI units, it was meant in metres
_IMPLAUSIBLE_LENGTH_UM = 1e-4
_PLAUSIBLE_SI_LENGTH_UM = (1e-2, 1e4)
_LENGTH_POWERS = {"um": 1, "um^2": 2, "um^3": 3}


def check_plain_number(number: float, unit: str, key: str) -> None:
    """SceneError for a plain number (no unit) that is far outside any plausible size but reads as
    one in SI units: ``radius = 2.5e-6`` gives "did you mean 2.5e-6 m = 2.5 um? plain numbers are
    in um". Only lengths, areas and volumes (um, um^2, um^3) are checked: a length scale below
    0.1 nm whose value in metres is 10 nm to 1 cm."""
    power = _LENGTH_POWERS.get(unit)
    if power is None or not number > 0:
        return
    scale = number ** (1.0 / power)
    si_um = number * 1e6**power
    if scale < _IMPLAUSIBLE_LENGTH_UM and _PLAUSIBLE_SI_LENGTH_UM[0] <= si_um ** (1.0 / power) <= _PLAUSIBLE_SI_LENGTH_UM[1]:
        si_unit = {1: "m", 2: "m^2", 3: "m^3"}[power]
        raise SceneError(f"{key} = {number:g} {unit} is implausibly small: did you mean {number:g} {si_unit} = "
                         f"{si_um:.6g} {unit}? plain numbers are in {unit} (or write the unit: \"{si_um:.6g} {unit}\")",
                         key)


# a number (no expressions: pint would evaluate "2**2**40" for ever) followed by a unit
_NUMBER = re.compile(r"^\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?|[-+]?(?:nan|inf|infinity))\s*(.*?)\s*$",
                     re.IGNORECASE)
# powers in a unit: small integer exponents only, no power of a power
_BAD_POWER = re.compile(r"(\*\*|\^)\s*[-+(]?\s*(\d{3,}|\d+(\.\d*)?\s*\)?\s*(\*\*|\^))")


def _parse_text(value: str, unit: str, key: str) -> float:
    """A string "<number> <unit>" (or a bare number: the canonical unit) in ``unit``."""
    text = value.replace("µ", "u").replace("μ", "u")
    match = _NUMBER.match(text)
    if not match:
        raise SceneError(f"{key}: cannot read {value!r} as a quantity (expected a number and a unit, "
                         f"e.g. \"2.5 um\")", key)
    number, unit_text = float(match.group(1)), match.group(2)
    if not unit_text:
        return number
    if _BAD_POWER.search(unit_text) or len(unit_text) > 60:
        raise SceneError(f"{key}: cannot read the unit {unit_text!r} (use small integer powers, e.g. um^2)", key)
    ureg = _units()
    try:
        q = ureg.Quantity(1.0, unit_text)
        factor = float(q.to(unit).magnitude)
    except Exception as exc:
        if type(exc).__name__ == "DimensionalityError":
            dims = ureg.Quantity(1.0, unit_text).dimensionality
            raise SceneError(
                f"{key}: {value!r} has units of {dims}, expected a quantity convertible to {unit}", key) from None
        raise SceneError(f"{key}: cannot read {value!r} as a quantity (unknown unit {unit_text!r}; "
                         f"example: \"2.5 um\")", key) from None
    return number * factor


@dataclass(frozen=True)
class SolverSettings:
    """``[solver]`` table: which method and how finely."""

    method: str = "auto"
    order: int = 2
    elements: int = 64
    cap: str = "free"
    tolerance: float | None = None  # None: each method's own default
    variant: str = "full"
    # false skips the energy/stability analysis (~5-25 ms of CPU time per equilibrium): for large sweeps
    stability: bool = True


@dataclass(frozen=True)
class OutputSettings:
    """``[output]`` table: what ``femcapsule run`` writes, and where."""

    directory: str = "femcapsule-out"
    profile: bool = True
    summary: bool = True
    mesh: str = ""
    divisions: int = 64
    cell: str = "quad"
    png: str = ""
    profile_png: str = ""


@dataclass(frozen=True)
class Scene:
    """A validated configuration in canonical units (um, um^2, um^3, Pa, mN/m, J)."""

    area: float
    volume: float
    shear_modulus: float
    pipette_radius: float
    suction: float
    sphere_diameter: float
    contact_diameter: float
    reference: str = "sphere"
    bending_modulus: float = 0.0
    solver: SolverSettings = field(default_factory=SolverSettings)
    output: OutputSettings = field(default_factory=OutputSettings)
    source: str = ""

    def __post_init__(self):
        self.validate()

    # ---- construction ----------------------------------------------------------------
    @classmethod
    def from_toml(cls, path) -> "Scene":
        """Read and validate a TOML scene file."""
        return cls.from_dict(read_toml(path, "scene"), source=str(path))

    @classmethod
    def default(cls) -> "Scene":
        """The embedded default scene (the red cell of the seed, shipped with the package)."""
        text = resources.files("femcapsule").joinpath("data/default.toml").read_text(encoding="utf-8")
        import tomllib

        return cls.from_dict(tomllib.loads(text), source="<default>")

    @classmethod
    def from_dict(cls, data: dict, source: str = "") -> "Scene":
        """Validate a parsed TOML document (nested dicts) into a Scene."""
        if not isinstance(data, dict):
            raise SceneError("scene must be a table of tables", "scene")
        for table in data:
            if table not in TABLES:
                raise SceneError(f"unknown table [{table}]; allowed: {', '.join(sorted(TABLES))}", table)
            if not isinstance(data[table], dict):
                raise SceneError(f"[{table}] must be a table", table)
        values = {}
        allowed = {t: {k for (tt, k) in QUANTITY_KEYS if tt == t} for t in ("capsule", "pipette", "sphere", "contact")}
        allowed["capsule"] |= {"reference"}
        for table, keys in allowed.items():
            for key in data.get(table, {}):
                if key not in keys:
                    raise SceneError(
                        f"unknown key {table}.{key}; allowed in [{table}]: {', '.join(sorted(keys))}", f"{table}.{key}"
                    )
        for (table, key), (unit, what) in QUANTITY_KEYS.items():
            name = f"{table}.{key}"
            if key not in data.get(table, {}):
                if (table, key) == ("capsule", "bending_modulus"):
                    continue
                raise SceneError(f"missing key {name} ({what}, in {unit})", name)
            values[name] = parse_quantity(data[table][key], unit, name)
        reference = data.get("capsule", {}).get("reference", "sphere")
        solver = _settings(SolverSettings, data.get("solver", {}), "solver", SOLVER_KEYS)
        output = _settings(OutputSettings, data.get("output", {}), "output", OUTPUT_KEYS)
        return cls(
            area=values["capsule.area"],
            volume=values["capsule.volume"],
            shear_modulus=values["capsule.shear_modulus"],
            reference=reference,
            bending_modulus=values.get("capsule.bending_modulus", OPTIONAL_CAPSULE["bending_modulus"]),
            pipette_radius=values["pipette.radius"],
            suction=values["pipette.suction"],
            sphere_diameter=values["sphere.diameter"],
            contact_diameter=values["contact.diameter"],
            solver=solver,
            output=output,
            source=source,
        )

    def replace(self, **changes) -> "Scene":
        """A new validated scene with some values changed, e.g. ``replace(contact_diameter=2.5)``.

        Values are numbers in the canonical units or strings with units (``volume="120 um^3"``);
        ``solver`` and ``output`` take a dict of the keys of those tables (``solver={"method": "fe"}``)
        or a SolverSettings / OutputSettings. Raises SceneError naming the key for an unknown key
        (with the allowed keys) or a value out of its range.
        """
        allowed = [f.name for f in dataclasses.fields(self)]
        for key in changes:
            if key not in allowed:
                import difflib

                close = difflib.get_close_matches(key, allowed, n=1)
                hint = f" (did you mean {close[0]}?)" if close else ""
                raise SceneError(f"Scene.replace: unknown key {key!r}{hint}; allowed keys: {', '.join(allowed)}", key)
        for name, (table, unit) in _FIELD_QUANTITIES.items():
            if isinstance(changes.get(name), str):
                changes[name] = parse_quantity(changes[name], unit, f"{table}.{_TOML_NAMES.get(name, name)}")
        for name, cls, keys in (("solver", SolverSettings, SOLVER_KEYS), ("output", OutputSettings, OUTPUT_KEYS)):
            value = changes.get(name)
            if isinstance(value, dict):
                changes[name] = dataclasses.replace(getattr(self, name), **_checked(cls, value, name, keys))
            elif value is not None and not isinstance(value, cls):
                raise SceneError(f"Scene.replace: {name} must be a dict of [{name}] keys or a {cls.__name__}, "
                                 f"got {value!r}", name)
        return dataclasses.replace(self, **changes)

    # ---- validation ------------------------------------------------------------------
    def validate(self) -> None:
        """Check ranges; raises SceneError naming the key and its allowed range."""
        for name, value, unit in (
            ("capsule.area", self.area, "um^2"),
            ("capsule.volume", self.volume, "um^3"),
            ("pipette.radius", self.pipette_radius, "um"),
            ("pipette.suction", self.suction, "Pa"),
            ("sphere.diameter", self.sphere_diameter, "um"),
            ("contact.diameter", self.contact_diameter, "um"),
            ("capsule.bending_modulus", self.bending_modulus, "J"),
        ):
            _finite(name, value)
            if name == "capsule.bending_modulus":
                if value < 0:
                    raise SceneError(f"{name} = {value:g} {unit}: allowed range is >= 0", name)
            elif not value > 0:
                raise SceneError(f"{name} = {value:g} {unit}: must be positive (allowed range > 0 {unit})", name)
        _finite("capsule.shear_modulus", self.shear_modulus)
        if self.shear_modulus < 0:
            raise SceneError(
                f"capsule.shear_modulus = {self.shear_modulus:g} mN/m: allowed range is >= 0 (0 = fluid)",
                "capsule.shear_modulus",
            )
        if self.reference not in ("sphere", "biconcave"):
            raise SceneError(
                f"capsule.reference = {self.reference!r}: allowed values are \"sphere\", \"biconcave\"",
                "capsule.reference",
            )
        if 0 < self.shear_modulus < 1e-15:
            raise SceneError(
                f"capsule.shear_modulus = {self.shear_modulus:g} mN/m: allowed range 0 (fluid) or 1e-15 to "
                f"1e6 mN/m", "capsule.shear_modulus")
        rp = self.pipette_radius
        # the dimensionless groups the solvers work with must be representable and meaningful
        for name, ratio, low, high, what in (
            ("contact.diameter", self.contact_diameter / rp, 2e-4, 2.0, "Dc / Rp"),
            ("capsule.area", self.area / rp / rp, 1e-6, 1e6, "A / Rp^2"),
            ("sphere.diameter", self.sphere_diameter / rp, 1e-6, 1e7, "Dp / Rp"),
            ("capsule.shear_modulus", self.shear_modulus / (self.suction * rp * 1e-3), 0.0, 1e9, "mu / (Pp Rp)"),
        ):
            if not (math.isfinite(ratio) and low <= ratio <= high) and not (name == "contact.diameter" and ratio >= 2):
                raise SceneError(
                    f"{name}: {what} = {ratio:.3g} is outside the range the model handles, [{low:g}, {high:g}]",
                    name)
        vmax = sphere_volume_for_area(self.area)
        if self.volume > vmax * (1 + 1e-12):
            raise SceneError(
                f"capsule.volume = {self.volume:.6g} um^3 exceeds the largest volume area {self.area:.6g} um^2 can "
                f"enclose (a sphere: {vmax:.6g} um^3); allowed range 0 < volume <= {vmax:.6g} um^3",
                "capsule.volume",
            )
        if self.contact_diameter >= 2 * self.pipette_radius:
            raise SceneError(
                f"contact.diameter = {self.contact_diameter:g} um must be smaller than the pipette diameter "
                f"2 Rp = {2 * self.pipette_radius:g} um (allowed range 0 < Dc < {2 * self.pipette_radius:g} um)",
                "contact.diameter",
            )
        # Dc = Dp written in other units can exceed Dp by a rounding error: that is still Dc = Dp
        if self.contact_diameter > self.sphere_diameter * (1 + 1e-12):
            raise SceneError(
                f"contact.diameter = {self.contact_diameter:g} um exceeds the sphere diameter "
                f"{self.sphere_diameter:g} um (allowed range 0 < Dc <= Dp)",
                "contact.diameter",
            )
        mesh = self.output.mesh
        if mesh and Path(mesh).suffix.lower() not in (".vtu", ".vtk", ".xdmf", ".xmf"):
            raise SceneError(f"output.mesh = {mesh!r}: the file name must end in .vtu, .vtk or .xdmf", "output.mesh")
        for key in ("png", "profile_png"):
            name = getattr(self.output, key)
            if name and Path(name).suffix.lower() != ".png":
                raise SceneError(f"output.{key} = {name!r}: the file name must end in .png", f"output.{key}")
        if self.solver.method == "cmc" and self.shear_modulus > 0:
            raise SceneError(
                "solver.method = \"cmc\" is the fluid solution and needs capsule.shear_modulus = 0; use \"fe\", "
                "\"shooting\" or \"bvp\" (or \"auto\") for a membrane with shear",
                "solver.method",
            )
        if self.solver.variant == "pressureless" and self.shear_modulus == 0:
            raise SceneError(
                "solver.variant = \"pressureless\" exists only with shear (capsule.shear_modulus > 0)", "solver.variant"
            )

    # ---- derived -----------------------------------------------------------------------
    @property
    def method(self) -> str:
        """The method "auto" resolves to: the exact fluid solver for a membrane with neither shear nor
        bending stiffness, finite elements otherwise."""
        if self.solver.method != "auto":
            return self.solver.method
        return "cmc" if self.shear_modulus == 0 and self.bending_modulus == 0 else "fe"

    def problem(self) -> Problem:
        """The dimensionless Problem (lengths / Rp, pressures / Pp, tensions / (Pp Rp / 2))."""
        rp, pp = self.pipette_radius, self.suction
        tension_scale = 0.5 * pp * rp * 1e-3  # mN/m
        rc = 0.5 * self.contact_diameter
        # B / rc^2 in mN/m: J / um^2 = 1e12 N/m = 1e15 mN/m
        # the validity check's threshold 8 B / rc^2 (B: the scene's modulus, or a red cell's when the
        # scene has none); kappa in units of Pp Rp^3 / 2 (so that kappa_bar = 2 kappa / (Pp Rp^3))
        check = self.bending_modulus if self.bending_modulus > 0 else CHECK_BENDING_MODULUS
        bending = 8.0 * check / rc**2 * 1e15
        return Problem(
            area=self.area / rp**2,
            volume=self.volume / rp**3,
            contact_radius=rc / rp,
            sphere_radius=0.5 * self.sphere_diameter / rp,
            mu=self.shear_modulus / tension_scale,
            reference_kind=self.reference,
            pressureless=self.solver.variant == "pressureless",
            bending_tension=bending / tension_scale,
            kappa=2.0 * self.bending_modulus / (pp * rp**3 * 1e-18),
            pipette_radius_um=rp,
            suction_Pa=pp,
        )

    def canonical(self) -> dict:
        """The inputs in canonical units, for the JSON document (units in the key names)."""
        return {
            "area_um2": self.area,
            "volume_um3": self.volume,
            "shear_modulus_mN_per_m": self.shear_modulus,
            "reference": self.reference,
            "bending_modulus_J": self.bending_modulus,
            "pipette_radius_um": self.pipette_radius,
            "suction_Pa": self.suction,
            "sphere_diameter_um": self.sphere_diameter,
            "contact_diameter_um": self.contact_diameter,
            "dimensionless_suction": (
                None if self.shear_modulus == 0 else self.suction * self.pipette_radius * 1e-3 / self.shear_modulus
            ),
            "solver": dataclasses.asdict(self.solver),
        }


def read_toml(path, what: str) -> dict:
    """Parse the TOML file ``path``; a missing, unreadable or malformed file is a SceneError
    naming ``what`` ("scene", "sweep")."""
    import tomllib

    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SceneError(f"{what} file {str(path)!r} does not exist", what) from None
    except OSError as exc:
        raise SceneError(f"cannot read {what} file {str(path)!r}: {exc.strerror}", what) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"{what} file {path.name}: invalid TOML: {exc}", what) from None


def _finite(name, value):
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
        raise SceneError(f"{name}: value must be a finite number, got {value!r}", name)


def _settings(cls, table: dict, prefix: str, allowed: dict):
    """Build SolverSettings / OutputSettings from a TOML table, checking every key and value."""
    return cls(**_checked(cls, table, prefix, allowed))


# Scene fields that are quantities -> (TOML table, canonical unit); TOML key where it differs
_FIELD_QUANTITIES = {"area": ("capsule", "um^2"), "volume": ("capsule", "um^3"), "shear_modulus": ("capsule", "mN/m"),
                     "bending_modulus": ("capsule", "J"), "pipette_radius": ("pipette", "um"),
                     "suction": ("pipette", "Pa"), "sphere_diameter": ("sphere", "um"),
                     "contact_diameter": ("contact", "um")}
_TOML_NAMES = {"pipette_radius": "radius", "sphere_diameter": "diameter", "contact_diameter": "diameter"}


def _checked(cls, table: dict, prefix: str, allowed: dict) -> dict:
    """The keys and values of a [solver] / [output] table, each checked (SceneError naming it)."""
    defaults = cls()
    values = {}
    for key, value in table.items():
        name = f"{prefix}.{key}"
        if key not in allowed:
            raise SceneError(f"unknown key {name}; allowed in [{prefix}]: {', '.join(allowed)}", name)
        rule = allowed[key]
        expected = float if key == "tolerance" else type(getattr(defaults, key))
        if isinstance(rule, tuple):
            if value not in rule or isinstance(value, bool):
                shown = ", ".join(repr(v) if isinstance(v, str) else str(v) for v in rule)
                raise SceneError(f"{name} = {value!r}: allowed values are {shown}", name)
        elif expected is bool:
            if not isinstance(value, bool):
                raise SceneError(f"{name} = {value!r}: must be true or false", name)
        elif expected is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise SceneError(f"{name} = {value!r}: must be an integer ({rule})", name)
            low = 8 if key == "divisions" else 2
            if not low <= value <= 100000:
                raise SceneError(f"{name} = {value}: allowed range {low} to 100000", name)
        elif expected is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value <= 1e-3:
                raise SceneError(f"{name} = {value!r}: allowed range is 0 < {key} <= 1e-3", name)
            value = float(value)
        elif expected is str:
            if not isinstance(value, str):
                raise SceneError(f"{name} = {value!r}: must be a string ({rule})", name)
        values[key] = value
    return values
