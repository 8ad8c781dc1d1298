"""All femcapsule performance benchmarks, side by side in one run: ``python benchmarks/bench_all.py``.

Not tests (no assertions on time; machines are noisy): every number is the median over
``--repeats`` runs, measured interleaved with its baseline where there is one (so a load change
on the machine hits both), and reported with its target and the ratio baseline / femcapsule.
Results (``results.md``: markdown table, machine, date) and the FE cost plot (``fe_cost.png``)
go to ``--out`` (default ``bench-out/`` in the current directory); the tracked
``benchmarks/results.md`` and ``benchmarks/fe_cost.png`` are replaced only with
``--update-tracked``.

Sections (``--only a,b,...``):

a  fluid solve of the default scene, all equilibria (femcapsule.cmc) vs direct ODE shooting
   (solve_ivp + brentq, ``fluid_shooting_baseline.py``); target < 20 ms.
b  ``import femcapsule`` in a fresh interpreter (< 0.3 s) and the heavy modules it must not
   import; ``femcapsule solve scene.toml --json`` of a fluid scene as a process (< 1.5 s); the
   default (FE) scene as a process, as it runs (the numba policy: numpy for a one-off solve)
   vs ``FEMCAPSULE_NUMBA=1`` (compiled loops, numba loaded).
c  FE single solve with shear (default red cell, mu_dim = 6e-3 mN/m) at <= 1e-6 relative error
   vs scipy.integrate.solve_bvp (femcapsule.bvp) and the shooting solver at the same accuracy
   (target >= 5x faster than solve_bvp; goal < 50 ms), with the compiled and with the numpy loops.
d  FE cost against element count (assembly + solve, compiled loops), log-log plot with the fitted
   exponent.
e  40-step detachment sequence with continuation (< 2 s), fit of A and V to 10 steps with the
   fluid model (< 5 s) -- when femcapsule.sequences and femcapsule.fit exist; the fit's standard
   errors (< 20 % of the fit), the posterior of a 10-step fluid experiment (< 60 s), fit-batch of
   20 cells on 1 and 2 processes.
f  sweep throughput: 96 fluid points serially and on 2 local processes; 400 FE points (CLI) on 1 and 2.
g  the numba policy (femcapsule.fe.numba_policy) end to end: whole CLI processes, interleaved, of a
   one-off FE solve, a 40-step FE sequence and a 400-point FE sweep, each as it runs ("auto")
   against ``FEMCAPSULE_NUMBA=1`` (compiled from the start) and ``=0`` (numpy only).
h  bending: ``femcapsule.solve`` of the default red cell with ``bending_modulus = 2e-19 J`` (start
   without bending, continuation in kappa, Richardson refinement to 1e-6, release rate, result;
   target < 50 ms) against the FE solve of the same scene without bending, interleaved, as a ratio;
   its error against the independent collocation solver (femcapsule.bending_bvp, tolerance 1e-8).
"""

from __future__ import annotations

import argparse
import csv
import datetime
import importlib
import importlib.util
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

HEAVY_MODULES = ("pyvista", "vtk", "meshio", "matplotlib", "pint", "skfem", "scipy")
RED_CELL_SHEAR_mN_per_m = 6e-3
ACCURACY = 1e-6
QUANTITIES = ("internal_pressure_ratio", "length", "contact_angle", "rim_tension")


# ---- helpers --------------------------------------------------------------------------------
class Table:
    """Rows of (section, what, measured, target, baseline, ratio, note)."""

    def __init__(self):
        self.rows = []

    def add(self, section, what, seconds=None, target=None, baseline=None, note=""):
        ratio = baseline / seconds if seconds and baseline else None
        row = (section, what, seconds, target, baseline, ratio, note)
        self.rows.append(row)
        print(f"[{section}] {what}: {_fmt_time(seconds)}"
              + (f" (target {target})" if target else "")
              + (f", baseline {_fmt_time(baseline)}, ratio {ratio:.1f}x" if ratio else "")
              + (f"; {note}" if note else ""), flush=True)

    def markdown(self) -> str:
        lines = ["| section | benchmark | femcapsule median (best) | target | baseline median (best) | "
                 "baseline / femcapsule (medians) | notes |",
                 "| --- | --- | --- | --- | --- | --- | --- |"]
        for section, what, seconds, target, baseline, ratio, note in self.rows:
            lines.append(f"| {section} | {what} | {_fmt_stat(seconds)} | {target or ''} | {_fmt_stat(baseline)} | "
                         f"{f'{ratio:.1f}x' if ratio else ''} | {note} |")
        return "\n".join(lines)


def _fmt_stat(seconds):
    best = getattr(seconds, "best", None)
    return _fmt_time(seconds) + (f" ({_fmt_time(best)})" if best is not None else "")


def _fmt_time(seconds):
    if seconds is None:
        return ""
    if seconds < 1e-3:
        return f"{seconds * 1e6:.0f} us"
    if seconds < 1:
        return f"{seconds * 1e3:.2f} ms"
    return f"{seconds:.3f} s"


class Timing(float):
    """A median time (s) that also carries the best (minimum) time of the same samples."""

    def __new__(cls, samples):
        obj = super().__new__(cls, statistics.median(samples))
        obj.best = min(samples)
        return obj


def median_times(functions, repeats: int, warmup: int = 1, clock=time.perf_counter):
    """Median wall time (a Timing) of each function, measured interleaved (a, b, a, b, ...); ``clock``:
    another clock, e.g. time.process_time (the CPU time of this process: what a loaded machine
    changes least).

    Each round starts at the next function (a b c, b c a, c a b, ...): a function timed right after
    a heavier one runs with colder caches (observed: +0.5 ms on a 1.5 ms FE solve after solve_bvp),
    and rotating spreads that over all of them."""
    for fn in functions:
        for _ in range(warmup):
            fn()
    samples = [[] for _ in functions]
    n = len(functions)
    for k in range(repeats):
        for i in ((k + j) % n for j in range(n)):
            t = clock()
            functions[i]()
            samples[i].append(clock() - t)
    return [Timing(s) for s in samples]


def machine() -> str:
    u = platform.uname()
    cpu = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        load = "load average %.2f %.2f %.2f" % os.getloadavg()
    except OSError:
        load = ""
    return (f"{u.system} {u.release} {u.machine}, {cpu or u.processor}, {os.cpu_count()} CPUs, "
            f"Python {platform.python_version()}, {load}")


def available(module: str, *names) -> bool:
    if importlib.util.find_spec(module) is None:
        return False
    mod = importlib.import_module(module)
    return all(hasattr(mod, n) for n in names)


def red_cell_scene():
    """The default red cell with shear (mu_dim = 6e-3 mN/m, whatever the embedded default says)."""
    from femcapsule import Scene

    return Scene.default().replace(shear_modulus=RED_CELL_SHEAR_mN_per_m)


def fluid_scene():
    """The default scene with a fluid membrane (mu = 0): the analytic solver's case."""
    from femcapsule import Scene

    return Scene.default().replace(shear_modulus=0.0)


def relative_error(eq, ref) -> float:
    return max(abs(getattr(eq, q) - getattr(ref, q)) / abs(getattr(ref, q)) for q in QUANTITIES)


# ---- (a) fluid solve ------------------------------------------------------------------------
def bench_fluid(table: Table, repeats: int):
    import fluid_shooting_baseline as baseline

    import femcapsule
    from femcapsule import cmc

    scene = fluid_scene()
    problem = scene.problem()
    ours = cmc.solve(problem)
    theirs = baseline.solve(problem)
    agree = max(abs(e.internal_pressure_ratio - p) / p for e, (p, _) in zip(ours, theirs))
    same = len(ours) == len(theirs) and [e.info["branch"] for e in ours] == [b for _, b in theirs]
    t_cmc, t_solve, t_base = median_times(
        [lambda: cmc.solve(problem), lambda: femcapsule.solve(scene), lambda: baseline.solve(problem)],
        repeats=repeats)
    note = (f"{len(ours)} equilibria; shooting finds the same ({'yes' if same else 'NO'}), "
            f"P_c agrees to {agree:.1e} rel.")
    table.add("a", "fluid, default scene, all equilibria: cmc.solve(problem)", t_cmc, "< 20 ms", t_base, note)
    table.add("a", "fluid, default scene: femcapsule.solve(scene) (incl. Problem, results)", t_solve, "< 20 ms",
              t_base)
    # a harder scene with two equilibria on branch 1
    problem2 = scene.replace(volume=120.0, contact_diameter=2.5).problem()
    t_cmc2, t_base2 = median_times([lambda: cmc.solve(problem2), lambda: baseline.solve(problem2)],
                                   repeats=max(3, repeats // 2))
    table.add("a", "fluid, V = 120 um^3, Dc = 2.5 um (2 equilibria): cmc.solve", t_cmc2, "< 20 ms", t_base2,
              f"{len(cmc.solve(problem2))} equilibria")


# ---- (b) start-up ---------------------------------------------------------------------------
IMPORT_PROBE = """
import time, sys
t = time.perf_counter()
import femcapsule
dt = time.perf_counter() - t
import json
print(json.dumps({"seconds": dt, "heavy": [m for m in %r if m in sys.modules]}))
""" % (HEAVY_MODULES,)

FLUID_SCENE = (HERE.parent / "examples" / "fluid_red_cell.toml").read_text(encoding="utf-8")


def _process_time(cmd, repeats, env=None):
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
        times.append(time.perf_counter() - t)
        if proc.returncode != 0:
            raise RuntimeError(f"{cmd} failed: {proc.stderr.strip()}")
    return Timing(times), proc


def interleaved_process_times(commands, repeats):
    """Median wall times (Timing) of whole processes ``[(cmd, env or None), ...]``, run interleaved
    (each round starts at the next command: a load change on the machine hits all of them)."""
    samples = [[] for _ in commands]
    for k in range(repeats):
        for i in ((k + j) % len(commands) for j in range(len(commands))):
            cmd, env = commands[i]
            t = time.perf_counter()
            proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
            samples[i].append(time.perf_counter() - t)
            if proc.returncode != 0:
                raise RuntimeError(f"{cmd} failed: {proc.stderr.strip()}")
    return [Timing(s) for s in samples]


def default_scene_path() -> Path:
    """The embedded default scene (the red cell with shear: solved by FE)."""
    return Path(importlib.util.find_spec("femcapsule").origin).with_name("data") / "default.toml"


def cli_command() -> list:
    exe = Path(sys.executable).with_name("femcapsule")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "femcapsule"]


def bench_startup(table: Table, repeats: int):
    n = max(repeats, 5)
    probes = [json.loads(subprocess.run([sys.executable, "-c", IMPORT_PROBE], capture_output=True, text=True,
                                        check=True).stdout) for _ in range(n)]
    t_import = Timing([p["seconds"] for p in probes])
    heavy = sorted(set().union(*(p["heavy"] for p in probes)))
    table.add("b", "import femcapsule (in-process time, fresh interpreter)", t_import, "< 0.3 s",
              note="imports none of " + "/".join(HEAVY_MODULES) if not heavy else f"IMPORTS {', '.join(heavy)}")
    t_bare, _ = _process_time([sys.executable, "-c", "pass"], n)
    t_proc, _ = _process_time([sys.executable, "-c", "import femcapsule"], n)
    table.add("b", "python -c 'import femcapsule' as a process", t_proc, None,
              note=f"a bare interpreter (python -c pass) takes {_fmt_stat(t_bare)}")
    cli = cli_command()
    with tempfile.TemporaryDirectory() as tmp:
        scene = Path(tmp) / "fluid.toml"
        scene.write_text(FLUID_SCENE)
        t_cli, proc = _process_time(cli + ["solve", str(scene), "--json"], n)
        n_sol = len(json.loads(proc.stdout)["solutions"])
        # the same with every value a plain number (canonical units): no pint needed
        plain = Path(tmp) / "plain.toml"
        plain.write_text(FLUID_SCENE.replace('"135 um^2"', "135").replace('"130 um^3"', "130")
                         .replace('"0 mN/m"', "0").replace('"2.5 um"', "2.5").replace('"100 dyn/cm^2"', "10")
                         .replace('"6.0 um"', "6.0").replace('"3.0 um"', "3.0"))
        t_plain, _ = _process_time(cli + ["solve", str(plain), "--json"], n)
    table.add("b", "femcapsule solve fluid.toml --json (process, end to end)", t_cli, "< 1.5 s",
              note=f"{n_sol} equilibrium; {' '.join(Path(c).name for c in cli[:1])}")
    table.add("b", "same scene written in canonical numbers (no unit strings, no pint)", t_plain, "< 1.5 s",
              t_cli, "ratio = saving from skipping pint")
    # the default scene (shear, FE) as a process: as it runs (a one-off solve: numpy loops, numba
    # not imported) against the compiled loops from the start (numba import and its on-disk cache,
    # warmed by a first run)
    default = str(default_scene_path())
    compiled_env = {**os.environ, "FEMCAPSULE_NUMBA": "1"}
    _process_time(cli + ["solve", default, "--json"], 1, env=compiled_env)   # compiles once if the cache is cold
    t_fe, t_fe_compiled = interleaved_process_times(
        [(cli + ["solve", default, "--json"], None), (cli + ["solve", default, "--json"], compiled_env)], n)
    table.add("b", "femcapsule solve default.toml --json (FE with shear, process, end to end)", t_fe, None,
              t_fe_compiled, "baseline: the same with FEMCAPSULE_NUMBA=1 (compiled loops: numba imported and its "
              "cached loops loaded)")


# ---- (c) FE vs solve_bvp at equal accuracy ----------------------------------------------------
def _cheapest(run, settings, reference):
    """The first setting (cheapest first) whose solution is within ACCURACY of reference."""
    last = None
    for s in settings:
        try:
            eq = run(s)
        except Exception as exc:  # noqa: BLE001 - a benchmark reports, it does not stop
            last = f"{s}: {type(exc).__name__}: {exc}"
            continue
        err = relative_error(eq, reference)
        if err <= ACCURACY:
            return s, eq, err
        last = f"{s}: error {err:.1e}"
    return None, None, last


def bench_fe_accuracy(table: Table, repeats: int):
    from femcapsule import fe
    from femcapsule.fe import numba_policy

    problem = red_cell_scene().problem()
    reference = fe.solve(problem, order=2, elements=2048)[0]
    note_ref = "reference: FE P2, 2048 elements"
    if available("femcapsule.shooting", "solve"):
        from femcapsule import shooting

        check = shooting.solve(problem, tol=1e-12)[0]
        note_ref += f" (shooting tol 1e-12 agrees to {relative_error(check, reference):.1e})"
    elements = (4, 6, 8, 10, 12, 16, 20, 24, 32, 48, 64, 96, 128)
    n_fe, eq_fe, err_fe = _cheapest(lambda n: fe.solve(problem, order=2, elements=n, accuracy=None)[0], elements,
                                   reference)  # fixed meshes for the search; timed with the error estimate on
    if n_fe is None:
        table.add("c", "FE P2 at <= 1e-6", None, "< 50 ms", note=f"no element count reached 1e-6 ({err_fe})")
        return
    def fe_solve(loops, order, elements):
        with numba_policy.using(loops):
            return fe.solve(problem, order=order, elements=elements)

    compiled = numba_policy.compiled_available()
    loops = "compiled" if compiled else "numpy"
    contenders = [(f"FE P2 ({loops} loops)", lambda: fe_solve(loops, 2, n_fe), f"{n_fe} elements, error {err_fe:.1e}")]
    if compiled:
        # the same solve with the vectorised numpy loops (a one-off solve's, and the fallback without numba)
        contenders.append(("FE P2, numpy assembly", lambda: fe_solve("numpy", 2, n_fe), f"{n_fe} elements"))
    n_p1, _, err_p1 = _cheapest(lambda n: fe.solve(problem, order=1, elements=n, accuracy=None)[0],
                                (64, 128, 256, 384, 512, 768, 1024, 1536, 2048), reference)
    if n_p1:
        contenders.append((f"FE P1 ({loops} loops)", lambda: fe_solve(loops, 1, n_p1),
                           f"{n_p1} elements, error {err_p1:.1e}"))
    # cheapest first: the baseline gets its loosest tolerance that reaches the accuracy
    tolerances = (1e-3, 3e-4, 1e-4, 3e-5, 1e-5, 3e-6, 1e-6, 3e-7, 1e-7, 1e-8, 1e-9, 1e-10)
    baselines = []
    for name, module in (("solve_bvp (femcapsule.bvp)", "femcapsule.bvp"),
                         ("shooting (solve_ivp)", "femcapsule.shooting")):
        if not available(module, "solve"):
            table.add("c", f"{name} at <= 1e-6", None, note="module not available yet")
            continue
        mod = importlib.import_module(module)
        tol, _, err = _cheapest(lambda t: mod.solve(problem, tol=t)[0], tolerances, reference)
        if tol is None:
            table.add("c", f"{name} at <= 1e-6", None, note=f"no tolerance reached 1e-6 ({err})")
            continue
        baselines.append((name, lambda mod=mod, tol=tol: mod.solve(problem, tol=tol), f"tol {tol:g}, error {err:.1e}"))
    fns = [fn for _, fn, _ in contenders] + [fn for _, fn, _ in baselines]
    times = median_times(fns, repeats=repeats)
    t_fe = times[0]
    for (name, _, note), t in zip(contenders, times):
        table.add("c", f"{name}, red cell with shear (mu = {problem.mu:.3g}), <= 1e-6", t, "< 50 ms",
                  note=note + f"; {note_ref}")
    for (name, _, note), t in zip(baselines, times[len(contenders):]):
        table.add("c", f"FE P2 vs {name} at the same accuracy", t_fe, ">= 5x", t, note)
        if compiled:
            table.add("c", f"FE P2, numpy assembly vs {name}", times[1], ">= 5x", t, note)


# ---- (d) FE cost against element count --------------------------------------------------------
def bench_fe_cost(table: Table, repeats: int, plot: Path):
    import numpy as np

    from femcapsule import fe
    from femcapsule.fe import numba_policy

    problem = red_cell_scene().problem()
    counts = (16, 32, 64, 128, 256, 512, 1024, 2048, 4096)
    series = {}
    with numba_policy.using("compiled"):     # the loops of long runs (numpy without numba)
        for order in (1, 2):
            fns = [lambda n=n: fe.solve(problem, order=order, elements=n, accuracy=None) for n in counts]
            series[order] = median_times(fns, repeats=max(3, repeats // 2))
        dofs = {order: [fe.solve(problem, order=order, elements=n, accuracy=None)[0].info.get("dofs")
                        for n in counts] for order in (1, 2)}
    for order in (1, 2):
        t = np.array(series[order])
        slope = np.polyfit(np.log(counts[-4:]), np.log(t[-4:]), 1)[0]
        table.add("d", f"FE P{order}: time at 64 / 1024 / 4096 elements", t[counts.index(1024)], "near-linear",
                  note=f"{_fmt_time(t[2])} / {_fmt_time(t[6])} / {_fmt_time(t[8])}; "
                       f"log-log slope over 512-4096 elements = {slope:.2f}")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.5))
    for order, marker in ((1, "o"), (2, "s")):
        ax.loglog(counts, series[order], marker=marker, label=f"P{order} (dofs {dofs[order][0]} to {dofs[order][-1]})")
    ref = np.array(counts, dtype=float)
    ax.loglog(ref, series[2][-1] * ref / ref[-1], "k--", lw=1, label="slope 1 (linear)")
    ax.set_xlabel("elements per region")
    ax.set_ylabel("wall time of fe.solve (s), median")
    ax.set_title("FE cost: assembly + Newton solve, red cell with shear")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(plot, dpi=120)
    plt.close(fig)
    table.add("d", f"plot written: {plot.name}", None)


# ---- (h) bending --------------------------------------------------------------------------------
RED_CELL_BENDING_J = 2e-19


def bench_bending(table: Table, repeats: int):
    """(h) the bending solve of the red cell against the FE solve without bending (same scene)."""
    import femcapsule

    plain = red_cell_scene()
    bending = plain.replace(bending_modulus=RED_CELL_BENDING_J)
    eq = femcapsule.solve(bending).primary
    b = eq.bending
    # the independent method (collocation, no code shared with the FE; its default tolerance 1e-8)
    ref = femcapsule.solve(bending, "bvp", analyse=False).primary
    pairs = (("P_c", eq.internal_pressure_ratio, ref.internal_pressure_ratio), ("L", eq.length, ref.length),
             ("Dk", b.curvature_jump, ref.bending.curvature_jump),
             ("tau_hat_c", b.outer_rim_tension, ref.bending.outer_rim_tension))
    err = max(abs(x - y) / abs(y) for _, x, y in pairs)
    fns = [lambda: femcapsule.solve(bending), lambda: femcapsule.solve(plain)]
    t_bend, t_plain = median_times(fns, repeats=repeats)
    cpu_bend, cpu_plain = median_times(fns, repeats=repeats, clock=time.process_time)
    note = (f"P2, {eq.info['elements']} elements per region (meshes {eq.info['refinements']}), error estimate "
            f"{eq.info['error_estimate']:.1e}; max relative difference of P_c, L, Dk, tau_hat_c from bending_bvp "
            f"(tol 1e-8) {err:.1e}; G = dE/dA_c, 2G / w - 1 = {2 * eq.release_rate / eq.fracture_energy_bending - 1:.1e}")
    table.add("h", "bending, red cell (kappa = 2e-19 J): femcapsule.solve(scene), <= 1e-6", t_bend, "< 50 ms",
              t_plain, note + "; baseline: the same scene without bending (FE, shear, with its energy and "
              "stability), ratio < 1: bending costs more")
    table.add("h", "the same, CPU time of the process (time.process_time)", cpu_bend, "< 50 ms", cpu_plain,
              "less sensitive than the wall time to the load of a shared machine")
    # the solver alone: without the energy / stability annotation (analyse=False), both sides
    fns = [lambda: femcapsule.solve(bending, analyse=False), lambda: femcapsule.solve(plain, analyse=False)]
    t_bend, t_plain = median_times(fns, repeats=repeats)
    cpu_bend, cpu_plain = median_times(fns, repeats=repeats, clock=time.process_time)
    table.add("h", "the same without the stability analysis (analyse=False): wall time", t_bend, "< 50 ms", t_plain,
              "baseline: the scene without bending, analyse=False")
    table.add("h", "the same without the stability analysis (analyse=False): CPU time", cpu_bend, "< 50 ms", cpu_plain,
              "")


# ---- (e) sequences and fits -------------------------------------------------------------------
def bench_analysis(table: Table, repeats: int):
    if not available("femcapsule.sequences", "sequence"):
        table.add("e", "40-step detachment sequence", None, "< 2 s", note="femcapsule.sequences not available yet")
        table.add("e", "fit of A and V to 10 steps", None, "< 5 s", note="femcapsule.sequences not available yet")
        return
    import numpy as np

    from femcapsule import sequences

    scene = fluid_scene()
    diameters = np.linspace(3.0, 1.5, 40)
    seq = sequences.sequence(scene, diameters)
    n_ok = sum(step.ok for step in seq.steps)
    t_seq, = median_times([lambda: sequences.sequence(scene, diameters)], repeats=max(3, repeats // 2))
    table.add("e", "40-step detachment sequence (fluid, continuation)", t_seq, "< 2 s",
              note=f"Dc {diameters[0]:g} -> {diameters[-1]:g} um, {n_ok}/40 steps ok")
    shear = red_cell_scene()
    try:
        t_seq_fe, = median_times([lambda: sequences.sequence(shear, diameters)], repeats=max(3, repeats // 4))
        n_ok = sum(step.ok for step in sequences.sequence(shear, diameters).steps)
        table.add("e", "40-step detachment sequence (with shear, FE defaults)", t_seq_fe, "< 2 s",
                  note=f"{n_ok}/40 steps ok")
    except Exception as exc:  # noqa: BLE001
        table.add("e", "40-step detachment sequence (with shear, FE)", None, note=f"{type(exc).__name__}: {exc}")
    if not available("femcapsule.fit", "fit_experiment"):
        table.add("e", "fit of A and V to 10 steps", None, "< 5 s", note="femcapsule.fit not available yet")
        return
    from femcapsule.fit import fit_experiment

    # synthetic experiment: L(Dc) of the fluid model itself at known A, V (10 steps); the fit
    # must recover them
    truth = scene.replace(area=135.0, volume=128.0)
    steps = sequences.sequence(truth, np.linspace(3.2, 2.0, 10)).steps
    with tempfile.TemporaryDirectory() as tmp:
        csv_path = Path(tmp) / "experiment.csv"
        csv_path.write_text("suction_Pa,contact_diameter_um,length_um\n" + "".join(
            f"{st.suction!r},{st.contact_diameter!r},{st.equilibrium.length * 2.5!r}\n" for st in steps if st.ok))
        fit = lambda: fit_experiment(csv_path, scene)  # noqa: E731  (Rp = 2.5 um, Dp = 6 um, fluid)
        result = fit()
        t_fit, = median_times([fit], repeats=max(3, repeats // 4), warmup=0)
    table.add("e", f"fit of A and V to {sum(st.ok for st in steps)} steps (fluid model, synthetic data)", t_fit,
              "< 5 s", note=f"A = {result.area:.6g} um^2 (true 135), V = {result.volume:.6g} um^3 (true 128)")
    bench_fit_uncertainty(table, repeats, scene, steps, t_fit)


def bench_fit_uncertainty(table: Table, repeats: int, scene, steps, t_fit):
    """(e) the fit's error propagation (share of the fit's time), the posterior of a 10-step fluid
    experiment, fit-batch of 20 cells on 1 and 2 processes."""
    import time

    import numpy as np

    from femcapsule.fit import fit_experiment
    from femcapsule.uncertainty import propagate

    if not available("femcapsule.uncertainty", "propagate"):
        return
    rows = np.random.default_rng(4)
    with tempfile.TemporaryDirectory() as tmp:
        csv_path = Path(tmp) / "noisy.csv"
        lengths = [st.equilibrium.length * 2.5 + 0.03 * rows.standard_normal() for st in steps]
        csv_path.write_text("suction_Pa,contact_diameter_um,length_um\n" + "".join(
            f"{st.suction!r},{st.contact_diameter!r},{lm!r}\n" for st, lm in zip(steps, lengths)))
        fit = fit_experiment(csv_path, scene, start=(135.0, 128.0), length_error=0.03)
        model, names = fit.rowmodel, fit.names
        point = fit.parameters()

        def errors():  # what the fit adds for its standard errors: the model's derivatives, propagation
            d = [model.derivatives(m, point, names + ("contact_diameter", "suction")) for m in range(len(model))]
            h = [model.hessians(m, point, names) for m in range(len(model))]
            r = [fit.experiment.length[i] for i in fit.model_rows]
            propagate(names, d, r, [0.03] * len(d), [0.0] * len(d), [0.0] * len(d), hessians=h)

        t_err, = median_times([errors], repeats=max(3, repeats // 2))
        table.add("e", "fit: standard errors of A, V and every step (derivatives + propagation)", t_err,
                  f"< {0.2 * t_fit:.3g} s", note=f"{100 * t_err / t_fit:.1f} % of the fit's time (target < 20 %)")
        if available("emcee", "EnsembleSampler"):
            from femcapsule.posterior import sample_posterior

            tic = time.perf_counter()
            post = sample_posterior(fit, seed=0)
            table.add("e", "fit: posterior of a 10-step fluid experiment (16 walkers x 500 steps)",
                      time.perf_counter() - tic, "< 60 s",
                      note=f"{post.effective_samples:.0f} effective samples, likelihood check "
                           f"{post.likelihood_check_um:.1e} um")
        from femcapsule.fitbatch import fit_batch

        cells = Path(tmp) / "cells"
        cells.mkdir()
        for k in range(20):
            (cells / f"cell{k:02d}.csv").write_text(csv_path.read_text())
        times = {}
        for workers in (1, 2):
            tic = time.perf_counter()
            fit_batch(cells, scene, Path(tmp) / f"out{workers}", workers=workers, start=(135.0, 128.0))
            times[workers] = time.perf_counter() - tic
        table.add("e", "fit-batch of 20 cells, 2 processes", times[2], baseline=times[1],
                  note="baseline: 1 process; ratio ~2 when both cores are used")


# ---- (f) sweep throughput -------------------------------------------------------------------
def bench_sweep(table: Table, repeats: int):
    from femcapsule.sweep import run_sweep

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "sweep.toml"
        path.write_text(FLUID_SCENE + '[sweep]\noutput = "out.csv"\n'
                        'grid = {volume = {start = 120, stop = 134, num = 12}, '
                        '"contact.diameter" = {start = 2.0, stop = 3.5, num = 8}}\n')
        # the same points without the energy/stability analysis ([solver] stability = false)
        bare = Path(tmp) / "sweep_bare.toml"
        bare.write_text(path.read_text().replace('[sweep]\noutput = "out.csv"', '[solver]\nstability = false\n'
                                                 '[sweep]\noutput = "bare.csv"'))
        n = 96
        t_serial, t_pool, t_bare = median_times(
            [lambda: run_sweep(path, workers=1, resume=False, progress=False),
             lambda: run_sweep(path, workers=2, resume=False, progress=False),
             lambda: run_sweep(bare, workers=1, resume=False, progress=False)], repeats=max(3, repeats // 3),
            warmup=1)
    table.add("f", f"sweep of {n} fluid points, 1 process (in-process)", t_serial, None,
              note=f"{n / t_serial:.0f} points/s incl. fsync per batch")
    table.add("f", f"the same sweep with `[solver] stability = false`, 1 process", t_bare, None, t_serial,
              note="baseline: with the energy/stability analysis")
    table.add("f", f"sweep of {n} fluid points, 2 local processes (spawn)", t_pool, None, t_serial,
              note=f"{n / t_pool:.0f} points/s incl. process start-up (~1 s: spawn + scipy import)")
    # a heavier sweep: the red cell with shear (FE), 20 x 20 (V, Dc), a quarter of it infeasible
    # (those points follow the family until the seal is lost: most of the cost)
    cli = cli_command()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "sweep_fe.toml"
        path.write_text(FLUID_SCENE.replace('"0 mN/m"', '"6e-3 mN/m"') + '[sweep]\noutput = "out.csv"\n'
                        'grid = {volume = {start = 122, stop = 134, num = 20}, '
                        '"contact.diameter" = {start = 2.0, stop = 3.5, num = 20}}\n')
        runs = {}
        for workers in (1, 2):
            runs[workers], _ = _process_time(cli + ["sweep", str(path), "--workers", str(workers), "--restart",
                                                    "--no-progress"], max(2, repeats // 4))
        with open(Path(tmp) / "out.csv") as fh:
            rows = list(csv.DictReader(fh))
    ok = sum(r["status"] == "ok" for r in rows)
    table.add("f", f"sweep of {len(rows)} FE points (shear), 1 process (CLI, end to end)", runs[1], None,
              note=f"{ok} ok, {len(rows) - ok} infeasible")
    table.add("f", f"sweep of {len(rows)} FE points (shear), 2 local processes (CLI, end to end)", runs[2], None,
              runs[1], note="workers run single-threaded BLAS")


# ---- (g) the numba policy, end to end -----------------------------------------------------------
def bench_numba_policy(table: Table, repeats: int):
    """Whole CLI processes as the user runs them, interleaved: the policy ("auto": numpy until the
    process's numpy work would have paid for loading numba) against FEMCAPSULE_NUMBA=1 and =0."""
    from femcapsule.fe import numba_policy

    if not numba_policy.compiled_available():
        table.add("g", "numba policy", None, note="numba not installed (or FEMCAPSULE_NUMBA=0): nothing to compare")
        return
    cli = cli_command()
    base = {k: v for k, v in os.environ.items() if k != "FEMCAPSULE_NUMBA"}
    modes = (("auto", base), ("FEMCAPSULE_NUMBA=1", {**base, "FEMCAPSULE_NUMBA": "1"}),
             ("FEMCAPSULE_NUMBA=0", {**base, "FEMCAPSULE_NUMBA": "0"}))
    default = str(default_scene_path())
    with tempfile.TemporaryDirectory() as tmp:
        sweep = Path(tmp) / "sweep_fe.toml"
        sweep.write_text(FLUID_SCENE.replace('"0 mN/m"', '"6e-3 mN/m"') + '[sweep]\noutput = "out.csv"\n'
                         'grid = {volume = {start = 122, stop = 134, num = 20}, '
                         '"contact.diameter" = {start = 2.0, stop = 3.5, num = 20}}\n')
        commands = (("femcapsule solve default.toml --json (1 FE solve)", ["solve", default, "--json"],
                     max(repeats, 5)),
                    ("femcapsule sequence default.toml, 40 contact diameters (40 FE solves)",
                     ["sequence", default, "--contact-diameters", "3.0:1.5:40", "--json"], max(3, repeats // 2)),
                    ("femcapsule sweep, 400 FE points, 1 process",
                     ["sweep", str(sweep), "--workers", "1", "--restart", "--no-progress"], max(2, repeats // 5)))
        _process_time(cli + commands[0][1], 1, env=modes[1][1])      # numba's cache warm
        for what, args, n in commands:
            times = interleaved_process_times([(cli + args, env) for _, env in modes], n)
            for (mode, _), t in zip(modes[1:], times[1:]):
                table.add("g", f"{what}: as it runs (auto) vs {mode}", times[0], None, t,
                          note="ratio > 1: the policy is faster")


# ---- main -----------------------------------------------------------------------------------
def main(argv=None):
    parser = argparse.ArgumentParser(prog="python benchmarks/bench_all.py", description=__doc__.splitlines()[0],
                                     epilog="Writes results.md and fe_cost.png into --out; the tracked files in "
                                     "benchmarks/ only with --update-tracked.")
    parser.add_argument("--repeats", type=int, default=15, help="runs per measurement (default: %(default)s)")
    parser.add_argument("--only", default="a,b,c,d,e,f,g,h", help="comma-separated sections (default: all)")
    parser.add_argument("--out", default="bench-out", help="directory for results.md and fe_cost.png "
                        "(default: ./bench-out)")
    parser.add_argument("--update-tracked", action="store_true",
                        help="write benchmarks/results.md and benchmarks/fe_cost.png (the tracked results) instead")
    parser.add_argument("--results", help="results file (default: results.md in the output directory)")
    args = parser.parse_args(argv)
    out_dir = HERE if args.update_tracked else Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    args.results = args.results or str(out_dir / "results.md")
    sections = set(args.only.split(","))
    table = Table()
    started = datetime.datetime.now().astimezone()
    runs = (("a", lambda: bench_fluid(table, args.repeats)),
            ("b", lambda: bench_startup(table, args.repeats)),
            ("c", lambda: bench_fe_accuracy(table, args.repeats)),
            ("d", lambda: bench_fe_cost(table, args.repeats, out_dir / "fe_cost.png")),
            ("e", lambda: bench_analysis(table, args.repeats)),
            ("f", lambda: bench_sweep(table, args.repeats)),
            ("g", lambda: bench_numba_policy(table, args.repeats)),
            ("h", lambda: bench_bending(table, args.repeats)))
    for key, run in runs:
        if key not in sections:
            continue
        try:
            run()
        except Exception as exc:  # noqa: BLE001 - report and go on with the other sections
            traceback.print_exc()
            table.add(key, "section failed", None, note=f"{type(exc).__name__}: {exc}")
    text = (f"# femcapsule benchmarks\n\n"
            f"Run {started:%Y-%m-%d %H:%M %Z} by `python benchmarks/bench_all.py --repeats {args.repeats}"
            f"{'' if sections == set('abcdefgh') else ' --only ' + args.only}`.\n\n"
            f"Machine: {machine()}.\n\n"
            f"Medians over repeats, femcapsule and its baseline measured interleaved; ratio = baseline time / "
            f"femcapsule time (> 1: femcapsule faster).\n\n" + table.markdown() + "\n")
    Path(args.results).write_text(text)
    print(f"wrote {args.results}")


if __name__ == "__main__":
    main()
