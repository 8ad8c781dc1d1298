"""Sequences and suction sweeps (femcapsule.sequences, femcapsule.follow); experiment CSVs are
tested in test_experiment.py, fits in test_fit.py.

References: the exact fluid solver's own root sets and feasible volume ranges (cmc) and fresh
solves without continuation.
"""

import json
import math
import warnings

import numpy as np
import pytest

from femcapsule import Scene, SceneError, cmc, sequences, solve
from femcapsule.outputs import json_text
from femcapsule.sequences import sequence, suction_sweep

RP = 2.5


def fluid(volume=130.0, **changes):
    """the paper's Fig. 5 / 6b cell as a fluid membrane (mu = 0, exact solver)."""
    return Scene.default().replace(shear_modulus=0.0, volume=volume, solver={"method": "auto"}, **changes)


# ---- sequences ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def fine_sequence():
    return sequence(fluid(), np.linspace(3.8, 1.0, 57))  # 0.05 um steps


def test_sequence_steps_are_equilibria_of_one_family(fine_sequence):
    seq = fine_sequence
    assert len(seq.steps) == 57  # every requested step is reported
    ok = [s for s in seq.steps if s.ok]
    assert len(ok) > 30
    # every ok step is an exact fluid equilibrium at its contact (one of cmc's roots, to 1e-12)
    for s in ok[::5]:
        roots = [e.internal_pressure_ratio for e in cmc.solve(fluid(contact_diameter=s.contact_diameter).problem())]
        assert min(abs(r - s.equilibrium.internal_pressure_ratio) for r in roots) < 1e-12 * (1 + max(roots))
    # no jumps: each change of P_c is comparable to its neighbours' (a switch to another family
    # is an isolated large difference; near a fold the sqrt growth keeps the ratio below ~2.5)
    pc = np.array([s.equilibrium.internal_pressure_ratio for s in ok])
    dp = np.abs(np.diff(pc))
    for k in range(1, len(dp) - 1):
        assert dp[k] <= 3.0 * max(dp[k - 1], dp[k + 1]) + 1e-12, (k, dp[k - 1: k + 2])
    # ok steps are contiguous: infeasible before the start, ended after the end
    status = [s.status.partition(":")[0] for s in seq.steps]
    first, last = status.index("ok"), len(status) - 1 - status[::-1].index("ok")
    assert set(status[:first]) <= {"infeasible"} and set(status[first:last + 1]) == {"ok"}
    assert set(status[last + 1:]) == {"ended"}
    # the first family member is the primary (smallest free area) equilibrium at its contact
    start = seq.steps[first]
    primary = solve(fluid(contact_diameter=start.contact_diameter)).primary
    assert start.equilibrium.internal_pressure_ratio == primary.internal_pressure_ratio


def test_sequence_is_independent_of_the_step_size(fine_sequence):
    coarse = sequence(fluid(), np.linspace(3.8, 1.0, 57)[::4])
    fine = {round(s.contact_diameter, 9): s for s in fine_sequence.steps}
    for s in coarse.steps:
        f = fine[round(s.contact_diameter, 9)]
        if s.ok and f.ok:
            assert abs(s.equilibrium.internal_pressure_ratio - f.equilibrium.internal_pressure_ratio) < 1e-10
        else:
            assert s.status.partition(":")[0] == f.status.partition(":")[0]


def test_sequence_reports_the_end_where_the_volume_leaves_the_feasible_range(fine_sequence):
    ends = [e for e in fine_sequence.events if e["type"] == "end"]
    assert len(ends) == 1
    end = ends[0]
    assert end["kind"] in ("fold", "cannot_seal")
    last_ok = [s for s in fine_sequence.steps if s.ok][-1]
    d_in, d_out = end["bracket"][0]["contact_diameter_um"], end["bracket"][1]["contact_diameter_um"]
    assert last_ok.contact_diameter >= d_in > d_out > last_ok.contact_diameter - 0.05 - 1e-12
    assert d_in - d_out < 1e-3 * 0.05 * 1.01  # located to the resolution (1e-3 of the step)
    # independent check: V = 130 um^3 is in the family's branch's feasible volume range just inside
    # the end and outside it just beyond (cmc.feasible_volume_ranges, grid + bounded minimisation)
    branch = last_ok.equilibrium.info["branch"]
    v = 130.0 / RP**3
    tol = 2e-7  # the ranges' own accuracy is ~1e-9 relative; a margin for the bracket width

    def inside(dc):
        ranges = {b: (lo, hi) for b, lo, hi in cmc.feasible_volume_ranges(fluid(contact_diameter=dc).problem())}
        lo, hi = ranges.get(branch, (math.inf, -math.inf))
        return lo - tol <= v <= hi + tol
    assert inside(d_in)
    assert not inside(d_out - 20 * (d_in - d_out))
    # and the step after the end is reported as ended with that reason
    k = fine_sequence.steps.index(last_ok) + 1
    assert fine_sequence.steps[k].status == "ended: " + end["message"]


def test_sequence_reports_branch_switch_where_the_rim_passes_the_neck(fine_sequence):
    switches = [e for e in fine_sequence.events if e["type"] == "branch_switch"]
    assert switches, "the V = 130 family goes from branch 0 (rim before the neck) to branch 1"
    ok = [s for s in fine_sequence.steps if s.ok]
    for s in ok:
        # branch 0: rim on the first descending part, theta_rim > pi/2; branch 1 past the neck (docs/model.md)
        b = s.equilibrium.info["branch"]
        assert (s.equilibrium.rim_angle > math.pi / 2) == (b == 0)


def test_sequence_json_document(fine_sequence):
    doc = json.loads(json_text(fine_sequence.to_dict()))
    assert {"steps", "events"} <= set(doc)
    step = next(s for s in doc["steps"] if s["status"] == "ok")
    assert {"contact_diameter_um", "suction_Pa", "status", "internal_pressure_ratio", "length_um",
            "tension_rim_mN_per_m", "contact_angle_deg", "warnings"} <= set(step)
    bad = next(s for s in doc["steps"] if s["status"] != "ok")
    assert bad["reason"] and "length_um" not in bad
    table = fine_sequence.summary_table()
    assert "fold" in table or "cannot seal" in table


def test_sequence_restart_starts_new_families():
    seq = sequence(fluid(), np.linspace(3.6, 1.0, 14), after_end="restart")
    assert seq.steps[-1].status.startswith(("ended", "infeasible", "ok"))
    with pytest.raises(SceneError, match="contact_diameters"):
        sequence(fluid(), [3.0, 5.5])


def test_sequence_with_shear_follows_newton_from_the_previous_step():
    """Shear (FE, started from the previous step's equilibrium): the same equilibria as fresh solves."""
    scene = Scene.default()  # mu = 6e-3 mN/m
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        seq = sequence(scene, [3.0, 2.8, 2.6], method="fe")
        assert [s.status for s in seq.steps] == ["ok"] * 3
        for s in seq.steps[1:]:
            fresh = solve(scene.replace(contact_diameter=s.contact_diameter), method="fe").primary
            # both are Newton solutions to tol 1e-11 of the same discrete problem
            assert abs(s.equilibrium.internal_pressure_ratio - fresh.internal_pressure_ratio) < 1e-8
            assert abs(s.equilibrium.length - fresh.length) < 1e-8


# ---- suction sweeps ----------------------------------------------------------------------------
def test_suction_sweep_fluid_curve_is_the_uniform_tension(monkeypatch):
    scene = Scene.default()  # mu = 6e-3 mN/m defines P_bar
    mu = scene.shear_modulus
    suctions = [24.0, 2.4, 9.6]
    # the shear variants report an unavailable method without raising
    monkeypatch.setattr(sequences, "method_available", lambda m: m == "cmc")
    sweep = suction_sweep(scene, suctions)
    assert all(s.status.startswith("invalid: method") for s in sweep.variants["full"].steps)
    xs, ys = sweep.curve("fluid")
    pc = cmc.solve(scene.replace(shear_modulus=0.0).problem())[0].internal_pressure_ratio
    # fluid: tau = (P_c + 1) Pp Rp / 2 and P_bar = Pp Rp / mu, so tau / mu = (P_c + 1) P_bar / 2
    assert xs == pytest.approx([p * RP * 1e-3 / mu for p in suctions], rel=1e-14)
    assert ys == pytest.approx((pc + 1) * xs / 2, rel=1e-12)
    doc = json.loads(json_text(sweep.to_dict()))
    assert set(doc["variants"]) == {"full", "fluid", "pressureless"}
    with pytest.raises(SceneError, match="shear_modulus"):
        suction_sweep(fluid(), suctions)


def test_suction_sweep_full_tends_to_fluid_at_high_suction():
    """Berk & Evans (1991) Fig. 6: the full solution approaches the pressurized one as P_bar grows (FE)."""
    scene = Scene.default()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sweep = suction_sweep(scene, [96.0, 24.0], variants=("full", "fluid"), method="fe")
    full = sweep.variants["full"].steps
    fl = sweep.variants["fluid"].steps
    assert all(s.ok for s in full + fl)
    gap = [abs(f.equilibrium.internal_pressure_ratio - g.equilibrium.internal_pressure_ratio) for f, g in zip(full, fl)]
    assert gap[0] < gap[1]  # P_bar 40 closer than P_bar 10 (the shear term scales as 1 / P_bar)
    for s in full:  # each is the fresh FE solution at its suction
        fresh = solve(scene.replace(suction=s.suction), method="fe").primary
        assert abs(fresh.internal_pressure_ratio - s.equilibrium.internal_pressure_ratio) < 1e-8


def test_sequence_without_stability_has_the_same_steps_unanalysed():
    """``[solver] stability = false`` skips only the analysis: the same equilibria, bit for bit,
    and no energy or stability on them (with the default they have both)."""
    base = fluid()
    bare = base.replace(solver={"method": "auto", "stability": False})
    with_analysis, without = (sequence(s, [3.0, 2.5, 2.0]) for s in (base, bare))
    assert [s.ok for s in without.steps] == [s.ok for s in with_analysis.steps] == [True] * 3
    for a, b in zip(with_analysis.steps, without.steps):
        assert b.equilibrium.internal_pressure_ratio == a.equilibrium.internal_pressure_ratio
        assert a.equilibrium.stability is not None and a.equilibrium.energy is not None
        assert b.equilibrium.stability is None and b.equilibrium.energy is None
