"""Fitting many experiments (cells) at once: one table of all cells and steps, the pooled w_f.

:func:`fit_batch` fits every experiment CSV of a directory or glob with the same apparatus and
membrane (:func:`femcapsule.fit.fit_experiment`), in parallel over files on local processes
like sweeps (:func:`femcapsule.sweep.executors.run_processes`: spawned workers, one BLAS thread
each), writes each cell's own outputs into ``OUT/<cell>/``, then ``OUT/cells.csv`` (one row per
cell and step: the cell, its A and V with standard errors, the step's results with standard
errors), ``OUT/batch.json`` and ``OUT/fracture_pooled.png`` (every cell's w_f against Dc with
its error bars). A file that fails (bad CSV, no equilibrium, ...) is named with its one-line
error in the JSON and the summary; the other files are still fitted.
"""

from __future__ import annotations

import contextlib
import glob
import os
from dataclasses import dataclass, field
from pathlib import Path

from .errors import FemcapsuleError, SceneError

__all__ = ["BATCH_COLUMNS", "BatchResult", "experiment_files", "fit_batch"]

BATCH_COLUMNS = (
    "cell", "row", "line", "status", "area_um2", "area_se_um2", "volume_um3", "volume_se_um3", "suction_Pa",
    "contact_diameter_um", "length_um", "length_fit_um", "internal_pressure_ratio", "internal_pressure_ratio_se",
    "tension_rim_mN_per_m", "tension_rim_se_mN_per_m", "contact_angle_deg", "contact_angle_se_deg",
    "fracture_energy_mJ_per_m2", "fracture_energy_se_mJ_per_m2", "valid",
)


def experiment_files(pattern) -> list[Path]:
    """The CSV files of a directory (``*.csv`` in it, sorted) or of a glob pattern; SceneError
    naming the pattern when there are none."""
    path = Path(pattern)
    if path.is_dir():
        files = sorted(p for p in path.glob("*.csv") if p.is_file())
    elif path.is_file():
        files = [path]
    else:
        files = sorted(Path(p) for p in glob.glob(str(pattern)) if Path(p).is_file())
    if not files:
        raise SceneError(f"{pattern}: no experiment files (a directory of *.csv files or a glob such as "
                         f"'cells/*.csv')", "experiments")
    return files


def _fit_one(task):
    """Worker: fit one file; (index, path, result summary dict or None, error text or None)."""
    index, path, base, options, out = task
    from .fit import fit_experiment

    cell_out = Path(out) / Path(path).stem
    try:
        fit = fit_experiment(path, base, out=cell_out, **options)
    except Exception as exc:  # one file's failure (a bug too: then it says so); the others still run
        with contextlib.suppress(OSError):
            cell_out.rmdir()  # only if empty: nothing of this cell was written
        what = type(exc).__name__ if isinstance(exc, FemcapsuleError) else f"internal error, {type(exc).__name__}"
        return index, str(path), None, f"{what}: {exc}"
    doc = fit.to_dict()
    return index, str(path), {"doc": doc, "written": [str(p) for p in fit.written]}, None


@dataclass
class BatchResult:
    """The cells fitted (``cells``: {"cell", "path", "doc", "written"}), the ``failures``
    ({"cell", "path", "error"}) and the files written."""

    cells: list = field(default_factory=list)
    failures: list = field(default_factory=list)
    written: list = field(default_factory=list)
    workers: int = 1

    def rows(self) -> list[dict]:
        """One dict per cell and step (BATCH_COLUMNS)."""
        out = []
        for c in self.cells:
            doc = c["doc"]
            for k, step in enumerate(doc["steps"]):
                row = {"cell": c["cell"], "row": k + 1, "line": step.get("line"), "status": step["status"],
                       "area_um2": doc["area_um2"], "area_se_um2": doc["area_se_um2"], "volume_um3": doc["volume_um3"],
                       "volume_se_um3": doc["volume_se_um3"], "length_um": step.get("length_measured_um")}
                for key in BATCH_COLUMNS:
                    if key not in row:
                        row[key] = step.get(key)
                out.append(row)
        return out

    def summary(self) -> str:
        lines = [f"fit-batch: {len(self.cells)} cell(s) fitted, {len(self.failures)} failed ({self.workers} worker(s))"]
        for c in self.cells:
            d = c["doc"]
            se = lambda v: "n/a" if v is None else f"{v:.3g}"
            lines.append(f"  {c['cell']}: A = {d['area_um2']:.4f} +- {se(d['area_se_um2'])} um^2, V = "
                         f"{d['volume_um3']:.4f} +- {se(d['volume_se_um3'])} um^3, {d['fitted_rows']} rows")
        for f in self.failures:
            lines.append(f"  {f['cell']}: FAILED: {f['error']}")
        return "\n".join(lines)

    def to_dict(self) -> dict:
        return {"cells": [dict(c["doc"], cell=c["cell"], path=c["path"]) for c in self.cells],
                "failures": self.failures, "workers": self.workers}


def fit_batch(pattern, base, out, *, workers: int | None = None, progress: bool = False, **options) -> BatchResult:
    """Fit every experiment of ``pattern`` (a directory or a glob) with the base scene ``base``
    (as :func:`femcapsule.fit.fit_experiment`, ``options`` passed on) into ``out`` (module
    docstring). ``workers``: processes (default: the CPU count, at most the number of files; 1:
    in this process). Returns the BatchResult; raises SceneError only for no files or an
    unwritable ``out``."""
    from .outputs import atomic_path, atomic_write_text, ensure_output_dir, json_text
    from .sweep.executors import run_processes, run_serial

    files = experiment_files(pattern)
    if workers is not None and workers < 1:
        raise SceneError(f"--workers {workers}: must be >= 1", "--workers")
    out = ensure_output_dir(out)
    stems = [p.stem for p in files]
    if len(set(stems)) != len(stems):
        raise SceneError(f"{pattern}: two experiment files share a name; each cell's outputs go to OUT/<name>/",
                         "experiments")
    workers = min(workers or os.cpu_count() or 1, len(files))
    tasks = [(i, str(p), base, options, str(out)) for i, p in enumerate(files)]
    results = {}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(tasks), desc="fit-batch", unit="cell", leave=False)

    def write(result):
        results[result[0]] = result
        if bar is not None:
            bar.update(1)

    try:
        if workers == 1:
            run_serial(tasks, _fit_one, write)
        else:
            run_processes(workers, tasks, _fit_one, write)
    finally:
        if bar is not None:
            bar.close()
    batch = BatchResult(workers=workers)
    for i in sorted(results):
        _, path, summary, error = results[i]
        cell = Path(path).stem
        if error is None:
            batch.cells.append({"cell": cell, "path": path, **summary})
            batch.written += [Path(p) for p in summary["written"]]
        else:
            batch.failures.append({"cell": cell, "path": path, "error": error})
    rows = batch.rows()
    import csv

    table = out / "cells.csv"
    with atomic_path(table) as tmp:
        with open(tmp, "w", newline="", encoding="utf-8") as fh:
            writer = csv.writer(fh, lineterminator="\n")
            writer.writerow(BATCH_COLUMNS)
            for r in rows:
                writer.writerow(["" if r.get(c) is None else (repr(r[c]) if isinstance(r[c], float) else r[c])
                                 for c in BATCH_COLUMNS])
    own = [table, atomic_write_text(out / "batch.json", json_text(batch.to_dict()))]
    from .plotting import plot_batch_fracture

    own.append(plot_batch_fracture([r for r in rows if r["status"] == "ok"], out / "fracture_pooled.png"))
    batch.written = own + batch.written
    return batch
