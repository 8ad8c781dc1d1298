"""The fully pressurized (fluid, mu = 0) capsule: the analytic unduloid solution.

With a fluid membrane the tension is uniform, tau = P_c + 1 (units of Pp Rp / 2), the cap in the
pipette is a hemisphere of radius Rp and the free region is a Delaunay unduloid (seed Eq. 12)

    sin(theta) = (P_c r^2 + 1) / (r (P_c + 1)),        r in [1/P_c, 1]   (lengths / Rp).

With q = 1/P_c, m = 1 - q^2 and the parameter psi defined by r = sqrt(1 - m sin^2 psi), the whole
meridian from the wall (psi = 0) through every neck (psi = pi/2, 3 pi/2, ...) is in closed form
in incomplete elliptic integrals E = E(psi|m), F = F(psi|m) and Delta = r:

    arc length     s     = (1 + q) psi
    axial position z     = E + q F
    area           A_f   = 2 pi (1 + q) E
    volume         V_f   = pi [ (2 (2 - m) E - (1 - m) F) / 3 + (m / 3) sin psi cos psi Delta + q E ]

The perimeter r = rc is met at psi_0 = arcsin(sqrt((1 - rc^2) / m)) and again at
k pi +- psi_0: branch j = 0 has the rim on the first descending part (theta_rim > pi/2), j = 1
just past the first neck, and so on. Eliminating the cylinder length with the area constraint,
the volume constraint is one equation G_j(q) = 0 per branch; all its roots with Lcyl >= 0 are
found by bracketing on a fine grid in q and refining with Brent's method to machine precision.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import brentq
from scipy.special import elliprd, elliprf

from .errors import InfeasibleGeometry
from .geometry import HEMISPHERE_AREA, HEMISPHERE_VOLUME, Problem
from .membrane import stretch
from .result import CAP, CYLINDER, FREE, Equilibrium, Profile, SolverInfo

MAX_BRANCHES = 400  # more necks than this would need a free area > 400 pi Rp^2: never physical


def _q_grid(rc: float) -> np.ndarray:
    """Sample points of q = 1/P_c in (0, rc]: logarithmic towards 0, dense near rc."""
    tail = np.geomspace(1e-12 * rc, 0.05 * rc, 120)[:-1]
    body = rc * (0.05 + 0.95 * np.sin(np.linspace(0.0, 0.5 * np.pi, 400)))
    return np.concatenate([tail, body])


def rim_parameter(q, rc: float, branch: int):
    """psi at the j-th crossing of r = rc (array over q; q <= rc)."""
    q = np.asarray(q, dtype=float)
    m = 1.0 - q * q
    psi0 = np.arcsin(np.sqrt(np.clip((1.0 - rc * rc) / m, 0.0, 1.0)))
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


def _branch_functions(problem: Problem, q, branch: int):
    """Free area A_f and the volume excess G = V_f - A_f / 2 on one branch (arrays over q)."""
    und = unduloid(q, rim_parameter(q, problem.contact_radius, branch))
    return und["area"], und["volume"] - 0.5 * und["area"]


def _available_area(problem: Problem) -> float:
    """Area for cylinder plus free region: A - cap - contact."""
    return problem.rim_area - HEMISPHERE_AREA


def _volume_target(problem: Problem) -> float:
    """The constant C with G_j(q) = C at equilibrium (Lcyl eliminated through the area)."""
    return problem.volume - HEMISPHERE_VOLUME - 0.5 * _available_area(problem) + problem.indent_volume


def volume_of(problem: Problem, q, branch: int):
    """Capsule volume V(q) on a branch if the cylinder takes the remaining area (any sign)."""
    area, excess = _branch_functions(problem, q, branch)
    return HEMISPHERE_VOLUME + 0.5 * _available_area(problem) + excess - problem.indent_volume


def _branches(problem: Problem, grid: np.ndarray):
    """(branch, A_f, G) on the grid for each branch whose free area fits the available area somewhere."""
    available = _available_area(problem)
    for branch in range(MAX_BRANCHES):
        area, excess = _branch_functions(problem, grid, branch)
        if np.min(area) > available:
            return
        yield branch, area, excess


def feasible_volume_ranges(problem: Problem) -> list[tuple[int, float, float]]:
    """(branch, Vmin, Vmax) of volumes that admit a sealed equilibrium (Lcyl >= 0), dimensionless.

    Found on the sampling grid refined by bounded minimisation of V on each branch; accurate to
    about 1e-9 relative, which is enough for an error message.
    """
    from scipy.optimize import minimize_scalar

    rc = problem.contact_radius
    grid = _q_grid(rc)
    available = _available_area(problem)
    ranges = []
    for branch, area, _ in _branches(problem, grid):
        ok = area <= available
        vol = volume_of(problem, grid, branch)
        lo, hi = vol[ok].min(), vol[ok].max()
        for sign in (1.0, -1.0):
            i = int(np.argmin(sign * np.where(ok, vol, sign * np.inf)))
            a, b = grid[max(i - 1, 0)], grid[min(i + 1, grid.size - 1)]
            res = minimize_scalar(lambda x: sign * volume_of(problem, x, branch), bounds=(a, b),
                                  method="bounded", options={"xatol": 1e-14})
            if _branch_functions(problem, res.x, branch)[0] <= available:
                v = float(volume_of(problem, res.x, branch))
                lo, hi = (min(lo, v), hi) if sign > 0 else (lo, max(hi, v))
        # the Lcyl = 0 ends of the branch: where the free area equals the available area
        gap = area - available
        for i in np.flatnonzero(np.sign(gap[:-1]) * np.sign(gap[1:]) < 0):
            q_end = brentq(lambda x: float(_branch_functions(problem, x, branch)[0] - available),
                           grid[i], grid[i + 1], xtol=1e-300, rtol=4 * np.finfo(float).eps)
            v = float(volume_of(problem, q_end, branch))
            lo, hi = min(lo, v), max(hi, v)
        ranges.append((branch, float(lo), float(hi)))
    return ranges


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
        Accurate to machine precision in P_c (Brent's method to |dq| <= 4 eps q), and hence in
        all derived quantities.

    Raises
    ------
    InfeasibleGeometry
        When no equilibrium exists; the message gives the feasible volume range for this contact.
    """
    rc = problem.contact_radius
    if not 0.0 < rc < 1.0:
        raise InfeasibleGeometry(f"contact radius rc/Rp = {rc:.6g} must lie in (0, 1) for a fluid capsule")
    grid = _q_grid(rc)
    target = _volume_target(problem)
    available = _available_area(problem)
    roots = []
    for branch, _, excess in _branches(problem, grid):
        g = excess - target
        for i in np.flatnonzero(np.sign(g[:-1]) * np.sign(g[1:]) <= 0):
            if g[i + 1] == 0.0:
                continue  # a root on a grid point is taken from the interval it starts
            if g[i] == 0.0:
                q = float(grid[i])
            else:
                q = brentq(lambda x: float(_branch_functions(problem, x, branch)[1] - target),
                           grid[i], grid[i + 1], xtol=1e-300, rtol=4 * np.finfo(float).eps, maxiter=500)
            area = float(_branch_functions(problem, q, branch)[0])
            # Lcyl = 0 exactly is an equilibrium; the root is accurate to ~1e-14 relative
            if area <= available * (1.0 + 1e-12):
                roots.append((area, branch, q))
    unique = sorted(roots)
    if not unique:
        raise _NoSealedEquilibrium(problem)
    return [_equilibrium(problem, q, branch, profile_points) for _, branch, q in unique]


class _NoSealedEquilibrium(InfeasibleGeometry):
    """InfeasibleGeometry whose message (with the feasible volume range, two thirds of the cost
    of an infeasible solve) is built on first use: continuation and fitting probe many
    infeasible scenes and never read it. Pickles as a plain InfeasibleGeometry."""

    def __init__(self, problem: Problem):
        super().__init__("no equilibrium: the capsule cannot seal in the pipette")
        self._problem = problem
        self._message = None

    def __str__(self):
        if self._message is None:
            self._message = _explain_infeasible(self._problem)
        return self._message

    def __reduce__(self):
        return InfeasibleGeometry, (str(self),)


def _explain_infeasible(problem: Problem) -> str:
    rp = problem.pipette_radius_um
    dc = 2 * problem.contact_radius * rp
    ranges = feasible_volume_ranges(problem)
    if not ranges:
        smallest = min(float(np.min(_branch_functions(problem, _q_grid(problem.contact_radius), 0)[0])), np.inf)
        return (
            f"no equilibrium: the capsule cannot seal in the pipette at contact diameter {dc:.4g} um: "
            f"the free region needs at least {smallest * rp**2:.4g} um^2 but only "
            f"{_available_area(problem) * rp**2:.4g} um^2 of membrane is left outside cap and contact"
        )
    vmin = min(lo for _, lo, _ in ranges) * rp**3
    vmax = max(hi for _, _, hi in ranges) * rp**3
    v = problem.volume * rp**3
    where = "above" if v > vmax else "below" if v < vmin else "between"
    detail = ""
    if where == "between":
        detail = " (in a gap between branches: " + ", ".join(
            f"[{lo * rp**3:.4f}, {hi * rp**3:.4f}]" for _, lo, hi in ranges) + ")"
    return (
        f"no equilibrium: the capsule cannot seal in the pipette at contact diameter {dc:.4g} um: "
        f"volume {v:.4f} um^3 is outside the feasible range [{vmin:.4f}, {vmax:.4f}] um^3 for this "
        f"contact{detail}"
    )


def _equilibrium(problem: Problem, q: float, branch: int, points: int) -> Equilibrium:
    p_c = 1.0 / q
    tension = p_c + 1.0
    psi_rim = float(rim_parameter(q, problem.contact_radius, branch))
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
    return Equilibrium(problem=problem, method="cmc", profile=Profile.concatenate(parts),
                       info=SolverInfo(branch=branch, path="exact fluid solution"), **equilibrium_scalars)
