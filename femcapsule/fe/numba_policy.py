"""Which element loops a solve uses: numpy, or the numba-compiled loops once a process has done
enough FE work to earn back the cost of loading numba.

The measurement (benchmarks/bench_all.py and the numbers in docs/performance.md, 2-core machine)
------------------------------------------------------------------------------------------------
* Loading the compiled loops costs a process LOAD_SECONDS: ``import numba`` (0.13-0.3 s) and
  loading the two cached loops on their first call (0.13-0.25 s); 1.8 s once per installation
  when numba's cache is cold.
* Per evaluation the compiled loops save, against the numpy assembly, about
  RESIDUAL_SAVING_US + RESIDUAL_SAVING_US_PER_ELEMENT x (regions x elements) on a residual and
  JACOBIAN_SAVING_US + JACOBIAN_SAVING_US_PER_ELEMENT x (regions x elements) on a Jacobian
  (P2: ~0.15 ms per Newton iteration at 32 elements per region, ~0.9 ms at 1024).
* A solve of the default scene evaluates 7 residuals and 5 Jacobians (the process
  ``femcapsule solve default.toml --json``: 0.86 s with numpy, 1.26 s with numba: numba never pays
  off there); the hardest single solves (P_c -> -1 at mu = 40: ~1000 evaluations, 0.1 s of
  savings) do not either; a 40-step FE sequence (~440) does not; a 400-point FE sweep (~13000:
  ~0.9 s of savings) and the convergence and stability studies do.

The rule (rent or buy)
----------------------
In "auto" mode every solve starts with numpy and the policy adds up what the compiled loops would
have saved (:func:`account`, from the cost model above: deterministic, no clocks). Once that
exceeds the cost of loading them, the next solve loads them and every later one uses them. So a
process never spends more than twice the optimum on assembly overhead whatever it does (the
classic bound of the ski-rental rule), a one-off solve never imports numba, and a long sweep
or study switches early in its run. A solve uses one assembly throughout (the switch happens
between solves), so the ``assembly`` reported in its info is the one that ran.

Modes: "auto" (default), "numpy", "compiled" (from the first solve, when numba is installed);
the environment variable ``FEMCAPSULE_NUMBA=0`` selects "numpy", ``FEMCAPSULE_NUMBA=1``
"compiled"; :func:`set_mode` / :func:`using` change it in a process (tests, benchmarks).
"""

from __future__ import annotations

import contextlib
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


_state = {"mode": _mode_from_environment(), "saving_us": 0.0, "available": None}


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
    """The assembly of the next solve: "numpy" or "compiled" (see the module docstring)."""
    wanted = _state["mode"]
    if wanted == "auto":
        wanted = "compiled" if _state["saving_us"] >= 1e6 * LOAD_SECONDS else "numpy"
    return "compiled" if wanted == "compiled" and compiled_available() else "numpy"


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
