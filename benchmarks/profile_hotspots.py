"""Profiles (pyinstrument) of the fluid solve and of the CLI start-up: ``python benchmarks/profile_hotspots.py``.

Writes text reports to ``benchmarks/profiles/`` (``fluid_solve.txt``, ``fe_solve.txt``, ``fe_solve_numpy.txt``,
``cli_startup.txt``, ``importtime.txt``) and prints the top of each. Not a test.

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

import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
OUT = HERE / "profiles"
sys.path.insert(0, str(HERE))

from bench_all import FLUID_SCENE  # noqa: E402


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


def main():
    OUT.mkdir(exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        scene_file = Path(tmp) / "fluid.toml"
        scene_file.write_text(FLUID_SCENE)
        reports = {
            "fluid_solve.txt": profile_fluid_solve(OUT / "fluid_solve.txt"),
            "fe_solve.txt": profile_fe_solve(OUT / "fe_solve.txt"),
            "fe_solve_numpy.txt": profile_fe_solve(OUT / "fe_solve_numpy.txt", loops="numpy"),
            "cli_startup.txt": profile_cli(OUT / "cli_startup.txt", scene_file),
            "importtime.txt": import_times(OUT / "importtime.txt", scene_file),
        }
    for name, text in reports.items():
        print(f"==== {name} " + "=" * 60)
        print("\n".join(text.splitlines()[:45]))
    print(f"reports in {OUT}")


if __name__ == "__main__":
    main()
