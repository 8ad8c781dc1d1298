"""Families with bending stiffness (femcapsule/fe/bending_paths.py) in maps and sequences, checked
against references they do not compute themselves:

* map points against the independent collocation solver with bending (bending_bvp: its own
  kappa = 0 start and kappa continuation, no FE code);
* the kappa map's end at the scene's kappa against a direct bending FE solve of that scene;
* kappa -> 0: the map's equilibria approach the model without bending like sqrt(kappa);
* a fold with bending (the paper's Fig. 1 cell): located on two meshes, named, and moved from the
  fold without bending by an amount that scales like sqrt(kappa);
* the detachment sequence with bending: every step equals a direct bending solve at its contact.
"""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from femcapsule import Scene, solve
from femcapsule.cli import main
from femcapsule.fe import bending_paths as bp
from femcapsule.fe import bending_solve as bs
from femcapsule.fe.bending import newton
from femcapsule.maps import compute
from femcapsule.parameters import parameter
from femcapsule.sequences import sequence

KAPPA_J = 2e-19
RED = Scene.default().replace(bending_modulus=KAPPA_J)
FIG1 = Scene.from_toml(Path(__file__).resolve().parent.parent / "examples" / "fig1_cell.toml")
FIG1_FOLD_DC_UM = 4.2164964          # without bending (tests/test_family_ends.py: shooting, 1e-10)


def relative(a, b):
    return abs(a - b) / max(abs(b), 1e-12)


@pytest.fixture(scope="module")
def kappa_map():
    return compute(RED, "capsule.bending_modulus", 0.0, KAPPA_J, grid=3, verify=True)


def test_kappa_map_is_checked_by_bending_bvp(kappa_map):
    """Every point with bending of the kappa map agrees with bending_bvp (P_c, L, theta_c, tau_c,
    relative) to 1e-6 (observed 5e-8); the kappa = 0 point (the model without bending) with shooting."""
    fam, = kappa_map.families
    bent = [p for p in fam.points if p.value > 0]
    assert [p.value for p in bent] == pytest.approx([KAPPA_J / 2, KAPPA_J], rel=1e-9, abs=0)
    assert all(p.check_method == "bending_bvp" and p.check <= 1e-6 for p in bent), [p.check for p in bent]
    zero = next(p for p in fam.points if p.value == 0.0)
    assert zero.equilibrium.bending is None and zero.check is not None and zero.check <= 1e-6


def test_kappa_map_end_is_the_direct_bending_solve(kappa_map):
    """The family's equilibrium at the scene's kappa, reached by arclength in kappa from kappa/2,
    equals the FE bending solve of the scene (continued in kappa from 0 by fe.bending_solve) to 1e-6."""
    top = next(p.equilibrium for p in kappa_map.families[0].points
               if p.value == pytest.approx(KAPPA_J, rel=1e-9, abs=0))
    direct = solve(RED, method="fe", analyse=False).primary
    for a, b in ((top.internal_pressure_ratio, direct.internal_pressure_ratio), (top.length, direct.length),
                 (top.bending.curvature_jump, direct.bending.curvature_jump), (top.rim_tension, direct.rim_tension)):
        assert relative(a, b) <= 1e-6


def test_kappa_map_approaches_the_model_without_bending_like_sqrt_kappa(kappa_map):
    """kappa -> 0: P_c(kappa) - P_c(0) ~ c sqrt(kappa) (the boundary layers' width): between kappa/2 and
    kappa the difference grows by sqrt(2) (observed 1.413); the family is followed down to 1e-3 of the
    range's top and its continuation curve there is within 5 % of c sqrt(kappa) of P_c(0)."""
    fam = kappa_map.families[0]
    pc = {p.value: p.equilibrium.internal_pressure_ratio for p in fam.points}
    d_half, d_full = abs(pc[KAPPA_J / 2] - pc[0.0]), abs(pc[KAPPA_J] - pc[0.0])
    assert d_full / d_half == pytest.approx(math.sqrt(2.0), rel=0.02)
    low = min(fam.curve, key=lambda c: c[0])
    assert low[0] == pytest.approx(bp.KAPPA_FLOOR_FRACTION * KAPPA_J, rel=1e-9, abs=0)
    c = d_full / math.sqrt(KAPPA_J)
    assert abs(low[1] - pc[0.0]) == pytest.approx(c * math.sqrt(low[0]), rel=0.05)
    floor = [e for e in fam.events if e["kind"] == "range_end" and e["value"] < KAPPA_J / 2]
    assert floor and "kappa = 0 is the model without bending" in floor[0]["message"]


@pytest.mark.slow
def test_contact_map_with_bending_is_checked_by_bending_bvp():
    """A map in the contact diameter with bending: one family over 3.5 to 3.0 um, each grid point
    within 1e-6 of bending_bvp (observed 4e-7)."""
    fmap = compute(RED, "contact.diameter", 3.5, 3.0, grid=2, verify=True)
    points = [p for f in fmap.families for p in f.points if p.kind == "grid"]
    assert len(fmap.families) == 1 and len(points) == 2
    assert all(p.equilibrium.bending is not None for p in points)
    assert all(p.check_method == "bending_bvp" and p.check <= 1e-6 for p in points), [p.check for p in points]


def fig1_fold(kappa, elements=bp.ELEMENTS):
    scene = FIG1.replace(bending_modulus=kappa, contact_diameter=4.4)
    eq = solve(scene, method="fe", analyse=False).primary
    fam = bp.follow(scene, parameter("contact.diameter"), eq, (3.5, 4.4), direction=-1.0, elements=elements)
    return fam


def test_fig1_fold_with_bending_is_located_and_moves_like_sqrt_kappa():
    """The Fig. 1 cell's fold (4.2164964 um without bending) with kappa = 2e-21 and 2e-20 J: a located
    "fold" (the tangent's Dc component changes sign), the family then loses its seal on the way back
    (cannot_seal, as without bending); the same fold on 64 and 128 elements to 1e-6 relative (observed
    4.7e-7: the 64-element fold the map reports is that close to the converged one); its shift grows
    like sqrt(kappa) (ratio sqrt(10) = 3.16 within 15 %, observed 2.93: the O(kappa) correction)."""
    shifts = []
    for kappa in (2e-21, 2e-20):
        fam = fig1_fold(kappa)
        kinds = [e.kind for e in fam.events]
        assert kinds[0] == "fold" and fam.ends[-1].kind == "cannot_seal", kinds
        fold = fam.events[0].point.lam
        assert fold > FIG1_FOLD_DC_UM
        assert round(fold, 4) == {2e-21: 4.2262, 2e-20: 4.2449}[kappa]         # the README's values
        shifts.append(fold - FIG1_FOLD_DC_UM)
        if kappa == 2e-21:
            fine = fig1_fold(kappa, elements=128)
            assert fine.events[0].kind == "fold" and relative(fold, fine.events[0].point.lam) <= 1e-6
            # the map's refinement of the fold (bending_paths.refine_fold, 128 elements from the point
            # before it) lands on the same fold, and its error estimate is below 1e-6 relative
            value, error = bp.refine_fold(fam, fam.events[0])
            assert abs(value - fine.events[0].point.lam) <= 1e-8 and error <= 1e-6 * value
    assert shifts[1] / shifts[0] == pytest.approx(math.sqrt(10.0), rel=0.15)


def test_fig1_sequence_with_bending_names_the_fold():
    """The detachment sequence of the Fig. 1 cell with bending follows the bending family: the fold is
    an event in the words used without bending, the steps beyond it are ended, not failed."""
    scene = FIG1.replace(bending_modulus=2e-20)
    result = sequence(scene, list(np.linspace(4.4, 4.0, 5)))
    ends = [e for e in result.events if e["type"] == "end"]
    assert ends and ends[0]["kind"] == "fold" and "the family turns back" in ends[0]["message"]
    assert ends[0]["contact_diameter_um"] == pytest.approx(fig1_fold(2e-20).events[0].point.lam, abs=1e-9)
    assert [s.ok for s in result.steps] == [True, True, False, False, False]
    assert all(s.equilibrium.bending is not None for s in result.steps if s.ok)


def test_detachment_sequence_with_bending_is_the_direct_solves():
    """Dc 3.5 -> 1.5 um with kappa = 2e-19 J: every step is a bending equilibrium on one family, equal
    to a direct bending FE solve at its contact (from kappa = 0 there) to 1e-6 in P_c and tau_c."""
    contacts = [3.5, 3.0, 2.0, 1.5]
    result = sequence(RED, contacts)
    assert all(s.ok and s.family == 0 and s.equilibrium.bending is not None for s in result.steps)
    for step in result.steps[1:]:
        direct = solve(RED.replace(contact_diameter=step.contact_diameter), method="fe", analyse=False).primary
        assert relative(step.equilibrium.internal_pressure_ratio, direct.internal_pressure_ratio) <= 1e-6
        assert relative(step.equilibrium.rim_tension, direct.rim_tension) <= 1e-6
        assert "pseudo-arclength" in step.equilibrium.info.path
    # the rim layer thickens as the contact shrinks (the tension falls): the family's mesh was re-graded
    # on the way, and the steps after it are those checked above
    fam = bp.follow(RED.replace(contact_diameter=3.5), parameter("contact.diameter"), result.steps[0].equilibrium,
                    (1.5, 3.5), direction=-1.0)
    assert fam.regrades >= 1 and fam.ends[-1].kind == "range_end"


def test_regrade_carries_a_solution_to_another_grading():
    """regrade + Newton on a mesh of another grading lands on that mesh's own discrete solution (the
    one reach_kappa finds there directly from kappa = 0): every unknown to 1e-8; and the two gradings'
    P_c agree to 1e-6 (the discretisation error, 128 P2 elements each)."""
    scene = RED.replace(contact_diameter=2.0)
    problem = scene.problem()
    eq0 = solve(scene.replace(bending_modulus=0.0), method="fe", analyse=False).primary
    beta = bs.grading_for(problem.kappa, min(eq0.rim_tension, eq0.internal_pressure_ratio + 1.0))
    system, u = bs.reach_kappa(problem, eq0, 2, 128, beta, tol=1e-10, history=[])
    beta2 = 1.0 - 2.0 * (1.0 - beta)
    other, direct = bs.reach_kappa(problem, eq0, 2, 128, beta2, tol=1e-10, history=[])
    moved, _, _ = newton(other, bp.regrade(system, u, other), tol=1e-10)
    assert np.max(np.abs(moved - direct)) <= 1e-8 * (1.0 + np.max(np.abs(direct)))
    assert relative(moved[-1], u[-1]) <= 1e-6


def test_map_command_with_bending_writes_csv_json_png(tmp_path, capsys):
    scene = tmp_path / "bent.toml"
    scene.write_text('[capsule]\narea = "135 um^2"\nvolume = "130 um^3"\nshear_modulus = "6e-3 mN/m"\n'
                     'bending_modulus = "2e-19 J"\n[pipette]\nradius = 2.5\nsuction = 10\n[sphere]\ndiameter = 6\n'
                     '[contact]\ndiameter = 3\n')
    out = tmp_path / "map"
    code = main(["map", str(scene), "--vary", "capsule.bending_modulus=0:2e-19 J:3", "--out", str(out), "--no-verify"])
    assert code == 0
    text = capsys.readouterr().out
    assert "map of bending modulus from 0 to 2e-19 J" in text
    doc = json.loads((out / "map.json").read_text())
    assert doc["parameter"] == "capsule.bending_modulus" and doc["unit"] == "J"
    points = doc["families"][0]["points"]
    assert [p["value"] for p in points] == pytest.approx([0.0, 1e-19, 2e-19], rel=1e-9, abs=0)
    assert points[-1]["fracture_energy_bending_mJ_per_m2"] > 0
    header = (out / "map.csv").read_text().splitlines()[0].split(",")
    assert header[:4] == ["family", "index", "bending_modulus_J", "kind"]
    assert (out / "map.png").stat().st_size > 10_000


def test_follow_with_bending_goes_back_and_forth_on_one_family():
    """A non-monotone contact path (follow.py's Follower, a solve per step predicted from the last):
    with bending every step is a bending equilibrium, and coming back to Dc = 3.0 um gives the
    start's equilibrium again (P_c to 1e-8); the middle step equals the bending family's point there
    (bending_paths.follow from the start, polished) to 1e-6."""
    result = sequence(RED, [3.0, 3.2, 3.0])
    assert all(s.ok and s.equilibrium.bending is not None for s in result.steps)
    first, middle, last = (s.equilibrium for s in result.steps)
    assert relative(last.internal_pressure_ratio, first.internal_pressure_ratio) <= 1e-8
    fam = bp.follow(RED, parameter("contact.diameter"), first, (3.0, 3.2), direction=1.0, targets=[3.2])
    on_family = bp.polish(fam.path, fam.outputs[0], release=False)
    assert relative(middle.internal_pressure_ratio, on_family.internal_pressure_ratio) <= 1e-6


@pytest.mark.parametrize("key, start, target", [("pipette.suction", 10.0, 6.0), ("capsule.shear_modulus", 6e-3, 3e-3),
                                                ("capsule.volume", 130.0, 128.0)])
def test_family_in_other_parameters_reaches_the_direct_solve(key, start, target):
    """The bending family of the default cell (Dc 3 um) followed in the suction, the shear modulus or
    the volume (dF/dlam by differences of the residual) to a target value: its point there, refined,
    equals the direct bending FE solve of that scene to 1e-6 (P_c, tau_c, curvature jump)."""
    param = parameter(key)
    eq = solve(RED, method="fe", analyse=False).primary
    fam = bp.follow(RED, param, eq, sorted((start, target)), direction=math.copysign(1.0, target - start),
                    targets=[target])
    assert fam.outputs and fam.outputs[0].lam == target
    got = bp.polish(fam.path, fam.outputs[0], release=False)
    direct = solve(RED.replace(**{param.field: target}), method="fe", analyse=False).primary
    for a, b in ((got.internal_pressure_ratio, direct.internal_pressure_ratio), (got.rim_tension, direct.rim_tension),
                 (got.bending.curvature_jump, direct.bending.curvature_jump)):
        assert relative(a, b) <= 1e-6
