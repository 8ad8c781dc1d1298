"""Shared scenes and helpers of the test suite.

The red cell of the embedded default scene (Berk & Evans 1991, Fig. 6b: A = 135 um^2,
V = 130 um^3, a 2.5 um pipette at 10 Pa, a 6 um sphere, a 3 um contact), as a *fluid* membrane
(mu = 0, so the exact solver applies) in each form the tests need:

* :data:`RED_CELL_TOML`: the scene file text; :func:`red_cell` the same as the nested dict of
  ``Scene.from_dict``, with changes;
* :data:`FLUID_RED_CELL`: ``Scene.default()`` with shear modulus 0;
* :func:`red_cell_problem`: the dimensionless Problem (lengths / Rp) without the bending check.

Test modules import them by name: ``from .conftest import red_cell``.

Hypothesis keeps its constants cache out of the working tree (see below).
"""

from __future__ import annotations

import copy
import os
import tempfile
import tomllib

from hypothesis.configuration import set_hypothesis_home_dir

from femcapsule import Scene
from femcapsule.geometry import Problem

if not os.environ.get("HYPOTHESIS_STORAGE_DIRECTORY"):
    # the fuzz tests use database=None, but hypothesis >= 6.131 still caches the constants it
    # collects from the source in ./.hypothesis/constants: send that to a temporary directory
    set_hypothesis_home_dir(tempfile.mkdtemp(prefix="femcapsule-hypothesis-"))

RED_CELL_TOML = """\
[capsule]
area = "135 um^2"
volume = "130 um^3"
shear_modulus = "0 mN/m"
reference = "sphere"
[pipette]
radius = "2.5 um"
suction = "100 dyn/cm^2"
[sphere]
diameter = "6.0 um"
[contact]
diameter = "3.0 um"
"""
_RED_CELL = tomllib.loads(RED_CELL_TOML)


def red_cell(**changes) -> dict:
    """A fresh copy of the fluid red cell's tables (``Scene.from_dict`` input) with changes.

    Each change is ``table__key=value`` (e.g. ``capsule__area="1 um^2"``): the value is set,
    adding the table if needed; ``None`` removes the key instead.
    """
    data = copy.deepcopy(_RED_CELL)
    for dotted, value in changes.items():
        table, key = dotted.split("__")
        if value is None:
            data[table].pop(key)
        else:
            data.setdefault(table, {})[key] = value
    return data


# the default scene as a fluid membrane (shear modulus 0: the exact solver "cmc" applies)
FLUID_RED_CELL = Scene.default().replace(shear_modulus=0.0)

RED_CELL_RP = 2.5  # um
# the red cell's shear modulus 6e-3 mN/m in tension units Pp Rp / 2: mu = 2 mu_dim / (Pp Rp)
RED_CELL_MU = 2 * 6e-3 / (10 * 2.5 * 1e-3)


def red_cell_problem(**changes) -> Problem:
    """The red cell as a dimensionless Problem: A / Rp^2, V / Rp^3, rc = Dc / (2 Rp) = 0.6,
    Rs = Dp / (2 Rp) = 1.2; fluid (mu = 0) and no bending threshold unless ``changes`` say
    otherwise (``mu=RED_CELL_MU`` for the red cell's shear)."""
    fields = dict(area=135 / 6.25, volume=130 / 15.625, contact_radius=0.6, sphere_radius=1.2, mu=0.0,
                  pipette_radius_um=RED_CELL_RP, suction_Pa=10)
    fields.update(changes)
    return Problem(**fields)
