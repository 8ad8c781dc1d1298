"""Shared bits of the figure scripts: command line, figure creation, progress, the strip of
contacts (or suctions) without an equilibrium, the paper's parameter sets."""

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
UM = "\u00b5m"  # the micro sign in labels


def progress(items, desc: str, unit: str = "curve"):
    """A tqdm progress bar on stderr over the figure's units of work."""
    from tqdm import tqdm

    items = list(items)
    return tqdm(items, desc=desc, unit=unit, file=sys.stderr, leave=False, dynamic_ncols=True)


def axes_with_strip(fig, spec, rows: int):
    """A data axes with a thin strip below it sharing its x axis (``rows`` rows): the strip marks
    where there is no equilibrium, so that no marker on the data axes reads as a data point.
    ``spec``: a SubplotSpec (e.g. ``fig.add_gridspec(1, 1)[0]``). Returns (axes, strip)."""
    grid = spec.subgridspec(2, 1, height_ratios=[1.0, 0.07 * rows + 0.06], hspace=0.12)
    ax = fig.add_subplot(grid[0])
    strip = fig.add_subplot(grid[1], sharex=ax)
    ax.tick_params(labelbottom=False)
    return ax, strip


def draw_missing(strip, rows, title="no equilibrium found at"):
    """Mark ``rows`` = [(label, xs, color), ...] in the strip: one row of ticks per label."""
    for k, (label, xs, color) in enumerate(rows):
        strip.plot(xs, [k] * len(xs), "|", color=color, ms=7, mew=1.4)
    strip.set_yticks(range(len(rows)), [label for label, _, _ in rows], fontsize=6)
    strip.set_ylim(len(rows) - 0.4, -0.6)
    strip.tick_params(axis="y", length=0)
    strip.set_title(title, fontsize=7, loc="left", pad=3, color="0.3")
    for side in ("top", "right"):
        strip.spines[side].set_visible(False)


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
