"""Equilibria and the quantities derived from them, computed in one place for every method.

A solver returns, for each equilibrium, the handful of scalars it computes accurately
(dimensionless, see :mod:`femcapsule.geometry`) and the sampled meridian of the cap, cylinder and
free region. Everything reported to users -- tension at the rim, contact angle, fracture energy,
lengths, areas, volumes, validity checks -- is derived here, so results of different methods
compare like for like.
"""

from __future__ import annotations

import html
import math
import warnings as _warnings
from dataclasses import dataclass, field

import numpy as np

from .errors import SceneError, require
from .geometry import Problem
# the records are re-exported: femcapsule.result stays the one place callers import them from
from .records import (ATTRIBUTE_QUANTITIES, CAP, CONTACT, CYLINDER, FREE, PROFILE_FIELDS, QUANTITY_UNITS,  # noqa: F401
                      REGION_NAMES, Bending, Profile, SolverInfo, quantity_key)

@dataclass
class Equilibrium:
    """One equilibrium of a Problem, as computed by one method.

    Parameters (dimensionless, see :mod:`femcapsule.geometry`)
    ----------
    problem : Problem
    method : str
        "cmc", "fe", "shooting" or "bvp".
    internal_pressure_ratio : float
        P_c = Pc / Pp (the Lagrange multiplier of the volume constraint).
    cap_area, cap_volume, cap_length : float
        Area, volume and axial length (pole to the wall) of the cap inside the pipette.
    free_area, free_volume : float
        Area of the free region and its volume up to the plane of the contact perimeter.
    free_length : float
        Axial distance from where the membrane leaves the wall to the contact perimeter.
    free_reach : float
        Largest axial distance of a free-region point beyond where it leaves the wall
        (>= free_length; equal when the meridian advances monotonically).
    rim_angle : float
        theta_rim, meridian angle of the free membrane at the perimeter (rad).
    rim_tension : float
        tau_m at the perimeter (units of Pp Rp / 2).
    profile : Profile
        cap, cylinder and free region samples (the contact region is added here).
    info : SolverInfo
        How the method reached it (a dict given here is converted, see :meth:`SolverInfo.of`).
    energy : float or None
        The potential energy E = W_el - Pp V_bore in units of Pp Rp^3, up to a constant that is
        the same for every equilibrium of one scene (set by :func:`femcapsule.energy.annotate`).
    release_rate : float or None
        G = dE/dA_c along the family at fixed Pp, A, V, in units of Pp Rp (the energy released per
        unit of contact area lost; without bending it equals tau_c (1 - cos theta_c) / 2 here).
    stability : femcapsule.energy.Stability or None
        The inertia of the constrained second variation of E (``.stable``, ``.index``).
    """

    problem: Problem
    """The dimensionless Problem solved (its ``pipette_radius_um``, ``suction_Pa`` and
    ``tension_scale_mN_per_m`` convert the attributes below to physical units)."""
    method: str
    """"cmc", "fe", "shooting" or "bvp"."""
    internal_pressure_ratio: float
    """P_c = Pc / Pp, dimensionless (physical: ``quantity("internal_pressure", "Pa")``)."""
    cap_area: float
    """Area of the cap in the pipette, units of Rp^2 (``quantity("cap_area", "um^2")``)."""
    cap_volume: float
    """Volume of the cap, units of Rp^3 (``quantity("cap_volume", "um^3")``)."""
    cap_length: float
    """Axial length of the cap (pole to the wall), units of Rp (``quantity("cap_length", "um")``)."""
    free_area: float
    """Area of the free region, units of Rp^2 (``quantity("free_area", "um^2")``)."""
    free_volume: float
    """Volume of the free region up to the plane of the perimeter, units of Rp^3
    (``quantity("free_volume", "um^3")``)."""
    free_length: float
    """Axial distance from the wall exit to the contact perimeter, units of Rp
    (``quantity("free_length", "um")``)."""
    free_reach: float
    """Largest axial distance of a free-region point beyond the wall exit, units of Rp."""
    rim_angle: float
    """theta_rim, meridian angle at the perimeter, radians (``quantity("rim_angle", "deg")``)."""
    rim_tension: float
    """tau_c, meridional tension at the perimeter, units of Pp Rp / 2
    (``quantity("tension_rim", "mN/m")``)."""
    profile: Profile
    """The sampled meridian (dimensionless); in physical units: :meth:`profile_table`."""
    info: SolverInfo = field(default_factory=SolverInfo)
    """How the method reached it (:class:`SolverInfo`)."""
    energy: float | None = None
    """E = W_el - Pp V_bore, units of Pp Rp^3, up to a constant per scene (``quantity("energy", "fJ")``)."""
    release_rate: float | None = None
    """G = dE/dA_c, units of Pp Rp (``quantity("energy_release_rate", "mJ/m^2")``)."""
    stability: object = None
    """:class:`femcapsule.energy.Stability` (``.stable``, ``.index``) or None."""
    bending: Bending | None = None
    """The bending model's outputs (:class:`Bending`); None without bending stiffness."""

    def __post_init__(self):
        self.info = SolverInfo.of(self.info)

    # ---- display -------------------------------------------------------------------------
    def __repr__(self) -> str:
        """One line: the method and the headline quantities in physical units."""
        return f"Equilibrium({self.method}: {_headline(self.to_dict())})"

    def _repr_html_(self) -> str:
        """A one-row HTML table of the summary columns (Jupyter)."""
        return _html_table([self.to_dict()], f"Equilibrium ({html.escape(self.method)})")

    def quantity(self, name: str, unit: str | None = None):
        """A reported quantity in physical units.

        ``name`` is a JSON key without its unit (``"tension_rim"``, ``"length"``,
        ``"contact_angle"``, ``"internal_pressure"``, ``"free_area"``, ...; :data:`QUANTITY_UNITS`)
        or the attribute's name (``"rim_tension"``, ``"fracture_energy"``, ...). With ``unit``
        (any pint unit of the same dimension, e.g. ``"mN/m"``, ``"dyn/cm"``, ``"nm"``, ``"rad"``)
        the value as a float in that unit; without it a pint Quantity in the canonical unit.
        None where the quantity is not known (e.g. the energy without analysis).

        Raises SceneError for an unknown name, an unknown unit or a unit of another dimension.
        """
        key = ATTRIBUTE_QUANTITIES.get(name, name)
        if key not in QUANTITY_UNITS:
            raise SceneError(f"quantity {name!r}: allowed names are {', '.join(QUANTITY_UNITS)}", "quantity")
        canonical = QUANTITY_UNITS[key]
        value = self.to_dict()[quantity_key(key)]
        if value is None:
            return None
        from .scene import convert_quantity, unit_registry

        if unit is None:
            return unit_registry().Quantity(value, canonical)
        return convert_quantity(value, canonical, unit, f"quantity {name!r}")

    # ---- derived scalars (dimensionless) -------------------------------------------------
    @property
    def cylinder_length(self) -> float:
        """Lcyl = (a_t - a_cap) / (2 pi), units of Rp: the cylinder on the wall
        (``quantity("cylinder_length", "um")``)."""
        p = self.problem
        lcyl = (p.rim_area - self.free_area - self.cap_area) / (2.0 * math.pi)
        # a cylinder of length 0 computed as -1e-15: round-off, not a broken seal
        return 0.0 if -1e-12 * p.area < lcyl < 0.0 else lcyl

    @property
    def wall_exit(self) -> float:
        """a_t, material coordinate (area from the pole, units of Rp^2) where the free region leaves
        the wall."""
        return self.problem.rim_area - self.free_area

    @property
    def length(self) -> float:
        """L, units of Rp: pole in the pipette to the farthest point towards the sphere
        (``quantity("length", "um")``)."""
        return self.cap_length + self.cylinder_length + max(self.free_reach, self.free_length)

    @property
    def total_volume(self) -> float:
        """Volume bookkeeping, units of Rp^3: cap + cylinder + free region - sphere segment
        (``quantity("volume", "um^3")``)."""
        p = self.problem
        return self.cap_volume + math.pi * self.cylinder_length + self.free_volume - p.indent_volume

    @property
    def contact_angle(self) -> float:
        """theta_c = pi - |theta_rim - alpha|, radians, docs/model.md (``quantity("contact_angle", "deg")``).
        With bending the meridian is tangent to the sphere at the perimeter, and theta_c is the
        apparent angle (theta_app of :class:`Bending` in place of theta_rim): the angle of a
        Young-Dupre analysis."""
        rim = self.rim_angle if self.bending is None else self.bending.apparent_rim_angle
        return math.pi - abs(rim - self.problem.contact_half_angle)

    @property
    def fracture_energy(self) -> float:
        """w_f = tau_c (1 - cos theta_c), units of Pp Rp / 2 (Young-Dupre;
        ``quantity("fracture_energy", "mJ/m^2")``). With bending, from the apparent angle and
        tau_hat_c (:attr:`contact_angle`, :attr:`rim_tension`)."""
        return self.rim_tension * (1.0 - math.cos(self.contact_angle))

    @property
    def fracture_energy_bending(self) -> float | None:
        """The contact-curvature fracture energy kappa_bar Dk^2 / 2 of the bending model (units of
        Pp Rp / 2; ``quantity("fracture_energy_bending", "mJ/m^2")``); None without bending."""
        if self.bending is None:
            return None
        return 0.5 * self.problem.kappa * self.bending.curvature_jump ** 2

    @property
    def pipette_tension(self) -> float:
        """tau_m on the cylinder, (P_c + 1) in units of Pp Rp / 2 (axial balance at the wall;
        ``quantity("tension_pipette", "mN/m")``)."""
        return self.internal_pressure_ratio + 1.0

    def wall_reaction(self) -> np.ndarray:
        """N / Pp = P_c + 1 - tau_phi / 2 on the cylinder (at the junction if Lcyl = 0), dimensionless
        (``quantity("wall_reaction_min", "Pa")``: its minimum in Pa)."""
        prof = self.profile
        on_wall = prof.region == CYLINDER
        if not np.any(on_wall):
            # no cylinder: the junction points (end of cap, start of free region)
            on_wall = np.zeros_like(on_wall)
            for reg, pick in ((CAP, -1), (FREE, 0)):
                idx = np.flatnonzero(prof.region == reg)
                if idx.size:
                    on_wall[idx[pick]] = True
        return self.internal_pressure_ratio + 1.0 - prof.tau_phi[on_wall] / 2.0

    def _wall_hoop_tension(self, samples: int = 257) -> np.ndarray:
        """tau_phi on the cylinder on a fine sampling of [a_cap, a_t] (r = 1, tau_m = P_c + 1 there,
        the shear law of femcapsule.membrane): its minimum, where r0 is largest, can lie between the
        profile's few cylinder points."""
        from .membrane import stretch, tau_phi_from_tau_m

        if not self.cylinder_length > 0 or self.problem.mu == 0:
            return np.empty(0)
        a = np.linspace(self.cap_area, self.wall_exit, samples)
        lam = stretch(np.ones_like(a), self.problem.reference.radius_squared(a))
        return tau_phi_from_tau_m(self.internal_pressure_ratio + 1.0, lam, self.problem.mu)

    # ---- validity ------------------------------------------------------------------------
    @property
    def warnings(self) -> "Warnings":
        """Physical validity checks of docs/model.md, as readable strings (empty: all passed);
        the JSON's ``warnings`` list. (A property; calling it, ``eq.warnings()``, still works.)"""
        p = self.problem
        out = Warnings()
        if self.internal_pressure_ratio < 0:
            out.append(
                f"internal pressure Pc = {self.internal_pressure_ratio * p.suction_Pa:.4g} Pa (Pc/Pp = "
                f"{self.internal_pressure_ratio:.6g}) < 0: the membrane would buckle (unphysical shape)"
            )
        reaction = self.wall_reaction()
        if reaction.size and reaction.min() < -1e-9:
            out.append(
                f"negative wall reaction (min N = {reaction.min() * p.suction_Pa:.4g} Pa, N/Pp = "
                f"{reaction.min():.6g}): the membrane would leave the pipette wall"
            )
        # (with bending the profile's tensions exclude the bending stresses, and a membrane with
        # bending stiffness carries some compression before it buckles: not checked there)
        tensions = np.concatenate([self.profile.tau_m, self.profile.tau_phi, self._wall_hoop_tension()])
        if self.bending is None and tensions.size and tensions.min() < -1e-9:
            # an ideal membrane cannot carry compression: it wrinkles (the family goes on in the
            # model, e.g. the red cell's hoop tension on the wall turns negative at mu = 1.206, long
            # before its end where the tension in the pipette vanishes at mu = 3.034)
            which = "hoop" if tensions.min() < self.profile.tau_m.min(initial=math.inf) else "meridional"
            out.append(
                f"compressive {which} tension (min {tensions.min() * p.tension_scale_mN_per_m:.4g} mN/m, "
                f"{tensions.min():.4g} Pp Rp / 2): the membrane would wrinkle (outside the model)"
            )
        free = self.profile.select(FREE)
        if free.z.size:
            z_exit = self.cap_length + self.cylinder_length
            back = z_exit - free.z.min()
            if back > 1e-9:
                out.append(
                    f"free membrane crosses the pipette wall (reaches {back * p.pipette_radius_um:.4g} um "
                    "behind the pipette mouth)"
                )
        out += [str(w) for w in self.info.get("warnings", [])]  # the method's own (e.g. accuracy not reached)
        if self.bending is None and self.rim_tension <= p.bending_tension:
            out.append(
                f"bending not negligible: tension at the rim {self.rim_tension * p.tension_scale_mN_per_m:.4g} "
                f"mN/m <= 8 B / rc^2 = {p.bending_tension * p.tension_scale_mN_per_m:.4g} mN/m"
            )
        return out

    # ---- profile -------------------------------------------------------------------------
    def full_profile(self, contact_points: int = 33) -> Profile:
        """Cap, cylinder and free region plus the contact region on the sphere.

        In the bonded contact the tensions are carried by the adhesive and are not resolved by
        the model; they are reported as 0 there. Stretches there follow from r / r0(a).
        """
        p = self.problem
        prof = self.profile
        alpha = p.contact_half_angle
        rs = p.sphere_radius
        free = prof.select(FREE)
        z_rim = self.cap_length + self.cylinder_length + self.free_length
        s_rim = free.s[-1] if free.s.size else prof.s[-1]
        # polar angle from the sphere's pole facing the capsule, alpha at the rim -> 0 on the axis
        phi = np.linspace(alpha, 0.0, contact_points)
        r = rs * np.sin(phi)
        z = z_rim - rs * (np.cos(phi) - math.cos(alpha))
        s = s_rim + rs * (alpha - phi)
        a = p.rim_area + 2 * math.pi * rs * rs * (np.cos(phi) - math.cos(alpha))
        r0 = p.reference.radius(np.minimum(a, p.area))
        with np.errstate(divide="ignore", invalid="ignore"):
            lam_phi = np.where(r0 > 0, r / np.where(r0 > 0, r0, 1.0), 1.0)
        lam_phi[-1] = lam_phi[-2] if contact_points > 1 else 1.0  # pole: limit of the ratio
        contact = Profile(
            a=a, s=s, r=r, z=z, theta=math.pi + phi, tau_m=np.zeros_like(r), tau_phi=np.zeros_like(r),
            lambda_m=1.0 / lam_phi, lambda_phi=lam_phi, region=np.full(r.shape, CONTACT),
            # on the sphere k_m = k_phi = -1/Rs (it indents the capsule)
            k_m=None if prof.k_m is None else np.full(r.shape, -1.0 / rs),
            q=None if prof.q is None else np.zeros_like(r),        # uniform curvature: no shear
        )
        return Profile.concatenate([prof, contact])

    # ---- reporting -----------------------------------------------------------------------
    def to_dict(self) -> dict:
        """The solution keys of the JSON contract (units in the names)."""
        p = self.problem
        rp, tension = p.pipette_radius_um, p.tension_scale_mN_per_m
        b = self.bending
        d = {
            "internal_pressure_ratio": self.internal_pressure_ratio,
            "internal_pressure_Pa": self.internal_pressure_ratio * p.suction_Pa,
            "tension_rim_mN_per_m": self.rim_tension * tension,
            "tension_rim_bar": self.rim_tension,
            "tension_pipette_mN_per_m": self.pipette_tension * tension,
            "contact_angle_deg": math.degrees(self.contact_angle),
            "rim_angle_deg": math.degrees(self.rim_angle),
            "contact_half_angle_deg": math.degrees(p.contact_half_angle),
            "fracture_energy_mJ_per_m2": self.fracture_energy * tension,
            "length_um": self.length * rp,
            "cylinder_length_um": self.cylinder_length * rp,
            "cap_length_um": self.cap_length * rp,
            "free_length_um": self.free_length * rp,
            "free_area_um2": self.free_area * rp**2,
            "cap_area_um2": self.cap_area * rp**2,
            "cylinder_area_um2": 2 * math.pi * self.cylinder_length * rp**2,
            "contact_area_um2": p.contact_area * rp**2,
            "free_volume_um3": self.free_volume * rp**3,
            "cap_volume_um3": self.cap_volume * rp**3,
            "cylinder_volume_um3": math.pi * self.cylinder_length * rp**3,
            "indent_volume_um3": p.indent_volume * rp**3,
            "volume_um3": self.total_volume * rp**3,
            "wall_reaction_min_Pa": float(self.wall_reaction().min()) * p.suction_Pa
            if self.wall_reaction().size
            else None,
            "dimensionless_suction": None if p.mu == 0 else p.dimensionless_suction,
            # Pp Rp^3 in fJ: Pa um^3 = 1e-18 J; Pp Rp in mJ/m^2: Pa um = 1e-3 mN/m
            "energy_fJ": None if self.energy is None else self.energy * p.suction_Pa * rp**3 * 1e-3,
            "energy_release_rate_mJ_per_m2": None if self.release_rate is None
            else self.release_rate * p.suction_Pa * rp * 1e-3,
            "fracture_energy_young_dupre_mJ_per_m2": self.fracture_energy * tension,
            "apparent_contact_angle_deg": math.degrees(self.contact_angle),
            "fracture_energy_bending_mJ_per_m2": None if b is None else self.fracture_energy_bending * tension,
            "boundary_layer_width_um": None if b is None else b.layer_width * rp,
            "bending_energy_fJ": None if b is None else b.bending_energy * p.suction_Pa * rp**3 * 1e-3,
            "curvature_jump_per_um": None if b is None else b.curvature_jump / rp,
            "dimensionless_bending": None if not p.kappa else p.kappa,
            "stable": None if self.stability is None else self.stability.stable,
            "stability_index": None if self.stability is None else self.stability.index,
            "reference": p.reference_kind,
            "warnings": list(self.warnings),
        }
        d.update({INFO_JSON_NAMES.get(k, k): v for k, v in self.info.items() if k in INFO_KEYS})
        return d

    def profile_table(self) -> dict:
        """The full meridian in physical units: column name -> array."""
        p = self.problem
        prof = self.full_profile()
        rp, tension = p.pipette_radius_um, p.tension_scale_mN_per_m
        return {
            "region": np.array([REGION_NAMES[int(k)] for k in prof.region]),
            "a_um2": prof.a * rp**2,
            "s_um": prof.s * rp,
            "r_um": prof.r * rp,
            "z_um": prof.z * rp,
            "theta_rad": prof.theta,
            "tau_m_mN_per_m": prof.tau_m * tension,
            "tau_phi_mN_per_m": prof.tau_phi * tension,
            "lambda_m": prof.lambda_m,
            "lambda_phi": prof.lambda_phi,
            **({} if prof.k_m is None else _curvature_columns(prof, rp)),
        }

    def profile_frame(self):
        """:meth:`profile_table` as a pandas DataFrame (one row per meridian point, physical units
        in the column names). Needs pandas: MissingDependency naming the pip command otherwise."""
        pandas = require("pandas", "Equilibrium.profile_frame()")
        return pandas.DataFrame(self.profile_table())


def _curvature_columns(prof: Profile, rp: float) -> dict:
    """k_m and k_phi = sin(theta) / r in 1/um (at the pole, r = 0, k_phi = k_m)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        k_phi = np.where(prof.r > 0, np.sin(prof.theta) / np.where(prof.r > 0, prof.r, 1.0), prof.k_m)
    return {"k_m_per_um": prof.k_m / rp, "k_phi_per_um": k_phi / rp}


class Warnings(list):
    """The validity warnings of an equilibrium: a list of sentences.

    ``Equilibrium.warnings`` used to be a method; calling the list (``eq.warnings()``) still
    returns it, with a DeprecationWarning."""

    def __call__(self):
        _warnings.warn("Equilibrium.warnings is a property: use eq.warnings, not eq.warnings()",
                       DeprecationWarning, stacklevel=2)
        return self


def _headline(d: dict) -> str:
    """The headline quantities of a solution dict, physical units first."""
    def num(key, fmt):
        value = d.get(key)
        return "-" if value is None else format(value, fmt)

    stable = {True: "stable", False: "unstable"}.get(d.get("stable"), "stability not known")
    n = len(d.get("warnings") or [])
    return (f"Pc/Pp = {num('internal_pressure_ratio', '.6g')}, tau_c = {num('tension_rim_mN_per_m', '.5g')} mN/m, "
            f"theta_c = {num('contact_angle_deg', '.5g')} deg, w_f = {num('fracture_energy_mJ_per_m2', '.5g')} "
            f"mJ/m^2, L = {num('length_um', '.5g')} um, {stable}, {n} warning{'' if n == 1 else 's'}")


def _html_table(rows: list, caption: str, extra: str = "") -> str:
    """An HTML table of the SUMMARY_COLUMNS of solution dicts (the notebook view)."""
    head = "".join(f"<th>{html.escape(h)}</th>" for h, _, _ in SUMMARY_COLUMNS)
    body = []
    for i, d in enumerate(rows):
        cells = [str(i) if k is None else _cell(f, d[k]).strip() for _, k, f in SUMMARY_COLUMNS]
        body.append("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in cells) + "</tr>")
    warnings = [f"<li>solution {i}: {html.escape(w)}</li>" for i, d in enumerate(rows) for w in d["warnings"]]
    notes = f"<p>warnings:</p><ul>{''.join(warnings)}</ul>" if warnings else ""
    return (f"<div><table><caption>{caption}</caption><thead><tr>{head}</tr></thead><tbody>{''.join(body)}"
            f"</tbody></table>{extra}{notes}</div>")


# diagnostics copied from Equilibrium.info into the JSON document
INFO_KEYS = ("branch", "family", "path", "iterations", "residual", "elements", "order", "dofs", "cap_model",
             "error_estimate", "mesh", "assembly", "refinements")
# info keys written under another JSON name: a sequence step's "family" is the sequence's own
# count of families, so the index of the fluid start is "fluid_start" in the JSON
INFO_JSON_NAMES = {"family": "fluid_start"}


@dataclass
class Result:
    """All equilibria of one scene found by one method, ordered by free area (primary first)."""

    problem: Problem
    method: str
    solutions: list
    scene: object = None

    @property
    def primary(self) -> Equilibrium:
        """The primary equilibrium (first of ``solutions``; see :attr:`primary_rule`)."""
        return self.solutions[0]

    @property
    def primary_rule(self) -> str:
        """Which rule put the primary equilibrium first (:func:`order_solutions`)."""
        return primary_rule(self.solutions)

    def __repr__(self) -> str:
        """One line: method, scene, number of equilibria and the primary's headline quantities."""
        n = len(self.solutions)
        source = getattr(self.scene, "source", "") or "<memory>"
        head = f"Result({self.method}, scene {source}: {n} equilibri{'um' if n == 1 else 'a'}"
        return head + (f"; primary: {_headline(self.primary.to_dict())})" if n else ")")

    def _repr_html_(self) -> str:
        """The summary table as HTML (Jupyter)."""
        n = len(self.solutions)
        source = html.escape(getattr(self.scene, "source", "") or "<memory>")
        caption = (f"{html.escape(self.method)}: {n} equilibri{'um' if n == 1 else 'a'} of scene {source} "
                   f"(primary first: {html.escape(self.primary_rule)})")
        return _html_table([s.to_dict() for s in self.solutions], caption)

    def to_frame(self):
        """The equilibria as a pandas DataFrame: one row per equilibrium (primary first, index
        ``solution``), the JSON solution keys as columns (physical units in the names). Needs
        pandas: MissingDependency naming the pip command otherwise."""
        pandas = require("pandas", "Result.to_frame()")
        frame = pandas.DataFrame([s.to_dict() for s in self.solutions])
        frame.index.name = "solution"
        return frame

    def to_dict(self) -> dict:
        return {
            "method": self.method,
            "scene": self.scene.canonical() if self.scene is not None else None,
            "primary_rule": self.primary_rule,
            "solutions": [s.to_dict() for s in self.solutions],
        }


STABLE_LOWEST_ENERGY = "stable equilibrium of lowest energy"
SMALLEST_FREE_AREA = "smallest free area"


def primary_rule(solutions) -> str:
    """The rule that picks the primary of ``solutions``: the stable equilibrium of lowest energy
    where some equilibrium is known to be stable, else the smallest free area (saying why)."""
    known = [s.stability is not None and s.stability.stable is not None for s in solutions]
    if any(s.stability is not None and s.stability.stable for s in solutions) and all(
            s.energy is not None for s in solutions if s.stability is not None and s.stability.stable):
        return STABLE_LOWEST_ENERGY
    if solutions and all(known):
        return f"{SMALLEST_FREE_AREA} (no equilibrium is stable)"
    return f"{SMALLEST_FREE_AREA} (stability not established)"


def order_solutions(solutions) -> list:
    """The primary first (:func:`primary_rule`), then the others by free area."""
    by_area = sorted(solutions, key=lambda e: e.free_area)
    if primary_rule(by_area) != STABLE_LOWEST_ENERGY:
        return by_area
    primary = min((s for s in by_area if s.stability is not None and s.stability.stable), key=lambda e: e.energy)
    return [primary] + [s for s in by_area if s is not primary]


# columns of the readable summary table: (header, JSON key, format)
SUMMARY_COLUMNS = (
    ("#", None, "{:>2d}"),
    ("Pc/Pp", "internal_pressure_ratio", "{:>10.6f}"),
    ("tau_c mN/m", "tension_rim_mN_per_m", "{:>11.6f}"),
    ("tau_c_bar", "tension_rim_bar", "{:>10.6f}"),
    ("theta_c deg", "contact_angle_deg", "{:>11.4f}"),
    ("w_f mJ/m2", "fracture_energy_mJ_per_m2", "{:>10.6f}"),
    ("L um", "length_um", "{:>9.4f}"),
    ("Lcyl um", "cylinder_length_um", "{:>9.4f}"),
    ("A_free um2", "free_area_um2", "{:>10.4f}"),
    ("G mJ/m2", "energy_release_rate_mJ_per_m2", "{:>10.6f}"),
    ("stable", "stable", "{:>6}"),
)


def _cell(fmt: str, value) -> str:
    width = len(fmt.format(0))
    if value is None:
        return f"{'-':>{width}}"
    if isinstance(value, bool):
        return f"{'yes' if value else 'no':>{width}}"
    return fmt.format(value)


def summary_table(result: Result) -> str:
    """A readable table of all equilibria (primary first) with the scene and any warnings."""
    lines = []
    if result.scene is not None:
        s = result.scene
        lines.append(
            f"scene {s.source or '<memory>'}: A = {s.area:g} um^2, V = {s.volume:g} um^3, "
            f"mu = {s.shear_modulus:g} mN/m ({s.reference} reference), Rp = {s.pipette_radius:g} um, "
            f"Pp = {s.suction:g} Pa, Dp = {s.sphere_diameter:g} um, Dc = {s.contact_diameter:g} um"
        )
    n = len(result.solutions)
    lines.append(f"method {result.method}: {n} equilibri{'um' if n == 1 else 'a'} (primary first: "
                 f"{result.primary_rule}; then by free area)")
    header = "  ".join(f"{h:>{len(f.format(0) if k else f.format(0))}}" for h, k, f in SUMMARY_COLUMNS)
    lines.append(header)
    warnings = []
    for i, sol in enumerate(result.solutions):
        d = sol.to_dict()
        cells = [f.format(i) if k is None else _cell(f, d[k]) for _, k, f in SUMMARY_COLUMNS]
        lines.append("  ".join(cells))
        warnings += [f"  solution {i}: {w}" for w in d["warnings"]]
    estimates = [s.info.get("error_estimate") for s in result.solutions]
    if any(e is not None for e in estimates):
        lines.append("estimated relative discretisation error (Richardson, max of Pc, L, theta_c, tau_c): "
                     + ", ".join("-" if e is None else f"{e:.1e}" for e in estimates))
    for i, sol in enumerate(result.solutions):
        note = refinement_note(sol)
        if note:
            lines += wrap_note(f"solution {i}: {note}", indent="")
    if warnings:
        lines.append("warnings:")
        for w in warnings:
            lines += wrap_note(w.strip())
    return "\n".join(lines)


def refinement_note(eq: Equilibrium) -> str:
    """"FE mesh refined from 16 to 2048 elements per region ..." when the FE solver refined the
    first mesh to reach its accuracy target ('' otherwise)."""
    meshes = eq.info.refinements or []
    if len(meshes) < 2:
        return ""
    accuracy = eq.info.get("accuracy")
    target = f" to reach the error-estimate target {accuracy:g}" if accuracy else ""
    return (f"FE mesh refined from {meshes[0]} to {meshes[-1]} elements per region{target} (meshes solved: "
            f"{', '.join(map(str, meshes))}; [solver] elements is the first mesh)")


def wrap_note(text: str, indent: str = "  ", width: int | None = None) -> list[str]:
    """``text`` as lines no wider than the terminal (``width``; default the terminal's, at most 120,
    80 when unknown): the first line indented by ``indent``, the rest by two more spaces. Words
    are never split (a long word overflows its line)."""
    import shutil
    import textwrap

    if width is None:
        width = min(shutil.get_terminal_size((80, 24)).columns, 120)
    return textwrap.wrap(text, width=max(width, 40), initial_indent=indent, subsequent_indent=indent + "  ",
                         break_long_words=False, break_on_hyphens=False) or [indent]
