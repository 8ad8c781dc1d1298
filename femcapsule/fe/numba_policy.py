"""Which element loops a solve uses: numpy, or the numba-compiled loops once a process has done
enough FE work to earn back the cost of loading numba.

The measurement (2-core shared machine, December 2026; ``benchmarks/bench_all.py --only g``
repeats the end-to-end part)
-----------------------------------------------------------------------------------------
* Loading the compiled loops costs a process about LOAD_SECONDS: ``import numba`` (0.12-0.2 s)
  and loading the two cached loops on their first call (0.12-0.19 s); whole processes of
  ``femcapsule solve default.toml --json``: 0.91-0.93 s with numpy, 1.24-1.29 s with numba. When
  numba's on-disk cache is cold (once per installation, or after an edit of the FE math)
  compiling takes ~2-5 s more.
* Per evaluation the compiled loops save, against the numpy loops, about
  RESIDUAL_SAVING_US + RESIDUAL_SAVING_US_PER_ELEMENT x (regions x elements) on a residual
  (P2: 45 us at 8 elements per region, 54 us at 32, 400 us at 1024) and
  JACOBIAN_SAVING_US + JACOBIAN_SAVING_US_PER_ELEMENT x (regions x elements) on a Jacobian
  (110 us at 8, 120 us at 32, 610-700 us at 1024).
* So what a command does decides: a solve of the default scene evaluates 7 residuals and 5
  Jacobians (~1 ms to save: numba never pays off); the hardest single solves (P_c -> -1 at
  mu = 40, ~1000 evaluations) save ~0.1 s; a 40-step FE sequence (~440) ~0.04 s; a 400-point FE
  sweep (~13000 evaluations, most of them in the infeasible points' continuations) ~1 s.
  Whole processes, interleaved, medians (auto vs compiled from the start vs numpy only):
  ``solve default.toml --json`` 0.93 / 1.29 / 0.91 s; ``sequence`` of 40 contact diameters
  1.20 / 1.95 / 1.16 s; ``sweep`` of 400 FE points on 1 process (best of 6) 5.4 / 4.9 / 5.9 s
  (the policy switches after 44 of the 400 points).

The rule (rent or buy)
----------------------
In "auto" mode every solve starts with numpy and the policy adds up what the compiled loops would
have saved (:func:`account`, from the cost model above: deterministic, no clocks). Once that
exceeds the cost of loading them, the next solve loads them and every later one uses them. So a
process never spends more than about twice the optimum on assembly overhead whatever it does
(the classic bound of the ski-rental rule), a one-off solve or a sequence never imports numba,
and a long sweep or study switches early in its run. A solve uses one assembly throughout (the
switch happens between solves), so the ``assembly`` reported in its info is the one that ran; the
two agree to round-off (``tests/test_fe.py``).

Modes: "auto" (default), "numpy", "compiled" (from the first solve, when numba is installed);
the environment variable ``FEMCAPSULE_NUMBA=0`` selects "numpy", ``FEMCAPSULE_NUMBA=1``
"compiled"; :func:`set_mode` / :func:`using` change it in a process (tests, benchmarks, or a
command that knows it will run many solves).
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.util
import os

MODES = ("auto", "numpy", "compiled")
LOAD_SECONDS = 0.35
RESIDUAL_SAVING_US = 42.0
RESIDUAL_SAVING_US_PER_ELEMENT = 0.17
JACOBIAN_SAVING_US = 105.0
JACOBIAN_SAVING_US_PER_ELEMENT = 0.27


def _mode_from_environment() -> str:
    return {"0": "numpy", "1": "compiled"}.get(os.environ.get("FEMCAPSULE_NUMBA", "").strip(), "auto")


_state = {"mode": _mode_from_environment(), "saving_us": 0.0, "available": None, "loaded": None, "failure": None}


def compiled_available() -> bool:
    """Whether the compiled loops can be used: numba is installed and FEMCAPSULE_NUMBA is not 0.
    (Cheap: does not import numba.)"""
    if _state["available"] is None:
        _state["available"] = importlib.util.find_spec("numba") is not None
    return _state["available"] and _mode_from_environment() != "numpy"


def mode() -> str:
    return _state["mode"]


def set_mode(new: str) -> str:
    """Set the mode ("auto", "numpy", "compiled"); returns the previous one."""
    if new not in MODES:
        raise ValueError(f"assembly mode must be one of {MODES}, got {new!r}")
    previous, _state["mode"] = _state["mode"], new
    return previous


@contextlib.contextmanager
def using(new: str):
    """``with using("numpy"): ...`` runs the block in mode ``new`` and restores the previous mode."""
    previous = set_mode(new)
    try:
        yield
    finally:
        set_mode(previous)


def choose() -> str:
    """The assembly of the next solve: "numpy" or "compiled" (see the module docstring). Choosing
    "compiled" the first time imports the compiled loops; if that fails (a broken numba
    installation) the process stays with numpy (``_state["failure"]`` says why) rather than fail."""
    wanted = _state["mode"]
    if wanted == "auto":
        wanted = "compiled" if _state["saving_us"] >= 1e6 * LOAD_SECONDS else "numpy"
    return "compiled" if wanted == "compiled" and compiled_available() and _load_compiled() else "numpy"


_import = importlib.import_module


def _load_compiled() -> bool:
    if _state["loaded"] is None:
        try:
            _import("femcapsule.fe.compiled")
            _state["loaded"] = True
        except Exception as exc:  # noqa: BLE001 - any failure of numba's import leaves numpy
            _state["loaded"], _state["failure"] = False, f"{type(exc).__name__}: {exc}"
    return _state["loaded"]


def account(assembly: str, region_elements: int, jacobian: bool) -> None:
    """Add what the compiled loops would have saved on one numpy evaluation of ``region_elements``
    (regions x elements per region) elements: a residual, or with ``jacobian`` its derivatives."""
    if assembly != "numpy":
        return
    if jacobian:
        _state["saving_us"] += JACOBIAN_SAVING_US + JACOBIAN_SAVING_US_PER_ELEMENT * region_elements
    else:
        _state["saving_us"] += RESIDUAL_SAVING_US + RESIDUAL_SAVING_US_PER_ELEMENT * region_elements


def estimated_saving() -> float:
    """Seconds the compiled loops would have saved this process so far (on its numpy evaluations)."""
    return _state["saving_us"] * 1e-6


def reset() -> None:
    """Forget the accumulated savings (tests)."""
    _state["saving_us"] = 0.0
