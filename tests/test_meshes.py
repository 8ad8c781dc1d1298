"""The committed reference meshes are reproduced by the current code (same command as in
meshes/README.md), to 1e-8 relative: a change in the solvers or the export shows up here."""

import subprocess
import sys
from pathlib import Path

import meshio
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
CASES = [("default", []), ("fig1_cell", [str(ROOT / "examples" / "fig1_cell.toml")])]


@pytest.mark.parametrize("name,scene", CASES)
def test_committed_meshes_are_reproduced(tmp_path, name, scene):
    out = tmp_path / f"{name}.vtu"
    proc = subprocess.run([sys.executable, "-m", "femcapsule", "export", *scene, "--out", str(out),
                           "--divisions", "32"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    for suffix in ("", "_sphere", "_pipette"):
        new = meshio.read(tmp_path / f"{name}{suffix}.vtu")
        ref = meshio.read(ROOT / "meshes" / f"{name}{suffix}.vtu")
        np.testing.assert_allclose(new.points, ref.points, rtol=1e-8, atol=1e-9)
        assert [c.type for c in new.cells] == [c.type for c in ref.cells]
        for a, b in zip(new.cells, ref.cells):
            np.testing.assert_array_equal(a.data, b.data)
        assert set(new.point_data) == set(ref.point_data)
        for key in ref.point_data:
            np.testing.assert_allclose(new.point_data[key], ref.point_data[key], rtol=1e-8, atol=1e-10)
