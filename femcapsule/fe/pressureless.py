"""The pressure-less variant (P_c = 0, the volume free): paths from the fluid solution to it.

The pressure-less family exists only with enough shear (red cell: mu >~ 1.1): below, it loses its
seal or turns back (a fold in the volume) before the target mu, which is reported as
InfeasibleGeometry naming the end. Paths tried in turn (each can meet a fold of its own):

1. direct Newton with P_c = 0 at the target mu;
2. the volume-constrained solution continued to the target mu, then along the volume at that mu
   until P_c = 0 (:func:`along_volume`);
3. (mu, P_c) = (start_mu + t (mu - start_mu), (1 - t) P_c0) with the volume free all along.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..errors import InfeasibleGeometry, NotConverged
from ..geometry import HEMISPHERE_AREA, HEMISPHERE_VOLUME
from .continuation import follow, reach_mu
from .newton import newton
from .system import State, System


class VolumePoint(NamedTuple):
    """An equilibrium on the walk along the volume (dimensionless V, P_c)."""

    volume: float
    pc: float
    state: State


def _shear(scale: float, mu: float) -> str:
    """The shear modulus in mN/m, the dimensionless mu in brackets (``scale``: Pp Rp / 2 in mN/m)."""
    return f"shear modulus {mu * scale:.4g} mN/m (mu = {mu:.4g})"


def _raise_if_volume_fold(points, v_failed, mu, rp, system_scale) -> None:
    """The walk along V stalled: if the last three points show V turning back as a function of the
    cylinder length (V = V* + k (Lcyl - L*)^2, the vertex between the last point and the failed
    step), the family has a fold in V there with P_c > 0: report it as InfeasibleGeometry."""
    if len(points) < 3:
        return
    vs = np.array([p.volume for p in points[-3:]])
    ys = np.array([p.state.cylinder_length for p in points[-3:]])
    pcs = np.array([p.pc for p in points[-3:]])
    if np.any(np.diff(ys) == 0):
        return
    k2, k1, _ = np.polyfit(ys, vs, 2)
    if k2 == 0:
        return
    y_star = -k1 / (2 * k2)
    v_star = float(np.polyval([k2, k1, _], y_star))
    ahead = (y_star - ys[-1]) * (ys[-1] - ys[-2]) > 0        # the vertex lies ahead on the path
    between = (v_star - vs[-1]) * (v_failed - v_star) >= 0    # ... before the failed volume
    if ahead and between and pcs[-1] > 0:
        pc_star = float(np.polyval(np.polyfit(ys, pcs, 2), y_star))
        raise InfeasibleGeometry(
            f"no equilibrium: the pressure-less family from the fluid solution turns back before "
            f"{_shear(system_scale, mu)}: at this shear modulus the family has a fold in the volume (V* ~ "
            f"{v_star * rp**3:.4g} um^3, P_c/Pp ~ {pc_star:.3g} > 0, Lcyl ~ {y_star * rp:.3g} um), so Pc = 0 is "
            f"not reached (more shear is needed)")


def along_volume(system: System, state: State, *, tol, max_iterations, history, max_steps: int = 30):
    """From a volume-constrained equilibrium at the target mu, walk along the family in the
    volume V (P_c the multiplier, regular through a minimum of P_c) to P_c = 0 with secant steps
    V <- V - P_c / (dP_c/dV) (each limited to 5 % of V), then polish with P_c = 0 fixed.

    A sign change of dP_c/dV while P_c > 0 is a minimum of P_c along the family (the pressure-less
    family turns back before this mu: docs/model.md, the pressure-less bound needs enough shear):
    InfeasibleGeometry. The seal-loss check of the mu-continuation applies along V too."""
    mu = system.mu
    rp = system.problem.pipette_radius_um
    scale = system.problem.tension_scale_mN_per_m
    v0 = system.volume_target
    points = [VolumePoint(v0, state.pc, state)]
    dv = -0.01 * v0 if state.pc > 0 else 0.01 * v0
    slope_prev = None
    for _ in range(max_steps):
        v, pc, st = points[-1]
        if abs(pc) <= 1e-9:
            break
        if len(points) >= 2:
            (v_a, pc_a, _), (v_b, pc_b, _) = points[-2:]
            slope = (pc_b - pc_a) / (v_b - v_a)
            if slope_prev is not None and slope * slope_prev <= 0 and pc > 0:
                raise InfeasibleGeometry(
                    f"no equilibrium: the pressure-less family from the fluid solution turns back before "
                    f"{_shear(scale, mu)}: at this shear modulus, P_c along the family (volume varied) has a "
                    f"minimum P_c/Pp ~ {min(p.pc for p in points):.3g} > 0 near V = {v * rp**3:.4g} um^3, so Pc = 0 "
                    f"is not reached (more shear is needed)")
            slope_prev = slope
            dv = -pc / slope if slope != 0 else dv
        dv = float(np.clip(dv, -0.05 * v0, 0.05 * v0))
        guess = st
        if len(points) >= 2:   # secant predictor in V
            u_a, s_a = system.pack(points[-2].state)
            u_b, s_b = system.pack(st)
            f = dv / (v - points[-2].volume)
            guess = system.unpack(u_b + f * (u_b - u_a), s_b + f * (s_b - s_a), st)
        dv_first = dv
        for _attempt in range(4):
            system.volume_target = v + dv
            try:
                new, _, _ = newton(system, guess, tol=tol, max_iterations=max_iterations, history=history,
                                   stage=f"mu={mu:.6g}, V={(v + dv) * rp**3:.6g} um^3")
                break
            except NotConverged:
                dv *= 0.5
                guess = st
        else:
            _raise_if_volume_fold(points, v + dv_first, mu, rp, scale)
            raise NotConverged(f"FE: the walk along the volume to Pc = 0 stalled at {_shear(scale, mu)}, "
                               f"V = {v * rp**3:.4g} um^3 (Pc/Pp = {pc:.4g})", history=[h["residual"] for h in history])
        if new.cylinder_length < 0:
            raise InfeasibleGeometry(
                f"no equilibrium: the pressure-less family from the fluid solution loses its seal at "
                f"{_shear(scale, mu)} (the cylinder on the pipette wall shrinks to zero at P_c/Pp ~ {new.pc:.3g} > 0, "
                f"V = {(v + dv) * rp**3:.4g} um^3)")
        points.append(VolumePoint(v + dv, new.pc, new))
    system.pc_fixed = 0.0
    return newton(system, points[-1].state, tol=tol, max_iterations=max_iterations, history=history,
                  stage=f"mu={mu:.6g}, pc=0")[:2]


def total_volume(system: System, state: State) -> float:
    """Enclosed volume of a state (cap + cylinder + free region - indent), same quadrature."""
    saved, system.pc_fixed = system.pc_fixed, state.pc
    ev = system.evaluate(state)
    system.pc_fixed = saved
    a_cap = state.a_cap if system.cap == "free" else HEMISPHERE_AREA
    v_cap = 0.0 if system.cap == "free" else HEMISPHERE_VOLUME
    return v_cap + ev["volume"] + 0.5 * (state.a_t - a_cap) - system.problem.indent_volume


def solve(system: System, start: State, start_mu: float, target_mu: float, *, tol, max_iterations, stage_iterations,
          history, direct: bool):
    """The pressure-less equilibrium (P_c = 0) at ``target_mu`` from ``start`` (an equilibrium at
    ``start_mu``), by the paths of the module docstring in turn. Returns (state, ev, None);
    raises the first InfeasibleGeometry met (a physical end of the family), else NotConverged."""
    pc0 = start.pc
    system.pc_fixed = 0.0
    try:
        state, ev, _ = newton(system, start, tol=tol, max_iterations=max_iterations, history=history,
                              stage=f"mu={target_mu:.6g}, pc=0")
        if state.cylinder_length >= 0:
            return state, ev, None
        # an unsealed equilibrium (another family): follow the start's family instead
    except NotConverged:
        pass
    errors = []
    # path 2: the start's family, volume-constrained up to the target mu, then along the volume
    # at that mu until P_c = 0 (or the family turns back before: a minimum of P_c > 0)
    try:
        system.pc_fixed = None
        system.volume_target = total_volume(system, start)
        state, ev, _ = reach_mu(system, start, start_mu, target_mu, tol=tol, max_iterations=max_iterations,
                                stage_iterations=stage_iterations, history=history, direct=direct)
        return along_volume(system, state, tol=tol, max_iterations=stage_iterations, history=history) + (None,)
    except (NotConverged, InfeasibleGeometry) as exc:
        errors.append(exc)
    # path 3: the start at its own P_c with the volume free, then (mu, P_c) together
    try:
        system.mu, system.pc_fixed = start_mu, pc0
        state, _, _ = newton(system, start, tol=tol, max_iterations=max_iterations, history=history,
                             stage=f"mu={start_mu:.6g}, pc={pc0:.6g}")

        def set_point(sys_, t):
            sys_.mu, sys_.pc_fixed = start_mu + t * (target_mu - start_mu), (1.0 - t) * pc0

        return follow(system, state, set_point, tol=tol, max_iterations=stage_iterations, history=history,
                      describe=lambda t: f"mu={start_mu + t * (target_mu - start_mu):.6g}, "
                                         f"pc={(1 - t) * pc0:.6g}") + (None,)
    except (NotConverged, InfeasibleGeometry) as exc:
        errors.append(exc)
    infeasible = [e for e in errors if isinstance(e, InfeasibleGeometry)]
    if infeasible:
        raise infeasible[0]
    raise NotConverged("no pressure-less equilibrium reached (both continuation paths failed): "
                       + "; ".join(str(e) for e in errors), history=[h["residual"] for h in history])
