"""femcapsule.families: the one reading of how a family ends, on synthetic paths with known ends."""

from femcapsule import families
from femcapsule.families import classify_end


def test_seal_lost_between_two_points_is_interpolated():
    # Lcyl from 0.2 to -0.1 between mu = 0.2 and 0.4: the seal is lost at mu = 0.2 + 0.2 * 2/3
    end = classify_end([(0.0, 1.6, 0.3), (0.2, 1.4, 0.2), (0.4, 1.0, -0.1)], 0.48)
    assert end.kind == families.CANNOT_SEAL and abs(end.at - 0.2 - 0.2 * 2 / 3) < 1e-15
    assert "cannot seal" in end.message and "mu ~ 0.3333" in end.message


def test_vanishing_tension_is_extrapolated_in_sqrt():
    # P_c + 1 = (3 - mu)**2 / 4: sqrt(P_c + 1) is linear and vanishes at mu = 3 exactly
    pts = [(mu, (3 - mu) ** 2 / 4 - 1, 1.0) for mu in (2.0, 2.2)]
    end = classify_end(pts, 40.0)
    assert end.kind == families.TENSION_VANISHES and abs(end.at - 3.0) < 1e-12
    assert "vanishes (Pc/Pp -> -1) at mu ~ 3 " in end.message
    assert classify_end(pts, 2.9) is None  # the target lies before the end: no verdict
    assert classify_end([(0.0, 2.0, 1.0), (0.1, 1.9, 1.0)], 1.0) is None  # far from the end


def test_stalled_path_near_the_ends():
    # sqrt(P_c + 1) falls from 1 to 0.5 between mu = 0 and 1: the tension vanishes at mu = 2,
    # visible (P_c + 1 = 0.25 is above tension_end) only when the path stalled beyond it
    pts = [(0.0, 0.0, 1.0), (1.0, -0.75, 1.0)]
    assert classify_end(pts, 10.0, tension_end=0.1) is None
    end = classify_end(pts, 10.0, stalled_at=2.5, tension_end=0.1)
    assert end.kind == families.TENSION_VANISHES and abs(end.at - 2.0) < 1e-12
    # Lcyl 0.3 -> 0.1 between mu 0 and 1: extrapolated zero at 1.5, before the stalled step at 1.6
    seal = classify_end([(0.0, 1.0, 0.3), (1.0, 1.0, 0.1)], 10.0, stalled_at=1.6, rp_um=2.5)
    assert seal.kind == families.CANNOT_SEAL and abs(seal.at - 1.5) < 1e-12 and "0.25 um" in seal.message
    assert classify_end([(0.0, 1.0, 0.3), (1.0, 1.0, 0.1)], 10.0, stalled_at=1.2) is None


def test_ties_give_no_division_by_zero():
    """Equal pressures, values or cylinder lengths on a path (repeated points) give no slope."""
    assert classify_end([(0.5, -0.9, 0.2), (0.5, -0.9, 0.2)], 1.0, stalled_at=0.6) is None
    assert classify_end([(0.4, -0.9, 0.2), (0.5, -0.9, 0.2)], 1.0, stalled_at=0.6) is None
    assert classify_end([(0.5, -0.8, 0.2), (0.5, -0.9, 0.1)], 1.0, stalled_at=0.6) is None


def test_prescribed_pressure_has_no_tension_rule():
    assert classify_end([(0.0, None, 1.0), (0.1, None, 1.0)], 1.0, stalled_at=0.2) is None


def test_error_carries_the_end():
    end = families.fold(0.3, families.MU)
    exc = end.error()
    assert exc.family_end is end and str(exc) == end.message
