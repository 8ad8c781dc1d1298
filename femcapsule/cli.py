"""The ``femcapsule`` command line: thin wrappers around the library.

Contract: on any error the exit status is 2 and stderr holds one line starting ``error:``
(no traceback). ``--json`` commands print one JSON document on stdout and nothing else.
"""

from __future__ import annotations

import argparse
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


# ---- commands ---------------------------------------------------------------------------
def cmd_run(args) -> int:
    """The main job: solve a scene, print a summary table, write results to a directory."""
    from .outputs import atomic_write_text, csv_text, ensure_output_dir, json_text
    from .result import summary_table
    from .solve import solve

    scene = _apply_method(_scene(args.scene), args)
    out = ensure_output_dir(args.out or scene.output.directory)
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
        from .render import profile_png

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


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = _Parser(prog="femcapsule", description=__doc__.splitlines()[0])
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
