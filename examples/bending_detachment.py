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

Points without a sealed equilibrium are listed with the solver's reason. Writes
OUT/bending_detachment.csv and OUT/bending_detachment.png.

    python examples/bending_detachment.py --out docs/bending [--quick]
"""

from __future__ import annotations

import csv
import io
import math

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
           "reason")


def point(scene: Scene) -> dict:
    """One row of the table: the primary equilibrium's numbers, or the reason there is none."""
    row = {"suction_Pa": scene.suction, "contact_diameter_um": scene.contact_diameter}
    try:
        eq = solve(scene).primary
    except FemcapsuleError as exc:
        return dict(row, status=type(exc).__name__, reason=str(exc).splitlines()[0])
    d = eq.to_dict()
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
    rows = [point(base.replace(suction=pp, contact_diameter=dc)) for pp, dc in progress(grid, "bending study", "point")]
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
        if r["status"] != "ok":
            print(f"no equilibrium at {10 * r['suction_Pa']:g} dyn/cm^2, Dc = {r['contact_diameter_um']:g} um: "
                  f"{r['reason']}")
    done(args.out / "bending_detachment.png")


if __name__ == "__main__":
    main()
