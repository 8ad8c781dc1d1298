"""The sweep file: a base scene and a ``[sweep]`` grid or list of points, validated into scenes.

Sweep file format (TOML)
------------------------
A sweep file holds a base scene and a ``[sweep]`` table::

    scene = "red_cell.toml"          # base scene file, relative to this sweep file ...
    # ... or, instead, the scene tables inline: [capsule] [pipette] [sphere] [contact] [solver]

    [sweep]
    output = "results.csv"           # relative to this sweep file; default: <sweep file stem>.csv
    method = "cmc"                   # optional: sets [solver] method of every point
    workers = 4                      # optional: local processes (default: automatic, see run_sweep)
    chunk = 16                       # optional: points per task (default: automatic, <= 32)

    # either a grid (the Cartesian product, last axis varying fastest) ...
    grid = { volume = ["120 um^3", "130 um^3"], "contact.diameter" = {start = "2 um", stop = "3.5 um", num = 4} }
    # ... or an explicit list of points
    # points = [ {volume = 120, "contact.diameter" = "3 um"}, {volume = "125 um^3", suction = "12 Pa"} ]

Axis and point keys are the scene's keys written ``table.key`` ("capsule.volume",
"contact.diameter", "pipette.suction", "capsule.reference", "solver.elements", ...); a quantity
key whose name is unique may be written without its table (``area``, ``volume``,
``shear_modulus``, ``bending_modulus``, ``reference``, ``radius``, ``suction``; ``diameter`` is
ambiguous and must be "sphere.diameter" or "contact.diameter"). Values are like the scene's: a
number in the canonical unit (um, um^2, um^3, Pa, mN/m, J) or a string with units; a grid axis
is a list of values or ``{start =, stop =, num =}`` (``num`` evenly spaced values, both ends
included). A key set by a point replaces the base scene's value; the base scene may omit keys
every point sets. Every point is validated as a scene before anything is computed; a bad key or
value raises :class:`~femcapsule.errors.SceneError` naming the key (and the point).

``point_id`` is a hash of the point's complete canonical inputs (``Scene.canonical()``), so it is
stable across runs, machines, executors and edits of the sweep file that keep the point.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import SceneError
from ..scene import METHODS, QUANTITY_KEYS, SOLVER_KEYS, TABLES, Scene, parse_quantity, read_toml

__all__ = ["ALIASES", "AMBIGUOUS", "SweepPoint", "SweepSpec", "load_sweep", "point_id"]

SCENE_TABLES = TABLES - {"output"}
SWEEP_SETTINGS = ("output", "method", "workers", "chunk", "grid", "points")

# key written in a sweep -> canonical "table.key"
_QUANTITY_NAMES = {f"{t}.{k}": unit for (t, k), (unit, _) in QUANTITY_KEYS.items()}
_OTHER_NAMES = {"capsule.reference"} | {f"solver.{k}" for k in SOLVER_KEYS}
_short = {}
for _name in list(_QUANTITY_NAMES) + ["capsule.reference"]:
    _short.setdefault(_name.split(".")[1], []).append(_name)
ALIASES = {k: v[0] for k, v in _short.items() if len(v) == 1}
AMBIGUOUS = {k: v for k, v in _short.items() if len(v) > 1}
del _short, _name


@dataclass(frozen=True)
class SweepPoint:
    """One scene of a sweep: ``values`` are the swept keys (canonical "table.key" -> value)."""

    point_id: str
    values: dict
    scene: Scene


@dataclass
class SweepSpec:
    """A validated sweep: its points, where the table goes, and how to run it.

    Attributes
    ----------
    points : list of SweepPoint
        In sweep order (grid: last axis fastest); ids are unique.
    output : Path
        The CSV table.
    workers : int or None
        Local processes (None: CPU count).
    chunk : int or None
        Points per task (None: automatic).
    source : str
        The sweep file, for messages.
    """

    points: list
    output: Path
    workers: int | None = None
    chunk: int | None = None
    source: str = ""
    axes: dict = field(default_factory=dict)

    @classmethod
    def from_dict(cls, data: dict, base_dir=".", source: str = "<sweep>") -> "SweepSpec":
        """Validate a parsed sweep document; relative paths are taken from ``base_dir``."""
        base_dir = Path(base_dir)
        if not isinstance(data, dict):
            raise SceneError("sweep: the sweep file must be a TOML document", "sweep")
        for key in data:
            if key not in SCENE_TABLES | {"scene", "sweep"}:
                raise SceneError(
                    f"sweep: unknown top-level key {key!r}; allowed: scene, sweep, {', '.join(sorted(SCENE_TABLES))}",
                    key,
                )
        base = _base_scene(data, base_dir)
        sweep = data.get("sweep")
        if not isinstance(sweep, dict):
            raise SceneError("missing table [sweep] (with grid = {...} or points = [...])", "sweep")
        for key in sweep:
            if key not in SWEEP_SETTINGS:
                raise SceneError(f"unknown key sweep.{key}; allowed in [sweep]: {', '.join(SWEEP_SETTINGS)}",
                                 f"sweep.{key}")
        method = sweep.get("method")
        if method is not None:
            if method not in METHODS:
                raise SceneError(f"sweep.method = {method!r}: allowed values are {', '.join(METHODS)}", "sweep.method")
        workers = _positive_int(sweep, "workers")
        chunk = _positive_int(sweep, "chunk")
        output = sweep.get("output", Path(source).stem + ".csv" if source and not source.startswith("<") else None)
        if not isinstance(output, (str, os.PathLike)) or not str(output):
            raise SceneError("sweep.output: give the result table's file name, e.g. output = \"results.csv\"",
                             "sweep.output")
        output = base_dir / Path(output)
        if ("grid" in sweep) == ("points" in sweep):
            raise SceneError("[sweep] needs exactly one of grid = {...} or points = [...]", "sweep.grid")
        if "grid" in sweep:
            axes = _grid_axes(sweep["grid"])
            names = list(axes)
            combos = [dict(zip(names, values)) for values in itertools.product(*axes.values())]
        else:
            axes = {}
            combos = _explicit_points(sweep["points"])
        points, seen = [], {}
        for index, values in enumerate(combos):
            where = f"sweep point {index} ({_describe(values)})"
            scene = _point_scene(base, values, method, where, source)
            pid = point_id(scene)
            if pid in seen:
                key = "sweep.points" if not axes else "sweep.grid"
                raise SceneError(f"{where} is the same scene as sweep point {seen[pid]}; remove the duplicate", key)
            seen[pid] = index
            points.append(SweepPoint(point_id=pid, values=values, scene=scene))
        return cls(points=points, output=output, workers=workers, chunk=chunk, source=source, axes=axes)


def load_sweep(path) -> SweepSpec:
    """Read and validate a sweep file (format: module docstring); raises SceneError naming the key."""
    path = Path(path)
    return SweepSpec.from_dict(read_toml(path, "sweep"), base_dir=path.parent, source=str(path))


def point_id(scene: Scene) -> str:
    """Stable id of a scene: 16 hex digits of the SHA-256 of its canonical inputs."""
    inputs = scene.canonical()
    inputs.pop("dimensionless_suction", None)  # derived from the others
    if inputs["solver"].get("stability", True):
        del inputs["solver"]["stability"]  # the default: ids of tables written before the key existed hold
    text = json.dumps(inputs, sort_keys=True, separators=(",", ":"), default=repr)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _positive_int(table, key):
    value = table.get(key)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise SceneError(f"sweep.{key} = {value!r}: must be an integer >= 1", f"sweep.{key}")
    return value


def _base_scene(data: dict, base_dir: Path) -> dict:
    """The base scene as a raw scene document with every quantity already in canonical units."""
    inline = {k: v for k, v in data.items() if k in SCENE_TABLES}
    if "scene" in data:
        if inline:
            raise SceneError(
                f"sweep: give the base scene either as scene = \"file.toml\" or as inline tables, not both "
                f"(found [{', '.join(inline)}])", "scene")
        ref = data["scene"]
        if not isinstance(ref, str) or not ref:
            raise SceneError(f"scene = {ref!r}: must be the path of a scene file", "scene")
        import tomllib

        path = base_dir / ref
        try:
            raw = tomllib.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise SceneError(f"scene: base scene file {str(path)!r} does not exist", "scene") from None
        except OSError as exc:
            raise SceneError(f"scene: cannot read base scene file {str(path)!r}: {exc.strerror}", "scene") from None
        except tomllib.TOMLDecodeError as exc:
            raise SceneError(f"scene: base scene file {path.name}: invalid TOML: {exc}", "scene") from None
        raw.pop("output", None)  # a sweep writes its table, not per-scene outputs
    elif inline:
        raw = inline
    else:
        raise SceneError("sweep: missing base scene: give scene = \"file.toml\" or the tables [capsule], "
                         "[pipette], [sphere], [contact]", "scene")
    raw = copy.deepcopy(raw)
    for table, tab in raw.items():
        if not isinstance(tab, dict):
            raise SceneError(f"[{table}] must be a table", table)
        for key, value in tab.items():
            unit = _QUANTITY_NAMES.get(f"{table}.{key}")
            if unit is not None:
                # parse units once here: points then need no pint (workers stay light)
                tab[key] = parse_quantity(value, unit, f"{table}.{key}")
    return raw


def _canonical_key(key, where: str) -> str:
    if not isinstance(key, str):
        raise SceneError(f"{where}: key {key!r} must be a string", where)
    if key in _QUANTITY_NAMES or key in _OTHER_NAMES:
        return key
    if key in ALIASES:
        return ALIASES[key]
    if key in AMBIGUOUS:
        raise SceneError(f"{where}: key {key!r} is ambiguous; write one of {', '.join(AMBIGUOUS[key])}",
                         f"{where}.{key}")
    allowed = sorted(set(_QUANTITY_NAMES) | _OTHER_NAMES | set(ALIASES))
    raise SceneError(f"{where}: unknown key {key!r}; allowed: {', '.join(allowed)}", f"{where}.{key}")


def _value(name: str, value, where: str):
    unit = _QUANTITY_NAMES.get(name)
    if unit is None:
        return value  # reference / solver settings: validated with the scene
    return parse_quantity(value, unit, f"{where}.{name}")


def _grid_axes(grid) -> dict:
    if not isinstance(grid, dict) or not grid:
        raise SceneError("sweep.grid must be a non-empty table of axes, e.g. {volume = [120, 130]}", "sweep.grid")
    axes = {}
    for key, spec in grid.items():
        name = _canonical_key(key, "sweep.grid")
        where = f"sweep.grid.{key}"
        if name in axes:
            raise SceneError(f"{where}: {name} is given twice", where)
        if isinstance(spec, dict):
            values = _linspace(spec, name, where)
        elif isinstance(spec, list):
            if not spec:
                raise SceneError(f"{where}: empty list of values", where)
            values = [_value(name, v, "sweep.grid") for v in spec]
        else:
            values = [_value(name, spec, "sweep.grid")]
        if len(set(map(repr, values))) != len(values):
            raise SceneError(f"{where}: repeated values {values!r}", where)
        axes[name] = values
    return axes


def _linspace(spec: dict, name: str, where: str) -> list:
    if set(spec) != {"start", "stop", "num"}:
        raise SceneError(f"{where}: a range is {{start = ..., stop = ..., num = ...}}, got keys {sorted(spec)}", where)
    if name not in _QUANTITY_NAMES:
        raise SceneError(f"{where}: a range needs a numeric key, {name} takes a list of values", where)
    num = spec["num"]
    if isinstance(num, bool) or not isinstance(num, int) or not 1 <= num <= 1_000_000:
        raise SceneError(f"{where}.num = {num!r}: must be an integer from 1 to 1000000", f"{where}.num")
    start = parse_quantity(spec["start"], _QUANTITY_NAMES[name], f"{where}.start")
    stop = parse_quantity(spec["stop"], _QUANTITY_NAMES[name], f"{where}.stop")
    if num == 1:
        return [start]
    # the same formula as numpy.linspace, ends exact, without importing numpy here
    step = (stop - start) / (num - 1)
    return [start + i * step for i in range(num - 1)] + [stop]


def _explicit_points(points) -> list:
    if not isinstance(points, list) or not points:
        raise SceneError("sweep.points must be a non-empty list of tables, e.g. [{volume = 120}]", "sweep.points")
    out = []
    for i, point in enumerate(points):
        where = f"sweep.points[{i}]"
        if not isinstance(point, dict):
            raise SceneError(f"{where} must be a table of key = value", where)
        values = {}
        for key, value in point.items():
            name = _canonical_key(key, where)
            if name in values:
                raise SceneError(f"{where}: {name} is given twice", where)
            if isinstance(value, (list, dict)):
                raise SceneError(f"{where}.{key}: a point takes one value (lists belong in sweep.grid)", where)
            values[name] = _value(name, value, where)
        out.append(values)
    return out


def _describe(values: dict) -> str:
    return ", ".join(f"{k} = {v!r}" for k, v in values.items()) or "base scene"


def _point_scene(base: dict, values: dict, method, where: str, source: str) -> Scene:
    raw = {t: dict(v) for t, v in base.items()}
    if method is not None:
        raw.setdefault("solver", {})["method"] = method
    for name, value in values.items():
        table, key = name.split(".")
        raw.setdefault(table, {})[key] = value
    try:
        return Scene.from_dict(raw, source=source)
    except SceneError as exc:
        raise SceneError(f"{where}: {exc}", exc.key) from None
