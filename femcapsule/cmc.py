"""The fully pressurized (fluid, mu = 0) capsule: the analytic unduloid solution, all equilibria.

With a fluid membrane the tension is uniform, tau = P_c + 1 (units of Pp Rp / 2), the cap in the
pipette is a hemisphere of radius Rp and the free region is a Delaunay unduloid (Berk & Evans
1991, Eq. 12)

    sin(theta) = (P_c r^2 + 1) / (r (P_c + 1)),        r in [1/P_c, 1]   (lengths / Rp).

With q = 1/P_c, m = 1 - q^2 and the parameter psi defined by r = Delta = sqrt(1 - m sin^2 psi),
the whole meridian from the wall (psi = 0) through every neck (psi = pi/2, 3 pi/2, ...) is in
closed form in incomplete elliptic integrals E = E(psi|m), F = F(psi|m):

    arc length     s     = (1 + q) psi
    axial position z     = E + q F
    area           A_f   = 2 pi (1 + q) E
    volume         V_f   = pi [ (2 (2 - m) E - (1 - m) F) / 3 + (m / 3) sin psi cos psi Delta + q E ]

The perimeter r = rc is met at psi_0 (cos psi_0 = c = sqrt((rc^2 - q^2) / m)) and again at
k pi +- psi_0: branch j = 0 has the rim on the first descending part (theta_rim > pi/2), j = 1
just past the first neck, and so on; branches 2k and 2k + 1 meet at q = rc (c = 0).

The root count
--------------
Eliminating the cylinder length with the area constraint, the volume constraint is one equation
G_j(q) = C per branch, and the seal Lcyl >= 0 is A_f <= A - 2 pi - A_contact, with

    G_j = V_f - A_f / 2 = -pi m J,   J = int_0^psi sin^2 Delta = (q^2 D + E - sin psi cos psi rc) / 3,
    D = int_0^psi sin^2 / Delta = (F - E) / m   (Carlson's R_D: no cancellation).

On each branch both are smooth in the coordinates used here -- log q for q <= rc / 2, and c
above, where q -> rc is a square-root point in q -- and their slopes are in closed form:

    dG/dq (psi fixed) = pi q (3 J - D),        dG/dpsi = -pi (1 - rc^2) rc,
    dA_f/dq (psi fixed) = 2 pi (E + (1 + q) q D),   dA_f/dpsi = 2 pi (1 + q) rc.

The zeros of a slope (the extrema of G_j; on odd branches those of A_f too -- on even branches
A_f grows with q, every term of its slope being positive) are found by Brent's method on the
sign changes of the slope sampled on a grid, each grid cell first certified to hold no zero or
exactly one: with M an estimate of |slope''| on the cell (SAFETY times the largest second
divided difference of its neighbourhood), a cell of width h whose end values have one sign and
exceed M h^2 / 8 in size has no zero, and one across which the slope changes sign by more than
M h^2 / 2 is monotone; any other cell is subdivided (SUBCELLS pieces, up to REFINE_LEVELS
times: a cell still uncertified then is 1/8^6 of a grid cell wide, its sign change is taken as
the zero and a slope touching zero without a sign change is an inflection, no extremum). Between consecutive *breakpoints* -- the branch ends, the extrema of G_j and the points
where Lcyl = 0 -- G_j is monotone and the seal holds throughout or nowhere, so such a piece holds
exactly one equilibrium when G_j - C changes sign across it and it is sealed, and none
otherwise: Brent to machine precision. The feasible volume ranges are the min and max of V over
the breakpoints of the sealed pieces, from the same breakpoints, so an error message's ranges
always agree with its verdict. The branch ends are q = Q_MIN rc (P_c = 1e12 / rc: no physical
pressure comes near; the branch beyond is not searched) and q = rc.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import brentq
from scipy.special import elliprd, elliprf

from .errors import InfeasibleGeometry
from .geometry import HEMISPHERE_AREA, HEMISPHERE_VOLUME, Problem
from .membrane import stretch
from .result import CAP, CYLINDER, FREE, Equilibrium, Profile, SolverInfo

MAX_BRANCHES = 400  # more necks than this would need a free area > 400 pi Rp^2: never physical
Q_MIN = 1e-12  # lower end of every branch: q = Q_MIN rc
SPLIT = 0.5  # q <= SPLIT rc: coordinate log q; above: c = cos(psi_0)
LOWER_POINTS, UPPER_POINTS = 60, 100  # grid points of the two coordinates on each branch
SAFETY = 4.0  # |slope''| on a cell <= SAFETY x the second divided differences around it
SUBCELLS, REFINE_LEVELS = 8, 6  # an uncertified cell: split in 8, at most 6 times (8^6 ~ 2.6e5)
LOWER, UPPER = 0, 1  # the two coordinates of a branch
XTOL = 4.0 * np.finfo(float).eps


def rim_parameter(q, rc: float, branch: int):
    """psi at the j-th crossing of r = rc (array over q; q <= rc).

    psi_0 = atan2(sin psi_0, cos psi_0) with cos^2 = (rc^2 - q^2) / m and sin^2 = (1 - rc^2) / m,
    both free of cancellation, so psi is accurate to rounding up to q = rc (an arcsin of a
    number near 1 would lose half the digits there).
    """
    q = np.asarray(q, dtype=float)
    m = (1.0 - q) * (1.0 + q)
    psi0 = np.arctan2(np.sqrt((1.0 - rc) * (1.0 + rc) / m), np.sqrt(np.maximum((rc - q) * (rc + q), 0.0) / m))
    k, odd = divmod(branch, 2)
    return (k + 1) * math.pi - psi0 if odd else k * math.pi + psi0


def elliptic_integrals(psi, q):
    """F(psi|m) and E(psi|m) with m = 1 - q^2, for any real psi >= 0.

    Carlson's symmetric forms take the complementary parameter q^2 exactly, so there is no
    cancellation in 1 - m sin^2 psi = cos^2 psi + q^2 sin^2 psi even for P_c = 1/q ~ 1e12;
    psi beyond pi/2 uses F(k pi + phi) = 2 k K + F(phi) (and the same for E).
    """
    psi = np.asarray(psi, dtype=float)
    q = np.asarray(q, dtype=float)
    q2 = q * q
    m = 1.0 - q2
    k = np.floor(psi / math.pi + 0.5)
    phi = psi - k * math.pi  # in [-pi/2, pi/2)
    sn, cs = np.sin(phi), np.cos(phi)
    x, y = cs * cs, cs * cs + q2 * sn * sn
    rf = elliprf(x, y, 1.0)
    rd = elliprd(x, y, 1.0)
    f_phi = sn * rf
    e_phi = sn * rf - (m / 3.0) * sn**3 * rd
    kk = elliprf(0.0, q2, 1.0)
    ek = kk - (m / 3.0) * elliprd(0.0, q2, 1.0)
    return 2 * k * kk + f_phi, 2 * k * ek + e_phi


def unduloid(q, psi):
    """Closed-form free region from the wall to parameter ``psi`` for q = 1/P_c.

    Returns a dict of arrays broadcast from ``q`` and ``psi``: r, z, s, area, volume, theta.
    """
    q = np.asarray(q, dtype=float)
    psi = np.asarray(psi, dtype=float)
    m = 1.0 - q * q
    f, e = elliptic_integrals(psi, q)
    sn, cs = np.sin(psi), np.cos(psi)
    delta = np.sqrt(cs * cs + q * q * sn * sn)
    p = 1.0 / q
    sin_theta = (p * delta**2 + 1.0) / (delta * (p + 1.0))
    cos_theta = -(m * sn * cs / delta) / (1.0 + q)
    return {
        "r": delta,
        "z": e + q * f,
        "s": (1.0 + q) * psi,
        "area": 2.0 * math.pi * (1.0 + q) * e,
        "volume": math.pi * ((2.0 * (2.0 - m) * e - (1.0 - m) * f) / 3.0 + m / 3.0 * sn * cs * delta + q * e),
        "theta": np.arctan2(sin_theta, cos_theta),
    }


def _available_area(problem: Problem) -> float:
    """Area for cylinder plus free region: A - cap - contact."""
    return problem.rim_area - HEMISPHERE_AREA


def _volume_target(problem: Problem) -> float:
    """The constant C with G_j(q) = C at equilibrium (Lcyl eliminated through the area)."""
    return problem.volume - HEMISPHERE_VOLUME - 0.5 * _available_area(problem) + problem.indent_volume


def _volume_from_excess(problem: Problem, excess):
    return HEMISPHERE_VOLUME + 0.5 * _available_area(problem) + excess - problem.indent_volume


def volume_of(problem: Problem, q, branch: int):
    """Capsule volume V(q) on a branch if the cylinder takes the remaining area (any sign)."""
    und = unduloid(q, rim_parameter(q, problem.contact_radius, branch))
    return _volume_from_excess(problem, und["volume"] - 0.5 * und["area"])


# --------------------------------------------------------------------------------------------
# one branch: G_j and A_f with their slopes, the breakpoints, the roots
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Point:
    """A point of a branch in its coordinate (``coord`` LOWER: x = log q; UPPER: x = c)."""

    coord: int
    x: float
    q: float


class _Branch:
    """Branch ``j`` of ``problem``: G_j, A_f and their slopes in either coordinate (module docstring)."""

    def __init__(self, problem: Problem, branch: int):
        self.problem, self.branch = problem, branch
        rc = self.rc = problem.contact_radius
        self.k, odd = divmod(branch, 2)
        self.sign = -1.0 if odd else 1.0  # psi = k pi + psi_0 (even), (k + 1) pi - psi_0 (odd)
        self.one_minus_rc2 = (1.0 - rc) * (1.0 + rc)
        self.available, self.target = _available_area(problem), _volume_target(problem)
        q_split = SPLIT * rc
        self.c_split = math.sqrt((rc - q_split) * (rc + q_split) / ((1.0 - q_split) * (1.0 + q_split)))
        self.ranges = {LOWER: (math.log(Q_MIN * rc), math.log(q_split)), UPPER: (0.0, self.c_split)}
        self._breakpoints = self._extrema = None

    # ---- evaluation -----------------------------------------------------------------------
    def evaluate(self, coord: int, x):
        """(q, G, A_f, G slope, A_f slope, psi) at coordinate values ``x`` (arrays).

        The slopes are d/dx times a positive factor, which keeps their zeros and makes them vary
        slowly (the bounds of the module docstring then certify grid cells at once): in the lower
        coordinate x = log q they are dG/dq / q and dA_f/dq (d/dx alone decays like q^2 and q
        towards q = 0), in the upper one x = c they are d/dc.
        """
        rc, b = self.rc, self.one_minus_rc2
        if np.ndim(x) == 0:  # Brent's iterations: plain floats are ~10 times faster than 0-d arrays
            x, sqrt, exp, atan2 = float(x), math.sqrt, math.exp, math.atan2
        else:
            x, sqrt, exp, atan2 = np.asarray(x, dtype=float), np.sqrt, np.exp, np.arctan2
        if coord == LOWER:
            q = exp(x)
            m = (1.0 - q) * (1.0 + q)
            c = sqrt((rc - q) * (rc + q) / m)
            s0 = sqrt(b / m)
        else:
            c = x
            one_c2 = (1.0 - c) * (1.0 + c)
            q = sqrt((rc - c) * (rc + c) / one_c2)
            m = (1.0 - q) * (1.0 + q)
            s0 = sqrt(one_c2)
        # psi = n pi + phi with sin(phi) = sign s0, cos(phi) = c exactly, and Delta(phi) = rc
        n = self.k + (self.sign < 0)
        sn = self.sign * s0
        q2 = q * q
        rf, rd = elliprf(c * c, rc * rc, 1.0), elliprd(c * c, rc * rc, 1.0)
        f = 2.0 * n * elliprf(0.0, q2, 1.0) + sn * rf
        d = (2.0 * n * elliprd(0.0, q2, 1.0) + sn**3 * rd) / 3.0
        e = f - m * d
        j = (q2 * d + e - sn * c * rc) / 3.0
        g = -math.pi * m * j
        area = 2.0 * math.pi * (1.0 + q) * e
        if coord == LOWER:
            dpsi_dq_over_q = self.sign * b / (s0 * c * m * m)  # psi'(q) / q, from cos psi_0 = c(q)
            dg = math.pi * (3.0 * j - d) - math.pi * b * rc * dpsi_dq_over_q  # dG/dq / q
            da = 2.0 * math.pi * (e + (1.0 + q) * q * d + (1.0 + q) * rc * q * dpsi_dq_over_q)  # dA_f/dq
        else:
            dq = -c * b / (q * one_c2 * one_c2)
            dpsi = -self.sign / s0
            dg = math.pi * q * (3.0 * j - d) * dq - math.pi * b * rc * dpsi
            da = 2.0 * math.pi * ((e + (1.0 + q) * q * d) * dq + (1.0 + q) * rc * dpsi)
        psi = n * math.pi + self.sign * atan2(s0, c)
        return q, g, area, dg, da, psi

    def _value(self, which: int, coord: int, x: float, shift: float = 0.0) -> float:
        """Component ``which`` of :meth:`evaluate` (1: G, 2: A_f, 3: dG/dx, 4: dA_f/dx) minus ``shift``."""
        return float(self.evaluate(coord, x)[which]) - shift

    def _root(self, which: int, coord: int, a: float, b: float, shift: float = 0.0) -> float:
        """The root in [a, b] (a sign change) of component ``which`` minus ``shift``, to rounding."""
        return brentq(lambda x: self._value(which, coord, x, shift), a, b, xtol=1e-300, rtol=XTOL, maxiter=500)

    def point(self, coord: int, x: float) -> _Point:
        return _Point(coord, float(x), float(self.evaluate(coord, x)[0]))

    # ---- zeros of a slope, certified cell by cell ---------------------------------------------
    def _slope_zeros(self, which: int, coord: int) -> list[float]:
        """Zeros of the slope ``which`` (3: dG/dx, 4: dA_f/dx) in coordinate ``coord``."""
        lo, hi = self.ranges[coord]
        x = np.linspace(lo, hi, LOWER_POINTS if coord == LOWER else UPPER_POINTS)
        zeros: list[float] = []
        self._zeros_on(which, coord, x, self.evaluate(coord, x)[which], 0, x.size - 1, 0, zeros)
        return sorted(set(zeros))

    def _zeros_on(self, which, coord, x, s, first, last, level, zeros):
        """Append the zeros of the slope in cells ``first`` .. ``last - 1`` of the samples ``(x, s)``.

        A cell is certified by the bounds of the module docstring, with M from the second divided
        differences at its ends and at the neighbouring samples (the samples may extend one cell
        beyond the cells examined, for exactly that); an uncertified cell is subdivided.
        """
        h, ds = np.diff(x), np.diff(s)
        curvature = np.zeros(x.size)  # |second divided difference| ~ |slope''| / 2 at each sample
        if x.size > 2:
            curvature[1:-1] = np.abs(np.diff(ds / h) / (x[2:] - x[:-2]))
            curvature[0], curvature[-1] = curvature[1], curvature[-2]
        near = np.maximum(curvature[:-1], curvature[1:])
        near[1:] = np.maximum(near[1:], curvature[:-2])
        near[:-1] = np.maximum(near[:-1], curvature[2:])
        bound = SAFETY * 2.0 * near * h * h  # M h^2
        cells = np.arange(first, last)
        lo_s, hi_s = s[cells], s[cells + 1]
        clear = (lo_s * hi_s > 0.0) & (np.minimum(np.abs(lo_s), np.abs(hi_s)) > bound[cells] / 8.0)
        zeros += [float(v) for v in x[first:last + 1][s[first:last + 1] == 0.0]]
        for i in cells[~clear]:
            if s[i] * s[i + 1] < 0.0 and (abs(ds[i]) > bound[i] / 2.0 or level == REFINE_LEVELS):
                zeros.append(self._root(which, coord, x[i], x[i + 1]))  # one zero: monotone on the cell
            elif level < REFINE_LEVELS:
                self._refine(which, coord, x[i], x[i + 1], level + 1, zeros)

    def _refine(self, which, coord, a, b, level, zeros):
        lo, hi = self.ranges[coord]
        step = (b - a) / SUBCELLS
        inner = a + step * np.arange(SUBCELLS + 1)
        inner[-1] = b
        left = [a - step] if a - step >= lo else []
        right = [b + step] if b + step <= hi else []
        x = np.concatenate([left, inner, right])
        found: list[float] = []
        self._zeros_on(which, coord, x, self.evaluate(coord, x)[which], len(left), len(left) + SUBCELLS, level, found)
        zeros += [z for z in found if a <= z <= b]

    # ---- breakpoints and roots ----------------------------------------------------------------
    def _ends(self) -> list[_Point]:
        # the junction of the coordinates in both (the same q: the pair is a piece of length 0)
        lower_end = self.point(LOWER, self.ranges[LOWER][1])
        return [self.point(LOWER, self.ranges[LOWER][0]), lower_end, _Point(UPPER, self.c_split, lower_end.q),
                self.point(UPPER, 0.0)]

    def breakpoints(self) -> list[_Point]:
        """The branch's ends, the junction of its coordinates, the extrema of G_j and the points
        where Lcyl = 0, ordered by q: between two consecutive ones G_j is monotone and the seal
        holds throughout or nowhere."""
        if self._breakpoints is None:
            ends = self._ends()
            extrema = self.extrema()
            area_turns = [] if self.sign > 0 else [self.point(c, z) for c in (LOWER, UPPER) for z in self._slope_zeros(4, c)]
            seal_ends = [self.point(p.coord, x) for p, x in self._roots_between(_ordered(ends + area_turns), 2, self.available)]
            self._breakpoints = _ordered(ends + extrema + seal_ends)
        return self._breakpoints

    def extrema(self) -> list[_Point]:
        """The interior extrema of G_j (zeros of its slope), ordered by q."""
        if self._extrema is None:
            self._extrema = _ordered([self.point(c, z) for c in (LOWER, UPPER) for z in self._slope_zeros(3, c)])
        return self._extrema

    def _roots_between(self, points, which, level):
        """(point, x) of every root of quantity ``which`` (1: G_j, 2: A_f) minus ``level`` on the pieces
        between consecutive ``points``, on which it is monotone: one per sign change."""
        out = []
        values = [self._value(which, p.coord, p.x, level) for p in points]
        for p0, p1, v0, v1 in zip(points[:-1], points[1:], values[:-1], values[1:]):
            if v0 == 0.0:
                out.append((p0, p0.x))
            elif v0 * v1 < 0.0:
                if p0.coord != p1.coord:  # the junction pair: the root is the junction (to rounding)
                    out.append((p0, p0.x))
                    continue
                out.append((p0, self._root(which, p0.coord, p0.x, p1.x, level)))
        if values and values[-1] == 0.0:
            out.append((points[-1], points[-1].x))
        return out

    def pieces(self):
        """(p0, p1, sealed) for consecutive breakpoints in one coordinate (sealed: Lcyl >= 0 on it)."""
        points = self.breakpoints()
        return [(p0, p1, self._value(2, p0.coord, 0.5 * (p0.x + p1.x)) <= self.available)
                for p0, p1 in zip(points[:-1], points[1:]) if p0.coord == p1.coord and p0.x != p1.x]

    def volume(self, point: _Point) -> float:
        return float(_volume_from_excess(self.problem, self._value(1, point.coord, point.x)))

    def roots(self) -> list[tuple[float, float, float]]:
        """(free area, q, psi_rim) of every equilibrium on the branch (Lcyl >= 0 to rounding)."""
        out = {}
        for p, x in self._roots_between(self.breakpoints(), 1, self.target):
            if self.sign < 0 and p.coord == UPPER and x == 0.0:
                continue  # q = rc belongs to the even branch of the pair as well: counted there
            q, _, area, _, _, psi = (float(v) for v in self.evaluate(p.coord, x))
            # Lcyl = 0 exactly is an equilibrium; the root is accurate to ~1e-14 relative
            if area <= self.available * (1.0 + 1e-12):
                out.setdefault(q, (area, q, psi))
        return list(out.values())


def _ordered(points):
    """Points sorted by q (the lower coordinate first at the junction), duplicates dropped."""
    out = []
    for p in sorted(points, key=lambda p: (p.q, p.coord, p.x)):
        if not out or (p.q, p.coord) != (out[-1].q, out[-1].coord):
            out.append(p)
    return out


def _branches(problem: Problem):
    """The branches that are sealed somewhere. A_f grows with psi, and psi with the branch index at
    every q, so the first branch sealed nowhere ends the list; a cheap lower bound of A_f skips it:
    on even branches A_f grows with q (its least value is at the lower end), and an odd branch
    2k + 1 lies beyond psi = (k + 1/2) pi, where A_f = 2 pi (1 + q) (2k + 1) E(m) also grows with q."""
    available = _available_area(problem)
    q_lo = Q_MIN * problem.contact_radius
    e_complete = float(elliprf(0.0, q_lo * q_lo, 1.0) - (1.0 - q_lo * q_lo) / 3.0 * elliprd(0.0, q_lo * q_lo, 1.0))
    for branch in range(MAX_BRANCHES):
        b = _Branch(problem, branch)
        floor = b._value(2, LOWER, b.ranges[LOWER][0]) if b.sign > 0 else 2 * math.pi * (1 + q_lo) * branch * e_complete
        if floor > available or all(b._value(2, p.coord, p.x) > available for p in b.breakpoints()):
            return
        yield b


# --------------------------------------------------------------------------------------------
# public: extrema, feasible ranges, the equilibria, the folds in the contact diameter
# --------------------------------------------------------------------------------------------
def volume_extrema(problem: Problem, branch: int) -> list[tuple[float, float]]:
    """(q, V) at the interior extrema of the volume along ``branch`` (zeros of dV/dq), by q.

    ``V`` is the capsule volume when the cylinder takes the remaining area (dimensionless; any
    sign of Lcyl: see :func:`feasible_volume_ranges` for the sealed part). Located by Brent's
    method on the closed-form slope to machine precision (module docstring).
    """
    b = _Branch(problem, branch)
    return [(p.q, b.volume(p)) for p in b.extrema()]


def feasible_volume_ranges(problem: Problem) -> list[tuple[int, float, float]]:
    """(branch, Vmin, Vmax) of the volumes that admit a sealed equilibrium (Lcyl >= 0), dimensionless.

    One entry per connected sealed stretch of a branch (one per branch, but for a branch whose
    seal is lost and regained); Vmin and Vmax are the least and largest volume over its
    breakpoints (ends, extrema of V, Lcyl = 0 points), exact to rounding: every volume in
    [Vmin, Vmax] has an equilibrium on that branch and no volume outside any range has one.
    """
    return _ranges(list(_branches(problem)))


def _ranges(branches) -> list[tuple[int, float, float]]:
    out = []
    for b in branches:
        stretch_volumes = None
        for p0, p1, sealed in b.pieces() + [(None, None, False)]:
            if sealed:
                volumes = [b.volume(p0), b.volume(p1)]
                stretch_volumes = volumes if stretch_volumes is None else stretch_volumes + volumes
            elif stretch_volumes is not None:
                out.append((b.branch, min(stretch_volumes), max(stretch_volumes)))
                stretch_volumes = None
    return out


def solve(problem: Problem, profile_points: int = 201) -> list[Equilibrium]:
    """All fluid equilibria of ``problem`` with Lcyl >= 0, smallest free area first.

    Parameters
    ----------
    problem : Problem
        Must have mu = 0 (the shear modulus is ignored otherwise) and 0 < rc < 1 (the scene
        validates this).
    profile_points : int
        Samples of the free region per half period of the unduloid (the cap and cylinder get
        proportionate counts).

    Returns
    -------
    list of Equilibrium
        Every equilibrium (the count is exact: module docstring), accurate to rounding in P_c
        (Brent's method in log q or c to 4 eps: a few eps relative in q), and hence in all derived
        quantities; next to a fold the volume itself fixes q less well (about eps / sqrt(d)
        relative at a relative distance d of V from the fold's volume: the problem's conditioning).

    Raises
    ------
    InfeasibleGeometry
        When no equilibrium exists; the message gives the feasible volume ranges for this
        contact (consistent with the verdict: "outside" only when the volume is outside them).
    """
    rc = problem.contact_radius
    if not 0.0 < rc < 1.0:
        raise InfeasibleGeometry(f"contact radius rc/Rp = {rc:.6g} must lie in (0, 1) for a fluid capsule")
    branches = list(_branches(problem))
    roots = sorted((area, b.branch, q, psi) for b in branches for area, q, psi in b.roots())
    if not roots:
        raise InfeasibleGeometry(_explain_infeasible(problem, branches))
    return [_equilibrium(problem, q, branch, profile_points, psi) for _, branch, q, psi in roots]


def _shown(value: float, bounds) -> str:
    """``value`` with enough decimals (4 to 12) to differ visibly from each of ``bounds``."""
    for digits in range(4, 13):
        if all(f"{value:.{digits}f}" != f"{b:.{digits}f}" for b in bounds if b != value):
            break
    return f"{value:.{digits}f}"


def _explain_infeasible(problem: Problem, branches) -> str:
    rp = problem.pipette_radius_um
    dc = 2 * problem.contact_radius * rp
    head = f"no equilibrium: the capsule cannot seal in the pipette at contact diameter {dc:.4g} um: "
    exact = "; the count of fluid equilibria is exact"
    ranges = _ranges(branches)
    if not ranges:
        first = _Branch(problem, 0)  # A_f grows with q on branch 0 and is least there of all branches
        smallest = first._value(2, LOWER, first.ranges[LOWER][0])
        return (f"{head}the free region needs at least {smallest * rp**2:.4g} um^2 but only "
                f"{_available_area(problem) * rp**2:.4g} um^2 of membrane is left outside cap and contact{exact}")
    v = problem.volume * rp**3
    bounds = [(lo * rp**3, hi * rp**3) for _, lo, hi in ranges]
    vmin, vmax = min(lo for lo, _ in bounds), max(hi for _, hi in bounds)
    ends = [x for pair in bounds for x in pair]
    listed = ", ".join(f"[{_shown(lo, [v])}, {_shown(hi, [v])}]" for lo, hi in sorted(bounds))
    if v < vmin or v > vmax:
        where = f"is outside the feasible range [{_shown(vmin, [v])}, {_shown(vmax, [v])}] um^3 for this contact"
        if len(bounds) > 1:
            where += f" ({listed})"
    elif not any(lo <= v <= hi for lo, hi in bounds):
        where = f"is in a gap between the feasible ranges {listed} um^3 for this contact"
    else:  # at the very end of a range, below rounding
        where = f"is at the end of the feasible range {listed} um^3 for this contact (within rounding)"
    return f"{head}volume {_shown(v, ends)} um^3 {where}{exact}"


@dataclass(frozen=True)
class ContactFold:
    """A fold of the sealed fluid family in the contact diameter at fixed volume: the family
    turns back at ``contact_radius`` (rc = Dc / (2 Rp)) on ``branch``, where the volume equals
    an extremum of V along the branch (q = 1 / P_c there)."""

    contact_radius: float
    branch: int
    q: float

    @property
    def internal_pressure_ratio(self) -> float:
        return 1.0 / self.q


def contact_folds(problem: Problem, rc_lo: float, rc_hi: float, samples: int = 48) -> list[ContactFold]:
    """The folds of the sealed fluid family in the contact radius on [rc_lo, rc_hi] at the volume
    of ``problem``: where the volume equals an extremum of V along a branch (the family of
    equilibria at fixed V turns back in rc there), with Lcyl >= 0.

    The k-th extremum of each branch is followed over ``samples`` contact radii and its volume
    minus the target bracketed by sign changes, refined by Brent's method in rc to rounding
    (each evaluation locates the extremum afresh). Where the number of extrema of a branch
    changes between two samples (extrema are born in pairs there), the interval is bisected
    until the counts agree on each part or it is narrower than 1e-12.
    """
    grid = list(np.linspace(rc_lo, rc_hi, samples))
    at = {rc: replace(problem, contact_radius=float(rc)) for rc in grid}
    numbers = sorted({b.branch for p in at.values() for b in _branches(p)})  # sealed somewhere
    folds = []

    def extrema(rc):
        p = at.get(rc) or replace(problem, contact_radius=float(rc))
        return {j: [(pt.q, b.volume(pt)) for pt in b.extrema()] for j in numbers for b in [_Branch(p, j)]}

    def cells(a, b, ea, eb, depth=0):
        for branch in ea:
            xa, xb = ea[branch], eb[branch]
            if len(xa) != len(xb):
                if depth < 40 and b - a > 1e-12 * b:
                    mid = 0.5 * (a + b)
                    em = extrema(mid)
                    cells(a, mid, {branch: xa}, {branch: em[branch]}, depth + 1)
                    cells(mid, b, {branch: em[branch]}, {branch: xb}, depth + 1)
                continue
            for k, ((_, va), (_, vb)) in enumerate(zip(xa, xb)):
                if (va - problem.volume) * (vb - problem.volume) < 0.0:
                    fold(branch, k, a, b)

    def offset(rc, branch, k):
        return extrema(rc)[branch][k][1] - problem.volume

    def fold(branch, k, a, b):
        try:
            rc = brentq(offset, a, b, args=(branch, k), xtol=1e-300, rtol=XTOL)
        except IndexError:  # a pair of extrema born and gone again inside the cell: not followed
            return
        p = replace(problem, contact_radius=float(rc))
        q = extrema(rc)[branch][k][0]
        if float(unduloid(q, rim_parameter(q, rc, branch))["area"]) <= _available_area(p) * (1.0 + 1e-12):
            folds.append(ContactFold(float(rc), branch, float(q)))

    previous = extrema(grid[0])
    for a, b in zip(grid[:-1], grid[1:]):
        current = extrema(b)
        cells(a, b, previous, current)
        previous = current
    return sorted(folds, key=lambda f: (f.contact_radius, f.branch))


def equilibrium_at(problem: Problem, q: float, branch: int, profile_points: int = 201) -> Equilibrium:
    """The Equilibrium of ``problem`` at q = 1 / P_c on ``branch``, for a root q of the volume
    constraint found by the caller (``volume_of(problem, q, branch) == problem.volume``; e.g. a
    root followed near a known one, :mod:`femcapsule.rowmodel`). ``profile_points = 0``: the
    scalars only, with an empty profile (no wall reaction, no profile checks)."""
    return _equilibrium(problem, q, branch, profile_points, float(rim_parameter(q, problem.contact_radius, branch)))


def _equilibrium(problem: Problem, q: float, branch: int, points: int, psi_rim: float) -> Equilibrium:
    """The Equilibrium of the root ``q`` on ``branch`` (rim at ``psi_rim``), profile in closed form."""
    p_c = 1.0 / q
    tension = p_c + 1.0
    rim = unduloid(q, psi_rim)
    free_area = float(rim["area"])
    equilibrium_scalars = dict(
        internal_pressure_ratio=p_c,
        cap_area=HEMISPHERE_AREA,
        cap_volume=HEMISPHERE_VOLUME,
        cap_length=1.0,
        free_area=free_area,
        free_volume=float(rim["volume"]),
        free_length=float(rim["z"]),
        free_reach=float(rim["z"]),  # z increases monotonically on an unduloid
        rim_angle=float(rim["theta"]),
        rim_tension=tension,
    )
    info = SolverInfo(branch=branch, path="exact fluid solution", extra={"psi_rim": psi_rim})
    if points == 0:  # the scalars only (equilibrium_at)
        empty = np.zeros(0)
        profile = Profile(a=empty, s=empty, r=empty, z=empty, theta=empty, tau_m=empty, tau_phi=empty,
                          lambda_m=empty, lambda_phi=empty, region=np.zeros(0, dtype=int))
        return Equilibrium(problem=problem, method="cmc", profile=profile, info=info, **equilibrium_scalars)
    lcyl = (problem.rim_area - free_area - HEMISPHERE_AREA) / (2 * math.pi)
    a_t = HEMISPHERE_AREA + 2 * math.pi * lcyl
    n_free = max(points, int(points * psi_rim / (0.5 * math.pi)))
    n_cap = max(points // 2, 9)

    phi = np.linspace(0.0, 0.5 * math.pi, n_cap)
    cap = dict(a=2 * math.pi * (1 - np.cos(phi)), s=phi, r=np.sin(phi), z=1 - np.cos(phi), theta=phi)
    zc = np.linspace(1.0, 1.0 + lcyl, 2 if lcyl > 0 else 0)
    cyl = dict(a=a_t - 2 * math.pi * (1.0 + lcyl - zc), s=0.5 * math.pi + (zc - 1.0), r=np.ones_like(zc),
               z=zc, theta=np.full_like(zc, 0.5 * math.pi))
    psi = np.linspace(0.0, psi_rim, n_free)
    und = unduloid(q, psi)
    free = dict(a=a_t + und["area"], s=0.5 * math.pi + lcyl + und["s"], r=und["r"], z=1.0 + lcyl + und["z"],
                theta=und["theta"])
    parts = []
    for code, part in ((CAP, cap), (CYLINDER, cyl), (FREE, free)):
        if len(part["a"]) == 0:
            continue
        lam_phi = stretch(part["r"], problem.reference.radius_squared(part["a"]))
        parts.append(Profile(**part, tau_m=np.full_like(part["r"], tension), tau_phi=np.full_like(part["r"], tension),
                             lambda_m=1.0 / lam_phi, lambda_phi=lam_phi, region=np.full(part["r"].shape, code)))
    return Equilibrium(problem=problem, method="cmc", profile=Profile.concatenate(parts), info=info,
                       **equilibrium_scalars)
