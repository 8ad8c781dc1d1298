"""The README's Python snippet runs as written, and its numbers are the library's."""

import contextlib
import io
import math
import re
from pathlib import Path

README = Path(__file__).resolve().parent.parent / "README.md"


def test_python_api_snippet_runs():
    text = README.read_text(encoding="utf-8")
    snippet = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    out = io.StringIO()
    namespace = {}
    with contextlib.redirect_stdout(out):
        exec(compile(snippet, "README.md", "exec"), namespace)
    eq = namespace["eq"]
    lines = out.getvalue().splitlines()
    angle, tension = map(float, lines[0].split())
    assert angle == eq.contact_angle and 0 < angle < math.pi
    assert float(lines[1]) == eq.to_dict()["tension_rim_mN_per_m"]
    assert int(lines[2]) == len(namespace["result"].solutions) >= 1


def test_ci_runs_the_readme_test_command():
    ci = (README.parent / ".ci" / "run").read_text().strip().splitlines()[-1]
    assert ci in README.read_text(encoding="utf-8")
