"""Solving sweep points into table rows: the work every executor runs.

:func:`solve_chunk` is pure (the same points give the same text) and runs in this process, in a
spawned worker process or on a Dask worker alike; it never raises for a point: a point whose
solve raises gets one row with the outcome of the exception (:func:`femcapsule.errors.outcome_of`).
"""

from __future__ import annotations

from ..errors import INFEASIBLE, INTERNAL_ERROR, OK, outcome_of
from ..scene import Scene
from .table import RENAMED, RESULT_COLUMNS, STATUSES, input_cells, rows_text

__all__ = ["point_rows", "solve_chunk"]


def point_rows(pid: str, scene: Scene) -> list[dict]:
    """Solve one scene; its table rows (column -> value). Errors become a status row, never raise."""
    from ..solve import solve

    base = {"point_id": pid, **input_cells(scene)}
    try:
        result = solve(scene)
    except Exception as exc:  # every failure is recorded in the point's row
        status = outcome_of(exc)
        if status not in STATUSES:
            # a sweep sets no time limit: a TimeoutError is an environment failure, retried on resume
            status = INTERNAL_ERROR
        # a bug or an environment failure says what raised it
        message = f"{type(exc).__name__}: {exc}" if status == INTERNAL_ERROR else str(exc)
    else:
        rows = []
        n = len(result.solutions)
        for i, sol in enumerate(result.solutions):
            d = sol.to_dict()
            row = dict(base, status=OK, error="", n_solutions=n, solution=i)
            row.update({k: d.get(RENAMED.get(k, k)) for k in RESULT_COLUMNS})
            row["warnings"] = d.get("warnings", [])
            rows.append(row)
        if rows:
            return rows
        status, message = INFEASIBLE, "the solver returned no equilibrium"
    return [dict(base, status=status, error=message, n_solutions=0, solution=None)]


def solve_chunk(chunk: list[tuple[str, Scene]]) -> tuple[list[str], str]:
    """Solve the points of one task: (their ids, the CSV text of all their rows).

    This is the function every executor runs; it is pure (same input, same text).
    """
    rows = []
    for pid, scene in chunk:
        rows += point_rows(pid, scene)
    return [pid for pid, _ in chunk], rows_text(rows)
