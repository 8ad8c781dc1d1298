"""What each ``femcapsule`` command does: parse its options, call the library, print.

The parser and the entry point are in :mod:`femcapsule.cli`; the work is in the library
(:mod:`femcapsule.solve`, :mod:`femcapsule.sequences`, :mod:`femcapsule.fit`,
:mod:`femcapsule.sweep`, :mod:`femcapsule.studies`, :mod:`femcapsule.plotting`, ...), imported
inside the commands so that ``femcapsule --help`` stays fast. Each ``cmd_*`` takes the parsed
arguments and returns the exit status; errors are raised (:class:`~femcapsule.errors.FemcapsuleError`)
and turned into one line on stderr by :func:`femcapsule.cli.main`.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

from .errors import FemcapsuleError, SceneError

__all__ = ["parse_values", "cmd_run", "cmd_solve", "cmd_export", "cmd_render", "cmd_converge", "cmd_stability", "cmd_sequence", "cmd_suction_sweep", "cmd_fit", "cmd_fit_batch", "cmd_map", "cmd_sweep"]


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
