"""The finite-element solver femcapsule.fe: convergence, equilibrium checks, Newton, variants.

References: the analytic fluid solution (femcapsule.cmc, exact to ~1e-13) for mu = 0; a much finer
P2 mesh for mu > 0; finite differences for the Jacobian; scikit-fem's own assembly of the forms.
"""

import importlib.util
import math
from pathlib import Path
from dataclasses import replace

import numpy as np
import pytest
from skfem import CellBasis, asm

from femcapsule import cmc, families, fe, shooting
from femcapsule.fe import assembly, forms, numba_policy
from femcapsule.errors import InfeasibleGeometry, NotConverged
from femcapsule.geometry import Problem
from femcapsule.result import CAP, CYLINDER, FREE

# the default red cell of the brief (mu = 2 mu_dim / (Pp Rp) = 0.48)
RED_CELL = Problem(area=135 / 6.25, volume=130 / 15.625, contact_radius=0.6, sphere_radius=1.2,
                   mu=2 * 6e-3 / (10 * 2.5 * 1e-3), pipette_radius_um=2.5, suction_Pa=10)
FLUID = replace(RED_CELL, mu=0.0)
# numba is a core dependency, so CI always runs the compiled-assembly tests; they skip only where
# the compiled path is off (FEMCAPSULE_NUMBA=0, or a platform without numba), and the numpy
# assembly -- then the one in use -- is still tested by everything else here
NEEDS_NUMBA = pytest.mark.skipif(not numba_policy.compiled_available(),
                                 reason="compiled assembly off (numba missing or FEMCAPSULE_NUMBA=0)")
# observed orders of the scalars must lie in these bands around cG(k)'s 2k
# (P3, P4 measured first on the meshes below: fluid 5.8-6.0 and 7.1-7.9, shear 5.7-6.0 and 6.6-7.4:
# P4 approaches 8 from below before the round-off floor ~1e-12 of the scalars ends the sequence)
ORDER_BANDS = {1: (1.85, 2.2), 2: (3.7, 4.3), 3: (5.5, 6.5), 4: (6.5, 8.5)}
# errors at or below this are the round-off floor (cancellation in the 1/h-scaled rows), not
# discretisation: a rate is only measured where the finer error is above it
ERROR_FLOOR = 3e-12


def scalars(e):
    """P_c, L, theta_c, rim tension."""
    return np.array([e.internal_pressure_ratio, e.length, e.contact_angle, e.rim_tension])


def observed_orders(errors):
    """log2 of successive error ratios; NaN where the finer error is at the round-off floor."""
    errors = np.asarray(errors)
    return np.where(errors[1:] > ERROR_FLOOR, np.log2(errors[:-1] / errors[1:]), np.nan)


def in_band(rates, order, at_least=2):
    """Every measured rate (NaN: at the floor) within ORDER_BANDS, and at least ``at_least`` measured per row."""
    lo, hi = ORDER_BANDS[order]
    rates = np.atleast_2d(rates)
    measured = np.isfinite(rates)
    return bool(np.all(measured.sum(axis=1) >= at_least) and np.all((rates[measured] >= lo) & (rates[measured] <= hi)))


# ---------------------------------------------------------------------------------------------
# convergence
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("order,elements", [(1, (32, 64, 128)), (2, (16, 32, 64, 128, 256)), (3, (8, 16, 32)),
                                            (4, (4, 8, 16))])
def test_fluid_limit_converges_to_cmc(order, elements):
    """mu = 0 through the FE path -> cmc's exact P_c, L, theta_c, rim tension at rate 2k.

    Bands: ORDER_BANDS (theory 2k, superconvergence of cG(k) at the vertices: 2, 4, 6, 8).
    Finest P2 mesh (256 elements per region): relative error <= 1e-9 on all four (observed ~8e-11);
    P3 at 32 elements <= 1e-9 (observed 5.7e-11), P4 at 16 <= 1e-10 (observed 6.9e-12; L and theta_c are
    at the floor there, 2e-13 and 1.9e-12, so their last rates are not measured).
    """
    exact = scalars(cmc.solve(FLUID)[0])
    errors = [np.abs(scalars(fe.solve(FLUID, order=order, elements=n, accuracy=None)[0]) - exact) / np.abs(exact)
              for n in elements]
    rates = observed_orders(errors)
    assert in_band(rates[-1], order), rates
    assert np.max(errors[-1]) <= {1: 1e-4, 2: 1e-9, 3: 1e-9, 4: 1e-10}[order], errors[-1]


@pytest.fixture(scope="module")
def red_cell_reference():
    """P2 with 1024 elements per region: error ~1e-13, far below the meshes it judges."""
    return fe.solve(RED_CELL, order=2, elements=1024, accuracy=None)[0]


@pytest.fixture(scope="module")
def red_cell_shooting():
    """The independent shooting solver at tol 1e-12 (agrees with P2/1024 to 8e-13)."""
    return shooting.solve(RED_CELL, tol=1e-12)[0]


@pytest.mark.parametrize("order,elements", [(1, (32, 64, 128)), (2, (16, 32, 64)), (3, (8, 16, 32)), (4, (4, 8, 16))])
def test_shear_convergence_orders(order, elements, red_cell_reference, red_cell_shooting):
    """mu = 0.48: observed orders of P_c, L, theta_c, rim tension within ORDER_BANDS of 2k.

    P1, P2 against P2/1024 (error ~1e-13); P3, P4, whose finest meshes here reach 1e-10 and 2e-11,
    against the independent shooting solver (tol 1e-12), which the P2/1024 reference meets to 1e-12."""
    if order >= 3:
        assert np.max(np.abs(scalars(red_cell_reference) - scalars(red_cell_shooting))
                      / np.abs(scalars(red_cell_shooting))) <= 1e-11
    best = scalars(red_cell_shooting if order >= 3 else red_cell_reference)
    errors = [np.abs(scalars(fe.solve(RED_CELL, order=order, elements=n, accuracy=None)[0]) - best) / np.abs(best)
              for n in elements]
    rates = observed_orders(errors)
    assert in_band(rates, order), rates
    # and shear matters: the FE answer is far from the fluid one compared with its error
    assert abs(red_cell_reference.internal_pressure_ratio - cmc.solve(FLUID)[0].internal_pressure_ratio) > 0.1


# ---------------------------------------------------------------------------------------------
# equilibrium checks on the computed shape
# ---------------------------------------------------------------------------------------------
def check_equilibrium(e, order, tol=1e-10):
    """Axial force balance, constraints, tangency and the shear law, to solver tolerance.

    The first integrals hold exactly at the element vertices (every `order`-th node of a region's
    profile) by construction of the weak axial balance; elsewhere they hold to discretisation
    accuracy. Volume is recomputed with a much higher quadrature (skfem Functional).
    """
    p = e.problem
    prof = e.profile
    pc = e.internal_pressure_ratio
    cap, cyl, free = prof.select(CAP), prof.select(CYLINDER), prof.select(FREE)
    # axial force balance (first integrals) at the vertices
    if e.info["cap_model"] == "free":
        v = slice(None, None, order)
        assert np.max(np.abs(cap.tau_m[v] * np.sin(cap.theta[v]) - (pc + 1.0) * cap.r[v])) <= tol
    v = slice(None, None, order)
    assert np.max(np.abs(free.r[v] * free.tau_m[v] * np.sin(free.theta[v]) - pc * free.r[v] ** 2 - 1.0)) <= tol
    # cylinder: uniform meridional tension P_c + 1, on the wall
    assert cyl.a.size >= 2
    assert np.allclose(cyl.tau_m, pc + 1.0, rtol=0, atol=tol)
    assert np.allclose(cyl.r, 1.0) and np.allclose(cyl.theta, 0.5 * math.pi)
    # tangency where the membrane meets and leaves the wall; the rim on the contact circle
    assert abs(cap.r[-1] - 1.0) <= tol and abs(cap.theta[-1] - 0.5 * math.pi) <= tol
    assert abs(free.r[0] - 1.0) <= tol and abs(free.theta[0] - 0.5 * math.pi) <= tol
    assert abs(free.r[-1] - p.contact_radius) <= tol
    assert abs(free.tau_m[0] - (pc + 1.0)) <= tol  # tension continuous with the cylinder
    # pole: on the axis, isotropic
    assert abs(cap.r[0]) <= tol and abs(cap.theta[0]) <= tol and cap.a[0] == 0.0
    assert abs(cap.tau_m[0] - cap.tau_phi[0]) <= tol
    # area: the material coordinate partitions A exactly, continuous across the regions
    assert abs(e.cap_area + 2 * math.pi * e.cylinder_length + e.free_area + p.contact_area - p.area) <= 1e-12 * p.area
    assert abs(cap.a[-1] - e.cap_area) <= 1e-12 and abs(free.a[0] - e.wall_exit) <= 1e-12
    assert abs(free.a[-1] - p.rim_area) <= 1e-12 and np.all(np.diff(prof.a) >= 0)
    # height continuity and bookkeeping
    assert abs(free.z[0] - (e.cap_length + e.cylinder_length)) <= 1e-12
    assert abs(free.z[-1] - free.z[0] - e.free_length) <= 1e-12
    # volume constraint (not for the pressure-less variant, where the volume is free)
    if not p.pressureless:
        assert abs(e.total_volume - p.volume) <= tol * p.volume
    else:
        assert pc == 0.0
    # the volume integrals are quadrature-converged: recompute them with 12th-order Gauss
    disc = fe.discretization(order, e.info["elements"])
    fine = CellBasis(disc.mesh, disc.trial.elem, intorder=12)
    regions = [("free", free, e.wall_exit, p.rim_area, e.free_volume)]
    if e.info["cap_model"] == "free":
        regions.append(("cap", cap, 0.0, e.cap_area, e.cap_volume))
    for kind, part, a0, a1, volume in regions:
        nodal = {}
        for name in ("r", "theta", "tau_m"):
            values = np.empty(disc.ndof)
            values[disc.node_order] = getattr(part, name)
            nodal[name] = fine.interpolate(values)
        if kind == "free" and e.info.get("free_map") is not None:
            kind = e.info["free_map"]  # the graded map of the free region
        *_, vol_form = fe.skfem_forms(kind, a0, a1, 0.0, p.mu, p.reference)
        assert abs(asm(vol_form, fine, r=nodal["r"], theta=nodal["theta"], tau=nodal["tau_m"]) - volume) <= 1e-12
    # kinematics of the law at every node: lambda_m lambda_phi = 1, lambda_phi = r / r0, shear law
    assert np.allclose(prof.lambda_m * prof.lambda_phi, 1.0, rtol=1e-14)
    off_pole = prof.a > 0
    r0 = p.reference.radius(prof.a[off_pole])
    assert np.allclose(prof.lambda_phi[off_pole], prof.r[off_pole] / r0, rtol=1e-11)
    assert np.allclose(prof.tau_m - prof.tau_phi, p.mu * (prof.lambda_m**2 - prof.lambda_phi**2), rtol=0, atol=1e-12)


@pytest.mark.parametrize("order", [1, 2, 3, 4])
def test_red_cell_satisfies_equilibrium_checks(order):
    e = fe.solve(RED_CELL, order=order, elements=32, accuracy=None)[0]
    check_equilibrium(e, order)
    assert e.method == "fe" and e.warnings == []
    info = e.info
    assert info["order"] == order and info["elements"] == 32 and info["cap_model"] == "free"
    assert info["dofs"] == 2 * 3 * (order * 32 + 1) + 3
    assert info["residual"] <= 1e-11 and info["iterations"] >= 1 and isinstance(info["history"], list)
    assert {"stage", "iteration", "residual", "step"} <= set(info["history"][0])


def test_biconcave_reference_solves_and_checks():
    """Evans-Fung reference: solves, passes every check, and differs from the sphere reference."""
    p = replace(RED_CELL, reference_kind="biconcave", reference=None)
    e = fe.solve(p, order=2, elements=32)[0]
    check_equilibrium(e, 2)
    sphere = fe.solve(RED_CELL, order=2, elements=32)[0]
    assert abs(e.rim_tension - sphere.rim_tension) > 1e-3


def test_pressureless_variant_solves_and_checks():
    """P_c = 0 with the volume free (needs enough shear: mu = 2 here, P_bar = 1)."""
    p = replace(RED_CELL, mu=2.0, pressureless=True)
    e = fe.solve(p, order=2, elements=32)[0]
    check_equilibrium(e, 2)
    # independent of the scene's volume (it is not a constraint)
    other = fe.solve(replace(p, volume=0.9 * p.volume), order=2, elements=32)[0]
    assert abs(other.rim_tension - e.rim_tension) <= 1e-9
    assert abs(other.total_volume - e.total_volume) <= 1e-9


def test_infeasible_geometry_is_reported():
    """Lcyl < 0 (cannot seal) and P_c <= -1 on a converged state raise InfeasibleGeometry; the
    pressure-less variant without shear is refused; no fluid start at all is cmc's message."""
    disc = fe.discretization(2, 4)
    state = fe.state_from_equilibrium(cmc.solve(FLUID)[0], disc, RED_CELL)
    fe.check_feasible(RED_CELL, state)  # the red cell seals: no error
    unsealed = state.copy()
    unsealed.a_t = unsealed.a_cap - 0.1
    with pytest.raises(InfeasibleGeometry, match="cannot seal"):
        fe.check_feasible(RED_CELL, unsealed)
    slack = state.copy()
    slack.pc = -1.0 + 0.5 * families.TENSION_FLOOR
    with pytest.raises(InfeasibleGeometry, match="tension in the pipette vanishes"):
        fe.check_feasible(RED_CELL, slack)
    with pytest.raises(InfeasibleGeometry, match="mu > 0"):
        fe.solve(replace(FLUID, pressureless=True))
    with pytest.raises(InfeasibleGeometry, match="cannot seal"):
        fe.solve(replace(RED_CELL, volume=110 / 15.625, contact_radius=0.3), order=2, elements=8)


# ---------------------------------------------------------------------------------------------
# cap models
# ---------------------------------------------------------------------------------------------
def test_hemisphere_cap_equals_free_cap_without_shear_and_differs_with_shear():
    """mu = 0: both cap models converge to cmc (agree to their discretisation error, < 1e-7 here).
    mu = 0.48: they differ by far more than the discretisation error (estimated from N vs 2N)."""
    exact = scalars(cmc.solve(FLUID)[0])
    free0 = scalars(fe.solve(FLUID, order=2, elements=64)[0])
    hemi0_eq = fe.solve(FLUID, order=2, elements=64, cap="hemisphere")[0]
    hemi0 = scalars(hemi0_eq)
    assert np.max(np.abs(free0 - exact) / exact) <= 1e-7
    assert np.max(np.abs(hemi0 - exact) / exact) <= 1e-7
    assert np.max(np.abs(hemi0 - free0) / exact) <= 1e-7
    assert hemi0_eq.info["cap_model"] == "hemisphere" and hemi0_eq.cap_area == 2 * math.pi
    check_equilibrium(hemi0_eq, 2)

    free = scalars(fe.solve(RED_CELL, order=2, elements=32)[0])
    free_fine = scalars(fe.solve(RED_CELL, order=2, elements=64)[0])
    hemi_eq = fe.solve(RED_CELL, order=2, elements=32, cap="hemisphere")[0]
    hemi = scalars(hemi_eq)
    discretisation = np.abs(free - free_fine)
    assert np.all(np.abs(hemi - free) > 100 * discretisation)
    assert abs(hemi[0] - free[0]) / free[0] > 1e-4
    cap = hemi_eq.profile.select(CAP)
    assert np.allclose(cap.r**2 + (1 - cap.z) ** 2, 1.0, atol=1e-14)  # the seed's hemisphere
    check_equilibrium(hemi_eq, 2)


# ---------------------------------------------------------------------------------------------
# Newton, Jacobian, forms
# ---------------------------------------------------------------------------------------------
def test_newton_converges_quadratically():
    """Newton at mu = 0.48 (the corrector of the coarse continuation from the fluid solution on
    half the mesh, then the requested mesh from its interpolated end): undamped steps with
    r_{k+1} / r_k^2 <= 5 once r_k < 0.5 (above the round-off floor 1e-13), within 8 iterations
    per stage, the requested mesh's Newton reaching 1e-11 without continuation."""
    e = fe.solve(RED_CELL, order=2, elements=32)[0]
    history = e.info["history"]
    stages = list(dict.fromkeys(h["stage"] for h in history))
    assert [s for s in stages if s.startswith("mu=")] == ["mu=0.48"]   # no continuation on the mesh itself
    checked = 0
    for stage in stages:
        hist = [h for h in history if h["stage"] == stage]
        res = [h["residual"] for h in hist]
        assert len(res) <= 9, (stage, res)
        for k in range(len(res) - 1):
            if res[k] < 0.5 and res[k + 1] > 1e-13:
                assert hist[k]["damping"] == 1.0
                assert res[k + 1] / res[k] ** 2 <= 5.0, (stage, res)
                checked += 1
    assert [h["residual"] for h in history if h["stage"] == "mu=0.48"][-1] <= 1e-11
    assert checked >= 3, history


@pytest.mark.parametrize("order,cap,variant", [(1, "free", {}), (2, "free", {}), (3, "free", {}), (4, "free", {}),
                                               (2, "hemisphere", {}), (3, "hemisphere", {}),
                                               (2, "free", {"pressureless": True, "reference_kind": "biconcave"})])
def test_jacobian_matches_finite_differences(order, cap, variant):
    """The assembled Jacobian [[A, B], [C, D]] equals central differences (step 1e-6) at a
    perturbed, non-equilibrium state, to 1e-6 relative (truncation ~1e-10, round-off ~1e-9)."""
    p = replace(RED_CELL, reference=None, **variant)
    disc = fe.discretization(order, 5)
    system = fe.System(p, disc, cap, p.mu, pc_fixed=0.0 if p.pressureless else None)
    state = fe.state_from_equilibrium(cmc.solve(replace(FLUID, reference=None))[0], disc, p)
    if cap == "hemisphere":
        state.a_cap = 2 * math.pi
    rng = np.random.default_rng(1)
    for name in state.fields:
        state.fields[name] += 0.02 * rng.standard_normal(state.fields[name].shape)
    ev = system.evaluate(state)
    jac = system.full_jacobian(ev)
    u, s = system.pack(state)
    x = np.concatenate([u, s])

    def residual(y):
        out = system.evaluate(system.unpack(y[:u.size], y[u.size:], state))
        return np.concatenate([out["field"], out["scalar"]])

    step = 1e-6
    fd = np.empty_like(jac)
    for i in range(x.size):
        dx = np.zeros_like(x)
        dx[i] = step
        fd[:, i] = (residual(x + dx) - residual(x - dx)) / (2 * step)
    assert np.max(np.abs(jac - fd)) <= 1e-6 * np.max(np.abs(jac))


@pytest.mark.parametrize("loops", ["numpy", "compiled"])
@pytest.mark.parametrize("order", [1, 2, 3, 4])
def test_vectorised_assembly_equals_skfem_forms(order, loops):
    """Rows (K), (N), the interior part of (F) and the volume, assembled by scikit-fem's asm from
    the LinearForm/Functional statement, equal the vectorised (numpy) and the compiled (numba)
    assembly to round-off (1e-12)."""
    if loops == "compiled" and not numba_policy.compiled_available():
        pytest.skip("compiled assembly off (numba missing or FEMCAPSULE_NUMBA=0): see NEEDS_NUMBA")
    disc = fe.discretization(order, 7)
    state = fe.state_from_equilibrium(cmc.solve(FLUID)[0], disc, RED_CELL)
    state.fields["free"][2] += 0.1 * np.sin(5 * disc.nodes)  # any non-equilibrium fields
    for kind, fields, a0, a1, p in (("cap", state.fields["cap"], 0.0, state.a_cap, 2 * (state.pc + 1)),
                                    ("free", state.fields["free"], state.a_t, RED_CELL.rim_area, 2 * state.pc)):
        terms = assembly.region_terms(disc, kind, fields, a0, a1, p, RED_CELL.mu, RED_CELL.reference, assembly=loops)
        kin, normal, axial_interior, volume = fe.skfem_forms(kind, a0, a1, p, RED_CELL.mu, RED_CELL.reference)
        w = {n: disc.trial.interpolate(f) for n, f in zip(("r", "theta", "tau"), fields)}
        assert np.max(np.abs(asm(kin, disc.test, **w) / disc.h - terms.res[0])) <= 1e-12
        assert np.max(np.abs(asm(normal, disc.test, **w) / disc.h - terms.res[1])) <= 1e-12
        # (F) = exact end terms + interior part
        f_nodes = fields[0] * fields[2] * np.sin(fields[1]) - 0.5 * p * fields[0] ** 2
        ends = (np.outer(disc.psi_ends[:, 1], f_nodes[disc.udofs[1]])
                - np.outer(disc.psi_ends[:, 0], f_nodes[disc.udofs[0]]))
        axial = asm(axial_interior, disc.test, **w)
        axial[disc.vdofs] += ends
        assert np.max(np.abs(axial / disc.h - terms.res[2])) <= 1e-12
        assert abs(asm(volume, disc.trial, **w) - terms.volume) <= 1e-12

def _perturbed_terms(order, kinds, variant, seed, negative_radius=False):
    """RegionTerms of both regions at a perturbed (non-equilibrium) state, for each assembly."""
    p = replace(RED_CELL, reference=None, **variant)
    disc = fe.discretization(order, 9)
    state = fe.state_from_equilibrium(cmc.solve(replace(FLUID, reference=None))[0], disc, p)
    rng = np.random.default_rng(seed)
    for name in state.fields:
        state.fields[name] += 0.02 * rng.standard_normal(state.fields[name].shape)
    if negative_radius:
        state.fields["free"][0, disc.udofs[2 if order == 2 else 1, 4]] = -0.3   # a failed iterate
    fields = np.array([state.fields["cap"], state.fields["free"]])
    reference = fe.fast_reference(p.reference)
    args = (disc, kinds, fields, (0.0, state.a_t), (state.a_cap, p.rim_area), (2 * (state.pc + 1), 2 * state.pc),
            p.mu, reference)
    return {loops: assembly.regions_terms(*args, assembly=loops) for loops in ("numpy", "compiled")}


@NEEDS_NUMBA
@pytest.mark.parametrize("order", [1, 2, 3, 4])
@pytest.mark.parametrize("variant,graded", [({}, False), ({}, True), ({"reference_kind": "biconcave"}, False),
                                            ({"mu": 7.5}, True)])
def test_compiled_assembly_equals_numpy(order, variant, graded):
    """The compiled element loops (femcapsule.fe.compiled) give every residual row, volume, local
    Jacobian block and parameter derivative of the vectorised numpy assembly, to round-off
    (1e-13 relative to each array's largest entry): P1 to P4, uniform and graded free-region maps,
    sphere and biconcave (Chebyshev proxy) references, weak and strong shear."""
    kinds = (fe.CAP_MAP, None)
    if graded:
        kinds = (fe.CAP_MAP, fe.graded_map_for(cmc.solve(FLUID)[0], threshold=1.0))
        assert isinstance(kinds[1], fe.GradedMap)
    terms = _perturbed_terms(order, kinds, variant, seed=3)
    checked = 0
    for ref, got in zip(terms["numpy"], terms["compiled"]):
        for name in ref.__dataclass_fields__:
            want, have = np.asarray(getattr(ref, name), dtype=float), np.asarray(getattr(got, name), dtype=float)
            assert want.shape == have.shape, name
            scale = max(np.max(np.abs(want)), 1e-300)
            assert np.all(np.isfinite(have)), name
            assert np.max(np.abs(have - want)) <= 1e-13 * scale, (name, np.max(np.abs(have - want)) / scale)
            checked += 1
    assert checked == 2 * len(assembly.RegionTerms.__dataclass_fields__)


@NEEDS_NUMBA
def test_compiled_assembly_flags_a_negative_radius_like_numpy():
    """A non-positive radius at a quadrature point (a failed Newton iterate) makes the (K) and (N)
    rows non-finite in both assemblies, at the same entries, and min_radius reports it."""
    terms = _perturbed_terms(2, (fe.CAP_MAP, None), {}, seed=4, negative_radius=True)
    ref, got = terms["numpy"][1], terms["compiled"][1]
    assert ref.min_radius < 0 and got.min_radius == pytest.approx(ref.min_radius, rel=1e-13)
    bad_ref, bad_got = ~np.isfinite(ref.res), ~np.isfinite(got.res)
    assert bad_ref.any() and np.array_equal(bad_ref, bad_got)
    ok = ~bad_ref
    assert np.max(np.abs(got.res[ok] - ref.res[ok])) <= 1e-13 * np.max(np.abs(ref.res[ok]))


def test_assembly_modes_from_the_environment():
    """FEMCAPSULE_NUMBA=0 selects the numpy assembly, =1 the compiled one from the first solve, and
    by default ("auto") a one-off solve runs numpy without importing numba (it would not pay for
    loading it: femcapsule.fe.numba_policy). The result's info says which assembly ran, and the
    solves agree to round-off (1e-12)."""
    import json
    import os
    import subprocess
    import sys

    code = ("import json, sys; from femcapsule import fe; from femcapsule.scene import Scene; "
            "e = fe.solve(Scene.default().problem(), elements=32)[0]; "
            "print(json.dumps([fe.numba_policy.mode(), e.info['assembly'], 'numba' in sys.modules, "
            "e.internal_pressure_ratio, e.length, e.rim_tension]))")
    runs = {}
    for flag in ("0", "1", None):
        env = {k: v for k, v in os.environ.items() if k != "FEMCAPSULE_NUMBA"}
        if flag is not None:
            env["FEMCAPSULE_NUMBA"] = flag
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
        runs[flag] = json.loads(out.stdout.strip().splitlines()[-1])
    assert runs["0"][:3] == ["numpy", "numpy", False]
    assert runs[None][:3] == ["auto", "numpy", False]
    compiled = importlib.util.find_spec("numba") is not None
    assert runs["1"][:3] == (["compiled", "compiled", True] if compiled else ["compiled", "numpy", False])
    for flag in ("1", None):
        assert np.allclose(runs["0"][3:], runs[flag][3:], rtol=1e-12, atol=0)


@NEEDS_NUMBA
def test_auto_assembly_switches_once_numba_pays_off(monkeypatch):
    """In "auto" mode solves run numpy until the estimated savings of the compiled loops exceed the
    cost of loading them (numba_policy.LOAD_SECONDS, lowered here), then compiled: each solve in one
    assembly, reported in its info, with the same equilibrium to round-off."""
    monkeypatch.setitem(numba_policy._state, "saving_us", 0.0)
    monkeypatch.setattr(numba_policy, "LOAD_SECONDS", 1e-4)
    with numba_policy.using("auto"):
        first = fe.solve(RED_CELL, order=2, elements=16)[0]
        assert first.info["assembly"] == "numpy" and numba_policy.estimated_saving() >= 1e-4
        second = fe.solve(RED_CELL, order=2, elements=16)[0]
    assert second.info["assembly"] == "compiled"
    assert np.allclose(scalars(first), scalars(second), rtol=1e-12, atol=0)
    with numba_policy.using("numpy"):
        assert fe.solve(RED_CELL, order=2, elements=16)[0].info["assembly"] == "numpy"


# ---------------------------------------------------------------------------------------------
# starts, several equilibria, errors
# ---------------------------------------------------------------------------------------------
def test_initial_guess_from_another_equilibrium():
    """Starting from a neighbouring mu's FE solution gives the same equilibrium as the fluid start."""
    near = fe.solve(replace(RED_CELL, mu=0.3), order=2, elements=32)[0]
    from_near = fe.solve(RED_CELL, order=2, elements=32, initial=near)[0]
    default = fe.solve(RED_CELL, order=2, elements=32)[0]
    assert np.allclose(scalars(from_near), scalars(default), rtol=1e-10, atol=0)


def test_several_fluid_equilibria_are_continued_each():
    """Two fluid equilibria (both past the first neck): mu = 0 returns both, ordered by free area,
    each close to its cmc counterpart; at mu = 0.2 one equilibrium is left, without duplicates
    (the narrow-neck start, on its graded map, reaches the same equilibrium as the other start;
    the two results differ by their discretisation errors and are merged)."""
    p0 = Problem(area=25.6, volume=9.743696506349002, contact_radius=0.5, sphere_radius=1.2)
    fluid = cmc.solve(p0)
    assert len(fluid) == 2
    found = fe.solve(p0, order=2, elements=128)
    assert len(found) == 2 and found[0].free_area < found[1].free_area
    for e, c in zip(found, fluid):  # the narrow neck (r = 0.19) is the hard part: ~3e-5 at 128
        assert abs(e.internal_pressure_ratio - c.internal_pressure_ratio) <= 1e-4 * c.internal_pressure_ratio
        assert e.info["branch"] == c.info["branch"]
    sheared = fe.solve(replace(p0, mu=0.2), order=2, elements=32)
    assert len(sheared) == 1
    check_equilibrium(sheared[0], 2)


def test_not_converged_carries_history():
    with pytest.raises(NotConverged) as info:
        fe.solve(RED_CELL, order=2, elements=16, max_iterations=1, tol=1e-15)
    assert len(info.value.history) >= 1 and all(np.isfinite(info.value.history))


def test_invalid_arguments():
    from femcapsule.fe.discretization import ORDERS
    from femcapsule.scene import SOLVER_KEYS

    assert SOLVER_KEYS["order"] == ORDERS       # a scene accepts exactly the orders the solver has
    with pytest.raises(ValueError):
        fe.solve(RED_CELL, order=5)
    with pytest.raises(ValueError):
        fe.solve(RED_CELL, order=0)
    with pytest.raises(ValueError):
        fe.solve(RED_CELL, cap="cone")
    with pytest.raises(ValueError):
        fe.solve(RED_CELL, elements=0)


def test_profile_layout():
    """Cap, cylinder (>= 2 points) and free region at the nodes, in order along a, with all fields."""
    e = fe.solve(RED_CELL, order=2, elements=8, accuracy=None)[0]
    prof = e.profile
    counts = [int(np.sum(prof.region == code)) for code in (CAP, CYLINDER, FREE)]
    assert counts[0] == 17 and counts[1] >= 2 and counts[2] == 17
    assert np.all(np.diff(prof.region) >= 0)
    assert np.all(np.diff(prof.z) >= -1e-15) and np.all(np.diff(prof.s) >= -1e-15)
    for name in ("tau_m", "tau_phi", "lambda_m", "lambda_phi"):
        assert np.all(np.isfinite(getattr(prof, name)))
    assert e.free_reach >= e.free_length - 1e-15
    assert abs(e.rim_angle - prof.theta[-1]) == 0.0 and abs(e.rim_tension - prof.tau_m[-1]) == 0.0


def test_family_that_loses_its_seal_is_reported_as_infeasible():
    """Seed Fig. 1 cell at Dc = 3 um: sealed as a fluid, but the cylinder shrinks as mu grows
    (checked along the way) and the FE solver says plainly that the capsule cannot seal."""
    import dataclasses

    from femcapsule import InfeasibleGeometry, Scene

    scene = Scene.from_toml(Path(__file__).parent.parent / "examples" / "fig1_cell.toml").replace(contact_diameter=3.0)
    problem = scene.problem()
    lengths = [fe.solve(dataclasses.replace(problem, mu=mu))[0].cylinder_length for mu in (0.0, 0.1, 0.2)]
    assert lengths[0] > lengths[1] > lengths[2] > 0
    with pytest.raises(InfeasibleGeometry, match="cannot seal"):
        fe.solve(problem)


def test_lost_seal_is_located_where_the_cylinder_length_crosses_zero():
    """Volume 0.1 % above the fluid minimum of the red cell: along the continuation in mu the
    cylinder length crosses zero before the target mu = 0.48; the FE solver stops there and names
    the crossing, which agrees with the independent shooting solver's (mu ~ 0.401, linear
    interpolation between its coarser path points) to 0.01."""
    from femcapsule import InfeasibleGeometry, shooting

    _, lo, hi = cmc.feasible_volume_ranges(FLUID)[0]
    problem = replace(RED_CELL, volume=lo + 0.001 * (hi - lo))
    with pytest.raises(InfeasibleGeometry, match="cannot seal") as info:
        fe.solve(problem)
    end = info.value.family_end.at
    with pytest.raises(InfeasibleGeometry, match="cannot seal") as reference:
        shooting.solve(problem)
    expected = reference.value.family_end.at
    assert end == pytest.approx(expected, abs=0.01)
    # independent of the verdict: just before the crossing the FE family is still sealed
    assert fe.solve(replace(problem, mu=end - 0.02))[0].cylinder_length > 0


def test_mu_derivative_matches_finite_differences():
    """d(residual)/d(mu) used by the tangent predictor of the coarse continuation equals the
    difference quotient (the residual is affine in mu, so exact up to round-off: 1e-9), and the
    scalar rows do not depend on mu."""
    disc = fe.discretization(2, 6)
    system = fe.System(RED_CELL, disc, "free", RED_CELL.mu)
    state = fe.state_from_equilibrium(cmc.solve(FLUID)[0], disc, RED_CELL)
    ev = system.evaluate(state)
    derivative = system.mu_derivative(ev)
    system.mu += 0.5
    shifted = system.evaluate(state)
    assert np.max(np.abs((shifted["field"] - ev["field"]) / 0.5 - derivative)) <= 1e-9 * np.max(np.abs(derivative))
    assert np.array_equal(shifted["scalar"], ev["scalar"])
    assert np.max(np.abs(derivative)) > 0.1   # the shear terms are there


def test_a_broken_numba_leaves_the_numpy_assembly(monkeypatch):
    """If importing the compiled loops fails (a broken numba installation), solves run numpy and
    the policy records why, instead of failing."""
    def broken(name, *args, **kwargs):
        raise ImportError(f"simulated: cannot import {name}")

    monkeypatch.setitem(numba_policy._state, "loaded", None)
    monkeypatch.setitem(numba_policy._state, "available", True)
    monkeypatch.setattr(numba_policy, "_import", broken)
    monkeypatch.delenv("FEMCAPSULE_NUMBA", raising=False)
    with numba_policy.using("compiled"):
        assert numba_policy.choose() == "numpy"
        assert fe.solve(RED_CELL, order=2, elements=8, accuracy=None)[0].info["assembly"] == "numpy"
    assert "simulated" in numba_policy._state["failure"]


def test_pointwise_forms_match_an_independent_statement():
    """femcapsule.fe.forms (the one copy of the integrands, which the assemblies and the skfem forms
    all call) against the equations written out here from the stretches (membrane's readable law
    in lambda_phi, not its x = lambda_phi^2 form), at random points, to 1e-13; its derivatives
    against central differences of itself (1e-7)."""
    from femcapsule.membrane import shear_difference

    rng = np.random.default_rng(7)
    n = 50
    r, theta, tau = rng.uniform(0.2, 2.0, n), rng.uniform(-0.5, 3.0, n), rng.uniform(-1.0, 3.0, n)
    r_xi, theta_xi, a_xi = rng.normal(size=n), rng.normal(size=n), rng.uniform(0.5, 20.0, n)
    r0sq, dr0sq, mu, p = rng.uniform(0.1, 3.0, n), rng.normal(size=n), 0.7, 1.3
    kin, normal, axial, volume = forms.weak_form(r, theta, tau, r_xi, theta_xi, a_xi, r0sq, mu, p)
    ds_dxi = a_xi / (2 * math.pi * r)                       # ds = da / (2 pi r)
    tau_phi = tau - shear_difference(r / np.sqrt(r0sq), mu)  # tau_m - mu (lambda_m^2 - lambda_phi^2)
    want = (r_xi - ds_dxi * np.cos(theta),
            tau * theta_xi + ds_dxi * (tau_phi * np.sin(theta) / r - p),
            r * tau * np.sin(theta) - p * r**2 / 2,
            r * np.sin(theta) * a_xi / 2)
    for got, expected in zip((kin, normal, axial, volume), want):
        assert np.max(np.abs(got - expected) / (1 + np.abs(expected))) <= 1e-13

    names = ("k_r k_theta k_r_xi k_a_xi n_r n_theta n_tau n_theta_xi n_a n_a_xi n_p n_mu "
             "f_r f_theta f_tau f_p v_r v_theta v_a_xi").split()
    derivatives = dict(zip(names, forms.weak_form_derivatives(r, theta, tau, r_xi, theta_xi, a_xi, r0sq, dr0sq, mu,
                                                              p)))
    base = dict(r=r, theta=theta, tau=tau, r_xi=r_xi, theta_xi=theta_xi, a_xi=a_xi, r0sq=r0sq, mu=mu, p=p)
    h = 1e-6
    for variable in ("r", "theta", "tau", "r_xi", "theta_xi", "a_xi", "a", "mu", "p"):
        up, down = dict(base), dict(base)
        if variable == "a":     # a enters through r0(a)^2 only
            up["r0sq"], down["r0sq"] = r0sq + h * dr0sq, r0sq - h * dr0sq
        else:
            up[variable], down[variable] = base[variable] + h, base[variable] - h
        fd = [(u - d) / (2 * h) for u, d in zip(forms.weak_form(**up), forms.weak_form(**down))]
        for row, prefix in enumerate("knfv"):
            exact = derivatives.get(f"{prefix}_{variable}", 0.0)
            assert np.max(np.abs(fd[row] - exact) / (1 + np.abs(exact))) <= 1e-7, (prefix, variable)


def test_bordered_solve_with_extra_border_equals_the_dense_solve():
    """bordered_solve with an extra unknown and equation (a Border, as pseudo-arclength continuation
    adds: dR/dmu as the column, a random row) equals numpy's dense solve of the enlarged system to
    1e-10 relative; without the border it is the Newton step of the dense Jacobian."""
    from femcapsule.fe.bordered import Border

    disc = fe.discretization(2, 6)
    system = fe.System(RED_CELL, disc, "free", RED_CELL.mu)
    state = fe.state_from_equilibrium(cmc.solve(FLUID)[0], disc, RED_CELL)
    ev = system.evaluate(state)
    jac = system.full_jacobian(ev)
    rhs = np.concatenate([ev["field"], ev["scalar"]])
    du, ds = fe.bordered_solve(ev)
    assert np.allclose(np.concatenate([du, ds]), np.linalg.solve(jac, rhs), rtol=1e-10, atol=1e-12)

    field_col, scalar_col = system.parameter_derivative(ev, "mu")
    rng = np.random.default_rng(2)
    row = rng.normal(size=system.size + 1)
    border = Border(field_columns=field_col[:, None], scalar_columns=scalar_col[:, None],
                    field_rows=row[None, :system.field_size], scalar_rows=row[None, system.field_size:-1],
                    corner=row[None, -1:])
    big = np.block([[jac, np.concatenate([field_col, scalar_col])[:, None]], [row[None, :]]])
    big_rhs = np.concatenate([rhs, [0.3]])
    du, ds = fe.bordered_solve(ev, ev["field"], np.concatenate([ev["scalar"], [0.3]]), border=border)
    want = np.linalg.solve(big, big_rhs)
    assert np.max(np.abs(np.concatenate([du, ds]) - want)) <= 1e-10 * np.max(np.abs(want))


def test_volume_derivative_matches_finite_differences():
    """d(residual)/d(volume target): exactly -1 on the volume row, nothing else."""
    disc = fe.discretization(2, 4)
    system = fe.System(RED_CELL, disc, "free", RED_CELL.mu)
    state = fe.state_from_equilibrium(cmc.solve(FLUID)[0], disc, RED_CELL)
    ev = system.evaluate(state)
    field, scalar = system.parameter_derivative(ev, "volume")
    system.volume_target += 0.25
    shifted = system.evaluate(state)
    assert np.array_equal(shifted["field"], ev["field"]) and not field.any()
    assert np.allclose((shifted["scalar"] - ev["scalar"]) / 0.25, scalar, rtol=0, atol=1e-12)
    assert scalar[-1] == -1.0
    with pytest.raises(ValueError, match="parameter must be one of"):
        system.parameter_derivative(ev, "suction")


def test_lagrange_element_is_nodal_and_spans_scikit_fems_spaces():
    """ElementLineLagrange(p) (the P3/P4 trial space): nodal (phi_i(t_j) = delta_ij to 1e-13), a
    partition of unity, derivatives equal to central differences (1e-8); for p = 1, 2 it is
    scikit-fem's ElementLineP1/P2 basis (1e-13), for p = 3, 4 it spans scikit-fem's hierarchical
    ElementLinePp(p): every Legendre-based function equals its interpolant at the nodes, values and
    derivatives (1e-12). The nodes of N elements are nodes of 2N (coarsening is an exact injection)."""
    from skfem import ElementLineP1, ElementLineP2, ElementLinePp

    from femcapsule.fe.discretization import ElementLineLagrange
    from femcapsule.fe.starts import transfer_plan

    x = np.random.default_rng(5).uniform(0.0, 1.0, 40)[None, :]
    for p in (1, 2, 3, 4):
        el = ElementLineLagrange(p)
        t = el.doflocs[:, 0]
        nodal = np.array([el.lbasis(t[None, :], i)[0] for i in range(p + 1)])
        assert np.max(np.abs(nodal - np.eye(p + 1))) <= 1e-13
        phi = np.array([el.lbasis(x, i)[0] for i in range(p + 1)])
        dphi = np.array([el.lbasis(x, i)[1][0] for i in range(p + 1)])
        assert np.max(np.abs(phi.sum(axis=0) - 1.0)) <= 1e-13 and np.max(np.abs(dphi.sum(axis=0))) <= 1e-11
        step = 1e-6
        fd = np.array([(el.lbasis(x + step, i)[0] - el.lbasis(x - step, i)[0]) / (2 * step) for i in range(p + 1)])
        assert np.max(np.abs(fd - dphi)) <= 1e-8
        if p <= 2:
            ref = (ElementLineP1, ElementLineP2)[p - 1]()
            assert np.allclose(ref.doflocs[:, 0], t, rtol=0, atol=1e-15)
            assert np.max(np.abs(np.array([ref.lbasis(x, i)[0] for i in range(p + 1)]) - phi)) <= 1e-13
        else:
            legendre = ElementLinePp(p)
            at_nodes = np.array([legendre.lbasis(t[None, :], i)[0] for i in range(p + 1)])     # (function, node)
            for i in range(p + 1):
                value, grad = legendre.lbasis(x, i)
                assert np.max(np.abs(at_nodes[i] @ phi - value)) <= 1e-12
                assert np.max(np.abs(at_nodes[i] @ dphi - grad[0])) <= 1e-11
        if p >= 2:
            assert transfer_plan(p, 8, p, 4)[0] == "inject"
    with pytest.raises(ValueError):
        ElementLineLagrange(0)


def test_p3_reaches_1e8_with_fewer_unknowns_than_p2(red_cell_shooting):
    """The default red cell at accuracy 1e-8 from 16 elements: P3 stops at 16 elements (297 unknowns;
    true error against shooting 7.2e-9, estimate 6.3e-9), P2 refines to 128 (1545 unknowns,
    3.1e-9): both meet 1e-8 and P3 needs fewer than a third of P2's unknowns (docs/accuracy.md)."""
    best = scalars(red_cell_shooting)
    found = {}
    for order in (2, 3):
        e = fe.solve(RED_CELL, order=order, elements=16, accuracy=1e-8)[0]
        assert np.max(np.abs(scalars(e) - best) / np.abs(best)) <= 1e-8, order
        assert e.info["error_estimate"] <= 1e-8 and e.info["warnings"] == []
        found[order] = e.info["dofs"]
    assert found[3] == 2 * 3 * (3 * 16 + 1) + 3 and 3 * found[3] < found[2], found
