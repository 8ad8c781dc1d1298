"""The result table of a sweep: its columns, its rows as CSV text, and the file on disk.

Result table (CSV)
------------------
One row per equilibrium: a point with ``n_solutions`` equilibria has rows ``solution = 0`` (the
primary, smallest free area) ... ``n_solutions - 1``. A point without an equilibrium has one row
with ``solution`` empty, ``n_solutions = 0``, ``status`` the outcome of the solve
(:mod:`femcapsule.errors`): "infeasible" (InfeasibleGeometry), "not_converged" (NotConverged),
"invalid" (SceneError raised by a solver) or "internal_error" (any other exception: a bug or an
environment failure), and the one-line message in ``error``; its result columns are empty.
Columns: ``point_id``, the full inputs in canonical units (``INPUT_COLUMNS``), ``status``,
``error``, ``n_solutions``, ``solution``, the solution keys of the JSON contract (``RESULT_COLUMNS``,
units in the names; its ``volume_um3``, the solution's volume bookkeeping, is called
``solution_volume_um3`` here to stay distinct from the input) and ``warnings`` (joined with
"; "). Floats are written with ``repr`` precision, so they read back bit for bit.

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
"""

from __future__ import annotations

import contextlib
import csv
import io
import os
from pathlib import Path

from ..errors import INFEASIBLE, INTERNAL_ERROR, INVALID, NOT_CONVERGED, OK, SceneError
from ..outputs import atomic_write_text
from ..scene import Scene

__all__ = ["COLUMNS", "HEADER", "INPUT_COLUMNS", "RENAMED", "RESULT_COLUMNS", "RETRIED_STATUSES", "STATUSES",
           "ResultTable", "check_output", "input_cells", "read_table", "rows_text"]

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
# the outcomes a row can record (femcapsule.errors; a sweep sets no time limit)
STATUSES = (OK, INFEASIBLE, NOT_CONVERGED, INVALID, INTERNAL_ERROR)
RETRIED_STATUSES = (INTERNAL_ERROR,)  # dropped on resume and computed again
HEADER = ",".join(COLUMNS) + "\n"


def _cell(value) -> str:
    """One CSV cell: "" for None, true/false, floats by repr, lists joined by "; ", one line."""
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


def input_cells(scene: Scene) -> dict:
    """The INPUT_COLUMNS of a scene (canonical units; ``method`` the one "auto" resolves to)."""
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


def rows_text(rows: list[dict]) -> str:
    """CSV lines (no header) of ``rows``; floats with repr precision, every row on one line."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    for row in rows:
        writer.writerow([_cell(row.get(c)) for c in COLUMNS])
    return buf.getvalue()


class ResultTable:
    """The open, locked result table of a sweep; appends whole batches durably.

    Opening creates the table (``resume=False`` or no file yet: a new file with the header) or
    reopens it (``resume=True``): ``done`` are then the ids of the points with complete rows.
    Raises SceneError (key "sweep.output") if the file cannot be written, is not a table of this
    format, or is locked by another sweep. ``close()`` releases the lock.
    """

    def __init__(self, path: Path, resume: bool):
        self.path = path
        self.done: set[str] = set()
        self.foreign = 0
        self.fd = None
        check_output(path)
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
        if status == OK:
            complete = sorted(r["solution"] for _, r in rows) == sorted(str(i) for i in range(n))
        else:
            complete = status in STATUSES and len(rows) == 1
        if complete and status not in RETRIED_STATUSES:
            keep += [line for line, _ in rows]
            counts[pid] = len(rows)
    return keep, counts


def check_output(path: Path):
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
