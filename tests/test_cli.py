"""The command-line contract: JSON keys, exit codes, one-line errors, files written."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from femcapsule import Scene, SceneError, solve
from femcapsule.cli import main, parse_values

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"

CONTRACT_KEYS = {
    "internal_pressure_ratio", "internal_pressure_Pa", "tension_rim_mN_per_m", "tension_rim_bar",
    "contact_angle_deg", "rim_angle_deg", "fracture_energy_mJ_per_m2", "length_um",
    "cylinder_length_um", "free_area_um2", "warnings",
}

SCENE = """
[capsule]
area = "135 um^2"
volume = "{volume} um^3"
shear_modulus = "0 mN/m"
reference = "sphere"
[pipette]
radius = "2.5 um"
suction = "100 dyn/cm^2"
[sphere]
diameter = "6.0 um"
[contact]
diameter = "3.0 um"
"""


def write_scene(tmp_path, volume=130, extra=""):
    p = tmp_path / f"scene_{volume}.toml"
    p.write_text(SCENE.format(volume=volume) + extra)
    return p


def run_cli(*args):
    """The installed entry point in a subprocess, as a user runs it."""
    return subprocess.run([sys.executable, "-m", "femcapsule.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=120)


def test_solve_json_contract(tmp_path):
    proc = run_cli("solve", write_scene(tmp_path, 115), "--json")
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    doc = json.loads(proc.stdout)  # stdout holds one JSON document and nothing else
    assert set(doc) == {"method", "scene", "primary_rule", "solutions"}
    assert doc["primary_rule"] == "stable equilibrium of lowest energy"
    assert doc["method"] == "cmc"
    assert doc["scene"]["suction_Pa"] == pytest.approx(10.0)
    assert len(doc["solutions"]) == 2
    for sol in doc["solutions"]:
        assert CONTRACT_KEYS <= set(sol)
        assert isinstance(sol["warnings"], list)
    # primary first: the stable equilibrium of lowest energy (here not the one with the smaller
    # free region: that deep-neck shape, Pc/Pp = 5.81, is unstable), then by free area
    primary, other = doc["solutions"]
    assert primary["stable"] is True and other["stable"] is False
    assert primary["energy_fJ"] < other["energy_fJ"]
    # the numbers are the library's (itself verified against independent references in test_cmc)
    lib = solve(Scene.from_toml(write_scene(tmp_path, 115))).to_dict()
    assert doc["solutions"][0]["internal_pressure_ratio"] == lib["solutions"][0]["internal_pressure_ratio"]


@pytest.mark.parametrize("args,needle", [
    (("solve", "missing.toml", "--json"), "does not exist"),
    (("solve",), "the following arguments are required"),
    (("nonsense",), "invalid choice"),
])
def test_errors_are_one_line_exit_2(args, needle):
    proc = run_cli(*args)
    assert proc.returncode == 2
    assert proc.stdout == ""
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and needle in lines[0]
    assert "Traceback" not in proc.stderr


def test_infeasible_scene_is_an_error(tmp_path):
    proc = run_cli("solve", write_scene(tmp_path, 110), "--json")
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.startswith("error: no equilibrium: the capsule cannot seal in the pipette")
    assert len(proc.stderr.strip().splitlines()) == 1


def test_bad_key_is_an_error(tmp_path):
    path = write_scene(tmp_path, 130, extra='[solver]\nmethod = "quantum"\n')
    proc = run_cli("solve", path, "--json")
    assert proc.returncode == 2
    assert proc.stderr.startswith("error: solver.method = 'quantum': allowed values")


def test_run_default_scene_writes_results(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["run", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "Pc/Pp" in printed and "theta_c deg" in printed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scene"]["area_um2"] == 135.0
    profile = (out / "profile.csv").read_text().splitlines()
    assert profile[0].startswith("region,a_um2,s_um,r_um,z_um,theta_rad")
    regions = {line.split(",")[0] for line in profile[1:]}
    assert regions == {"cap", "cylinder", "free", "contact"}
    # no temporary files left behind by the atomic writes
    assert sorted(p.name for p in out.iterdir()) == ["profile.csv", "summary.json"]


def test_run_refuses_unwritable_output_before_computing(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    proc = run_cli("run", "--out", blocker)
    assert proc.returncode == 2 and "not a directory" in proc.stderr
    if os.geteuid() != 0:  # root can write anywhere; the not-a-directory case covers root
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        proc = run_cli("run", "--out", ro / "sub")
        assert proc.returncode == 2 and "not writable" in proc.stderr


def test_console_script_is_installed():
    exe = Path(sys.executable).with_name("femcapsule")
    if not exe.exists():
        pytest.fail("the femcapsule console script is not installed beside the interpreter")
    proc = subprocess.run([str(exe), "--version"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and proc.stdout.startswith("femcapsule ")


def test_run_writes_the_outputs_a_scene_asks_for(tmp_path):
    extra = '[output]\nmesh = "capsule.vtu"\ndivisions = 16\nprofile_png = "meridian.png"\npng = "view.png"\n'
    path = write_scene(tmp_path, 130, extra=extra)
    out = tmp_path / "res"
    proc = run_cli("run", path, "--out", out)
    assert proc.returncode == 0, proc.stderr
    names = sorted(p.name for p in out.iterdir())
    assert names == ["capsule.vtu", "capsule_pipette.vtu", "capsule_sphere.vtu", "meridian.png", "profile.csv",
                     "summary.json", "view.png"]
    import meshio

    mesh = meshio.read(out / "capsule.vtu")
    assert "tension_meridional_mN_per_m" in mesh.point_data


def test_sequence_and_suction_sweep_commands(tmp_path):
    """The analysis commands print their documented JSON; numbers equal the library's."""
    from femcapsule.sequences import sequence

    proc = run_cli("sequence", write_scene(tmp_path, 130), "--contact-diameters", "3.0:2.0:3", "--json")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert [s["contact_diameter_um"] for s in doc["steps"]] == [3.0, 2.5, 2.0]
    assert all(CONTRACT_KEYS <= set(s) and "suction_Pa" in s for s in doc["steps"] if s["status"] == "ok")
    lib = sequence(Scene.from_toml(write_scene(tmp_path, 130)), [3.0, 2.5, 2.0]).to_dict()
    assert [s.get("internal_pressure_ratio") for s in doc["steps"]] == \
        [s.get("internal_pressure_ratio") for s in lib["steps"]]
    proc = run_cli("suction-sweep", "--suctions", "10,20", "--variants", "fluid", "--json")
    assert proc.returncode == 0, proc.stderr
    json.loads(proc.stdout)
    proc = run_cli("suction-sweep", "--suctions", "10,20", "--variants", "sideways")
    assert proc.returncode == 2 and proc.stderr.startswith("error: --variants 'sideways'")
    proc = run_cli("sequence", "--contact-diameters", "3.0:x:3")
    assert proc.returncode == 2 and proc.stderr.startswith("error: --contact-diameters")


# ---- parse_values (the value lists of --contact-diameters, --suctions) ------------------------------------------------------------------------------
def test_parse_values_range_and_list():
    assert parse_values("4.5:1.0:8", "--contact-diameters") == pytest.approx(list(np.linspace(4.5, 1.0, 8)), abs=0)
    assert parse_values("3, 2.5,2", "--contact-diameters") == [3.0, 2.5, 2.0]
    assert parse_values("3.0", "--contact-diameters") == [3.0]


@pytest.mark.parametrize("text,needle", [
    ("", "start:stop:count"), ("4:1", "three fields"), ("4:1:x", "integer"), ("4:1:1", ">= 2"),
    ("a:1:3", "start 'a'"), ("3,,2", "empty entry"), ("3,inf", "finite"), ("3;2", "not a number"),
])
def test_parse_values_errors_name_the_option(text, needle):
    with pytest.raises(SceneError) as err:
        parse_values(text, "--contact-diameters")
    msg = str(err.value)
    assert msg.startswith("--contact-diameters:") and needle in msg and "\n" not in msg
    assert err.value.key == "--contact-diameters"


def test_fit_command_builds_the_base_scene_from_its_options(capsys, tmp_path):
    """``femcapsule fit`` with units in its options gives the library's fit of the same base scene."""
    from femcapsule.fit import fit_experiment

    csv_path = EXAMPLES / "detachment_experiment.csv"
    assert main(["fit", str(csv_path), "--pipette-radius", "2.5 um", "--sphere-diameter", "6um", "--json",
                 "--out", str(tmp_path)]) == 0
    doc = json.loads(capsys.readouterr().out)
    lib = fit_experiment(csv_path, Scene.default().replace(shear_modulus=0.0)).to_dict()
    assert (doc["area_um2"], doc["volume_um3"]) == (lib["area_um2"], lib["volume_um3"])
    assert (doc["pipette_radius_um"], doc["sphere_diameter_um"], doc["method"]) == (2.5, 6.0, "cmc")
    assert [s["status"] for s in doc["steps"]] == [s["status"] for s in lib["steps"]]
    proc = run_cli("fit", csv_path, "--pipette-radius", "2.5 Pa", "--sphere-diameter", "6", "--out", tmp_path)
    assert proc.returncode == 2 and proc.stderr.startswith("error: --pipette-radius:")
