"""Berk & Evans (1991) Fig. 6: dimensionless tension at the contact perimeter against dimensionless suction.

tau_c / mu against P_bar = Pp Rp / mu at a fixed contact Dc = 3.0 um (A = 135 um^2, pipette
5.0 um, sphere 6.0 um, mu = 6e-3 mN/m) for (a) V = 115 um^3 and (b) V = 130 um^3, for the three
solutions of the seed: the full solution with shear and fixed volume (finite elements,
method "fe"), the fully pressurized fluid capsule (mu = 0, exact) and the "pressure-less" capsule
(Pc = 0, volume free, FE). femcapsule.sequences.suction_sweep follows each by continuation from the
largest suction down. Suctions without an equilibrium are reported and marked in a strip under
each panel (one row per solution), never on the data axes. If the FE solver is not installed, only
the fluid curve is drawn and the figure says so.
--quick: P_bar = 3 and 10 and only the full and fluid solutions (the pressure-less search is the
slow part).

    python examples/fig6_tension_vs_suction.py --out figures [--quick]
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

from femcapsule.sequences import method_available, suction_sweep

STYLE = {"full": ("^", "-", "C3", "full (shear, fixed V; FE)"),
         "fluid": (None, "--", "C0", "fully pressurized (\u03bc = 0)"),
         "pressureless": (None, ":", "C2", "pressure-less (Pc = 0; FE)")}
SHORT = {"full": "full", "fluid": "fluid", "pressureless": "Pc = 0"}


def main():
    args = arguments(__doc__.splitlines()[0])
    mu, rp = RED_CELL_SHEAR_MODULUS, 2.5
    p_bar = np.array([3.0, 10.0]) if args.quick else np.linspace(1.0, 10.0, 19)
    suctions = p_bar * mu / rp * 1e3  # Pp = P_bar mu / Rp; mN/m / um = 1e3 Pa
    fe = method_available("fe")
    variants = ("full", "fluid") if args.quick else ("full", "fluid", "pressureless")
    if not fe:
        print("femcapsule.fe is not available: drawing the fluid (mu = 0) curve only")
        variants = ("fluid",)
    fig = new_figure((10, 4.8))
    grid = fig.add_gridspec(1, 2)
    for panel, volume in enumerate(progress((115.0, 130.0), "fig6: suction sweeps (FE and exact)", unit="panel")):
        ax, strip = axes_with_strip(fig, grid[panel], rows=len(variants))
        scene = seed_scene(volume=volume, shear_modulus=mu, contact_diameter=3.0)
        sweep = suction_sweep(scene, list(suctions), variants=variants, method="fe")
        print(f"V = {volume:g} um^3\n" + sweep.summary_table().split("\nnotes:")[0])
        rows = []
        for name in variants:
            marker, ls, color, label = STYLE[name]
            x, y = sweep.curve(name)
            missing = [sweep.dimensionless_suction(s.suction) for s in sweep.variants[name].steps if not s.ok]
            ax.plot(x, y, ls=ls if marker is None else "none", marker=marker, color=color, label=label)
            rows.append((SHORT[name], missing, color))
            if missing:
                print(f"  {name}: no equilibrium at P_bar = " + ", ".join(f"{m:.2f}" for m in missing))
        draw_missing(strip, rows)
        if not fe:
            ax.text(0.05, 0.9, "FE solver not available: fluid curve only", transform=ax.transAxes, fontsize=8)
        ax.set_title(f"({'ab'[panel]}) V = {volume:g} {UM}$^3$, Dc = 3.0 {UM}", fontsize=9)
        strip.set_xlabel("dimensionless suction P_bar = Pp Rp / \u03bc")
        ax.set_ylabel("\u03c4c / \u03bc")
        ax.set_xlim(0, p_bar.max() + 0.5)
        ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    done(save_figure(fig, args.out / "fig6_tension_vs_suction.png"))


if __name__ == "__main__":
    main()
