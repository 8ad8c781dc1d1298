"""Parameter sweeps: many scenes from one base scene, solved in parallel, into one resumable CSV.

:func:`run_sweep` reads a sweep file (a base scene and a ``[sweep]`` grid or list of points), solves
every point and appends its rows to a CSV table that survives interruptions and is resumed on the
next run. The parts:

* :mod:`femcapsule.sweep.spec`: the sweep file format, its validation into scenes
  (:class:`SweepSpec`, :func:`load_sweep`) and the stable :func:`point_id`;
* :mod:`femcapsule.sweep.table`: the table's columns and statuses (the outcomes of
  :mod:`femcapsule.errors`), durability, locking and resuming (:func:`read_table`);
* :mod:`femcapsule.sweep.points`: solving points into rows (:func:`solve_chunk`, the work of
  every executor);
* :mod:`femcapsule.sweep.executors`: this process, local worker processes or a Dask cluster.

The command line is ``femcapsule sweep SWEEP.toml`` (:mod:`femcapsule.cli`).
"""

from __future__ import annotations

import sys
from pathlib import Path

from ..errors import OK
from . import executors
from .points import point_rows, solve_chunk
from .spec import ALIASES, AMBIGUOUS, SweepPoint, SweepSpec, load_sweep, point_id
from .table import (
    COLUMNS,
    HEADER,
    INPUT_COLUMNS,
    RENAMED,
    RESULT_COLUMNS,
    RETRIED_STATUSES,
    STATUSES,
    ResultTable,
    read_table,
    rows_text,
)

__all__ = [
    "ALIASES", "AMBIGUOUS", "COLUMNS", "HEADER", "INPUT_COLUMNS", "RENAMED", "RESULT_COLUMNS", "RETRIED_STATUSES",
    "STATUSES", "ResultTable", "SweepPoint", "SweepSpec", "load_sweep", "point_id", "point_rows", "read_table",
    "resume_message", "rows_text", "run_sweep", "solve_chunk", "summary_line",
]


def run_sweep(path_or_spec, *, workers=None, scheduler=None, resume=True, progress=True, output=None,
              on_batch=None) -> Path:
    """Solve every point of a sweep into its CSV table; return the table's path.

    Parameters
    ----------
    path_or_spec : str, Path or SweepSpec
        A sweep file (format: :mod:`femcapsule.sweep.spec`) or a loaded spec.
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
        Show a tqdm progress bar on stderr, and when resuming a table, say so there
        (:func:`resume_message`: how many points are done and how many remain).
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
    table = ResultTable(out, resume)
    try:
        todo = [(p.point_id, p.scene) for p in spec.points if p.point_id not in table.done]
        n_total = len(spec.points)
        n_done = n_total - len(todo)
        if progress and resume and n_done:
            print(resume_message(out, n_done, n_total), file=sys.stderr, flush=True)
        if not todo:
            return out
        client, owned = (None, False) if scheduler is None else executors.connect(scheduler)
        try:
            nw = (executors.dask_workers(client) if client is not None
                  else (workers or spec.workers or executors.auto_workers(todo)))
            tasks = executors.chunks(todo, executors.chunk_size(len(todo), nw, spec.chunk))
            bar = _progress(n_total, n_total - len(todo), progress)
            work = solve_chunk  # looked up at call time: a replaced femcapsule.sweep.solve_chunk is used

            def write(result):
                ids, text = result
                table.append(text)
                bar.update(len(ids))
                if on_batch is not None:
                    on_batch(ids)

            try:
                if client is not None:
                    executors.run_dask(client, tasks, work, write)
                elif nw == 1:
                    executors.run_serial(tasks, work, write)
                else:
                    executors.run_processes(min(nw, len(tasks)), tasks, work, write)
            finally:
                bar.close()
        finally:
            if owned:
                client.close()
    finally:
        table.close()
    return out


def resume_message(path, done: int, total: int) -> str:
    """What a resumed sweep says before it computes: the table, the points already in it and the
    points that remain."""
    remaining = total - done
    if not remaining:
        return (f"sweep: all {total} points are already in {path}; nothing to compute "
                f"(--restart computes them again)")
    return (f"sweep: resuming {path}: {done} of {total} points already done, {remaining} remaining "
            f"(--restart starts over)")


def _progress(total, initial, enabled):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="point", desc="sweep", file=sys.stderr, disable=not enabled,
                dynamic_ncols=True)


def summary_line(spec: SweepSpec, path) -> str:
    """``N points: k ok (m equilibria), j infeasible, ...; table PATH`` for this sweep's points."""
    wanted = {p.point_id for p in spec.points}
    status, equilibria = {}, 0
    for row in read_table(path):
        if row["point_id"] not in wanted:
            continue
        if row["status"] == OK:
            equilibria += 1
            if row["solution"] != "0":
                continue
        status[row["status"]] = status.get(row["status"], 0) + 1
    parts = [f"{status.get(OK, 0)} ok ({equilibria} equilibria)"]
    parts += [f"{n} {s}" for s, n in status.items() if s != OK]
    missing = len(wanted) - sum(status.values())
    if missing:
        parts.append(f"{missing} not done")
    return f"{len(wanted)} points: " + ", ".join(parts) + f"; table {path}"
