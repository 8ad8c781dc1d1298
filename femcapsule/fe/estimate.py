"""The a posteriori error estimate of an FE solution and automatic refinement.

The scalars P_c, L, theta_c and the rim tension converge at O(h^(2k)) (cG(k) superconvergence at
the vertices), so the solution on half the elements gives a Richardson estimate of the error,
e ~ |Q_N - Q_N/2| / (2^(2k) - 1); above the requested accuracy the mesh is refined by powers of
two, predicted from that rate, up to a cap.
"""

from __future__ import annotations

import math

import numpy as np

from ..geometry import HEMISPHERE_AREA, TWO_PI
from ..errors import NotConverged
from ..result import Equilibrium
from .discretization import Discretization, discretization
from .forms import TAU, THETA
from .maps import CAP_MAP
from .newton import newton
from .postprocess import arc_and_height, build_equilibrium
from .starts import transfer
from .system import State, System

MAX_ELEMENTS = 4096     # default cap on the elements per region of the refinement
# a result whose error estimate exceeds both this multiple of the requested accuracy and
# UNUSABLE_ESTIMATE (relative) after refinement is not returned: it is not an answer
UNUSABLE_ACCURACY_FACTOR = 100.0
UNUSABLE_ESTIMATE = 1e-4
# the scalars the error estimate covers, and the floor of each relative error's scale (P_c can
# pass through 0 on a family; it is exactly 0 for the pressure-less variant)
ESTIMATED_QUANTITIES = {
    "internal_pressure_ratio": (lambda e: e.internal_pressure_ratio, 1e-3),
    "length": (lambda e: e.length, 1e-12),
    "contact_angle": (lambda e: e.contact_angle, 1e-12),
    "rim_tension": (lambda e: e.rim_tension, 1e-12),
}


def _quantities(eq: Equilibrium) -> dict:
    return {name: float(get(eq)) for name, (get, _) in ESTIMATED_QUANTITIES.items()}


def solution_quantities(system: System, state: State) -> dict:
    """The ESTIMATED_QUANTITIES of a solution without building its Profile (same arithmetic as
    :func:`build_equilibrium` followed by the Equilibrium properties; for the comparison meshes)."""
    prob, disc = system.problem, system.disc
    if system.cap == "free":
        _, z_c = arc_and_height(disc, CAP_MAP, state.fields["cap"], 0.0, state.a_cap)
        cap_length, a_cap = float(z_c[disc.last]), state.a_cap
    else:
        cap_length, a_cap = 1.0, HEMISPHERE_AREA
    f = state.fields["free"]
    _, z_f = arc_and_height(disc, system.free_map, f, state.a_t, prob.rim_area)
    free_area = float(prob.rim_area - state.a_t)
    lcyl = (prob.rim_area - free_area - float(a_cap)) / TWO_PI      # as Equilibrium.cylinder_length
    if -1e-12 * prob.area < lcyl < 0.0:
        lcyl = 0.0
    return {"internal_pressure_ratio": float(state.pc),
            "length": cap_length + lcyl + max(float(np.max(z_f)), float(z_f[disc.last])),
            "contact_angle": math.pi - abs(float(f[THETA, disc.last]) - prob.contact_half_angle),
            "rim_tension": float(f[TAU, disc.last])}


def richardson_estimate(fine: dict, coarse: dict, ratio: float, order: int) -> dict:
    """Relative error estimate of each quantity of the finer solution from two meshes.

    The scalars converge at O(h^(2k)) (k = ``order``), so Q_coarse - Q_fine ~ (ratio^(2k) - 1) e_fine
    with ``ratio`` = N_fine / N_coarse: e_fine ~ |Q_fine - Q_coarse| / (ratio^(2k) - 1), divided by
    max(|Q_fine|, floor) (floors in ESTIMATED_QUANTITIES).
    """
    denom = ratio ** (2 * order) - 1.0
    out = {}
    for name, (_, floor) in ESTIMATED_QUANTITIES.items():
        out[name] = abs(fine[name] - coarse[name]) / denom / max(abs(fine[name]), floor)
    return out


def resolve(system: System, state: State, disc: Discretization, *, tol, history, label):
    """Solve ``system``'s problem (same mu, P_c mode, maps) on ``disc`` from ``state``'s interpolant."""
    new = system.like(disc)
    guess = transfer(system, state, new)
    new_state, ev, _ = newton(new, guess, tol=tol, max_iterations=15, history=history, stage=label)
    return new, new_state, ev


def estimate_and_refine(system: System, state: State, ev, *, tol, accuracy, max_elements, history, half=None):
    """A posteriori error estimate of the solution (Richardson from the mesh with half the elements,
    or from the previous mesh when refining) and automatic refinement until it is <= ``accuracy``.

    ``half``: (system, state, residual) already solved on the half mesh (the coarse continuation's
    end, :func:`femcapsule.fe.continuation.reach_mu`), used as the comparison solution (polished by Newton first if its
    residual is above the estimate's tolerance) instead of re-solving from ``state``.

    Returns (system, state, ev, report, equilibrium) with report = {"error_estimate", "error_estimates",
    "refinements", "warnings"}. ``accuracy`` None: estimate only, no refinement.
    """
    order = system.disc.order
    warnings: list = []
    refinements = [system.disc.elements]
    # the comparison solution only has to be accurate to a fraction of the difference it measures,
    # |Q_N - Q_N/2| = (2^2k - 1) e: an algebraic error ~ accuracy moves the estimate by < accuracy / 15
    estimate_tol = max(tol, min(accuracy, 1e-6) if accuracy is not None else 1e-9)
    fine_eq = build_equilibrium(system, state, ev, {})
    fine_q = _quantities(fine_eq)
    estimates = None
    n = system.disc.elements
    if n >= 2 and n % 2 == 0:
        try:
            label = f"error estimate, {n // 2} elements"
            if half is not None and half[0].disc.elements * 2 == n and half[0].disc.order == order:
                half_system, half_state, half_res = half
                if half_res > estimate_tol:
                    half_state = newton(half_system, half_state, tol=estimate_tol, max_iterations=15,
                                        history=history, stage=label)[0]
            else:
                half_system, half_state, _ = resolve(system, state, discretization(order, n // 2), tol=estimate_tol,
                                                      history=history, label=label)
            coarse_q = solution_quantities(half_system, half_state)
            estimates = richardson_estimate(fine_q, coarse_q, 2.0, order)
        except NotConverged:
            estimates = None   # the coarse mesh is too coarse to solve: refine (below) to estimate
    while True:
        estimate = max(estimates.values()) if estimates is not None else math.inf
        if accuracy is None or estimate <= accuracy:
            break
        if 2 * n > max_elements:
            break
        # predicted number of elements for the target (error ~ N^-2k), a power-of-two multiple
        factor = 2
        if math.isfinite(estimate) and estimate > 0:
            need = (1.5 * estimate / accuracy) ** (1.0 / (2 * order))
            while factor < need and 2 * factor * n <= max_elements:
                factor *= 2
        try:
            new_system, new_state, new_ev = resolve(system, state, discretization(order, factor * n), tol=tol,
                                                     history=history, label=f"refinement, {factor * n} elements")
        except NotConverged:
            warnings.append(f"FE mesh refinement to {factor * n} elements failed to converge; the error estimate "
                            f"is of the {n}-element solution")
            break
        new_eq = build_equilibrium(new_system, new_state, new_ev, {})
        new_q = _quantities(new_eq)
        estimates = richardson_estimate(new_q, fine_q, float(factor), order)
        system, state, ev, fine_q, fine_eq, n = new_system, new_state, new_ev, new_q, new_eq, factor * n
        refinements.append(n)
    estimate = max(estimates.values()) if estimates is not None else math.inf
    if accuracy is not None and estimate > accuracy:
        if math.isfinite(estimate):
            warnings.append(f"FE discretisation error estimate {estimate:.2g} (relative, on P_c, L, theta_c, tau_c) "
                            f"exceeds the target accuracy {accuracy:.2g} at {n} elements per region (cap "
                            f"{max_elements}): the result is less accurate than requested")
        else:
            warnings.append(f"FE discretisation error could not be estimated at {n} elements per region "
                            f"(the comparison mesh did not converge); accuracy target {accuracy:.2g} not verified")
    report = {"error_estimate": float(estimate) if math.isfinite(estimate) else None,
              "error_estimates": estimates, "refinements": refinements, "warnings": warnings}
    return system, state, ev, report, fine_eq

