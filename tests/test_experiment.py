"""Experiment CSVs (femcapsule.experiment): units in column names, the optional measurement-error
columns, and malformed files as one-line errors naming the line, row and column.

References: unit conversions by definition (1 dyn/cm^2 = 0.1 Pa, 1 nm = 1e-3 um).
"""

import pytest

from femcapsule import Scene, SceneError
from femcapsule.experiment import read_experiment, unit_from_suffix
from femcapsule.fit import fit_experiment


def fluid(volume=130.0, **changes):
    """the paper's Fig. 5 / 6b cell as a fluid membrane (mu = 0, exact solver)."""
    return Scene.default().replace(shear_modulus=0.0, volume=volume, solver={"method": "auto"}, **changes)


def write(tmp_path, text, name="exp.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_read_experiment_units(tmp_path):
    p = write(tmp_path, "# synthetic\ncontact_diameter_um,suction_dyn_per_cm2,length_um,note\n3.0,100,8.6,a\n"
                        "2.8,200,8.8,b\n")
    exp = read_experiment(p)
    assert exp.suction == pytest.approx([10.0, 20.0], rel=1e-15)  # 1 dyn/cm^2 = 0.1 Pa
    assert exp.contact_diameter.tolist() == [3.0, 2.8] and exp.comments == ["synthetic"]
    p = write(tmp_path, "suction_kPa,contact_diameter_nm,length_um\n0.01,3000,8.6\n")
    exp = read_experiment(p)
    assert exp.suction[0] == pytest.approx(10.0, rel=1e-15) and exp.contact_diameter[0] == pytest.approx(3.0)
    assert unit_from_suffix("dyn_per_cm2") == "dyn/cm^2" and unit_from_suffix("N_per_m2") == "N/m^2"


@pytest.mark.parametrize("text,needles", [
    ("", ["empty"]),
    ("# only a comment\n", ["empty"]),
    ("suction_Pa,contact_diameter_um,length_um\n", ["no data rows"]),
    ("suction_Pa,length_um\n10,8.6\n", ["missing column contact_diameter_<unit>"]),
    ("suction,contact_diameter_um,length_um\n10,3,8.6\n", ["column suction", "no unit"]),
    ("suction_blorp,contact_diameter_um,length_um\n10,3,8.6\n", ["column suction_blorp", "unknown unit"]),
    ("suction_um,contact_diameter_um,length_um\n10,3,8.6\n", ["column suction_um", "not a suction"]),
    ("suction_Pa,contact_diameter_um,length_um\n10,3,8.6\n20,abc,8.7\n", ["line 3 (row 2)", "contact_diameter_um",
                                                                          "'abc' is not a number"]),
    ("suction_Pa,contact_diameter_um,length_um\n10,-3,8.6\n", ["line 2 (row 1)", "contact_diameter_um", "positive"]),
    ("suction_Pa,contact_diameter_um,length_um\n10,3\n", ["line 2 (row 1)", "2 fields"]),
    ("suction_Pa,contact_diameter_um,length_um\n10,3,\n", ["line 2 (row 1)", "length_um", "empty cell"]),
    ("suction_Pa,contact_diameter_um,length_um\n10,3,nan\n", ["length_um", "finite"]),
])
def test_malformed_experiments_are_one_line_scene_errors(tmp_path, text, needles):
    p = write(tmp_path, text)
    with pytest.raises(SceneError) as err:
        fit_experiment(p, fluid())
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith("exp.csv")
    for n in needles:
        assert n in msg, msg




def test_error_columns_are_read_in_their_units(tmp_path):
    p = write(tmp_path, "suction_Pa,contact_diameter_um,length_um,length_error_nm,contact_error_um,"
                        "suction_error_dyn_per_cm2\n10,3.0,8.6,30,0.02,5\n20,2.8,8.8,0,0.0,0\n")
    exp = read_experiment(p)
    assert exp.errors["length"] == pytest.approx([0.03, 0.0], rel=1e-15)
    assert exp.errors["contact_diameter"].tolist() == [0.02, 0.0]
    assert exp.errors["suction"] == pytest.approx([0.5, 0.0], rel=1e-15)
    # the error columns are not taken for the measured quantities they name
    assert exp.length.tolist() == [8.6, 8.8] and exp.contact_diameter.tolist() == [3.0, 2.8]
    assert read_experiment(write(tmp_path, "suction_Pa,contact_diameter_um,length_um\n10,3,8.6\n", "b.csv")).errors == {}


@pytest.mark.parametrize("text,needles", [
    ("suction_Pa,contact_diameter_um,length_um,contact_error_um\n10,3,8.6,0.02\n20,2.8,8.8,-0.01\n",
     ["line 3 (row 2)", "contact_error_um", ">= 0"]),
    ("suction_Pa,contact_diameter_um,length_um,length_error_um\n10,3,8.6,abc\n",
     ["line 2 (row 1)", "length_error_um", "'abc' is not a number"]),
    ("suction_Pa,contact_diameter_um,length_um,length_error_um\n10,3,8.6,\n",
     ["line 2 (row 1)", "length_error_um", "not a number"]),
    ("suction_Pa,contact_diameter_um,length_um,suction_error_Pa\n10,3,8.6,inf\n",
     ["line 2 (row 1)", "suction_error_Pa", "finite"]),
    ("suction_Pa,contact_diameter_um,length_um,contact_error\n10,3,8.6,0.1\n", ["contact_error", "no unit"]),
    ("suction_Pa,contact_diameter_um,length_um,suction_error_um\n10,3,8.6,0.1\n", ["suction_error_um", "not a"]),
    ("suction_Pa,contact_diameter_um,length_um,length_error_um,length_error_nm\n10,3,8.6,0.1,3\n",
     ["more than one"]),
])
def test_malformed_error_columns_are_one_line_errors_naming_the_row(tmp_path, text, needles):
    p = write(tmp_path, text)
    with pytest.raises(SceneError) as err:
        read_experiment(p)
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith("exp.csv")
    for n in needles:
        assert n in msg, msg


def test_negative_error_options_are_refused(tmp_path):
    p = write(tmp_path, "suction_Pa,contact_diameter_um,length_um\n10,3,8.6\n20,2.8,8.8\n30,2.6,9.0\n")
    for key in ("length_error", "contact_error", "suction_error"):
        with pytest.raises(SceneError, match=key):
            fit_experiment(p, fluid(), **{key: -0.1})
