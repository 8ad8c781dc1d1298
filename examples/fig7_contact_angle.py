"""Berk & Evans (1991) Fig. 7: contact angle theta_c against contact diameter Dc.

A = 135 um^2, V = 115 um^3, pipette inner diameter 4.6 um, sphere 6.0 um (Berk & Evans' Fig. 1
cell). Solid: the fully pressurized (fluid) capsule, exact, families followed by continuation as
the contact shrinks (a new family where one ends). Dashed: the full solution with shear
(mu = 6e-3 mN/m, FE) at P_bar = Pp Rp / mu = 4 (Pp = 10.4 Pa), if the FE solver is available
(not in --quick). theta_c is the angle between the free membrane and the uncovered sphere through
the outside medium (docs/model.md), pi - |theta_rim - alpha|.

    python examples/fig7_contact_angle.py --out figures [--quick]
"""

from __future__ import annotations

import numpy as np
from _common import (
    RED_CELL_SHEAR_MODULUS,
    UM,
    arguments,
    axes_with_strip,
    done,
    draw_missing,
    new_figure,
    progress,
    save_figure,
    seed_scene,
)

from femcapsule.sequences import method_available, sequence


def plot_families(ax, seq, style, color, label):
    for k, fam in enumerate(sorted({s.family for s in seq.steps if s.ok})):
        pts = [(s.contact_diameter, s.equilibrium.to_dict()["contact_angle_deg"]) for s in seq.steps
               if s.ok and s.family == fam]
        x, y = np.array(pts).T
        ax.plot(x, y, style, color=color, label=label if k == 0 else None, ms=3)


def main():
    args = arguments(__doc__.splitlines()[0])
    contacts = np.linspace(4.55, 0.5, 14 if args.quick else 163)
    shear = method_available("fe") and not args.quick
    fig = new_figure((6.4, 4.8))
    ax, strip = axes_with_strip(fig, fig.add_gridspec(1, 1)[0], rows=2 if shear else 1)
    jobs = ["fluid"] + (["shear"] if shear else [])
    rows = []
    for job in progress(jobs, "fig7: detachment sequences", unit="sequence"):
        if job == "fluid":
            seq = sequence(seed_scene(volume=115.0, pipette_diameter=4.6), contacts, after_end="restart")
            plot_families(ax, seq, "-", "C0", "fully pressurized (fluid, exact)")
            rows.append(("fluid", [s.contact_diameter for s in seq.steps if not s.ok], "C0"))
        else:
            mu, rp = RED_CELL_SHEAR_MODULUS, 2.3
            seq = sequence(seed_scene(volume=115.0, pipette_diameter=4.6, shear_modulus=mu,
                                      suction=4.0 * mu / rp * 1e3), contacts, method="fe", after_end="restart")
            plot_families(ax, seq, "--", "C3", "with shear, P_bar = 4 (FE)")
            rows.append(("shear", [s.contact_diameter for s in seq.steps if not s.ok], "C3"))
        print(f"{job}: " + "; ".join(e["message"] for e in seq.events))
    draw_missing(strip, rows, title="no equilibrium found at")
    ax.axhline(90, color="0.8", lw=0.8)
    ax.set_xlim(4.7, 0.4)
    strip.set_xlabel(f"contact diameter Dc ({UM})")
    ax.set_ylabel("contact angle \u03b8c (\u00b0)")
    ax.set_title(f"A = 135 {UM}$^2$, V = 115 {UM}$^3$, pipette 4.6 {UM}, sphere 6.0 {UM}", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    done(save_figure(fig, args.out / "fig7_contact_angle.png"))


if __name__ == "__main__":
    main()
