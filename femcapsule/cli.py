"""The ``femcapsule`` command line: thin wrappers around the library.

Each ``cmd_*`` parses its options, calls the library and prints; the work is in the library
(:mod:`femcapsule.solve`, :mod:`femcapsule.sequences`, :mod:`femcapsule.fit`,
:mod:`femcapsule.sweep`, :mod:`femcapsule.studies`, :mod:`femcapsule.plotting`, ...), which is
imported inside the commands so that ``femcapsule --help`` stays fast.

Contract: on any error the exit status is 2 and stderr holds one line starting ``error:``
(no traceback). ``--json`` commands print one JSON document on stdout and nothing else. Exit
status (:data:`EXIT_STATUS`, in every command's ``--help``): 0 success, 2 an error, 130
interrupted; ``stability --strict`` also exits 1 when a run is neither verified nor a named
error. Long commands show progress on stderr (tqdm).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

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


def _scene(path):
    from .scene import Scene

    return Scene.default() if path is None else Scene.from_toml(path)


def _apply_method(scene, args):
    if getattr(args, "method", None):
        scene = scene.replace(solver={"method": args.method})
    return scene


def parse_values(text: str, key: str, unit: str = "") -> list[float]:
    """Values from ``"start:stop:count"`` (``count`` evenly spaced values, both ends included) or
    a comma list ``"3.0,2.5,2.0"`` (a single number is a list of one).

    With ``unit`` (the canonical unit, e.g. "um") every value, and the start and stop of a range,
    may carry its own unit, read like a scene's (``"3um,2.5um"``, ``"4.5um:1um:40"``,
    ``"100dyn/cm^2,200dyn/cm^2"``); a plain number is in ``unit``.

    Returns a list of finite floats (in ``unit``) in the order given. Raises SceneError naming
    ``key`` (e.g. ``"--contact-diameters"``) for text that is neither form, a count that is not an
    integer >= 2, a non-finite number or a quantity of another dimension.
    """
    if not isinstance(text, str) or not text.strip():
        raise SceneError(f"{key}: expected start:stop:count or a comma list of numbers, got {text!r}", key)
    raw = text.strip()

    def number(piece, what):
        piece = piece.strip()
        try:
            value = float(piece)
        except ValueError:
            value = None
        if value is None:
            if not unit:
                raise SceneError(f"{key}: {what} {piece!r} is not a number (in {raw!r})", key) from None
            from .scene import parse_quantity

            try:
                return parse_quantity(piece, unit, key)
            except SceneError as exc:
                detail = str(exc).removeprefix(f"{key}: ")
                raise SceneError(f"{key}: {what} {piece!r} is not a number or a quantity in {unit} ({detail}; "
                                 f"in {raw!r})", key) from None
        if not math.isfinite(value):
            raise SceneError(f"{key}: {what} {piece!r} must be finite (in {raw!r})", key)
        if unit:
            from .scene import check_plain_number

            check_plain_number(value, unit, key)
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
    _require_optional_outputs(scene)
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


def _require_optional_outputs(scene) -> None:
    """Before any computation: the optional packages the scene's [output] table needs are
    installed, and a picture can be rendered here (else one error line saying what to install)."""
    from .errors import require_installed

    if scene.output.mesh:
        require_installed("meshio", "output.mesh (a VTK/XDMF mesh)")
        if Path(scene.output.mesh).suffix.lower() in (".xdmf", ".xmf"):
            require_installed("h5py", "output.mesh (an XDMF mesh)")
    if scene.output.png:
        from .render import require_rendering

        require_rendering()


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
    from .errors import require_installed

    require_installed("meshio", "femcapsule export")
    if fmt == "xdmf":
        require_installed("h5py", "femcapsule export --format xdmf")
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
    if args.png:
        from .render import require_rendering

        require_rendering()  # before solving: pyvista installed, and off-screen OpenGL works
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
    """The stability matrix of stiff and extreme cases: a markdown table and what it found.

    A study that completes exits 0 whatever its runs found (the summary says it); with
    ``--strict`` it exits 1 when some run is neither verified nor a named error."""
    from .outputs import atomic_write_text, ensure_parent_writable
    from .result import wrap_note
    from .studies import is_acceptable, stability, stability_summary, stability_table

    if args.time_limit <= 0:
        raise SceneError(f"--time-limit {args.time_limit:g}: allowed range > 0 seconds", "--time-limit")
    if args.out:
        ensure_parent_writable(args.out, "--out")
    scene = _scene(args.scene)
    if scene.shear_modulus == 0:
        scene = scene.replace(shear_modulus=6e-3)  # the matrix is about the shear solvers
    rows = stability(scene, quick=args.quick, time_limit=args.time_limit)
    table = stability_table(rows)
    print(table)
    print()
    print("\n".join(wrap_note(stability_summary(rows), indent="")))
    if args.out:
        atomic_write_text(args.out, table + "\n")
        print(f"wrote {args.out}")
    bad = [r for r in rows if not is_acceptable(r)]
    return 1 if bad and args.strict else 0


def cmd_sequence(args) -> int:
    """Follow one equilibrium family as the contact shrinks (or the suction changes)."""
    from .outputs import json_text
    from .sequences import sequence

    scene = _apply_method(_scene(args.scene), args)
    diameters = parse_values(args.contact_diameters, "--contact-diameters", "um")
    suctions = parse_values(args.suctions, "--suctions", "Pa") if args.suctions else None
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
    result = suction_sweep(scene, parse_values(args.suctions, "--suctions", "Pa"), variants=variants)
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


def cmd_map(args) -> int:
    """Every family of equilibria over a range of one scene parameter: map.csv, map.json, map.png."""
    from . import maps

    scene = _scene(args.scene)
    key, start, stop, grid = maps.parse_vary(args.vary)
    out = args.out or scene.output.directory
    from .outputs import ensure_output_dir

    ensure_output_dir(out)
    fmap = maps.compute(scene, key, start, stop, method=args.method, grid=grid, verify=not args.no_verify,
                        progress=sys.stderr.isatty())
    print(maps.summary(fmap))
    for path in maps.write(fmap, out):
        print(f"wrote {path}")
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
