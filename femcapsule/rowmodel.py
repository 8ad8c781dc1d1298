"""The model at each analysed row of a fit, re-solved on the same family: values and derivatives.

A fit (:mod:`femcapsule.fit`) follows one equilibrium family along the measured rows. Its error
propagation and its posterior need, for each row k, the model's observables (L, P_c, tau_c,
theta_c, w_f) at parameters near the fitted ones -- the capsule's area A and volume V, the shear
modulus mu, and the row's own contact diameter Dc_k and suction Pp_k -- *on the same family*.
:class:`RowModel` re-solves each row directly from its own fitted equilibrium eq_k (no
continuation along the rows):

* fluid membrane (method "cmc"): the root of the exact volume constraint
  ``cmc.volume_of(problem, q, branch) = V`` on eq_k's unduloid branch next to q_k = 1 / P_c(eq_k),
  on the same monotone piece of V(q) (a fold is never crossed), by Brent's method in log q after a
  bracket is grown from q_k in the direction the volume asks for; exact to rounding. Where that
  search leaves the branch (the family passes q = rc onto the partner branch) the general rule
  below is used;
* other methods (and the fallback): ``solve(scene, start=eq_k, analyse=False)`` and, among its
  solutions, the one nearest eq_k in the continuation distance of :mod:`femcapsule.follow`
  (accepted within ``max_jump``).

:meth:`RowModel.derivatives` are central differences of these noise-free model runs with the
relative step ``STEP[method]``: 1e-6 for the exact fluid solution (rounding ~1e-16 / 1e-6; the
truncation error ~STEP^2 relative times the curvature stays below 1e-8 even near a fold, where
1e-4 was seen to err by 7e-5), 1e-4 for the Newton methods (their tolerance ~1e-11 / 1e-4).
:meth:`RowModel.hessians` are second central differences in the fitted parameters (relative
step ``STEP2``: 1e-4 for the exact solution, rounding ~1e-16 / 1e-8; 1e-3 otherwise). Failure: InfeasibleGeometry when the
family has no equilibrium at the asked parameters (e.g. beyond its fold).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import brentq

from .errors import InfeasibleGeometry, NotConverged, SceneError
from .result import Equilibrium
from .scene import Scene

__all__ = ["DEFAULT_STEP", "DEFAULT_STEP2", "OBSERVABLES", "PARAMETER_KEYS", "STEP", "STEP2", "RowModel", "observables"]

# the observables of a row, in the units of the JSON keys
OBSERVABLES = ("length_um", "internal_pressure_ratio", "tension_rim_mN_per_m", "contact_angle_deg",
               "fracture_energy_mJ_per_m2")
# parameter name -> Scene field (um^2, um^3, um, Pa, mN/m)
PARAMETER_KEYS = {"area": "area", "volume": "volume", "contact_diameter": "contact_diameter",
                  "suction": "suction", "shear_modulus": "shear_modulus"}
STEP = {"cmc": 1e-6}  # relative step of the central differences by method
DEFAULT_STEP = 1e-4
STEP2 = {"cmc": 1e-4}  # second differences: rounding / h^2
DEFAULT_STEP2 = 1e-3


def observables(eq: Equilibrium) -> np.ndarray:
    """(L um, Pc/Pp, tau_c mN/m, theta_c deg, w_f mJ/m^2) of ``eq``: the values of
    :meth:`Equilibrium.to_dict` under OBSERVABLES, without its other keys (a test checks they agree)."""
    p = eq.problem
    tension = p.tension_scale_mN_per_m
    return np.array([eq.length * p.pipette_radius_um, eq.internal_pressure_ratio, eq.rim_tension * tension,
                     math.degrees(eq.contact_angle), eq.fracture_energy * tension])


def _distance(a: Equilibrium, b: Equilibrium) -> float:
    """The continuation distance of femcapsule.follow: max(|dP_c| / (1 + |P_c|), |dL| / Rp)."""
    pa, pb = a.internal_pressure_ratio, b.internal_pressure_ratio
    return max(abs(pa - pb) / (1.0 + abs(pb)), abs(a.length - b.length))


class RowModel:
    """The fitted family at each row, re-solved near the row's own equilibrium (module docstring).

    ``base`` the fitted scene (A, V, mu of the fit), ``method``/``options`` the model's solver,
    ``rows`` a list of (contact diameter um, suction Pa, Equilibrium) of the analysed rows.
    ``solves`` counts the model runs. The fluid roots' Equilibria carry ``profile_points``
    profile samples (0: scalars only, all the observables need).
    """

    def __init__(self, base: Scene, method: str, options: dict, rows, *, max_jump: float = 0.1,
                 profile_points: int = 0):
        self.base, self.method, self.options = base, method, dict(options)
        self.rows = [(float(dc), float(pp), eq) for dc, pp, eq in rows]
        self.max_jump, self.profile_points = max_jump, profile_points
        self.solves = 0
        self._slope_sign = {}

    def __len__(self):
        return len(self.rows)

    def scene(self, k: int, params: dict) -> Scene:
        """Row k's scene with ``params`` (names of PARAMETER_KEYS) changed from the fit's."""
        dc, pp, _ = self.rows[k]
        values = {"contact_diameter": dc, "suction": pp}
        values.update({PARAMETER_KEYS[name]: float(v) for name, v in params.items()})
        return self.base.replace(**values)

    def equilibrium(self, k: int, params: dict) -> Equilibrium:
        """Row k's equilibrium on the fitted family at ``params`` (InfeasibleGeometry if none)."""
        try:
            scene = self.scene(k, params)
        except SceneError as exc:
            raise InfeasibleGeometry(f"no scene at {params}: {exc}") from None
        self.solves += 1
        reference = self.rows[k][2]
        if self.method == "cmc":
            eq = self._fluid_root(k, scene.problem(), reference)
            if eq is not None:
                return eq
        from .solve import solve

        try:
            solutions = solve(scene, method=self.method, start=reference, analyse=False, **self.options).solutions
        except NotConverged as exc:
            raise InfeasibleGeometry(f"row {k}: the solver did not converge: {exc}") from None
        best = min(solutions, key=lambda e: _distance(e, reference), default=None)
        if best is None or _distance(best, reference) > self.max_jump:
            raise InfeasibleGeometry(f"row {k}: no equilibrium of the fitted family at {params}")
        return best

    def fresh(self, k: int, params: dict) -> Equilibrium:
        """Row k's equilibrium at ``params`` by a fresh solve (no start: every equilibrium the
        method finds, the one nearest the row's own chosen): the reference the fast root is checked
        against."""
        from .solve import solve

        solutions = solve(self.scene(k, params), method=self.method, analyse=False, **self.options).solutions
        return min(solutions, key=lambda e: _distance(e, self.rows[k][2]))

    def value(self, k: int, params: dict) -> np.ndarray:
        """OBSERVABLES of row k at ``params``."""
        return observables(self.equilibrium(k, params))

    def length(self, k: int, params: dict) -> float:
        """The model's L (um) at row k and ``params``."""
        eq = self.equilibrium(k, params)
        return eq.length * eq.problem.pipette_radius_um

    def derivatives(self, k: int, point: dict, names) -> np.ndarray:
        """d OBSERVABLES / d ``names`` at row k (len(OBSERVABLES) x len(names)) at ``point`` (the
        fit's parameters: names of PARAMETER_KEYS; Dc and Pp default to the row's), by central
        differences of model runs with the relative step STEP (module docstring)."""
        step = STEP.get(self.method, DEFAULT_STEP)
        dc, pp, _ = self.rows[k]
        full = {"contact_diameter": dc, "suction": pp, **point}
        out = np.zeros((len(OBSERVABLES), len(names)))
        for j, name in enumerate(names):
            h = step * abs(full[name]) or step
            up, down = dict(point), dict(point)
            up[name], down[name] = full[name] + h, full[name] - h
            out[:, j] = (self.value(k, up) - self.value(k, down)) / (2.0 * h)
        return out

    def hessians(self, k: int, point: dict, names) -> np.ndarray:
        """d^2 OBSERVABLES / d names^2 at row k (len(OBSERVABLES) x p x p) by central differences
        of model runs with the relative step STEP2[method] (default DEFAULT_STEP2): the
        second-order term of the propagation (:mod:`femcapsule.uncertainty`)."""
        step = STEP2.get(self.method, DEFAULT_STEP2)
        h = [step * abs(point[n]) or step for n in names]
        cache = {}

        def f(*shift):
            if shift not in cache:
                moved = dict(point)
                for n, hn, sgn in zip(names, h, shift):
                    moved[n] = point[n] + sgn * hn
                cache[shift] = self.value(k, moved)
            return cache[shift]

        p = len(names)
        zero = (0,) * p
        out = np.zeros((len(OBSERVABLES), p, p))
        for i in range(p):
            e = [0] * p
            e[i] = 1
            plus, minus = tuple(e), tuple(-x for x in e)
            out[:, i, i] = (f(*plus) - 2.0 * f(*zero) + f(*minus)) / h[i] ** 2
            for j in range(i):
                def corner(si, sj):
                    c = [0] * p
                    c[i], c[j] = si, sj
                    return f(*c)
                out[:, i, j] = out[:, j, i] = (corner(1, 1) - corner(1, -1) - corner(-1, 1) + corner(-1, -1)) / (
                    4.0 * h[i] * h[j])
        return out

    # ---- the exact fluid root next to the row's own --------------------------------------------
    def _fluid_root(self, k: int, problem, reference: Equilibrium):
        """The root of cmc's volume constraint on ``reference``'s branch next to its q, on the same
        monotone piece; None where the search leaves the branch (the caller falls back)."""
        from . import cmc

        branch = reference.info.get("branch")
        rc = problem.contact_radius
        q0 = 1.0 / reference.internal_pressure_ratio
        if branch is None or not 0.0 < q0 < rc:
            return None
        x_end = math.log(rc)

        def excess(x):  # V(q) - V on the branch, x = log q
            return float(cmc.volume_of(problem, math.exp(x), branch)) - problem.volume

        x0 = math.log(q0)
        if k not in self._slope_sign:  # dV/dx at the row's own equilibrium: which side of a fold it is on
            h = 1e-7 * max(1.0, abs(x0))
            ref = reference.problem
            slope = float(cmc.volume_of(ref, math.exp(x0 + h), branch) - cmc.volume_of(ref, math.exp(x0 - h), branch))
            self._slope_sign[k] = (1.0 if slope > 0 else -1.0, abs(slope) / (2 * h))
        sign, slope = self._slope_sign[k]
        f0 = excess(x0)
        if f0 == 0.0:
            return cmc.equilibrium_at(problem, q0, branch, self.profile_points)
        direction = -sign if f0 > 0 else sign
        # first step: a little beyond the Newton step of the row's own slope, then doubling
        h = max(1.5 * abs(f0) / slope, 1e-12) if slope > 0 else 1e-6
        x_prev, f_prev = x0, f0
        for _ in range(80):
            x_new = x0 + direction * h
            if x_new >= x_end:
                return None
            f_new = excess(x_new)
            if (f_new - f_prev) * direction * sign <= 0.0:  # V turned: a fold lies between, no root on this piece
                raise InfeasibleGeometry(f"row {k}: the fitted family folds before reaching V = {problem.volume:.6g}")
            if f_new * f0 <= 0.0:
                lo, hi = sorted((x_prev, x_new))
                x = brentq(excess, lo, hi, xtol=1e-15, rtol=4 * np.finfo(float).eps, maxiter=200)
                eq = cmc.equilibrium_at(problem, math.exp(x), branch, self.profile_points)
                if eq.cylinder_length < 0.0:
                    raise InfeasibleGeometry(f"row {k}: the capsule cannot seal (Lcyl < 0)")
                return eq
            x_prev, f_prev = x_new, f_new
            h *= 2.0
        return None
