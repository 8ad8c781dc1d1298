"""Families of FE equilibria followed in any scene parameter, through folds.

The FE system of a scene is F(x, lam) = 0 with x the packed unknowns (nodal r, theta, tau of cap
and free region; a_cap, a_t, P_c) and lam the value of one scene parameter
(:mod:`femcapsule.parameters`: contact or sphere diameter, volume, area, shear modulus, suction):
:class:`ParameterPath` is its adapter for the one pseudo-arclength continuation,
:func:`femcapsule.arclength.continue_family`. Each linearisation is the System's own bordered
Jacobian (band LU and Schur complement; the arclength row is added by bordering, two right-hand
sides per corrector iteration); dF/dlam is analytic for the shear modulus, the suction and the
volume and a central difference of the residual otherwise (the parameter enters through the
contact cap, the reference shape or the rim).

The observed metric of the arclength is the scalars (P_c / (1 + |P_c|), a_cap / A, a_t / A, each
weighted) and lam / lam_scale, with lam_scale the parameter's natural unit
(:meth:`femcapsule.parameters.Parameter.scale`): the family's shape enters through P_c and the wall
positions, which move on it at every fold.

Events (sign changes located along the arclength, :mod:`femcapsule.arclength`; terminal ones end
the family, docs/model.md): ``cannot_seal`` Lcyl = 0; ``pipette_tension_vanishes`` P_c + 1 =
families.TENSION_FLOOR; ``neck_closing`` the free region's smallest radius = NECK_FLOOR;
``pressure_zero`` P_c = 0 (not terminal: below, the shape is flagged unphysical).

The continuation runs on one mesh (P2, ``elements`` per region; the free region's map is the
start's, graded where it has a neck). Equilibria on the family (its output points) are polished
by :func:`femcapsule.fe.solve` from the continuation state, with the error estimate and the
refinement of every FE result.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .. import arclength, families
from ..errors import InfeasibleGeometry, NotConverged, SceneError
from ..parameters import Parameter, problem_at
from ..result import Equilibrium
from . import numba_policy
from .bordered import bordered_solve
from .discretization import discretization
from .newton import newton, residual_norm
from .postprocess import build_equilibrium
from .starts import start_maps, state_from_equilibrium
from .system import State, System

NECK_FLOOR = 1e-3            # the free region's smallest radius (/ Rp) below which the neck has closed
# a continuation that stalls beyond these has met the end they name (the mesh resolves no closer)
STALL_TENSION = 1e2          # P_c: the tension diverging
STALL_NECK = 1e-2            # the free region's smallest radius / Rp: the neck closing
TOLERANCE = 1e-10            # corrector tolerance on the max-norm of the (1/h-scaled) residual
DIFFERENCE_STEP = 1e-6       # relative step of the central difference dF/dlam
WEIGHTS = (1.0, 10.0, 10.0)  # observed metric: P_c / (1 + |P_c|), a_cap / A, a_t / A


class ParameterPath(arclength.Problem):
    """F(x, lam) of the FE System of ``scene`` with the scene parameter ``param`` at lam (canonical
    units), on the mesh, maps and cap model of ``template`` (a System of the scene itself).

    ``state`` is any State of ``template`` (the fields' shape and the fixed cap); ``lam_scale`` the
    parameter's unit length in the observed metric.
    """

    tolerance = TOLERANCE

    def __init__(self, scene, param: Parameter, template: System, state: State, lam_scale: float):
        self.scene, self.param = scene, param
        self.template, self.state0 = template, state
        self.base = scene.problem()
        self.names = template.scalar_names
        self.nf = template.field_size
        self.lam_scale = float(lam_scale)
        self._systems: dict = {}

    # -- the system at lam -------------------------------------------------------------------
    def system(self, lam: float) -> System:
        """The System at parameter value ``lam`` (cached for the last few values)."""
        key = float(lam)
        found = self._systems.get(key)
        if found is None:
            t = self.template
            problem = problem_at(self.scene, self.param, key, base=self.base)   # SceneError outside the range
            found = System(problem, t.disc, t.cap, problem.mu, pc_fixed=t.pc_fixed, free_map=t.free_map,
                           assembly=t.assembly)
            if len(self._systems) >= 8:
                self._systems.pop(next(iter(self._systems)))
            self._systems[key] = found
        return found

    def state(self, x, lam: float) -> State:
        return self.system(lam).unpack(x[:self.nf], x[self.nf:], self.state0)

    def pack(self, state: State) -> np.ndarray:
        return np.concatenate(self.template.pack(state))

    def scalars(self, x) -> dict:
        return dict(zip(self.names, x[self.nf:]))

    # -- the adapter ---------------------------------------------------------------------------
    def linearize(self, x, lam):
        try:
            system = self.system(lam)
        except SceneError as exc:
            raise ValueError(str(exc)) from None        # outside the parameter's range: no point here
        state = system.unpack(x[:self.nf], x[self.nf:], self.state0)
        ev = system.evaluate(state)
        residual = np.concatenate([ev["field"], ev["scalar"]])
        if not np.all(np.isfinite(residual)):
            raise ValueError("non-finite residual")
        nf = self.nf

        def solve(rhs):
            rhs = np.asarray(rhs, dtype=float)
            du, ds = bordered_solve(ev, rhs[:nf], rhs[nf:])
            return np.concatenate([du, ds]) if rhs.ndim == 1 else np.vstack([du, ds])

        return residual, solve, (system, state, ev)

    def parameter_derivative(self, x, lam):
        key = self.param.key
        if key == "contact.diameter":
            system = self.system(lam)
            ev = system.evaluate(self.state(x, lam))
            fd, sd = system.parameter_derivative(ev, "contact_radius")
            return np.concatenate([fd, sd]) / (2.0 * self.scene.pipette_radius)     # rc = Dc / (2 Rp)
        if key in ("capsule.shear_modulus", "pipette.suction", "capsule.volume"):
            system = self.system(lam)
            ev = system.evaluate(self.state(x, lam))
            if key == "capsule.volume":
                # dF/dV (dimensionless volume target) * dV_dimless / dV_um3
                fd, sd = system.parameter_derivative(ev, "volume")
                scale = 1.0 / self.scene.pipette_radius**3
            else:
                fd, sd = system.parameter_derivative(ev, "mu")
                # mu = mu_dim / (Pp Rp / 2): d mu / d mu_dim = 1 / (Pp Rp / 2), d mu / d Pp = -mu / Pp
                if key == "capsule.shear_modulus":
                    scale = 1.0 / system.problem.tension_scale_mN_per_m
                else:
                    scale = -system.problem.mu / lam
            return np.concatenate([fd, sd]) * scale
        h = DIFFERENCE_STEP * max(abs(lam), self.lam_scale)
        plus = self.linearize(x, lam + h)[0]
        minus = self.linearize(x, lam - h)[0]
        return (plus - minus) / (2.0 * h)

    def observe(self, dx, dlam, x, lam):
        d, s = self.scalars(dx), self.scalars(x)
        area = self.base.area
        return np.array([WEIGHTS[0] * d.get("pc", 0.0) / (1.0 + abs(s.get("pc", 0.0))),
                         WEIGHTS[1] * d.get("a_cap", 0.0) / area, WEIGHTS[2] * d.get("a_t", 0.0) / area,
                         dlam / self.lam_scale])

    def events(self, x, lam, data):
        s = self.scalars(x)
        a_cap = s.get("a_cap", self.state0.a_cap)
        lcyl = (s["a_t"] - a_cap) / (2.0 * math.pi)
        out = {families.CANNOT_SEAL: (lcyl, True)}
        if "pc" in s:
            out[families.TENSION_VANISHES] = (s["pc"] + 1.0 - families.TENSION_FLOOR, True)
            out[families.TENSION_DIVERGES] = (families.TENSION_CEILING - s["pc"], True)
            out[families.PRESSURE_ZERO] = (s["pc"], False)
        system, state, _ = data
        out[families.NECK_CLOSING] = (float(np.min(state.fields["free"][0])) - NECK_FLOOR, True)
        return out

    def stall_kind(self, point) -> str | None:
        """A stall where P_c has grown past STALL_TENSION (the free region tending to a sphere of
        radius Rp: the tension diverges), where the neck has nearly closed or the seal is nearly
        lost is that end of the family, approached as closely as this mesh resolves it."""
        s = self.scalars(point.x)
        system, state, _ = point.data
        lcyl = (s["a_t"] - s.get("a_cap", self.state0.a_cap)) / (2.0 * math.pi)
        if s.get("pc", 0.0) > STALL_TENSION:
            return families.TENSION_DIVERGES
        if float(np.min(state.fields["free"][0])) < STALL_NECK:
            return families.NECK_CLOSING
        if lcyl < families.SEAL_NEAR:
            return families.CANNOT_SEAL
        return None

    # -- equilibria ------------------------------------------------------------------------------
    def equilibrium(self, point: arclength.Point, info: dict | None = None) -> Equilibrium:
        """The Equilibrium of a continuation point, on the continuation mesh (not refined)."""
        system, state, ev = point.data if point.data is not None else self.linearize(point.x, point.lam)[2]
        return build_equilibrium(system, state, ev, dict(info or {}, elements=system.disc.elements,
                                                          order=system.disc.order, cap_model=system.cap))


class MuPath(ParameterPath):
    """F(x, mu) of the System ``template`` in its own dimensionless shear modulus mu (no Scene: the
    pseudo-arclength continuation :func:`femcapsule.fe.solve` hands over to where its steps in mu
    stall -- a fold in mu, or an end approached tangentially). dF/dmu is analytic."""

    def __init__(self, template: System, state: State, lam_scale: float):
        self.scene, self.param = None, None
        self.template, self.state0 = template, state
        self.base = template.problem
        self.names = template.scalar_names
        self.nf = template.field_size
        self.lam_scale = float(lam_scale)
        self._systems = {}

    def system(self, lam: float) -> System:
        key = float(lam)
        if key < 0.0:
            raise SceneError("the shear modulus must be >= 0", "capsule.shear_modulus")
        found = self._systems.get(key)
        if found is None:
            t = self.template
            found = System(t.problem, t.disc, t.cap, key, pc_fixed=t.pc_fixed, free_map=t.free_map,
                           assembly=t.assembly)
            found.volume_target = t.volume_target
            if len(self._systems) >= 8:
                self._systems.pop(next(iter(self._systems)))
            self._systems[key] = found
        return found

    def parameter_derivative(self, x, lam):
        system = self.system(lam)
        fd, sd = system.parameter_derivative(system.evaluate(self.state(x, lam)), "mu")
        return np.concatenate([fd, sd])


def path_for(scene, param: Parameter, start: Equilibrium, bounds, *, elements: int = 32, mesh: str = "auto"):
    """(ParameterPath, x0) for following ``start`` (an equilibrium of ``scene``, any method) in
    ``param`` within ``bounds``: the start interpolated onto a P2 mesh of ``elements`` per region
    (graded free map where the start has a neck) and solved there by Newton."""
    problem = scene.problem()
    disc = discretization(2, elements)
    free_map = start_maps(start, mesh)[0]
    cap = start.info.get("cap_model") or scene.solver.cap
    system = System(problem, disc, cap, problem.mu, free_map=free_map, assembly=numba_policy.choose())
    if problem.pressureless:
        system.pc_fixed = 0.0
    state = state_from_equilibrium(start, disc, problem, free_map=free_map)
    state, _, _ = newton(system, state, tol=TOLERANCE, max_iterations=20, history=[], stage="path start")
    path = ParameterPath(scene, param, system, state, lam_scale=param.scale(scene))
    return path, path.pack(state)


@dataclass
class FamilyPath:
    """A family followed in one parameter: the arclength Branch of each direction from the start
    (backward first, reversed, then forward), and the adapter to make equilibria of its points."""

    path: ParameterPath
    backward: arclength.Branch
    forward: arclength.Branch
    points: list = field(default_factory=list)      # the points in order along the family
    events: list = field(default_factory=list)      # located events in order (folds included)
    ends: list = field(default_factory=list)        # the two end events (backward end, forward end)
    outputs: list = field(default_factory=list)     # points at the requested parameter values, in order


def follow(scene, param: Parameter, start: Equilibrium, bounds, *, direction: float = 0.0, targets=(),
           elements: int = 32, progress=None, max_steps: int = 400) -> FamilyPath:
    """The family of ``start`` in ``param`` within ``bounds`` (canonical units).

    ``direction`` > 0: only towards larger values; < 0: only smaller; 0: both ways (the family is
    followed from the start both ways and joined). ``targets``: parameter values at which the
    family's equilibria are wanted (every passage). Folds and ends are located events.
    """
    path, x0 = path_for(scene, param, start, bounds, elements=elements)
    lam0 = param.value(scene)
    ways = [d for d in (-1.0, 1.0) if direction == 0 or d * direction > 0]
    branches = {}
    for way in ways:
        branches[way] = arclength.continue_family(path, x0, lam0, direction=way, bounds=bounds, targets=targets,
                                                  first_step=0.05, max_step=0.3, min_step=1e-6,
                                                  max_steps=max_steps, progress=progress)
    empty = arclength.Branch()
    back, fwd = branches.get(-1.0, empty), branches.get(1.0, empty)
    result = FamilyPath(path, back, fwd)
    if len(branches) == 2:
        # the backward branch reversed, then the forward one: one family in one order, its arc
        # length signed (negative backward)
        arclength.negate_arclength(back)
        result.points = list(reversed(back.points[1:])) + fwd.points
        result.events = list(reversed(back.events)) + fwd.events
        outputs = list(reversed(back.outputs)) + fwd.outputs
    else:
        only = back if back.points else fwd
        result.points, result.events, outputs = list(only.points), list(only.events), list(only.outputs)
    result.ends = [b.end for b in (back, fwd) if b.end is not None]
    seen = set()
    for _, point in outputs:
        key = (round(point.lam, 12), round(float(point.x[-1]), 9))
        if key not in seen:
            seen.add(key)
            result.outputs.append(point)
    return result


def same_point(path: ParameterPath, point: arclength.Point, eq: Equilibrium, tol: float = 1e-7) -> bool:
    """Whether ``eq`` (an equilibrium at ``point.lam``, any mesh or method) is the family's
    ``point``: ``eq`` interpolated onto the path's mesh and solved there by Newton lands on
    ``point.x`` (max-norm within ``tol`` (1 + |x|)). On one mesh two equilibria are the same
    discrete solution or isolated roots apart, so this is not fooled by discretisation error (two
    meshes differ by ~1e-5 at 32 elements) nor by two equilibria close to a fold."""
    system = path.system(point.lam)
    t = path.template
    state = state_from_equilibrium(eq, t.disc, system.problem, free_map=t.free_map)
    try:
        state, _, _ = newton(system, state, tol=TOLERANCE, max_iterations=12, history=[], stage="same point")
    except (NotConverged, ValueError, ArithmeticError, np.linalg.LinAlgError):
        return False
    x = path.pack(state)
    return bool(np.max(np.abs(x - point.x)) <= tol * (1.0 + np.max(np.abs(point.x))))


def polish(path: ParameterPath, point: arclength.Point, accuracy: float = 1e-6) -> Equilibrium:
    """The FE equilibrium at a family point, refined to ``accuracy`` (fe.solve from the point)."""
    from . import solve

    start = path.equilibrium(point)
    problem = start.problem
    found = solve(problem, initial=start, accuracy=accuracy)
    return min(found, key=lambda e: abs(e.internal_pressure_ratio - start.internal_pressure_ratio))


def refine_fold(fam: FamilyPath, fold: arclength.Event, elements=(64, 128)) -> tuple:
    """The fold ``fold`` of ``fam`` located again on finer P2 meshes (``elements`` per region, the
    free region graded for the fold's own shape): (value on the finest mesh, |difference to the
    one before|, the estimate of its discretisation error -- the fold location converges like the
    scalars, O(h^4)). Each refinement starts from the family's point before the fold (where the
    Jacobian is regular), solved on the finer mesh, and continues to the fold from there."""
    path = fam.path
    before = [p for p in fam.points if (p.s - fold.point.s) * (fam.points[0].s - fold.point.s) > 0]
    if not before:
        return fold.point.lam, None
    start_point = min(before, key=lambda p: abs(p.s - fold.point.s) if abs(p.s - fold.point.s) > 1e-9 else math.inf)
    toward = 1.0 if fold.point.lam > start_point.lam else -1.0
    start = path.equilibrium(start_point)
    scene = path.scene
    lam_start = float(start_point.lam)
    from ..parameters import scene_at

    at = scene_at(scene, path.param, lam_start)
    span = abs(fold.point.lam - lam_start)
    bounds = (lam_start - 4 * span - path.lam_scale, lam_start + 4 * span + path.lam_scale)
    located = []
    for n in elements:
        try:
            fine, x0 = path_for(at, path.param, start, bounds, elements=n)
            branch = arclength.continue_family(fine, x0, lam_start, direction=toward, bounds=bounds,
                                               first_step=0.01, max_step=0.05, min_step=1e-8, max_steps=200)
        except (InfeasibleGeometry, NotConverged, ValueError, ArithmeticError, np.linalg.LinAlgError):
            break
        folds = [e for e in branch.events if e.kind == families.FOLD]
        if not folds:
            break
        located.append(float(folds[0].point.lam))
    if not located:
        return fold.point.lam, None
    if len(located) == 1:
        return located[0], abs(located[0] - fold.point.lam)
    return located[-1], abs(located[-1] - located[-2]) / 15.0        # Richardson: (2^4 - 1)
