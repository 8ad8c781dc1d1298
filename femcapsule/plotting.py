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

__all__ = ["REGION_COLORS", "UM", "new_figure", "plot_batch_fracture", "plot_convergence", "plot_corner",
           "plot_fit_fracture", "plot_fit_length", "profile_figure", "profile_png", "save_figure",
           "work_precision_front"]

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
def _parameter_label(fit) -> str:
    """'A = 134.5 +- 0.86 um^2, V = ...' of a FitResult (standard errors where defined)."""
    units = {"area": ("A", f"{UM}$^2$"), "volume": ("V", f"{UM}$^3$"), "shear_modulus": ("mu", "mN/m")}
    se = fit.parameter_se()
    parts = []
    for name, value in fit.parameters().items():
        symbol, unit = units[name]
        err = se.get(name)
        parts.append(f"{symbol} = {value:.4g}" + ("" if err is None else f" $\\pm$ {err:.2g}") + f" {unit}")
    return ", ".join(parts)


def _step_values(fit, key):
    """(Dc, value, se or None, (q16, q84) or None) of the analysed rows for a step key."""
    from .uncertainty import quantile_key, se_key

    rows = []
    for d in fit.step_dicts():
        if d["status"] != "ok":
            continue
        band = None
        if d.get(quantile_key(key, 16)) is not None:
            band = (d[quantile_key(key, 16)], d[quantile_key(key, 84)])
        rows.append((d["contact_diameter_um"], d[key], d.get(se_key(key)), band, bool(d["warnings"])))
    return sorted(rows)


def plot_fit_length(fit, path) -> Path:
    """L against Dc of a :class:`femcapsule.fit.FitResult`: the measured rows (with their error
    bars where known; rows without an equilibrium marked), the fitted family
    (:meth:`FitResult.curve`) with its band (+-1 standard error of the fitted curve, or the
    posterior's 16-84 % interval, interpolated between the rows) and where it ends; below, the
    residuals with +-sigma_k (each row's effective standard deviation)."""
    fig = new_figure(size=(6.0, 5.4))
    grid = fig.add_gridspec(2, 1, height_ratios=(3, 1), hspace=0.08)
    ax, res = fig.add_subplot(grid[0]), fig.add_subplot(grid[1])
    curve = fit.curve()
    xs = np.array([s.contact_diameter for s in curve.steps if s.ok])
    ys = np.array([s.equilibrium.length * fit.scene.pipette_radius for s in curve.steps if s.ok])
    ax.plot(xs, ys, "-", color="C0", label=f"fit ({fit.method}): {_parameter_label(fit)}")
    rows = _step_values(fit, "length_fit_um")
    if rows and len(xs):
        dc = np.array([r[0] for r in rows])
        if rows[0][3] is not None:
            lo = np.interp(xs, dc, [r[3][0] - r[1] for r in rows])
            hi = np.interp(xs, dc, [r[3][1] - r[1] for r in rows])
            ax.fill_between(xs, ys + lo, ys + hi, color="C0", alpha=0.25, lw=0, label="posterior 16-84 %")
        elif rows[0][2] is not None:
            band = np.interp(xs, dc, [r[2] for r in rows])
            ax.fill_between(xs, ys - band, ys + band, color="C0", alpha=0.25, lw=0, label="fit $\\pm$ 1 s.e.")
    ok = np.array([s.ok for s in fit.steps])
    dc, length = fit.experiment.contact_diameter, fit.experiment.length
    sig_l, sig_dc = (np.nan_to_num(e) for e in fit.errors[:2]) if fit.errors else (None, None)
    prop = fit.propagation
    yerr = None
    if prop is not None:
        yerr = np.full(len(dc), prop.length_error if prop.length_error is not None else 0.0)
        if prop.length_error is None:
            yerr = sig_l
    ax.errorbar(dc[ok], length[ok], yerr=None if yerr is None else yerr[ok],
                xerr=None if sig_dc is None or not np.any(sig_dc > 0) else sig_dc[ok], fmt="o", color="k", ms=4,
                capsize=2, label="measured")
    if (~ok).any():
        ax.plot(dc[~ok], length[~ok], "x", color="C3", label="measured, not analysable")
    for e in curve.events:
        if e["type"] == "end":
            ax.axvline(e["contact_diameter_um"], color="0.6", ls=":", lw=1)
            ax.annotate(e["kind"].replace("_", " "), (e["contact_diameter_um"], ax.get_ylim()[0]),
                        rotation=90, va="bottom", ha="right", fontsize=7, color="0.4")
    ax.set_ylabel(f"end-to-end length L ({UM})")
    ax.legend(fontsize=7)
    ax.tick_params(labelbottom=False)
    d = [x for x in fit.step_dicts() if x["status"] == "ok"]
    res.axhline(0.0, color="0.5", lw=0.8)
    res.errorbar([x["contact_diameter_um"] for x in d], [x["length_residual_um"] for x in d],
                 yerr=[x["length_sigma_um"] or 0.0 for x in d], fmt="o", color="k", ms=3, capsize=2)
    res.set_ylabel(f"L fit - L ({UM})", fontsize=8)
    res.set_xlabel(f"contact diameter Dc ({UM})")
    for a in (ax, res):
        a.set_xlim(max(dc) + 0.1, min(dc) - 0.1)  # the contact shrinks to the right
    fig.subplots_adjust(left=0.13, right=0.97, top=0.97, bottom=0.1)
    return save_figure(fig, path)


def plot_fit_fracture(fit, path) -> Path:
    """Fracture energy w_f and tension tau_c against Dc for the analysable rows of a
    :class:`femcapsule.fit.FitResult`, with +-1 standard error bars (delta method) or, with a
    posterior, its 16-84 % intervals (open symbols: a validity warning)."""
    fig = new_figure(size=(6.0, 5.4))
    axes = fig.subplots(2, 1, sharex=True)
    for ax, key, label, color in ((axes[0], "fracture_energy_mJ_per_m2", "fracture energy w_f (mJ/m$^2$)", "C1"),
                                  (axes[1], "tension_rim_mN_per_m", "tension at the rim tau_c (mN/m)", "C2")):
        for dc, value, se, band, warned in _step_values(fit, key):
            if band is not None:  # a short chain's interval may miss the fitted value: no negative bar
                err = [[max(value - band[0], 0.0)], [max(band[1] - value, 0.0)]]
            else:
                err = None if se is None else [[se], [se]]
            ax.errorbar([dc], [value], yerr=err, fmt="s" if warned else "o", color=color,
                        mfc="none" if warned else color, capsize=3, ms=5)
        ax.set_ylabel(label, fontsize=9)
    bad = [s for s in fit.steps if not s.ok]
    how = "posterior 16-84 %" if fit.posterior is not None else "$\\pm$ 1 standard error"
    title = f"Young-Dupre, bars: {how}; {_parameter_label(fit)}"
    if bad:
        title += f"; {len(bad)} row(s) without equilibrium"
    axes[0].set_title(title, fontsize=8)
    axes[1].set_xlabel(f"contact diameter Dc ({UM})")
    axes[1].invert_xaxis()
    fig.tight_layout()
    return save_figure(fig, path)


def plot_corner(posterior, path) -> Path:
    """Corner plot of a :class:`femcapsule.posterior.Posterior`: each parameter's histogram on the
    diagonal (16, 50, 84 % marked), each pair's 2D histogram below it."""
    labels = {"area": f"A ({UM}$^2$)", "volume": f"V ({UM}$^3$)", "shear_modulus": "mu (mN/m)"}
    names, x = posterior.names, posterior.samples
    p = len(names)
    fig = new_figure(size=(2.4 * p + 0.6, 2.4 * p + 0.6))
    axes = fig.subplots(p, p, squeeze=False)
    stats = posterior.parameter_stats()
    for i in range(p):
        for j in range(p):
            ax = axes[i, j]
            if j > i:
                ax.set_visible(False)
                continue
            if i == j:
                ax.hist(x[:, i], bins=40, color="C0", histtype="stepfilled", alpha=0.6)
                for q in ("q16", "q50", "q84"):
                    ax.axvline(stats[names[i]][q], color="k", ls="--" if q != "q50" else "-", lw=0.8)
                s = stats[names[i]]
                ax.set_title(f"{s['q50']:.4g} +{s['q84'] - s['q50']:.2g} -{s['q50'] - s['q16']:.2g}", fontsize=8)
                ax.set_yticks([])
            else:
                ax.hist2d(x[:, j], x[:, i], bins=40, cmap="Blues")
            if i == p - 1:
                ax.set_xlabel(labels[names[j]], fontsize=8)
            else:
                ax.tick_params(labelbottom=False)
            if j == 0 and i > 0:
                ax.set_ylabel(labels[names[i]], fontsize=8)
            ax.tick_params(labelsize=7)
    fig.suptitle(f"posterior: {posterior.walkers} walkers x {posterior.steps} steps (burn {posterior.burn}), "
                 f"{posterior.effective_samples:.0f} effective samples", fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_batch_fracture(rows, path) -> Path:
    """The pooled w_f against Dc of many cells (:mod:`femcapsule.fitbatch`): ``rows`` dicts with
    ``cell``, ``contact_diameter_um``, ``fracture_energy_mJ_per_m2`` and its standard error (or
    None); one colour per cell, +-1 standard error bars."""
    fig = new_figure(size=(6.4, 4.4))
    ax = fig.add_subplot(111)
    cells = sorted({r["cell"] for r in rows})
    for k, cell in enumerate(cells):
        mine = [r for r in rows if r["cell"] == cell and r.get("fracture_energy_mJ_per_m2") is not None]
        if not mine:
            continue
        ax.errorbar([r["contact_diameter_um"] for r in mine], [r["fracture_energy_mJ_per_m2"] for r in mine],
                    yerr=[r.get("fracture_energy_se_mJ_per_m2") or 0.0 for r in mine], fmt="o-", ms=3, lw=0.6,
                    capsize=2, color=f"C{k % 10}", label=cell if len(cells) <= 12 else None)
    ax.set_xlabel(f"contact diameter Dc ({UM})")
    ax.set_ylabel("fracture energy w_f (mJ/m$^2$)")
    ax.set_title(f"{len(cells)} cells, bars: $\\pm$ 1 standard error (delta method)", fontsize=9)
    ax.invert_xaxis()
    if len(cells) <= 12 and ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)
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
