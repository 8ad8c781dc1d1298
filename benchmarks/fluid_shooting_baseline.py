"""Baseline for the fluid benchmark: the fluid equilibria found by direct ODE shooting.

What a straightforward implementation without the closed form would do: for a trial internal
pressure P_c, integrate the free region from the pipette wall with ``scipy.integrate.solve_ivp``
(DOP853, rtol 1e-12) in arc length s (lengths / Rp, tension uniform tau = P_c + 1)::

    r' = cos(theta),  z' = sin(theta),  theta' = 2 P_c / tau - sin(theta) / r,
    A' = 2 pi r,      V' = pi r^2 sin(theta)

from r = 1, theta = pi/2, recording every crossing of r = rc (crossing j = equilibrium branch j)
until the free area exceeds the area left for it. The cylinder takes the remaining area, and the
volume residual G_j(P_c) = V_cap + pi Lcyl + V_free - V_indent - V is bracketed on a grid in
q = 1/P_c and refined with ``scipy.optimize.brentq`` (xtol 1e-13). Not part of the package:
benchmarks only.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

HEMISPHERE_AREA = 2.0 * math.pi
HEMISPHERE_VOLUME = 2.0 * math.pi / 3.0


def _crossings(problem, p_c: float, rtol: float = 1e-12):
    """[(free area, free volume)] at each crossing of r = rc, in order along the meridian."""
    rc = problem.contact_radius
    available = problem.rim_area - HEMISPHERE_AREA
    tension = p_c + 1.0

    def rhs(_, y):
        r, theta = y[0], y[1]
        return [math.cos(theta), 2.0 * p_c / tension - math.sin(theta) / r, math.sin(theta),
                2.0 * math.pi * r, math.pi * r * r * math.sin(theta)]

    def hit_rim(_, y):
        return y[0] - rc

    def out_of_area(_, y):
        return y[3] - available

    out_of_area.terminal = True
    # arc length bound: r >= 1/P_c on an unduloid, so A grows at least 2 pi s / P_c
    s_max = available * p_c / (2.0 * math.pi) + 10.0
    sol = solve_ivp(rhs, (0.0, s_max), [1.0, 0.5 * math.pi, 0.0, 0.0, 0.0], method="DOP853",
                    rtol=rtol, atol=1e-14, events=(hit_rim, out_of_area))
    return [(float(y[3]), float(y[4])) for y in sol.y_events[0]]


def _residuals(problem, p_c):
    available = problem.rim_area - HEMISPHERE_AREA
    out = []
    for area, volume in _crossings(problem, p_c):
        lcyl = (available - area) / (2.0 * math.pi)
        out.append(HEMISPHERE_VOLUME + math.pi * lcyl + volume - problem.indent_volume - problem.volume)
    return out


def solve(problem, grid_points: int = 40):
    """[(P_c, branch)] of every fluid equilibrium found, smallest free area first."""
    rc = problem.contact_radius
    q = np.concatenate([np.geomspace(1e-4 * rc, 0.02 * rc, 6)[:-1],
                        rc * (0.02 + 0.97 * np.sin(np.linspace(0.0, 0.5 * np.pi, grid_points)))])
    pcs = 1.0 / q
    values = [_residuals(problem, p) for p in pcs]
    roots = []
    for i in range(len(pcs) - 1):
        for branch in range(min(len(values[i]), len(values[i + 1]))):
            g0, g1 = values[i][branch], values[i + 1][branch]
            if g0 * g1 < 0:
                def g(p, branch=branch):
                    res = _residuals(problem, p)
                    # past the end of the branch (area ran out): the Lcyl = 0 side
                    return res[branch] if branch < len(res) else g1
                p_c = brentq(g, pcs[i + 1], pcs[i], xtol=1e-13, rtol=1e-14)
                area = _crossings(problem, p_c)[branch][0]
                roots.append((area, p_c, branch))
    return [(p_c, branch) for _, p_c, branch in sorted(roots)]
