"""Benchmark of issue 16: a 40-step detachment sequence with bending (target < 5 s).

1. The analysis of one equilibrium (``femcapsule.energy.analyse``: E, G and the stability from the
   polished Ritz problem) of the default red cell with kappa = 2e-19 J and without bending, as it
   is (the Ritz Hessian of the Lagrangian by :meth:`femcapsule.ritz.RitzProblem.lagrangian_hessian`:
   one batched gradient pass, cap and free unknowns perturbed in pairs; BLAS on one thread,
   ``energy.one_blas_thread``) against the previous code (``per_output_hessian`` below: every
   unknown perturbed alone, the gradient of E and of each constraint by its own adjoint pass; BLAS
   on its threads) and against the previous Hessian on one BLAS thread, interleaved, as a ratio;
   all must give the same stability.
2. The default red cell with kappa = 2e-19 J, Dc 3.5 -> 1.5 um in 40 steps (``femcapsule.sequences
   .sequence``: the bending FE family followed by pseudo-arclength, fe/bending_paths.py, every step
   refined to the FE accuracy with its energy release rate, and every equilibrium analysed), side
   by side with the same sequence without the analysis (``energy.annotate`` replaced by a no-op for
   that case only: a sequence analyses every step whatever ``[solver] stability`` says) and without
   bending (the FE family of fe/paths.py), interleaved in one run and reported as a ratio.

OpenBLAS' thread count (``OPENBLAS_NUM_THREADS``, read when numpy loads) is printed with the
results: on a loaded 2-core machine its threads waiting for work beside the process cost CPU time.

    python benchmarks/bench_bending_sequence.py [--repeats 3] [--analysis-repeats 15] [--out FILE.md]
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


def per_output_hessian(problem, u, multipliers):
    """The Hessian of the Lagrangian as femcapsule computed it before the batched one: each unknown
    perturbed alone (2 n shifts), the gradient of E and of every constraint by its own adjoint pass
    (``evaluate``), combined with the multipliers, central differences, symmetrised."""
    from femcapsule.ritz import FD_STEP

    n = u.size
    h = FD_STEP * np.maximum(1.0, np.abs(u))
    _, _, g, jac = problem.evaluate(np.concatenate([u + np.diag(h), u - np.diag(h)]))
    grad_l = g + np.einsum("k,bkn->bn", multipliers, jac)
    hess = (grad_l[:n] - grad_l[n:]) / (2.0 * h[:, None])
    return 0.5 * (hess + hess.T)


def analysis_table(repeats: int) -> str:
    """Markdown rows: energy.analyse of one equilibrium with and without bending, CPU medians, as it
    is against the previous code (``per_output_hessian``, BLAS on as many threads as it has) and
    against the previous Hessian alone (one BLAS thread, as now), and the stability each gives."""
    import contextlib

    from femcapsule import Scene, energy, ritz, solve

    batched, limit = ritz.RitzProblem.lagrangian_hessian, energy.one_blas_thread
    equilibria = {"kappa 2e-19 J": solve(Scene.default().replace(bending_modulus=2e-19), method="fe",
                                         analyse=False).primary,
                  "no bending": solve(Scene.default(), method="fe", analyse=False).primary}
    variants = {"previous": (per_output_hessian, contextlib.nullcontext),
                "previous Hessian": (per_output_hessian, limit), "now": (batched, limit)}
    found = {}

    def run(eq, key, hessian, threads):
        def go():
            ritz.RitzProblem.lagrangian_hessian, energy.one_blas_thread = hessian, threads
            try:
                found[key] = energy.analyse(eq).stability
            finally:
                ritz.RitzProblem.lagrangian_hessian, energy.one_blas_thread = batched, limit
        return go

    cases = {(name, v): run(eq, (name, v), *variants[v]) for name, eq in equilibria.items() for v in variants}
    for go in cases.values():
        go()                                                   # warm-up: caches of the bases
    _, cpu = interleaved(cases, repeats)
    lines = ["| analysis of one equilibrium (energy.analyse, default red cell), median CPU ms | previous: "
             "per-output Hessian, BLAS threads as loaded | previous Hessian, one BLAS thread | now: batched "
             "Hessian, one BLAS thread | ratio previous / now | stability (index, smallest: previous / now) |",
             "|---|---|---|---|---|---|"]
    for name in equilibria:
        a, b = found[(name, "previous")], found[(name, "now")]
        ms = [1e3 * cpu[(name, v)] for v in variants]
        lines.append(f"| {name} (degree {b.degree}) | {ms[0]:.1f} | {ms[1]:.1f} | {ms[2]:.1f} | {ms[0] / ms[2]:.1f} | "
                     f"{a.index}, {a.smallest:.6g} / {b.index}, {b.smallest:.6g} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    from femcapsule import Scene
    from femcapsule.sequences import sequence

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--analysis-repeats", type=int, default=15)
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    analysis = analysis_table(args.analysis_repeats)
    print(analysis + "\n", flush=True)
    contacts = list(np.linspace(3.5, 1.5, 40))
    plain = Scene.default()
    bent = plain.replace(bending_modulus=2e-19)
    results = {}

    def run(scene, name, analysed=True):
        def go():
            from femcapsule import energy

            annotate = energy.annotate
            if not analysed:
                energy.annotate = lambda eq: eq          # this case only: the sequence without the analysis
            try:
                results[name] = sequence(scene, contacts)
            finally:
                energy.annotate = annotate
        return go

    names = {"bending": (bent, True), "bending, without the analysis": (bent, False), "no bending": (plain, True)}
    for name, (scene, analysed) in names.items():
        run(scene, name, analysed)()                           # warm-up: imports, numba, caches
    times, cpu = interleaved({name: run(scene, name, analysed) for name, (scene, analysed) in names.items()},
                             args.repeats)
    ok = {name: sum(s.ok for s in r.steps) for name, r in results.items()}
    with_stability = {name: sum(s.ok and s.equilibrium.stability is not None for s in r.steps)
                      for name, r in results.items()}
    lines = [analysis, "", "| case | median wall s | median CPU s | ratio to no bending (CPU) | steps ok | "
             "steps with stability |", "|---|---|---|---|---|---|"]
    for name in names:
        lines.append(f"| 40-step sequence Dc 3.5 -> 1.5 um, {name} | {times[name]:.2f} | {cpu[name]:.2f} | "
                     f"{cpu[name] / cpu['no bending']:.2f} | {ok[name]}/40 | {with_stability[name]}/40 |")
    load = " ".join(f"{x:.1f}" for x in __import__("os").getloadavg())
    lines.append(f"\ntarget: bending < 5 s ({'met' if times['bending'] < 5.0 else 'NOT met'} in wall time, "
                 f"{'met' if cpu['bending'] < 5.0 else 'NOT met'} in CPU time); repeats {args.repeats}, medians; "
                 f"load average {load} on {__import__('os').cpu_count()} cores; OPENBLAS_NUM_THREADS = "
                 f"{__import__('os').environ.get('OPENBLAS_NUM_THREADS', 'unset')}")
    text = "\n".join(lines)
    print(text)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
