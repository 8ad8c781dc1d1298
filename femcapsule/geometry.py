"""The dimensionless problem shared by every solver.

Scaling (Berk & Evans Eq. 6, ``docs/model.md``): lengths are divided by the pipette radius Rp, pressures by
the suction Pp and tensions by Pp Rp / 2. In these units

* the normal balance reads ``P = (tau_m k_m + tau_phi k_phi) / 2`` (P = DeltaP / Pp),
* the axial force balance in the free region reads ``r tau_m sin(theta) = P_c r**2 + 1``,
* the shear law reads ``tau_m - tau_phi = mu (lambda_m**2 - lambda_phi**2)`` with
  ``mu = 2 mu_dim / (Pp Rp) = 2 / P_bar``.

The material coordinate ``a`` is the cumulative membrane area measured from the pole of the cap
inside the pipette (a = 0) to the pole on the test sphere (a = A). Because the membrane is
locally area-incompressible, the ring at ``a`` has reference radius ``r0(a)`` given by the
stress-free shape (:class:`SphereReference` or :class:`BiconcaveReference`), and its
circumferential stretch is ``lambda_phi = r / r0(a)``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.polynomial import chebyshev as cheb

TWO_PI = 2.0 * math.pi
HALF_PI = 0.5 * math.pi
# the cap in the pipette in Berk & Evans' simplification and in the fluid solution: a hemisphere of
# radius Rp (dimensionless area and volume)
HEMISPHERE_AREA = TWO_PI
HEMISPHERE_VOLUME = TWO_PI / 3.0

# Evans-Fung biconcave disc (docs/model.md): z = +-(R0/2) sqrt(1 - x^2) (C0 + C1 x^2 + C2 x^4)
EVANS_FUNG_R0_UM = 3.91
EVANS_FUNG_C = (0.207161, 2.002558, -1.122762)


def chebyshev_points(degree: int) -> np.ndarray:
    """The degree + 1 Chebyshev points of the first kind on [-1, 1], x_k = cos(pi (k + 1/2) / (degree + 1))."""
    return np.cos(np.pi * (np.arange(degree + 1) + 0.5) / (degree + 1))


@functools.lru_cache(maxsize=16)
def _cosine_matrix(n: int) -> np.ndarray:
    k = np.arange(n) + 0.5
    matrix = (2.0 / n) * np.cos(np.pi * np.outer(np.arange(n), k) / n)     # T_j(x_k), scaled
    matrix[0] *= 0.5
    matrix.setflags(write=False)
    return matrix


def chebyshev_coefficients(values) -> np.ndarray:
    """Chebyshev coefficients of the polynomial interpolating ``values`` at :func:`chebyshev_points`
    (same order): the discrete cosine transform, exact, with no least-squares solve (numpy's chebfit
    costs an SVD of an (n, n) matrix for the same answer)."""
    values = np.asarray(values, dtype=float)
    return _cosine_matrix(values.shape[0]) @ values


def sphere_volume_for_area(area: float) -> float:
    """Largest volume a closed surface of ``area`` can enclose (a sphere): A^(3/2) / (6 sqrt(pi))."""
    return area * math.sqrt(area) / (6.0 * math.sqrt(math.pi))  # no OverflowError for huge areas


class SphereReference:
    """Stress-free sphere of area ``A`` (dimensionless), material coordinate from one pole.

    ``r0(a)**2 = a (A - a) / (pi A)`` exactly.
    """

    name = "sphere"

    def __init__(self, area: float):
        self.area = float(area)

    def radius_squared(self, a):
        """r0(a)**2 for cumulative area ``a`` (array-like), exact."""
        a = np.asarray(a, dtype=float)
        # a (A - a) / (pi A): no cancellation near the far pole a -> A
        return a * (self.area - a) / (math.pi * self.area)

    def d_radius_squared(self, a):
        """d(r0**2)/da, exact."""
        a = np.asarray(a, dtype=float)
        return (1.0 - 2.0 * a / self.area) / math.pi

    def radius(self, a):
        """r0(a) = sqrt(radius_squared(a)), clipped at 0 outside [0, A]."""
        return np.sqrt(np.maximum(self.radius_squared(a), 0.0))

    def volume(self) -> float:
        """Enclosed volume of the reference shape."""
        return sphere_volume_for_area(self.area)


class BiconcaveReference:
    """Evans-Fung biconcave disc scaled to area ``A`` (dimensionless lengths).

    The disc's axis is the pipette axis; the material coordinate runs from the centre of one
    face (a = 0) over the rim (a = A/2) to the centre of the other face (a = A). The map
    ``t -> a`` (with ``r0 = R sin t`` on a face) is a Chebyshev series of the exact, smooth
    integrand, so ``r0(a)`` is accurate to about 1e-14 relative; its inverse is found by Newton
    iterations on that series.

    Parameters
    ----------
    area : float
        Target surface area (dimensionless, i.e. divided by Rp**2).
    """

    name = "biconcave"
    _DEGREE = 80

    def __init__(self, area: float):
        self.area = float(area)
        c0, c1, c2 = EVANS_FUNG_C
        # unscaled shape with R0 = 1; the scale follows from the area
        t = (chebyshev_points(self._DEGREE) + 1.0) * (np.pi / 4.0)  # Chebyshev points of [0, pi/2]
        coef = chebyshev_coefficients(self._dadt_unit(t, c0, c1, c2))
        icoef = cheb.chebint(coef, lbnd=-1.0) * (np.pi / 4.0)  # d/dx -> d/dt scaling
        half_area_unit = cheb.chebval(1.0, icoef)
        scale2 = (self.area / 2.0) / half_area_unit  # R0**2 in dimensionless units
        self.disc_radius = math.sqrt(scale2)
        self._icoef = icoef * scale2
        self._dcoef = coef * scale2
        self._c = (c0, c1, c2)

    @staticmethod
    def _to_unit(t):
        return t / (np.pi / 4.0) - 1.0

    @staticmethod
    def _dadt_unit(t, c0, c1, c2):
        # dA/dt for R0 = 1, r = sin t, z = (1/2) cos t p(sin^2 t)
        x = np.sin(t)
        ct = np.cos(t)
        p = c0 + c1 * x**2 + c2 * x**4
        dp = 2 * c1 * x + 4 * c2 * x**3
        dz_dt = 0.5 * (-x * p + ct**2 * dp)  # = ct * dz/dx
        return 2 * np.pi * x * np.sqrt(ct**2 + dz_dt**2)

    def _face_parameter(self, a_face):
        """t in [0, pi/2] with cumulative face area ``a_face`` (array)."""
        a_face = np.asarray(a_face, dtype=float)
        half = self.area / 2.0
        frac = np.clip(a_face / half, 0.0, 1.0)
        # initial guess: sphere-like map, then Newton on the Chebyshev series
        t = np.arccos(np.clip(1.0 - frac, -1.0, 1.0))
        for _ in range(60):
            f = cheb.chebval(self._to_unit(t), self._icoef) - a_face
            d = cheb.chebval(self._to_unit(t), self._dcoef)
            step = f / np.where(d > 1e-300, d, 1e-300)
            t = np.clip(t - step, 0.0, np.pi / 2)
            if np.all(np.abs(step) < 1e-15):
                break
        # the poles exactly (Newton's last step can leave t ~ 1e-8 where the map is flat)
        return np.where(a_face <= 0.0, 0.0, np.where(a_face >= half, np.pi / 2, t))

    def radius(self, a):
        """r0(a) on the disc (array-like ``a`` in [0, A])."""
        a = np.asarray(a, dtype=float)
        a_face = np.where(a <= self.area / 2.0, a, self.area - a)
        return self.disc_radius * np.sin(self._face_parameter(a_face))

    def radius_squared(self, a):
        """r0(a)**2."""
        return self.radius(a) ** 2

    def d_radius_squared(self, a):
        """d(r0**2)/da = cos t / (pi sqrt(cos^2 t + (dz/dt)^2)) with R0 = 1: exact, = 1/pi at a pole."""
        a = np.asarray(a, dtype=float)
        upper = a <= self.area / 2.0
        t = self._face_parameter(np.where(upper, a, self.area - a))
        c0, c1, c2 = self._c
        x, ct = np.sin(t), np.cos(t)
        dz_dt = 0.5 * (-x * (c0 + c1 * x**2 + c2 * x**4) + ct**2 * (2 * c1 * x + 4 * c2 * x**3))
        val = ct / (math.pi * np.sqrt(ct**2 + dz_dt**2))
        return np.where(upper, val, -val)

    def volume(self) -> float:
        """Enclosed volume of the scaled disc, 2 * int 2 pi r z dr (Gauss-Legendre, ~1e-14)."""
        c0, c1, c2 = self._c
        x, w = np.polynomial.legendre.leggauss(200)
        t = (x + 1) * np.pi / 4
        s, ct = np.sin(t), np.cos(t)
        z = 0.5 * ct * (c0 + c1 * s**2 + c2 * s**4)
        integrand = 2 * np.pi * s * z * ct  # r = sin t, dr = cos t dt
        return 2 * float(np.sum(w * integrand) * np.pi / 4) * self.disc_radius**3


class ChebyshevReference:
    """Chebyshev proxy of a reference shape's ``r0(a)**2`` on [0, A] (for speed).

    The Evans-Fung disc's exact ``r0(a)`` needs Newton iterations per call; the assembly calls it
    at every quadrature point of every Newton iterate. ``r0(a)**2`` is analytic on [0, A] (smooth
    through the disc's rim), so an interpolant at Chebyshev points of degree 128-256 reproduces it
    to ~1e-14 (checked on a fine grid when built; otherwise the exact shape is used). The
    derivative is the interpolant's own, so the Newton Jacobian stays exact for the discrete
    residual.

    The series is evaluated only inside [0, A]: a Newton iterate far outside it (a trial free
    boundary beyond the membrane) would make a degree-256 series overflow (and numpy print a
    RuntimeWarning on stderr). Outside, ``r0**2`` continues linearly with the slope at the end
    (continuous, with its derivative consistent), as the sphere's ``a (A - a) / (pi A)`` does to
    first order.
    """

    def __init__(self, reference, degree: int):
        self._cheb = cheb
        self.area = float(reference.area)
        self.name = getattr(reference, "name", "reference")
        x = chebyshev_points(degree)
        self._coef = chebyshev_coefficients(reference.radius_squared(self._to_a(x)))
        self._dcoef = cheb.chebder(self._coef) * (2.0 / self.area)

    def _to_a(self, x):
        return 0.5 * (x + 1.0) * self.area

    def _to_x(self, a):
        return 2.0 * np.asarray(a, dtype=float) / self.area - 1.0

    def radius_squared(self, a):
        x = self._to_x(a)
        inside = np.clip(x, -1.0, 1.0)
        value = self._cheb.chebval(inside, self._coef)
        if np.any(x != inside):  # beyond an end: the tangent line there
            value = value + self._cheb.chebval(inside, self._dcoef) * (x - inside) * (0.5 * self.area)
        return value

    def d_radius_squared(self, a):
        return self._cheb.chebval(np.clip(self._to_x(a), -1.0, 1.0), self._dcoef)

    def radius(self, a):
        return np.sqrt(np.maximum(self.radius_squared(a), 0.0))


@functools.lru_cache(maxsize=16)
def fast_reference(reference):
    """The reference itself if it is cheap (sphere), else a verified :class:`ChebyshevReference`."""
    if isinstance(reference, SphereReference):
        return reference
    a_test = np.linspace(0.0, reference.area, 2001)
    exact = reference.radius_squared(a_test)
    for degree in (128, 256):
        proxy = ChebyshevReference(reference, degree)
        if np.max(np.abs(proxy.radius_squared(a_test) - exact)) <= 1e-12 * max(1.0, np.max(np.abs(exact))):
            return proxy
    return reference



def make_reference(kind: str, area: float):
    """The stress-free shape named ``kind`` ("sphere" or "biconcave") with area ``area``."""
    if kind == "sphere":
        return SphereReference(area)
    if kind == "biconcave":
        return BiconcaveReference(area)
    raise ValueError(f"reference must be 'sphere' or 'biconcave', got {kind!r}")


@dataclass(frozen=True)
class Problem:
    """Dimensionless statement of one capsule-pipette-sphere configuration.

    Attributes (all dimensionless: lengths / Rp, areas / Rp^2, volumes / Rp^3)
    ----------
    area, volume : float
        Membrane area A and enclosed volume V.
    contact_radius : float
        rc = Dc / (2 Rp), in (0, 1).
    sphere_radius : float
        Rs = Dp / (2 Rp), with rc <= Rs.
    mu : float
        Shear modulus in units of the tension scale, ``2 mu_dim / (Pp Rp)`` (0: fluid).
    reference_kind : str
        "sphere" or "biconcave".
    pressureless : bool
        Berk & Evans (1991) Fig. 6 "pressure-less" variant: Pc = 0 and the volume is free.
    bending_tension : float
        8 B / rc^2 in units of the tension scale (the bending check's threshold).
    kappa : float
        Bending modulus kappa_bar = 2 kappa / (Pp Rp^3) (0: no bending stiffness, the model of
        Berk & Evans; docs/model.md section 15).
    pipette_radius_um, suction_Pa : float
        The scales, to convert results back to physical units.
    """

    area: float
    volume: float
    contact_radius: float
    sphere_radius: float
    mu: float = 0.0
    reference_kind: str = "sphere"
    pressureless: bool = False
    bending_tension: float = 0.0
    kappa: float = 0.0
    pipette_radius_um: float = 1.0
    suction_Pa: float = 1.0
    reference: object = field(default=None, compare=False, repr=False)

    def __post_init__(self):
        if self.reference is None:
            object.__setattr__(self, "reference", make_reference(self.reference_kind, self.area))

    # --- the contact cap on the sphere -------------------------------------------------
    @property
    def contact_half_angle(self) -> float:
        """alpha, polar half-angle of the contact cap: rc = Rs sin(alpha), alpha <= pi/2."""
        return math.asin(min(1.0, self.contact_radius / self.sphere_radius))

    @property
    def contact_height(self) -> float:
        """h = Rs (1 - cos alpha): depth of the sphere segment indenting the capsule."""
        alpha = self.contact_half_angle
        # 1 - cos(alpha) = 2 sin^2(alpha/2), free of cancellation for a nearly flat sphere
        return self.sphere_radius * 2.0 * math.sin(alpha / 2.0) ** 2

    @property
    def contact_area(self) -> float:
        """Membrane area on the sphere, 2 pi Rs h."""
        return 2.0 * math.pi * self.sphere_radius * self.contact_height

    @property
    def indent_volume(self) -> float:
        """Sphere segment inside the capsule's rim plane, pi h^2 (3 Rs - h) / 3."""
        h = self.contact_height
        return math.pi * h * h * (3.0 * self.sphere_radius - h) / 3.0

    @property
    def rim_area(self) -> float:
        """Material coordinate of the contact perimeter, a_rim = A - contact area."""
        return self.area - self.contact_area

    # --- scales -------------------------------------------------------------------------
    @property
    def tension_scale_mN_per_m(self) -> float:
        """Pp Rp / 2 in mN/m (Pa * um = 1e-3 mN/m)."""
        return 0.5 * self.suction_Pa * self.pipette_radius_um * 1e-3

    @property
    def dimensionless_suction(self) -> float:
        """P_bar = Pp Rp / mu_dim = 2 / mu (inf for a fluid membrane)."""
        return math.inf if self.mu == 0 else 2.0 / self.mu
