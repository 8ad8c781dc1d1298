"""Sweeps: the file format, identical tables from every executor, durability and resuming.

References: every row is compared with a direct ``femcapsule.solve`` of the same scene (built
independently with ``Scene.replace``), exactly (floats are written with repr precision, so they
read back bit for bit); tables from different executors and from interrupted-then-resumed runs
are compared with an uninterrupted serial run, row for row.
"""

import csv
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from femcapsule import InfeasibleGeometry, NotConverged, Scene, SceneError, solve
from femcapsule.sweep import (
    COLUMNS,
    RENAMED,
    RESULT_COLUMNS,
    SweepSpec,
    load_sweep,
    read_table,
    run_sweep,
)

VOLUMES = ["115 um^3", 120, "130 um^3"]  # a number is in the canonical unit um^3
CONTACTS = (2.5, 4.0, 4)  # start, stop, num (um): 2.5, 3.0, 3.5, 4.0

BASE_SCENE = (Path(__file__).resolve().parent.parent / "examples" / "fluid_red_cell.toml").read_text(encoding="utf-8")


def write_sweep(tmp_path, name="sweep.toml", output="results.csv", extra=""):
    (tmp_path / "base.toml").write_text(BASE_SCENE)
    path = tmp_path / name
    path.write_text(textwrap.dedent(f"""
        scene = "base.toml"
        [sweep]
        output = "{output}"
        {extra}
        grid = {{ volume = ["115 um^3", 120, "130 um^3"], "contact.diameter" = {{start = "2.5 um", stop = "4 um", num = 4}} }}
    """))
    return path


def expected_scenes():
    """The 12 grid scenes built independently of the sweep module, in grid order."""
    import tomllib

    base = Scene.from_dict(tomllib.loads(BASE_SCENE))
    return [base.replace(volume=v, contact_diameter=float(d))
            for v in (115.0, 120.0, 130.0) for d in np.linspace(*CONTACTS)]


# ---- format ---------------------------------------------------------------------------------
def test_grid_points_are_the_cartesian_product_with_stable_ids(tmp_path):
    spec = load_sweep(write_sweep(tmp_path))
    assert spec.output == tmp_path / "results.csv"
    assert [p.scene for p in spec.points] == [s.replace(source=p.scene.source)
                                             for s, p in zip(expected_scenes(), spec.points)]
    assert spec.axes["contact.diameter"] == list(np.linspace(*CONTACTS))  # ends exact, numpy's spacing
    ids = [p.point_id for p in spec.points]
    assert len(set(ids)) == 12
    assert ids == [p.point_id for p in load_sweep(write_sweep(tmp_path)).points]  # stable across loads
    # an explicit point list naming the same scene gets the same id (the id is of the inputs);
    # a different unit spelling of the same value (3000 nm = 3 um exactly) changes nothing
    for i, point in enumerate(('{volume = 120, "contact.diameter" = "3000 nm"}',
                               '{volume = "0.12 pL", "contact.diameter" = 3}')):
        (tmp_path / f"points{i}.toml").write_text(f'scene = "base.toml"\n[sweep]\npoints = [{point}]\n')
    exact = load_sweep(tmp_path / "points0.toml").points[0]
    rounded = load_sweep(tmp_path / "points1.toml").points[0]
    same = next(p for p in spec.points if p.values == {"capsule.volume": 120.0, "contact.diameter": 3.0})
    assert exact.point_id == same.point_id and exact.scene == same.scene.replace(source=exact.scene.source)
    assert rounded.scene.volume == pytest.approx(120.0, rel=1e-15)  # pL -> um^3 (pint may round)
    assert (rounded.point_id == same.point_id) == (rounded.scene.volume == 120.0)


def test_inline_scene_method_and_explicit_points(tmp_path):
    path = tmp_path / "inline.toml"
    path.write_text(BASE_SCENE + textwrap.dedent("""
        [sweep]
        method = "cmc"
        output = "inline.csv"
        points = [{suction = "12 Pa"}, {suction = 8, "contact.diameter" = "3.5 um"}]
    """))
    spec = load_sweep(path)
    assert [(p.scene.suction, p.scene.contact_diameter, p.scene.solver.method) for p in spec.points] == [
        (12.0, 3.0, "cmc"), (8.0, 3.5, "cmc")]
    rows = read_table(run_sweep(spec, workers=1, progress=False))
    for p in spec.points:
        direct = solve(p.scene).solutions
        mine = [r for r in rows if r["point_id"] == p.point_id]
        assert len(mine) == len(direct)
        assert [float(r["internal_pressure_ratio"]) for r in mine] == [e.internal_pressure_ratio for e in direct]


def test_points_without_stability_have_the_same_equilibria_and_default_ids_are_unchanged(tmp_path):
    """``solver.stability = false`` skips the energy/stability analysis only: the same equilibria
    (bit for bit, possibly in another order, as the primary is then the smallest free area), and a
    point with the default (true) keeps the id it had before the key existed (hash without it)."""
    import hashlib
    import json

    (tmp_path / "base.toml").write_text(BASE_SCENE)
    path = tmp_path / "s.toml"
    path.write_text('scene = "base.toml"\n[sweep]\ngrid = { "solver.stability" = [true, false], '
                    '"contact.diameter" = [2.5, 3.5] }\n')
    spec = load_sweep(path)
    rows = read_table(run_sweep(spec, workers=1, progress=False))
    by_point = {p.point_id: sorted(float(r["internal_pressure_ratio"]) for r in rows if r["point_id"] == p.point_id)
                for p in spec.points}
    for with_analysis, without in zip(spec.points[:2], spec.points[2:]):
        assert with_analysis.scene.solver.stability and not without.scene.solver.stability
        assert by_point[with_analysis.point_id] == by_point[without.point_id] and by_point[without.point_id]
        direct = solve(without.scene).solutions
        assert all(e.stability is None and e.energy is None for e in direct)
        inputs = with_analysis.scene.canonical()
        inputs.pop("dimensionless_suction")
        del inputs["solver"]["stability"]
        legacy = hashlib.sha256(json.dumps(inputs, sort_keys=True, separators=(",", ":"), default=repr).encode())
        assert with_analysis.point_id == legacy.hexdigest()[:16] != without.point_id


@pytest.mark.parametrize("sweep_text,key,needle", [
    ('[sweep]\ngrid = {volume = [120]}\nspeed = 3', "sweep.speed", "unknown key sweep.speed"),
    ('[sweep]\ngrid = {diameter = [3]}', "sweep.grid.diameter", "ambiguous"),
    ('[sweep]\ngrid = {colour = [3]}', "sweep.grid.colour", "unknown key 'colour'"),
    ('[sweep]\ngrid = {volume = [120]}\npoints = [{volume = 120}]', "sweep.grid", "exactly one of"),
    ('[sweep]\noutput = "x.csv"', "sweep.grid", "exactly one of"),
    ('[sweep]\ngrid = {volume = {start = 110, stop = 130, num = 0}}', "sweep.grid.volume.num", "integer from 1"),
    ('[sweep]\ngrid = {volume = {start = 110, stop = 130}}', "sweep.grid.volume", "start = ..., stop = ..., num"),
    ('[sweep]\ngrid = {volume = ["3 Pa"]}', "sweep.grid.capsule.volume", "expected a quantity convertible to um^3"),
    ('[sweep]\ngrid = {volume = [120, 120]}', "sweep.grid.volume", "repeated values"),
    ('[sweep]\ngrid = {"contact.diameter" = [3, 5.5]}', "contact.diameter", "sweep point 1"),
    ('[sweep]\npoints = [{volume = 120}, {"capsule.volume" = "120 um^3"}]', "sweep.points", "same scene"),
    ('[sweep]\npoints = [{volume = [120, 130]}]', "sweep.points[0]", "one value"),
    ('[sweep]\ngrid = {volume = [120]}\nworkers = 0', "sweep.workers", ">= 1"),
    ('[sweep]\ngrid = {volume = [120]}\nmethod = "magic"', "sweep.method", "allowed values"),
    ('[sweep]\ngrid = {volume = [120]}\nmethod = "fe"\n[extra]\nx = 1', "extra", "unknown top-level key"),
])
def test_bad_sweep_files_raise_scene_error_naming_the_key(tmp_path, sweep_text, key, needle):
    (tmp_path / "base.toml").write_text(BASE_SCENE)
    path = tmp_path / "bad.toml"
    path.write_text('scene = "base.toml"\n' + sweep_text + "\n")
    with pytest.raises(SceneError) as info:
        load_sweep(path)
    assert needle in str(info.value)
    assert info.value.key == key
    assert "\n" not in str(info.value)


def test_missing_base_scene_and_both_kinds_of_base(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text('[sweep]\ngrid = {volume = [120]}\n')
    with pytest.raises(SceneError, match="missing base scene"):
        load_sweep(path)
    path.write_text('scene = "nope.toml"\n[sweep]\ngrid = {volume = [120]}\n')
    with pytest.raises(SceneError, match="does not exist"):
        load_sweep(path)
    path.write_text('scene = "nope.toml"\n' + BASE_SCENE + '[sweep]\ngrid = {volume = [120]}\n')
    with pytest.raises(SceneError, match="not both"):
        load_sweep(path)


# ---- executors ------------------------------------------------------------------------------
def check_rows_against_direct_solve(spec: SweepSpec, rows):
    """Every row equals a direct solve of its scene, bit for bit; errors match type and message."""
    by_id = {}
    for r in rows:
        by_id.setdefault(r["point_id"], []).append(r)
    assert set(by_id) == {p.point_id for p in spec.points}
    for p in spec.points:
        mine = sorted(by_id[p.point_id], key=lambda r: r["solution"])
        try:
            result = solve(p.scene)
        except InfeasibleGeometry as exc:
            assert [(r["status"], r["error"], r["n_solutions"]) for r in mine] == [("infeasible", str(exc), "0")]
            assert all(mine[0][k] == "" for k in RESULT_COLUMNS)
            continue
        except NotConverged as exc:  # pragma: no cover - not expected for the fluid solver
            assert [(r["status"], r["error"]) for r in mine] == [("not_converged", str(exc))]
            continue
        assert len(mine) == len(result.solutions)
        for i, (row, sol) in enumerate(zip(mine, result.solutions)):
            assert (row["status"], row["solution"], row["n_solutions"]) == ("ok", str(i), str(len(result.solutions)))
            d = sol.to_dict()
            for col in RESULT_COLUMNS:
                value = d.get(RENAMED.get(col, col))
                if isinstance(value, float):
                    assert float(row[col]) == value, col  # exact: repr round trip
                elif value is None:
                    assert row[col] == ""
                else:
                    assert row[col] == str(value), col
            assert row["warnings"] == "; ".join(d["warnings"])
        assert float(mine[0]["volume_um3"]) == p.scene.volume and float(mine[0]["contact_diameter_um"]) == \
            p.scene.contact_diameter


def test_serial_processes_and_dask_give_identical_tables_equal_to_direct_solves(tmp_path):
    import distributed  # the parallel extra, part of the test extras: a hard requirement
    spec = load_sweep(write_sweep(tmp_path))
    serial = read_table(run_sweep(spec, workers=1, progress=False, output=tmp_path / "serial.csv"))
    check_rows_against_direct_solve(spec, serial)
    statuses = {r["status"] for r in serial}
    assert statuses == {"ok", "infeasible"} and any(r["solution"] == "1" for r in serial)  # a real mix
    local = read_table(run_sweep(spec, workers=2, progress=False, output=tmp_path / "local.csv"))
    assert local == serial
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        dask_rows = read_table(run_sweep(spec, scheduler=cluster.scheduler_address, progress=False,
                                         output=tmp_path / "dask.csv"))
    assert dask_rows == serial


# ---- durability and resuming ----------------------------------------------------------------
def assert_whole_rows(path):
    text = path.read_text()
    assert text.endswith("\n")
    lines = text.splitlines()
    assert lines[0] == ",".join(COLUMNS)
    for row in csv.reader(lines[1:]):
        assert len(row) == len(COLUMNS)
    return len(lines) - 1


def test_killed_sweep_keeps_finished_batches_and_resume_computes_only_the_rest(tmp_path):
    path = write_sweep(tmp_path, extra="chunk = 3")
    spec = load_sweep(path)
    # a hard kill (SIGKILL, nothing can clean up) right after the first batch is on disk
    child = textwrap.dedent("""
        import os, signal, sys
        from femcapsule.sweep import run_sweep
        run_sweep(sys.argv[1], workers=1, progress=False,
                  on_batch=lambda ids: os.kill(os.getpid(), signal.SIGKILL))
    """)
    proc = subprocess.run([sys.executable, "-c", child, str(path)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    out = tmp_path / "results.csv"
    assert_whole_rows(out)
    first_batch = {p.point_id for p in spec.points[:3]}
    assert {r["point_id"] for r in read_table(out)} == first_batch  # the batch survived, nothing else
    computed = []
    run_sweep(path, workers=1, progress=False, on_batch=computed.extend)
    assert sorted(computed) == sorted(p.point_id for p in spec.points[3:])  # no point computed twice
    assert_whole_rows(out)
    reference = read_table(run_sweep(spec, workers=1, progress=False, output=tmp_path / "ref.csv"))
    assert read_table(out) == reference
    # a completed table: a rerun computes nothing
    again = []
    run_sweep(path, workers=1, progress=False, on_batch=again.extend)
    assert again == []


def test_interrupted_process_pool_writes_finished_batches_then_resumes(tmp_path):
    path = write_sweep(tmp_path, extra="chunk = 2")
    spec = load_sweep(path)

    def interrupt(ids):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_sweep(path, workers=2, progress=False, on_batch=interrupt)
    out = tmp_path / "results.csv"
    assert_whole_rows(out)
    done = {r["point_id"] for r in read_table(out)}
    # at least the batch that was being handled; chunks the workers finished meanwhile are kept too
    assert len(done) >= 2
    computed = []
    run_sweep(path, workers=2, progress=False, on_batch=computed.extend)
    assert set(computed) == {p.point_id for p in spec.points} - done and len(computed) == 12 - len(done)
    reference = read_table(run_sweep(spec, workers=1, progress=False, output=tmp_path / "ref.csv"))
    assert read_table(out) == reference


def test_resume_repairs_a_torn_write_and_retries_internal_errors(tmp_path):
    path = write_sweep(tmp_path)
    spec = load_sweep(path)
    out = tmp_path / "results.csv"
    reference = read_table(run_sweep(spec, workers=1, progress=False, output=tmp_path / "ref.csv"))
    lines = (tmp_path / "ref.csv").read_text().splitlines()[1:]
    rows = [dict(zip(COLUMNS, r)) for r in csv.reader(lines)]
    two_id = next(r["point_id"] for r in rows if r["n_solutions"] == "2")
    one_id = next(r["point_id"] for r in rows if r["n_solutions"] == "1")
    kept_ids = [pid for pid in dict.fromkeys(r["point_id"] for r in rows) if pid not in (one_id, two_id)][:5]
    kept = [ln for ln, r in zip(lines, rows) if r["point_id"] in kept_ids]
    two = [ln for ln, r in zip(lines, rows) if r["point_id"] == two_id]
    failed = dict(next(r for r in rows if r["point_id"] == one_id), status="internal_error",
                  error="MemoryError: simulated", n_solutions="0", solution="")
    failed.update({c: "" for c in RESULT_COLUMNS})
    failed_line = ",".join(failed[c] for c in COLUMNS)
    # complete points + an internal error (retried) + one of two rows of a point + half a row
    out.write_text(",".join(COLUMNS) + "\n" + "\n".join(kept + [failed_line, two[0]]) + "\n" + two[1][:40])
    computed = []
    run_sweep(path, workers=1, progress=False, on_batch=computed.extend)
    assert one_id in computed and two_id in computed
    assert not set(kept_ids) & set(computed)
    assert len(computed) == 12 - len(kept_ids)
    assert_whole_rows(out)
    assert read_table(out) == reference


def test_unwritable_output_is_a_scene_error_before_any_computation(tmp_path):
    computed = []
    path = write_sweep(tmp_path, output="no/such/dir/results.csv")
    with pytest.raises(SceneError, match="does not exist") as info:
        run_sweep(path, workers=1, progress=False, on_batch=computed.extend)
    assert info.value.key == "sweep.output"
    (tmp_path / "afile").write_text("x")
    path = write_sweep(tmp_path, output="afile/results.csv")
    with pytest.raises(SceneError, match="not a directory"):
        run_sweep(path, workers=1, progress=False, on_batch=computed.extend)
    # an existing file that is not a result table is never overwritten by a resume
    (tmp_path / "other.csv").write_text("a,b\n1,2\n")
    path = write_sweep(tmp_path, output="other.csv")
    with pytest.raises(SceneError, match="not a result table"):
        run_sweep(path, workers=1, progress=False, on_batch=computed.extend)
    assert (tmp_path / "other.csv").read_text() == "a,b\n1,2\n"
    if os.geteuid() != 0:  # root writes anywhere; the cases above cover root
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        path = write_sweep(tmp_path, output="ro/results.csv")
        with pytest.raises(SceneError, match="not writable"):
            run_sweep(path, workers=1, progress=False, on_batch=computed.extend)
    assert computed == []


def test_command_line_entry_prints_a_summary(tmp_path, capsys):
    from femcapsule.cli import build_parser

    args = build_parser().parse_args(["sweep", str(write_sweep(tmp_path)), "--workers", "1", "--no-progress"])
    assert args.func(args) == 0
    line = capsys.readouterr().out.strip()
    rows = read_table(tmp_path / "results.csv")
    n_ok = len({r["point_id"] for r in rows if r["status"] == "ok"})
    n_eq = sum(r["status"] == "ok" for r in rows)
    assert line.startswith(f"12 points: {n_ok} ok ({n_eq} equilibria), {12 - n_ok} infeasible; table ")


def test_worker_processes_get_single_threaded_blas(monkeypatch):
    """Local sweep workers are spawned with one BLAS/OpenMP thread each (the workers fill the
    cores), a value the user set is kept, and the parent's environment is restored."""
    import subprocess
    import sys

    from femcapsule.sweep import executors

    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    probe = [sys.executable, "-c", "import os; print(os.environ.get('OPENBLAS_NUM_THREADS'), os.environ['OMP_NUM_THREADS'])"]
    with executors._single_threaded_children():
        seen = subprocess.run(probe, capture_output=True, text=True, check=True).stdout.split()
    assert seen == ["1", "3"]
    assert "OPENBLAS_NUM_THREADS" not in os.environ and os.environ["OMP_NUM_THREADS"] == "3"
