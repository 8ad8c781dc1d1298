"""FE with bending (femcapsule/fe/bending*.py) against the independent collocation solver
(femcapsule/bending_bvp.py: solve_bvp, no code shared) on four scenes beyond the red cell of
tests/test_fe_bending.py (issue 16, "Verification": five scenes), and the observed convergence
orders of the FE on one of them.

Scenes (each solved once per module by both methods):

* strong bending: kappa = 1e-18 J at 50 dyn/cm^2, boundary layer lambda = 0.23 rc (0.14 Rp);
* weak bending: kappa = 2e-21 J, lambda = 3.2e-3 Rp;
* biconcave reference: the default cell with the biconcave stress-free shape, with shear, 2e-19 J;
* narrow neck: Dc = 0.2 Rp at 90 % of the fluid model's feasible volume range (the stability
  matrix's thin neck), 2e-19 J: the free region narrows to r ~ rc = 0.1 before the rim.

The FE runs at P3 with accuracy 1e-7 (its estimate; the default 1e-6 leaves w = (kappa/2) Dk^2 within
2e-6 only), bvp at tol 1e-8;
G = dE/dA_c of bvp is its Richardson-extrapolated difference of E (bending_bvp.release_rate_of).
"""

import math
from dataclasses import replace

import numpy as np
import pytest

from femcapsule import Scene, fe, solve
from femcapsule.fe import bending_solve as bs
from femcapsule.result import FREE

RP = Scene.default().pipette_radius           # um
SCENES = {
    "strong bending": dict(bending_modulus=1e-18, suction=5.0),
    "weak bending": dict(bending_modulus=2e-21),
    "biconcave reference": dict(bending_modulus=2e-19, reference="biconcave"),
    # the volume: studies._feasible_volume(scene, 0.9) at this contact (the stability matrix's thin neck)
    "narrow neck": dict(bending_modulus=2e-19, contact_diameter=0.2 * RP, volume=135.94513626260732),
}


def scene(name):
    return Scene.default().replace(**SCENES[name])


@pytest.fixture(scope="module", params=sorted(SCENES))
def pair(request):
    """(name, FE P3 equilibrium, bvp equilibrium) of one scene."""
    sc = scene(request.param)
    # accuracy 1e-7: at the default 1e-6 the FE's w = (kappa/2) Dk^2 is within 2e-6 only (weak bending)
    [a] = solve(sc.replace(solver={"order": 3}), "fe", analyse=False, accuracy=1e-7).solutions
    [b] = solve(sc, "bvp", analyse=False).solutions
    return request.param, a, b


QUANTITIES = {
    "P_c": lambda e: e.internal_pressure_ratio,
    "Delta k_m": lambda e: e.bending.curvature_jump,
    "tau_hat_c": lambda e: e.bending.outer_rim_tension,
    "bending energy": lambda e: e.bending.bending_energy,
    "w (contact curvature)": lambda e: e.fracture_energy_bending,
    # one definition (femcapsule.meridian.apparent_angle) applied to each method's own meridian
    "apparent angle": lambda e: e.bending.apparent_rim_angle,
    "Young-Dupre": lambda e: e.fracture_energy,
    "G = dE/dA_c": lambda e: e.release_rate,
    "L": lambda e: e.length,
    "free reach": lambda e: e.free_reach,
}


@pytest.mark.slow
def test_fe_agrees_with_collocation(pair):
    name, a, b = pair
    assert a.method == "fe" and b.method == "bvp"
    assert a.info["error_estimate"] <= 1e-7
    undefined = [w for w in a.info["warnings"] if w.startswith("apparent contact angle not defined")]
    assert a.info["warnings"] == undefined, a.info["warnings"]
    for q, get in QUANTITIES.items():
        x, y = get(a), get(b)
        assert x is not None and y is not None, (name, q)
        if q in ("apparent angle", "Young-Dupre") and math.isnan(y):
            # strong bending: 10 layer widths before the rim (the matching point) is too far from the
            # sphere for the continuation without bending to meet it; both methods must say so
            assert math.isnan(x) and undefined, (name, q, x)
            continue
        # relative to max(|y|, 1): P_c passes through 0 along a detachment. Observed at most 7e-8 (the
        # narrow neck's Young-Dupre value), 6e-8 (w, weak bending), else 5e-11 to 3e-8
        assert abs(x - y) <= 1e-6 * max(abs(y), 1.0), (name, q, x, y)
    # each method's G equals its own contact-curvature w (units: G in Pp Rp, w in Pp Rp / 2): observed
    # FE 6e-9 to 6e-8, bvp 1.5e-11 to 9e-11
    for e in (a, b):
        assert 2.0 * e.release_rate == pytest.approx(e.fracture_energy_bending, rel=1e-6), (name, e.method)


def test_the_scenes_are_what_they_claim(pair):
    """The layer width and the neck that make each scene a distinct test (from the bvp solution)."""
    name, _, b = pair
    lam, rc = b.bending.layer_width, b.problem.contact_radius
    if name == "strong bending":
        assert 0.15 < lam / rc < 0.3
    elif name == "weak bending":
        assert 1e-3 < lam < 1e-2
    elif name == "biconcave reference":
        assert b.problem.reference_kind == "biconcave" and b.problem.mu > 0
    else:
        assert rc == pytest.approx(0.1) and b.profile.select(FREE).r.min() < 0.11


@pytest.fixture(scope="module")
def strong():
    """(problem, equilibrium without bending, grading) of the strong-bending scene."""
    problem = scene("strong bending").problem()
    eq0 = fe.solve(replace(problem, kappa=0.0))[0]
    return problem, eq0, bs.grading_for(problem.kappa, min(eq0.rim_tension, eq0.internal_pressure_ratio + 1.0))


def fe_scalars(problem, eq0, beta, order, n):
    system, u = bs.reach_kappa(problem, eq0, order, n, beta, tol=1e-12, history=[])
    e = bs.build(system, u, {})
    return np.array([e.internal_pressure_ratio, e.bending.curvature_jump, e.bending.outer_rim_tension,
                     e.bending.bending_energy])


def test_observed_convergence_orders_on_strong_bending(strong):
    """P2 converges at O(h^4) and P3 at O(h^6) (the nodal rate h^(2k) of the cG(k) method) in P_c,
    Delta k_m, tau_hat_c and the bending energy; P2 against bvp, P3 by successive differences (its
    errors, 3e-8 to 1e-11, reach the collocation's)."""
    problem, eq0, beta = strong
    [ref] = solve(scene("strong bending"), "bvp", analyse=False).solutions
    exact = np.array([ref.internal_pressure_ratio, ref.bending.curvature_jump, ref.bending.outer_rim_tension,
                      ref.bending.bending_energy])
    p2 = np.array([fe_scalars(problem, eq0, beta, 2, n) for n in (64, 128, 256)])
    errors = np.abs(p2 - exact)
    orders = np.log2(errors[:-1] / errors[1:])
    # observed 3.99 to 4.00 (P_c: error 1.9e-6, 1.2e-7, 7.4e-9)
    assert np.all(np.abs(orders - 4.0) < 0.25), orders
    p3 = np.array([fe_scalars(problem, eq0, beta, 3, n) for n in (32, 64, 128)])
    d = np.abs(np.diff(p3, axis=0))
    orders = np.log2(d[0] / d[1])
    # observed 5.9 (P_c)
    assert np.all(np.abs(orders - 6.0) < 0.5), orders
    assert np.all(np.abs(p3[-1] - exact) <= 1e-8 * np.maximum(np.abs(exact), 1.0)), p3[-1] - exact
