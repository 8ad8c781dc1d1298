"""The bending study in docs/bending.md (examples/bending_detachment.py): its table against the
independent collocation solver, the identity w = G in every row, and the numbers the page quotes.

References: femcapsule.bending_bvp (solve_bvp, no code shared with the FE) re-solves rows of the
committed table; w = (kappa/2) (Delta k_m)^2 against G = dE/dA_c (E by quadrature, physics.md).
"""

import csv
import math
import re
from pathlib import Path

import numpy as np
import pytest

from femcapsule import Scene, solve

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
    assert f"G is missing in {len(solved()) - len(computed)} rows" in text


@pytest.mark.parametrize("suction,contact", [(10.0, 2.5), (40.0, 1.5), (5.0, 1.5)])
def test_rows_agree_with_the_independent_collocation_solver(suction, contact):
    """Rows re-solved by bvp (the default scene's suction, the highest suction at the smallest contact,
    the largest difference w_YD - w): w, the Young-Dupre value and tau_c to 1e-5 (FE at its default
    accuracy 1e-6)."""
    r = next(r for r in solved() if float(r["suction_Pa"]) == suction and float(r["contact_diameter_um"]) == contact)
    scene = Scene.default().replace(bending_modulus=KAPPA_J, suction=float(r["suction_Pa"]),
                                    contact_diameter=float(r["contact_diameter_um"]))
    # the row's equilibrium among bvp's (the scene can have two: at (40 Pa, 1.5 um) the second has
    # w = 0.314 mJ/m^2 in both methods, and which comes first depends on the ordering rule; a generous
    # time limit: under load the default 60 s once dropped the first family)
    found = [e.to_dict() for e in solve(scene, "bvp", analyse=False, time_limit=600.0).solutions]
    d = min(found, key=lambda e: abs(e["tension_rim_mN_per_m"] / float(r["tension_rim_mN_per_m"]) - 1.0))
    for key in ("fracture_energy_bending_mJ_per_m2", "fracture_energy_young_dupre_mJ_per_m2", "tension_rim_mN_per_m"):
        assert d[key] == pytest.approx(float(r[key]), rel=1e-5), key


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
