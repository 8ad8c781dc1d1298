"""Where the tasks of a sweep run: in this process, in local worker processes, or on Dask.

Executors
---------
``workers = 1``: in this process. ``workers > 1``: a ``ProcessPoolExecutor`` (spawned processes,
SIGINT ignored in the workers so Ctrl-C stops the parent cleanly). ``scheduler = "tcp://..."``:
a Dask distributed cluster (``dask.distributed.Client(address)``; the workers need femcapsule
installed). All three run the same function on the same pickled scenes, so the table's content is
identical (rows may come in a different order; sort by ``point_id, solution``).

Every executor takes ``work`` (the function a task is given to, normally
:func:`femcapsule.sweep.points.solve_chunk`; it must be picklable by reference) and ``write``
(called in this process with each task's result as it completes, in completion order). On any
exception, KeyboardInterrupt included, the tasks not started are cancelled, the results of the
tasks already finished are still written, and the exception is re-raised.
"""

from __future__ import annotations

import contextlib
import math
import os

from ..errors import SceneError, install_hint

__all__ = ["AUTO_SERIAL_FLUID_POINTS", "MAX_CHUNK", "WORKER_THREAD_VARIABLES", "auto_workers", "chunk_size",
           "chunks", "connect", "dask_workers", "run_dask", "run_processes", "run_serial"]

MAX_CHUNK = 32
AUTO_SERIAL_FLUID_POINTS = 1000  # below this many fluid points the default is one process


def chunks(items, size):
    """``items`` in consecutive lists of ``size`` (the last may be shorter)."""
    return [items[i:i + size] for i in range(0, len(items), size)]


def chunk_size(n: int, workers: int, requested: int | None) -> int:
    """Points per task: ``requested``, else about 8 tasks per worker, at most MAX_CHUNK."""
    if requested:
        return requested
    # about 8 tasks per worker balances the load; small tasks keep the table fresh
    return max(1, min(MAX_CHUNK, math.ceil(n / (8 * max(workers, 1)))))


def auto_workers(todo) -> int:
    """Default process count: 1 for a small fluid sweep (spawning workers, ~1 s each with the
    scipy import, costs more than ~3 ms points save), else the CPU count."""
    if len(todo) < AUTO_SERIAL_FLUID_POINTS and all(scene.method == "cmc" for _, scene in todo):
        return 1
    return os.cpu_count() or 1


def run_serial(tasks, work, write):
    """Every task in this process, in order."""
    for task in tasks:
        write(work(task))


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


def _init_worker():
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle


def run_processes(workers: int, tasks, work, write):
    """The tasks on ``workers`` spawned local processes (one BLAS/OpenMP thread each)."""
    with _single_threaded_children():
        _run_pool(workers, tasks, work, write)


def _run_pool(workers: int, tasks, work, write):
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    # spawn, not fork: the parent may hold threads (tqdm's monitor, BLAS) that fork would copy broken
    context = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_init_worker)
    pending = set()
    try:
        pending = {pool.submit(work, t) for t in tasks}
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


def connect(scheduler):
    """(client, owned): a connected ``scheduler`` Client as it is, or a new Client to the address
    (owned: the caller closes it). SceneError (key "scheduler") without dask or a connection."""
    if hasattr(scheduler, "submit"):
        return scheduler, False
    try:
        from dask.distributed import Client
    except ImportError:
        raise SceneError(f"--scheduler needs the optional package dask[distributed], which is not installed: "
                         f"{install_hint('parallel')}", "scheduler") from None
    try:
        return Client(scheduler, timeout="20s"), True
    except (OSError, TimeoutError) as exc:
        raise SceneError(f"scheduler: cannot connect to {scheduler!r} ({exc})", "scheduler") from None


def dask_workers(client) -> int:
    """The cluster's worker threads (at least 1)."""
    workers = client.scheduler_info().get("workers", {})
    return max(sum(w.get("nthreads", 1) for w in workers.values()), 1)


def run_dask(client, tasks, work, write):
    """The tasks on a Dask cluster (results written as they complete)."""
    from dask.distributed import as_completed

    futures = []
    try:
        futures = [client.submit(work, t, pure=False) for t in tasks]
        for fut in as_completed(futures):
            write(fut.result())
    except BaseException:
        with contextlib.suppress(Exception):
            client.cancel(futures)
        raise
