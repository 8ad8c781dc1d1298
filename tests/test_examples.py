"""The example scripts run (--quick) and write non-blank PNGs; the sample experiment is fittable.

fig6 at --quick draws the full (FE) and fluid solutions only; without femcapsule.fe it draws the
fluid curve only (and says so on the figure).
"""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
SCRIPTS = ["fig4_shapes", "fig5_length_vs_contact", "fig6_tension_vs_suction", "fig7_contact_angle",
           "bending_detachment"]


def non_blank_png(path: Path) -> bool:
    """A PNG whose pixels are not all one colour."""
    import matplotlib.image

    image = matplotlib.image.imread(path)
    return image.ndim == 3 and float(np.ptp(image[..., :3])) > 0.1 and image.shape[0] > 100


@pytest.mark.parametrize("name", SCRIPTS)
def test_figure_script_writes_a_png(tmp_path, name):
    proc = subprocess.run([sys.executable, str(EXAMPLES / f"{name}.py"), "--out", str(tmp_path), "--quick"],
                          check=False, capture_output=True, text=True, timeout=300, cwd=EXAMPLES)
    assert proc.returncode == 0, proc.stderr[-2000:]
    png = tmp_path / f"{name}.png"
    assert png.exists() and non_blank_png(png)
    assert not list(tmp_path.glob(".*.png"))  # atomic write: no temporary left behind


def test_sample_experiment_is_readable_and_documented():
    from femcapsule.experiment import read_experiment

    exp = read_experiment(EXAMPLES / "detachment_experiment.csv")
    assert len(exp) == 10 and any("SYNTHETIC" in c for c in exp.comments)
    assert exp.suction[0] == pytest.approx(10.0)  # 100 dyn/cm^2 = 10 Pa
