"""Benchmarks of issue 15: a solution map, the wider search of solve, and the energy analysis.

Each timing is the median of repeats, interleaved with its baseline in the same run (a load change
hits both), reported as a ratio:

* the FE map of the default red cell over Dc 4.5 -> 1.0 um (16 grid values, every grid equilibrium
  checked by a shooting solve started from it, or by solve_bvp from its profile behind a thin neck) against the same 16 scenes solved one by one
  (what a user did before maps; it misses every equilibrium below the fluid fold) -- target < 5 s;
* ``solve`` of the default cell at Dc = 1.2 um (the family of the fluid solution at that contact
  does not exist: the wider search follows families from other contacts and volumes) against a
  plain FE solve at Dc = 3 um -- target < 0.5 s;
* the energy analysis of one equilibrium (energy, energy release rate, stability) against the
  FE solve that produced it.

    python benchmarks/bench_maps.py [--repeats 5] [--out FILE.md]   (tracked: benchmarks/maps.md)
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time


def _timed(fn):
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def interleaved(cases: dict, repeats: int) -> dict:
    """Median seconds of each callable, the cases run in turn ``repeats`` times (rotating order)."""
    times = {name: [] for name in cases}
    names = list(cases)
    for k in range(repeats):
        for name in names[k % len(names):] + names[:k % len(names)]:
            times[name].append(_timed(cases[name]))
    return {name: statistics.median(v) for name, v in times.items()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="timing repeats (median reported)")
    parser.add_argument("--out", help="also write the markdown table to this file")
    args = parser.parse_args(argv)

    import numpy as np

    from femcapsule import Scene, maps, solve
    from femcapsule.energy import analyse
    from femcapsule.errors import FemcapsuleError

    scene = Scene.default()
    grid = [float(v) for v in np.linspace(4.5, 1.0, 16)]

    def one_by_one():
        for dc in grid:
            try:
                solve(scene.replace(contact_diameter=dc), analyse=False)
            except FemcapsuleError:
                pass

    def fe_map():
        maps.compute(scene, "contact.diameter", 4.5, 1.0, grid=16, verify=True)

    far = scene.replace(contact_diameter=1.2)
    plain = scene.replace(contact_diameter=3.0)
    eq = solve(plain, analyse=False).primary
    # warm up: imports, numba's cache, the fluid starts
    for fn in (one_by_one, fe_map, lambda: solve(far, analyse=False), lambda: analyse(eq)):
        fn()
    t = interleaved({"map": fe_map, "scenes one by one": one_by_one}, args.repeats)
    s = interleaved({"search": lambda: solve(far, analyse=False), "plain": lambda: solve(plain, analyse=False)},
                    args.repeats)
    a = interleaved({"analysis": lambda: analyse(eq), "plain": lambda: solve(plain, analyse=False)}, args.repeats)
    rows = [
        ("FE map, default cell, Dc 4.5 -> 1.0 um, 16 values, every point checked independently", t["map"], "< 5 s",
         f"{t['map'] / t['scenes one by one']:.1f}x the 16 scenes solved one by one ({t['scenes one by one']:.2f} s)"),
        ("solve at Dc = 1.2 um (wider search: no fluid start at this contact)", s["search"], "< 0.5 s",
         f"{s['search'] / s['plain']:.0f}x a plain FE solve at Dc = 3 um ({1e3 * s['plain']:.1f} ms)"),
        ("energy, energy release rate and stability of one equilibrium", a["analysis"], "",
         f"{a['analysis'] / a['plain']:.1f}x the FE solve that found it"),
    ]
    lines = ["| what | median | target | against the baseline |", "| --- | --- | --- | --- |"]
    for what, seconds, target, ratio in rows:
        shown = f"{seconds:.2f} s" if seconds >= 1 else f"{1e3 * seconds:.0f} ms"
        status = "" if not target else (" (met)" if seconds < float(target.split()[1]) else " (missed)")
        lines.append(f"| {what} | {shown} | {target}{status} | {ratio} |")
    table = "\n".join(lines)
    print(table)
    if args.out:
        from femcapsule.outputs import atomic_write_text

        import os
        import platform

        stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
        head = (f"# femcapsule benchmarks: maps and the wider search\n\nRun {stamp} by `python benchmarks/bench_maps.py "
                f"--repeats {args.repeats}`.\n\nMachine: {platform.system()} {platform.machine()}, {os.cpu_count()} CPUs, "
                f"Python {platform.python_version()}, load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}.\n\n"
                "Medians over repeats, each timing interleaved with its baseline.\n\n")
        atomic_write_text(args.out, head + table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
