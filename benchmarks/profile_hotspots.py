"""Profiles (pyinstrument) of the fluid solve and of the CLI start-up: ``python benchmarks/profile_hotspots.py``.

Writes text reports to ``--out`` (default ``benchmarks/profiles/``, not tracked: ``fluid_solve.txt``,
``fe_solve.txt``, ``fe_solve_numpy.txt``, ``cli_startup.txt``, ``importtime.txt``) and prints the top of each.
Not a test. Needs pyinstrument, the extra ``[bench]``: ``pip install "femcapsule[bench]"`` (from a clone:
``pip install ".[bench]"``); without it the script says so in one line and exits with status 2.

* fluid solve: ``femcapsule.solve`` of the default scene with mu = 0, repeated 200 times in one process (warm:
  scipy already imported), so the report shows where a solve spends its time;
* FE solve: ``fe.solve`` of the red cell with shear at P2, 32 elements, 50 times (warm), with the compiled
  element loops (what long runs use) and with the numpy loops (what a one-off solve uses:
  femcapsule.fe.numba_policy);
* CLI start-up: ``femcapsule solve fluid.toml --json`` profiled in a fresh interpreter
  (``python -m pyinstrument -m femcapsule solve ...``): imports, scene parsing, solve, JSON;
* ``python -X importtime`` of the same command, the cumulative import cost per top-level module.
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
OUT = HERE / "profiles"
sys.path.insert(0, str(HERE))

INSTALL = 'pip install "femcapsule[bench]" (from a clone: pip install ".[bench]")'


def profile_fluid_solve(path: Path):
    from bench_all import fluid_scene
    from pyinstrument import Profiler

    import femcapsule

    scene = fluid_scene()
    femcapsule.solve(scene)  # warm: imports done
    profiler = Profiler(interval=0.0002)
    profiler.start()
    for _ in range(200):
        femcapsule.solve(scene)
    profiler.stop()
    text = profiler.output_text(unicode=False, color=False, show_all=False)
    path.write_text(text)
    return text


def profile_fe_solve(path: Path, loops: str = "compiled"):
    """FE P2 at 32 elements (the <= 1e-6 setting of bench_all section c), red cell with shear, with
    the element loops ``loops`` ("compiled" or "numpy")."""
    from bench_all import red_cell_scene
    from pyinstrument import Profiler

    from femcapsule import fe
    from femcapsule.fe import numba_policy

    problem = red_cell_scene().problem()
    with numba_policy.using(loops):
        fe.solve(problem, order=2, elements=32)
        profiler = Profiler(interval=0.0002)
        profiler.start()
        for _ in range(50):
            fe.solve(problem, order=2, elements=32)
        profiler.stop()
    text = profiler.output_text(unicode=False, color=False, show_all=False)
    path.write_text(text)
    return text


def profile_cli(path: Path, scene_file: Path):
    cmd = [sys.executable, "-m", "pyinstrument", "--interval", "0.0005", "-r", "text", "--no-color",
           "-o", str(path), "-m", "femcapsule", "solve", str(scene_file), "--json"]
    subprocess.run(cmd, capture_output=True, text=True, check=True)
    return path.read_text()


def import_times(path: Path, scene_file: Path):
    proc = subprocess.run([sys.executable, "-X", "importtime", "-m", "femcapsule", "solve", str(scene_file),
                           "--json"], capture_output=True, text=True)
    rows = []
    for line in proc.stderr.splitlines():
        if not line.startswith("import time:") or "|" not in line:
            continue
        self_us, cumulative_us, raw_name = line[len("import time:"):].split("|")
        if not cumulative_us.strip().isdigit():
            continue  # the header line
        depth = (len(raw_name) - len(raw_name.lstrip()) - 1) // 2
        rows.append((int(cumulative_us), depth, raw_name.strip()))
    top = sorted((r for r in rows if r[1] <= 1), reverse=True)[:25]
    text = "cumulative import time (ms), top-level and first-level modules of `femcapsule solve --json`\n"
    text += "\n".join(f"{us / 1000:9.1f}  {'  ' * depth}{name}" for us, depth, name in top) + "\n"
    path.write_text(text)
    return text


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python benchmarks/profile_hotspots.py",
        description="Profile the fluid solve, the FE solve (compiled and numpy element loops) and the CLI "
                    "start-up with pyinstrument; write text reports and print the top of each.",
        epilog=f"needs pyinstrument: {INSTALL}. Exit status: 0 reports written; 2 pyinstrument missing or bad "
               "arguments.")
    parser.add_argument("--out", type=Path, default=OUT,
                        help="directory for the reports (default: profiles/ beside this script, not tracked)")
    parser.add_argument("--lines", type=int, default=45, help="lines of each report to print (default: %(default)s)")
    args = parser.parse_args(argv)
    if importlib.util.find_spec("pyinstrument") is None:
        print(f"error: profiling needs pyinstrument, which is not installed: {INSTALL}", file=sys.stderr)
        return 2
    from bench_all import FLUID_SCENE

    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        scene_file = Path(tmp) / "fluid.toml"
        scene_file.write_text(FLUID_SCENE)
        reports = {
            "fluid_solve.txt": profile_fluid_solve(out / "fluid_solve.txt"),
            "fe_solve.txt": profile_fe_solve(out / "fe_solve.txt"),
            "fe_solve_numpy.txt": profile_fe_solve(out / "fe_solve_numpy.txt", loops="numpy"),
            "cli_startup.txt": profile_cli(out / "cli_startup.txt", scene_file),
            "importtime.txt": import_times(out / "importtime.txt", scene_file),
        }
    for name, text in reports.items():
        print(f"==== {name} " + "=" * 60)
        print("\n".join(text.splitlines()[:args.lines]))
    print(f"reports in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
