"""Berk & Evans (1991) Fig. 5: end-to-end length L against contact diameter Dc for V = 110, 120, 130 um^3.

A = 135 um^2, pipette inner diameter 5.0 um (Rp = 2.5 um), sphere 6.0 um, fluid membrane (the
paper's curves are for the pressurized capsule, exact here). For each volume the contact is swept
from 4.95 um down to 1.0 um; one family is followed by continuation and, where it ends (fold or
loss of the seal), a new family is started at the next contact that has an equilibrium. Contacts
without any sealed equilibrium are left blank and marked in a strip under the axes (one row per
volume): under this model the capsule cannot seal there (docs/model.md: "do not bend the model").

    python examples/fig5_length_vs_contact.py --out figures [--quick]
"""

from __future__ import annotations

import numpy as np
from _common import UM, arguments, axes_with_strip, done, draw_missing, new_figure, progress, save_figure, seed_scene

from femcapsule.sequences import sequence

VOLUMES = ((110.0, "C0"), (120.0, "C1"), (130.0, "C2"))


def main():
    args = arguments(__doc__.splitlines()[0])
    contacts = np.linspace(4.95, 1.0, 16 if args.quick else 159)
    fig = new_figure((6.4, 5.0))
    ax, strip = axes_with_strip(fig, fig.add_gridspec(1, 1)[0], rows=len(VOLUMES))
    missing = []
    for volume, color in progress(VOLUMES, "fig5: one sequence per volume", unit="volume"):
        seq = sequence(seed_scene(volume=volume), contacts, after_end="restart")
        families = sorted({s.family for s in seq.steps if s.ok})
        for k, fam in enumerate(families):
            pts = [(s.contact_diameter, s.equilibrium.to_dict()["length_um"]) for s in seq.steps
                   if s.ok and s.family == fam]
            x, y = np.array(pts).T
            ax.plot(x, y, "-" if len(x) > 1 else "o", color=color, ms=3,
                    label=f"V = {volume:g} {UM}$^3$" if k == 0 else None)
        missing.append((f"V = {volume:g}", [s.contact_diameter for s in seq.steps if not s.ok], color))
        n_ok = sum(s.ok for s in seq.steps)
        print(f"V = {volume:g} um^3: {n_ok} of {len(seq.steps)} contacts have a sealed equilibrium; events: "
              + "; ".join(f"{e['type']} at Dc = {e['contact_diameter_um']:.3f} um"
                          + (f" ({e['kind']})" if "kind" in e else "") for e in seq.events))
    draw_missing(strip, missing, title="no sealed equilibrium (this model) at")
    ax.set_xlim(5.0, 0.9)
    ax.set_ylim(6.0, 12.0)
    strip.set_xlabel(f"contact diameter Dc ({UM})")
    ax.set_ylabel(f"end-to-end length L ({UM})")
    ax.set_title(f"A = 135 {UM}$^2$, Rp = 2.5 {UM}, Dp = 6.0 {UM} (fluid membrane, exact)", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    done(save_figure(fig, args.out / "fig5_length_vs_contact.png"))


if __name__ == "__main__":
    main()
