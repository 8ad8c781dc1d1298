"""Benchmark of issue 16: a 40-step detachment sequence with bending (target < 5 s).

The default red cell with kappa = 2e-19 J, Dc 3.5 -> 1.5 um in 40 steps (``femcapsule.sequences
.sequence``: the bending FE family followed by pseudo-arclength, fe/bending_paths.py, every step
refined to the FE accuracy with its energy release rate), side by side with the same sequence
without bending (the FE family of fe/paths.py), interleaved in one run and reported as a ratio.

    python benchmarks/bench_bending_sequence.py [--repeats 3] [--out FILE.md]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np


def interleaved(cases: dict, repeats: int) -> tuple:
    """(median wall seconds, median CPU seconds of this process) of each callable, run in turn
    ``repeats`` times (rotating order). On a shared machine the CPU time is what the code costs."""
    wall = {name: [] for name in cases}
    cpu = {name: [] for name in cases}
    names = list(cases)
    for k in range(repeats):
        for name in names[k % len(names):] + names[:k % len(names)]:
            t0, c0 = time.perf_counter(), time.process_time()
            cases[name]()
            wall[name].append(time.perf_counter() - t0)
            cpu[name].append(time.process_time() - c0)
    return ({n: statistics.median(v) for n, v in wall.items()}, {n: statistics.median(v) for n, v in cpu.items()})


def main(argv=None) -> int:
    from femcapsule import Scene
    from femcapsule.sequences import sequence

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    contacts = list(np.linspace(3.5, 1.5, 40))
    plain = Scene.default()
    bent = plain.replace(bending_modulus=2e-19)
    results = {}

    def run(scene, name):
        def go():
            results[name] = sequence(scene, contacts)
        return go

    run(bent, "bending")(), run(plain, "no bending")()          # warm-up: imports, numba, caches
    times, cpu = interleaved({"bending": run(bent, "bending"), "no bending": run(plain, "no bending")}, args.repeats)
    ok = {name: sum(s.ok for s in r.steps) for name, r in results.items()}
    lines = ["| case | median wall s | median CPU s | ratio to no bending (CPU) | steps ok |", "|---|---|---|---|---|"]
    for name in ("bending", "no bending"):
        lines.append(f"| 40-step sequence Dc 3.5 -> 1.5 um, {name} | {times[name]:.2f} | {cpu[name]:.2f} | "
                     f"{cpu[name] / cpu['no bending']:.2f} | {ok[name]}/40 |")
    load = " ".join(f"{x:.1f}" for x in __import__("os").getloadavg())
    lines.append(f"\ntarget: bending < 5 s ({'met' if times['bending'] < 5.0 else 'NOT met'} in wall time, "
                 f"{'met' if cpu['bending'] < 5.0 else 'NOT met'} in CPU time); repeats {args.repeats}, medians; "
                 f"load average {load} on {__import__('os').cpu_count()} cores")
    text = "\n".join(lines)
    print(text)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
