"""femcapsule: mechanics of micropipette adhesion experiments.

Equilibrium shape and membrane tensions of a flaccid capsule (a red cell) adhering to a rigid
test sphere while a micropipette aspirates it (Berk & Evans 1991), from the exact fluid
solution, finite elements (scikit-fem) and independent shooting/BVP solvers.

    >>> import femcapsule
    >>> result = femcapsule.solve(femcapsule.Scene.default())
    >>> result.primary.contact_angle  # radians
"""

from .errors import (FemcapsuleError, InfeasibleGeometry, MeshRefinementWarning, MissingDependency, NotConverged,
                     SceneError)
from .geometry import Problem
from .result import Equilibrium, Result
from .scene import Scene
from .solve import solve

__version__ = "0.1.0"
__all__ = [
    "Scene", "Problem", "solve", "Result", "Equilibrium",
    "FemcapsuleError", "SceneError", "InfeasibleGeometry", "NotConverged", "MissingDependency",
    "MeshRefinementWarning",
]
