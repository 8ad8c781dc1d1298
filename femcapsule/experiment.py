"""Reading a detachment experiment from CSV: one row per suction step, units in the column names.

An experiment file has the columns ``suction_<unit>``, ``contact_diameter_<unit>`` and
``length_<unit>`` (any order; more columns are allowed and kept), optionally the measurement
errors of each row (standard deviations ``length_error_<unit>``, ``contact_error_<unit>``,
``suction_error_<unit>``), ``#`` comment lines and blank lines; see :func:`read_experiment`.
Units in column names are read by :func:`unit_from_suffix` and converted with pint to the
canonical units (Pa, um).
"""

from __future__ import annotations

import csv
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import SceneError

__all__ = ["ERROR_COLUMNS", "EXPERIMENT_COLUMNS", "Experiment", "read_experiment", "unit_from_suffix"]

# quantity -> (column name prefix, canonical unit, description for messages)
EXPERIMENT_COLUMNS = {
    "suction": ("suction", "Pa", "suction pressure Pp"),
    "contact_diameter": ("contact_diameter", "um", "contact diameter Dc"),
    "length": ("length", "um", "end-to-end length L"),
}
# optional: the standard deviation of each row's measurement (quantity -> prefix, unit, description)
ERROR_COLUMNS = {
    "length": ("length_error", "um", "standard deviation of the length L"),
    "contact_diameter": ("contact_error", "um", "standard deviation of the contact diameter Dc"),
    "suction": ("suction_error", "Pa", "standard deviation of the suction Pp"),
}


def unit_from_suffix(suffix: str) -> str:
    """A column-name unit suffix as pint text: ``dyn_per_cm2`` -> ``dyn/cm^2``, ``kPa`` -> ``kPa``.

    ``_per_`` separates numerator and denominator, ``_`` multiplies, and trailing digits on a unit
    are a power (``cm2`` -> ``cm^2``).
    """
    def power(piece):
        return "*".join(re.sub(r"^([A-Za-z]+?)(\d+)$", r"\1^\2", p) for p in piece.split("_") if p)

    parts = [power(p) for p in suffix.split("_per_")]
    if len(parts) == 1:
        return parts[0]
    return parts[0] + "/" + "/".join(f"({p})" if "*" in p else p for p in parts[1:])


def _column_factor(name: str, header: str, suffix: str, canonical: str, where: str, prefix: str | None = None) -> float:
    """Factor converting values in the unit of ``suffix`` to ``canonical`` (SceneError if not)."""
    from .scene import _units

    text = unit_from_suffix(suffix)
    ureg = _units()
    try:
        q = ureg.Quantity(1.0, text)
    except Exception:
        raise SceneError(f"{where}, column {header}: unknown unit {suffix!r} (read as {text!r}); write e.g. "
                         f"{prefix or name}_{'Pa' if canonical == 'Pa' else 'um'}", header) from None
    try:
        return float(q.to(canonical).magnitude)
    except Exception:
        what = EXPERIMENT_COLUMNS[name][2] if name in EXPERIMENT_COLUMNS else name
        raise SceneError(f"{where}, column {header}: unit {text!r} is not a {what} "
                         f"(expected units convertible to {canonical})", header) from None


@dataclass
class Experiment:
    """A detachment experiment read from CSV: one row per suction step.

    ``suction`` (Pa), ``contact_diameter`` (um), ``length`` (um) are float arrays (n,);
    ``header`` and ``rows`` are the original columns and cells (kept for the results CSV);
    ``lines`` the file line of each row (1-based); ``columns`` maps quantity -> header name;
    ``comments`` the ``#`` lines; ``errors`` maps a quantity of ERROR_COLUMNS ("length",
    "contact_diameter", "suction") to its per-row standard deviations (canonical units, >= 0) for
    the error columns present (absent columns: no entry).
    """

    path: str
    header: list
    rows: list
    lines: list
    suction: np.ndarray
    contact_diameter: np.ndarray
    length: np.ndarray
    columns: dict
    comments: list = field(default_factory=list)
    errors: dict = field(default_factory=dict)

    def __len__(self):
        return len(self.rows)


def read_experiment(csv_path) -> Experiment:
    """Read an experiment CSV.

    Columns (any order, more columns allowed and kept): ``suction_<unit>`` (a pressure:
    ``suction_Pa``, ``suction_dyn_per_cm2``, ``suction_kPa``, ``suction_cmH2O``...),
    ``contact_diameter_<unit>`` and ``length_<unit>`` (lengths, normally ``_um``). Lines starting
    with ``#`` and blank lines are ignored. Every value must be a finite positive number.
    Optional error columns (standard deviations of a row's measurements, in any unit of their
    quantity): ``length_error_<unit>``, ``contact_error_<unit>``, ``suction_error_<unit>``; each
    value a finite number >= 0.

    Raises SceneError, one line naming the file, the line and row and the column, for: a missing
    or unreadable file, no header, a required column missing or without a unit, a unit pint does
    not know or of the wrong dimension, a row with the wrong number of fields, an empty cell, text
    that is not a number, a non-finite, zero or negative value, no data rows.
    """
    path = Path(csv_path)
    name = path.name
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise SceneError(f"experiment file {str(path)!r} does not exist", "experiment") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneError(f"cannot read experiment file {str(path)!r}: {exc}", "experiment") from None
    comments, content = [], []
    for lineno, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped:
            continue
        if stripped.startswith("#"):
            comments.append(stripped[1:].strip())
            continue
        content.append((lineno, line))
    if not content:
        raise SceneError(f"{name}: the file is empty (expected a header line with suction_<unit>, "
                         "contact_diameter_um, length_um and one row per step)", "experiment")
    records = list(csv.reader([line for _, line in content]))
    header_line, header = content[0][0], [h.strip() for h in records[0]]
    where_header = f"{name}: line {header_line} (header)"
    columns, factors = {}, {}
    error_prefixes = tuple(prefix + "_" for prefix, _, _ in ERROR_COLUMNS.values())
    for quantity, (prefix, canonical, what) in EXPERIMENT_COLUMNS.items():
        found = []
        for h in header:
            low = h.lower()
            if low.startswith(error_prefixes):
                continue
            if low == prefix:
                raise SceneError(f"{where_header}, column {h}: no unit in the column name; name it "
                                 f"{prefix}_<unit>, e.g. {prefix}_{'Pa' if canonical == 'Pa' else 'um'}", h)
            if low.startswith(prefix + "_"):
                found.append(h)
        if not found:
            raise SceneError(f"{where_header}: missing column {prefix}_<unit> ({what}, e.g. "
                             f"{prefix}_{'Pa' if canonical == 'Pa' else 'um'}); found columns: "
                             f"{', '.join(header) or '(none)'}", prefix)
        if len(found) > 1:
            raise SceneError(f"{where_header}: more than one {what} column: {', '.join(found)}", prefix)
        h = found[0]
        columns[quantity] = h
        factors[quantity] = _column_factor(quantity, h, h[len(prefix) + 1:], canonical, where_header)
    error_columns, error_factors = {}, {}
    for quantity, (prefix, canonical, what) in ERROR_COLUMNS.items():
        found = [h for h in header if h.lower() == prefix or h.lower().startswith(prefix + "_")]
        if not found:
            continue
        if len(found) > 1:
            raise SceneError(f"{where_header}: more than one {what} column: {', '.join(found)}", prefix)
        h = found[0]
        if h.lower() == prefix:
            raise SceneError(f"{where_header}, column {h}: no unit in the column name; name it "
                             f"{prefix}_{canonical}", h)
        error_columns[quantity] = h
        error_factors[quantity] = _column_factor(quantity, h, h[len(prefix) + 1:], canonical, where_header, prefix)
    index = {q: header.index(h) for q, h in columns.items()}
    error_index = {q: header.index(h) for q, h in error_columns.items()}
    rows, lines = [], []
    values = {q: [] for q in EXPERIMENT_COLUMNS}
    error_values = {q: [] for q in error_columns}
    for row_number, ((lineno, _), record) in enumerate(zip(content[1:], records[1:]), start=1):
        where = f"{name}: line {lineno} (row {row_number})"
        cells = [c.strip() for c in record]
        if len(cells) != len(header):
            raise SceneError(f"{where}: {len(cells)} fields, the header has {len(header)}", "experiment")
        for quantity, col in index.items():
            cell, h = cells[col], header[col]
            if not cell:
                raise SceneError(f"{where}, column {h}: empty cell", h)
            try:
                value = float(cell)
            except ValueError:
                raise SceneError(f"{where}, column {h}: {cell!r} is not a number", h) from None
            if not math.isfinite(value):
                raise SceneError(f"{where}, column {h}: {cell!r} must be a finite number", h)
            if value <= 0:
                raise SceneError(f"{where}, column {h}: {cell} must be positive "
                                 f"({EXPERIMENT_COLUMNS[quantity][2]})", h)
            values[quantity].append(value * factors[quantity])
        for quantity, col in error_index.items():
            cell, h = cells[col], header[col]
            try:
                value = float(cell)
            except ValueError:
                raise SceneError(f"{where}, column {h}: {cell!r} is not a number ({ERROR_COLUMNS[quantity][2]}, "
                                 f">= 0)", h) from None
            if not math.isfinite(value) or value < 0:
                raise SceneError(f"{where}, column {h}: {cell} must be a finite number >= 0 "
                                 f"({ERROR_COLUMNS[quantity][2]})", h)
            error_values[quantity].append(value * error_factors[quantity])
        rows.append(cells)
        lines.append(lineno)
    if not rows:
        raise SceneError(f"{name}: no data rows after the header (line {header_line})", "experiment")
    return Experiment(
        path=str(path), header=header, rows=rows, lines=lines,
        suction=np.array(values["suction"]), contact_diameter=np.array(values["contact_diameter"]),
        length=np.array(values["length"]), columns=columns, comments=comments,
        errors={q: np.array(v) for q, v in error_values.items()},
    )

