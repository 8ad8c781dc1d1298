"""The energy of an equilibrium, the energy release rate of its family and its stability.

For any method's equilibrium (fluid, FE, shooting, bvp), from the independent Ritz discretisation
of the energy functional in :mod:`femcapsule.ritz` (docs/model.md, "Energy, the work of separation
and stability"). All in units of the problem (lengths / Rp, pressures / Pp):

energy E (units Pp Rp^3)
    W_el - Pp V_bore: the elastic energy of the whole membrane minus the work of the suction
    (up to a constant: only differences between equilibria of one scene mean something). It is
    the value of the Lagrangian L = E + lambda . c of the Ritz problem at the equilibrium
    interpolated onto the Ritz unknowns, with the least-squares multipliers lambda: L is
    stationary there, so the interpolation error enters only squared.
energy release rate G = dE/dA_c (units Pp Rp)
    along the family at fixed Pp, A, V, with A_c = 2 pi Rs h the contact area: the energy released
    per unit of contact area lost. By the envelope theorem it is the partial derivative of the
    Lagrangian in the contact radius at the fixed (stationary) Ritz state and multipliers, divided
    by dA_c/drc: no neighbouring equilibrium is needed. Without bending it equals the Young-Dupre
    value tau_c (1 - cos theta_c) / 2 in these units, exactly, for the fluid membrane and with
    shear (tests/test_energy.py checks the identity and a finite difference of E along a family).
stability
    the inertia of the second variation of E under the constraints (:func:`stability`).

With bending (kappa > 0) the Ritz problem is :class:`femcapsule.bending_ritz.BendingRitzProblem`
(the Helfrich energy added, the pole regular and the rim tangent to the sphere), polished at
BENDING_DEGREES and accepted only at the method's P_c; the second variation is taken at fixed wall
positions, a complement of the two slides that are its null directions with bending (docs/model.md,
section 13, "With bending").

Cost: 5 to 25 ms per equilibrium (docs/performance.md); :func:`analyse` runs BLAS on one thread
(:func:`one_blas_thread`), since its small matrices gain nothing from more.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from . import bending_ritz, ritz
from .result import FREE, Equilibrium

# relative size of an eigenvalue of the reduced Hessian below which its sign is not established
# (the Hessian is a central difference of the analytic gradient: ~1e-10 of the largest is noise)
MARGINAL = 1e-7
DEGREES = (24, 48)             # Ritz polynomial degrees tried per region (more for thin necks)
# with bending: the boundary layers of width sqrt(kappa_bar / tau) need more (on the red cell's fluid
# fold pair at 2e-20 J the reduced eigenvalues in the metric agree to 1e-5 from degree 64 to 96)
BENDING_DEGREES = (64, 96)
# with bending, a polished Ritz equilibrium whose P_c is further than this (relative to 1 + |P_c|) from
# the method's is not the same equilibrium (Newton on the Ritz problem can jump to the other branch
# near a fold: seen with dP_c = -1.3 at 2e-21 J on the red cell's fluid fold pair), and the next
# degree is tried; none is an error. Looser than the Ritz's own accuracy (~1e-7): the method's P_c
# carries its discretisation error (1e-5 on 128 graded P2 elements of that pair at 2e-20 J)
BENDING_PRESSURE_LIMIT = 1e-3
CONTACT_STEP = 1e-6            # relative step in rc of the envelope derivative
# a polished Ritz equilibrium with a larger KKT residual than this is no answer: its energy and
# inertia are not reported (the equilibrium is, with a warning)
RESIDUAL_LIMIT = 1e-6


@dataclass(frozen=True)
class Stability:
    """The inertia of the constrained second variation of an equilibrium's energy.

    Attributes
    ----------
    stable : bool or None
        True: index 0 -- no direction in which E decreases at second order under the constraints
        (without bending a strict minimum is not established by the second variation: the slide
        through the mouth is neutral, docs/model.md section 13; with bending the two slides are
        null directions and the index is that on a complement of them, fixed wall positions);
        False: index >= 1; None: the smallest eigenvalue is too close to 0 to tell (a fold is near).
    index : int
        Number of negative eigenvalues of the reduced Hessian (directions in which E decreases).
    smallest : float
        Smallest eigenvalue of the reduced Hessian divided by its largest (dimensionless; the
        Euclidean norm of the Ritz unknowns).
    pressure : float
        P_c of the polished Ritz equilibrium (minus its volume multiplier): an energy identity,
        it must equal the method's P_c.
    pressure_error : float
        |pressure - P_c| / (1 + |P_c|).
    degree : int
        Ritz polynomial degree per region used.
    residual : float
        Max-norm of the KKT residual of the polished Ritz equilibrium.
    """

    stable: bool | None
    index: int
    smallest: float
    pressure: float
    pressure_error: float
    degree: int
    residual: float


@dataclass(frozen=True)
class Analysis:
    """Energy, energy release rate and stability of one equilibrium (module docstring)."""

    energy: float             # E, units Pp Rp^3
    release_rate: float       # G = dE/dA_c, units Pp Rp
    stability: Stability


def _ritz(eq: Equilibrium, degree: int) -> ritz.RitzProblem:
    free = eq.profile.select(FREE)
    kind = bending_ritz.BendingRitzProblem if eq.problem.kappa > 0 else ritz.RitzProblem
    return kind(eq, degree, ritz.FreeMap(free.s - free.s[0], free.r))


def _accepted(eq: Equilibrium, problem: ritz.RitzProblem, lam, residual: float) -> bool:
    """Whether the polished Ritz equilibrium answers for ``eq``: its KKT conditions hold and, with
    bending, its P_c is the method's (BENDING_PRESSURE_LIMIT)."""
    if not residual <= problem.stationarity_tol:
        return False
    if eq.problem.kappa > 0 and problem.volume_constrained:
        pc = eq.internal_pressure_ratio
        return abs(-lam[-1] - pc) <= BENDING_PRESSURE_LIMIT * (1.0 + abs(pc))
    return True


def _lagrangian(problem: ritz.RitzProblem, u, multipliers) -> float:
    energy, cons, _, _ = problem.evaluate(u[None], gradient=False)
    return float(energy[0] + cons[0] @ multipliers) + problem.contact_energy()


def analyse(eq: Equilibrium) -> Analysis:
    """E, G and the stability of ``eq`` from one polished Ritz equilibrium.

    The equilibrium, interpolated onto the Ritz unknowns, is polished by Newton's method on the
    Ritz problem's KKT conditions; the degree is raised (DEGREES) until they hold to
    ritz.STATIONARITY_TOL (the last degree's answer otherwise, with its ``residual``). E is the
    Lagrangian there; G its partial derivative in the contact radius (envelope theorem), divided
    by dA_c/drc; the stability the inertia of the reduced Hessian: ``stable`` is None when the
    smallest eigenvalue, relative to the largest, is below MARGINAL in magnitude. Axisymmetric
    perturbations only (the model's).
    """
    with np.errstate(all="ignore"), one_blas_thread():   # a failed trial is non-finite: told by the checks below
        return _analyse(eq)


_BLAS = []        # the threadpoolctl controller of the loaded BLAS libraries, made on first use


def one_blas_thread():
    """A context in which the BLAS and LAPACK of numpy and scipy run on one thread (threadpoolctl;
    a null context where it is not installed). The analysis' matrices are small (a few hundred
    unknowns): on 2 cores OpenBLAS' second thread only spins, and on a machine loaded by other jobs
    it costs 15 to 30 times the CPU time of the analysis of a bending equilibrium (observed
    0.84 s against 29 ms, benchmarks/bending_sequence.md). The limit is process-wide while it
    lasts (threadpoolctl's; other Python threads' BLAS calls run on one thread meanwhile) and
    restored on exit. The controller is made once, after scipy.linalg is loaded, so that scipy's
    own OpenBLAS is limited too (about 10 ms; entering the context about 15 us)."""
    import contextlib

    if not _BLAS:
        try:
            import scipy.linalg  # noqa: F401  (its BLAS must be loaded to be found)
            from threadpoolctl import ThreadpoolController
        except ImportError:
            _BLAS.append(None)
        else:
            _BLAS.append(ThreadpoolController())
    controller = _BLAS[0]
    if controller is None:
        return contextlib.nullcontext()
    return controller.limit(limits=1, user_api="blas")


def _analyse(eq: Equilibrium) -> Analysis:
    best, bending = None, eq.problem.kappa > 0
    for degree in BENDING_DEGREES if bending else DEGREES:
        problem = _ritz(eq, degree)
        try:
            u, lam, eigenvalues, residual = ritz.polish(problem, ritz.initial_state(eq, problem))
        except (ValueError, np.linalg.LinAlgError):
            continue          # not finite at this degree: a finer one may resolve the shape
        if _accepted(eq, problem, lam, residual):
            best = (problem, u, lam, eigenvalues, residual)
            break
        if not bending and (best is None or residual < best[-1]):
            best = (problem, u, lam, eigenvalues, residual)
    if best is None:
        if bending:
            raise ValueError("the Ritz problem with bending has no equilibrium with the method's P_c (to "
                             f"{BENDING_PRESSURE_LIMIT:g}) and a KKT residual below "
                             f"{bending_ritz.BendingRitzProblem.stationarity_tol:g} at "
                             f"degrees {BENDING_DEGREES}")
        raise ValueError("the Ritz problem is not finite at this equilibrium at any degree tried")
    problem, u, lam, eigenvalues, residual = best
    if not (math.isfinite(residual) and np.all(np.isfinite(eigenvalues))):
        raise ValueError(f"the Ritz problem has no finite solution near this equilibrium (residual {residual:.3g})")
    if residual > RESIDUAL_LIMIT:
        raise ValueError(f"the Ritz equilibrium does not converge (KKT residual {residual:.2g} > {RESIDUAL_LIMIT:g})")
    p = eq.problem
    # G: the envelope derivative of the Lagrangian in rc at the fixed Ritz state and multipliers
    rc = p.contact_radius
    step = CONTACT_STEP * rc
    values, areas = [], []
    for sign in (1.0, -1.0):
        moved = replace(p, contact_radius=rc + sign * step)
        values.append(_lagrangian(type(problem)(eq, problem.basis.m, problem.free_map, moved), u, lam))
        areas.append(moved.contact_area)
    scale = max(float(np.max(np.abs(eigenvalues))), 1e-300)
    smallest = float(eigenvalues[0] / scale)
    index = int(np.sum(eigenvalues < -MARGINAL * scale))
    pc = eq.internal_pressure_ratio
    pressure = float(-lam[-1]) if problem.volume_constrained else 0.0
    stability = Stability(stable=None if abs(smallest) < MARGINAL else index == 0, index=index, smallest=smallest,
                          pressure=pressure, pressure_error=abs(pressure - pc) / (1.0 + abs(pc)),
                          degree=problem.basis.m, residual=residual)
    energy, rate = _lagrangian(problem, u, lam), (values[0] - values[1]) / (areas[0] - areas[1])
    if not (math.isfinite(energy) and math.isfinite(rate)):
        raise ValueError("the energy of the Ritz equilibrium is not finite")
    return Analysis(energy=energy, release_rate=rate, stability=stability)


def annotate(eq: Equilibrium) -> Equilibrium:
    """Set ``eq.energy``, ``eq.release_rate`` and ``eq.stability`` from :func:`analyse` (in place;
    returns ``eq``). A Ritz problem that cannot be solved leaves them None and says so in the
    equilibrium's warnings: the equilibrium itself is not in question.

    With bending (``eq.bending`` set) the Ritz problem has the bending energy
    (:mod:`femcapsule.bending_ritz`); ``energy`` and ``release_rate`` stay the method's own when it
    set them (E by quadrature of the method's solution, G a difference along the family: the Ritz
    values are the independent check of them, tests/test_bending_stability.py)."""
    try:
        found = analyse(eq)
    except (ValueError, ArithmeticError, np.linalg.LinAlgError, FloatingPointError) as exc:
        what = "stability" if eq.bending is not None and eq.energy is not None else "energy and stability"
        eq.info.warnings.append(f"{what} not established (Ritz check failed: {exc})")
        return eq
    if eq.bending is not None:
        eq.stability = found.stability
        eq.energy = found.energy if eq.energy is None else eq.energy
        eq.release_rate = found.release_rate if eq.release_rate is None else eq.release_rate
        return eq
    eq.energy, eq.release_rate, eq.stability = found.energy, found.release_rate, found.stability
    return eq


def energy(eq: Equilibrium) -> float:
    """E of ``eq`` in units of Pp Rp^3 (:func:`analyse`)."""
    return analyse(eq).energy


def release_rate(eq: Equilibrium) -> float:
    """G = dE/dA_c along the family of ``eq`` at fixed Pp, A, V, in units of Pp Rp (:func:`analyse`)."""
    return analyse(eq).release_rate


def stability(eq: Equilibrium) -> Stability:
    """The stability of ``eq`` under the experiment's conditions (:func:`analyse`)."""
    return analyse(eq).stability


def young_dupre(eq: Equilibrium) -> float:
    """tau_c (1 - cos theta_c) / 2: the Young-Dupre fracture energy in units of Pp Rp (as G)."""
    return 0.5 * eq.rim_tension * (1.0 - math.cos(eq.contact_angle))
