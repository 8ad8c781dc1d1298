"""``solve(scene)``: build the dimensionless Problem once and run one method on it."""

from __future__ import annotations

import importlib

from .errors import SceneError
from .result import Result
from .scene import METHODS, Scene


def _method_options(scene: Scene, method: str) -> dict:
    s = scene.solver
    options = {}
    if method == "fe":
        options = {"order": s.order, "elements": s.elements, "cap": s.cap}
    elif method in ("shooting", "bvp"):
        options = {"cap": s.cap}
    if s.tolerance is not None and method != "cmc":
        options["tol"] = s.tolerance
    return options


def solve(scene: Scene, method: str | None = None, **options) -> Result:
    """All equilibria of ``scene`` found by ``method``, smallest free area first.

    Parameters
    ----------
    scene : Scene
        A validated scene (``Scene.from_toml``, ``Scene.default()``).
    method : str, optional
        "auto" (fluid solver for mu = 0, finite elements otherwise), "cmc", "fe", "shooting"
        or "bvp"; default: the scene's ``[solver] method``.
    **options
        Passed to the method (e.g. ``order``, ``elements`` for "fe"), overriding the scene's.

    Raises
    ------
    SceneError, InfeasibleGeometry, NotConverged
        See :mod:`femcapsule.errors`.
    """
    chosen = method or scene.solver.method
    if chosen not in METHODS:
        raise SceneError(f"method = {chosen!r}: allowed values are {', '.join(METHODS)}", "solver.method")
    if chosen == "auto":
        chosen = "cmc" if scene.shear_modulus == 0 else "fe"
    if chosen == "cmc" and scene.shear_modulus > 0:
        raise SceneError("method \"cmc\" needs capsule.shear_modulus = 0", "solver.method")
    problem = scene.problem()
    module = importlib.import_module(f"femcapsule.{chosen}")
    kwargs = _method_options(scene, chosen)
    kwargs.update(options)
    solutions = module.solve(problem, **kwargs)
    solutions = sorted(solutions, key=lambda e: e.free_area)
    return Result(problem=problem, method=chosen, solutions=solutions, scene=scene)
