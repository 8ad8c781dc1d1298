"""Berk & Evans (1991) Fig. 4: capsule shapes in the course of detachment (fluid membrane, exact solution).

Parameters of Berk & Evans' Figs. 1 and 4: A = 135 um^2, V = 115 um^3, pipette inner diameter
4.6 um, test sphere diameter 6.0 um. The contact shrinks from 4.55 um; one equilibrium family
is followed by continuation (femcapsule.sequences.sequence) and a new one started where a family
ends ("restart"); every shape drawn is an exact fluid equilibrium of this model. Four shapes of
the sequence are drawn as small multiples (one panel each, same scale) with their sphere and the
pipette wall.

    python examples/fig4_shapes.py --out figures [--quick]
"""

from __future__ import annotations

import math

import numpy as np
from _common import UM, arguments, done, new_figure, progress, save_figure, seed_scene

from femcapsule.sequences import sequence


def draw_shape(ax, eq, color):
    """Meridian (both sides) of one equilibrium with its sphere and the pipette wall, lengths in
    um, in the frame of the pipette mouth (z = 0 where the membrane leaves the wall; the pipette
    is at z < 0)."""
    from matplotlib.patches import Circle

    p = eq.problem
    rp = p.pipette_radius_um
    prof = eq.full_profile()
    z_mouth = (eq.cap_length + eq.cylinder_length) * rp
    z, r = prof.z * rp - z_mouth, prof.r * rp
    z_rim = (eq.cap_length + eq.cylinder_length + eq.free_length) * rp - z_mouth
    rs = p.sphere_radius * rp
    center = z_rim + rs * math.cos(p.contact_half_angle)
    ax.add_patch(Circle((center, 0.0), rs, facecolor="0.92", edgecolor="0.55", lw=0.8))
    ax.plot(z, r, color=color, lw=1.6)
    ax.plot(z, -r, color=color, lw=1.6)
    for side in (1, -1):  # the pipette wall (glass drawn just outside the bore)
        ax.plot([-z_mouth - 1.0, 0.0], [side * rp * 1.05] * 2, color="0.3", lw=2.5, solid_capstyle="butt")
    ax.axhline(0.0, color="0.8", lw=0.5, ls="--")


def main():
    args = arguments(__doc__.splitlines()[0])
    scene = seed_scene(volume=115.0, pipette_diameter=4.6)
    contacts = np.linspace(4.55, 0.5, 12 if args.quick else 82)
    for _ in progress([0], "fig4: detachment sequence (exact fluid solution)", unit="sequence"):
        seq = sequence(scene, contacts, after_end="restart")
    ok = [s for s in seq.steps if s.ok]
    print(seq.summary_table().split("\nnotes:")[0])
    picks = [ok[int(i)] for i in np.linspace(0, len(ok) - 1, min(4, len(ok)))] if ok else []
    # small multiples: one shape per panel, same scale, so that no shape hides another
    fig = new_figure((10, 4.3))
    columns = 2 if len(picks) > 1 else 1
    rows = max(1, math.ceil(len(picks) / columns))
    axes = []
    for k, s in enumerate(picks):
        ax = fig.add_subplot(rows, columns, k + 1, sharex=axes[0] if axes else None,
                             sharey=axes[0] if axes else None)
        axes.append(ax)
        d = s.equilibrium.to_dict()
        draw_shape(ax, s.equilibrium, f"C{k}")
        ax.set_title(f"Dc = {s.contact_diameter:.2f} {UM}:  L = {d['length_um']:.2f} {UM},  "
                     f"\u03b8c = {d['contact_angle_deg']:.0f}\u00b0", fontsize=9)
        ax.set_aspect("equal")
        if k >= len(picks) - columns:
            ax.set_xlabel(f"z ({UM}) from the pipette mouth")
        else:
            ax.tick_params(labelbottom=False)  # shared z axis: labelled on the bottom row
        if k % columns == 0:
            ax.set_ylabel(f"r ({UM})")
    gaps = [e for e in seq.events if e["type"] == "end"]
    note = "; ".join(f"family ends at Dc = {e['contact_diameter_um']:.2f} {UM} ({e['kind'].replace('_', ' ')})"
                     for e in gaps)
    fig.suptitle(f"A = 135 {UM}$^2$, V = 115 {UM}$^3$, pipette 4.6 {UM}, sphere 6.0 {UM} (fluid membrane, exact)"
                 + (f"\n{note}" if note else ""), fontsize=9)
    if not picks:
        ax = fig.add_subplot(111)
        ax.set_axis_off()
        ax.text(0.5, 0.5, "no sealed equilibrium at any contact", transform=ax.transAxes, ha="center")
    fig.tight_layout()
    done(save_figure(fig, args.out / "fig4_shapes.png"))


if __name__ == "__main__":
    main()
