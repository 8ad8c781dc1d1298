"""The shortcuts that make the bending solve fast (femcapsule/fe/bending.py, bending_solve.py), each
against the slower computation it replaces, computed independently here:

* the Jacobian (complex steps of the integrands at the quadrature points, mapped through the basis)
  against the complex-step derivative of the whole residual along each unknown;
* the Richardson scalars taken from the solution against those of the built Equilibrium;
* G = dE/dA_c along the family's tangent (no neighbour solved) against the five-point difference of
  the energies of the four neighbouring equilibria, each solved by Newton;
* Newton with chord steps against pure Newton: the same solution, fewer Jacobians.
"""

from dataclasses import replace

import numpy as np
import pytest

from femcapsule import Scene, fe
from femcapsule.fe import bending_solve as bs
from femcapsule.fe.bending import BendingSystem, newton

KAPPA_J = 2e-19


@pytest.fixture(scope="module")
def cell():
    """(problem, equilibrium without bending, system and solution at 64 P2 elements)."""
    problem = Scene.default().replace(bending_modulus=KAPPA_J).problem()
    eq0 = fe.solve(replace(problem, kappa=0.0))[0]
    beta = bs.grading_for(problem.kappa, min(eq0.rim_tension, eq0.internal_pressure_ratio + 1.0))
    system, u = bs.reach_kappa(problem, eq0, 2, 64, beta, tol=1e-10, history=[])
    return problem, eq0, system, u


@pytest.mark.parametrize("order", [1, 2, 3])
def test_jacobian_equals_the_complex_step_of_the_whole_residual(cell, order):
    problem, eq0, _, _ = cell
    system = BendingSystem(problem, order, 12, bs.grading_for(problem.kappa, 2.3), problem.kappa)
    u = bs.layer_start(system, eq0)                    # not a solution: every term is active
    jac = system.jacobian(u).toarray()
    for c in range(system.size):                       # every column, the scalars included
        e = np.zeros(system.size)
        e[c] = 1.0
        column = system._residual(u + 1e-30j * e)[0].imag / 1e-30     # the residual as a whole
        assert np.max(np.abs(jac[:, c] - column)) <= 1e-12 * max(1.0, np.max(np.abs(column))), c


def test_richardson_scalars_are_those_of_the_built_equilibrium(cell):
    _, _, system, u = cell
    assert bs.solution_scalars(system, u) == pytest.approx(bs.scalars(bs.build(system, u, {})), rel=1e-14, abs=1e-14)


def neighbour_release_rate(system, u, step=bs.CONTACT_STEP):
    """G by the definition: the four neighbouring equilibria (rc (1 + j step), j = -2..2, same mesh)
    solved by Newton to 1e-12, the five-point difference of their energies."""
    prob = system.problem
    h = prob.contact_radius * step
    energy = {}
    for j in (-2, -1, 1, 2):
        moved = replace(prob, contact_radius=prob.contact_radius + j * h)
        other = BendingSystem(moved, system.order, system.elements, system.beta, system.kappa)
        start = u.copy()
        start[-2] += moved.rim_area - prob.rim_area
        un, _, _ = newton(other, start, tol=1e-12)
        energy[j] = bs.energies(other, un)[0]
    de = (8.0 * (energy[1] - energy[-1]) - (energy[2] - energy[-2])) / (12.0 * h)
    return de / (2 * np.pi * prob.sphere_radius * np.tan(prob.contact_half_angle))


def test_release_rate_along_the_tangent_equals_the_neighbour_solves(cell):
    _, _, system, u = cell
    g = bs.release_rate(system, u, tol=1e-10)
    assert g == pytest.approx(neighbour_release_rate(system, u), rel=1e-8)      # observed ~1e-11


def test_chord_steps_reach_the_same_solution_with_fewer_jacobians(cell):
    problem, eq0, system, u_ref = cell
    counts = {}
    solutions = {}
    for reuse in (False, True):
        s = BendingSystem(problem, 2, 64, system.beta, problem.kappa)
        calls = []
        jacobian = s.jacobian
        s.jacobian = lambda x, jacobian=jacobian: calls.append(1) or jacobian(x)
        u, norms, _ = newton(s, bs.layer_start(s, eq0), tol=1e-10, reuse=reuse)
        assert norms[-1] < 1e-10
        counts[reuse], solutions[reuse] = len(calls), u
    assert counts[True] < counts[False]                 # observed 2 against 4
    # both within the algebraic error of tol = 1e-10 of each other (Q is kappa_bar-scaled: 1e-7 abs)
    assert np.max(np.abs(solutions[True] - solutions[False])) < 1e-7
    assert solutions[True][-1] == pytest.approx(solutions[False][-1], rel=1e-10)


@pytest.mark.parametrize("order", [1, 2, 3, 4])
def test_band_factorisation_solves_as_superlu(cell, order):
    import scipy.sparse.linalg as spla

    problem, eq0, _, _ = cell
    system = BendingSystem(problem, order, 24, bs.grading_for(problem.kappa, 2.3), problem.kappa)
    jac = system.jacobian(bs.layer_start(system, eq0))
    rhs = np.random.default_rng(order).standard_normal(system.size)
    lu = system.factorize(jac)
    assert lu.splu is None                                    # the band path, not the fallback
    x = lu.solve(rhs)
    reference = spla.splu(jac).solve(rhs)
    assert np.max(np.abs(x - reference)) <= 1e-10 * np.max(np.abs(reference))   # observed ~1e-14
    assert np.max(np.abs(jac @ x - rhs)) <= 1e-11 * np.max(np.abs(rhs))


def test_band_factorisation_falls_back_to_superlu(cell, monkeypatch):
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    from femcapsule.fe import bending_linear

    problem, eq0, _, _ = cell
    system = BendingSystem(problem, 2, 16, bs.grading_for(problem.kappa, 2.3), problem.kappa)
    jac = system.jacobian(bs.layer_start(system, eq0))
    rhs = np.random.default_rng(7).standard_normal(system.size)
    reference = spla.splu(jac).solve(rhs)
    # another sparsity pattern (the structural zeros dropped): not the cached layout's
    other = system.factorize(sp.csc_matrix(jac.toarray()))
    assert other.splu is not None
    assert np.max(np.abs(other.solve(rhs) - reference)) <= 1e-10 * np.max(np.abs(reference))
    # a band solve failing its residual check
    monkeypatch.setattr(bending_linear, "CHECK", -1.0)
    lu = system.factorize(jac)
    assert lu.splu is None
    assert np.max(np.abs(lu.solve(rhs) - reference)) <= 1e-12 * np.max(np.abs(reference))
    assert lu.splu is not None


def test_performance_page_quotes_the_bending_benchmark():
    """docs/performance.md's bending paragraph quotes benchmarks/bending.md (bench_all.py section h)."""
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    results = (root / "benchmarks" / "bending.md").read_text(encoding="utf-8")
    page = (root / "docs" / "performance.md").read_text(encoding="utf-8")
    paragraph = page[page.index("Bending ([benchmarks/bending.md]"):].split("\n\n")[0]
    numbers = re.findall(r"\d+\.\d+ ms|\d\.\de-\d\d", paragraph)
    assert len(numbers) >= 6
    for number in numbers:
        assert number in results, number
    load = re.search(r"load average\s+(\d+\.\d)", paragraph).group(1)
    assert f"load average {load}" in results
