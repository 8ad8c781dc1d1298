"""The cap by multiple shooting: the shooting problem where the tension in the pipette vanishes.

Why single shooting fails there
-------------------------------
As P_c + 1 -> 0 the cap's meridional tension vanishes with it (the axial balance
``tau_m sin(theta) = (P_c + 1) r``), while the shear part of the hoop tension,
``D = mu (1/x - x)`` with ``x = r**2 / r0**2``, does not. In the normal balance
``k_m = (2 (P_c + 1) - tau_phi sin(theta) / r) / tau_m`` a change ``dr`` of the radius changes
``tau_phi`` by ``~ 4 mu dr / r`` and the curvature by ``~ 4 mu sin(theta) dr / (r**2 tau_m)``;
with ``dr' = -sin(theta) dtheta`` that is ``dr'' ~ (4 mu sin(theta)**2 / (r**2 tau_m)) dr``: a
perturbation of the shot grows like ``exp(integral of sqrt(4 mu / tau_m) sin(theta) / r ds)``
along the cap. The cap problem is a boundary-layer problem (the membrane is held near its
reference hoop stretch, x = 1 + O(tau_m / mu), except in layers of width ~ sqrt(tau_m / mu)),
well posed as a boundary-value problem (the collocation solver, :mod:`femcapsule.bvp`, has no
trouble) but exponentially ill-conditioned as an initial-value problem. On the red cell (mu ~ 3,
tau_m ~ P_c + 1 across the cap) the growth over the cap is about e^8 at P_c + 1 = 0.09
(condition number of the single-shooting Jacobian 9e4), about e^100 at P_c + 1 = 2e-3: the shot
from the pole leaves the family (T reaches 0 or r pinches) before it reaches the wall, whatever
the integrator's tolerance.

The free region has the same instability where it leaves the wall: there ``tau_m = P_c + 1``
too (the axial balance ``r tau_m sin(theta) = P_c r**2 + 1`` at r = 1), and from P_c + 1 ~ 0.2
on a change of mu by 1 % moves the shot from the wall exit into T = 0.

The fix
-------
:class:`SegmentedShooter` splits the cap's span ``u in [u0, sqrt(a_cap)]`` into ``segments``
equal parts (nodes at fixed fractions of the span, so they move with ``a_cap``); the states
``(r, theta, T)`` at the interior nodes are extra unknowns and their continuity extra
residuals (``z``, ``V`` and ``s`` are quadratures: each segment integrates them from 0 and
they are summed); the free region's span ``a in [a_t, a_rim]`` likewise (``free_segments``
parts). Each segment's growth is the whole region's to the power 1 / segments. The unknowns
are ``x = (P_c, tau_0, a_cap, a_t, (r, theta, T) at the cap's K - 1 interior nodes, (r, theta,
T) at the free region's M - 1 interior nodes)``: the first four as in
:class:`femcapsule.shooter.Shooter`, which everything downstream reads. The Jacobian is by
forward differences, as the Shooter's, but per segment (a node's state moves only the segment
it starts), so one costs about five integrations of each region.
Same equations (:mod:`femcapsule.meridian`), same integrator, same free region; no code shared
with FE or bvp.

Failure modes: :class:`femcapsule.shooter.TrialFailed` when a segment cannot be integrated
(pinch, T -> 0, work bound), as for the Shooter.
"""

from __future__ import annotations

import cmath
import math

import numpy as np
from scipy.integrate import solve_ivp
from scipy.interpolate import CubicSpline

from .geometry import Problem
from .meridian import POLE_START, pole_series, wall_exit_state
from .records import CAP, FREE
from .meridian import slopes
from .shooter import MAX_EVALUATIONS, MIN_RADIUS, IterationsExhausted, Shooter, TrialFailed, _spend

# segments of the cap and of the free region: at P_c + 1 = 1e-3 on the red cell (mu ~ 3) the
# cap's growth e^~120 is e^~4 per segment with 32 (16 segments fail to integrate from the FE
# equilibrium at mu = 3.0); the free region's instability is confined to the wall exit, where its
# nodes crowd (spacing growing linearly away from it)
SEGMENTS, FREE_SEGMENTS = 32, 12
NODE_STATE = [0, 1, 3]   # the components (r, theta, T) of the state carried by a node
QUADRATURES = [2, 4, 5]  # z, V, s: integrated from 0 on each segment and summed


COMPLEX_STEP = 1e-30     # the imaginary step of the complex-step derivative (exact to round-off)


def _cap_rhs(u, y, pressure_jump, mu, ref, budget):
    """d y / d u in the cap (real or complex state: the complex-step derivative)."""
    _spend(budget)
    return slopes(u, y, pressure_jump, mu, ref.radius_squared, True, cmath.sin, cmath.cos) \
        if isinstance(y[0], complex) else slopes(u, y, pressure_jump, mu, ref.radius_squared, True)


def _free_rhs(a, y, pressure_jump, mu, ref, budget):
    """d y / d a in the free region (real or complex state)."""
    _spend(budget)
    return slopes(a, y, pressure_jump, mu, ref.radius_squared, False, cmath.sin, cmath.cos) \
        if isinstance(y[0], complex) else slopes(a, y, pressure_jump, mu, ref.radius_squared, False)


# the events of femcapsule.shooter, on the real part of the state
def _pinch(_, y, *args):
    return y[0].real - MIN_RADIUS


def _slack(_, y, *args):
    return y[3].real


def _turn(_, y, *args):
    return y[1].real - math.pi


_pinch.terminal = _slack.terminal = True
_pinch.direction = _slack.direction = -1.0


class SegmentedShooter(Shooter):
    """The shooting problem with both regions solved by multiple shooting (module docstring).

    Parameters as :class:`femcapsule.shooter.Shooter` (``cap`` must be "free"), and
    ``segments``, ``free_segments`` (>= 1) the number of segments of each region.
    """

    def __init__(self, problem: Problem, cap: str = "free", rtol: float = 1e-12, deadline: float = math.inf,
                 segments: int = SEGMENTS, free_segments: int = FREE_SEGMENTS):
        if cap != "free":
            raise ValueError("multiple shooting is for the free cap model")
        if segments < 1 or free_segments < 1:
            raise ValueError("segments must be >= 1")
        super().__init__(problem, cap=cap, rtol=rtol, deadline=deadline)
        self.segments, self.free_segments = int(segments), int(free_segments)

    # ---- unknowns -------------------------------------------------------------------------
    @property
    def size(self) -> int:
        """Length of the full unknown vector."""
        return 4 + 3 * (self.segments - 1) + 3 * (self.free_segments - 1)

    def _free_offset(self) -> int:
        return 4 + 3 * (self.segments - 1)

    def active(self) -> np.ndarray:
        return np.concatenate([super().active(), np.ones(self.size - 4, dtype=bool)])

    def nodes(self, a_cap: float) -> np.ndarray:
        """The cap segments' ends in u = sqrt(a): u0, ..., sqrt(a_cap)."""
        return POLE_START + (math.sqrt(a_cap) - POLE_START) * np.arange(self.segments + 1) / self.segments

    def free_nodes(self, a_t: float) -> np.ndarray:
        """The free segments' ends in a: a_t, ..., a_rim, crowded at the wall exit (quadratic in the
        segment index), where tau_m = P_c + 1 is smallest."""
        return a_t + (self.problem.rim_area - a_t) * (np.arange(self.free_segments + 1) / self.free_segments) ** 2

    def extend(self, x4) -> np.ndarray:
        """The full unknowns from ``(P_c, tau_0, a_cap, a_t)``: node states from one integration of
        each whole region (where that is possible, P_c + 1 not small: ``TrialFailed`` otherwise)."""
        x4 = np.asarray(x4, dtype=float)[:4]
        cap = Shooter.integrate_cap(self, x4[0], x4[1], x4[2], dense=True).sol(self.nodes(x4[2])[1:-1])
        free = Shooter.integrate_free(self, x4[0], x4[3], dense=True).sol(self.free_nodes(x4[3])[1:-1])
        return np.concatenate([x4, cap[NODE_STATE].T.ravel(), free[NODE_STATE].T.ravel()])

    def unknowns_from(self, x4, profile) -> np.ndarray:
        """The full unknowns from ``(P_c, tau_0, a_cap, a_t)`` and the node states interpolated
        (cubic splines, in u = sqrt(a) on the cap and a on the free region) from the
        :class:`femcapsule.records.Profile` of an equilibrium of any method: the start of a
        Newton solve where the whole cap cannot be integrated (:func:`femcapsule.shooting.verify`)."""
        x4 = np.asarray(x4, dtype=float)[:4]
        parts = [x4]
        for code, var, nodes in ((CAP, np.sqrt, self.nodes(x4[2])), (FREE, lambda a: a, self.free_nodes(x4[3]))):
            region = profile.select(code)
            t = var(region.a)
            states = [CubicSpline(t, q)(nodes[1:-1]) for q in (region.r, region.theta, region.r * region.tau_m)]
            parts.append(np.column_stack(states).ravel())
        return np.concatenate(parts)

    def full_x(self, x):
        x = np.array(x, dtype=float)
        if x.size != self.size:
            raise ValueError(f"{x.size} unknowns for {self.segments} + {self.free_segments} segments "
                             f"(need {self.size})")
        if self.params.fixed_pressure is not None:
            x[0] = self.params.fixed_pressure
        return x

    def _node(self, x, region: str, k: int) -> np.ndarray:
        """(r, theta, T) at interior node k >= 1 of ``region``."""
        start = (4 if region == "cap" else self._free_offset()) + 3 * (k - 1)
        return x[start:start + 3]

    # ---- the regions, segment by segment -----------------------------------------------------------
    def _segment(self, region: str, k: int, x, dense: bool = False):
        """solve_ivp of segment k of ``region`` (from the pole series or the wall, or from node k).
        ``x`` may be complex (a complex step in one unknown other than a_cap, a_t): the state is
        then complex, its imaginary part the derivative along the same steps."""
        self._check_time()
        p_c, tau_0 = x[0], x[1]
        a_cap, a_t = float(x[2].real), float(x[3].real)
        if region == "cap":
            if not (p_c.real > -1.0 and tau_0.real > 0.0 and a_cap > 4.0 * POLE_START**2):
                raise TrialFailed("cap parameters out of range")
            edges, rhs, jump, events = self.nodes(a_cap), _cap_rhs, p_c + 1.0, (_pinch, _slack)
        else:
            if not (p_c.real > -1.0 and a_t < self.problem.rim_area):
                raise TrialFailed("free-region parameters out of range")
            edges, rhs, jump, events = self.free_nodes(a_t), _free_rhs, p_c, (_pinch, _slack, _turn)
        if k > 0:
            r, theta, big_t = self._node(x, region, k)
            if not (r.real > 0.0 and big_t.real > 0.0):
                raise TrialFailed("node state out of range")
            y0 = np.array([r, theta, 0.0, big_t, 0.0, 0.0], dtype=x.dtype)
        elif region == "cap":
            y0 = pole_series(POLE_START, jump, tau_0, self.params.mu, self.ref.pole_curvature_squared)
        else:
            y0 = wall_exit_state(p_c)
        sol = solve_ivp(rhs, (edges[k], edges[k + 1]), y0, method="DOP853", rtol=self.rtol, atol=self.atol,
                        args=(jump, self.params.mu, self.ref, [MAX_EVALUATIONS]), events=events, dense_output=dense)
        self.evaluations += 1
        if sol.status != 0:
            raise TrialFailed(f"{region} segment {k} integration stopped: {sol.message}")
        return sol

    def _ends(self, x, known=None, cap=(), free=()):
        """End states and smallest radii of every segment, ``{"cap": [...], "free": [...]}`` of
        (end, min r); with ``known`` only the listed segments are integrated again."""
        out = {}
        for region, count, again in (("cap", self.segments, cap), ("free", self.free_segments, free)):
            rows = []
            for k in range(count):
                if known is not None and k not in again:
                    rows.append(known[region][k])
                    continue
                sol = self._segment(region, k, x)
                rows.append((sol.y[:, -1], float(np.min(sol.y[0].real))))
            out[region] = rows
        return out

    def _region_end(self, x, region: str, rows):
        """(end state with the quadratures summed, continuity gaps at the interior nodes)."""
        end = np.array(rows[-1][0], dtype=complex if np.iscomplexobj(x) else float)
        end[QUADRATURES] = np.sum([e[QUADRATURES] for e, _ in rows], axis=0)
        gaps = [rows[k - 1][0][NODE_STATE] - self._node(x, region, k) for k in range(1, len(rows))]
        return end, np.concatenate(gaps) if gaps else np.zeros(0)

    def _residual_of(self, x, ends):
        cap_end, cap_gaps = self._region_end(x, "cap", ends["cap"])
        free_end, free_gaps = self._region_end(x, "free", ends["free"])
        return np.concatenate([cap_gaps, free_gaps, Shooter._assemble(self, x, cap_end, free_end)])

    def residual(self, x):
        x = self.full_x(x)
        ends = self._ends(x)
        self.free_min_radius = min(m for _, m in ends["free"])
        return self._residual_of(x, ends), ends

    def jacobian(self, x, ends, central=False):
        """d residual / d active unknowns, re-integrating only what each unknown moves: P_c every
        segment, tau_0 the cap's first, a_cap the cap's (its nodes move), a_t the free region's, a
        node's state its own segment. By the complex-step derivative (step COMPLEX_STEP i: the
        derivative of the integrator's own map along its steps, exact to round-off, which keeps
        Newton quadratic where forward differences of these O(P_c + 1) tensions were not), except
        in a_cap and a_t (they move the nodes: forward differences, step sqrt(rtol) |a|).
        ``central`` is ignored."""
        self.iterations_left -= 1
        if self.iterations_left < 0:
            raise IterationsExhausted()
        x = self.full_x(x)
        base = self._residual_of(x, ends)
        cap_all, free_all = range(self.segments), range(self.free_segments)
        offset = self._free_offset()
        cols = []
        for j in np.flatnonzero(self.active()):
            if j < 4:
                again = [(cap_all, free_all), ((0,), ()), (cap_all, ()), ((), free_all)][j]
            elif j < offset:
                again = (((j - 4) // 3 + 1,), ())
            else:
                again = ((), ((j - offset) // 3 + 1,))
            if j in (2, 3):
                h = math.sqrt(self.rtol) * abs(x[j])
                xp = x.copy()
                xp[j] += h
                cols.append((self._residual_of(xp, self._ends(xp, ends, *again)) - base) / h)
                continue
            xc = x.astype(complex)
            xc[j] += COMPLEX_STEP * 1j
            cols.append(self._residual_of(xc, self._ends(xc, ends, *again)).imag / COMPLEX_STEP)
        return np.column_stack(cols)

    # ---- the profile ---------------------------------------------------------------------------------
    def _samples(self, x, region: str, grid, edges, count):
        """States at ``grid`` (in the region's variable) segment by segment, quadratures accumulated;
        also the states where the free meridian turns back (its z there)."""
        y = np.empty((6, grid.size))
        offset = np.zeros(6)
        turns = []
        for k in range(count):
            sol = self._segment(region, k, x, dense=True)
            inside = (grid >= edges[k]) & ((grid < edges[k + 1]) if k < count - 1 else True)
            if np.any(inside):
                y[:, inside] = sol.sol(grid[inside]) + offset[:, None]
            if region == "free":
                turns += [float(e[2] + offset[2]) for e in sol.y_events[2]]
            offset[QUADRATURES] += sol.y[QUADRATURES, -1]
        last = np.array(sol.y[:, -1], dtype=float)
        last[QUADRATURES] = offset[QUADRATURES]
        y[:, -1] = last
        return y, turns

    def cap_samples(self, x, points: int):
        x = self.full_x(x)
        u = np.linspace(POLE_START, math.sqrt(x[2]), points - 1)
        y, _ = self._samples(x, "cap", u, self.nodes(x[2]), self.segments)
        return u * u, y

    def free_samples(self, x, points: int):
        x = self.full_x(x)
        a = np.linspace(x[3], self.problem.rim_area, points)
        y, turns = self._samples(x, "free", a, self.free_nodes(x[3]), self.free_segments)
        y[:, 0] = wall_exit_state(x[0])
        return a, y, max(float(np.max(y[2])), float(y[2, -1]), *turns)
