"""Finite-element solver for the capsule with shear: 1D axisymmetric membrane elements (scikit-fem).

Formulation
-----------
Everything is dimensionless (:mod:`femcapsule.geometry`: lengths / Rp, areas / Rp^2, tensions /
(Pp Rp / 2), pressures / Pp). The unknown shape is described along the material coordinate ``a``
(membrane area from the pole of the cap inside the pipette). Local area incompressibility is built
in exactly by the kinematics (*kinematic elimination*): a ring keeps its area element, so

    ds/da = 1 / (2 pi r),  dr/ds = cos(theta),  dz/ds = sin(theta),
    lambda_phi = r / r0(a),  lambda_m = 1 / lambda_phi,

with ``r0(a)`` from ``problem.reference``. The shear law (:mod:`femcapsule.membrane`) gives
``tau_phi = tau_m - D``, ``D = mu (lambda_m^2 - lambda_phi^2) = mu (r0^2/r^2 - r^2/r0^2)``.

Two free-membrane regions are solved, each mapped to a fixed reference interval ``xi in [0, 1]``
(:mod:`~femcapsule.fe.maps`: so the mesh never changes while the free boundaries move):

* cap (inside the pipette, ``p = 2 (P_c + 1)``):  ``a = a_cap xi^2``;
* free region (``p = 2 P_c``):  ``a = a_t + g(xi) (a_rim - a_t)``, g uniform or graded (thin necks).

``p`` is twice the pressure difference (the normal balance is DeltaP = (tau_m k_m + tau_phi k_phi)/2).
On each region the unknown fields are ``r(xi)``, ``theta(xi)`` and ``tau(xi) = tau_m`` in the
continuous Lagrange space V_k (``ElementLineP1``/``ElementLineP2``; k = 3, 4: the nodal
:class:`~femcapsule.fe.discretization.ElementLineLagrange`); the test space W_{k-1} is the
discontinuous space one degree lower (``ElementLineP0`` / ``ElementDG(P_{k-1})``); this is
the continuous-Galerkin (cG(k)) Petrov-Galerkin method. With ``s_xi = a_xi / (2 pi r)`` (arc length
per unit xi) the weak equations are, for all ``v`` in W_{k-1} (:mod:`~femcapsule.fe.forms`, where
their pointwise integrands are written, once),

    (K) kinematics        int ( r_xi - s_xi cos(theta) ) v dxi = 0
    (N) normal balance    int ( tau theta_xi + s_xi [ (tau - D) sin(theta)/r - p ] ) v dxi = 0
    (F) axial balance     int  dF/dxi v dxi = 0,   F = r tau sin(theta) - p r^2 / 2,

The tangential balance d(r tau_m)/ds = tau_phi cos(theta) enters through (F): with N the normal
residual and T the tangential one, dF/ds = sin(theta) T + r cos(theta) N identically, so (F) and (N)
together are equivalent to the tangential and normal balances (sin(theta) > 0 off the pole). (F) is
written in conservation form and integrated by parts element by element,
``sum_e [F v]_e - int F v_xi dxi``, with F evaluated exactly at the element ends: the axial force
(the first integral of docs/model.md) is then conserved exactly at every element vertex, to solver
tolerance. The constants come from the boundary conditions (:data:`~femcapsule.fe.system.BOUNDARY_CONDITIONS`):

* cap:   r(0) = 0, theta(0) = 0 (pole; F(0) = 0 so tau_m sin(theta) = (P_c + 1) r), r(1) = 1 and
  theta(1) = pi/2 (meets the wall tangentially at a_cap); the pole tension tau(0) is free.
* free:  r(0) = 1, theta(0) = pi/2 (leaves the wall tangentially at a_t), tau(0) = P_c + 1
  (tau_m continuous with the cylinder, so F = 1: r tau_m sin(theta) = P_c r^2 + 1), and
  r(1) = rc at the contact perimeter (theta(1) is free: it is the rim angle).
* cylinder (a_cap <= a <= a_t): r = 1, theta = pi/2, tau_m = P_c + 1 exactly, tau_phi from the law.
* volume (multiplier P_c):  V_cap + (a_t - a_cap)/2 + V_free - V_indent = V with
  ``V_region = int r sin(theta) a_xi / 2 dxi`` (same quadrature as the weak forms).
  Pressure-less variant: P_c = 0 and no volume equation.

The discrete unknowns are the nodal values of (r, theta, tau) on each region plus the scalars
(a_cap, a_t, P_c). Equation count per region: 3 k N weak rows + 3 boundary rows = 3 (k N + 1)
nodal unknowns, where N is the number of elements *per region*; the scalar equations are theta_cap(1)
= pi/2, r_free(1) = rc and the volume. Newton's method with the exact Jacobian solves the system;
each step is a bordered solve (:mod:`~femcapsule.fe.bordered`): the sparse field block A
(block-diagonal, factorised once: LAPACK ``dgbsv`` on its cached band layout) and a Schur
complement for the scalars. The element loops run in numpy or compiled by numba
(:mod:`~femcapsule.fe.assembly`), whichever is cheaper for the process
(:mod:`~femcapsule.fe.numba_policy`, decided by measurement: a one-off solve never imports numba);
the Jacobian half of an evaluation is computed lazily (a converged iterate pays for its residual only).

The reported equilibrium is the family continued in mu from the fluid solution
(:mod:`~femcapsule.fe.continuation`): the fluid solution (:mod:`femcapsule.cmc`, interpolated onto
the nodes; cached per problem) is continued in mu on a coarse mesh, whose end starts Newton on the
requested mesh and must agree with it; else the path is followed on the requested mesh. With
several fluid equilibria each is continued on the requested mesh; coinciding results are merged.
Pressure-less variant: :mod:`~femcapsule.fe.pressureless`.

``cap="hemisphere"`` reproduces the simplification of Berk & Evans (1991): the cap is a hemisphere
of radius 1, a_cap = 2 pi, V_cap = 2 pi / 3; only the free region is solved (its profile reports
tau_m = P_c + 1 there, tau_phi from the shear law; the cap's normal balance is then not satisfied
for mu > 0).

Accuracy: cG(k) is superconvergent at the vertices; scalars (P_c, a_t, L, rim tension and angle)
converge at O(h^(2k)) (P1: 2, P2: 4, P3: 6, P4: 8), observed in ``tests/test_fe.py``; mu = 0 reproduces
:mod:`femcapsule.cmc` at that rate (on the graded map too). Every result carries an a posteriori
estimate, ``info["error_estimate"]`` (:mod:`~femcapsule.fe.estimate`: Richardson from the solution
on half the elements), and is refined (powers of two, up to ``max_elements``) until the estimate is
below ``accuracy``; else ``info["warnings"]`` says so (``tests/test_fe_robustness.py``).

Ends of the families (InfeasibleGeometry, not NotConverged): the cylinder shrinking to zero (cannot
seal); P_c -> -1 along the continuation in mu (the tension in the pipette vanishes: located where
P_c + 1 crosses families.TENSION_FLOOR, on meshes refined until the value settles; red cell mu = 3.0337685); the pressure-less family losing its seal or turning back (fold in the volume) at
too little shear (red cell: exists for mu >~ 1.1).

Package layout (one concept per module; imports point down this list)
---------------------------------------------------------------------
====================  ===========================================================================
``forms``             the pointwise math of (K), (N), (F) and the volume, and their derivatives:
                      the one copy, run by numpy on arrays and compiled by numba as it is;
                      the scikit-fem statement of the same forms (the tests' oracle)
``discretization``    mesh, bases, quadrature arrays and element kernels on xi in [0, 1];
                      the Chebyshev proxy of a costly reference shape
``maps``              a(xi) of each region: cap, uniform, graded (thin necks)
``numba_policy``      which element loops a solve uses (numpy, or numba once it pays off)
``assembly``          the element loops in numpy; ``compiled``: the same loops in numba
``system``            unknowns (State), residual and bordered Jacobian (System), boundary conditions
``bordered``          the bordered solve (band LU of the field block, Schur complement, extra borders)
``newton``            Newton's method with backtracking and round-off-aware stopping
``starts``            fluid starts, equilibria interpolated onto the nodes, transfer between meshes
``continuation``      following the family in mu (coarse Euler-Newton guard, adaptive path)
``pressureless``      the paths to the pressure-less variant (P_c = 0)
``postprocess``       arc length, height, Profile and Equilibrium of a solution
``estimate``          Richardson error estimate and refinement
``bending_linear``    the band LU with a border of the bending Jacobian (SuperLU where it fails)
``bending``           shear + Helfrich bending: the mixed cG(k) system (fields r, theta, k_m, Q,
                      tau_m), exact Jacobian (complex steps at the quadrature points), Newton
                      (docs/model.md, "Bending")
``bending_solve``     its start from kappa = 0, continuation in kappa, estimate, energy E and G,
                      the Equilibrium with its Bending record
``bending_paths``     bending families in any scene parameter (incl. kappa) by pseudo-arclength,
                      the mesh re-graded as the boundary-layer width changes
``__init__``          :func:`solve`: starts, solve, feasibility, estimate, info, merging
====================  ===========================================================================

The maps are a module of their own rather than part of the discretization: they belong to the
problem's free boundaries (the graded map is built from a start equilibrium), the discretization
to the mesh only; the bordered solve is apart from the System because continuation in other
parameters (issue 15) extends it with border rows and columns without touching the residual.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from .. import families
from ..errors import InfeasibleGeometry, NotConverged
from ..geometry import HEMISPHERE_AREA, Problem
from ..result import Equilibrium
from . import numba_policy, pressureless
from .bordered import Border, bordered_solve
from .continuation import locate_floor_from, reach_mu
from ..geometry import fast_reference
from .discretization import Discretization, discretization
from .estimate import (MAX_ELEMENTS, UNUSABLE_ACCURACY_FACTOR, UNUSABLE_ESTIMATE, estimate_and_refine,
                       richardson_estimate)
from .forms import FIELDS, R, TAU, THETA, skfem_forms
from .maps import CAP_MAP, FREE_MAP, GradedMap, graded_map_for
from .newton import newton, residual_norm
from .starts import fluid_plan, fluid_start_state, start_maps, state_from_equilibrium
from .system import State, System

CAP_MODELS = ("free", "hemisphere")
MESH_MODES = ("auto", "uniform", "graded")

__all__ = ["solve", "CAP_MODELS", "MESH_MODES", "MAX_ELEMENTS", "Discretization", "discretization", "GradedMap",
           "graded_map_for", "richardson_estimate", "State", "System", "newton", "bordered_solve", "Border",
           "state_from_equilibrium", "check_feasible", "skfem_forms", "fast_reference", "FIELDS", "R", "THETA",
           "TAU", "CAP_MAP", "FREE_MAP"]


def solve(problem: Problem, *, order: int = 2, elements: int = 64, cap: str = "free", tol: float = 1e-11,
          max_iterations: int = 50, initial=None, accuracy: float | None = 1e-6, max_elements: int = MAX_ELEMENTS,
          mesh: str = "auto") -> list[Equilibrium]:
    """Equilibria of ``problem`` with shear by finite elements (method "fe").

    Parameters
    ----------
    problem : Problem
        Dimensionless problem; ``problem.mu >= 0``, ``problem.reference`` gives r0(a),
        ``problem.pressureless`` selects P_c = 0 with the volume free (needs mu > 0).
        ``problem.kappa > 0`` solves the model with bending stiffness
        (:func:`femcapsule.fe.bending_solve.solve`: the result at kappa = 0 continued in kappa; the
        options ``mesh`` is ignored, ``tol`` raised to >= 1e-10 and ``max_elements`` capped at 1024
        there; ValueError with ``problem.pressureless`` or ``cap = "hemisphere"``).
    order : {1, 2, 3, 4}
        Lagrange order k of the trial space (``ElementLineP1``, ``ElementLineP2``; P3 and P4: the
        nodal :class:`~femcapsule.fe.discretization.ElementLineLagrange`). The scalars converge
        at O(h^(2k)); P3 reaches 1e-8 with fewer unknowns than P2 (docs/accuracy.md).
    elements : int
        Elements per region (the cap and the free region each get ``elements`` cells) of the first
        solve; more when ``accuracy`` asks for refinement.
    cap : {"free", "hemisphere"}
        "free": the cap in the pipette is solved as a free membrane; "hemisphere": Berk & Evans'
        simplification (unit hemisphere, a_cap = 2 pi).
    tol : float
        Newton tolerance on the max-norm of the residual (weak rows scaled by 1/h, so the residual
        is pointwise-sized and dimensionless). It bounds the algebraic error only; the
        discretisation error is O(h^(2k)) in the scalars (see the module docstring).
    max_iterations : int
        Newton iterations allowed per stage (continuation stages get min(max_iterations, 12)).
    initial : Equilibrium or list of Equilibrium, optional
        Start(s) for Newton (any method's result, e.g. a neighbouring scene's). Default: every
        fluid equilibrium of :func:`femcapsule.cmc.solve`, continued in mu.
    accuracy : float or None
        Target relative discretisation error of P_c, L, theta_c and the rim tension (default 1e-6).
        Every result carries an a posteriori estimate (Richardson extrapolation from the solution on
        half the elements: e ~ |Q_N - Q_{N/2}| / (2^(2k) - 1)); above ``accuracy`` the mesh is refined
        (by powers of two, predicted from the O(h^(2k)) rate) up to ``max_elements``, then a warning
        is added to ``info["warnings"]``. None: fixed mesh (the estimate is still reported).
    max_elements : int
        Cap on the elements per region of the refinement (default 4096).
    mesh : {"auto", "uniform", "graded"}
        Map of the free region's material coordinate onto its element mesh: "uniform" (equal area
        per element), "graded" (:class:`GradedMap` built from the start: nodes clustered where r is
        small), "auto" (graded when the start's radius varies by more than a factor 3 along the free
        region, e.g. thin necks; uniform otherwise).

    Returns
    -------
    list of Equilibrium
        Every start that converged, ordered by free area (primary first), each with
        info = {iterations, residual, elements, order, dofs, cap_model, history, branch, mesh,
        grading_ratio, error_estimate, error_estimates, accuracy, refinements, warnings, assembly};
        ``history`` is a list of dicts (stage, iteration, residual, step, damping);
        ``error_estimate`` is the max relative estimate (None if it could not be formed);
        ``warnings`` is a list of strings (accuracy not reached), empty when all is well;
        ``assembly`` is the element loops that ran: "compiled" (numba) or "numpy" (see
        :mod:`femcapsule.fe.numba_policy`).

    Raises
    ------
    InfeasibleGeometry
        No fluid start exists (from cmc), the converged shape has Lcyl < 0 (cannot seal), or
        P_c <= -1 (also when a continuation in mu approaches P_c = -1: the tension in the pipette
        vanishes); a pressure-less family that turns back (fold) before the target mu; a
        pressure-less problem with mu = 0.
    NotConverged
        Newton (with continuation) failed from every start; ``history`` holds the residuals.
    ValueError
        Invalid ``order``, ``elements``, ``cap``, ``mesh`` or ``accuracy``.
    """
    if cap not in CAP_MODELS:
        raise ValueError(f"cap must be one of {CAP_MODELS}, got {cap!r}")
    if problem.kappa > 0:
        # shear + bending: the mixed formulation of fe/bending.py, continued in kappa from this
        # function's own result at kappa = 0 (so kappa = 0 is exactly the code path below)
        if problem.pressureless:
            raise ValueError("the pressure-less variant has no bending model (capsule.bending_modulus must be 0)")
        from .bending_solve import solve as solve_bending

        return solve_bending(problem, order=order, elements=elements, cap=cap, tol=max(tol, 1e-10),
                             accuracy=accuracy, max_elements=min(max_elements, 1024), initial=initial)
    if mesh not in MESH_MODES:
        raise ValueError(f"mesh must be one of {MESH_MODES}, got {mesh!r}")
    if accuracy is not None and not (accuracy > 0):
        raise ValueError(f"accuracy must be > 0 or None, got {accuracy!r}")
    if problem.mu < 0:
        raise ValueError(f"mu must be >= 0, got {problem.mu!r}")
    if problem.pressureless and problem.mu == 0:
        raise InfeasibleGeometry("no equilibrium: the pressure-less variant (Pc = 0) needs a shear modulus mu > 0")
    disc = discretization(order, elements)
    assembly = numba_policy.choose()      # one assembly for the whole solve: the one its info reports
    if initial is None:
        # the fluid starts (cmc, maps, interpolation) depend on the problem only: cached
        plan = fluid_plan(problem, mesh)
        starts = [(e, 0.0, e.info.get("branch"), maps, index) for index, (e, maps) in enumerate(plan)]
    else:
        initial = initial if isinstance(initial, (list, tuple)) else [initial]
        starts = [(e, float(e.problem.mu), e.info.get("branch"), start_maps(e, mesh), None) for e in initial]
    solutions, failures = [], []
    for eq0, mu0, branch, maps, index in starts:
        for map_index, free_map in enumerate(maps):
            history: list = []
            system = System(problem, disc, cap, mu0, free_map=free_map, assembly=assembly)
            try:
                if index is None:
                    start = state_from_equilibrium(eq0, disc, problem, free_map=free_map)
                else:
                    start = fluid_start_state(problem, mesh, index, map_index, order, elements).copy()
                if cap == "hemisphere":
                    start.a_cap = HEMISPHERE_AREA
                state, ev, half = solve_from(problem, system, start, mu0, tol=tol, max_iterations=max_iterations,
                                             history=history, direct=len(starts) == 1)
                check_feasible(problem, state)
                solve_stage = history[-1]["stage"]
                system, state, ev, report, final_eq = estimate_and_refine(
                    system, state, ev, tol=tol, accuracy=accuracy, max_elements=max_elements, history=history,
                    half=half)
                check_refined(problem, system, state, tol=tol, max_iterations=max_iterations, history=history)
                break
            except (NotConverged, InfeasibleGeometry) as exc:
                failures.append(exc)
                state = None
        if state is None:
            continue
        final = [h for h in history if h["stage"] == solve_stage]
        graded = isinstance(system.free_map, GradedMap)
        info = {
            "iterations": len([h for h in history if h["damping"] > 0]),
            "final_stage_iterations": len(final) - 1,
            # the returned solution's own residual (the history's last entry can be the error
            # estimate's half-mesh solve, converged only to the estimate's looser tolerance)
            "residual": residual_norm(ev),
            "elements": system.disc.elements,
            "order": system.disc.order,
            "dofs": system.size,
            "cap_model": cap,
            "stages": len({h["stage"] for h in history}),
            "history": history,
            "mesh": "graded" if graded else "uniform",
            "grading_ratio": system.free_map.ratio if graded else 1.0,
            "free_map": system.free_map if graded else None,
            "accuracy": accuracy,
            "assembly": system.assembly,
            **report,
        }
        if branch is not None:
            info["branch"] = branch
        estimate = info.get("error_estimate")
        unusable = max(UNUSABLE_ACCURACY_FACTOR * accuracy, UNUSABLE_ESTIMATE) if accuracy is not None else None
        if unusable is not None and estimate is not None and estimate > unusable:
            # even the finest mesh leaves an error estimate far above the target: not an answer
            failures.append(NotConverged(
                f"FE result rejected: discretisation error estimate {estimate:.2g} stays above {unusable:.2g} at "
                f"{system.disc.elements} elements per region (P_c = {final_eq.internal_pressure_ratio:.6g})",
                history=[h["residual"] for h in history]))
            continue
        solutions.append(replace(final_eq, info=info))
    if not solutions:
        infeasible = [f for f in failures if isinstance(f, InfeasibleGeometry)]
        if infeasible:
            raise infeasible[0]
        raise failures[0]
    solutions.sort(key=lambda e: e.free_area)
    return _distinct(solutions)


def solve_from(problem: Problem, system: System, start: State, start_mu: float, *, tol, max_iterations,
               history, direct: bool = True):
    """Solve at problem.mu (and P_c = 0 if pressure-less) from ``start``, an equilibrium at ``start_mu``.

    Volume-constrained: the family continued in mu from ``start`` (:func:`continuation.reach_mu`;
    with ``direct`` guarded by a coarse continuation, else followed on this mesh: with several
    fluid starts a direct jump can land on another start's branch). Pressure-less:
    :func:`pressureless.solve`. Returns (state, ev, half) (``half``: see ``reach_mu``).
    """
    target_mu = float(problem.mu)
    stage_iterations = max(6, min(max_iterations, 12))
    system.mu, system.pc_fixed = target_mu, None
    solver = pressureless.solve if problem.pressureless else reach_mu
    return solver(system, start, start_mu, target_mu, tol=tol, max_iterations=max_iterations,
                  stage_iterations=stage_iterations, history=history, direct=direct)


def check_feasible(problem: Problem, state: State) -> None:
    """InfeasibleGeometry if a converged state cannot be an equilibrium of the model: the cylinder
    on the wall has negative length (cannot seal) or the tension in the pipette vanishes
    (:func:`femcapsule.families.check_sealed`)."""
    families.check_sealed(problem, state.pc, state.cylinder_length)


# the second solve of :func:`check_refined`, this fraction of mu before the target
FLOOR_SECOND_POINT = 1e-3


def check_refined(problem: Problem, system: System, state: State, *, tol, max_iterations, history) -> None:
    """:func:`check_feasible` for the refined solution. Where only the refinement takes P_c + 1
    through families.TENSION_FLOOR (targets just past the end of the family: the solve's first
    mesh puts that end later), the end is located from there (a second solve FLOOR_SECOND_POINT
    of mu before the target, then :func:`continuation.locate_floor_from`) and raised with its
    value, as the continuation raises it."""
    try:
        check_feasible(problem, state)
    except InfeasibleGeometry as exc:
        end = getattr(exc, "family_end", None)
        if end is None or end.kind != families.TENSION_VANISHES or problem.mu <= 0.0:
            raise
        target = float(problem.mu)
        second_mu = target * (1.0 - FLOOR_SECOND_POINT)
        try:
            system.mu = second_mu
            second, _, _ = newton(system, state, tol=tol, max_iterations=max_iterations, history=history,
                                  stage=f"mu={second_mu:.10g} (locating the tension floor)")
        except NotConverged:
            raise exc from None
        finally:
            system.mu = target
        at = locate_floor_from(system, (second_mu, second), (target, state), tol=tol, max_iterations=max_iterations,
                               history=history)
        raise families.tension_vanishes(at, families.shear_modulus(problem), target).error() from None


def _distinct(solutions: list[Equilibrium], rtol: float = 1e-8) -> list[Equilibrium]:
    """Drop equilibria that coincide with an earlier one (two starts converging to one solution).

    Two results coincide when P_c, the free area and the cap area agree to ``rtol`` or to 10 times
    the sum of their discretisation error estimates (two starts can reach one equilibrium on
    different meshes, e.g. graded and uniform); of coinciding ones the more accurate is kept."""
    kept = []
    for e in solutions:
        key = np.array([e.internal_pressure_ratio, e.free_area, e.cap_area])
        est = e.info.get("error_estimate") or 0.0
        for i, (k, other) in enumerate(kept):
            other_est = other.info.get("error_estimate") or 0.0
            if np.max(np.abs(key - k) / (1.0 + np.abs(k))) <= max(rtol, 10.0 * (est + other_est)):
                if est < other_est:
                    kept[i] = (key, e)
                break
        else:
            kept.append((key, e))
    return [e for _, e in kept]
