"""The ``femcapsule`` command line: the parser, its help texts and the entry point :func:`main`.

What each command does is in :mod:`femcapsule.commands` (``cmd_*``: parse its options, call the
library, print); the library is imported inside the commands so that ``femcapsule --help`` stays fast.

Contract: on any error the exit status is 2 and stderr holds one line starting ``error:``
(no traceback). ``--json`` commands print one JSON document on stdout and nothing else. Exit
status (:data:`EXIT_STATUS`, in every command's ``--help``): 0 success, 2 an error, 130
interrupted; ``stability --strict`` also exits 1 when a run is neither verified nor a named
error. Long commands show progress on stderr (tqdm).
"""

from __future__ import annotations

import argparse
import json
import sys

from .commands import (cmd_converge, cmd_export, cmd_fit, cmd_fit_batch, cmd_map, cmd_render, cmd_run,
                       cmd_sequence, cmd_solve, cmd_stability, cmd_suction_sweep, cmd_sweep)
from .commands import parse_values  # noqa: F401 - part of this module's interface (tests, scripts)
from .errors import FemcapsuleError, SceneError


EXIT_STATUS = ("exit status: 0 success; 2 an error, with one line starting 'error:' on stderr (bad input, no "
               "equilibrium, no convergence, a missing optional package, an internal error); 130 interrupted")


STABILITY_EXIT_STATUS = ("exit status: 0 the study completed, whatever its runs found (the summary says what); 1 "
                         "only with --strict, when some run is neither verified nor a named error (a time limit, an "
                         "internal error, a disagreement between methods); 2 an error (one line starting 'error:'); "
                         "130 interrupted")


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Descriptions and epilogs wrapped paragraph by paragraph (indented lines kept as written);
    ``(default: ...)`` after every option that has a default worth showing (not None, not False)."""

    def _fill_text(self, text, width, indent):
        import textwrap

        out = []
        for paragraph in text.split("\n\n"):
            lines = paragraph.splitlines()
            head = [ln for ln in lines if not ln.startswith("  ")]
            if len(head) == len(lines):
                out.append(textwrap.fill(" ".join(lines), width, initial_indent=indent, subsequent_indent=indent))
            else:
                out.append("\n".join(indent + ln for ln in lines))
        return "\n\n".join(out)

    def _get_help_string(self, action):
        text = action.help or ""
        if "%(default)" in text or action.default in (None, False, argparse.SUPPRESS) or not action.option_strings:
            return text
        return text + " (default: %(default)s)"


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", _HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message):  # one line, exit 2, as for every other error
        raise SceneError(f"{self.prog}: {message}", "arguments")


def _output_keys_epilog() -> str:
    from .scene import OUTPUT_KEYS, OutputSettings

    defaults = OutputSettings()
    lines = ["the scene's [output] table (every key optional; file names relative to the directory):"]
    for key, rule in OUTPUT_KEYS.items():
        shown = ", ".join(json.dumps(v) for v in rule) if isinstance(rule, tuple) else rule
        default = getattr(defaults, key)
        default = str(default).lower() if isinstance(default, bool) else json.dumps(default)
        lines.append(f"  {key:<12} {shown} (default {default})")
    return "\n".join(lines)


def _add(sub, name, summary, description, epilog="", exit_status=EXIT_STATUS):
    """A subcommand with its one-line summary (in ``femcapsule --help``), its description and the
    exit status in its own ``--help``."""
    return sub.add_parser(name, help=summary, description=description,
                          epilog=(epilog + "\n\n" if epilog else "") + exit_status)


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = _Parser(prog="femcapsule", description="Mechanics of micropipette adhesion experiments: equilibrium "
                     "shapes, tensions, contact angle and fracture energy of an aspirated capsule on a sphere.",
                     epilog="Every command takes --help. SCENE defaults to the embedded red-cell scene. Values "
                     "take units (\"2.5um\", \"100dyn/cm^2\"); plain numbers are in um, um^2, um^3, Pa, mN/m.\n\n"
                     + EXIT_STATUS)
    parser.add_argument("--version", action="version", version=f"femcapsule {__version__}")
    sub = parser.add_subparsers(dest="command", parser_class=_Parser, metavar="COMMAND")
    methods = ("auto", "cmc", "fe", "shooting", "bvp")
    method_help = "override [solver] method (auto: exact fluid solution for mu = 0, finite elements otherwise)"
    scene_help = "TOML scene file (default: the embedded red-cell scene)"

    p = _add(sub, "run", "solve a scene (default: the embedded red-cell scene), print a table, write results",
             "Solve a scene and write its results: the summary table of every equilibrium on stdout, "
             "summary.json and profile.csv (profile_1.csv, ... for further equilibria), and the mesh and "
             "pictures the scene's [output] table asks for.", _output_keys_epilog())
    p.add_argument("scene", nargs="?", help=scene_help)
    p.add_argument("--out", help="output directory (default: the scene's [output] directory, else ./femcapsule-out)")
    p.add_argument("--method", choices=methods, help=method_help)
    p.set_defaults(func=cmd_run)

    p = _add(sub, "solve", "solve a scene and print the equilibria (table, or JSON with --json)",
             "Solve a scene and print every equilibrium, the primary first (the stable one of lowest "
             "energy), as a table or, with --json, as one JSON document on stdout (keys: README, 'JSON output').")
    p.add_argument("scene", help="TOML scene file")
    p.add_argument("--json", action="store_true", help="print one JSON document on stdout and nothing else")
    p.add_argument("--method", choices=methods, help=method_help)
    p.set_defaults(func=cmd_solve)

    p = _add(sub, "sweep", "solve every point of a sweep file into a resumable CSV table",
             "Solve every point of a sweep file (a base scene and a [sweep] grid or list of points) into one "
             "CSV table, written in durable batches. Running the same command again resumes an interrupted "
             "sweep: it says how many points are done and computes only the missing ones.")
    p.add_argument("sweep", help="TOML sweep file (base scene + [sweep] grid or points)")
    p.add_argument("--workers", type=int, help="local processes (default: [sweep] workers, else automatic: 1 for "
                   "a small fluid sweep, else the CPU count)")
    p.add_argument("--scheduler", help="address of a Dask scheduler, e.g. tcp://127.0.0.1:8786 (extra [parallel])")
    p.add_argument("--out", help="result table (default: [sweep] output)")
    p.add_argument("--restart", action="store_true", help="discard an existing table instead of resuming it")
    p.add_argument("--no-progress", action="store_true", help="no progress bar or resume message on stderr")
    p.set_defaults(func=cmd_sweep)

    p = _add(sub, "export", "write the revolved 3D capsule, sphere and pipette (VTK/XDMF via meshio)",
             "Revolve the meridian of an equilibrium into a closed 3D surface in micrometres (point data: "
             "tensions, stretches, region, arc length) and write it with the test sphere and the pipette "
             "beside it (<name>_sphere.<ext>, <name>_pipette.<ext>). Needs the extra [export]: "
             "pip install \"femcapsule[export]\".")
    p.add_argument("scene", nargs="?", help=scene_help)
    p.add_argument("--out", required=True, help="capsule file (.vtu, .vtk, .xdmf); sphere and pipette go beside it")
    p.add_argument("--format", choices=("vtu", "vtk", "xdmf"), help="file format (default: from the suffix of --out)")
    p.add_argument("--divisions", type=int, default=64, help="azimuthal divisions (>= 8)")
    p.add_argument("--cell", choices=("quad", "triangle"), default="quad", help="cell type of the meshes")
    p.add_argument("--solution", type=int, default=0, help="which equilibrium (0 = primary)")
    p.add_argument("--method", choices=methods, help=method_help)
    p.set_defaults(func=cmd_export)

    p = _add(sub, "render", "render the scene off-screen to PNG (pyvista) and/or plot the meridian",
             "Draw an equilibrium: --png an off-screen 3D picture, capsule coloured by its meridional tension "
             "(needs the extra [render]: pip install \"femcapsule[render]\", and an OpenGL library, see the "
             "README's Install); --profile the meridian in 2D (matplotlib, no extra).")
    p.add_argument("scene", nargs="?", help=scene_help)
    p.add_argument("--png", help="3D picture, capsule coloured by tension")
    p.add_argument("--profile", help="2D meridian plot (matplotlib)")
    p.add_argument("--solution", type=int, default=0, help="which equilibrium (0 = primary)")
    p.add_argument("--method", choices=methods, help=method_help)
    p.set_defaults(func=cmd_render)

    p = _add(sub, "converge", "convergence study: error against dofs and run time for every method",
             "Measure every method's error and run time on a scene against a fine reference (FE P1 and P2 "
             "over element counts, shooting and solve_bvp over tolerances); write convergence.csv and two "
             "work-precision plots (error_vs_dofs.png, error_vs_time.png). Progress on stderr.")
    p.add_argument("scene", nargs="?", help=scene_help)
    p.add_argument("--out", default="convergence", help="output directory")
    p.add_argument("--quick", action="store_true", help="a small study (for tests)")
    p.add_argument("--repeats", type=int, default=3, help="timing repeats per setting; the fastest is reported")
    p.set_defaults(func=cmd_converge)

    p = _add(sub, "stability", "the matrix of stiff and extreme cases for every method",
             "Run every shear method (fe, shooting, bvp) on the matrix of stiff and extreme cases built around "
             "the scene; each run either converges and is checked against an independent method, or ends in "
             "a named error that says why. Prints the markdown table and a summary of what the study found. "
             "Progress on stderr.",
             exit_status=STABILITY_EXIT_STATUS)
    p.add_argument("scene", nargs="?", help="base scene (default: the embedded scene; mu = 6e-3 mN/m if fluid)")
    p.add_argument("--quick", action="store_true", help="a smaller matrix (for CI)")
    p.add_argument("--time-limit", type=float, default=60.0, help="seconds per run before it is stopped")
    p.add_argument("--out", help="also write the markdown table to this file")
    p.add_argument("--strict", action="store_true",
                   help="exit 1 if some run is neither converged and verified nor a named error")
    p.set_defaults(func=cmd_stability)

    p = _add(sub, "sequence", "follow one equilibrium family as the contact shrinks (Berk & Evans Fig. 4)",
             "Follow one equilibrium family as the contact shrinks (and the suction changes, with --suctions): "
             "every step's equilibrium, where the family ends and why.")
    p.add_argument("scene", nargs="?", help=scene_help)
    p.add_argument("--contact-diameters", required=True,
                   help="contact diameters, um: start:stop:count (ends included) or a comma list; each value may "
                   "carry a unit, e.g. 4.5:1.0:40, 4.5um:1um:40, 3um,2.5um")
    p.add_argument("--suctions", help="suction pressures, Pa, one per contact (same syntax, e.g. 100dyn/cm^2,"
                   "200dyn/cm^2); default: the scene's suction")
    p.add_argument("--after-end", choices=("stop", "restart"), default="stop",
                   help="when the family ends: stop, or start a new family at the next feasible step")
    p.add_argument("--method", choices=methods, help=method_help)
    p.add_argument("--json", action="store_true", help='print {"steps": [...], "events": [...]} on stdout')
    p.set_defaults(func=cmd_sequence)

    p = _add(sub, "suction-sweep", "tension at the rim against suction at a fixed contact (Berk & Evans Fig. 6)",
             "The tension at the contact perimeter against the suction at the scene's fixed contact, for the "
             "full solution with shear (fixed volume), the fully pressurized fluid solution and the "
             "pressure-less bound (Pc = 0), each followed as one family along the suctions.")
    p.add_argument("scene", nargs="?", help="TOML scene file with shear_modulus > 0 (default: the embedded scene)")
    p.add_argument("--suctions", required=True, help="suction pressures, Pa: start:stop:count or a comma list; "
                   "each value may carry a unit, e.g. 2:40:20, 20dyn/cm^2:400dyn/cm^2:20")
    p.add_argument("--variants", help="comma list of full, fluid, pressureless (default: all three)")
    p.add_argument("--method", choices=methods, help="override [solver] method for the shear variants")
    p.add_argument("--json", action="store_true", help="print the sweep document on stdout")
    p.set_defaults(func=cmd_suction_sweep)

    p = _add(sub, "map", "every family of equilibria over a range of one scene parameter, through folds",
             "Follow every family of equilibria that crosses a range of one scene parameter (seeds: exact fluid "
             "equilibria on a grid, continued in the shear modulus), through its folds to its ends; write "
             "map.csv, map.json and map.png.")
    p.add_argument("scene", nargs="?", help=scene_help)
    p.add_argument("--vary", required=True,
                   help="KEY=START:STOP[:COUNT], units as in scenes, e.g. contact.diameter=4.5:1.0 or "
                        "capsule.volume=120um^3:135um^3:24 (keys: contact.diameter, sphere.diameter, capsule.volume, "
                        "capsule.area, capsule.shear_modulus, pipette.suction)")
    p.add_argument("--method", choices=("cmc", "fe"), help="default: cmc for a fluid membrane, fe with shear")
    p.add_argument("--out", help="output directory (default: [output] directory, else ./femcapsule-out)")
    p.add_argument("--no-verify", action="store_true", help="skip the shooting check of every FE equilibrium")
    p.set_defaults(func=cmd_map)

    def fit_arguments(p):
        p.add_argument("--pipette-radius", required=True, help='e.g. "2.5 um" (a number: um)')
        p.add_argument("--sphere-diameter", required=True, help='e.g. "6.0 um" (a number: um)')
        p.add_argument("--shear-modulus", help='e.g. "6e-3 mN/m" for the full model (default: fluid model)')
        p.add_argument("--fit-shear", action="store_true", help="also fit the shear modulus (from --shear-modulus)")
        p.add_argument("--reference", choices=("sphere", "biconcave"), default="sphere",
                       help="stress-free shape of the full model (default: sphere)")
        p.add_argument("--method", choices=methods, help="solver for the full model")
        p.add_argument("--length-error", help='standard deviation of L, e.g. "0.03 um" (default: estimated from '
                       'the residuals; a length_error_um column sets it per row)')
        p.add_argument("--contact-error", help='standard deviation of Dc, e.g. "0.02 um" (default 0; column '
                       'contact_error_um)')
        p.add_argument("--suction-error", help='standard deviation of Pp, e.g. "0.5 Pa" (default 0; column '
                       'suction_error_Pa)')
        p.add_argument("--posterior", action="store_true", help="MCMC posterior of the parameters (emcee): "
                       "credible intervals of every step and a corner plot")
        p.add_argument("--seed", type=int, help="random seed of the posterior (reproducible)")
        p.add_argument("--walkers", type=int, default=16, help="posterior walkers (default 16)")
        p.add_argument("--posterior-steps", type=int, default=500, help="posterior steps per walker (default 500)")
        p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
        p.add_argument("--json", action="store_true", help="print the fit document on stdout")

    p = _add(sub, "fit", "estimate area and volume from a detachment experiment CSV, analyse each step",
             "Fit the capsule's area and volume to a detachment experiment (a CSV of suction, contact diameter "
             "and length per step, optionally their standard deviations), then give every step its tension, "
             "contact angle and fracture energy with standard errors (delta method; --posterior: MCMC).")
    p.add_argument("experiment", help="CSV with columns suction_<unit>, contact_diameter_um, length_um (optional "
                   "error columns)")
    fit_arguments(p)
    p.add_argument("--out", help="directory for the results CSV, JSON and plots (default ./femcapsule-out)")
    p.set_defaults(func=cmd_fit)

    p = _add(sub, "fit-batch", "fit many experiments (cells) in parallel: one table, pooled w_f plot",
             "Fit every experiment CSV of a directory or glob as `fit` does, in parallel processes; write one "
             "table of every cell and step, batch.json, the pooled fracture-energy plot and a folder per cell.")
    p.add_argument("experiments", help="a directory of experiment CSVs or a glob, e.g. 'cells/*.csv'")
    fit_arguments(p)
    p.add_argument("--out", required=True, help="directory: cells.csv, batch.json, fracture_pooled.png, one "
                   "subdirectory per cell")
    p.add_argument("--workers", type=int, help="local processes (default: the CPU count)")
    p.set_defaults(func=cmd_fit_batch)
    return parser


def main(argv=None) -> int:
    """Entry point of the ``femcapsule`` script; returns the exit status."""
    import warnings

    from .errors import MeshRefinementWarning

    # the summary table and the JSON say when the FE mesh was refined: no warning line on stderr
    warnings.filterwarnings("ignore", category=MeshRefinementWarning)
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        if not getattr(args, "func", None):
            parser.print_help()
            return 2
        return args.func(args)
    except FemcapsuleError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
    except Exception as exc:  # a bug: still one line, no traceback, but say so
        print(f"error: internal error ({type(exc).__name__}: {exc}); please report it", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
