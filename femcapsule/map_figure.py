"""The picture of a solution map (:mod:`femcapsule.maps`): P_c/Pp, L, theta_c and tau_c against the
followed parameter, a colour per family, folds and ends marked, stretches of the range with no
sealed equilibrium on any family shaded. matplotlib only when called (:mod:`femcapsule.plotting`)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .plotting import new_figure, save_figure

PANELS = (("Pc/Pp", 1, lambda v, sc: v), ("L (µm)", 2, lambda v, sc: v * sc["rp"]),
          ("θc (deg)", 3, lambda v, sc: math.degrees(v)), ("τc (mN/m)", 4, lambda v, sc: v * sc["tension"]))
END_MARKERS = {"fold": ("x", "fold"), "cannot_seal": ("v", "seal lost"), "pipette_tension_vanishes": ("s", "Pc → -Pp"),
               "tension_diverges": ("^", "Pc/Pp → ∞"), "neck_closing": ("D", "neck closes"), "pressure_zero": ("+", "Pc = 0")}


def uncovered(fmap) -> list:
    """Intervals of the range where no family has an equilibrium (each family covers the span of
    its curve)."""
    spans = sorted((min(c[0] for c in f.curve), max(c[0] for c in f.curve)) for f in fmap.families if f.curve)
    lo, hi = fmap.bounds
    gaps, at = [], lo
    for a, b in spans:
        if a > at:
            gaps.append((at, min(a, hi)))
        at = max(at, b)
    if at < hi:
        gaps.append((at, hi))
    return [(a, b) for a, b in gaps if b - a > 1e-9 * (hi - lo)]


def map_figure(fmap):
    """The Figure of a FamilyMap."""
    p = fmap.scene.problem()
    scales = {"rp": fmap.scene.pipette_radius, "tension": p.tension_scale_mN_per_m}
    fig = new_figure(size=(9.0, 6.4))
    axes = [fig.add_subplot(2, 2, k + 1) for k in range(4)]
    gaps = uncovered(fmap)
    for ax, (label, column, convert) in zip(axes, PANELS):
        for a, b in gaps:
            ax.axvspan(a, b, color="0.9", lw=0, zorder=0)
        for fam in fmap.families:
            color = f"C{fam.index % 10}"
            if fam.curve:
                xs = [c[0] for c in fam.curve]
                ys = [convert(c[column], scales) for c in fam.curve]
                ax.plot(xs, ys, "-", color=color, lw=1.4, label=f"family {fam.index}" if column == 1 else None)
            for pt in fam.points:
                e = pt.equilibrium
                value = {1: e.internal_pressure_ratio, 2: e.length, 3: e.contact_angle, 4: e.rim_tension}[column]
                stable = e.stability is not None and e.stability.stable
                ax.plot(pt.value, convert(value, scales), "o", ms=3.5, color=color, mfc=color if stable else "white")
            for ev in fam.events:
                marker = END_MARKERS.get(ev["kind"])
                if marker is None:
                    continue
                near = min(fam.curve, key=lambda c: abs(c[0] - ev["value"])) if fam.curve else None
                if near is not None:
                    ax.plot(ev["value"], convert(near[column], scales), marker[0], ms=7, mew=1.5, color="k", mfc="none")
        ax.set_ylabel(label)
        if column in (1, 4):
            # P_c and the tension can grow without bound at an end: a log axis keeps the rest readable
            values = [convert(c[column], scales) for f in fmap.families for c in f.curve]
            if values and min(values) > 0 and max(values) / min(values) > 50:
                ax.set_yscale("log")
        ax.set_xlabel(f"{fmap.parameter.name} ({fmap.parameter.unit.replace('um', 'µm')})")
        ax.grid(alpha=0.3)
    handles = [axes[0].plot([], [], m, color="k", mfc="none", ms=7, label=name)[0] for m, name in END_MARKERS.values()
               if any(ev["kind"] == k for f in fmap.families for ev in f.events for k in [kind_of(name)])]
    axes[0].legend(fontsize=7, loc="best")
    if handles:
        axes[1].legend(handles=handles, fontsize=7, loc="best")
    fig.suptitle(f"{len(fmap.families)} famil{'y' if len(fmap.families) == 1 else 'ies'} "
                 f"({fmap.method}); filled: stable, open: unstable; shaded: no sealed equilibrium", fontsize=9)
    fig.tight_layout()
    return fig


def kind_of(name: str) -> str:
    return next(k for k, (_, n) in END_MARKERS.items() if n == name)


def map_png(fmap, path) -> Path:
    """Write :func:`map_figure` as a PNG (atomically); returns the path."""
    return save_figure(map_figure(fmap), path)
