"""Figures (matplotlib): the fit plots, the convergence plots and the meridian profile plot.

Every figure is a ``matplotlib.figure.Figure`` on the Agg canvas (:func:`new_figure`): pyplot is
never imported, so the user's backend and pyplot's figure list are left alone, and no display is
needed. PNGs are written atomically (:func:`save_figure`, through
:func:`femcapsule.outputs.atomic_path`). matplotlib is imported inside the functions only:
``import femcapsule.plotting`` costs nothing until a figure is drawn.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .export import PIPETTE_BEHIND_POLE, PIPETTE_WALL, rim_height, sphere_centre_height, wall_exit_height
from .result import CAP, CONTACT, CYLINDER, FREE, REGION_NAMES, Equilibrium

__all__ = ["REGION_COLORS", "UM", "new_figure", "plot_convergence", "plot_fit_fracture", "plot_fit_length",
           "profile_figure", "profile_png", "save_figure", "work_precision_front"]

REGION_COLORS = {CAP: "tab:blue", CYLINDER: "tab:green", FREE: "tab:orange", CONTACT: "tab:red"}
UM = "\u00b5m"  # micrometres in figure labels: the micro sign, not "um"


def new_figure(size=(6.0, 4.2), dpi: int = 120):
    """A matplotlib Figure of ``size`` inches on the Agg canvas (no pyplot: the user's backend is
    left alone)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig, path, dpi: int | None = None) -> Path:
    """Save a Figure as PNG atomically (femcapsule.outputs.atomic_path); ``dpi`` default: the
    figure's. Returns the path."""
    from .outputs import atomic_path

    path = Path(path)
    with atomic_path(path, suffix=".png") as tmp:
        if dpi is None:
            fig.savefig(tmp, format="png")
        else:
            fig.savefig(tmp, format="png", dpi=dpi)
    return path


# ---- fit of A and V (femcapsule.fit) ----------------------------------------------------------
def plot_fit_length(fit, path) -> Path:
    """L against Dc of a :class:`femcapsule.fit.FitResult`: the measured rows (rows without an
    equilibrium marked), the fitted family (:meth:`FitResult.curve`) and where it ends."""
    fig = new_figure()
    ax = fig.add_subplot(111)
    curve = fit.curve()
    xs = [s.contact_diameter for s in curve.steps if s.ok]
    ys = [s.equilibrium.length * fit.scene.pipette_radius for s in curve.steps if s.ok]
    ax.plot(xs, ys, "-", color="C0",
            label=f"fit: A = {fit.area:.1f} {UM}$^2$, V = {fit.volume:.1f} {UM}$^3$ ({fit.method})")
    ok = np.array([s.ok for s in fit.steps])
    dc, length = fit.experiment.contact_diameter, fit.experiment.length
    ax.plot(dc[ok], length[ok], "o", color="k", label="measured")
    if (~ok).any():
        ax.plot(dc[~ok], length[~ok], "x", color="C3", label="measured, not analysable")
    for e in curve.events:
        if e["type"] == "end":
            ax.axvline(e["contact_diameter_um"], color="0.6", ls=":", lw=1)
            ax.annotate(e["kind"].replace("_", " "), (e["contact_diameter_um"], ax.get_ylim()[0]),
                        rotation=90, va="bottom", ha="right", fontsize=7, color="0.4")
    ax.set_xlabel(f"contact diameter Dc ({UM})")
    ax.set_ylabel(f"end-to-end length L ({UM})")
    ax.invert_xaxis()
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_fit_fracture(fit, path) -> Path:
    """Fracture energy against Dc for the analysable rows of a :class:`femcapsule.fit.FitResult`
    (open symbols: a validity warning)."""
    fig = new_figure()
    ax = fig.add_subplot(111)
    for s in fit.steps:
        if not s.ok:
            continue
        d = s.equilibrium.to_dict()
        marker = "o" if not d["warnings"] else "s"
        ax.plot(s.contact_diameter, d["fracture_energy_mJ_per_m2"], marker, color="C1",
                mfc="C1" if not d["warnings"] else "none")
    bad = [s for s in fit.steps if not s.ok]
    title = "fracture energy (Young-Dupre)"
    if bad:
        title += f"; {len(bad)} row(s) without equilibrium"
    ax.set_title(title, fontsize=9)
    ax.set_xlabel(f"contact diameter Dc ({UM})")
    ax.set_ylabel("fracture energy w_f (mJ/m$^2$)")
    ax.invert_xaxis()
    fig.tight_layout()
    return save_figure(fig, path)


# ---- convergence study (femcapsule.studies) -----------------------------------------------------
def work_precision_front(cost, error) -> list[int]:
    """Indices of the settings that no other setting beats in both cost and error (no other is
    as cheap and more accurate), in order of increasing cost: along them the cost grows and the
    error falls, so a line through them never doubles back."""
    n = len(cost)
    front = [i for i in range(n) if not any(cost[j] <= cost[i] and error[j] < error[i] for j in range(n))]
    return sorted(front, key=lambda i: (cost[i], -error[i]))


def plot_convergence(study, path_dofs, path_time) -> list[Path]:
    """Two log-log PNGs of a :class:`femcapsule.studies.ConvergenceStudy`: the largest relative
    error (Pc, L, theta_c, tau_c) against degrees of freedom and against run time (s), one line
    per method (FE per order) through its points in order of refinement (more elements, tighter
    tolerance). Each time is the fastest of the study's repeats; against time, the line joins the
    settings that no other setting of the method beats in both time and error, and the others
    (e.g. the coarsest meshes, which need more Newton steps) are open markers off the line.
    Returns the two paths."""
    groups = {}
    for r in study.rows:
        if r["status"] != "ok":
            continue
        label = f"FE P{r['order']}" if r["method"] == "fe" else r["method"]
        groups.setdefault(label, []).append(r)
    written = []
    for path, xkey, xlabel in ((path_dofs, "dofs", "degrees of freedom"), (path_time, "seconds", "run time (s)")):
        fig = new_figure(size=(6.4, 4.8))
        ax = fig.add_subplot(111)
        dominated_shown = False
        for k, (label, rows) in enumerate(groups.items()):
            color = f"C{k}"
            # in order of refinement (more elements, tighter tolerance): a work-precision line
            rows = sorted(rows, key=lambda r: (r["elements"] or 0, -(r["tolerance"] or 0.0)))
            # the row's relative errors are its err_<quantity> columns (studies.QUANTITIES)
            err = [max(v for k, v in r.items() if k.startswith("err_")) for r in rows]
            x = [r[xkey] for r in rows]
            if xkey != "seconds":
                ax.loglog(x, err, "o-", color=color, label=label)
                continue
            # against time the line joins the settings no other is both as fast and more accurate
            # than (coarse meshes can cost more than finer ones: more Newton steps from a poor
            # start); the dominated settings are drawn open, off the line, so it never doubles back
            front = work_precision_front(x, err)
            ax.loglog([x[i] for i in front], [err[i] for i in front], "o-", color=color, label=label)
            rest = [i for i in range(len(x)) if i not in front]
            if rest:
                ax.loglog([x[i] for i in rest], [err[i] for i in rest], "o", color=color, mfc="none",
                          label=None if dominated_shown else "slower than a more accurate setting")
                dominated_shown = True
        ax.set_xlabel(xlabel)
        ax.set_ylabel("max relative error (Pc, L, theta_c, tau_c)")
        title = "reference: " + study.reference_note
        if study.orders:
            title += "\n" + ", ".join(f"{k}: order {v:.2f}" for k, v in study.orders.items())
        ax.set_title(title, fontsize=8)
        ax.grid(True, which="both", alpha=0.3)
        # upper right: the error falls with the cost, so that corner stays clear of the data
        ax.legend(loc="upper right", fontsize=8)
        fig.tight_layout()
        written.append(save_figure(fig, path))
    return written


# ---- meridian profile of one equilibrium -------------------------------------------------------
def profile_figure(equilibrium: Equilibrium):
    """The meridian plot as a matplotlib Figure (no pyplot, Agg canvas).

    z horizontal (pipette on the left, sphere on the right), r vertical and mirrored to -r,
    both in micrometres with equal aspect; regions coloured; pipette walls and the sphere
    drawn.
    """
    from matplotlib.patches import Circle, Rectangle

    p = equilibrium.problem
    rp = p.pipette_radius_um
    prof = equilibrium.full_profile()
    fig = new_figure(size=(9.0, 4.8))
    ax = fig.add_subplot(1, 1, 1)
    z_back = -PIPETTE_BEHIND_POLE * rp
    z_mouth = wall_exit_height(equilibrium) * rp
    for sign in (1.0, -1.0):
        lower = rp if sign > 0 else -(1.0 + PIPETTE_WALL) * rp
        ax.add_patch(Rectangle((z_back, lower), z_mouth - z_back, PIPETTE_WALL * rp, facecolor="0.8",
                               edgecolor="0.35", linewidth=0.8, label="pipette" if sign > 0 else None))
    zc = sphere_centre_height(equilibrium) * rp
    ax.add_patch(Circle((zc, 0.0), p.sphere_radius * rp, facecolor="0.9", edgecolor="0.45", linewidth=0.8,
                        label="test sphere"))
    for region in (CAP, CYLINDER, FREE, CONTACT):
        idx = np.flatnonzero(prof.region == region)
        if not idx.size:
            continue
        # extend each region by one sample so the drawn meridian has no gaps at junctions
        idx = np.arange(idx[0], min(idx[-1] + 2, prof.region.size))
        z, r = prof.z[idx] * rp, prof.r[idx] * rp
        for sign in (1.0, -1.0):
            ax.plot(z, sign * r, color=REGION_COLORS[region], linewidth=2.0,
                    label=REGION_NAMES[region] if sign > 0 else None)
    ax.axhline(0.0, color="0.6", linewidth=0.6, linestyle="--")
    ax.axvline(rim_height(equilibrium) * rp, color="0.6", linewidth=0.6, linestyle=":")
    ax.set_aspect("equal")
    ax.set_xlabel(f"z ({UM})")
    ax.set_ylabel(f"r ({UM})")
    d = equilibrium.to_dict()
    ax.set_title(
        f"{equilibrium.method}: P_c/P_p = {d['internal_pressure_ratio']:.4g}, tension at rim "
        f"{d['tension_rim_mN_per_m']:.4g} mN/m, contact angle {d['contact_angle_deg']:.4g} deg",
        fontsize=9,
    )
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), fontsize=8, ncol=6, frameon=False)
    ax.margins(0.05)
    ax.autoscale_view()
    fig.tight_layout()
    return fig


def profile_png(equilibrium: Equilibrium, path, *, dpi: int = 120) -> Path:
    """Write :func:`profile_figure` as a PNG file, atomically; returns the path."""
    return save_figure(profile_figure(equilibrium), path, dpi=dpi)
