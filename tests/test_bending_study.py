"""The bending study in docs/bending.md (examples/bending_detachment.py): its table against the
independent collocation solver, the identity w = G in every row, which equilibrium a row reports
where there are several, why points are missing, and the numbers the page quotes.

References: femcapsule.bending_bvp (solve_bvp, no code shared with the FE) re-solves rows of the
committed table, with the primary chosen by the same rule from its own equilibria's stability;
w = (kappa/2) (Delta k_m)^2 against G = dE/dA_c (E by quadrature, physics.md); the family of the
row with two equilibria by the FE at an intermediate contact and by continuing each equilibrium
without bending in kappa on its own.
"""

import csv
import math
import re
from pathlib import Path

import numpy as np
import pytest

from femcapsule import Scene, solve
from femcapsule.fe import bending_solve as bs

ROOT = Path(__file__).resolve().parent.parent
TABLE = ROOT / "docs" / "bending" / "bending_detachment.csv"
KAPPA_J = 2e-19


def rows():
    with TABLE.open() as f:
        return list(csv.DictReader(f))


def solved():
    return [r for r in rows() if r["status"] == "ok"]


def test_the_study_covers_the_issues_grid():
    table = rows()
    suctions = sorted({float(r["suction_Pa"]) for r in table})
    contacts = sorted({float(r["contact_diameter_um"]) for r in table})
    assert suctions[0] == pytest.approx(1.0) and suctions[-1] == pytest.approx(40.0)   # 10 and 400 dyn/cm^2
    assert contacts[0] == pytest.approx(1.5) and contacts[-1] == pytest.approx(3.5)
    assert len(table) == len(suctions) * len(contacts)
    assert all(r["reason"] for r in table if r["status"] != "ok")       # every missing point says why


def test_contact_curvature_energy_equals_the_release_rate_in_every_row():
    """w = G wherever G was computed (its difference in rc needs solves on either side of the point;
    the page says in how many rows they failed)."""
    computed = [r for r in solved() if r["energy_release_rate_mJ_per_m2"]]
    for r in computed:
        w, g = float(r["fracture_energy_bending_mJ_per_m2"]), float(r["energy_release_rate_mJ_per_m2"])
        assert g == pytest.approx(w, rel=1e-5), r
    text = (ROOT / "docs" / "bending.md").read_text(encoding="utf-8")
    assert f"G in {len(computed)} of {len(solved())} solved rows" in text


def others(r, key) -> list[float]:
    """The row's other equilibria's values of ``key`` (the ";"-separated other_... columns)."""
    return [float(v) for v in r[key].split(";") if v]


@pytest.mark.slow
@pytest.mark.parametrize("suction,contact", [(10.0, 2.5), (40.0, 1.5), (5.0, 1.5)])
def test_rows_agree_with_the_independent_collocation_solver(suction, contact):
    """Rows re-solved by bvp (the default scene's suction, the highest suction at the smallest contact,
    the largest difference w_YD - w): w, the Young-Dupre value and tau_c to 1e-5 (FE at its default
    accuracy 1e-6), and where the scene has several equilibria, bvp's primary by the same rule (stable,
    lowest energy: the stability analysis of bvp's equilibria) and the others' w and stability index.
    2 to 25 s each at low load (bvp's own solve; the analysis only where there are several)."""
    r = next(r for r in solved() if float(r["suction_Pa"]) == suction and float(r["contact_diameter_um"]) == contact)
    scene = Scene.default().replace(bending_modulus=KAPPA_J, suction=float(r["suction_Pa"]),
                                    contact_diameter=float(r["contact_diameter_um"]))
    several = int(r["equilibria"]) > 1
    # a generous time limit: under load the default 60 s once dropped the first family; collocation
    # at tol 1e-6 agrees with the rows to 6e-7 (well inside the 1e-5 asked) in a third to a tenth of
    # the time at 1e-8 (23 s instead of 80 s at 5 Pa)
    result = solve(scene, "bvp", analyse=several, time_limit=600.0, tol=1e-6)
    d = result.primary.to_dict()
    if several:
        assert result.primary_rule == r["primary_rule"] == "stable equilibrium of lowest energy"
        assert d["stability_index"] == int(r["stability_index"]) == 0
    for key in ("fracture_energy_bending_mJ_per_m2", "fracture_energy_young_dupre_mJ_per_m2", "tension_rim_mN_per_m",
                "internal_pressure_ratio"):
        assert d[key] == pytest.approx(float(r[key]), rel=1e-5), key
    rest = sorted((e.to_dict() for e in result.solutions[1:]), key=lambda o: o["fracture_energy_bending_mJ_per_m2"])
    assert len(rest) == int(r["equilibria"]) - 1
    for o, w, index in zip(rest, sorted(others(r, "other_fracture_energies_bending_mJ_per_m2")),
                           [int(v) for v in r["other_stability_indices"].split(";") if v]):
        assert o["fracture_energy_bending_mJ_per_m2"] == pytest.approx(w, rel=1e-5)
        assert o["stability_index"] == index and o["internal_pressure_ratio"] > d["internal_pressure_ratio"]


def test_the_row_with_two_equilibria_is_on_the_detachment_family():
    """At 400 dyn/cm^2 the row at Dc 1.5 um (stable) continues the rows at larger contacts: at Dc 1.6
    um, between the rows at 1.75 and 1.5 um, the FE's stable equilibrium has P_c between theirs, and
    the other (deep-neck) equilibrium P_c above the row's other one (it comes down as Dc falls)."""
    at = {float(r["contact_diameter_um"]): r for r in solved() if float(r["suction_Pa"]) == 40.0}
    lo, hi = float(at[1.75]["internal_pressure_ratio"]), float(at[1.5]["internal_pressure_ratio"])
    assert int(at[1.75]["equilibria"]) == 1 and int(at[1.5]["equilibria"]) == 2
    [deep] = others(at[1.5], "other_internal_pressure_ratios")
    assert lo < hi < deep
    text = " ".join((ROOT / "docs" / "bending.md").read_text(encoding="utf-8").split())
    assert f"({lo:.3f} at Dc 1.75 um, the last row with one equilibrium)" in text
    assert f"the deep-neck one's is above {deep:.3f}" in text
    [energy_other] = others(at[1.5], "other_energies_fJ")
    assert float(at[1.5]["energy_fJ"]) < energy_other            # the row's is the lower energy too
    result = solve(Scene.default().replace(bending_modulus=KAPPA_J, suction=40.0, contact_diameter=1.6))
    stable = [e for e in result.solutions if e.stability is not None and e.stability.stable]
    assert len(stable) == 1 and lo < stable[0].internal_pressure_ratio < hi
    assert all(e.internal_pressure_ratio > deep for e in result.solutions if e is not stable[0])


def test_equilibria_without_bending_are_continued_to_the_rows():
    """At Dc 1.5 um the two equilibria without bending (stable, index 1; P_c as the page quotes at 200
    dyn/cm^2), each continued in kappa on its own: at 400 dyn/cm^2 the stable one to the row and the
    other to the row's other equilibrium, at 200 dyn/cm^2 both to the row (the duplicate the table
    counts once), P_c to 1e-6."""
    text = " ".join((ROOT / "docs" / "bending.md").read_text(encoding="utf-8").split())
    at = {float(r["suction_Pa"]): r for r in solved() if float(r["contact_diameter_um"]) == 1.5}
    targets = {40.0: [float(at[40.0]["internal_pressure_ratio"])] + others(at[40.0], "other_internal_pressure_ratios"),
               20.0: [float(at[20.0]["internal_pressure_ratio"])] * 2}
    assert int(at[20.0]["equilibria"]) == 1
    assert (f"(P_c = {float(at[20.0]['internal_pressure_ratio']):.3f}, "
            f"w = {float(at[20.0]['fracture_energy_bending_mJ_per_m2']):.3f} mJ/m^2;") in text
    for suction, expected in targets.items():
        scene = Scene.default().replace(bending_modulus=KAPPA_J, suction=suction, contact_diameter=1.5)
        plain = sorted(solve(scene.replace(bending_modulus=0.0)).solutions, key=lambda e: e.stability.index)
        assert [e.stability.index for e in plain] == [0, 1]
        if suction == 20.0:
            assert all(f"P_c = {e.internal_pressure_ratio:.3f}" in text or f"and {e.internal_pressure_ratio:.3f}, index 1"
                       in text for e in plain)
        for eq0, pc in zip(plain, expected):
            [eq] = bs.solve(scene.problem(), initial=[eq0])
            assert eq.internal_pressure_ratio == pytest.approx(pc, rel=1e-6)


def test_the_page_states_why_points_are_missing():
    """Every missing point is InfeasibleGeometry; the page's counts of the two kinds (none even without
    bending: the wider search's message; bending takes P_c to -1: the kappa continuation's message)."""
    text = (ROOT / "docs" / "bending.md").read_text(encoding="utf-8")
    missing = [r for r in rows() if r["status"] != "ok"]
    assert {r["status"] for r in missing} == {"InfeasibleGeometry"}
    assert f"All {len(missing)} missing points are `InfeasibleGeometry`" in text
    plain = [r for r in missing if r["reason"].startswith("no sealed equilibrium on any family")]
    bent = [r for r in missing if "at bending modulus" in r["reason"]]
    assert len(plain) + len(bent) == len(missing)
    assert f"{len(plain)} points have no sealed equilibrium even without bending" in text
    assert f"{len(bent)} points have an equilibrium without bending, and bending takes its P_c below -1" in text
    # the points bending ends: the model without bending has an equilibrium there, P_c > -1 (the
    # page's values); the continuation in kappa takes it below -1 (the row's reason)
    flat = " ".join(text.split())
    found = {}
    for r in bent:
        scene = Scene.default().replace(suction=float(r["suction_Pa"]), contact_diameter=float(r["contact_diameter_um"]))
        found[(float(r["suction_Pa"]), float(r["contact_diameter_um"]))] = [
            e.internal_pressure_ratio for e in solve(scene, analyse=False).solutions]
    assert all(len(pcs) == 1 and -1.0 < pcs[0] < 0.0 for pcs in found.values())
    assert f"10 dyn/cm^2 at Dc 3.25 um: P_c = {found[(1.0, 3.25)][0]:.3f} without bending" in flat
    low = [pcs[0] for (suction, _), pcs in found.items() if suction == 2.5]
    assert f"from Dc 2.5 um down: P_c = {max(low):.2f} to {min(low):.2f} without bending" in flat
    no_angle = [r for r in solved() if not math.isfinite(float(r["relative_difference"]))]
    assert f"{len(no_angle)} points (25 dyn/cm^2, Dc 3.25 to 2.75 um) have an equilibrium and w, but no apparent angle" in text
    assert sorted(float(r["contact_diameter_um"]) for r in no_angle) == [2.75, 3.0, 3.25]


def test_the_page_quotes_the_table():
    text = (ROOT / "docs" / "bending.md").read_text(encoding="utf-8")
    ok = solved()
    angled = [r for r in ok if math.isfinite(float(r["relative_difference"]))]
    x = np.array([float(r["layer_over_rc"]) for r in angled])
    y = np.array([float(r["relative_difference"]) for r in angled])
    c = float(x @ y / (x @ x))
    quoted = float(re.search(r"\(w_YD - w\) / w = (-?[0-9.]+) lambda / rc", text).group(1))
    assert quoted == pytest.approx(c, abs=5e-4)
    worst = max(abs(v) for v in y)
    assert f"{100 * worst:.1f} %" in text
    assert f"{len(ok)} of {len(rows())}" in text and f"{len(ok) - len(angled)} without an apparent angle" in text
    assert all(r["primary_rule"] == "stable equilibrium of lowest energy" and r["stability_index"] == "0" for r in ok)
    assert "Every row's equilibrium is stable (index 0)" in text
    worst_400 = max(abs(float(r["relative_difference"])) for r in angled if float(r["suction_Pa"]) == 40.0)
    assert f"at 400 dyn/cm^2 it stays at or below {100 * worst_400:.1f} %" in text
    several = [r for r in ok if int(r["equilibria"]) > 1]
    assert [(float(r["suction_Pa"]), float(r["contact_diameter_um"])) for r in several] == [(40.0, 1.5)]
    [r] = several
    [w_other], [pc_other], [e_other] = (others(r, k) for k in ("other_fracture_energies_bending_mJ_per_m2",
                                                                 "other_internal_pressure_ratios", "other_energies_fJ"))
    assert (f"w = {float(r['fracture_energy_bending_mJ_per_m2']):.3f} mJ/m^2 (P_c = {float(r['internal_pressure_ratio']):.3f}, "
            f"index {r['stability_index']}, E = {float(r['energy_fJ']):.3f} fJ)") in " ".join(text.split())
    assert (f"w = {w_other:.3f} mJ/m^2 (P_c = {pc_other:.3f}, index {r['other_stability_indices']}, "
            f"E = {e_other:.3f} fJ)") in " ".join(text.split())


def test_two_starts_reaching_one_equilibrium_give_it_once_with_a_warning():
    """At 200 dyn/cm^2, Dc 1.5 um both equilibria without bending continue in kappa to P_c 2.48822
    (test above): the solver returns that equilibrium once, saying that a start's family was not
    followed to the target (not as two equilibria)."""
    scene = Scene.default().replace(bending_modulus=KAPPA_J, suction=20.0, contact_diameter=1.5)
    eqs = bs.solve(scene.problem())
    assert len(eqs) == 1
    assert eqs[0].internal_pressure_ratio == pytest.approx(2.48822, rel=1e-5)
    assert any("2 equilibria without bending were continued in kappa, 1 of them to an equilibrium already found"
               in w for w in eqs[0].info.warnings)
