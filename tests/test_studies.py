"""Convergence study and stability matrix (the studies call the same solvers as solve())."""

import csv
import math

import time

import pytest

from femcapsule import InfeasibleGeometry, Scene, studies
from femcapsule.errors import INFEASIBLE, INTERNAL_ERROR, INVALID, NOT_CONVERGED, OK, OUTCOMES, TIME_LIMIT
from femcapsule.plotting import plot_convergence
from femcapsule.studies import (CONVERGENCE_COLUMNS, converge, default_settings, is_acceptable,
                                observed_orders, stability, stability_cases, stability_table)

from .conftest import FLUID_RED_CELL


def test_convergence_against_the_exact_fluid_solution(tmp_path):
    """mu = 0: errors against the analytic solution, FE orders 2 (P1), 4 (P2) and 6 (P3) observed."""
    scene = FLUID_RED_CELL
    runs = [("fe", {"order": k, "elements": n}) for k in (1, 2, 3) for n in (4, 8, 16, 32)]
    runs += [("shooting", {"tol": t}) for t in (1e-6, 1e-10)]
    study = converge(scene, runs, repeats=1, progress=False)
    assert study.reference_method == "cmc"
    assert all(r["status"] == "ok" for r in study.rows)
    assert 1.8 < study.orders["fe_p1"] < 2.2
    assert 3.6 < study.orders["fe_p2"] < 4.4
    assert 5.2 < study.orders["fe_p3"] < 6.5     # the fit includes pre-asymptotic 4 elements
    fe2 = [r for r in study.rows if r["method"] == "fe" and r["order"] == 2]
    errs = [r["err_tension"] for r in fe2]
    assert errs == sorted(errs, reverse=True)  # monotone decrease with refinement
    tight = [r for r in study.rows if r["method"] == "shooting" and r["tolerance"] == 1e-10][0]
    assert max(tight[f"err_{q}"] for q in ("internal_pressure_ratio", "length", "contact_angle", "tension")) < 1e-8
    plot_convergence(study, tmp_path / "dofs.png", tmp_path / "time.png")
    assert (tmp_path / "dofs.png").stat().st_size > 10_000 and (tmp_path / "time.png").stat().st_size > 10_000


def test_convergence_with_shear_uses_a_verified_reference():
    scene = Scene.default()
    runs = [("fe", {"order": 2, "elements": n}) for n in (4, 8, 16)]
    study = converge(scene, runs, reference_elements=256, repeats=1, progress=False)
    assert study.reference_method == "fe"
    # the note carries the reference's own check against the independent shooting solver
    diff = float(study.reference_note.split("by ")[-1].rstrip(")"))
    assert diff < 1e-8
    assert 3.5 < study.orders["fe_p2"] < 4.5


def test_observed_orders_recovers_a_known_slope():
    rows = [{"method": "fe", "order": 1, "status": "ok", "elements": n, "err_tension": 3.0 * n**-2.0}
            for n in (8, 16, 32, 64)]
    assert observed_orders(rows)["fe_p1"] == pytest.approx(2.0, rel=1e-12)


def test_converge_cli_writes_the_documented_columns(tmp_path):
    from femcapsule.cli import main

    out = tmp_path / "conv"
    assert main(["converge", "--quick", "--repeats", "1", "--out", str(out)]) == 0
    with open(out / "convergence.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert set(CONVERGENCE_COLUMNS) <= set(rows[0])
    assert {r["method"] for r in rows} == {"fe", "shooting", "bvp"}
    assert len(rows) == len(default_settings(quick=True))
    for r in rows:
        if r["status"] == "ok":
            assert all(math.isfinite(float(r[c])) for c in ("seconds", "err_length", "err_tension"))
    assert (out / "error_vs_dofs.png").exists() and (out / "error_vs_time.png").exists()


def test_stability_matrix_documents_the_required_ranges():
    names = {c.name for c in stability_cases(Scene.default())}
    for needle in ("P_bar=0.05", "P_bar=1e+06", "Dc=0.05Rp", "Dc=1.998Rp", "V=Vmin+0.1%", "V=Vmax-0.1%",
                   "thin neck", "flat sphere", "Dp~Dc", "biconcave", "mu=1e-09", "mu=1"):
        assert needle in names


CI_CASES = ("P_bar=4", "P_bar=1e+06", "Dc=1.998Rp", "V=Vmax-0.1%", "flat sphere", "Dp~Dc", "mu=1e-09")


def test_stability_matrix_at_ci_size():
    """Every run converges to an answer verified against another method, or raises a named error."""
    base = Scene.default()
    cases = [c for c in stability_cases(base, quick=True) if c.name in CI_CASES]
    rows = stability(base, cases=cases, methods=["fe", "shooting"], time_limit=60, progress=False)
    assert len(rows) == 2 * len(cases)
    for row in rows:
        assert is_acceptable(row, tolerance=1e-5), row
        assert row["status"] == OK and row.get("check") is not None
    assert all(f"| {OK} |" in line for line in stability_table(rows).splitlines()[2:])


def test_stability_contract_in_the_vocabulary_of_outcomes():
    """ok and verified, or a named femcapsule error; a hang or any other exception never passes."""
    assert is_acceptable({"status": OK}) and is_acceptable({"status": OK, "check": 1e-6})
    assert not is_acceptable({"status": OK, "check": 1e-3}) and not is_acceptable({"status": OK, "check": math.nan})
    for status in OUTCOMES[1:]:
        assert is_acceptable({"status": status}) == (status in (INVALID, INFEASIBLE, NOT_CONVERGED)), status


def _raise(exc):
    def solve_problem(problem, method, **options):
        raise exc
    return solve_problem


def _hang(problem, method, **options):
    time.sleep(30)


@pytest.mark.parametrize("solver,status,detail", [
    (_raise(InfeasibleGeometry("no equilibrium: the capsule cannot seal")), INFEASIBLE, "cannot seal"),
    (_raise(ZeroDivisionError("float division by zero")), INTERNAL_ERROR, "ZeroDivisionError: float division"),
    (_hang, TIME_LIMIT, "no answer within 0.5 s"),
], ids=[INFEASIBLE, INTERNAL_ERROR, TIME_LIMIT])
def test_each_stability_run_ends_in_one_outcome(monkeypatch, solver, status, detail):
    """Each run of the matrix (in a forked child) reports its ending as an outcome word."""
    monkeypatch.setattr(studies, "solve_problem", solver)  # the child is forked: it inherits this
    out = studies._run_limited("fe", Scene.default(), {}, time_limit=0.5)
    assert out["status"] == status and detail in out["message"], out
