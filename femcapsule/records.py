"""The records an equilibrium is made of: its sampled meridian (Profile, region codes), the solver's
record (SolverInfo), what a bending model adds (Bending), and the units of the reported quantities.
Re-exported by :mod:`femcapsule.result`, which derives everything reported from them."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


CAP, CYLINDER, FREE, CONTACT = 0, 1, 2, 3
REGION_NAMES = {CAP: "cap", CYLINDER: "cylinder", FREE: "free", CONTACT: "contact"}

# the columns of a profile, in order (dimensionless in Profile, physical units in tables)
PROFILE_FIELDS = ("a", "s", "r", "z", "theta", "tau_m", "tau_phi", "lambda_m", "lambda_phi")


@dataclass
class Profile:
    """A meridian sampled along the material coordinate, from the pole in the pipette.

    All arrays have the same length n; lengths / Rp, areas / Rp^2, tensions / (Pp Rp / 2),
    angles in radians; ``region`` holds CAP, CYLINDER, FREE or CONTACT per point. The pole of the
    cap is at z = 0 and z grows towards the sphere.
    """

    a: np.ndarray
    s: np.ndarray
    r: np.ndarray
    z: np.ndarray
    theta: np.ndarray
    tau_m: np.ndarray
    tau_phi: np.ndarray
    lambda_m: np.ndarray
    lambda_phi: np.ndarray
    region: np.ndarray
    k_m: np.ndarray | None = None
    """Meridional curvature d(theta)/ds, units of 1/Rp (set by the bending methods; None otherwise)."""
    q: np.ndarray | None = None
    """Transverse shear Q = dM/ds, M = kappa (k_m + k_phi), units of Pp Rp / 2 (set by the bending
    methods; None otherwise): the axial force with bending is r (tau_m sin(theta) - Q cos(theta))."""

    def __repr__(self) -> str:
        counts = ", ".join(f"{REGION_NAMES[k]} {int(np.sum(self.region == k))}" for k in REGION_NAMES
                           if np.any(self.region == k))
        return f"Profile({len(self.a)} points: {counts}; dimensionless, lengths / Rp)"

    def select(self, region: int) -> "Profile":
        """The points of one region."""
        keep = self.region == region
        return Profile(**{k: getattr(self, k)[keep] for k in PROFILE_FIELDS}, region=self.region[keep],
                       k_m=None if self.k_m is None else self.k_m[keep], q=None if self.q is None else self.q[keep])

    @staticmethod
    def concatenate(parts) -> "Profile":
        """The parts in order; ``k_m`` is kept only when every part has it."""
        parts = [p for p in parts if p is not None and len(p.a)]
        curvature = all(p.k_m is not None for p in parts) and parts
        return Profile(
            **{k: np.concatenate([getattr(p, k) for p in parts]) for k in PROFILE_FIELDS},
            region=np.concatenate([p.region for p in parts]),
            k_m=np.concatenate([p.k_m for p in parts]) if curvature else None,
            q=np.concatenate([p.q for p in parts]) if parts and all(p.q is not None for p in parts) else None,
        )


@dataclass
class SolverInfo:
    """How a method reached an equilibrium: the same fields for every method.

    Attributes
    ----------
    iterations : int or None
        Newton iterations (FE, shooting) or solve_bvp calls (bvp) in all; None for the exact
        fluid solution.
    residual : float or None
        Final residual norm (the method's own norm, see its docstring).
    dofs : int or None
        Unknowns of the final discrete system (FE).
    elements, order, cap_model, mesh : FE discretisation (elements per region, Lagrange order,
        "free" / "hemisphere", "uniform" / "graded"); cap_model for every ODE method too.
    error_estimate : float or None
        Relative discretisation error estimate (FE: Richardson; max over P_c, L, theta_c, tau_c).
    refinements : list of int or None
        FE meshes solved on the way (elements per region), the last the reported one.
    assembly : str or None
        FE element loops: "compiled" (numba) or "numpy".
    branch : int or None
        The unduloid branch of the fluid equilibrium (0: rim on the first descending part, 1: past
        the first neck, ...) the equilibrium was continued from, for every method (cmc: its own).
    family : int or None
        The index of the fluid start (in cmc's order) whose family the equilibrium is on (shooting,
        bvp; None where the method does not say). JSON key ``fluid_start`` (``family`` is a
        sequence step's own count of families).
    path : str or None
        How the equilibrium was reached (e.g. "fluid start continued in mu").
    warnings : list of str
        The method's own warnings (e.g. accuracy not reached); reported with the validity checks.
    history : list
        Residual history (per iteration; FE: dicts with stage, iteration, residual, step, damping).
    extra : dict
        Method-specific diagnostics (shooting/bvp: ``unknowns`` (P_c, tau_0, a_cap, a_t),
        ``pole_tension``; FE: ``error_estimates``, ``free_map``, ``grading_ratio`` ...).

    Item access (``info["branch"]``, ``info.get("unknowns")``) reads the fields and ``extra``
    alike, for scripts written against the former dict; ``items()`` lists the set fields.
    """

    iterations: int | None = None
    residual: float | None = None
    dofs: int | None = None
    elements: int | None = None
    order: int | None = None
    cap_model: str | None = None
    mesh: str | None = None
    error_estimate: float | None = None
    refinements: list | None = None
    assembly: str | None = None
    branch: int | None = None
    family: int | None = None
    path: str | None = None
    warnings: list = field(default_factory=list)
    history: list = field(default_factory=list)
    extra: dict = field(default_factory=dict)

    @classmethod
    def of(cls, info) -> "SolverInfo":
        """A SolverInfo from another or from a dict (known keys to fields, the rest to ``extra``)."""
        if isinstance(info, SolverInfo):
            return info
        info = dict(info or {})
        names = {f for f in cls.__dataclass_fields__ if f != "extra"}
        fields = {k: info.pop(k) for k in list(info) if k in names}
        fields["warnings"] = list(fields.get("warnings") or [])
        fields["history"] = list(fields.get("history") or [])
        return cls(**fields, extra=info)

    def _names(self):
        return [f for f in self.__dataclass_fields__ if f != "extra"]

    def __repr__(self) -> str:
        def short(v):
            if isinstance(v, (float, np.floating)):
                return f"{float(v):.3g}"
            return str(int(v)) if isinstance(v, np.integer) else repr(v)

        shown = [f"{k}={short(v)}" for k, v in self.items() if k in self.__dataclass_fields__
                 and k not in ("history", "extra") and not (isinstance(v, list) and not v)]
        if self.history:
            shown.append(f"history=<{len(self.history)} entries>")
        if self.extra:
            shown.append(f"extra=<{', '.join(sorted(self.extra))}>")
        return f"SolverInfo({', '.join(shown)})"

    def items(self):
        """(key, value) of the fields that are set (not None) and of ``extra``."""
        out = [(k, getattr(self, k)) for k in self._names() if getattr(self, k) is not None]
        return out + list(self.extra.items())

    def keys(self):
        return [k for k, _ in self.items()]

    def __iter__(self):
        return iter(self.keys())

    def __len__(self):
        return len(self.items())

    def get(self, key, default=None):
        if key in self.__dataclass_fields__ and key != "extra":
            value = getattr(self, key)
            return default if value is None else value
        return self.extra.get(key, default)

    def __getitem__(self, key):
        value = self.get(key, _MISSING)
        if value is _MISSING:
            raise KeyError(key)
        return value

    def __contains__(self, key):
        return self.get(key, _MISSING) is not _MISSING

    def replace(self, **changes) -> "SolverInfo":
        """A copy with fields (or ``extra`` entries, for other names) changed."""
        import dataclasses

        known = {k: v for k, v in changes.items() if k in self.__dataclass_fields__}
        extra = dict(self.extra, **{k: v for k, v in changes.items() if k not in self.__dataclass_fields__})
        return dataclasses.replace(self, **known, extra=known.get("extra", extra))


_MISSING = object()


@dataclass(frozen=True)
class Bending:
    """What a bending model adds to an equilibrium (dimensionless; docs/model.md, "Bending").

    curvature_jump : Dk = k_m(free side) + 1/Rs at the contact perimeter, units of 1/Rp (the bonded
        membrane has k_m = -1/Rs); the contact-curvature fracture energy is kappa_bar Dk^2 / 2.
    rim_curvature : k_m on the free side at the perimeter, units of 1/Rp.
    apparent_rim_angle : rad, such that pi - |apparent_rim_angle - alpha| is the apparent contact
        angle (the one a Young-Dupre analysis of the picture uses): the free meridian just outside
        the boundary layer, continued by the tension-only equations to the sphere, meets it at
        polar angle alpha_app with meridian angle theta_app, and apparent_rim_angle = theta_app -
        alpha_app + alpha (docs/model.md section 15; the axial balance at r = rc, rc tau_hat_c
        sin(theta) = P_c rc^2 + 1, has no solution on the default red cell with shear).
    outer_rim_tension : tau_hat_c, the in-plane meridional tension at the perimeter (tau_m minus the
        bending stress (kappa/2)(k_phi^2 - k_m^2)), units of Pp Rp / 2.
    bending_energy : (kappa_bar / 4) int (k_m + k_phi)^2 da over the whole membrane (cap, cylinder,
        free region, bonded contact), units of Pp Rp^3.
    layer_width : lambda = sqrt(kappa_bar / tau_hat_c), units of Rp: the boundary layers' width.
    """

    curvature_jump: float
    rim_curvature: float
    apparent_rim_angle: float
    outer_rim_tension: float
    bending_energy: float
    layer_width: float


# the JSON keys without their unit -> the canonical unit (Equilibrium.quantity)
QUANTITY_UNITS = {
    "internal_pressure": "Pa", "tension_rim": "mN/m", "tension_pipette": "mN/m", "contact_angle": "deg",
    "rim_angle": "deg", "contact_half_angle": "deg", "fracture_energy": "mJ/m^2", "length": "um",
    "cylinder_length": "um", "cap_length": "um", "free_length": "um", "free_area": "um^2", "cap_area": "um^2",
    "cylinder_area": "um^2", "contact_area": "um^2", "free_volume": "um^3", "cap_volume": "um^3",
    "cylinder_volume": "um^3", "indent_volume": "um^3", "volume": "um^3", "wall_reaction_min": "Pa",
    "energy": "fJ", "energy_release_rate": "mJ/m^2", "fracture_energy_young_dupre": "mJ/m^2",
    "apparent_contact_angle": "deg", "fracture_energy_bending": "mJ/m^2", "boundary_layer_width": "um",
    "bending_energy": "fJ", "curvature_jump": "1/um",
}
# attribute names of Equilibrium -> the quantity they are the dimensionless form of
ATTRIBUTE_QUANTITIES = {
    "internal_pressure_ratio": "internal_pressure", "rim_tension": "tension_rim", "pipette_tension": "tension_pipette",
    "total_volume": "volume", "release_rate": "energy_release_rate",
}
_KEY_SUFFIX = {"Pa": "Pa", "mN/m": "mN_per_m", "deg": "deg", "mJ/m^2": "mJ_per_m2", "um": "um", "um^2": "um2",
               "um^3": "um3", "fJ": "fJ", "1/um": "per_um"}


def quantity_key(name: str) -> str:
    """The JSON key of a quantity of :data:`QUANTITY_UNITS` (e.g. "tension_rim" -> "tension_rim_mN_per_m")."""
    return f"{name}_{_KEY_SUFFIX[QUANTITY_UNITS[name]]}"
