"""Maps of the material coordinate a onto the reference interval xi in [0, 1], one per region.

* cap (inside the pipette): ``a = a_cap xi^2`` (:data:`CAP_MAP`). The quadratic map makes r,
  theta and the tensions smooth (odd/even) functions of xi at the pole, where r ~ sqrt(a).
* free region: ``a = a_t + g(xi) (a_rim - a_t)`` with ``g(xi) = xi`` (:data:`FREE_MAP`, uniform)
  or, when the start's radius varies by more than a factor 3 along the region (thin necks), the
  smooth monotone :class:`GradedMap` built from the start.

A map is fixed for a solve (not re-adapted while Newton moves a_t), so the mesh never changes
while the free boundaries move. Every map is written ``a = a0 + (a1 - a0) g(xi)``: the derivatives
of the rows with respect to the free boundaries a0, a1 follow from g and g_xi alone.
"""

from __future__ import annotations

import numpy as np

from ..geometry import chebyshev_coefficients, chebyshev_points
from ..result import FREE

CAP_MAP, FREE_MAP = "cap", "free"


class GradedMap:
    """Smooth, strictly monotone map g: [0, 1] -> [0, 1] of the free region, a = a_t + (a_rim - a_t) g(xi).

    Why: with the uniform map (g = xi) an element spans equal *area*, i.e. arc length
    ds = da / (2 pi r): on a thin neck (r ~ 0.02) a few elements carry most of the meridian and
    the solution, which varies on the scale r there, is badly resolved (14-70 % errors at 64
    elements). The graded map equidistributes the monitor

        w(u) = beta + (1 - beta) r^-2 / mean(r^-2),   u = (a - a_t) / (a_rim - a_t),

    (r^-2 da is ds / r: equal steps in log r near a neck; the uniform share ``beta`` keeps
    elements where r is large), with r(u) taken from a start equilibrium (the fluid solution).

    Construction (smooth and monotone by design): h(xi) = log(du/dxi) of the equidistributing map
    is fitted by a Chebyshev series of low degree (least squares; for a densely sampled start, the
    truncated series of its interpolant) (so the map is analytic: the FE
    convergence order O(h^2k) of the scalars is kept), and g = int_0^xi e^h / int_0^1 e^h, evaluated
    through a Chebyshev interpolant of e^h of degree up to 256 (its tail below round-off dropped) and its exact integral (checked to 1e-13
    against the direct quadrature when built). g' > 0 holds by construction; it is verified on a
    fine grid. The map is fixed for a solve (it is not re-adapted while Newton moves a_t).

    Attributes: ``ratio`` = max / min of g' (the grading strength), ``source`` = text.
    """

    DEGREE = 256
    FIT_POINTS = 512

    def __init__(self, h_coef: np.ndarray, source: str = ""):
        cheb = np.polynomial.chebyshev
        self.source = source
        x = chebyshev_points(self.DEGREE)
        with np.errstate(over="ignore"):       # a density beyond the float range: refused below
            dens = np.exp(cheb.chebval(x, h_coef))
        if not np.all(np.isfinite(dens)):
            raise ValueError("graded map density overflows")
        coef = chebyshev_coefficients(dens)
        # the tail at the round-off plateau (~1e-15) is dropped: the evaluations (Clenshaw, cost ~ degree) of a
        # mildly graded map need far fewer than DEGREE terms; the check below still applies
        significant = np.nonzero(np.abs(coef) > 1e-14 * np.abs(coef).sum())[0]
        coef = coef[:max(int(significant[-1]) + 1 if significant.size else 1, 8)]
        integral = cheb.chebint(coef, lbnd=-1.0)            # int_{-1}^{x}, in x = 2 xi - 1
        total = cheb.chebval(1.0, integral)
        self._g = integral / total
        self._gx = coef * (2.0 / total)                     # dg/dxi = e^h / (int e^h d xi)
        grid = np.linspace(0.0, 1.0, 4001)
        gx = self.derivative(grid)
        if not (np.all(np.isfinite(gx)) and gx.min() > 0):
            raise ValueError("graded map is not monotone")
        # the interpolant of e^h must reproduce e^h (else the map would not be the fitted one)
        direct = np.exp(cheb.chebval(2 * grid - 1, h_coef)) * (2.0 / total)
        if np.max(np.abs(gx - direct)) > 1e-11 * direct.max():
            raise ValueError("graded map density not resolved by its interpolant")
        self.ratio = float(gx.max() / gx.min())
        self._cache = {}
        self._inverse_grid = (self.value(grid), grid)

    def value(self, xi):
        return np.polynomial.chebyshev.chebval(2.0 * np.asarray(xi, dtype=float) - 1.0, self._g)

    def derivative(self, xi):
        return np.polynomial.chebyshev.chebval(2.0 * np.asarray(xi, dtype=float) - 1.0, self._gx)

    def __call__(self, xi, cache: bool = False):
        """(g, g_xi) at ``xi`` (g(0) = 0 and g(1) = 1 exactly). ``cache``: keep the values for this
        array object (the fixed quadrature points and nodes of a cached Discretization)."""
        if cache:
            entry = self._cache.get(id(xi))
            if entry is not None and entry[0] is xi:
                return entry[1], entry[2]
        xi_arr = np.asarray(xi, dtype=float)
        g, gx = self.value(xi_arr), self.derivative(xi_arr)
        g = np.where(xi_arr <= 0.0, 0.0, np.where(xi_arr >= 1.0, 1.0, g))
        if cache:
            self._cache[id(xi)] = (xi, g, gx)
        return g, gx

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_cache"] = {}
        return state

    def inverse(self, u):
        """xi with g(xi) = u (u in [0, 1]), by Newton from a tabulated start (to ~1e-15)."""
        gv, grid = self._inverse_grid
        u = np.clip(np.asarray(u, dtype=float), 0.0, 1.0)
        xi = np.interp(u, gv, grid)
        for _ in range(4):
            xi = np.clip(xi - (self.value(xi) - u) / self.derivative(xi), 0.0, 1.0)
        return xi

    @classmethod
    def from_profile(cls, u, r, beta: float = 0.25, degree: int = 24):
        """The map for a free region sampled at u = (a - a_t) / (a_rim - a_t) in [0, 1] with radii r."""
        u, r = np.asarray(u, dtype=float), np.asarray(r, dtype=float)
        order = np.argsort(u, kind="stable")
        u, r = u[order], r[order]
        keep = np.concatenate([[True], np.diff(u) > 1e-12])
        u, r = u[keep], np.maximum(r[keep], 1e-6)
        inv = r ** -2
        mean = np.trapezoid(inv, u) / (u[-1] - u[0])
        w = beta + (1.0 - beta) * inv / mean
        xi = np.concatenate([[0.0], np.cumsum(0.5 * (w[1:] + w[:-1]) * np.diff(u))])
        total = xi[-1]
        xi /= total
        h = np.log(total) - np.log(w)                       # log(du/dxi) on the samples
        from numpy.polynomial import chebyshev as cheb

        deg = int(min(degree, max(2, u.size // 4)))
        if xi.size > cls.FIT_POINTS:
            # a densely sampled start (graded_map_for resamples it): the Chebyshev series of h,
            # interpolated at FIT_POINTS Chebyshev points in xi (the fit's own variable), truncated
            # to degree ``deg`` -- near-best, like the least-squares fit, at the cost of a cosine
            # transform instead of an SVD of (samples x deg) (tens of ms on a loaded machine)
            x = chebyshev_points(cls.FIT_POINTS - 1)
            coef = chebyshev_coefficients(np.interp(0.5 * (x + 1.0), xi, h))[:deg + 1]
        else:
            coef = cheb.chebfit(2.0 * xi - 1.0, h, deg)
        return cls(coef, source=f"monitor beta + r^-2 from a start, r in [{r.min():.3g}, {r.max():.3g}]")


def graded_map_for(equilibrium, threshold: float = 3.0):
    """The :class:`GradedMap` for a start equilibrium's free region, or None (uniform map) when the
    radius varies by less than ``threshold`` (max r / min r) along it: there the uniform map is
    accurate and cheaper (its evaluations are shared by every problem)."""
    free = equilibrium.profile.select(FREE)
    if free.a.size < 8:
        return None
    r = np.abs(free.r)
    if r.max() <= threshold * max(r.min(), 1e-300):
        return None
    span = float(free.a[-1] - free.a[0])
    if not span > 0:
        return None
    a, r = _resampled(free.s, free.a, r)
    try:
        return GradedMap.from_profile((a - free.a[0]) / span, r)
    except ValueError:
        return None


RESAMPLE_FACTOR = 8


def _resampled(s, a, r, factor: int = RESAMPLE_FACTOR):
    """(a, r) of a profile resampled ``factor`` times more densely along its arc length s, by
    shape-preserving (PCHIP) interpolation: r stays positive and a monotone.

    Why: the map gives about as many elements to a neck as to the rest of the region, so the fit
    of its density must see the neck well; a start sampled uniformly in arc length (the fluid
    solution: 201 samples per half period) puts only a few samples across a neck of radius 0.005
    (Dc = 0.05 Rp: 8 of 204), too few for the Chebyshev fit of the log-density, which then
    oscillates (a non-monotone map: refused, and the start fell back to the uniform map, which
    cannot resolve the neck). Profiles without usable arc lengths are returned as they are."""
    from scipy.interpolate import PchipInterpolator

    s, a, r = (np.asarray(x, dtype=float) for x in (s, a, r))
    keep = np.concatenate([[True], np.diff(s) > 1e-12 * max(1.0, abs(s[-1] - s[0]))])
    s, a, r = s[keep], a[keep], r[keep]
    if s.size < 4 or not np.all(np.isfinite(s)) or np.any(np.diff(a) < 0):
        return a, r
    t = np.arange((s.size - 1) * factor + 1) / factor               # fractional sample index
    s_fine = np.interp(t, np.arange(s.size), s)
    return PchipInterpolator(s, a)(s_fine), PchipInterpolator(s, r)(s_fine)


def material_map(kind, xi, a0: float, a1: float, cache: bool = False):
    """a(xi), a_xi and their derivatives w.r.t. a0, a1 for the region ``kind``.

    cap: a = a1 xi^2 (a0 = 0); free: a = a0 + (a1 - a0) xi; a :class:`GradedMap` g:
    a = a0 + (a1 - a0) g(xi). Returns (a, a_xi, g, g_xi) with a = a0 + (a1 - a0) g(xi).
    """
    if kind == CAP_MAP:
        g, gx = xi * xi, 2.0 * xi
    elif isinstance(kind, GradedMap):
        g, gx = kind(xi, cache=cache)
    else:
        g, gx = xi, np.ones_like(xi)
    return a0 + (a1 - a0) * g, (a1 - a0) * gx, g, gx


def maps_at_quadrature(ker, kinds: tuple):
    """(g, g_xi), each (R, N, nq), of the region maps ``kinds`` at the quadrature points of the
    :class:`~femcapsule.fe.discretization.Kernels` ``ker`` (cached per tuple of map objects: the
    maps are fixed for a System)."""
    # GradedMap has identity equality and hash, so the tuple itself is the key (the entry keeps
    # the maps alive: an id cannot be reused while it is cached)
    key = kinds
    entry = ker.map_cache.get(key)
    if entry is not None:
        return entry[1], entry[2]
    gs, gxs = [], []
    for kind in kinds:
        if kind == CAP_MAP:
            g, gx = ker.cap_map
        elif isinstance(kind, GradedMap):
            g, gx = kind(ker.xi)
        else:
            g, gx = ker.uniform_map
        gs.append(g)
        gxs.append(gx)
    g, gx = np.array(gs), np.array(gxs)
    if len(ker.map_cache) > 16:
        ker.map_cache.clear()
    ker.map_cache[key] = (kinds, g, gx)
    return g, gx

