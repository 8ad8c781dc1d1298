"""Families of bending equilibria followed in one scene parameter: the arclength adapter of the
shear + Helfrich FE system (:mod:`femcapsule.fe.bending`), as :mod:`femcapsule.fe.paths` is for
the model without bending.

F(u, lam) = 0 is the residual of :class:`~femcapsule.fe.bending.BendingSystem` on a fixed graded
P2 mesh, lam a scene parameter in its canonical unit (:mod:`femcapsule.parameters`: the contact
or sphere diameter, volume, area, shear modulus, suction, and ``capsule.bending_modulus`` in J).
The Jacobian is the system's exact one; dF/dlam is a central difference of the residual (the scene
quantity changes the Problem through :func:`femcapsule.parameters.problem_at`; its error, ~1e-10
relative, only tilts the tangent and the bordering, not the points, which solve F = 0).
Observed coordinates, events (the seal lost, the tension vanishing or diverging, P_c = 0, the neck
closing) and stall ends are those of :class:`femcapsule.fe.paths.ParameterPath`, named by
:mod:`femcapsule.families`: a family ends in the same words with and without bending.

Mesh re-grading: the boundary layers have the width lambda = sqrt(kappa_bar / tau), which changes
along the path (with kappa itself, with the rim tension as the contact shrinks). The grading beta
of the mesh (:func:`femcapsule.fe.bending_solve.grading_for`) is fixed while the continuation runs
(the unknowns are nodal values of one mesh); when the end-element fraction it asks for at an
accepted point differs from the mesh's by more than the factor :data:`REGRADE_FACTOR`, the
continuation stops there, the solution is carried to the re-graded mesh (the fields evaluated at
the same material points, :func:`regrade`) and solved there by Newton, and the continuation goes
on from it in the same direction. The family is the union of these segments (arc lengths offset
so that they increase along it).

kappa -> 0: the layer width falls like sqrt(kappa) and the grading saturates at
``MIN_END_FRACTION``; a path in the bending modulus is therefore followed down to
``KAPPA_FLOOR_FRACTION`` of the upper end of its range only. The value kappa = 0 itself is the
model without bending (:mod:`femcapsule.maps` reports it from the FE solver without bending).

Failure modes: ValueError / SceneError for a bad parameter or range; NotConverged when the start
does not converge on the path's mesh.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse.linalg as spla

from .. import arclength, families
from ..errors import NotConverged, SceneError
from ..geometry import TWO_PI
from ..parameters import Parameter, problem_at
from . import bending_solve as bs
from .bending import K, R, TAU, THETA, BendingSystem, grading, material, newton
from .paths import NECK_FLOOR, STALL_NECK, STALL_TENSION, WEIGHTS

ELEMENTS = 64                 # P2 elements per region of the continuation mesh
ORDER = 2
REGRADE_FACTOR = 1.5          # end-element fraction wanted / used beyond this (either way): re-grade
KAPPA_FLOOR_FRACTION = 1e-3   # a bending-modulus path stops at this fraction of its range's top
DIFFERENCE_STEP = 1e-6        # relative step of dF/dlam
MAX_SEGMENTS = 40


def tolerance_for(kappa_bar: float) -> float:
    """Newton's tolerance (max-norm of the residual) at kappa_bar: 1e-10, as fe.bending_solve, but
    not below 1e-13 / kappa_bar -- the curvature rows carry Q / kappa_bar, so their round-off grows
    like 1 / kappa_bar (a bending-modulus path goes down to 1e-3 of its top)."""
    return max(1e-10, 1e-13 / max(kappa_bar, 1e-12))


class _Regrade(arclength.Interrupted):
    """Raised after an accepted point whose layer width asks for another mesh grading."""


def end_fraction(system: BendingSystem, u) -> float:
    """1 - beta wanted at ``u``: :func:`bs.grading_for` with the smaller of the outer rim tension
    and the tension in the pipette (P_c + 1), as :func:`bs.solve` chooses it."""
    _, free, _, _, pc = system.split(u)
    rc, kap = system.problem.contact_radius, system.kappa
    k_rim, th_rim = free[K, -1], free[THETA, -1]
    outer = free[TAU, -1] - 0.5 * kap * ((math.sin(th_rim) / rc) ** 2 - k_rim ** 2)
    return 1.0 - bs.grading_for(kap, min(outer, pc + 1.0))


def _inverse_grading(target, beta: float, kind: str):
    """xi with g(xi) = target (the graded maps of fe/bending.py are strictly increasing)."""
    grid = np.linspace(0.0, 1.0, 2049)
    xi = np.interp(target, grading(grid, beta, kind)[0], grid)
    for _ in range(6):
        g, gx = grading(xi, beta, kind)
        xi = np.clip(xi - (g - target) / gx, 0.0, 1.0)
    return xi


def regrade(system: BendingSystem, u, new: BendingSystem) -> np.ndarray:
    """u of ``system`` carried to ``new`` (another grading beta and/or number of elements): the
    fields evaluated at the material points of ``new``'s nodes (same a: g_old(xi_old) =
    g_new(xi_new) in both regions). A start for Newton on ``new`` (interpolation error O(h^3))."""
    cap, free, a_cap, a_t, pc = system.split(u)
    parts = []
    for kind, fields in (("cap", cap), ("free", free)):
        g_new = grading(new.xi_nodes, new.beta, kind)[0]
        xi_old = _inverse_grading(g_new, system.beta, kind)
        xi_old[0], xi_old[-1] = 0.0, 1.0
        parts.append(system.evaluate_at(fields, xi_old)[0].ravel())
    return np.concatenate(parts + [[a_cap, a_t, pc]])


class BendingPath(arclength.Problem):
    """F(u, lam) of the bending FE system on one mesh (``elements`` P2 per region, grading
    ``beta``) for ``scene`` with ``param`` = lam (canonical units); see the module docstring."""

    easy_iterations = 3

    def __init__(self, scene, param: Parameter, elements: int, beta: float, kappa_floor: float):
        self.scene, self.param = scene, param
        self.base = scene.problem()
        self.elements, self.beta = int(elements), float(beta)
        self.lam_scale = float(param.scale(scene))
        self.tolerance = tolerance_for(kappa_floor)
        self._systems: dict = {}

    def system(self, lam: float) -> BendingSystem:
        key = float(lam)
        found = self._systems.get(key)
        if found is None:
            try:
                problem = problem_at(self.scene, self.param, key, base=self.base)
            except SceneError as exc:
                raise ValueError(str(exc)) from None          # outside the parameter's range
            if not problem.kappa > 0:
                raise ValueError("the bending modulus must be > 0 on a bending path")
            found = BendingSystem(problem, ORDER, self.elements, self.beta, problem.kappa)
            if len(self._systems) >= 8:
                self._systems.pop(next(iter(self._systems)))
            self._systems[key] = found
        return found

    def linearize(self, x, lam):
        system = self.system(lam)
        # the corrector compares the residual of this point with the tolerance of its own kappa
        self.tolerance = tolerance_for(system.kappa)
        with np.errstate(all="ignore"):
            res, jac, _ = system.residual(x, jacobian=True)
        if not np.all(np.isfinite(res)):
            raise ValueError("non-finite residual")
        lu = spla.splu(jac)

        def solve(rhs):
            out = lu.solve(np.asarray(rhs, dtype=float))
            if not np.all(np.isfinite(out)):
                raise ValueError("singular Jacobian")
            return out

        return res, solve, (system, x)

    def _residual(self, x, lam):
        with np.errstate(all="ignore"):
            res = self.system(lam).residual(x)[0]
        if not np.all(np.isfinite(res)):
            raise ValueError("non-finite residual")
        return res

    def parameter_derivative(self, x, lam):
        h = DIFFERENCE_STEP * max(abs(lam), self.lam_scale)
        if self.param.key == "capsule.bending_modulus":
            h = min(h, 0.5 * lam)                            # kappa stays > 0
        return (self._residual(x, lam + h) - self._residual(x, lam - h)) / (2.0 * h)

    def observe(self, dx, dlam, x, lam):
        area = self.base.area
        return np.array([WEIGHTS[0] * dx[-1] / (1.0 + abs(x[-1])), WEIGHTS[1] * dx[-3] / area,
                         WEIGHTS[2] * dx[-2] / area, dlam / self.lam_scale])

    def events(self, x, lam, data):
        system, _ = data
        _, free, a_cap, a_t, pc = system.split(x)
        return {families.CANNOT_SEAL: ((a_t - a_cap) / TWO_PI, True),
                families.TENSION_VANISHES: (pc + 1.0 - families.TENSION_FLOOR, True),
                families.TENSION_DIVERGES: (families.TENSION_CEILING - pc, True),
                families.PRESSURE_ZERO: (pc, False),
                families.NECK_CLOSING: (float(np.min(free[R])) - NECK_FLOOR, True)}

    def stall_kind(self, point) -> str | None:
        """As :meth:`femcapsule.fe.paths.ParameterPath.stall_kind`: the end a stall has approached."""
        system, _ = point.data
        _, free, a_cap, a_t, pc = system.split(point.x)
        if pc > STALL_TENSION:
            return families.TENSION_DIVERGES
        if float(np.min(free[R])) < STALL_NECK:
            return families.NECK_CLOSING
        if (a_t - a_cap) / TWO_PI < families.SEAL_NEAR:
            return families.CANNOT_SEAL
        return None

    def equilibrium(self, point: arclength.Point, info: dict | None = None):
        """The Equilibrium of a family point on its continuation mesh (not refined)."""
        system, u = point.data if point.data is not None else self.linearize(point.x, point.lam)[2]
        return bs.build(system, u, dict(info or {}, elements=system.elements, order=system.order, cap_model="free",
                                        mesh="graded", path="bending family followed by pseudo-arclength"))


@dataclass
class BendingFamily:
    """A bending family followed in one parameter (the interface of :class:`fe.paths.FamilyPath`):
    points, located events and the two ends in order along the family, the points at the requested
    values (every passage), the last segment's adapter (``path``) and how often it was re-graded."""

    path: BendingPath
    points: list = field(default_factory=list)
    events: list = field(default_factory=list)
    ends: list = field(default_factory=list)
    outputs: list = field(default_factory=list)
    regrades: int = 0


def state_from(eq, system: BendingSystem) -> np.ndarray:
    """The unknowns of ``system`` from a bending Equilibrium's profile (any mesh or method): r,
    theta, k_m, Q, tau_m of each region by cubic splines (the cap in sqrt(a), regular at the pole;
    the free region in a) at the nodes' material points, and a_cap, a_t, P_c. ValueError when the
    profile has no curvature fields (an equilibrium without bending)."""
    from scipy.interpolate import CubicSpline

    from ..result import CAP, FREE

    prof, prob = eq.profile, system.problem
    if prof.k_m is None or prof.q is None:
        raise ValueError("bending path: the start has no curvature profile (an equilibrium without bending)")
    a_cap, a_t = eq.cap_area, prob.rim_area - eq.free_area
    parts = []
    for region, code, a0, a1 in (("cap", CAP, 0.0, a_cap), ("free", FREE, a_t, prob.rim_area)):
        sel = prof.region == code
        a_p = prof.a[sel]
        keep = np.concatenate([[True], np.diff(a_p) > 0])
        var = np.sqrt(a_p[keep]) if region == "cap" else a_p[keep]
        a_n = material(region, system.xi_nodes, system.beta, a0, a1)[0]
        x = np.sqrt(a_n) if region == "cap" else a_n
        values = [CubicSpline(var, getattr(prof, name)[sel][keep])(x) for name in ("r", "theta", "k_m", "q", "tau_m")]
        if region == "cap":
            values[0][0], values[1][0], values[3][0] = 0.0, 0.0, 0.0
        parts.append(np.array(values).ravel())
    return np.concatenate(parts + [[a_cap, a_t, eq.internal_pressure_ratio]])


def path_for(scene, param: Parameter, start, bounds, *, elements: int = ELEMENTS):
    """(BendingPath, u0) for following ``start`` (a bending Equilibrium of ``scene``, any mesh or
    method) in ``param``: its profile carried to a P2 mesh of ``elements`` per region graded for
    its layer width (:func:`state_from`), solved there by Newton. NotConverged if that fails."""
    problem = scene.problem()
    if not problem.kappa > 0 or start.bending is None:
        raise ValueError("bending path: the scene and the start need a bending modulus > 0")
    kappa_floor = problem.kappa
    if param.key == "capsule.bending_modulus":
        kappa_floor = problem.kappa * min(1.0, max(min(bounds), KAPPA_FLOOR_FRACTION * max(bounds))
                                          / scene.bending_modulus)
    tension = min(start.bending.outer_rim_tension, start.internal_pressure_ratio + 1.0)
    path = BendingPath(scene, param, elements, bs.grading_for(problem.kappa, tension), kappa_floor)
    system = path.system(param.value(scene))
    u, _, _ = newton(system, state_from(start, system), tol=tolerance_for(system.kappa))
    return path, u


def _segment_progress(path: BendingPath, outer):
    def progress(point):
        if outer is not None:
            outer(point)
        system, u = point.data
        want, have = end_fraction(system, u), 1.0 - path.beta
        if max(want / have, have / want) > REGRADE_FACTOR:
            raise _Regrade(f"layer width changed: end fraction {have:.3g} -> {want:.3g}")
    return progress


def _one_way(scene, param, path, u0, lam0, way, bounds, targets, progress, max_steps, max_step=0.3):
    """The branch from (u0, lam0) in direction ``way`` as a list of segments [(path, Branch)]."""
    segments = []
    s0, regrades = 0.0, 0
    for _ in range(MAX_SEGMENTS):
        branch = arclength.continue_family(path, u0, lam0, direction=way, bounds=bounds, targets=targets,
                                           first_step=min(0.05, max_step), max_step=max_step, min_step=1e-6, max_steps=max_steps,
                                           progress=_segment_progress(path, progress))
        for item in {id(p): p for p in list(branch.points) + [e.point for e in branch.events]
                     + [p for _, p in branch.outputs] + ([branch.end.point] if branch.end else [])}.values():
            item.s += s0
        segments.append((path, branch))
        end = branch.end
        if end is None or end.kind != "interrupted" or not isinstance(end.cause, _Regrade):
            break
        # re-grade at the last accepted point and go on from there in the direction it was heading
        last = end.point
        system, u = last.data
        new = BendingPath(scene, param, path.elements, 1.0 - end_fraction(system, u), 0.0)
        new.tolerance, new.lam_scale = path.tolerance, path.lam_scale
        try:
            target_system = new.system(last.lam)
            u0, _, _ = newton(target_system, regrade(system, u, target_system), tol=tolerance_for(target_system.kappa))
        except (NotConverged, ValueError):
            branch.end = arclength.Event("stalled", last, True, "re-graded mesh did not converge")
            break
        branch.points.pop()                      # the segment's last point starts the next one
        path, lam0, s0 = new, last.lam, last.s
        way = 1.0 if last.tlam >= 0 else -1.0
        regrades += 1
        # a target met exactly at the restart is recorded once, by the segment that reached it
        targets = [t for t in targets if t != lam0]
    return segments, regrades


def follow(scene, param: Parameter, start, bounds, *, direction: float = 0.0, targets=(), elements: int = ELEMENTS,
           progress=None, max_steps: int = 400, max_step: float = 0.3) -> BendingFamily:
    """The bending family of ``start`` (an FE bending Equilibrium of ``scene``) in ``param`` within
    ``bounds`` (canonical units), as :func:`femcapsule.fe.paths.follow`: ``direction`` > 0 only
    towards larger values, < 0 smaller, 0 both ways; ``targets`` the values whose equilibria are
    wanted (every passage). Folds and ends are located events; the mesh is re-graded along it.
    ``max_step`` bounds the arclength step (observed metric): smaller for points closely spaced
    through a fold (a target crossed twice within one step is not output)."""
    lo, hi = min(bounds), max(bounds)
    if param.key == "capsule.bending_modulus":
        lo = max(lo, KAPPA_FLOOR_FRACTION * hi)
    path, u0 = path_for(scene, param, start, (lo, hi), elements=elements)
    lam0 = param.value(scene)
    ways = [d for d in (-1.0, 1.0) if direction == 0 or d * direction > 0]
    result = BendingFamily(path)
    outputs, ends = [], []
    for way in ways:
        segments, regrades = _one_way(scene, param, path, u0, lam0, way, (lo, hi), targets, progress, max_steps,
                                      max_step)
        result.regrades += regrades
        pts = [p for _, b in segments for p in b.points]
        evs = [e for _, b in segments for e in b.events]
        outs = [p for _, b in segments for _, p in b.outputs]
        end = segments[-1][1].end
        if way < 0 and len(ways) == 2:
            for item in {id(p): p for p in pts + [e.point for e in evs] + outs + ([end.point] if end else [])}.values():
                item.s = -item.s
            result.points = list(reversed(pts[1:])) + result.points
            result.events = list(reversed(evs)) + result.events
            outputs = list(reversed(outs)) + outputs
        else:
            result.points += pts
            result.events += evs
            outputs += outs
        if end is not None:
            ends.append(end)
    result.ends = ends
    seen = set()
    for point in outputs:
        key = (round(point.lam, 12), round(float(point.x[-1]), 9))
        if key not in seen:
            seen.add(key)
            result.outputs.append(point)
    return result


def polish(path: BendingPath, point: arclength.Point, accuracy: float = 1e-6, max_elements: int = 1024,
           release: bool = True):
    """The bending Equilibrium at a family point refined to ``accuracy``: the mesh of the point
    doubled (same grading) until the Richardson estimate of :func:`bs.richardson` is below it (as
    :func:`femcapsule.fe.bending_solve.solve` refines), with E, G (``release``) and the warnings
    of that solver. Neighbouring points of a family need about the same mesh: the first mesh tried
    is the one the previous polish on ``path`` ended on (its half mesh the one before). InfeasibleGeometry
    if the refined point has lost its seal."""
    system, u = point.data
    tol = tolerance_for(system.kappa)
    half, estimate = None, None
    hint = getattr(path, "polished_elements", system.elements)
    while system.elements * 2 <= min(hint, max_elements):
        # straight to the previous point's mesh: the last doubling's coarse solution is its half mesh
        finer = BendingSystem(system.problem, system.order, system.elements * 2, system.beta, system.kappa)
        try:
            uf, _, _ = newton(finer, bs.transfer(system, u, finer), tol=tol)
        except NotConverged:
            break
        half, system, u = (system, u), finer, uf
    estimate, half = bs.richardson(system, u, tol=tol, half=half)
    meshes, warnings = [system.elements], []
    while (estimate is None or estimate > accuracy) and system.elements * 2 <= max_elements:
        finer = BendingSystem(system.problem, system.order, system.elements * 2, system.beta, system.kappa)
        try:
            uf, _, _ = newton(finer, bs.transfer(system, u, finer), tol=tol)
        except NotConverged:
            break
        estimate, _ = bs.richardson(finer, uf, tol=tol, half=(system, u))
        system, u = finer, uf
        meshes.append(system.elements)
    path.polished_elements = system.elements
    families.check_sealed(system.problem, u[-1], (u[-2] - u[-3]) / TWO_PI)
    if estimate is None or estimate > accuracy:
        warnings.append(f"bending FE: discretisation error estimate {estimate} above the accuracy {accuracy:g} "
                        f"at {system.elements} elements per region")
    info = {"elements": system.elements, "order": system.order, "dofs": system.size, "cap_model": "free",
            "mesh": "graded", "grading_ratio": (1.0 + system.beta) / (1.0 - system.beta), "error_estimate": estimate,
            "accuracy": accuracy, "refinements": meshes, "warnings": warnings, "assembly": "numpy",
            "path": "bending family followed by pseudo-arclength"}
    if release:
        try:
            info["release_rate"] = float(bs.release_rate(system, u, tol=tol))
        except NotConverged as exc:
            warnings.append(f"energy release rate not established: a neighbouring contact did not converge ({exc})")
            info["release_rate"] = None
    return bs.build(system, u, info)


__all__ = ["BendingPath", "BendingFamily", "follow", "path_for", "polish", "regrade", "end_fraction", "state_from"]


def refine_fold(fam: BendingFamily, fold: arclength.Event, elements: int = 2 * ELEMENTS) -> tuple:
    """The fold ``fold`` of ``fam`` located again on ``elements`` P2 elements per region (twice the
    continuation mesh, same grading): (value there, its estimated error = |difference to the
    continuation mesh's fold| / 15, the fold converging like the scalars, O(h^4)); (the coarse
    value, None) when the finer continuation does not reach a fold. It starts from the family's
    point before the fold (where the Jacobian is regular), carried to the finer mesh."""
    before = [p for p in fam.points if p.data is not None and 1e-9 < abs(p.s - fold.point.s)
              and (p.s - fold.point.s) * (fam.points[0].s - fold.point.s) > 0]
    if not before:
        return float(fold.point.lam), None
    start = min(before, key=lambda p: abs(p.s - fold.point.s))
    system, u = start.data
    coarse = fam.path
    fine = BendingPath(coarse.scene, coarse.param, elements, system.beta, 0.0)
    fine.tolerance, fine.lam_scale = coarse.tolerance, coarse.lam_scale
    span = abs(fold.point.lam - start.lam)
    bounds = (start.lam - 4 * span - fine.lam_scale, start.lam + 4 * span + fine.lam_scale)
    try:
        target = fine.system(start.lam)
        u0, _, _ = newton(target, bs.transfer(system, u, target), tol=tolerance_for(target.kappa))
        branch = arclength.continue_family(fine, u0, start.lam, direction=1.0 if fold.point.lam > start.lam else -1.0,
                                           bounds=bounds, first_step=0.01, max_step=0.05, min_step=1e-8,
                                           max_steps=200)
    except (NotConverged, ValueError, ArithmeticError, np.linalg.LinAlgError):
        return float(fold.point.lam), None
    folds = [e for e in branch.events if e.kind == families.FOLD]
    if not folds:
        return float(fold.point.lam), None
    value = float(folds[0].point.lam)
    return value, abs(value - float(fold.point.lam)) / 15.0
