"""What "verified" means: the checks every returned equilibrium must pass.

A solver people trust never returns a wrong number quietly. These checks restate the model's
conservation laws and boundary conditions on what a solver *returned* (the Equilibrium's
scalars, its sampled profile and its serialised documents), without calling back into the
solver, so a bug in a solver cannot hide behind the same bug in its check. The shear law in
particular is written here from lambda_m and lambda_phi, independently of
:mod:`femcapsule.membrane` (which the solvers use).

Used by the fuzz tests and report (``tests/fuzz``), by the test suite and by anyone who wants to
check a result of their own::

    from femcapsule.checks import check_result
    problems = check_result(femcapsule.solve(scene))   # [] : verified

Each check returns a list of human-readable violations (empty: verified) instead of raising, so
one call reports everything that is wrong, not just the first thing.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .outputs import json_text
from .result import CAP, FREE, order_solutions


class Tolerance(NamedTuple):
    """Relative tolerances of one method's checks (dimensionless; scales in check_equilibrium).

    bookkeeping : area and volume sums, the profile's end points and rim values;
    nodes : the pointwise balances (axial force, shear law) at the solver's own nodes;
    samples : the axial force balance at every profile sample (between nodes for "fe").
    """

    bookkeeping: float
    nodes: float
    samples: float


TOLERANCES = {
    # closed form, exact to ~1e-13
    "cmc": Tolerance(1e-9, 1e-9, 1e-9),
    # Newton tolerance 1e-10 on the shooting residual, integrator rtol 1e-12
    "shooting": Tolerance(1e-8, 1e-8, 1e-8),
    # collocation residual tol 1e-8 (default): scalars accurate to about 10 tol
    "bvp": Tolerance(1e-7, 1e-7, 1e-7),
    # fe: the volume is the discrete constraint (exact to Newton tolerance) and the axial force is
    # conserved exactly at element vertices (the FE solver's docstring); between vertices the
    # profile carries the discretisation error (seen up to 5e-2 with 32 P2 elements next to a small
    # contact), so only gross errors are caught there
    "fe": Tolerance(1e-9, 1e-8, 1e-1),
}
DEFAULT_TOLERANCE = Tolerance(1e-7, 1e-7, 1e-7)  # a method not listed above
# with bending the free region's axial force is not conserved exactly at the FE vertices (tau comes from
# the tangential balance there): it carries the discretisation error, observed 2e-7 to 7e-7 at the
# default accuracy 1e-6 on the red cell; the cap's (conservation form) stays exact
BENDING_NODE_TOLERANCE = 1e-5


def non_finite_paths(document, path: str = "") -> list[str]:
    """Paths (``a.b[3]``) of NaN or infinite numbers anywhere in a nested dict/list/array.

    Walks dicts, lists, tuples and numpy arrays (float, complex and object dtype); for an array
    only the first non-finite element is named. Strings such as ``"nan"`` are not numbers and are
    not reported. Returns [] for a document free of NaN and infinity.
    """
    bad = []
    if isinstance(document, dict):
        for k, v in document.items():
            bad += non_finite_paths(v, f"{path}.{k}" if path else str(k))
    elif isinstance(document, (list, tuple)):
        for i, v in enumerate(document):
            bad += non_finite_paths(v, f"{path}[{i}]")
    elif isinstance(document, np.ndarray):
        if document.dtype.kind in "fc" and not np.all(np.isfinite(document)):
            bad.append(f"{path}[{int(np.flatnonzero(~np.isfinite(document))[0])}]")
        elif document.dtype.kind == "O":
            bad += non_finite_paths(list(document), path)
    elif isinstance(document, (float, np.floating)) and not isinstance(document, bool):
        if not math.isfinite(document):
            bad.append(path)
    return bad


def check_equilibrium(eq, tol: float, node_tol: float | None = None, sample_tol: float | None = None) -> list[str]:
    """Violated constraints of one Equilibrium (empty list: verified).

    ``tol`` is the relative tolerance of the bookkeeping identities; the pointwise balances hold
    to ``node_tol`` at the solver's nodes (for "fe": the element vertices, recognised when the
    free region has ``elements * order + 1`` samples) and to ``sample_tol`` at every sample
    (both default to ``tol``). See :data:`TOLERANCES` for each method's values.

    Checks (dimensionless, lengths / Rp, tensions / (Pp Rp / 2); each residual is compared with
    the tolerance times the scale in brackets):

    * area: cap_area + 2 pi Lcyl + free_area + contact_area = A [A]; the profile's material
      coordinate ends the cap at a_cap, starts the free region at a_t and ends it at a_rim [A];
    * volume: cap + pi Lcyl + free - indent = V [sum of the magnitudes of the terms];
    * Lcyl >= -tol A (else the capsule does not seal), P_c > -1 (else no equilibrium exists);
    * axial force balance: r tau_m sin(theta) = P_c r^2 + 1 at every free-region sample and
      tau_m sin(theta) = (P_c + 1) r at every cap sample [|P_c| r^2 + 1, |P_c + 1| (r + 1)]; with
      bending (``eq.bending`` set) tau_m sin(theta) - Q cos(theta) in place of tau_m sin(theta), Q the
      profile's transverse shear, and the free region's node tolerance at least
      :data:`BENDING_NODE_TOLERANCE` and 10 times the accuracy the solve asked for;
    * the free region starts on the wall (r = 1, theta = pi/2) and ends at r = rc with the
      reported rim angle [1] and rim tension [1 + |tau_rim|]; z at the rim is the sum of the
      reported lengths [1 + their magnitudes];
    * kinematics: lambda_m lambda_phi = 1 [1] everywhere, lambda_phi = r / r0(a) [lambda_phi]
      in the free region where r0 > 1e-3 (near the pole r0 -> 0 and the quotient is ill-posed);
    * shear law on the free region: tau_m - tau_phi = mu (lambda_m^2 - lambda_phi^2)
      [|tau_m| + mu (lambda_m^2 + lambda_phi^2)], to ``node_tol``; with bending plus the Helfrich
      stress kappa_bar (k_phi^2 - k_m^2) (k_phi = sin(theta) / r), and the rim tension is the
      isotropic tau_m - (kappa_bar / 2)(k_phi^2 - k_m^2) at the rim;
    * every number in ``to_dict()`` and ``profile_table()`` finite, ``json_text()`` succeeds
      (an exception there is reported as a violation, not raised).

    A free region with fewer than 2 samples is reported and ends the checks (nothing pointwise
    can be checked on it).
    """
    p = eq.problem
    bad = []

    def close(name, value, target, scale):
        value, target = float(value), float(target)
        if not (math.isfinite(value) and abs(value - target) <= tol * max(float(scale), 1e-300)):
            bad.append(f"{name}: {value!r} != {target!r} (tolerance {tol:g} x {float(scale):.3g})")

    try:
        doc = eq.to_dict()
        bad += [f"non-finite to_dict() value at {k}" for k in non_finite_paths(doc)]
        json_text(doc)
    except Exception as exc:  # a bug by definition: report it, keep checking the rest
        bad.append(f"to_dict()/json_text() raised {type(exc).__name__}: {exc}")
    try:
        bad += [f"non-finite profile_table() value at {k}" for k in non_finite_paths(eq.profile_table())]
    except Exception as exc:
        bad.append(f"profile_table() raised {type(exc).__name__}: {exc}")

    area = p.area
    lcyl = eq.cylinder_length
    close("area bookkeeping", eq.cap_area + 2 * math.pi * lcyl + eq.free_area + p.contact_area, area, area)
    vol_terms = (eq.cap_volume, math.pi * lcyl, eq.free_volume, p.indent_volume, p.volume)
    close("volume bookkeeping", eq.total_volume, p.volume, sum(abs(v) for v in vol_terms))
    if not lcyl >= -tol * area:
        bad.append(f"Lcyl = {lcyl!r} < 0: the capsule does not seal")
    pc = eq.internal_pressure_ratio
    if not pc > -1.0:
        bad.append(f"P_c = {pc!r} <= -1: no equilibrium exists there")

    prof = eq.profile
    free = prof.select(FREE)
    cap = prof.select(CAP)
    if free.a.size < 2:
        bad.append("profile has fewer than 2 free-region samples")
        return bad
    node_tol = tol if node_tol is None else node_tol
    sample_tol = tol if sample_tol is None else sample_tol
    # the solver's nodes among the samples: every order-th sample of an "fe" profile sampled at
    # its nodes (elements * order + 1 samples); otherwise every sample is a node
    elements, order = eq.info.get("elements"), eq.info.get("order")
    step = order if (isinstance(elements, int) and isinstance(order, int) and order > 0
                     and free.a.size == elements * order + 1) else 1

    bending = eq.bending is not None and free.q is not None and free.k_m is not None
    if eq.bending is not None and not bending:
        bad.append("an equilibrium with bending has no transverse shear or curvature in its profile")
    kappa = p.kappa if bending else 0.0

    def balance(name, residual, scale_, node_limit=None):
        ratio = np.abs(residual) / scale_
        node_limit = node_tol if node_limit is None else node_limit
        for where, limit, picked in (("nodes", node_limit, ratio[::step]), ("samples", sample_tol, ratio)):
            if not np.all(picked <= limit):
                i = int(np.nanargmax(np.where(np.isfinite(ratio), ratio, np.inf)))
                bad.append(f"axial force balance in the {name} violated at the {where}: relative residual "
                           f"{ratio[i]:.3g} > {limit:g} at sample {i} of {ratio.size}")
                return

    with np.errstate(all="ignore"):
        # the axial force of the membrane across a ring: tau_m t + Q n pulls, n = (sin, -cos)
        pull = free.tau_m * np.sin(free.theta) - (free.q * np.cos(free.theta) if bending else 0.0)
        axial = free.r * pull - (pc * free.r**2 + 1.0)
        accuracy = eq.info.get("accuracy")
        bending_limit = max(node_tol, BENDING_NODE_TOLERANCE, 10.0 * accuracy if isinstance(accuracy, float) else 0.0)
        balance("free region", axial, np.abs(pc) * free.r**2 + 1.0, bending_limit if bending else None)
        if cap.a.size:
            pull_cap = cap.tau_m * np.sin(cap.theta) - (cap.q * np.cos(cap.theta) if bending else 0.0)
            axial_cap = pull_cap - (pc + 1.0) * cap.r
            balance("cap", axial_cap, abs(pc + 1.0) * (cap.r + 1.0))
            close("a at the end of the cap", cap.a[-1], eq.cap_area, area)
        close("a where the free region leaves the wall", free.a[0], eq.wall_exit, area)
        close("a at the rim", free.a[-1], p.rim_area, area)
        close("r where the free region leaves the wall", free.r[0], 1.0, 1.0)
        close("theta where the free region leaves the wall", free.theta[0], math.pi / 2, 1.0)
        close("r at the rim", free.r[-1], p.contact_radius, 1.0)
        close("theta at the rim", free.theta[-1], eq.rim_angle, 1.0)
        k_phi = np.sin(free.theta) / free.r
        helfrich = kappa * (k_phi**2 - free.k_m**2) if bending else 0.0 * free.r
        close("tau_m at the rim", free.tau_m[-1] - 0.5 * helfrich[-1], eq.rim_tension, 1.0 + abs(eq.rim_tension))
        close("z at the rim", free.z[-1], eq.cap_length + lcyl + eq.free_length,
              1.0 + abs(eq.cap_length) + abs(lcyl) + abs(eq.free_length))
        if not np.all(np.abs(prof.lambda_m * prof.lambda_phi - 1.0) <= tol):
            bad.append("lambda_m lambda_phi != 1 (area incompressibility)")
        r0 = p.reference.radius(free.a)
        ok = r0 > 1e-3
        if np.any(ok) and not np.all(np.abs(free.lambda_phi[ok] - free.r[ok] / r0[ok]) <= tol * free.lambda_phi[ok]):
            bad.append("lambda_phi != r / r0(a) in the free region")
        # the neo-Hookean shear law, written out here (not taken from femcapsule.membrane)
        shear = free.tau_m - free.tau_phi - p.mu * (free.lambda_m**2 - free.lambda_phi**2) - helfrich
        shear_scale = np.abs(free.tau_m) + p.mu * (free.lambda_m**2 + free.lambda_phi**2) + np.abs(helfrich)
        if not np.all(np.abs(shear) <= node_tol * shear_scale):
            bad.append(f"shear law violated in the free region: max residual {np.max(np.abs(shear)):.3g}")
    return bad


def check_result(result) -> list[str]:
    """Violations of a whole Result (empty list: verified).

    * at least one equilibrium (an empty list must have been an InfeasibleGeometry instead);
    * every equilibrium passes :func:`check_equilibrium` with its method's
      :data:`TOLERANCES` (:data:`DEFAULT_TOLERANCE` for a method not listed), each violation
      prefixed with ``solution <i>:``;
    * the solutions are in the promised order: the primary first (the stable equilibrium of
      lowest energy when one is known to be stable, ``result.primary_rule``), the rest by free
      area (:func:`femcapsule.result.order_solutions`);
    * ``Result.to_dict()`` is free of NaN and infinity and ``json_text`` accepts it.
    """
    if not result.solutions:
        return ["solve() returned no equilibria instead of raising InfeasibleGeometry"]
    tols = TOLERANCES.get(result.method, DEFAULT_TOLERANCE)
    bad = []
    for i, eq in enumerate(result.solutions):
        bad += [f"solution {i}: {v}" for v in check_equilibrium(eq, *tols)]
    if [id(e) for e in order_solutions(result.solutions)] != [id(e) for e in result.solutions]:
        bad.append(f"solutions not in the promised order (primary by: {result.primary_rule}; then by free area)")
    try:
        doc = result.to_dict()
        bad += [f"non-finite Result.to_dict() value at {k}" for k in non_finite_paths(doc)]
        json_text(doc)
    except Exception as exc:
        bad.append(f"Result.to_dict()/json_text() raised {type(exc).__name__}: {exc}")
    return bad
