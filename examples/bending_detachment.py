"""How far is the paper's Young-Dupre fracture energy from the bending model's? (issue 16's study)

The default red cell (A 135 um^2, V 130 um^3, mu 6e-3 mN/m, pipette radius 2.5 um, sphere 6 um)
with the bending modulus of a red cell, kappa = 2e-19 J, over the detachment sequence Dc = 3.5 to
1.5 um at suctions 10 to 400 dyn/cm^2. At each point the FE solver with bending (continued in
kappa from the model without bending) gives:

* w, the fracture energy of the bending model: the contact-curvature condition
  w = (kappa/2) (Delta k_m)^2, equal to the energy release rate G = dE/dA_c of its family (the
  table has both; the tests check w = G);
* w_YD = tau_hat_c (1 - cos theta_app), what the paper's analysis gives from the apparent contact
  angle (the free membrane outside the bending boundary layer, extrapolated to the sphere);
* the relative difference (w_YD - w) / w against sqrt(kappa tau_c) / (rc tau_c) = lambda / rc, the
  width of the boundary layer over the contact radius, and against tau_c.

Where a scene has several equilibria the row is solve()'s primary, the stable one of lowest energy
(at 400 dyn/cm^2, Dc 1.5 um: the detachment family's; the other, deep-neck one has index 1), and
the row counts and lists the others. Points without a sealed equilibrium are listed with the
solver's reason. Writes
OUT/bending_detachment.csv and OUT/bending_detachment.png.

    python examples/bending_detachment.py --out docs/bending [--quick]
"""

from __future__ import annotations

import csv
import io
import math
import time

import numpy as np
from _common import UM, arguments, done, new_figure, progress, save_figure

from femcapsule import FemcapsuleError, Scene, solve
from femcapsule.outputs import atomic_write_text

KAPPA_J = 2e-19
CONTACTS = np.linspace(3.5, 1.5, 9)
SUCTIONS_DYN = (10.0, 25.0, 50.0, 100.0, 200.0, 400.0)   # dyn/cm^2 (1 dyn/cm^2 = 0.1 Pa)
COLUMNS = ("suction_Pa", "contact_diameter_um", "status", "tension_rim_mN_per_m", "layer_over_rc",
           "fracture_energy_bending_mJ_per_m2", "energy_release_rate_mJ_per_m2",
           "fracture_energy_young_dupre_mJ_per_m2", "relative_difference", "apparent_contact_angle_deg",
           "reason", "equilibria", "stable", "stability_index", "primary_rule",
           "other_fracture_energies_bending_mJ_per_m2", "other_stability_indices", "internal_pressure_ratio",
           "energy_fJ", "other_internal_pressure_ratios", "other_energies_fJ")


def distinct(solutions) -> list:
    """``solutions`` with one copy of each equilibrium: two whose P_c and free area agree to 1e-6
    are one equilibrium reached from two starts (at 200 dyn/cm^2, Dc 1.5 um, both equilibria of
    the model without bending are continued in kappa to the same one)."""
    kept = []
    for e in solutions:
        if all(abs(e.internal_pressure_ratio - k.internal_pressure_ratio) > 1e-6 * (1 + abs(k.internal_pressure_ratio))
               or abs(e.free_area - k.free_area) > 1e-6 * (1 + k.free_area) for k in kept):
            kept.append(e)
    return kept


def point(scene: Scene) -> dict:
    """One row of the table: the primary equilibrium's numbers, or the reason there is none.

    Where the scene has several equilibria the row is solve()'s primary: the stable one of lowest
    energy (the stability analysis of the model with bending; ``primary_rule`` says which rule
    chose it). ``equilibria`` counts the distinct ones (:func:`distinct`);
    the ``other_...`` columns list the others' w (mJ/m^2), index (negative eigenvalues of the
    constrained second variation), P_c = Pc/Pp and energy E (fJ), ";"-separated."""
    row = {"suction_Pa": scene.suction, "contact_diameter_um": scene.contact_diameter}
    try:
        result = solve(scene)
    except FemcapsuleError as exc:
        return dict(row, status=type(exc).__name__, reason=str(exc).splitlines()[0])
    eq = result.primary
    d = eq.to_dict()
    others = [e.to_dict() for e in distinct(result.solutions)[1:]]
    row.update(equilibria=1 + len(others), stable=d["stable"], stability_index=d["stability_index"], primary_rule=result.primary_rule,
               other_fracture_energies_bending_mJ_per_m2=";".join(
                   repr(o["fracture_energy_bending_mJ_per_m2"]) for o in others),
               other_stability_indices=";".join(str(o["stability_index"]) for o in others),
               internal_pressure_ratio=d["internal_pressure_ratio"], energy_fJ=d["energy_fJ"],
               other_internal_pressure_ratios=";".join(repr(o["internal_pressure_ratio"]) for o in others),
               other_energies_fJ=";".join(repr(o["energy_fJ"]) for o in others))
    w, w_yd = d["fracture_energy_bending_mJ_per_m2"], d["fracture_energy_young_dupre_mJ_per_m2"]
    rc = 0.5 * scene.contact_diameter
    return dict(row, status="ok", tension_rim_mN_per_m=d["tension_rim_mN_per_m"],
                layer_over_rc=d["boundary_layer_width_um"] / rc, fracture_energy_bending_mJ_per_m2=w,
                energy_release_rate_mJ_per_m2=d["energy_release_rate_mJ_per_m2"],
                fracture_energy_young_dupre_mJ_per_m2=w_yd,
                relative_difference=(w_yd - w) / w if w_yd is not None else None,
                apparent_contact_angle_deg=d["apparent_contact_angle_deg"], reason="")


def table_text(rows) -> str:
    out = io.StringIO()
    writer = csv.DictWriter(out, COLUMNS, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: ("" if row.get(k) is None else row.get(k, "")) for k in COLUMNS})
    return out.getvalue()


def plot(rows, path):
    fig = new_figure((9.0, 3.8))
    left, right = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    colours = {p: c for p, c in zip(sorted({r["suction_Pa"] for r in rows}),
                                    ("C0", "C1", "C2", "C3", "C4", "C5", "C6"))}
    for pp, colour in colours.items():
        ok = [r for r in rows if r["suction_Pa"] == pp and r["status"] == "ok" and r["relative_difference"] is not None]
        if not ok:
            continue
        x = np.array([r["layer_over_rc"] for r in ok])
        tau = np.array([r["tension_rim_mN_per_m"] for r in ok])
        y = 100 * np.array([r["relative_difference"] for r in ok])
        label = f"{10 * pp:g} dyn/cm$^2$"
        left.plot(x, y, "o-", color=colour, ms=3, label=label)
        right.plot(tau, y, "o-", color=colour, ms=3, label=label)
    left.set_xlabel(r"$\lambda / r_c = \sqrt{\kappa \tau_c} / (r_c \tau_c)$")
    right.set_xlabel(r"rim tension $\hat\tau_c$ (mN/m)")
    right.set_xscale("log")
    for ax in (left, right):
        ax.set_ylabel(r"$(w_{YD} - w) / w$  (%)")
        ax.axhline(0.0, color="0.6", lw=0.6)
    left.legend(fontsize=7, title="suction", title_fontsize=7)
    fig.suptitle(f"Young-Dupre against the bending model, red cell, kappa = {KAPPA_J:g} J, Dc 3.5 to 1.5 {UM}",
                 fontsize=9)
    fig.tight_layout()
    save_figure(fig, path)


def main():
    args = arguments(__doc__.splitlines()[0])
    base = Scene.default().replace(bending_modulus=KAPPA_J)
    contacts = CONTACTS[::4] if args.quick else CONTACTS
    suctions = SUCTIONS_DYN[2:4] if args.quick else SUCTIONS_DYN
    grid = [(0.1 * p, float(dc)) for p in suctions for dc in contacts]
    start = time.perf_counter()
    rows = [point(base.replace(suction=pp, contact_diameter=dc)) for pp, dc in progress(grid, "bending study", "point")]
    print(f"{len(rows)} points in {time.perf_counter() - start:.0f} s")
    atomic_write_text(args.out / "bending_detachment.csv", table_text(rows))
    plot(rows, args.out / "bending_detachment.png")
    ok = [r for r in rows if r["status"] == "ok"]
    if ok:
        finite = lambda r: r["relative_difference"] is not None and math.isfinite(r["relative_difference"])
        worst = max((r for r in ok if finite(r)), key=lambda r: abs(r["relative_difference"]))
        # the apparent angle is undefined where the outer meridian, continued without bending,
        # misses the sphere (NaN): those points are listed, not fitted
        angled = [r for r in ok if r["relative_difference"] is not None and math.isfinite(r["relative_difference"])]
        x = np.array([r["layer_over_rc"] for r in angled])
        y = np.array([r["relative_difference"] for r in angled])
        c = float(x @ y / (x @ x))   # (w_YD - w) / w ~ c lambda / rc: least squares through the origin
        print(f"{len(ok)} of {len(rows)} points solved, {len(ok) - len(angled)} without an apparent angle; largest |w_YD - w| / w = "
              f"{abs(worst['relative_difference']):.3g} at {10 * worst['suction_Pa']:g} dyn/cm^2, "
              f"Dc = {worst['contact_diameter_um']:g} um; (w_YD - w) / w = {c:.3f} lambda / rc "
              f"(rms deviation {float(np.sqrt(np.mean((y - c * x) ** 2))):.2g})")
    for r in rows:
        if r["status"] == "ok" and not finite(r):
            print(f"no apparent angle at {10 * r['suction_Pa']:g} dyn/cm^2, Dc = {r['contact_diameter_um']:g} um")
        if r["status"] == "ok" and r["equilibria"] > 1:
            print(f"{r['equilibria']} equilibria at {10 * r['suction_Pa']:g} dyn/cm^2, Dc = {r['contact_diameter_um']:g} um: "
                  f"the row's (w = {r['fracture_energy_bending_mJ_per_m2']:.4g} mJ/m^2, index {r['stability_index']}) "
                  f"by the rule '{r['primary_rule']}'; the others' w {r['other_fracture_energies_bending_mJ_per_m2']}, "
                  f"index {r['other_stability_indices']}")
        if r["status"] != "ok":
            print(f"no equilibrium at {10 * r['suction_Pa']:g} dyn/cm^2, Dc = {r['contact_diameter_um']:g} um: "
                  f"{r['reason']}")
    done(args.out / "bending_detachment.png")


if __name__ == "__main__":
    main()
