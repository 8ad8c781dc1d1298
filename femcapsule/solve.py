"""``solve(scene)`` and the method registry: the one way every study reaches a solver.

The registry (:data:`REGISTRY`) names each method, the module that holds it (imported on first
use: scipy, scikit-fem and numba load only when a scene needs them), the ``[solver]`` settings it
takes from a scene, whether it can start from a given equilibrium and whether it is limited to the
fluid membrane. Sequences, fits, sweeps, studies and the fuzzer ask it instead of importing
solver modules themselves.
"""

from __future__ import annotations

import importlib
import importlib.util
from dataclasses import dataclass

from .errors import InfeasibleGeometry, NotConverged, SceneError
from .result import Equilibrium, Result, order_solutions
from .scene import METHODS, Scene


@dataclass(frozen=True)
class Method:
    """One method of the registry.

    Attributes
    ----------
    name : str
        As in ``[solver] method``.
    module : str
        ``femcapsule.<module>`` holds ``solve(problem, **options) -> list[Equilibrium]``.
    summary : str
        One line for help texts.
    scene_options : tuple of str
        ``[solver]`` settings passed from a scene (``tolerance`` is passed as ``tol``).
    start : str or None
        What ``initial=`` takes: "equilibrium" (an Equilibrium of this method), "unknowns" (its
        ``info["unknowns"]``), or None (no start: the method finds every equilibrium itself).
    fluid_only : bool
        Only for a fluid membrane (shear modulus 0).
    bending : bool
        Solves the model with bending stiffness (``capsule.bending_modulus`` > 0).
    """

    name: str
    module: str
    summary: str
    scene_options: tuple = ()
    start: str | None = None
    fluid_only: bool = False
    bending: bool = False

    def solver(self):
        """The method's ``solve(problem, **options)`` (imports its module)."""
        return importlib.import_module(f"femcapsule.{self.module}").solve

    def available(self) -> bool:
        """Whether the method's module can be imported in this installation."""
        return importlib.util.find_spec(f"femcapsule.{self.module}") is not None

    @property
    def takes_start(self) -> bool:
        return self.start is not None

    def start_from(self, eq: Equilibrium):
        """The ``initial=`` argument that starts this method at ``eq`` (None if it cannot)."""
        if self.start is None or eq.method != self.name:
            return None
        return eq if self.start == "equilibrium" else eq.info.get(self.start)

    def options_from(self, scene: Scene) -> dict:
        """The method's options set by the scene's ``[solver]`` table."""
        s = scene.solver
        options = {key: getattr(s, key) for key in self.scene_options if key != "tolerance"}
        if "tolerance" in self.scene_options and s.tolerance is not None:
            options["tol"] = s.tolerance
        return options


# how each method reaches an equilibrium when it says nothing more specific (SolverInfo.path)
PATHS = {"cmc": "exact fluid solution", "fe": "fluid equilibrium at this scene continued in the shear modulus",
         "shooting": "fluid equilibrium at this scene continued in the shear modulus",
         "bvp": "fluid equilibrium at this scene continued in the shear modulus"}

REGISTRY = {m.name: m for m in (
    Method("cmc", "cmc", "exact fluid solution (unduloids), every equilibrium", fluid_only=True),
    Method("fe", "fe", "finite elements (scikit-fem), shear and bending", ("order", "elements", "cap", "tolerance"),
           start="equilibrium", bending=True),
    Method("shooting", "shooting", "shooting (DOP853 + Newton), shear", ("cap", "tolerance"), start="unknowns"),
    # "bvp" with bending_modulus > 0 is the bending collocation solver (bending_bvp); with 0 it is bvp exactly
    Method("bvp", "bending_bvp", "collocation (scipy solve_bvp), shear and bending", ("cap", "tolerance"),
           bending=True),
)}
assert tuple(REGISTRY) == METHODS[1:], "the registry must list the methods scenes accept"


def method(name: str) -> Method:
    """The registry entry of ``name`` (not "auto"); SceneError naming ``solver.method`` if unknown."""
    try:
        return REGISTRY[name]
    except KeyError:
        raise SceneError(f"method = {name!r}: allowed values are {', '.join(METHODS)}", "solver.method") from None


def resolve(scene: Scene, name: str | None = None) -> str:
    """The method that runs for ``scene``: ``name`` (default the scene's ``[solver] method``), with
    "auto" resolved to the fluid solver for mu = 0 and finite elements otherwise."""
    chosen = name or scene.solver.method
    if chosen not in METHODS:
        raise SceneError(f"method = {chosen!r}: allowed values are {', '.join(METHODS)}", "solver.method")
    if chosen == "auto":
        chosen = scene.method if scene.solver.method == "auto" else ("cmc" if scene.shear_modulus == 0 else "fe")
    if method(chosen).fluid_only and scene.shear_modulus > 0:
        raise SceneError(f"method \"{chosen}\" needs capsule.shear_modulus = 0", "solver.method")
    if scene.bending_modulus > 0 and not method(chosen).bending:
        raise SceneError(f"method \"{chosen}\" has no bending stiffness: capsule.bending_modulus = "
                         f"{scene.bending_modulus:g} J needs a method with bending "
                         f"({', '.join(m.name for m in REGISTRY.values() if m.bending) or 'none installed yet'})",
                         "solver.method")
    return chosen


def solve_problem(problem, name: str, **options) -> list[Equilibrium]:
    """The equilibria of a dimensionless Problem by the method ``name`` with its own options
    (see each method's ``solve``), smallest free area first. For studies that set method options
    a scene does not have (``accuracy``, ``time_limit``, ...)."""
    return sorted(method(name).solver()(problem, **options), key=lambda e: e.free_area)


def solve(scene: Scene, method: str | None = None, *, start: Equilibrium | None = None, analyse: bool | None = None,
          **options) -> Result:
    """All equilibria of ``scene`` found by ``method``, the primary first (see below).

    Parameters
    ----------
    scene : Scene
        A validated scene (``Scene.from_toml``, ``Scene.default()``).
    method : str, optional
        "auto" (fluid solver for mu = 0, finite elements otherwise), "cmc", "fe", "shooting"
        or "bvp"; default: the scene's ``[solver] method``.
    start : Equilibrium, optional
        Start the method at this equilibrium (of a neighbouring scene, same method) instead of
        its own starts, for methods that can (``REGISTRY[name].takes_start``); ignored otherwise.
    analyse : bool, optional
        Give every equilibrium its energy, energy release rate and stability
        (:func:`femcapsule.energy.annotate`, ~5-25 ms each of CPU time); then the primary is the stable
        equilibrium of lowest energy (``Result.primary_rule``), else the one with the smallest
        free area. False: no analysis, smallest free area first (for loops that only compare).
        Default: the scene's ``[solver] stability`` (true unless the scene says false).
    **options
        Passed to the method (e.g. ``order``, ``elements`` for "fe"), overriding the scene's.

    Raises
    ------
    SceneError, InfeasibleGeometry, NotConverged
        See :mod:`femcapsule.errors`.

    Warns
    -----
    MeshRefinementWarning
        ``elements`` was given and the FE solver refined that mesh to reach its accuracy target
        (``accuracy=None`` solves on the mesh asked for; ``eq.info.refinements`` lists the meshes).
    """
    chosen = resolve(scene, method)
    entry = REGISTRY[chosen]
    problem = scene.problem()
    kwargs = entry.options_from(scene)
    if start is not None:
        initial = entry.start_from(start)
        if initial is not None:
            kwargs["initial"] = initial
    kwargs.update(options)
    try:
        solutions = entry.solver()(problem, **kwargs)
    except InfeasibleGeometry as exc:
        # with shear, the family of the fluid solution at this scene can end before the scene's
        # shear modulus while other families reach it: search further before saying "no equilibrium"
        if not (chosen == "fe" and start is None and problem.mu > 0 and not problem.pressureless
                and "initial" not in kwargs):
            raise
        from .search import search

        if problem.kappa > 0:
            # the search's families (fe.paths) are of the model without bending: search that model,
            # then continue what it finds in kappa (the bending solve's own start). Searching the scene
            # with bending itself used those paths on a bending problem and failed with an unrelated
            # "FE Newton did not converge ... (path start)", hiding this InfeasibleGeometry
            plain = search(scene.replace(bending_modulus=0.0), exc)
            try:
                solutions = entry.solver()(problem, **{**kwargs, "initial": plain})
            except (InfeasibleGeometry, NotConverged) as again:
                told = type(again)(f"{again} (tried: {len(plain)} equilibria without bending found by the wider "
                                   f"search, each continued in the bending modulus)")
                told.__dict__.update(again.__dict__)
                raise told from None
        else:
            solutions = search(scene, exc)
    for eq in solutions:
        if eq.info.path is None:
            eq.info.path = PATHS.get(chosen)
    if "elements" in options:
        _warn_if_refined(solutions, options["elements"])
    if scene.solver.stability if analyse is None else analyse:
        from .energy import annotate

        for eq in solutions:
            annotate(eq)
    return Result(problem=problem, method=chosen, solutions=order_solutions(solutions), scene=scene)


def _warn_if_refined(solutions, elements) -> None:
    """MeshRefinementWarning when a solution was solved on more elements than asked for."""
    import warnings

    from .errors import MeshRefinementWarning

    finest = max((s.info.elements or 0 for s in solutions if s.info.refinements), default=0)
    if finest > elements:
        accuracy = solutions[0].info.get("accuracy")
        warnings.warn(f"FE mesh refined from {elements} to {finest} elements per region to reach the error-estimate "
                      f"target {accuracy:g} (eq.info.refinements lists the meshes; accuracy=None solves on "
                      f"{elements} elements)", MeshRefinementWarning, stacklevel=3)


def feasible_volumes(scene: Scene) -> list[tuple[int, float, float]]:
    """(branch, V_min, V_max) in um^3: the volumes for which the *fluid* capsule of ``scene`` (its
    shear modulus set to 0) seals at the scene's contact, one range per unduloid branch."""
    from .cmc import feasible_volume_ranges

    fluid = scene.replace(shear_modulus=0.0, solver={"method": "auto", "variant": "full"})
    rp3 = scene.pipette_radius**3
    return [(b, lo * rp3, hi * rp3) for b, lo, hi in feasible_volume_ranges(fluid.problem())]
