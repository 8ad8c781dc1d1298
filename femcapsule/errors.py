"""The error hierarchy of femcapsule.

Every failure a user can cause or meet is one of these; the CLI maps each to exit status 2 and
a single ``error: ...`` line.

``FemcapsuleError``
    base class of everything raised on purpose.
``SceneError`` (also a ``ValueError``)
    malformed input: unknown or missing key, wrong unit, value out of its allowed range. The
    message names the key and the allowed range.
``InfeasibleGeometry``
    the input is well formed but no equilibrium can exist (for instance the capsule cannot seal
    in the pipette at this contact diameter). The message says why, with the numbers.
``NotConverged``
    an iterative method stopped without meeting its tolerance; ``history`` holds the residual
    norms of the iterations made.
``MissingDependency`` (also an ``ImportError``)
    an optional package a feature needs is not installed; the message names the pip command
    that installs it (:func:`require`).

``MeshRefinementWarning`` is not an error: the finite-element solver refined the mesh beyond
the elements asked for to reach its accuracy target (the result's ``info.refinements`` lists
the meshes).
An equilibrium that is found but fails a physical validity check (Pc < 0, negative wall
reaction, wall crossing, bending not negligible) is not an error: it is returned with the check
in its ``warnings``, never silently dropped.
"""

from __future__ import annotations


class FemcapsuleError(Exception):
    """Base class of all errors raised by femcapsule on purpose."""


class SceneError(FemcapsuleError, ValueError):
    """Malformed input; the message names the offending key and its allowed range."""

    def __init__(self, message: str, key: str | None = None):
        super().__init__(message)
        self.key = key


class InfeasibleGeometry(FemcapsuleError):
    """Well-formed input for which no equilibrium exists; the message says why."""


class NotConverged(FemcapsuleError):
    """An iterative solver did not meet its tolerance.

    Attributes
    ----------
    history : list of float
        Residual norm after each iteration (may be empty).
    """

    def __init__(self, message: str, history=None):
        super().__init__(message)
        self.history = list(history or [])


class MissingDependency(FemcapsuleError, ImportError):
    """An optional package is not installed; the message names the pip command that adds it."""


# optional package -> the extra of pyproject.toml that installs it
EXTRAS = {"meshio": "export", "h5py": "export", "pyvista": "render", "vtk": "render", "dask": "parallel",
          "distributed": "parallel", "pandas": "pandas", "pyinstrument": "bench"}


def install_hint(extra: str) -> str:
    """The pip command that installs the extra ``extra``: from the package index, and from a clone."""
    return f'pip install "femcapsule[{extra}]" (from a clone of the repository: pip install ".[{extra}]")'


def missing(module: str, purpose: str, because: str = "") -> MissingDependency:
    """The MissingDependency for the optional package ``module`` that ``purpose`` needs, naming
    the pip command of its extra (:data:`EXTRAS`)."""
    top = module.split(".")[0]
    extra = EXTRAS.get(top)
    how = install_hint(extra) if extra else f"pip install {top}"
    return MissingDependency(f"{purpose} needs the optional package {top}{because}, which is not installed: {how}")


def require_installed(module: str, purpose: str) -> None:
    """MissingDependency (:func:`missing`) unless ``module`` can be found; imports nothing."""
    import importlib.util

    if importlib.util.find_spec(module.split(".")[0]) is None:
        raise missing(module, purpose)


def require(module: str, purpose: str):
    """Import and return the optional module ``module`` (e.g. "pandas"), or raise
    MissingDependency saying that ``purpose`` (e.g. "Result.to_frame()") needs it and which pip
    command installs it."""
    import importlib

    top = module.split(".")[0]
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        name = (exc.name or top).split(".")[0]
        raise missing(top, purpose, "" if name == top else f" (its dependency {name} is missing)") from None
    except ImportError as exc:  # installed, but it cannot load (e.g. a system library is missing)
        raise MissingDependency(f"{purpose} needs {top}, which is installed but cannot be imported: {exc}") from None


class MeshRefinementWarning(UserWarning):
    """The FE mesh was refined beyond the elements asked for, to reach the accuracy target."""


# ---- the one vocabulary of outcomes --------------------------------------------------------
# How solving one scene ended, wherever a status is reported: sweep tables, sequence steps, the
# stability matrix, the fuzz report. "ok": equilibria found (and, where checked, verified);
# "invalid": SceneError; "infeasible": InfeasibleGeometry (no equilibrium, said why);
# "not_converged": NotConverged; "time_limit": stopped by a time limit; "internal_error": any
# other exception (a bug, recorded and reported as such).
OK, INVALID, INFEASIBLE, NOT_CONVERGED, TIME_LIMIT, INTERNAL_ERROR = (
    "ok", "invalid", "infeasible", "not_converged", "time_limit", "internal_error")
OUTCOMES = (OK, INVALID, INFEASIBLE, NOT_CONVERGED, TIME_LIMIT, INTERNAL_ERROR)
# the outcomes of a named femcapsule error: refused with a message that says why (acceptable
# endings, unlike a time limit or an internal error)
NAMED_ERRORS = (INVALID, INFEASIBLE, NOT_CONVERGED)


def outcome_of(exc: BaseException) -> str:
    """The outcome (one of OUTCOMES) of a solve that raised ``exc``."""
    if isinstance(exc, SceneError):
        return INVALID
    if isinstance(exc, InfeasibleGeometry):
        return INFEASIBLE
    if isinstance(exc, NotConverged):
        return NOT_CONVERGED
    if isinstance(exc, TimeoutError):
        return TIME_LIMIT
    return INTERNAL_ERROR
