"""Parameter sweeps: many scenes from one base scene, solved in parallel, into one resumable CSV.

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

Result table (CSV)
------------------
One row per equilibrium: a point with ``n_solutions`` equilibria has rows ``solution = 0`` (the
primary, smallest free area) ... ``n_solutions - 1``. A point without an equilibrium has one row
with ``solution`` empty, ``n_solutions = 0``, ``status`` = "infeasible" (InfeasibleGeometry),
"not_converged" (NotConverged), "invalid" (SceneError raised by a solver) or "internal_error"
(an unexpected exception: a bug), and the one-line message in ``error``; its result columns are
empty. Columns: ``point_id``, the full inputs in canonical units (``INPUT_COLUMNS``), ``status``,
``error``, ``n_solutions``, ``solution``, the solution keys of the JSON contract (``RESULT_COLUMNS``,
units in the names; its ``volume_um3``, the solution's volume bookkeeping, is called
``solution_volume_um3`` here to stay distinct from the input) and ``warnings`` (joined with
"; "). Floats are written with ``repr`` precision, so they read back bit for bit.

``point_id`` is a hash of the point's complete canonical inputs (``Scene.canonical()``), so it is
stable across runs, machines, executors and edits of the sweep file that keep the point.

Durability and resuming
-----------------------
Only the parent process writes. Each completed task (a chunk of points) is appended with one
``os.write`` followed by ``fsync``, so an interruption (Ctrl-C, kill, power loss) loses at most
the points being computed, never a finished batch, and leaves no half row except after a torn
write at power loss, which the next run repairs. On a rerun (``resume=True``) the table is read,
a trailing partial line and the rows of incompletely written points are dropped (the file is
then rewritten atomically), rows with status "internal_error" are dropped to be retried, and
only the points without rows are computed. The file is locked (``flock``) while a sweep writes
it, so two sweeps cannot interleave rows. Rows of points no longer in the sweep are kept.

Executors
---------
``workers = 1``: in this process. ``workers > 1``: a ``ProcessPoolExecutor`` (spawned processes,
SIGINT ignored in the workers so Ctrl-C stops the parent cleanly). ``scheduler = "tcp://..."``:
a Dask distributed cluster (``dask.distributed.Client(address)``; the workers need femcapsule
installed). All three run the same function on the same pickled scenes, so the table's content is
identical (rows may come in a different order; sort by ``point_id, solution``).
"""

from __future__ import annotations

import contextlib
import copy
import csv
import hashlib
import io
import itertools
import json
import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

from .errors import InfeasibleGeometry, NotConverged, SceneError
from .scene import QUANTITY_KEYS, SOLVER_KEYS, TABLES, Scene, parse_quantity

SCENE_TABLES = TABLES - {"output"}
SWEEP_SETTINGS = ("output", "method", "workers", "chunk", "grid", "points")
MAX_CHUNK = 32
AUTO_SERIAL_FLUID_POINTS = 1000  # below this many fluid points the default is one process

# key written in a sweep -> canonical "table.key"
_QUANTITY_NAMES = {f"{t}.{k}": unit for (t, k), (unit, _) in QUANTITY_KEYS.items()}
_OTHER_NAMES = {"capsule.reference"} | {f"solver.{k}" for k in SOLVER_KEYS}
_short = {}
for _name in list(_QUANTITY_NAMES) + ["capsule.reference"]:
    _short.setdefault(_name.split(".")[1], []).append(_name)
ALIASES = {k: v[0] for k, v in _short.items() if len(v) == 1}
AMBIGUOUS = {k: v for k, v in _short.items() if len(v) > 1}
del _short, _name

INPUT_COLUMNS = (
    "area_um2", "volume_um3", "shear_modulus_mN_per_m", "reference", "bending_modulus_J",
    "pipette_radius_um", "suction_Pa", "sphere_diameter_um", "contact_diameter_um",
    "method", "solver_method", "solver_order", "solver_elements", "solver_cap", "solver_tolerance",
    "solver_variant",
)
RESULT_COLUMNS = (
    "internal_pressure_ratio", "internal_pressure_Pa", "tension_rim_mN_per_m", "tension_rim_bar",
    "tension_pipette_mN_per_m", "contact_angle_deg", "rim_angle_deg", "contact_half_angle_deg",
    "fracture_energy_mJ_per_m2", "length_um", "cylinder_length_um", "cap_length_um", "free_length_um",
    "free_area_um2", "cap_area_um2", "cylinder_area_um2", "contact_area_um2", "free_volume_um3",
    "cap_volume_um3", "cylinder_volume_um3", "indent_volume_um3", "solution_volume_um3", "wall_reaction_min_Pa",
    "branch", "iterations", "residual", "elements", "order", "dofs", "cap_model",
)
STATUS_COLUMNS = ("status", "error", "n_solutions", "solution")
COLUMNS = ("point_id",) + INPUT_COLUMNS + STATUS_COLUMNS + RESULT_COLUMNS + ("warnings",)
# the JSON contract's solution key for a table column renamed to stay distinct from an input
RENAMED = {"solution_volume_um3": "volume_um3"}
assert len(set(COLUMNS)) == len(COLUMNS)
STATUSES = ("ok", "infeasible", "not_converged", "invalid", "internal_error")
RETRIED_STATUSES = ("internal_error",)


# ---- the sweep specification ----------------------------------------------------------------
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
            from .scene import METHODS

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
    from .scene import read_toml

    path = Path(path)
    return SweepSpec.from_dict(read_toml(path, "sweep"), base_dir=path.parent, source=str(path))


def point_id(scene: Scene) -> str:
    """Stable id of a scene: 16 hex digits of the SHA-256 of its canonical inputs."""
    inputs = scene.canonical()
    inputs.pop("dimensionless_suction", None)  # derived from the others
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


# ---- solving one chunk (runs in the workers) ------------------------------------------------
def _init_worker():
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle


def _cell(value) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if hasattr(value, "item") and not isinstance(value, (list, tuple)):  # numpy scalar (np.float64 is a float)
        value = value.item()
    if isinstance(value, float):
        return repr(float(value))
    if isinstance(value, (list, tuple)):
        return "; ".join(" ".join(str(v).split()) for v in value)
    return " ".join(str(value).split())  # one line, always


def _input_cells(scene: Scene) -> dict:
    c = scene.canonical()
    s = c["solver"]
    return {
        "area_um2": c["area_um2"], "volume_um3": c["volume_um3"], "shear_modulus_mN_per_m": c["shear_modulus_mN_per_m"],
        "reference": c["reference"], "bending_modulus_J": c["bending_modulus_J"],
        "pipette_radius_um": c["pipette_radius_um"], "suction_Pa": c["suction_Pa"],
        "sphere_diameter_um": c["sphere_diameter_um"], "contact_diameter_um": c["contact_diameter_um"],
        "method": scene.method, "solver_method": s["method"], "solver_order": s["order"],
        "solver_elements": s["elements"], "solver_cap": s["cap"], "solver_tolerance": s["tolerance"],
        "solver_variant": s["variant"],
    }


def point_rows(pid: str, scene: Scene) -> list[dict]:
    """Solve one scene; its table rows (column -> value). Errors become a status row, never raise."""
    from .solve import solve

    base = {"point_id": pid, **_input_cells(scene)}
    try:
        result = solve(scene)
    except InfeasibleGeometry as exc:
        status, message = "infeasible", str(exc)
    except NotConverged as exc:
        status, message = "not_converged", str(exc)
    except SceneError as exc:
        status, message = "invalid", str(exc)
    except Exception as exc:  # a bug or an environment failure: recorded, retried on resume
        status, message = "internal_error", f"{type(exc).__name__}: {exc}"
    else:
        rows = []
        n = len(result.solutions)
        for i, sol in enumerate(result.solutions):
            d = sol.to_dict()
            row = dict(base, status="ok", error="", n_solutions=n, solution=i)
            row.update({k: d.get(RENAMED.get(k, k)) for k in RESULT_COLUMNS})
            row["warnings"] = d.get("warnings", [])
            rows.append(row)
        if rows:
            return rows
        status, message = "infeasible", "the solver returned no equilibrium"
    return [dict(base, status=status, error=message, n_solutions=0, solution=None)]


def rows_text(rows: list[dict]) -> str:
    """CSV lines (no header) of ``rows``; floats with repr precision, every row on one line."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    for row in rows:
        writer.writerow([_cell(row.get(c)) for c in COLUMNS])
    return buf.getvalue()


def solve_chunk(chunk: list[tuple[str, Scene]]) -> tuple[list[str], str]:
    """Solve the points of one task: (their ids, the CSV text of all their rows).

    This is the function every executor runs; it is pure (same input, same text).
    """
    rows = []
    for pid, scene in chunk:
        rows += point_rows(pid, scene)
    return [pid for pid, _ in chunk], rows_text(rows)


# ---- the table on disk ----------------------------------------------------------------------
HEADER = ",".join(COLUMNS) + "\n"


class _Table:
    """The open, locked result table; appends whole batches durably."""

    def __init__(self, path: Path, resume: bool):
        self.path = path
        self.done: set[str] = set()
        self.foreign = 0
        self.fd = None
        _check_output(path)
        if resume and path.exists():
            self._open_existing()
        else:
            self._create()

    def _lock(self, fd):
        import fcntl

        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise SceneError(f"sweep.output: {str(self.path)!r} is being written by another sweep", "sweep.output") \
                from None

    def _create(self):
        from .outputs import atomic_write_text

        if self.path.exists():  # refuse to replace a table another sweep is writing
            with contextlib.suppress(OSError):
                fd = os.open(self.path, os.O_RDONLY)
                self._lock(fd)
                os.close(fd)
        try:
            atomic_write_text(self.path, HEADER)
            self.fd = os.open(self.path, os.O_WRONLY | os.O_APPEND)
        except OSError as exc:
            raise SceneError(f"sweep.output: cannot write {str(self.path)!r} ({exc.strerror})", "sweep.output") \
                from None
        self._lock(self.fd)
        _fsync_dir(self.path.parent)

    def _open_existing(self):
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_APPEND)
        except OSError as exc:
            raise SceneError(f"sweep.output: cannot open {str(self.path)!r} for appending ({exc.strerror})",
                             "sweep.output") from None
        self._lock(fd)
        with open(self.path, encoding="utf-8", newline="") as fh:
            text = fh.read()
        if not text:
            os.close(fd)
            self._create()
            return
        if not text.startswith(HEADER):
            os.close(fd)
            raise SceneError(
                f"sweep.output: {str(self.path)!r} exists but is not a result table of this sweep format (different "
                "columns); give another output file or remove it", "sweep.output")
        lines = text[len(HEADER):].split("\n")
        torn = lines.pop() != ""  # text after the last newline: a torn write
        keep, counts = _complete_rows(lines)
        if torn or len(keep) != len(lines):
            # rewrite without the partial line / incomplete points / retried errors, atomically
            from .outputs import atomic_write_text

            os.close(fd)
            atomic_write_text(self.path, HEADER + "".join(line + "\n" for line in keep))
            fd = os.open(self.path, os.O_RDWR | os.O_APPEND)
            self._lock(fd)
        self.fd = fd
        self.done = set(counts)

    def append(self, text: str):
        """One write of whole rows, then fsync: a batch is on disk entirely or (torn) repaired later."""
        if not text:
            return
        data = text.encode("utf-8")
        view = memoryview(data)
        while view:  # os.write may write less than asked (signals, pipes); loop until done
            n = os.write(self.fd, view)
            view = view[n:]
        os.fsync(self.fd)

    def close(self):
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


def _complete_rows(lines):
    """Lines of points whose rows are all present (and not to be retried); point id -> row count."""
    by_point = {}
    for line in lines:
        try:
            cells = next(csv.reader([line]))
        except (csv.Error, StopIteration):
            continue
        if len(cells) != len(COLUMNS):
            continue
        row = dict(zip(COLUMNS, cells))
        by_point.setdefault(row["point_id"], []).append((line, row))
    keep, counts = [], {}
    for pid, rows in by_point.items():
        status = rows[0][1]["status"]
        try:
            n = int(rows[0][1]["n_solutions"])
        except ValueError:
            continue
        if status == "ok":
            complete = sorted(r["solution"] for _, r in rows) == sorted(str(i) for i in range(n))
        else:
            complete = status in STATUSES and len(rows) == 1
        if complete and status not in RETRIED_STATUSES:
            keep += [line for line, _ in rows]
            counts[pid] = len(rows)
    return keep, counts


def _check_output(path: Path):
    """The table's directory exists and is writable (checked before any computation)."""
    parent = path.parent
    if not parent.exists():
        raise SceneError(f"sweep.output: directory {str(parent)!r} of {path.name!r} does not exist", "sweep.output")
    if not parent.is_dir():
        raise SceneError(f"sweep.output: {str(parent)!r} is not a directory", "sweep.output")
    if path.exists() and not path.is_file():
        raise SceneError(f"sweep.output: {str(path)!r} exists and is not a file", "sweep.output")
    import tempfile

    try:  # a real probe: os.access says yes to root on a read-only file system
        fd, probe = tempfile.mkstemp(prefix=".femcapsule-write-test.", dir=parent)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise SceneError(f"sweep.output: directory {str(parent)!r} is not writable ({exc.strerror})",
                         "sweep.output") from None


def _fsync_dir(directory: Path):
    with contextlib.suppress(OSError):
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def read_table(path) -> list[dict]:
    """The rows of a result table as dicts of strings, sorted by (point_id, solution)."""
    with open(path, encoding="utf-8", newline="") as fh:
        rows = list(csv.DictReader(fh))
    return sorted(rows, key=lambda r: (r["point_id"], r["solution"]))


# ---- running --------------------------------------------------------------------------------
def _chunks(items, size):
    return [items[i:i + size] for i in range(0, len(items), size)]


def _chunk_size(n: int, workers: int, requested: int | None) -> int:
    if requested:
        return requested
    # about 8 tasks per worker balances the load; small tasks keep the table fresh
    return max(1, min(MAX_CHUNK, math.ceil(n / (8 * max(workers, 1)))))


def run_sweep(path_or_spec, *, workers=None, scheduler=None, resume=True, progress=True, output=None,
              on_batch=None) -> Path:
    """Solve every point of a sweep into its CSV table; return the table's path.

    Parameters
    ----------
    path_or_spec : str, Path or SweepSpec
        A sweep file (format: module docstring) or a loaded spec.
    workers : int, optional
        Local processes; default the sweep file's ``workers``, else automatic: this process
        alone for fewer than 1000 fluid (cmc) points (worker start-up, ~1 s, would cost more than
        it saves), otherwise ``os.cpu_count()``. 1 runs in this process. Ignored with
        ``scheduler``.
    scheduler : str or dask.distributed.Client, optional
        Address of a Dask scheduler ("tcp://host:8786") or a connected Client: run the tasks on
        that cluster instead of local processes.
    resume : bool
        True: keep the rows already in the table and compute only the missing points. False:
        start a new table (the old file is replaced).
    progress : bool
        Show a tqdm progress bar on stderr.
    output : str or Path, optional
        Table path overriding the sweep file's ``output``.
    on_batch : callable, optional
        Called in this process as ``on_batch(point_ids)`` after each batch is durably written.

    Raises
    ------
    SceneError
        Bad sweep file, a point that is not a valid scene, or an output that cannot be written:
        all raised before any computation. Errors at a point are recorded in its row instead.
    KeyboardInterrupt
        Re-raised after the batches already finished are written.

    Local worker processes are spawned (they import the calling script's ``__main__`` module
    again), so a script calling ``run_sweep`` with workers > 1 needs the usual
    ``if __name__ == "__main__":`` guard.
    """
    spec = path_or_spec if isinstance(path_or_spec, SweepSpec) else load_sweep(path_or_spec)
    out = Path(output) if output is not None else spec.output
    table = _Table(out, resume)
    try:
        todo = [(p.point_id, p.scene) for p in spec.points if p.point_id not in table.done]
        n_total = len(spec.points)
        if not todo:
            return out
        client, owned = (None, False) if scheduler is None else _client(scheduler)
        try:
            nw = _dask_workers(client) if client is not None else (workers or spec.workers or _auto_workers(todo))
            tasks = _chunks(todo, _chunk_size(len(todo), nw, spec.chunk))
            bar = _progress(n_total, n_total - len(todo), progress)

            def write(result):
                ids, text = result
                table.append(text)
                bar.update(len(ids))
                if on_batch is not None:
                    on_batch(ids)

            try:
                if client is not None:
                    _run_dask(client, tasks, write)
                elif nw == 1:
                    for task in tasks:
                        write(solve_chunk(task))
                else:
                    _run_processes(min(nw, len(tasks)), tasks, write)
            finally:
                bar.close()
        finally:
            if owned:
                client.close()
    finally:
        table.close()
    return out


def _auto_workers(todo) -> int:
    """Default process count: 1 for a small fluid sweep (spawning workers, ~1 s each with the
    scipy import, costs more than ~3 ms points save), else the CPU count."""
    if len(todo) < AUTO_SERIAL_FLUID_POINTS and all(scene.method == "cmc" for _, scene in todo):
        return 1
    return os.cpu_count() or 1


def _progress(total, initial, enabled):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="point", desc="sweep", file=sys.stderr, disable=not enabled,
                dynamic_ncols=True)


# thread pools of the numerical libraries, one thread each in a sweep's worker processes (unless
# the user set them): the workers already fill the cores, and BLAS threads waiting for work beside
# them cost a third of the throughput on 2 cores (observed: 400 FE points 6.5 s -> 4.6 s)
WORKER_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


@contextlib.contextmanager
def _single_threaded_children():
    """Set WORKER_THREAD_VARIABLES to 1 for the processes spawned inside (the parent's libraries
    read them at load time, so the parent is unaffected); restored afterwards."""
    added = [name for name in WORKER_THREAD_VARIABLES if name not in os.environ]
    for name in added:
        os.environ[name] = "1"
    try:
        yield
    finally:
        for name in added:
            os.environ.pop(name, None)


def _run_processes(workers: int, tasks, write):
    with _single_threaded_children():
        _run_pool(workers, tasks, write)


def _run_pool(workers: int, tasks, write):
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    # spawn, not fork: the parent may hold threads (tqdm's monitor, BLAS) that fork would copy broken
    context = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_init_worker)
    pending = set()
    try:
        pending = {pool.submit(solve_chunk, t) for t in tasks}
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                write(fut.result())
    except BaseException:
        for fut in pending:
            fut.cancel()
        # chunks already running finish; save them so no finished result is lost
        pool.shutdown(wait=True, cancel_futures=True)
        with contextlib.suppress(BaseException):
            for fut in pending:
                if fut.done() and not fut.cancelled() and fut.exception() is None:
                    write(fut.result())
        raise
    else:
        pool.shutdown(wait=True)


def _client(scheduler):
    if hasattr(scheduler, "submit"):
        return scheduler, False
    try:
        from dask.distributed import Client
    except ImportError:
        raise SceneError("--scheduler needs dask.distributed: pip install 'femcapsule[parallel]'",
                         "scheduler") from None
    try:
        return Client(scheduler, timeout="20s"), True
    except (OSError, TimeoutError) as exc:
        raise SceneError(f"scheduler: cannot connect to {scheduler!r} ({exc})", "scheduler") from None


def _dask_workers(client) -> int:
    workers = client.scheduler_info().get("workers", {})
    return max(sum(w.get("nthreads", 1) for w in workers.values()), 1)


def _run_dask(client, tasks, write):
    from dask.distributed import as_completed

    futures = []
    try:
        futures = [client.submit(solve_chunk, t, pure=False) for t in tasks]
        for fut in as_completed(futures):
            write(fut.result())
    except BaseException:
        with contextlib.suppress(Exception):
            client.cancel(futures)
        raise


# ---- command line (wired into femcapsule.cli by the lead) -----------------------------------
def add_parser(subparsers):
    """Register ``femcapsule sweep`` on the CLI's subparsers object."""
    p = subparsers.add_parser("sweep", help="solve every point of a sweep file into a resumable CSV table")
    p.add_argument("sweep", help="TOML sweep file (base scene + [sweep] grid or points)")
    p.add_argument("--workers", type=int, help="local processes (default: [sweep] workers, else automatic: 1 for "
                   "a small fluid sweep, else the CPU count)")
    p.add_argument("--scheduler", help="address of a Dask scheduler, e.g. tcp://127.0.0.1:8786")
    p.add_argument("--out", help="result table (default: [sweep] output)")
    p.add_argument("--restart", action="store_true", help="discard an existing table instead of resuming it")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.set_defaults(func=cmd_sweep)
    return p


def cmd_sweep(args) -> int:
    """``femcapsule sweep SWEEP.toml``: run (or resume) the sweep, print a one-line summary."""
    if args.workers is not None and args.workers < 1:
        raise SceneError(f"--workers {args.workers}: must be >= 1", "--workers")
    spec = load_sweep(args.sweep)
    path = run_sweep(spec, workers=args.workers, scheduler=args.scheduler, resume=not args.restart,
                     progress=not args.no_progress, output=args.out)
    print(summary_line(spec, path))
    return 0


def summary_line(spec: SweepSpec, path) -> str:
    """``N points: k ok (m equilibria), j infeasible, ...; table PATH`` for this sweep's points."""
    wanted = {p.point_id for p in spec.points}
    status, equilibria = {}, 0
    for row in read_table(path):
        if row["point_id"] not in wanted:
            continue
        if row["status"] == "ok":
            equilibria += 1
            if row["solution"] != "0":
                continue
        status[row["status"]] = status.get(row["status"], 0) + 1
    parts = [f"{status.get('ok', 0)} ok ({equilibria} equilibria)"]
    parts += [f"{n} {s}" for s, n in status.items() if s != "ok"]
    missing = len(wanted) - sum(status.values())
    if missing:
        parts.append(f"{missing} not done")
    return f"{len(wanted)} points: " + ", ".join(parts) + f"; table {path}"
