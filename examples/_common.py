"""Shared bits of the figure scripts: command line, figure creation, the paper's parameter sets."""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

from femcapsule import Scene
from femcapsule.plotting import new_figure  # noqa: F401  (Agg canvas, no pyplot)
from femcapsule.plotting import save_figure  # noqa: F401  (atomic PNG write)
from femcapsule.outputs import ensure_output_dir

RED_CELL_SHEAR_MODULUS = 6e-3  # mN/m (seed: mu ~ 6e-3 dyn/cm)


def arguments(description: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--out", default="figures", help="output directory (default ./figures)")
    parser.add_argument("--quick", action="store_true", help="few points (for tests); same code path")
    args = parser.parse_args()
    args.out = ensure_output_dir(args.out)
    # the FE solver warns about ill-conditioned bordered systems near folds; the results are checked
    warnings.simplefilter("ignore")
    return args


def seed_scene(area=135.0, volume=130.0, pipette_diameter=5.0, sphere_diameter=6.0, shear_modulus=0.0,
               contact_diameter=3.0, suction=10.0) -> Scene:
    """A scene from the paper's parameter table (docs/model.md), lengths in um, suction in Pa."""
    return Scene.default().replace(
        area=area, volume=volume, pipette_radius=pipette_diameter / 2, sphere_diameter=sphere_diameter,
        shear_modulus=shear_modulus, contact_diameter=contact_diameter, suction=suction,
        solver={"method": "auto", "variant": "full"}, source="<paper parameter set>")


def done(path: Path) -> None:
    print(f"wrote {path}")
    sys.stdout.flush()
