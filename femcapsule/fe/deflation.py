"""Deflated Newton: further FE equilibria of one problem, away from the ones already known.

Deflation (Farrell, Birkisson & Funke, SIAM J. Sci. Comput. 37, 2015) turns Newton's method on
F(u) = 0 into Newton's method on G(u) = M(u) F(u) with

    M(u) = prod_i ( |y(u) - y_i|^-p + sigma ),     p = 2, sigma = 1,

y the observed scalars of a state (P_c / (1 + |P_c|), a_cap / A, a_t / A, as in the continuation)
and y_i those of the known solutions: G has the roots of F except the known ones, which it
repels. The Newton step of G is the Newton step of F, d, rescaled (Sherman-Morrison on the
rank-one term F grad(M)^T):

    d_G = d / (1 - grad(log M) . d),

so every iteration is the FE solver's own bordered solve. :func:`search` starts from guesses
(e.g. fluid equilibria of other grid values, interpolated onto this problem) and returns the
sealed equilibria it finds that are none of the known ones.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import FemcapsuleError, NotConverged
from ..result import Equilibrium
from . import numba_policy
from .bordered import bordered_solve
from .discretization import discretization
from .newton import residual_norm
from .postprocess import build_equilibrium
from .starts import start_maps, state_from_equilibrium
from .system import State, System

POWER, SHIFT = 2.0, 1.0
WEIGHTS = (1.0, 10.0, 10.0)
DISTINCT = 1e-5                # observed distance below which two equilibria are the same


def _observed(system: System, state: State) -> np.ndarray:
    area = system.problem.area
    return np.array([WEIGHTS[0] * state.pc / (1.0 + abs(state.pc)), WEIGHTS[1] * state.a_cap / area,
                     WEIGHTS[2] * state.a_t / area])


def _observed_rows(system: System, state: State) -> np.ndarray:
    """d y / d(packed unknowns): y depends on the scalars only (a_cap, a_t, pc columns)."""
    names = system.scalar_names
    jac = np.zeros((3, system.size))
    area = system.problem.area
    for k, name in enumerate(names):
        col = system.field_size + k
        if name == "pc":
            jac[0, col] = WEIGHTS[0] / (1.0 + abs(state.pc)) ** 2
        elif name == "a_cap":
            jac[1, col] = WEIGHTS[1] / area
        elif name == "a_t":
            jac[2, col] = WEIGHTS[2] / area
    return jac


def deflated_newton(system: System, state: State, known: list, *, tol: float = 1e-10, max_iterations: int = 15):
    """Newton's method on the deflated system from ``state``; ``known``: observed vectors y_i of
    the solutions to avoid. Returns the converged State or raises NotConverged."""
    previous = math.inf
    for _ in range(max_iterations):
        ev = system.evaluate(state)
        res = residual_norm(ev)
        if res <= tol:
            return state
        du, ds = bordered_solve(ev)                     # d = J^-1 F: the step is -d
        step = -np.concatenate([du, ds])
        y = _observed(system, state)
        grad_log = np.zeros(3)
        for yi in known:
            diff = y - yi
            dist2 = float(diff @ diff)
            inv = dist2 ** (-POWER / 2.0)
            grad_log += (-POWER * dist2 ** (-POWER / 2.0 - 1.0) * diff) / (inv + SHIFT)
        tau = float(grad_log @ (_observed_rows(system, state) @ step))
        if abs(1.0 - tau) < 1e-12:
            raise NotConverged("deflated Newton: singular deflated step")
        step = step / (1.0 - tau)
        u, sc = system.pack(state)
        lam = 1.0
        for _ in range(6):                               # backtracking on the residual norm
            trial = system.unpack(u + lam * step[:u.size], sc + lam * step[u.size:], state)
            trial_res = residual_norm(system.evaluate(trial))
            if math.isfinite(trial_res) and trial_res < max(res, 1e-300) * (1.0 + 1e-3):
                break
            lam *= 0.5
        if not math.isfinite(trial_res):
            raise NotConverged("deflated Newton: non-finite residual")
        state = trial
        if res > 0.999 * previous and lam < 1.0:
            previous = res
        previous = min(previous, res)
    raise NotConverged("deflated Newton: no convergence")


def search(problem, known: list, guesses: list, *, elements: int = 32, tol: float = 1e-10) -> list[Equilibrium]:
    """Sealed FE equilibria of ``problem`` found by deflated Newton from ``guesses`` (Equilibria of
    any problem, interpolated onto this one) that are none of ``known`` (Equilibria of this
    problem) nor each other. On the P2 mesh of ``elements`` per region; not refined."""
    disc = discretization(2, elements)
    found: list[Equilibrium] = []
    systems = {}
    for guess in guesses:
        try:
            free_map = start_maps(guess, "auto")[0]
            key = id(free_map) if free_map is not None else None
            system = systems.get(key)
            if system is None:
                system = systems[key] = System(problem, disc, guess.info.get("cap_model") or "free", problem.mu,
                                               free_map=free_map, assembly=numba_policy.choose())
            avoid = [_observed(system, _scalars_state(system, e)) for e in known + found]
            start = state_from_equilibrium(guess, disc, problem, free_map=free_map)
            state = deflated_newton(system, start, avoid, tol=tol)
        except (FemcapsuleError, ValueError, ArithmeticError, np.linalg.LinAlgError, RuntimeError):
            continue
        if state.cylinder_length < 0.0 or state.pc <= -1.0:
            continue
        y = _observed(system, state)
        if any(np.linalg.norm(y - yi) <= DISTINCT for yi in avoid):
            continue
        eq = build_equilibrium(system, state, system.evaluate(state), {"elements": elements, "order": 2,
                                                                       "cap_model": system.cap})
        eq.info.path = "deflated Newton from a fluid equilibrium of another grid value"
        found.append(eq)
    return found


def _scalars_state(system: System, eq: Equilibrium) -> State:
    """A State carrying only the scalars of an Equilibrium (for its observed vector)."""
    return State({}, float(eq.cap_area), float(eq.wall_exit), float(eq.internal_pressure_ratio))
