"""Benchmark of issue 16: a 40-step detachment sequence with bending (target < 5 s).

The default red cell with kappa = 2e-19 J, Dc 3.5 -> 1.5 um in 40 steps (``femcapsule.sequences
.sequence``: the bending FE family followed by pseudo-arclength, fe/bending_paths.py, every step
refined to the FE accuracy with its energy release rate), side by side with the same sequence
without bending (the FE family of fe/paths.py), interleaved in one run and reported as a ratio.

    python benchmarks/bench_bending_sequence.py [--repeats 3] [--out FILE.md]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from bench_maps import interleaved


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

    times = interleaved({"bending": run(bent, "bending"), "no bending": run(plain, "no bending")}, args.repeats)
    ok = {name: sum(s.ok for s in r.steps) for name, r in results.items()}
    lines = ["| case | median s | ratio to no bending | steps ok |", "|---|---|---|---|"]
    for name in ("bending", "no bending"):
        lines.append(f"| 40-step sequence Dc 3.5 -> 1.5 um, {name} | {times[name]:.2f} | "
                     f"{times[name] / times['no bending']:.2f} | {ok[name]}/40 |")
    lines.append(f"\ntarget: bending < 5 s ({'met' if times['bending'] < 5.0 else 'NOT met'}); "
                 f"repeats {args.repeats}, medians")
    text = "\n".join(lines)
    print(text)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
