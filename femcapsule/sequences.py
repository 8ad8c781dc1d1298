"""Detachment sequences (one family followed as the contact shrinks) and suction sweeps.

:func:`sequence` follows one equilibrium family along requested contact diameters (Berk & Evans Fig. 4,
5 and 7); :func:`suction_sweep` follows the tension at the rim against suction at a fixed
contact for the full, fluid and pressureless variants (Berk & Evans Fig. 6). Both are loops over scenes
that call :func:`femcapsule.solve.solve` through :class:`femcapsule.follow.Follower`; they work
for every method ("cmc" for a fluid membrane, "fe", "shooting", "bvp" with shear) and never
reach into a solver's internals. How a family is followed, how its end is located and what the
step statuses mean is documented in :mod:`femcapsule.follow`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .errors import INVALID, OK, SceneError
from .detachment import follow_sequence, monotone
from .follow import Follower, ScenePath, Step, annotate_steps
from .result import wrap_note
from .scene import Scene
from .solve import method as method_entry
from .solve import resolve

__all__ = ["SEQUENCE_COLUMNS", "VARIANTS", "SequenceResult", "SweepResult", "method_available", "sequence",
           "steps_table", "suction_sweep"]


def method_available(method: str) -> bool:
    """True when the method's module can be imported in this installation ("auto" always)."""
    return method == "auto" or method_entry(method).available()


SEQUENCE_COLUMNS = (
    ("#", None, "{:>3d}"),
    ("Dc um", "contact_diameter_um", "{:>7.4f}"),
    ("Pp Pa", "suction_Pa", "{:>9.4g}"),
    ("fam", "family", "{:>3}"),
    ("br", "branch", "{:>3}"),
    ("Pc/Pp", "internal_pressure_ratio", "{:>10.5f}"),
    ("tau_c mN/m", "tension_rim_mN_per_m", "{:>11.6f}"),
    ("theta_c deg", "contact_angle_deg", "{:>11.4f}"),
    ("w_f mJ/m2", "fracture_energy_mJ_per_m2", "{:>10.6f}"),
    ("L um", "length_um", "{:>8.4f}"),
    ("Lcyl um", "cylinder_length_um", "{:>8.4f}"),
)


def steps_table(steps_dicts, columns, title_lines, events) -> str:
    """A fixed-width text table of step dicts (:meth:`Step.to_dict` and additions).

    ``columns`` are (heading, key, format) with key None for the row number; the result cells of
    a step that is not ok are "-" and its status keyword ends the line; then the events and the
    reasons of every non-ok step (and the warnings of ok ones), each reason said once.
    """
    widths = [len(fmt.format(0)) for _, _, fmt in columns]
    lines = list(title_lines)
    lines.append("  ".join(f"{h:>{w}}" for (h, _, _), w in zip(columns, widths)))
    notes = []
    for i, d in enumerate(steps_dicts):
        cells = []
        for (_, key, fmt), w in zip(columns, widths):
            if key is None:
                cells.append(fmt.format(i))
            elif d.get(key) is None or (key not in ("contact_diameter_um", "suction_Pa", "dimensionless_suction")
                                         and d["status"] != OK):
                cells.append(f"{'-':>{w}}")
            else:
                cells.append(fmt.format(d[key]))
        line = "  ".join(cells)
        if d["status"] != OK:
            line += "  " + d["status"].partition(":")[0]
            notes.append(f"  step {i}: {d['status']}")
        elif d.get("warnings"):
            line += "  (!)"
            notes += [f"  step {i}: {w}" for w in d["warnings"]]
        lines.append(line)
    if events:
        lines.append("events:")
        for e in events:
            lines += wrap_note(f"step {e['step']}: {e['type']}: {e['message']}")
    if notes:
        lines.append("notes:")
        # repeated 'ended' reasons are said once
        seen, unique = set(), []
        for n in notes:
            key = n.split(": ", 1)[1]
            if key not in seen:
                seen.add(key)
                unique.append(n)
        for n in unique:  # each note wrapped at the terminal's width
            lines += wrap_note(n.strip())
    return "\n".join(lines)


@dataclass
class SequenceResult:
    """A family of equilibria followed along a path (``sequence`` or one variant of a sweep)."""

    scene: Scene
    method: str
    steps: list
    events: list = field(default_factory=list)

    @property
    def equilibria(self) -> list:
        """The equilibrium of each step (None where the step is not ok)."""
        return [s.equilibrium for s in self.steps]

    def to_dict(self) -> dict:
        """``{"method", "scene", "steps": [...], "events": [...]}``; see :meth:`Step.to_dict`."""
        return {
            "method": self.method,
            "scene": self.scene.canonical(),
            "steps": [s.to_dict() for s in self.steps],
            "events": [dict(e) for e in self.events],
        }

    def summary_table(self) -> str:
        """A readable table of the steps, the events and the reasons of every non-ok step."""
        s = self.scene
        title = [
            f"sequence ({self.method}): A = {s.area:g} um^2, V = {s.volume:g} um^3, mu = {s.shear_modulus:g} mN/m "
            f"({s.reference} reference), Rp = {s.pipette_radius:g} um, Dp = {s.sphere_diameter:g} um; "
            f"{sum(st.ok for st in self.steps)} of {len(self.steps)} steps with an equilibrium",
        ]
        dicts = [st.to_dict() for st in self.steps]
        return steps_table(dicts, SEQUENCE_COLUMNS, title, self.events)


def _check_contacts(scene: Scene, diameters, key: str):
    values = [float(v) for v in diameters]
    if not values:
        raise SceneError(f"{key}: at least one contact diameter is needed", key)
    for v in values:
        if not (math.isfinite(v) and 0 < v < 2 * scene.pipette_radius and v <= scene.sphere_diameter):
            raise SceneError(
                f"{key}: contact diameter {v:g} um outside the allowed range 0 < Dc < 2 Rp = "
                f"{2 * scene.pipette_radius:g} um and Dc <= Dp = {scene.sphere_diameter:g} um", key)
    return values


def sequence(scene: Scene, contact_diameters, method: str | None = None, *, suctions=None,
             after_end: str = "stop", max_jump: float = 0.05, resolution: float = 1e-3, progress=None,
             **options) -> SequenceResult:
    """Follow one equilibrium family as the contact diameter changes (Berk & Evans Fig. 4).

    Parameters
    ----------
    scene : Scene
        Everything but the contact diameter (and, with ``suctions``, the suction).
    contact_diameters : sequence of float
        Contact diameters in um, in the order followed (normally decreasing: detachment). Each
        must satisfy 0 < Dc < 2 Rp and Dc <= Dp (else SceneError naming "contact_diameters").
    method : str, optional
        Passed to :func:`femcapsule.solve` (default: the scene's method).
    suctions : sequence of float, optional
        Suction in Pa per step (same length); default: the scene's suction at every step.
    after_end : "stop" or "restart"
        When the family ends (fold, cannot seal, Pc -> -Pp): "stop" marks every later step
        ``"ended: <why>"``; "restart" starts a new family (``family + 1``) at the primary
        equilibrium of the next step that has one.
    max_jump, resolution : float
        Continuation acceptance distance and the smallest sub-step (fraction of a step); see
        :mod:`femcapsule.follow`. The end of a family is located to ``resolution`` of the step there.
    **options
        Passed to the method (e.g. ``elements`` for "fe").

    Returns
    -------
    SequenceResult
        One Step per requested contact (never dropped) and the events: "start", "branch_switch"
        (``info["branch"]`` changes, with the sub-step bracket), "end" (kind "fold",
        "cannot_seal", "pipette_tension_vanishes", "solver_failed"), "restart".

    The first step starts at the primary (smallest free area) equilibrium of the first contact
    that has one; steps before it are ``"infeasible: <solver's message>"`` (or
    ``"not_converged: <why>"`` where the method did not converge); statuses as in
    :mod:`femcapsule.follow`.
    """
    diameters = _check_contacts(scene, contact_diameters, "contact_diameters")
    if suctions is None:
        suctions = [scene.suction] * len(diameters)
    suctions = [float(v) for v in suctions]
    if len(suctions) != len(diameters) or any(not (math.isfinite(v) and v > 0) for v in suctions):
        raise SceneError("suctions: one positive, finite suction (Pa) per contact diameter is needed", "suctions")
    chosen = resolve(scene, method)
    if (chosen == "fe" and len(diameters) >= 2 and monotone(diameters) and all(v == scene.suction for v in suctions)
            and after_end in ("stop", "restart")):
        # with shear: the family followed by pseudo-arclength, its folds and ends located (femcapsule.detachment)
        steps, events = follow_sequence(scene, diameters, after_end=after_end, options=options, progress=progress)
        steps = annotate_steps(steps, scene.solver.stability)
        return SequenceResult(scene=scene, method=chosen, steps=steps, events=events)
    follower = Follower(ScenePath(scene, diameters, suctions), chosen, options, max_jump=max_jump,
                         resolution=resolution, after_end=after_end)
    steps = annotate_steps(follower.run(), scene.solver.stability)
    return SequenceResult(scene=scene, method=chosen, steps=steps, events=follower.events)


# ==== suction sweeps (Berk & Evans Fig. 6) ===========================================================
VARIANTS = ("full", "fluid", "pressureless")


@dataclass
class SweepResult:
    """Tension against dimensionless suction at a fixed contact, for each variant."""

    scene: Scene
    suctions: list
    variants: dict  # name -> SequenceResult (steps in the order of ``suctions``)

    def dimensionless_suction(self, suction: float) -> float:
        """P_bar = Pp Rp / mu (Pa um / (mN/m) = 1e-3)."""
        return suction * self.scene.pipette_radius * 1e-3 / self.scene.shear_modulus

    def _step_dict(self, step: Step) -> dict:
        d = step.to_dict()
        d["dimensionless_suction"] = self.dimensionless_suction(step.suction)
        d["tension_rim_over_mu"] = (
            d["tension_rim_mN_per_m"] / self.scene.shear_modulus if step.ok else None)
        return d

    def to_dict(self) -> dict:
        """``{"scene", "shear_modulus_mN_per_m", "contact_diameter_um", "variants": {name: {"method",
        "steps", "events"}}}``; each step adds ``dimensionless_suction`` (P_bar) and
        ``tension_rim_over_mu`` (tau_c / mu)."""
        return {
            "scene": self.scene.canonical(),
            "shear_modulus_mN_per_m": self.scene.shear_modulus,
            "contact_diameter_um": self.scene.contact_diameter,
            "variants": {
                name: {"method": res.method, "steps": [self._step_dict(s) for s in res.steps],
                       "events": [dict(e) for e in res.events]}
                for name, res in self.variants.items()
            },
        }

    def curve(self, variant: str):
        """(P_bar, tau_c / mu) arrays of the ok steps of one variant, in the order of ``suctions``."""
        res = self.variants[variant]
        xs = [self.dimensionless_suction(s.suction) for s in res.steps if s.ok]
        ys = [s.equilibrium.to_dict()["tension_rim_mN_per_m"] / self.scene.shear_modulus for s in res.steps if s.ok]
        return np.array(xs), np.array(ys)

    def summary_table(self) -> str:
        columns = (
            ("#", None, "{:>3d}"),
            ("Pp Pa", "suction_Pa", "{:>9.4g}"),
            ("P_bar", "dimensionless_suction", "{:>8.4f}"),
            ("Pc/Pp", "internal_pressure_ratio", "{:>10.5f}"),
            ("tau_c/mu", "tension_rim_over_mu", "{:>10.5f}"),
            ("theta_c deg", "contact_angle_deg", "{:>11.4f}"),
            ("L um", "length_um", "{:>8.4f}"),
        )
        out = []
        s = self.scene
        for name, res in self.variants.items():
            title = [f"variant {name} ({res.method}): A = {s.area:g} um^2, V = {s.volume:g} um^3, "
                     f"mu = {s.shear_modulus:g} mN/m, Rp = {s.pipette_radius:g} um, Dc = {s.contact_diameter:g} um"]
            out.append(steps_table([self._step_dict(st) for st in res.steps], columns, title, res.events))
        return "\n\n".join(out)


def suction_sweep(scene: Scene, suctions, variants=VARIANTS, method: str | None = None, *,
                  max_jump: float = 0.05, resolution: float = 1e-3, **options) -> SweepResult:
    """Tension at the rim against suction at the scene's fixed contact (Berk & Evans Fig. 6).

    Parameters
    ----------
    scene : Scene
        Must have ``shear_modulus > 0`` (it defines P_bar = Pp Rp / mu), else SceneError.
    suctions : sequence of float
        Suctions in Pa (> 0). Each variant is followed by continuation from the largest suction
        (closest to the fluid limit, where shear solvers start best) downwards, starting at the
        primary equilibrium of the first suction that has one; if that is not the largest, the
        family is also followed back up (event "backward") over the suctions where a fresh solve
        found nothing. The steps are reported in the order given.
    variants : iterable of "full", "fluid", "pressureless"
        "full": shear and fixed volume (``method``, default the scene's, "fe" for "auto");
        "fluid": mu = 0 with fixed volume (method "cmc", exact); "pressureless": shear with
        Pc = 0 and free volume (``solver.variant = "pressureless"``, same method as "full").
    method : str, optional
        The shear method for "full" and "pressureless". If it is not installed (its module cannot
        be imported) those variants' steps are ``"invalid: method ... is not available ..."`` and
        no error is raised.

    Returns
    -------
    SweepResult
    """
    if scene.shear_modulus <= 0:
        raise SceneError("suction_sweep needs capsule.shear_modulus > 0 (P_bar = Pp Rp / mu)",
                         "capsule.shear_modulus")
    values = [float(v) for v in suctions]
    if not values or any(not (math.isfinite(v) and v > 0) for v in values):
        raise SceneError("suctions: positive, finite suctions in Pa are needed", "suctions")
    order = sorted(range(len(values)), key=lambda i: -values[i])
    shear_method = method or scene.solver.method
    if shear_method in ("auto", "cmc"):
        shear_method = "fe"
    results = {}
    for name in variants:
        if name not in VARIANTS:
            raise SceneError(f"variant {name!r}: allowed values are {', '.join(VARIANTS)}", "variants")
        if name == "fluid":
            base = scene.replace(shear_modulus=0.0, solver={"method": "cmc", "variant": "full"})
            chosen, opts = "cmc", {}
        else:
            base = scene.replace(solver={"method": "auto", "variant": name})
            chosen, opts = shear_method, options
        dc = [scene.contact_diameter] * len(values)
        if not method_available(chosen):
            why = (f"{INVALID}: method {chosen!r} is not available in this installation "
                   f"(module femcapsule.{method_entry(chosen).module} cannot be imported)")
            steps = [Step(scene.contact_diameter, v, why) for v in values]
            results[name] = SequenceResult(base, chosen, steps, [{"type": "unavailable", "step": 0,
                                           "contact_diameter_um": scene.contact_diameter, "suction_Pa": values[0],
                                           "message": why.partition(": ")[2]}])
            continue
        follower = Follower(ScenePath(base, dc, [values[i] for i in order]), chosen, opts,
                             max_jump=max_jump, resolution=resolution)
        followed = annotate_steps(follower.run(backward=True), scene.solver.stability)
        steps = [None] * len(values)
        for j, i in enumerate(order):
            steps[i] = followed[j]
        index_of = {j: i for j, i in enumerate(order)}
        events = [dict(e, step=index_of.get(e["step"], e["step"])) for e in follower.events]
        results[name] = SequenceResult(base, chosen, steps, events)
    return SweepResult(scene=scene, suctions=values, variants=results)

