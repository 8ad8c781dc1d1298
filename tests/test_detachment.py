"""Detachment sequences with shear followed by pseudo-arclength continuation (femcapsule.detachment).

References: the fold located by the FE family continuation (tests/test_maps.py converges it with the
mesh), fresh solves of each step's scene, and the continuity of the family.
"""

import numpy as np
import pytest

from femcapsule import Scene, solve
from femcapsule.sequences import sequence

FIG1 = Scene.default().replace(area=135.0, volume=115.0, pipette_radius=2.3, sphere_diameter=6.56,
                               contact_diameter=4.4)


def test_fold_is_an_event_not_a_convergence_failure():
    """The Fig. 1 cell from 4.4 um down: two steps on the family, then the fold near 4.2165 um is
    the end event, named as such, and every later step says so (issue 15, reproduction 2)."""
    result = sequence(FIG1, list(np.linspace(4.4, 4.0, 5)), method="fe")
    statuses = [s.status for s in result.steps]
    assert statuses[:2] == ["ok", "ok"]
    ends = [e for e in result.events if e["type"] == "end"]
    assert len(ends) == 1 and ends[0]["kind"] == "fold"
    assert ends[0]["contact_diameter_um"] == pytest.approx(4.2164964, abs=1e-5)
    assert "the family turns back" in ends[0]["message"] and "detachment jumps" in ends[0]["message"]
    assert all(s.startswith("ended: fold at Dc = 4.2165") for s in statuses[2:])
    assert not any("did not converge" in s for s in statuses)


def test_sequence_with_shear_is_one_family_through_its_steep_stretch():
    """The default cell from 3.4 um to 1.0 um: every step is on the one family (P_c rises steeply
    between 1.27 and 1.18 um, issue 15 reproduction 3, without an event), and each step equals a
    fresh solve of its scene to 1e-6 (the fresh solve reaching it by its wider search where the
    fluid capsule has no equilibrium)."""
    diameters = list(np.linspace(3.4, 1.0, 9))
    result = sequence(Scene.default(), diameters, method="fe")
    assert all(s.ok for s in result.steps)
    assert [e["type"] for e in result.events] == ["start"]
    for step in result.steps[::4]:
        fresh = solve(Scene.default().replace(contact_diameter=step.contact_diameter)).primary
        assert step.equilibrium.internal_pressure_ratio == pytest.approx(fresh.internal_pressure_ratio, rel=1e-6)
    pcs = [s.equilibrium.internal_pressure_ratio for s in result.steps]
    assert all(b > a for a, b in zip(pcs[2:], pcs[3:]))   # P_c rises monotonically as the contact shrinks
