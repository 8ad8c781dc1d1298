"""The ``femcapsule`` command line: thin wrappers around the library.

Each ``cmd_*`` parses its options, calls the library and prints; the work is in the library
(:mod:`femcapsule.solve`, :mod:`femcapsule.sequences`, :mod:`femcapsule.fit`,
:mod:`femcapsule.sweep`, :mod:`femcapsule.studies`, :mod:`femcapsule.plotting`, ...), which is
imported inside the commands so that ``femcapsule --help`` stays fast.

Contract: on any error the exit status is 2 and stderr holds one line starting ``error:``
(no traceback). ``--json`` commands print one JSON document on stdout and nothing else.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from .errors import FemcapsuleError, SceneError


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, as for every other error
        raise SceneError(f"{self.prog}: {message}", "arguments")


def _scene(path):
    from .scene import Scene

    return Scene.default() if path is None else Scene.from_toml(path)


def _apply_method(scene, args):
    if getattr(args, "method", None):
        scene = scene.replace(solver={"method": args.method})
    return scene


def parse_values(text: str, key: str) -> list[float]:
    """Values from ``"start:stop:count"`` (``count`` evenly spaced values, both ends included) or
    a comma list ``"3.0,2.5,2.0"`` (a single number is a list of one).

    Returns a list of finite floats in the order given. Raises SceneError naming ``key`` (e.g.
    ``"--contact-diameters"``) for text that is neither form, a count that is not an integer >= 2,
    or a non-finite number.
    """
    if not isinstance(text, str) or not text.strip():
        raise SceneError(f"{key}: expected start:stop:count or a comma list of numbers, got {text!r}", key)
    raw = text.strip()

    def number(piece, what):
        try:
            value = float(piece)
        except ValueError:
            raise SceneError(f"{key}: {what} {piece.strip()!r} is not a number (in {raw!r})", key) from None
        if not math.isfinite(value):
            raise SceneError(f"{key}: {what} {piece.strip()!r} must be finite (in {raw!r})", key)
        return value

    if ":" in raw:
        parts = raw.split(":")
        if len(parts) != 3:
            raise SceneError(f"{key}: a range is start:stop:count (three fields), got {raw!r}", key)
        start, stop = number(parts[0], "start"), number(parts[1], "stop")
        try:
            count = int(parts[2].strip())
        except ValueError:
            raise SceneError(f"{key}: count {parts[2].strip()!r} must be an integer >= 2 (in {raw!r})", key) from None
        if count < 2:
            raise SceneError(f"{key}: count must be an integer >= 2, got {count} (in {raw!r})", key)
        import numpy as np

        return [float(v) for v in np.linspace(start, stop, count)]
    pieces = raw.split(",")
    if any(not p.strip() for p in pieces):
        raise SceneError(f"{key}: empty entry in the comma list {raw!r}", key)
    return [number(p, "value") for p in pieces]


# ---- commands ---------------------------------------------------------------------------
def cmd_run(args) -> int:
    """The main job: solve a scene, print a summary table, write results to a directory."""
    from .outputs import atomic_write_text, csv_text, ensure_output_dir, ensure_parent_writable, json_text
    from .result import summary_table
    from .solve import solve

    scene = _apply_method(_scene(args.scene), args)
    out = ensure_output_dir(args.out or scene.output.directory)
    for key in ("mesh", "png", "profile_png"):
        name = getattr(scene.output, key)
        if name:
            ensure_parent_writable(out / name, f"output.{key}")
    result = solve(scene)
    print(summary_table(result))
    written = []
    if scene.output.summary:
        written.append(atomic_write_text(out / "summary.json", json_text(result.to_dict())))
    if scene.output.profile:
        for i, sol in enumerate(result.solutions):
            name = "profile.csv" if i == 0 else f"profile_{i}.csv"
            written.append(atomic_write_text(out / name, csv_text(sol.profile_table())))
    written += _optional_outputs(scene, result, out)
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


def _optional_outputs(scene, result, out: Path) -> list:
    """Mesh and pictures asked for in the scene's [output] table (primary solution)."""
    written = []
    o = scene.output
    if o.mesh:
        from .export import write_scene

        files = write_scene(result.primary, out / o.mesh, divisions=o.divisions, cell=o.cell)
        written += list(files.values())
    if o.png:
        from .render import render_png

        written.append(render_png(result.primary, out / o.png))
    if o.profile_png:
        from .plotting import profile_png

        written.append(profile_png(result.primary, out / o.profile_png))
    return written


def cmd_solve(args) -> int:
    """Solve a scene; ``--json`` prints the JSON document of the contract."""
    from .outputs import json_text
    from .result import summary_table
    from .solve import solve

    scene = _apply_method(_scene(args.scene), args)
    result = solve(scene)
    if args.json:
        sys.stdout.write(json_text(result.to_dict()))
    else:
        print(summary_table(result))
    return 0


def _solution(result, index):
    if not 0 <= index < len(result.solutions):
        raise SceneError(f"--solution {index}: allowed range 0 to {len(result.solutions) - 1} "
                         f"({len(result.solutions)} equilibria)", "--solution")
    return result.solutions[index]


def cmd_export(args) -> int:
    """Write the revolved capsule (and sphere, pipette beside it) as VTK/XDMF through meshio."""
    from .outputs import ensure_parent_writable
    from .solve import solve

    out = Path(args.out)
    fmt = args.format or out.suffix.lstrip(".").lower()
    if fmt not in ("vtu", "vtk", "xdmf"):
        raise SceneError(f"--format {fmt!r}: allowed values are vtu, vtk, xdmf", "--format")
    if args.divisions < 8:
        raise SceneError(f"--divisions {args.divisions}: allowed range >= 8", "--divisions")
    ensure_parent_writable(out, "--out")
    scene = _apply_method(_scene(args.scene), args)
    eq = _solution(solve(scene), args.solution)
    from .export import write_scene

    files = write_scene(eq, out, fmt=fmt, divisions=args.divisions, cell=args.cell)
    for part, path in files.items():
        print(f"{part}: {path}")
    return 0


def cmd_render(args) -> int:
    """Off-screen 3D picture (pyvista) and/or 2D meridian plot (matplotlib)."""
    from .outputs import ensure_parent_writable
    from .solve import solve

    if not args.png and not args.profile:
        raise SceneError("render: give --png FILE and/or --profile FILE", "--png")
    for key, path in (("--png", args.png), ("--profile", args.profile)):
        if path:
            ensure_parent_writable(path, key)
    scene = _apply_method(_scene(args.scene), args)
    eq = _solution(solve(scene), args.solution)
    if args.png:
        from .render import render_png

        print(f"png: {render_png(eq, args.png)}")
    if args.profile:
        from .plotting import profile_png

        print(f"profile: {profile_png(eq, args.profile)}")
    return 0


def cmd_converge(args) -> int:
    """Convergence study: error against dofs and run time, CSV and two log-log plots."""
    from .outputs import atomic_write_text, csv_text, ensure_output_dir
    from .plotting import plot_convergence
    from .studies import converge, default_settings

    out = ensure_output_dir(args.out)
    scene = _scene(args.scene)
    study = converge(scene, default_settings(quick=args.quick), repeats=args.repeats,
                     reference_elements=256 if args.quick else 1024)
    atomic_write_text(out / "convergence.csv", csv_text(study.table()))
    plot_convergence(study, out / "error_vs_dofs.png", out / "error_vs_time.png")
    print(f"reference: {study.reference_note}")
    print(f"{'method':>9} {'order':>5} {'elements':>8} {'tolerance':>9} {'dofs':>7} {'seconds':>9} "
          f"{'err Pc':>9} {'err L':>9} {'err th_c':>9} {'err tau':>9}")
    for r in study.rows:
        if r["status"] != "ok":
            print(f"{r['method']:>9} {r['order'] or '':>5} {r['elements'] or '':>8} {r['tolerance'] or '':>9} "
                  f"  {r['status']}")
            continue
        print(f"{r['method']:>9} {r['order'] or '':>5} {r['elements'] or '':>8} "
              f"{'' if r['tolerance'] is None else format(r['tolerance'], '.0e'):>9} {r['dofs']:>7} "
              f"{r['seconds']:>9.4f} {r['err_internal_pressure_ratio']:>9.1e} {r['err_length']:>9.1e} "
              f"{r['err_contact_angle']:>9.1e} {r['err_tension']:>9.1e}")
    for k, v in study.orders.items():
        print(f"observed order {k}: {v:.2f}")
    print(f"wrote {out / 'convergence.csv'}, {out / 'error_vs_dofs.png'}, {out / 'error_vs_time.png'}")
    return 0


def cmd_stability(args) -> int:
    """The stability matrix of stiff and extreme cases, as a markdown table."""
    from .outputs import atomic_write_text
    from .studies import is_acceptable, stability, stability_table

    scene = _scene(args.scene)
    if scene.shear_modulus == 0:
        scene = scene.replace(shear_modulus=6e-3)  # the matrix is about the shear solvers
    rows = stability(scene, quick=args.quick, time_limit=args.time_limit)
    table = stability_table(rows)
    print(table)
    bad = [r for r in rows if not is_acceptable(r)]
    print(f"{len(rows)} runs: {len(rows) - len(bad)} converged and verified or refused with a named error, "
          f"{len(bad)} not")
    if args.out:
        atomic_write_text(args.out, table + "\n")
    return 0 if not bad else 1


def cmd_sequence(args) -> int:
    """Follow one equilibrium family as the contact shrinks (or the suction changes)."""
    from .outputs import json_text
    from .sequences import sequence

    scene = _apply_method(_scene(args.scene), args)
    diameters = parse_values(args.contact_diameters, "--contact-diameters")
    suctions = parse_values(args.suctions, "--suctions") if args.suctions else None
    result = sequence(scene, diameters, suctions=suctions, after_end=args.after_end)
    if args.json:
        sys.stdout.write(json_text(result.to_dict()))
    else:
        print(result.summary_table())
    return 0


def cmd_suction_sweep(args) -> int:
    """Tension at the rim against suction at a fixed contact (Berk & Evans Fig. 6)."""
    from .outputs import json_text
    from .sequences import VARIANTS, suction_sweep

    scene = _apply_method(_scene(args.scene), args)
    variants = tuple(v.strip() for v in args.variants.split(",")) if args.variants else VARIANTS
    for v in variants:
        if v not in VARIANTS:
            raise SceneError(f"--variants {v!r}: allowed values are {', '.join(VARIANTS)}", "--variants")
    result = suction_sweep(scene, parse_values(args.suctions, "--suctions"), variants=variants)
    if args.json:
        sys.stdout.write(json_text(result.to_dict()))
    else:
        print(result.summary_table())
    return 0


def _fit_scene(args):
    """The base scene of ``femcapsule fit`` from its options: pipette, sphere, membrane, method.

    The fit varies A and V and reads Dc and Pp from the CSV, so the scene's own area, volume,
    contact and suction are placeholders, chosen only to be a valid scene (a sphere of area
    4 pi Rp^2 half full, Dc = min(Rp, Dp), 10 Pa).
    """
    from .geometry import sphere_volume_for_area
    from .scene import Scene, SolverSettings, parse_quantity

    rp = parse_quantity(args.pipette_radius, "um", "--pipette-radius")
    dp = parse_quantity(args.sphere_diameter, "um", "--sphere-diameter")
    mu = parse_quantity(args.shear_modulus or 0.0, "mN/m", "--shear-modulus")
    area = 4 * math.pi * rp**2
    return Scene(area=area, volume=0.5 * sphere_volume_for_area(area), shear_modulus=mu, pipette_radius=rp,
                 suction=10.0, sphere_diameter=dp, contact_diameter=min(rp, dp), reference=args.reference,
                 solver=SolverSettings(method=args.method or "auto"))


def _fit_options(args) -> dict:
    """The keyword arguments of fit_experiment from the fit options (measurement errors in the
    units of scenes: a number is um or Pa; posterior settings)."""
    from .scene import parse_quantity

    def error(value, unit, key):
        if value is None:
            return None
        number = parse_quantity(value, unit, key)
        if number < 0:
            raise SceneError(f"{key}: a standard deviation must be >= 0, got {value!r}", key)
        return number

    options = {"length_error": error(args.length_error, "um", "--length-error"),
               "contact_error": error(args.contact_error, "um", "--contact-error") or 0.0,
               "suction_error": error(args.suction_error, "Pa", "--suction-error") or 0.0,
               "fit_shear": args.fit_shear}
    if args.posterior:
        options["posterior"] = {"seed": args.seed, "walkers": args.walkers, "steps": args.posterior_steps,
                                "progress": not args.no_progress}
    return options


def cmd_fit(args) -> int:
    """Estimate A and V from a detachment experiment, then analyse every step; always writes
    its files (default directory ./femcapsule-out) and prints every path written."""
    from .fit import fit_experiment
    from .outputs import json_text

    fit = fit_experiment(args.experiment, _fit_scene(args), out=args.out or "femcapsule-out", **_fit_options(args))
    if args.json:
        sys.stdout.write(json_text(fit.to_dict()))
    else:
        print(fit.summary_table())
        print("wrote " + ", ".join(str(p) for p in fit.written))
    return 0


def cmd_fit_batch(args) -> int:
    """Fit every experiment of a directory or glob (in parallel), one table of all cells."""
    from .fitbatch import fit_batch
    from .outputs import json_text

    options = _fit_options(args)
    batch = fit_batch(args.experiments, _fit_scene(args), args.out, workers=args.workers,
                      progress=not args.no_progress, **options)
    if not batch.cells:
        first = batch.failures[0]
        raise FemcapsuleError(f"fit-batch: none of the {len(batch.failures)} experiment(s) could be fitted "
                              f"(failures in {args.out}/batch.json); {first['cell']}: {first['error']}")
    if args.json:
        sys.stdout.write(json_text(batch.to_dict()))
    else:
        print(batch.summary())
        print("wrote " + ", ".join(str(p) for p in batch.written[:3]) + f" and {len(batch.written) - 3} files of the "
              "cells" if len(batch.written) > 3 else "wrote " + ", ".join(str(p) for p in batch.written))
    return 0


def cmd_sweep(args) -> int:
    """``femcapsule sweep SWEEP.toml``: run (or resume) the sweep, print a one-line summary."""
    if args.workers is not None and args.workers < 1:
        raise SceneError(f"--workers {args.workers}: must be >= 1", "--workers")
    from .sweep import load_sweep, run_sweep, summary_line

    spec = load_sweep(args.sweep)
    path = run_sweep(spec, workers=args.workers, scheduler=args.scheduler, resume=not args.restart,
                     progress=not args.no_progress, output=args.out)
    print(summary_line(spec, path))
    return 0


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = _Parser(prog="femcapsule", description="Mechanics of micropipette adhesion experiments: equilibrium "
                     "shapes, tensions, contact angle and fracture energy of an aspirated capsule on a sphere.")
    parser.add_argument("--version", action="version", version=f"femcapsule {__version__}")
    sub = parser.add_subparsers(dest="command", parser_class=_Parser, metavar="COMMAND")
    methods = ("auto", "cmc", "fe", "shooting", "bvp")

    p = sub.add_parser("run", help="solve a scene (default: the embedded red-cell scene), print a table, write results")
    p.add_argument("scene", nargs="?", help="TOML scene file (default: embedded default scene)")
    p.add_argument("--out", help="output directory (default: [output] directory, else ./femcapsule-out)")
    p.add_argument("--method", choices=methods, help="override [solver] method")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("solve", help="solve a scene and print the equilibria (table, or JSON with --json)")
    p.add_argument("scene", help="TOML scene file")
    p.add_argument("--json", action="store_true", help="print one JSON document on stdout")
    p.add_argument("--method", choices=methods, help="override [solver] method")
    p.set_defaults(func=cmd_solve)

    p = sub.add_parser("sweep", help="solve every point of a sweep file into a resumable CSV table")
    p.add_argument("sweep", help="TOML sweep file (base scene + [sweep] grid or points)")
    p.add_argument("--workers", type=int, help="local processes (default: [sweep] workers, else automatic: 1 for "
                   "a small fluid sweep, else the CPU count)")
    p.add_argument("--scheduler", help="address of a Dask scheduler, e.g. tcp://127.0.0.1:8786")
    p.add_argument("--out", help="result table (default: [sweep] output)")
    p.add_argument("--restart", action="store_true", help="discard an existing table instead of resuming it")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("export", help="write the revolved 3D capsule, sphere and pipette (VTK/XDMF via meshio)")
    p.add_argument("scene", nargs="?", help="TOML scene file (default: embedded default scene)")
    p.add_argument("--out", required=True, help="capsule file; sphere and pipette go beside it")
    p.add_argument("--format", choices=("vtu", "vtk", "xdmf"), help="default: from the file suffix")
    p.add_argument("--divisions", type=int, default=64, help="azimuthal divisions (default 64)")
    p.add_argument("--cell", choices=("quad", "triangle"), default="quad")
    p.add_argument("--solution", type=int, default=0, help="which equilibrium (0 = primary)")
    p.add_argument("--method", choices=methods, help="override [solver] method")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("render", help="render the scene off-screen to PNG (pyvista) and/or plot the meridian")
    p.add_argument("scene", nargs="?", help="TOML scene file (default: embedded default scene)")
    p.add_argument("--png", help="3D picture, capsule coloured by tension")
    p.add_argument("--profile", help="2D meridian plot (matplotlib)")
    p.add_argument("--solution", type=int, default=0, help="which equilibrium (0 = primary)")
    p.add_argument("--method", choices=methods, help="override [solver] method")
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("converge", help="convergence study: error against dofs and run time for every method")
    p.add_argument("scene", nargs="?", help="TOML scene file (default: embedded default scene)")
    p.add_argument("--out", default="convergence", help="output directory (default ./convergence)")
    p.add_argument("--quick", action="store_true", help="a small study (for tests)")
    p.add_argument("--repeats", type=int, default=3, help="timing repeats, median reported")
    p.set_defaults(func=cmd_converge)

    p = sub.add_parser("stability", help="the matrix of stiff and extreme cases for every method")
    p.add_argument("scene", nargs="?", help="base scene (default: embedded; mu = 6e-3 mN/m if fluid)")
    p.add_argument("--quick", action="store_true", help="a smaller matrix (for CI)")
    p.add_argument("--time-limit", type=float, default=60.0, help="seconds per run before it is stopped")
    p.add_argument("--out", help="also write the markdown table to this file")
    p.set_defaults(func=cmd_stability)

    p = sub.add_parser("sequence", help="follow one equilibrium family as the contact shrinks (Berk & Evans Fig. 4)")
    p.add_argument("scene", nargs="?", help="TOML scene file (default: embedded default scene)")
    p.add_argument("--contact-diameters", required=True,
                   help="um: start:stop:count (ends included) or a comma list, e.g. 4.5:1.0:40")
    p.add_argument("--suctions", help="Pa, one per contact (same syntax); default: the scene's suction")
    p.add_argument("--after-end", choices=("stop", "restart"), default="stop",
                   help="when the family ends: stop, or start a new family at the next feasible step")
    p.add_argument("--method", choices=methods, help="override [solver] method")
    p.add_argument("--json", action="store_true", help='print {"steps": [...], "events": [...]} on stdout')
    p.set_defaults(func=cmd_sequence)

    p = sub.add_parser("suction-sweep", help="tension at the rim against suction at a fixed contact (Berk & Evans Fig. 6)")
    p.add_argument("scene", nargs="?", help="TOML scene file with shear_modulus > 0 (default: embedded)")
    p.add_argument("--suctions", required=True, help="Pa: start:stop:count or a comma list, e.g. 2:40:20")
    p.add_argument("--variants", help="comma list of full, fluid, pressureless (default: all three)")
    p.add_argument("--method", choices=methods, help="override [solver] method for the shear variants")
    p.add_argument("--json", action="store_true", help="print the sweep document on stdout")
    p.set_defaults(func=cmd_suction_sweep)

    def fit_arguments(p):
        p.add_argument("--pipette-radius", required=True, help='e.g. "2.5 um" (a number: um)')
        p.add_argument("--sphere-diameter", required=True, help='e.g. "6.0 um" (a number: um)')
        p.add_argument("--shear-modulus", help='e.g. "6e-3 mN/m" for the full model (default: fluid model)')
        p.add_argument("--fit-shear", action="store_true", help="also fit the shear modulus (from --shear-modulus)")
        p.add_argument("--reference", choices=("sphere", "biconcave"), default="sphere")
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

    p = sub.add_parser("fit", help="estimate area and volume from a detachment experiment CSV, analyse each step "
                       "with standard errors")
    p.add_argument("experiment", help="CSV with columns suction_<unit>, contact_diameter_um, length_um (optional "
                   "error columns)")
    fit_arguments(p)
    p.add_argument("--out", help="directory for the results CSV, JSON and plots (default ./femcapsule-out)")
    p.set_defaults(func=cmd_fit)

    p = sub.add_parser("fit-batch", help="fit many experiments (cells) in parallel: one table, pooled w_f plot")
    p.add_argument("experiments", help="a directory of experiment CSVs or a glob, e.g. 'cells/*.csv'")
    fit_arguments(p)
    p.add_argument("--out", required=True, help="directory: cells.csv, batch.json, fracture_pooled.png, one "
                   "subdirectory per cell")
    p.add_argument("--workers", type=int, help="local processes (default: the CPU count)")
    p.set_defaults(func=cmd_fit_batch)
    return parser


def main(argv=None) -> int:
    """Entry point of the ``femcapsule`` script; returns the exit status."""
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
