"""What a new user meets (issue 14): exit codes and help texts, the pip command of a missing extra,
plain numbers in SI units, the Python objects (short reprs, notebook tables, DataFrames, units),
messages with physical values first, a clean stderr, progress on long commands, the benchmarks'
command lines and the figures' layout.

Numbers are checked against an independent route where there is one: ``quantity()`` against
the JSON keys and the dimensionless attributes converted by hand, the tangent-line extension of
the reference map against its own derivative and a finite difference.
"""

from __future__ import annotations

import dataclasses
import importlib
import io
import json
import math
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

import femcapsule
from femcapsule import Scene, SceneError, cli, commands, solve
from femcapsule.errors import MeshRefinementWarning, MissingDependency

from .conftest import FLUID_RED_CELL, RED_CELL_TOML

ROOT = Path(__file__).resolve().parent.parent


def run(argv, capsys):
    """``femcapsule ARGV`` in this process: (exit status, stdout, stderr)."""
    status = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return status, out, err


def one_error_line(err: str) -> str:
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


@pytest.fixture(scope="module")
def fluid_result():
    return solve(FLUID_RED_CELL)


@pytest.fixture(scope="module")
def fe_result():
    return solve(Scene.default())


# ---- 1. stability: a completed study exits 0 and says what it found ---------------------------------
LONG_MESSAGE = ("no equilibrium: the tension in the pipette vanishes (Pc/Pp -> -1) at shear modulus ~ 0.0391 "
                "mN/m (mu = 3.128) (followed to shear modulus = 0.03857 mN/m (mu = 3.086), where Pc/Pp = -0.9) "
                "before the target shear modulus = 1 mN/m (mu = 80): the family ends there")
ROWS = [
    {"case": "P_bar=4", "description": "", "method": "fe", "status": "ok", "iterations": 4, "residual": 1e-13,
     "seconds": 0.5, "message": "", "check": 5.1e-8, "check_against": "shooting", "verified": "1 of 1",
     "warnings": ""},
    {"case": "Dc=0.05Rp", "description": "", "method": "shooting", "status": "ok", "iterations": 13,
     "residual": 2.9e-11, "seconds": 11.2, "message": "", "check": 3.0, "check_against": "fe", "verified": "1 of 2",
     "warnings": ""},
    {"case": "mu=1", "description": "", "method": "fe", "status": "infeasible", "seconds": 1.0,
     "message": LONG_MESSAGE},
    {"case": "thin neck", "description": "", "method": "bvp", "status": "not_converged", "seconds": 4.3,
     "message": "bvp: no convergence even at mu = 0 (The maximum number of mesh nodes is exceeded.)"},
]


def test_stability_summary_is_whole_sentences():
    from femcapsule.studies import stability_summary

    text = stability_summary(ROWS)
    assert text == ("4 runs (4 cases): 2 converged, 1 of them verified against an independent method to 1e-05; "
                    "not verified: Dc=0.05Rp by shooting (differs from fe by 3; 1 of 2 equilibria matched). "
                    "1 ended in InfeasibleGeometry (no equilibrium; the message says why), 1 in NotConverged. "
                    "No run hung or ended in an unexplained error.")
    hung = stability_summary(ROWS[:1] + [dict(ROWS[2], status="time_limit")])
    assert hung.endswith("Outside the contract: 1 stopped at the time limit.")


def test_stability_table_keeps_the_whole_message():
    from femcapsule.studies import stability_table

    line = stability_table(ROWS).splitlines()[4]
    assert line.endswith(f"| {LONG_MESSAGE} |")  # not cut at 160 characters, nor mid-word


def test_stability_command_exits_0_and_says_what_it_found(monkeypatch, tmp_path, capsys):
    from femcapsule import studies

    monkeypatch.setattr(studies, "stability", lambda *a, **k: [dict(r) for r in ROWS])
    status, out, err = run(["stability", "--quick", "--out", tmp_path / "s.md"], capsys)
    assert status == 0 and err == ""
    summary = " ".join(out.split("\n\n", 1)[1].split())
    assert summary.startswith("4 runs (4 cases): 2 converged") and "No run hung" in summary
    assert (tmp_path / "s.md").read_text().splitlines()[4].endswith(f"{LONG_MESSAGE} |")
    # --strict: 1 when a run is neither verified nor a named error (here the unverified one)
    assert run(["stability", "--quick", "--strict"], capsys)[0] == 1
    monkeypatch.setattr(studies, "stability", lambda *a, **k: [dict(r) for r in ROWS if r["case"] != "Dc=0.05Rp"])
    assert run(["stability", "--quick", "--strict"], capsys)[0] == 0


# ---- 6. help texts, defaults, exit status ------------------------------------------------------------
def subparsers():
    parser = cli.build_parser()
    action = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    return action.choices


@pytest.mark.parametrize("name", sorted(subparsers()))
def test_every_command_help_has_description_defaults_and_exit_status(name, capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main([name, "--help"])
    assert exit_.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    parser = subparsers()[name]
    assert parser.description and " ".join(parser.description.split())[:60] in text
    assert "exit status: 0" in text and "130 interrupted" in text
    for action in parser._actions:
        if action.option_strings and action.default not in (None, False, "==SUPPRESS=="):
            assert f"(default: {action.default})" in text, (name, action.option_strings)


def test_stability_help_shows_the_time_limit_default_and_strict(capsys):
    with pytest.raises(SystemExit):
        cli.main(["stability", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "seconds per run before it is stopped (default: 60.0)" in text
    assert "1 only with --strict" in text


def test_run_help_documents_every_output_key(capsys):
    from femcapsule.scene import OUTPUT_KEYS

    with pytest.raises(SystemExit):
        cli.main(["run", "--help"])
    text = capsys.readouterr().out
    for key in OUTPUT_KEYS:
        assert f"\n  {key} " in text, key


# ---- 6. value lists take units -------------------------------------------------------------------------
def test_value_lists_take_units():
    from femcapsule.cli import parse_values

    assert parse_values("3um,2um", "--contact-diameters", "um") == [3.0, 2.0]
    assert parse_values("3 um, 2500 nm,2", "--contact-diameters", "um") == pytest.approx([3.0, 2.5, 2.0], rel=1e-14)
    assert parse_values("4.5um:1um:8", "--contact-diameters", "um") == pytest.approx(list(np.linspace(4.5, 1.0, 8)),
                                                                                      rel=1e-14)
    assert parse_values("100dyn/cm^2,20 Pa", "--suctions", "Pa") == pytest.approx([10.0, 20.0], rel=1e-14)
    with pytest.raises(SceneError, match=r"^--suctions: value '3um' is not a number or a quantity in Pa"):
        parse_values("3um", "--suctions", "Pa")
    with pytest.raises(SceneError, match=r"did you mean 3e-06 m = 3 um"):
        parse_values("3e-6,2e-6", "--contact-diameters", "um")


def test_suction_sweep_accepts_units(capsys):
    status, out, err = run(["suction-sweep", "--suctions", "100dyn/cm^2,20Pa", "--variants", "fluid", "--json"],
                           capsys)
    assert status == 0 and err == ""
    steps = json.loads(out)["variants"]["fluid"]["steps"]
    assert [s["suction_Pa"] for s in steps] == pytest.approx([10.0, 20.0], rel=1e-14)


# ---- 2. a missing extra names its pip command ------------------------------------------------------------
def test_render_without_pyvista_names_the_extra_not_opengl(monkeypatch, tmp_path, capsys):
    from femcapsule import render

    monkeypatch.setitem(sys.modules, "pyvista", None)
    monkeypatch.setattr(render, "rendering_available", lambda: pytest.fail("the OpenGL probe must not run"))
    status, out, err = run(["render", "--png", tmp_path / "x.png"], capsys)
    line = one_error_line(err)
    assert status == 2 and out == ""
    assert line == ('error: 3D rendering (femcapsule render --png, [output] png) needs the optional package pyvista, '
                    'which is not installed: pip install "femcapsule[render]" (from a clone of the repository: '
                    'pip install ".[render]")')


def test_opengl_hint_only_when_pyvista_imports(monkeypatch, tmp_path, capsys):
    from femcapsule import render

    monkeypatch.setattr(render, "rendering_available", lambda: (False, "probe exited with status 1: no EGL"))
    status, _, err = run(["render", "--png", tmp_path / "x.png"], capsys)
    line = one_error_line(err)
    assert status == 2 and "pyvista is installed, but VTK cannot open an off-screen OpenGL context" in line
    assert "apt-get install libegl1" in line and "pip install" not in line


def test_export_and_run_without_meshio_before_solving(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "meshio", None)
    monkeypatch.setattr(commands, "_scene", lambda path: pytest.fail("must fail before reading and solving the scene"))
    status, _, err = run(["export", "--out", tmp_path / "c.vtu"], capsys)
    assert status == 2 and 'meshio, which is not installed: pip install "femcapsule[export]"' in one_error_line(err)
    monkeypatch.undo()
    monkeypatch.setitem(sys.modules, "meshio", None)
    path = tmp_path / "mesh.toml"
    path.write_text(RED_CELL_TOML + '[output]\nmesh = "cell.vtu"\n')
    monkeypatch.setattr(commands, "solve", lambda *a: pytest.fail("must fail before solving"), raising=False)
    status, _, err = run(["run", path, "--out", tmp_path / "res"], capsys)
    assert status == 2 and one_error_line(err).startswith("error: output.mesh (a VTK/XDMF mesh) needs the optional "
                                                          "package meshio, which is not installed: pip install")


def test_pandas_frames_or_the_pip_command(monkeypatch, fluid_result):
    eq = fluid_result.primary
    pandas = pytest.importorskip("pandas")
    frame = fluid_result.to_frame()
    assert list(frame.index) == list(range(len(fluid_result.solutions))) and frame.index.name == "solution"
    for key, value in eq.to_dict().items():
        if isinstance(value, float):
            assert frame.loc[0, key] == value, key
    profile = eq.profile_frame()
    table = eq.profile_table()
    assert list(profile.columns) == list(table) and len(profile) == len(table["r_um"])
    assert np.array_equal(profile["r_um"].to_numpy(), table["r_um"])
    assert isinstance(frame, pandas.DataFrame)
    monkeypatch.setitem(sys.modules, "pandas", None)
    with pytest.raises(MissingDependency, match=r'Result.to_frame\(\) needs the optional package pandas, which is not '
                                                r'installed: pip install "femcapsule\[pandas\]"'):
        fluid_result.to_frame()


# ---- 3. plain numbers in SI units --------------------------------------------------------------------------
def test_si_radius_in_a_scene_file_names_the_key(tmp_path, capsys):
    path = tmp_path / "si.toml"
    path.write_text(RED_CELL_TOML.replace('radius = "2.5 um"', "radius = 2.5e-6"))
    status, out, err = run(["solve", path], capsys)
    assert status == 2 and out == ""
    assert one_error_line(err) == ('error: pipette.radius = 2.5e-06 um is implausibly small: did you mean 2.5e-06 m = '
                                   '2.5 um? plain numbers are in um (or write the unit: "2.5 um")')


@pytest.mark.parametrize("key, value, shown", [
    ("area", 1.35e-10, "1.35e-10 m^2 = 135 um^2"), ("volume", 1.3e-16, "1.3e-16 m^3 = 130 um^3"),
])
def test_si_area_and_volume(key, value, shown):
    from .conftest import red_cell

    with pytest.raises(SceneError, match=f"did you mean {re_escape(shown)}\\? plain numbers are in") as err:
        Scene.from_dict(red_cell(**{f"capsule__{key}": value}))
    assert err.value.key == f"capsule.{key}"


def re_escape(text):
    import re

    return re.escape(text)


def test_plausible_small_numbers_and_units_are_untouched():
    from .conftest import red_cell

    assert Scene.from_dict(red_cell(contact__diameter=0.05)).contact_diameter == 0.05
    assert Scene.from_dict(red_cell(pipette__radius="2.5e-6 m")).pipette_radius == pytest.approx(2.5, rel=1e-12)


def test_fit_option_in_metres(capsys):
    status, _, err = run(["fit", ROOT / "examples" / "detachment_experiment.csv", "--pipette-radius", "2.5e-6",
                          "--sphere-diameter", "6um"], capsys)
    assert status == 2 and "--pipette-radius = 2.5e-06 um is implausibly small: did you mean" in one_error_line(err)


# ---- 4. Python objects -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("which", ["fluid_result", "fe_result"])
def test_reprs_are_short_and_give_headline_numbers(which, request):
    result = request.getfixturevalue(which)
    eq = result.primary
    d = eq.to_dict()
    for text in (repr(result), repr(eq), repr(eq.info), repr(eq.profile)):
        assert len(text) < 400 and "\n" not in text, text
    assert f"tau_c = {d['tension_rim_mN_per_m']:.5g} mN/m" in repr(eq)
    assert f"L = {d['length_um']:.5g} um" in repr(eq) and f"theta_c = {d['contact_angle_deg']:.5g} deg" in repr(eq)
    headline = repr(eq).split(": ", 1)[1].rstrip(")")
    assert repr(result).startswith(f"Result({result.method}, scene ") and f"primary: {headline}" in repr(result)
    html = result._repr_html_()
    assert html.count("<tr>") == len(result.solutions) + 1 and f"{d['tension_rim_mN_per_m']:.6f}" in html
    assert "<table>" in eq._repr_html_()


def test_warnings_is_a_property_and_calling_it_still_works(fluid_result):
    eq = fluid_result.primary
    assert eq.warnings == eq.to_dict()["warnings"] == []
    with pytest.warns(DeprecationWarning, match="property"):
        assert eq.warnings() == eq.warnings
    buckled = dataclasses.replace(eq, internal_pressure_ratio=-0.5)
    assert buckled.warnings[0].startswith("internal pressure Pc = -5 Pa (Pc/Pp = -0.5) < 0: the membrane would buckle")


def test_quantity_in_physical_units(fe_result):
    eq = fe_result.primary
    d, p = eq.to_dict(), eq.problem
    assert eq.quantity("tension_rim", "mN/m") == pytest.approx(d["tension_rim_mN_per_m"], rel=1e-15)
    # independently: the dimensionless attribute times the tension scale Pp Rp / 2, in dyn/cm = mN/m
    assert eq.quantity("rim_tension", "dyn/cm") == pytest.approx(eq.rim_tension * 0.5 * 10.0 * 2.5e-3, rel=1e-13)
    assert eq.quantity("length", "nm") == pytest.approx(1e3 * eq.length * p.pipette_radius_um, rel=1e-13)
    assert eq.quantity("contact_angle", "rad") == pytest.approx(eq.contact_angle, rel=1e-13)
    assert eq.quantity("internal_pressure", "dyn/cm^2") == pytest.approx(10 * eq.internal_pressure_ratio * 10.0,
                                                                        rel=1e-13)
    q = eq.quantity("free_area")
    assert str(q.units) == "micrometer ** 2" and q.magnitude == d["free_area_um2"]
    with pytest.raises(SceneError, match="allowed names are internal_pressure, tension_rim"):
        eq.quantity("tension")
    with pytest.raises(SceneError, match="another dimension"):
        eq.quantity("length", "Pa")


def test_scene_replace_names_an_unknown_key():
    scene = Scene.default()
    with pytest.raises(SceneError) as err:
        scene.replace(volme=1)
    assert err.value.key == "volme"
    assert str(err.value).startswith("Scene.replace: unknown key 'volme' (did you mean volume?); allowed keys: area, "
                                     "volume, shear_modulus")
    with pytest.raises(SceneError, match=r"unknown key solver.metod; allowed in \[solver\]: method"):
        scene.replace(solver={"metod": "fe"})
    with pytest.raises(SceneError, match="solver.order = 5: allowed values are 1, 2, 3, 4"):
        scene.replace(solver={"order": 5})
    assert scene.replace(volume="120 um^3").volume == 120.0
    assert scene.replace(solver={"method": "shooting"}).solver.method == "shooting"


def test_errors_are_public_classes():
    public = {getattr(femcapsule, n) for n in femcapsule.__all__ if isinstance(getattr(femcapsule, n), type)}
    for scene, method in ((FLUID_RED_CELL.replace(volume=110.0), "cmc"),
                          (Scene.default().replace(volume=110.0), "fe")):
        with pytest.raises(femcapsule.FemcapsuleError) as err:
            solve(scene, method=method)
        assert type(err.value) in public and not type(err.value).__name__.startswith("_")


def test_fe_refinement_is_said_or_the_mesh_honoured(capsys):
    scene = Scene.default()
    with pytest.warns(MeshRefinementWarning, match="FE mesh refined from 16 to 2048 elements per region"):
        result = solve(scene, method="fe", elements=16, order=1)
    eq = result.primary
    assert eq.info.refinements[0] == 16 and eq.info.refinements[-1] == eq.info.elements == 2048
    assert eq.to_dict()["refinements"] == eq.info.refinements
    assert eq.info.error_estimate <= 1e-6
    from femcapsule.result import summary_table

    assert "solution 0: FE mesh refined from 16 to 2048 elements per region" in " ".join(summary_table(result).split())
    with warnings.catch_warnings():
        warnings.simplefilter("error", MeshRefinementWarning)
        fixed = solve(scene, method="fe", elements=16, order=1, accuracy=None).primary
    assert fixed.info.elements == 16 and fixed.info.refinements == [16] and fixed.info.error_estimate > 1e-6


def test_cli_says_the_refinement_on_stdout_not_stderr(tmp_path, capsys):
    path = tmp_path / "p1.toml"
    path.write_text(RED_CELL_TOML.replace('"0 mN/m"', '"6e-3 mN/m"') + "[solver]\norder = 1\nelements = 16\n")
    status, out, err = run(["solve", path], capsys)
    assert status == 0 and err == ""
    assert "FE mesh refined from 16 to 2048 elements per region" in " ".join(out.split())


# ---- 5. messages: physical values first, notes wrapped ----------------------------------------------------------
def test_family_end_messages_give_physical_values_first():
    from femcapsule import families

    problem = Scene.default().problem()
    shown = families.shear_modulus(problem).show(3.128)
    assert shown == f"shear modulus ~ {3.128 * problem.tension_scale_mN_per_m:.4g} mN/m (mu = 3.128)"
    end = families.classify_end([(0.0, 1.0, 0.5), (0.2, 1.0, -0.5)], 1.0, families.shear_modulus(problem))
    # the default scene: Pp Rp / 2 = 10 Pa x 2.5 um / 2 = 0.0125 mN/m, so mu = 0.1 is 0.00125 mN/m
    assert end.kind == families.CANNOT_SEAL and "near shear modulus ~ 0.00125 mN/m (mu = 0.1)" in end.message


def test_pressureless_message_gives_the_shear_modulus_in_mN_per_m():
    scene = Scene.default().replace(solver={"variant": "pressureless"})
    with pytest.raises(femcapsule.InfeasibleGeometry) as err:
        solve(scene)
    message = str(err.value)
    assert "shear modulus 0.006 mN/m (mu = 0.48)" in message
    assert message.index("mN/m") < message.index("mu =")


def test_notes_wrap_at_the_terminal_width(monkeypatch):
    from femcapsule.result import wrap_note
    from femcapsule.sequences import sequence

    words = LONG_MESSAGE.split()
    lines = wrap_note(LONG_MESSAGE, width=72)
    assert all(len(line) <= 72 for line in lines) and " ".join(" ".join(lines).split()) == " ".join(words)
    assert lines[0].startswith("  no equilibrium") and all(line.startswith("    ") for line in lines[1:])
    monkeypatch.setenv("COLUMNS", "80")
    table = sequence(FLUID_RED_CELL, [3.7, 3.0, 2.0]).summary_table()
    notes = table[table.index("\nevents:"):].splitlines()[1:]
    assert notes and all(len(line) <= 80 for line in notes if " " in line.strip())


# ---- 10. stderr stays clean: the reference map is evaluated only inside [0, A] -------------------------------------
def test_chebyshev_reference_outside_its_interval_is_the_tangent_line():
    from femcapsule.geometry import BiconcaveReference

    disc = importlib.import_module("femcapsule.geometry")
    exact = BiconcaveReference(22.0)
    proxy = disc.fast_reference(exact)
    assert isinstance(proxy, disc.ChebyshevReference)
    a_in = np.linspace(0.0, 22.0, 101)
    assert np.max(np.abs(proxy.radius_squared(a_in) - exact.radius_squared(a_in))) < 1e-12
    far = np.array([-5000.0, -1.0, 23.0, 1e5])
    with np.errstate(all="raise"), warnings.catch_warnings():
        warnings.simplefilter("error")
        value, slope = proxy.radius_squared(far), proxy.d_radius_squared(far)
    ends = np.array([0.0, 0.0, 22.0, 22.0])
    tangent = proxy.radius_squared(ends) + proxy.d_radius_squared(ends) * (far - ends)
    assert np.all(np.isfinite(value)) and np.allclose(value, tangent, rtol=1e-12, atol=1e-12)
    assert np.allclose(slope, proxy.d_radius_squared(ends), rtol=0, atol=0)
    h = 1e-6  # continuous derivative across the ends: central differences at a = 0 and a = A
    for a in (0.0, 22.0):
        fd = (proxy.radius_squared(a + h) - proxy.radius_squared(a - h)) / (2 * h)
        assert fd == pytest.approx(float(proxy.d_radius_squared(a)), rel=1e-6)


def test_meridian_reference_map_is_finite_outside():
    from femcapsule.geometry import BiconcaveReference
    from femcapsule.meridian import ReferenceMap

    ref = ReferenceMap(BiconcaveReference(22.0), 22.0)
    with np.errstate(all="raise"):
        values = [ref.radius_squared(a) for a in (-1e6, 22.0 + 1e6)]
        array = ref.radius_squared_array(np.array([-1e6, 11.0, 22.0 + 1e6]))
    assert all(math.isfinite(v) for v in values) and np.all(np.isfinite(array))
    assert array[1] == pytest.approx(ref.radius_squared(11.0), rel=1e-15)


BICONCAVE_ISSUE_SCENE = """
[capsule]
area = "139.3878 um^2"
volume = "108.2144 um^3"
shear_modulus = "0.002512 mN/m"
reference = "biconcave"
[pipette]
radius = "2.1878 um"
suction = "0.689 Pa"
[sphere]
diameter = "4.6194 um"
[contact]
diameter = "3.4447 um"
"""


def test_biconcave_fe_scene_keeps_stderr_to_one_line(tmp_path):
    path = tmp_path / "biconcave.toml"
    path.write_text(BICONCAVE_ISSUE_SCENE)
    proc = subprocess.run([sys.executable, "-W", "default", "-m", "femcapsule", "solve", str(path)],
                          capture_output=True, text=True, timeout=300)
    assert "Warning" not in proc.stderr
    if proc.returncode:
        assert proc.returncode == 2 and one_error_line(proc.stderr).startswith("error: no ")
    else:
        assert proc.stderr == ""


# ---- 7. progress and resuming --------------------------------------------------------------------------------------
def test_sweep_says_when_it_resumes_and_what_remains(tmp_path, capsys):
    base = tmp_path / "cell.toml"
    base.write_text(RED_CELL_TOML)
    sweep = tmp_path / "s.toml"
    sweep.write_text('scene = "cell.toml"\n[sweep]\noutput = "t.csv"\nmethod = "cmc"\n'
                     'grid = { volume = [125, 130] }\n')
    status, _, err = run(["sweep", sweep], capsys)
    assert status == 0 and "resuming" not in err
    sweep.write_text('scene = "cell.toml"\n[sweep]\noutput = "t.csv"\nmethod = "cmc"\n'
                     'grid = { volume = [125, 130, 128, 129] }\n')
    status, out, err = run(["sweep", sweep], capsys)
    assert status == 0 and f"sweep: resuming {tmp_path / 't.csv'}: 2 of 4 points already done, 2 remaining" in err
    status, out, err = run(["sweep", sweep, "--no-progress"], capsys)
    assert status == 0 and err == ""
    status, out, err = run(["sweep", sweep], capsys)
    assert "all 4 points are already in" in err and "nothing to compute" in err


def test_fuzzer_shows_progress_on_stderr():
    proc = subprocess.run([sys.executable, "-m", "tests.fuzz", "--cases", "3", "--seed", "1", "--no-shear"],
                          capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "fuzz: 100%" in proc.stderr and "3/3" in proc.stderr
    assert proc.stdout.startswith("femcapsule fuzzing: 3 cases") and "fuzz:" not in proc.stdout


def test_converge_times_the_fastest_repeat(monkeypatch):
    from femcapsule import studies

    results = iter(["first", "second", "third"])
    clock = [0.0, 0.4, 1.0, 1.1, 2.0, 2.3]  # perf_counter around each run: 0.4 s, 0.1 s, 0.3 s
    monkeypatch.setattr(studies.time, "perf_counter", lambda: clock.pop(0))
    out, seconds = studies._timed(lambda: next(results), 3)
    assert seconds == pytest.approx(0.1, abs=1e-12) and out == "third"


def test_work_precision_line_never_doubles_back():
    from femcapsule.plotting import work_precision_front

    seconds = [5.8e-3, 5.1e-3, 3.5e-3, 3.5e-3, 3.4e-3, 4.5e-3, 6.0e-3]   # FE P1, 4 ... 256 elements
    error = [1.5e-1, 3.9e-2, 9.8e-3, 2.4e-3, 6.1e-4, 1.5e-4, 3.8e-5]
    front = work_precision_front(seconds, error)
    assert front == [4, 5, 6]
    xs = [seconds[i] for i in front]
    ys = [error[i] for i in front]
    assert xs == sorted(xs) and ys == sorted(ys, reverse=True)


# ---- 8. benchmarks' command lines -----------------------------------------------------------------------------------
def bench_module(name):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        return importlib.import_module(name)
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))


def test_profile_hotspots_help_and_missing_pyinstrument(monkeypatch, capsys):
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "profile_hotspots.py"), "--help"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and "pyinstrument" in proc.stdout and proc.stderr == ""
    module = bench_module("profile_hotspots")
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "pyinstrument" else real(name, *a))
    assert module.main(["--out", "unused"]) == 2
    out, err = capsys.readouterr()
    assert out == "" and one_error_line(err) == ('error: profiling needs pyinstrument, which is not installed: '
                                                 'pip install "femcapsule[bench]" (from a clone: pip install ".[bench]")')


def test_bench_all_writes_to_out_not_the_tracked_results(tmp_path, capsys):
    tracked = (ROOT / "benchmarks" / "results.md").read_bytes()
    module = bench_module("bench_all")
    module.main(["--only", "none", "--out", str(tmp_path / "b")])
    assert (tmp_path / "b" / "results.md").read_text().startswith("# femcapsule benchmarks")
    assert (ROOT / "benchmarks" / "results.md").read_bytes() == tracked
    capsys.readouterr()


# ---- 9. figures ------------------------------------------------------------------------------------------------------
def overlapping_texts(fig) -> list:
    """Pairs of visible, non-empty texts of ``fig`` whose boxes overlap by more than a pixel."""
    from matplotlib.text import Text

    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    ticks, drawn = set(), []
    for ax in fig.axes:  # the tick labels drawn: visible and inside the axis' view interval
        for axis, index in ((ax.xaxis, 0), (ax.yaxis, 1)):
            lo, hi = sorted(axis.get_view_interval())
            for label in axis.get_ticklabels():
                ticks.add(id(label))
                if label.get_visible() and lo <= label.get_position()[index] <= hi:
                    drawn.append(label)
    texts = [t for t in fig.findobj(Text) if id(t) not in ticks and t.get_visible() and t.get_text().strip()
             and (t.axes is None or t.axes.get_visible())]
    texts += [t for t in drawn if t.get_text().strip()]
    boxes = [(t, t.get_window_extent(renderer)) for t in texts]
    clash = []
    for i, (t1, b1) in enumerate(boxes):
        for t2, b2 in boxes[i + 1:]:
            if min(b1.x1, b2.x1) - max(b1.x0, b2.x0) > 1 and min(b1.y1, b2.y1) - max(b1.y0, b2.y0) > 1:
                clash.append((t1.get_text(), t2.get_text()))
    return clash


def example_figure(name, monkeypatch):
    """Run examples/NAME.py --quick in this process; the Figure it saves."""
    sys.path.insert(0, str(ROOT / "examples"))
    try:
        module = importlib.import_module(name)
        saved = []
        monkeypatch.setattr(module, "save_figure", lambda fig, path: saved.append(fig) or Path(path))
        monkeypatch.setattr(sys, "argv", [name, "--quick", "--out", str(ROOT / "out" / "unused")])
        monkeypatch.setattr(module, "arguments", _quick_arguments)
        with warnings.catch_warnings():
            module.main()
        return saved[0]
    finally:
        sys.path.remove(str(ROOT / "examples"))


def _quick_arguments(description):
    import argparse

    return argparse.Namespace(out=Path("unused"), quick=True)


def axis_labels(fig):
    return [t for ax in fig.axes for t in (ax.get_xlabel(), ax.get_ylabel()) if t]


@pytest.mark.parametrize("name", ["fig4_shapes", "fig5_length_vs_contact", "fig6_tension_vs_suction",
                                  "fig7_contact_angle"])
def test_figure_texts_do_not_overlap_and_use_the_micro_sign(name, monkeypatch, capsys):
    fig = example_figure(name, monkeypatch)
    capsys.readouterr()
    assert overlapping_texts(fig) == []
    labels = axis_labels(fig)
    assert labels and not any(" um" in t or "(um" in t for t in labels), labels
    if name != "fig6_tension_vs_suction":
        assert any("\u00b5m" in t for t in labels)


def test_fig4_draws_small_multiples(monkeypatch, capsys):
    fig = example_figure("fig4_shapes", monkeypatch)
    capsys.readouterr()
    axes = [ax for ax in fig.axes if ax.get_visible()]
    assert len(axes) == 4 and all(ax.get_aspect() == 1.0 for ax in axes)
    assert all(ax.get_title().startswith("Dc = ") for ax in axes)
    # one shape per panel: each panel has one capsule colour
    for k, ax in enumerate(axes):
        colours = {line.get_color() for line in ax.get_lines() if line.get_linewidth() > 1.5 and
                   line.get_color() not in ("0.3",)}
        assert colours == {f"C{k}"}


def test_fig6_marks_missing_points_in_a_strip_not_on_the_data(monkeypatch, capsys):
    fig = example_figure("fig6_tension_vs_suction", monkeypatch)
    capsys.readouterr()
    data = [ax for ax in fig.axes if ax.get_ylabel()]
    strips = [ax for ax in fig.axes if not ax.get_ylabel()]
    assert len(data) == 2 and len(strips) == 2
    for ax in data:  # no marker at tau_c / mu = 0 on the data axes
        for line in ax.get_lines():
            y = np.asarray(line.get_ydata(), dtype=float)
            assert not np.any(y == 0.0), line.get_label()
    for strip in strips:
        assert strip.get_title(loc="left") == "no equilibrium found at"
        assert [t.get_text() for t in strip.get_yticklabels()] == ["full", "fluid"]


def test_library_figures_use_the_micro_sign(fluid_result):
    from femcapsule import plotting

    fig = plotting.profile_figure(fluid_result.primary)
    assert axis_labels(fig) == ["z (\u00b5m)", "r (\u00b5m)"]


def test_fig5_keeps_its_notes_off_the_data(monkeypatch, capsys):
    """The contacts without an equilibrium are a strip of their own (one row per volume); the data
    axes carry no free text that could sit on the curves, markers or ticks."""
    fig = example_figure("fig5_length_vs_contact", monkeypatch)
    capsys.readouterr()
    data, strip = fig.axes
    assert len(data.texts) == 0 and data.get_ylabel().startswith("end-to-end length L")
    assert [t.get_text() for t in strip.get_yticklabels()] == ["V = 110", "V = 120", "V = 130"]
    assert strip.get_title(loc="left") == "no sealed equilibrium (this model) at"
    assert strip.get_xlabel() == "contact diameter Dc (\u00b5m)"


def test_accuracy_report_quotes_the_summary_of_the_generated_stability_table():
    """docs/accuracy.md quotes what `femcapsule stability` said; rebuilt here from the table."""
    import re

    from femcapsule.studies import stability_summary

    rows = []
    for line in (ROOT / "docs" / "accuracy" / "stability.md").read_text(encoding="utf-8").splitlines()[2:]:
        case, method, status, _, _, _, check, _ = [c.strip() for c in line.strip().strip("|").split("|")]
        row = {"case": case, "method": method, "status": status}
        match = re.match(r"(\S+) vs (\w+)(?: \((\d+ of \d+) equilibria matched\))?", check)
        if match:
            row.update(check=float(match.group(1)), check_against=match.group(2), verified=match.group(3) or "1 of 1")
        rows.append(row)
    text = " ".join((ROOT / "docs" / "accuracy.md").read_text(encoding="utf-8").split())
    assert f'summary: "{stability_summary(rows)}"' in text


def test_fe_newton_failure_gives_the_shear_modulus_in_mN_per_m():
    from femcapsule import cmc
    from femcapsule.fe import System, discretization, newton, state_from_equilibrium

    scene = Scene.default()
    problem = scene.problem()
    fluid = cmc.solve(scene.replace(shear_modulus=0.0).problem())[0]
    disc = discretization(2, 16)
    system = System(problem, disc, "free", 0.0)
    start = state_from_equilibrium(fluid, disc, problem)
    system.mu = 3.0  # one Newton step from the fluid shape cannot reach mu = 3
    with pytest.raises(femcapsule.NotConverged) as err:
        newton(system, start, tol=1e-11, max_iterations=1, history=[], stage="mu=3")
    # Pp Rp / 2 = 0.0125 mN/m: mu = 3 is 0.0375 mN/m
    assert str(err.value).startswith("FE Newton did not converge at shear modulus 0.0375 mN/m (mu=3): residual")


def test_sweep_scheduler_without_dask_names_the_pip_command(monkeypatch):
    from femcapsule.sweep import executors

    monkeypatch.setitem(sys.modules, "dask", None)
    monkeypatch.setitem(sys.modules, "dask.distributed", None)
    with pytest.raises(SceneError, match=r'dask\[distributed\], which is not installed: pip install '
                                         r'"femcapsule\[parallel\]"') as err:
        executors.connect("tcp://127.0.0.1:1")
    assert err.value.key == "scheduler"
