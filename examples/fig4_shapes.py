"""Berk & Evans (1991) Fig. 4: capsule shapes in the course of detachment (fluid membrane, exact solution).

Parameters of Berk & Evans' Figs. 1 and 4: A = 135 um^2, V = 115 um^3, pipette inner diameter
4.6 um, test sphere diameter 6.0 um. The contact shrinks from 4.55 um; one equilibrium family
is followed by continuation (femcapsule.sequences.sequence) and a new one started where a family
ends ("restart"); every shape drawn is an exact fluid equilibrium of this model.

    python examples/fig4_shapes.py --out figures [--quick]
"""

from __future__ import annotations

import math

import numpy as np
from _common import arguments, done, new_figure, save_figure, seed_scene

from femcapsule.sequences import sequence


def draw_shape(ax, eq, color, label):
    """Meridian (both sides) of one equilibrium with its sphere, lengths in um, in the frame of
    the pipette mouth (z = 0 where the membrane leaves the wall; the pipette is at z < 0)."""
    p = eq.problem
    rp = p.pipette_radius_um
    prof = eq.full_profile()
    z_mouth = (eq.cap_length + eq.cylinder_length) * rp
    z, r = prof.z * rp - z_mouth, prof.r * rp
    ax.plot(z, r, color=color, lw=1.4, label=label)
    ax.plot(z, -r, color=color, lw=1.4)
    z_rim = (eq.cap_length + eq.cylinder_length + eq.free_length) * rp - z_mouth
    rs = p.sphere_radius * rp
    center = z_rim + rs * math.cos(p.contact_half_angle)
    phi = np.linspace(0, 2 * math.pi, 200)
    ax.plot(center + rs * np.cos(phi), rs * np.sin(phi), color=color, lw=0.6, ls="--")
    return -z_mouth


def main():
    args = arguments(__doc__.splitlines()[0])
    scene = seed_scene(volume=115.0, pipette_diameter=4.6)
    contacts = np.linspace(4.55, 0.5, 12 if args.quick else 82)
    seq = sequence(scene, contacts, after_end="restart")
    ok = [s for s in seq.steps if s.ok]
    print(seq.summary_table().split("\nnotes:")[0])
    picks = [ok[int(i)] for i in np.linspace(0, len(ok) - 1, min(4, len(ok)))] if ok else []
    fig = new_figure((11, 3.8))
    ax = fig.add_subplot(111)
    colors = ["C0", "C1", "C2", "C3"]
    deepest = 0.0
    for s, c in zip(picks, colors):
        d = s.equilibrium.to_dict()
        deepest = min(deepest, draw_shape(ax, s.equilibrium, c, f"Dc = {s.contact_diameter:.2f} um, "
                                          f"L = {d['length_um']:.2f} um, theta_c = {d['contact_angle_deg']:.0f} deg"))
    rp = scene.pipette_radius
    for side in (1, -1):  # the pipette wall (glass drawn just outside the bore)
        ax.plot([deepest - 1.0, 0.0], [side * rp * 1.04] * 2, color="0.3", lw=2.5)
    gaps = [e for e in seq.events if e["type"] == "end"]
    note = "; ".join(f"family ends at Dc = {e['contact_diameter_um']:.2f} um ({e['kind'].replace('_', ' ')})"
                     for e in gaps)
    ax.set_title("A = 135 um$^2$, V = 115 um$^3$, pipette 4.6 um, sphere 6.0 um (fluid membrane)\n" + note,
                 fontsize=8)
    ax.set_aspect("equal")
    ax.set_xlabel("z (um) from the pipette mouth, along the axis")
    ax.set_ylabel("r (um)")
    if picks:
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    else:
        ax.text(0.5, 0.5, "no sealed equilibrium at any contact", transform=ax.transAxes, ha="center")
    fig.tight_layout()
    done(save_figure(fig, args.out / "fig4_shapes.png"))


if __name__ == "__main__":
    main()
