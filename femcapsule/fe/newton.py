"""Newton's method on a :class:`~femcapsule.fe.system.System`: exact Jacobian, bordered solves,
residual backtracking, and the stopping rules that cope with the round-off floor of the
1/h-scaled rows."""

from __future__ import annotations

import math

import numpy as np

from ..errors import NotConverged
from .bordered import bordered_solve
from .system import State, System


def residual_norm(ev) -> float:
    """Max-norm of an evaluation's residual (field and scalar rows); inf if not finite."""
    r = max(np.abs(ev["field"]).max(), np.abs(ev["scalar"]).max() if ev["scalar"].size else 0.0)
    return float(r) if np.isfinite(r) else math.inf


def newton(system: System, state: State, *, tol: float, max_iterations: int, history: list, stage: str,
           backtracking: int = 8):
    """Newton's method with the exact Jacobian (bordered solves) and residual backtracking.

    Converged when the max-norm of the (1/h-scaled) residual is <= tol, or when the Newton step
    has reached round-off (|du| <= 1e-14 (1 + |u|)) with a residual <= 1e3 tol, or at the round-off
    floor: residual <= 1e3 tol, |du| <= 1e-9 (1 + |u|) and a full step gains less than a factor 2
    (a converging Newton step would gain orders of magnitude there; note "round-off floor"). A step is halved
    (up to ``backtracking`` times) until the residual decreases; the run is abandoned when 8
    steps gained less than a factor 2 (stagnation near a fold). Appends one dict
    per iteration to ``history``: stage, iteration, residual (before the step), step (max-norm of
    the correction), damping (step fraction taken). Raises NotConverged.
    """
    state = system.unpack(*system.pack(state), state)   # fixed P_c / hemisphere a_cap into the state
    ev = system.evaluate(state)
    res = residual_norm(ev)
    for it in range(max_iterations + 1):
        if res <= tol:
            history.append(dict(stage=stage, iteration=it, residual=res, step=0.0, damping=0.0))
            return state, ev, res
        if it == max_iterations or not np.isfinite(res):
            break
        try:
            du, ds = bordered_solve(ev)
        except (RuntimeError, np.linalg.LinAlgError, ValueError) as exc:
            history.append(dict(stage=stage, iteration=it, residual=res, step=math.nan, damping=0.0,
                                note=f"singular Jacobian: {exc}"))
            break
        u, sc = system.pack(state)
        step = float(max(np.abs(du).max(), np.abs(ds).max() if ds.size else 0.0))
        if not np.isfinite(step):
            history.append(dict(stage=stage, iteration=it, residual=res, step=step, damping=0.0))
            break
        scale = 1.0 + max(np.abs(u).max(), np.abs(sc).max() if sc.size else 0.0)
        if res <= 1e3 * tol and step <= 1e-9 * scale:
            # at the round-off floor (large tensions, many elements: the 1/h-scaled rows carry
            # cancellation errors ~ 1e-16 |terms| N): one full step, accepted if it does not
            # increase the residual -- no backtracking through noise
            trial = system.unpack(u - du, sc - ds, state)
            ev_trial = system.evaluate(trial)
            res_trial = residual_norm(ev_trial)
            if res_trial >= 0.5 * res:
                best = (trial, ev_trial, res_trial) if res_trial < res else (state, ev, res)
                history.append(dict(stage=stage, iteration=it, residual=res, step=step, damping=1.0,
                                    note="round-off floor"))
                history.append(dict(stage=stage, iteration=it + 1, residual=best[2], step=0.0, damping=0.0))
                return best
            history.append(dict(stage=stage, iteration=it, residual=res, step=step, damping=1.0))
            state, ev, res = trial, ev_trial, res_trial
            continue
        lam = 1.0
        for _ in range(backtracking + 1):
            trial = system.unpack(u - lam * du, sc - lam * ds, state)
            ev_trial = system.evaluate(trial)
            res_trial = residual_norm(ev_trial)
            if res_trial < res or step * lam <= 1e-14 * scale:
                break
            lam *= 0.5
        history.append(dict(stage=stage, iteration=it, residual=res, step=step, damping=lam))
        if not np.isfinite(res_trial):
            break
        state, ev, res = trial, ev_trial, res_trial
        recent = [h["residual"] for h in history[-8:] if h["stage"] == stage]
        if len(recent) == 8 and res > 0.5 * recent[0]:
            break  # stagnating (no factor 2 in 8 steps): near a fold or out of the basin; fail fast
        if step <= 1e-14 * scale and res <= 1e3 * tol:
            history.append(dict(stage=stage, iteration=it + 1, residual=res, step=0.0, damping=0.0))
            return state, ev, res
    shear = system.mu * system.problem.tension_scale_mN_per_m  # physical first, the stage in brackets
    raise NotConverged(
        f"FE Newton did not converge at shear modulus {shear:.4g} mN/m ({stage}): residual {res:.3g} > tol "
        f"{tol:.3g} after "
        f"{sum(1 for h in history if h['stage'] == stage)} iterations",
        history=[h["residual"] for h in history],
    )


# ---------------------------------------------------------------------------------------------
# initial guesses
# ---------------------------------------------------------------------------------------------
