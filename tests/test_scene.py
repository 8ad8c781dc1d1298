"""Scene files: units, defaults, and a clear one-line error naming the key for every bad input."""

import math

import pytest

from femcapsule import Scene, SceneError
from femcapsule.geometry import BiconcaveReference, SphereReference, sphere_volume_for_area

from .conftest import red_cell


def with_value(table, key, value):
    """The red cell's tables with ``table.key`` set to ``value`` (None: the key removed)."""
    return red_cell(**{f"{table}__{key}": value})


def test_units_are_converted_to_canonical():
    s = Scene.from_dict(red_cell())
    assert s.suction == pytest.approx(10.0, rel=1e-15)  # 100 dyn/cm^2 = 10 Pa
    assert s.area == 135.0 and s.pipette_radius == 2.5
    s2 = Scene.from_dict(with_value("pipette", "radius", "2500 nm"))
    assert s2.pipette_radius == pytest.approx(2.5, rel=1e-14)
    s3 = Scene.from_dict(with_value("capsule", "shear_modulus", "6e-3 dyn/cm"))
    assert s3.shear_modulus == pytest.approx(6e-3, rel=1e-14)  # dyn/cm = mN/m
    s4 = Scene.from_dict(with_value("capsule", "volume", 120))  # plain number: canonical um^3
    assert s4.volume == 120.0
    with pytest.raises(SceneError, match=r"did you mean 1\.3e-16 m\^3 = 130 um\^3\? plain numbers are in um\^3"):
        Scene.from_dict(with_value("capsule", "volume", 1.3e-16))  # SI m^3 written as a plain number
    assert Scene.from_dict(with_value("capsule", "area", "1.35e-10 m^2")).area == pytest.approx(135.0, rel=1e-12)


def test_default_scene_is_embedded_and_valid():
    s = Scene.default()
    assert s.source == "<default>" and s.area == 135.0 and s.volume == 130.0


def test_problem_scaling():
    s = Scene.from_dict(with_value("capsule", "shear_modulus", "6e-3 mN/m"))
    p = s.problem()
    assert p.area == pytest.approx(135 / 2.5**2)
    assert p.volume == pytest.approx(130 / 2.5**3)
    assert p.contact_radius == pytest.approx(0.6)
    assert p.dimensionless_suction == pytest.approx(10 * 2.5e-3 / 6e-3, rel=1e-14)  # Pp Rp / mu
    assert p.tension_scale_mN_per_m == pytest.approx(0.5 * 10 * 2.5e-3)


@pytest.mark.parametrize("table,key,value,match", [
    ("capsule", "colour", "red", r"unknown key capsule\.colour"),
    ("capsule", "area", None, r"missing key capsule\.area"),
    ("pipette", "suction", None, r"missing key pipette\.suction"),
    ("contact", "diameter", None, r"missing key contact\.diameter"),
    ("capsule", "area", "135 Pa", r"capsule\.area: .*expected a quantity convertible to um\^2"),
    ("pipette", "radius", "2.5 mN/m", r"pipette\.radius: .*convertible to um"),
    ("pipette", "suction", "10 um", r"pipette\.suction: .*convertible to Pa"),
    ("capsule", "volume", "lots", r"capsule\.volume: cannot read"),
    ("capsule", "area", "-135 um^2", r"capsule\.area = -135 um\^2: must be positive"),
    ("capsule", "volume", 0, r"capsule\.volume = 0 um\^3: must be positive"),
    ("pipette", "radius", "0 um", r"pipette\.radius = 0 um: must be positive"),
    ("pipette", "suction", -5, r"pipette\.suction = -5 Pa: must be positive"),
    ("sphere", "diameter", "0 um", r"sphere\.diameter = 0 um: must be positive"),
    ("contact", "diameter", "0 um", r"contact\.diameter = 0 um: must be positive"),
    ("capsule", "shear_modulus", "-1 mN/m", r"capsule\.shear_modulus .*>= 0"),
    ("contact", "diameter", "5.0 um", r"contact\.diameter = 5 um must be smaller than the pipette diameter"),
    ("contact", "diameter", "7.0 um", r"contact\.diameter"),
    ("capsule", "volume", "150 um^3", r"capsule\.volume = 150 um\^3 exceeds the largest volume"),
    ("capsule", "reference", "cube", r"capsule\.reference = 'cube'"),
    ("capsule", "area", "nan um^2", r"capsule\.area: value must be finite"),
    ("capsule", "area", float("inf"), r"capsule\.area: value must be finite"),
    ("capsule", "area", True, r"capsule\.area: expected a number"),
    ("solver", "method", "magic", r"solver\.method = 'magic': allowed values"),
    ("solver", "order", 5, r"solver\.order = 5: allowed values are 1, 2, 3, 4"),
    ("solver", "elements", 1, r"solver\.elements = 1: allowed range"),
    ("solver", "tolerance", 0.5, r"solver\.tolerance = 0.5: allowed range"),
    ("solver", "speed", 1, r"unknown key solver\.speed"),
    ("solver", "stability", 0, r"solver\.stability = 0: must be true or false"),
    ("output", "profile", "yes", r"output\.profile = 'yes': must be true or false"),
    ("output", "mesh", "capsule.stl", r"output\.mesh = 'capsule.stl': the file name must end in \.vtu"),
    ("output", "png", "view.jpg", r"output\.png = 'view.jpg': the file name must end in \.png"),
])
def test_bad_input_names_the_key(table, key, value, match):
    with pytest.raises(SceneError, match=match) as info:
        Scene.from_dict(with_value(table, key, value))
    assert "\n" not in str(info.value)


def test_dc_above_dp_is_rejected():
    data = with_value("sphere", "diameter", "2.0 um")
    with pytest.raises(SceneError, match=r"contact\.diameter = 3 um exceeds the sphere diameter 2 um"):
        Scene.from_dict(data)


def test_unknown_table_and_cmc_with_shear():
    with pytest.raises(SceneError, match=r"unknown table \[extra\]"):
        Scene.from_dict({**red_cell(), "extra": {}})
    data = with_value("capsule", "shear_modulus", "6e-3 mN/m")
    data["solver"] = {"method": "cmc"}
    with pytest.raises(SceneError, match=r"solver\.method = \"cmc\".*shear_modulus = 0"):
        Scene.from_dict(data)


def test_bad_files(tmp_path):
    with pytest.raises(SceneError, match="does not exist"):
        Scene.from_toml(tmp_path / "none.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[capsule\narea = 1")
    with pytest.raises(SceneError, match="invalid TOML"):
        Scene.from_toml(bad)


def test_largest_volume_is_the_sphere():
    a = 135.0
    r = math.sqrt(a / (4 * math.pi))
    assert sphere_volume_for_area(a) == pytest.approx(4 / 3 * math.pi * r**3, rel=1e-14)


def test_reference_shapes():
    """Sphere map exact; biconcave disc: area A by construction, volume and r0 against direct
    quadrature of the Evans-Fung formula, derivative against finite differences."""
    import numpy as np
    from scipy.integrate import quad

    sph = SphereReference(10.0)
    r0 = math.sqrt(10.0 / (4 * math.pi))
    a = np.linspace(0, 10, 11)
    np.testing.assert_allclose(sph.radius(a), r0 * np.sin(np.arccos(1 - a / (2 * math.pi * r0**2))), atol=1e-14)
    disc = BiconcaveReference(135.0)
    c0, c1, c2 = 0.207161, 2.002558, -1.122762
    R = disc.disc_radius

    def z(x):
        return 0.5 * R * math.sqrt(max(1 - x * x, 0.0)) * (c0 + c1 * x * x + c2 * x**4)

    vol = 2 * quad(lambda x: 2 * math.pi * R * x * z(x) * R, 0, 1, epsabs=1e-13)[0]
    assert disc.volume() == pytest.approx(vol, rel=1e-10)
    # unscaled Evans-Fung disc (R0 = 3.91 um): about 135 um^2 and 94 um^3 (docs/model.md)
    assert 3.85 < R < 3.95
    assert 90 < disc.volume() < 100
    # cumulative area to x = 0.5 on one face, by quadrature in x, against r0^{-1}
    def dz(x):
        return 0.5 * R * (-x / math.sqrt(1 - x * x) * (c0 + c1 * x * x + c2 * x**4)
                          + math.sqrt(1 - x * x) * (2 * c1 * x + 4 * c2 * x**3)) / R
    a_half = quad(lambda x: 2 * math.pi * R * x * math.sqrt(1 + dz(x) ** 2) * R, 0, 0.5, epsabs=1e-13)[0]
    assert disc.radius(a_half) == pytest.approx(0.5 * R, rel=1e-10)
    assert disc.radius(135.0 - a_half) == pytest.approx(0.5 * R, rel=1e-10)
    a = np.array([5.0, 40.0, 90.0])
    h = 1e-6
    fd = (disc.radius_squared(a + h) - disc.radius_squared(a - h)) / (2 * h)
    np.testing.assert_allclose(disc.d_radius_squared(a), fd, rtol=1e-7)
