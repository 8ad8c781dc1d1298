"""The bending FE's former failures (issue 16; docs/bending.md, "Where there is no answer") and its
failure messages: thin boundary layers (mesh grading), a spurious P2 solution at low tension (retry
at the next order), the wider search with bending, and messages that say what was tried.

References: the kappa -> 0 asymptotics (P_c - P_c(0) ~ sqrt(kappa), physics.md), the energy identity
w = 2 G (G = dE/dA_c by differences of the energy, not the curvature), and two higher orders that
agree with each other where the lower one does not converge at its order.
"""

import math
import re
from dataclasses import replace

import numpy as np
import pytest

from femcapsule import Scene, fe, solve
from femcapsule.errors import InfeasibleGeometry, NotConverged
from femcapsule.fe import bending_solve as bs

THIN = (1e-22, 1e-23, 1e-24)        # J: boundary layers 7.1e-4, 2.2e-4, 7.1e-5 Rp on the red cell


@pytest.fixture(scope="module")
def red_cell_without_bending():
    problem = Scene.default().problem()
    return problem, fe.solve(problem)[0]


@pytest.mark.slow
def test_thin_boundary_layers_are_solved(red_cell_without_bending):
    """Down to lambda = 7e-5 Rp at P2 within the accuracy (before: rejected below ~3e-4 Rp, the
    grading clipped at 1 - beta = 0.02), with w = 2 G, and P_c - P_c(0) falling like sqrt(kappa)."""
    plain, eq0 = red_cell_without_bending
    found = []
    for kappa_j in THIN:
        problem = Scene.default().replace(bending_modulus=kappa_j).problem()
        [eq] = bs.solve(problem, initial=eq0)
        assert eq.info["order"] == 2 and eq.info["error_estimate"] <= 1e-6 and not eq.info["warnings"]
        # w = (kappa/2) Dk^2 doubles Dk's relative error (the estimate, up to 1e-6): observed 6e-7, 1.9e-6,
        # 3.5e-7 (the release rate's neighbours at a step of 0.02 lambda, else Newton misses them)
        assert 2.0 * eq.release_rate == pytest.approx(eq.fracture_energy_bending, rel=3e-6)
        found.append(eq)
    lam = [e.bending.layer_width for e in found]
    assert lam[1] == pytest.approx(2.2e-4, rel=0.05) and lam[2] < 1e-4
    dp = [e.internal_pressure_ratio - eq0.internal_pressure_ratio for e in found]
    slope = np.polyfit(np.log(THIN), np.log(np.abs(dp)), 1)[0]
    assert slope == pytest.approx(0.5, abs=0.03)                 # observed 0.50


def test_a_rejected_lower_order_is_retried_at_the_next(red_cell_without_bending):
    """The thinnest layer with the refinement capped at 256 elements: P2 is rejected by its estimate,
    P3 reaches the accuracy there; the result says so, and agrees with P2 on 1024 elements."""
    plain, eq0 = red_cell_without_bending
    problem = Scene.default().replace(bending_modulus=THIN[-1]).problem()
    [eq] = bs.solve(problem, initial=eq0, max_elements=256)
    assert eq.info["order"] == 3 and eq.info["error_estimate"] <= 1e-6
    [warning] = eq.info["warnings"]
    assert "solved at order 3" in warning and "at order 2: bending FE result rejected" in warning
    [p2] = bs.solve(problem, initial=eq0)
    assert eq.internal_pressure_ratio == pytest.approx(p2.internal_pressure_ratio, rel=1e-6)
    assert eq.bending.curvature_jump == pytest.approx(p2.bending.curvature_jump, rel=2e-6)


LOW_TENSION = dict(suction=2.5, contact_diameter=2.25, bending_modulus=2e-19)   # 25 dyn/cm^2, the study


@pytest.mark.slow
def test_low_tension_study_point_is_infeasible_not_rejected(monkeypatch):
    """The study's point rejected by its estimate (25 dyn/cm^2, Dc 2.25 um). From the layer start P2
    reaches discrete states whose P_c drifts with the mesh at O(h) (-0.65, -0.62, -0.61 on 64, 128,
    256 elements, the cap compressed to tau_m ~ -14; P4 from the same start finds another drifting
    one near -0.895): not solutions of the equations. P3 converges at its order to P_c = -1.13246 <
    -1, and P4 from its own start without bending to the same value: the tension in the pipette
    vanishes. The solve says that, and what it tried."""
    problem = Scene.default().replace(**LOW_TENSION).problem()
    plain = replace(problem, kappa=0.0)
    eq0 = fe.solve(plain)[0]
    beta = bs.grading_for(problem.kappa, min(eq0.rim_tension, eq0.internal_pressure_ratio + 1.0))

    def pc(order, n, start=eq0):
        # the discrete states beyond the model's end (P_c < -1), where the continuation now stops
        with monkeypatch.context() as m:
            m.setattr(bs.families, "TENSION_FLOOR", -math.inf)
            return bs.reach_kappa(problem, start, order, n, beta, tol=1e-10, history=[])[1][-1]

    p2 = np.array([pc(2, n) for n in (64, 128, 256)])
    assert math.log2(abs(p2[0] - p2[1]) / abs(p2[1] - p2[2])) < 1.5          # observed 0.88
    p3 = np.array([pc(3, n) for n in (64, 128, 256)])
    assert math.log2(abs(p3[0] - p3[1]) / abs(p3[1] - p3[2])) > 4.0          # observed 6.7
    p4 = pc(4, 128, fe.solve(plain, order=4)[0])
    assert p3[-1] == pytest.approx(p4, abs=1e-7) and p4 < -1.1             # observed -1.1324572 both
    with pytest.raises(InfeasibleGeometry, match="tension in the pipette vanishes") as err:
        bs.solve(problem, initial=eq0, max_elements=256)
    assert "at order 3; at order 2: bending FE result rejected" in str(err.value)


def test_wider_search_with_bending_says_the_tension_vanishes():
    """10 dyn/cm^2, Dc 3.25 um (the study): there is an equilibrium without bending (P_c = -0.979),
    and bending pushes it below P_c = -1. solve() used to search the scene *with* bending along the
    paths of the model without it and reported an unrelated NotConverged (path start); now it is the
    InfeasibleGeometry of the bending continuation, naming the search."""
    sc = Scene.default().replace(suction=1.0, contact_diameter=3.25)
    plain = solve(sc, "fe", analyse=False).primary
    assert plain.bending is None and -1.0 < plain.internal_pressure_ratio < -0.97
    with pytest.raises(InfeasibleGeometry, match="tension in the pipette vanishes") as err:
        solve(sc.replace(bending_modulus=2e-19), "fe", analyse=False)
    assert "wider search" in str(err.value)


def _failing_above(limit, real=bs.newton):
    """A Newton that fails whenever kappa_bar is above ``limit`` (to drive the continuation into
    its failure branches deterministically)."""
    def newton(system, u0, **kwargs):
        if system.kappa > limit:
            raise NotConverged(f"forced at kappa_bar = {system.kappa:.3g}")
        return real(system, u0, **kwargs)
    return newton


@pytest.mark.parametrize("limit,needle", [
    (0.0, "converged at none of kappa_bar = "),
    (0.3, "continuation in kappa stalled at kappa_bar = "),
], ids=["no start", "stalled"])
def test_failure_messages_say_what_was_tried(monkeypatch, red_cell_without_bending, limit, needle):
    plain, eq0 = red_cell_without_bending
    problem = Scene.default().replace(bending_modulus=2e-19).problem()
    monkeypatch.setattr(bs, "newton", _failing_above(limit * problem.kappa))
    with pytest.raises(NotConverged) as err:
        bs.solve(problem, initial=eq0)
    text = str(err.value)
    assert needle in text and "P3, 64 elements per region" in text and "at order 2:" in text
    assert "P2, 64 elements per region" in text and "forced at kappa_bar" in text
    if limit:
        # the start converged at kappa / 4^j <= 0.3 kappa; the steps towards kappa were cut to below 1.01
        assert "step factors 2 down to 1.00" in text


def test_release_rate_where_the_family_is_steep_in_the_contact():
    """25 dyn/cm^2, Dc 3.5 um (the study's row without G): P_c goes from 15.9 to 22.1 over rc +- 0.1 %,
    and the neighbours at 1e-4 rc are out of Newton's reach; the step is cut until they converge, and
    G = dE/dA_c (differences of the energy) equals w / 2 (the curvature jump)."""
    problem = Scene.default().replace(suction=2.5, contact_diameter=3.5, bending_modulus=2e-19).problem()
    [eq] = bs.solve(problem)
    assert not eq.info["warnings"], eq.info["warnings"]
    # observed 1.7e-7 (estimate 1.5e-7)
    assert 2.0 * eq.release_rate == pytest.approx(eq.fracture_energy_bending, rel=1e-6)


def test_continuation_in_kappa_stops_where_the_tension_vanishes():
    """25 dyn/cm^2, Dc 2.5 um, 1e-18 J: the continuation in kappa used to go on below P_c = -1 and
    stall at half the target (NotConverged); it now ends where the family leaves the model, as the
    continuation in mu does (InfeasibleGeometry, naming where). Below that kappa the family is sealed
    with P_c falling towards -1 as kappa grows."""
    sc = Scene.default().replace(suction=2.5, contact_diameter=2.5)
    with pytest.raises(InfeasibleGeometry, match="tension in the pipette vanishes") as err:
        solve(sc.replace(bending_modulus=1e-18), "fe", analyse=False)
    end = float(re.search(r"at bending modulus kappa_bar ~ ([0-9.e-]+)", str(err.value)).group(1))
    scale = sc.suction * (sc.pipette_radius * 1e-6) ** 3 / 2.0        # J per unit kappa_bar
    plain = solve(sc, "fe", analyse=False).primary.internal_pressure_ratio
    before = [solve(sc.replace(bending_modulus=f * end * scale), "fe", analyse=False).primary.internal_pressure_ratio
              for f in (0.125, 0.25)]
    assert plain > before[0] > before[1] > -1.0, (plain, before)
