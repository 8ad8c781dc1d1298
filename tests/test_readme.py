"""The README and the reports in docs/ say what the library does.

The README's Python snippet runs as written and prints the library's numbers; its commands,
keys, extras, exit codes, sample output and quoted messages are the CLI's and the library's;
its links resolve; its layer list matches the imports; the numbers the reports quote come from
the generated tables they cite.
"""

import ast
import contextlib
import csv
import io
import math
import re
import shlex
from pathlib import Path

import pytest

from femcapsule import cli
from femcapsule.scene import OUTPUT_KEYS, SOLVER_KEYS, OutputSettings, Scene, SolverSettings

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
DOCS = ROOT / "docs"
TEXT = README.read_text(encoding="utf-8")


def section(text: str, title: str) -> str:
    """The body of the ``## title`` section of a markdown text."""
    match = re.search(rf"^## {re.escape(title)}\n(.*?)(?=^## |\Z)", text, re.S | re.M)
    assert match, f"no section '## {title}'"
    return match.group(1)


def table_rows(text: str) -> list[list[str]]:
    """The body rows of the markdown tables in ``text``, as lists of cells."""
    rows = []
    for line in text.splitlines():
        if line.startswith("|") and not re.match(r"^\|[\s\-:|]+\|$", line):
            rows.append([c.strip() for c in line.strip().strip("|").split("|")])
    return [r for r in rows if r and r[0] not in ("command", "key", "what", "case", "outcome", "error", "figure")]


def flat(text: str) -> str:
    return " ".join(text.split())


def run_cli(argv, capsys) -> tuple[int, str, str]:
    status = cli.main(argv)
    out, err = capsys.readouterr()
    return status, out, err


# ---- the Python snippet -----------------------------------------------------------------------
@pytest.fixture(scope="module")
def snippet():
    """Run the README's first ```python block; its namespace and printed lines."""
    code = re.search(r"```python\n(.*?)```", TEXT, re.S).group(1)
    out = io.StringIO()
    namespace = {}
    with contextlib.redirect_stdout(out):
        exec(compile(code, "README.md", "exec"), namespace)
    return namespace, out.getvalue().splitlines()


def test_python_api_snippet_runs(snippet):
    namespace, lines = snippet
    import femcapsule

    eq = namespace["eq"]
    angle, tension = map(float, lines[0].split())
    assert angle == eq.contact_angle and 0 < angle < math.pi
    assert tension == eq.rim_tension
    assert float(lines[1]) == eq.to_dict()["tension_rim_mN_per_m"]
    assert int(lines[2]) == len(namespace["result"].solutions) >= 1
    fluid = namespace["fluid"]
    assert fluid.shear_modulus == 0
    assert float(lines[3]) == femcapsule.solve(fluid).primary.internal_pressure_ratio
    # the snippet's infeasible scene prints the message the README quotes for the CLI
    quoted = re.search(r"\n    (error: .*)\n", TEXT).group(1)
    assert "error: " + lines[4] == quoted


def test_ci_runs_the_readme_test_command():
    ci = (ROOT / ".ci" / "run").read_text().strip().splitlines()[-1]
    assert ci == 'python3 -m pip install ".[test]" && python3 -m pytest'
    assert ci in section(TEXT, "Quick start")
    assert "python3 -m pip install . && femcapsule run" in section(TEXT, "Quick start")


def test_quick_start_output_is_what_run_prints(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    status, out, err = run_cli(["run"], capsys)
    assert status == 0 and err == ""
    shown = re.search(r"```text\n(.*?)```", section(TEXT, "Quick start"), re.S).group(1)
    assert out == shown
    assert (tmp_path / "femcapsule-out" / "summary.json").is_file()
    assert (tmp_path / "femcapsule-out" / "profile.csv").is_file()


# ---- scenes -------------------------------------------------------------------------------------
def readme_scene_text() -> str:
    return re.search(r"```toml\n(.*?)```", section(TEXT, "Scenes"), re.S).group(1)


def test_scene_example_is_a_valid_scene(tmp_path):
    path = tmp_path / "scene.toml"
    path.write_text(readme_scene_text())
    scene = Scene.from_toml(path)
    assert (scene.area, scene.volume, scene.shear_modulus) == (135.0, 130.0, 0.0)
    assert (scene.pipette_radius, scene.suction, scene.sphere_diameter, scene.contact_diameter) == (2.5, 10.0, 6.0, 3.0)
    assert scene.solver == SolverSettings() and scene.output == OutputSettings()


def test_infeasible_message_is_what_solve_prints(tmp_path, capsys):
    """The README quotes the one error line of `femcapsule solve` for its scene with V = 110 um^3."""
    text = readme_scene_text()
    assert 'volume = "130 um^3"' in text and 'the scene above with `volume = "110 um^3"` gives' in TEXT
    path = tmp_path / "infeasible.toml"
    path.write_text(text.replace('volume = "130 um^3"', 'volume = "110 um^3"'))
    status, out, err = run_cli(["solve", str(path)], capsys)
    quoted = re.search(r"\n    (error: .*)\n", section(TEXT, "Scenes")).group(1)
    assert status == 2 and out == ""
    assert err == quoted + "\n"


def key_table(title: str) -> dict:
    """The rows of the README table that follows ``title``: key -> row text."""
    body = section(TEXT, "Scenes")
    start = body.index(title)
    table = body[start:].split("\n\n")[1]
    return {re.match(r"`(\w+)`", row[0]).group(1): " | ".join(row) for row in table_rows(table)}


@pytest.mark.parametrize("title, keys, defaults", [
    ("`[solver]`", SOLVER_KEYS, SolverSettings()),
    ("`[output]`", OUTPUT_KEYS, OutputSettings()),
])
def test_every_solver_and_output_key_is_documented(title, keys, defaults):
    rows = key_table(title)
    assert set(rows) == set(keys)
    for key, rule in keys.items():
        cells = rows[key].split(" | ")
        if isinstance(rule, tuple):
            for value in rule:
                shown = f'`"{value}"`' if isinstance(value, str) else f"`{value}`"
                assert shown in cells[1], (key, value)
        # "default first": the first value shown is the default
        first = re.search(r"`([^`]*)`", cells[1])
        default = getattr(defaults, key)
        if default is None:
            assert "each method's own" in cells[1]
        else:
            expected = f'"{default}"' if isinstance(default, str) else str(default).lower()
            assert first.group(1) == expected, (key, first.group(1), expected)


# ---- command line -------------------------------------------------------------------------------
def subcommands() -> dict:
    parser = cli.build_parser()
    action = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    return action.choices


def test_cli_commands_table_matches_the_cli():
    rows = table_rows(section(TEXT, "Command line"))
    documented = {}
    for row in rows:
        words = row[0].strip("`").split()
        assert words[0] == "femcapsule"
        documented[words[1]] = row[0]
    commands = subcommands()
    assert set(documented) == set(commands)
    for name, usage in documented.items():
        for option in re.findall(r"--[a-z][a-z-]*", usage):
            assert option in commands[name]._option_string_actions, (name, option)


def test_commands_shown_in_the_docs_parse():
    """Every concrete `femcapsule ...` command line in the README and docs/ is accepted by the CLI."""
    parser = cli.build_parser()
    lines = []
    for path in [README, *sorted(DOCS.glob("*.md")), ROOT / "meshes" / "README.md"]:
        for line in path.read_text(encoding="utf-8").splitlines():
            if line.startswith("    femcapsule "):
                lines.append((path.name, line.strip()))
    assert len(lines) >= 10
    for name, line in lines:
        args = parser.parse_args(shlex.split(line)[1:])
        assert args.func, (name, line)


def test_exit_codes(tmp_path, monkeypatch, capsys):
    statuses = [int(s) for s in re.findall(r"\*\*(\d+)\*\*", section(TEXT, "Command line"))]
    assert statuses == [0, 2, 130]
    scene = tmp_path / "scene.toml"
    scene.write_text(readme_scene_text())
    assert run_cli(["solve", str(scene)], capsys)[0] == 0

    def interrupted(cls, path):
        raise KeyboardInterrupt

    def broken(cls, path):
        raise RuntimeError("boom")

    # the command reads its scene through Scene.from_toml, wherever the CLI code lives
    monkeypatch.setattr(Scene, "from_toml", classmethod(interrupted))
    assert run_cli(["solve", str(scene)], capsys) == (130, "", "error: interrupted\n")
    monkeypatch.setattr(Scene, "from_toml", classmethod(broken))
    status, out, err = run_cli(["solve", str(scene)], capsys)
    assert status == 2 and out == "" and err.count("\n") == 1 and err.startswith("error: internal error")
    monkeypatch.undo()
    status, out, err = run_cli(["solve", str(tmp_path / "missing.toml")], capsys)
    assert status == 2 and err.count("\n") == 1 and err.startswith("error: ")


def test_json_keys_are_the_contract(snippet):
    """docs/commands.md lists every key of an equilibrium; the README names some of them, all real."""
    namespace, _ = snippet
    key = r"`([a-z][a-z0-9_]*(?:_[A-Za-z0-9]+)*)`"
    body = section((DOCS / "commands.md").read_text(encoding="utf-8"), "JSON output")
    solution = namespace["eq"].to_dict()
    assert namespace["result"].method == "fe"
    assert set(re.findall(key, body)) == set(solution)
    readme = section(TEXT, "JSON output")
    assert set(re.findall(key, readme)) - {"method"} <= set(solution)
    top = {"method", "scene", "primary_rule", "solutions"}
    for text in (body, readme):
        assert set(re.findall(r'"([a-z_]+)"', re.search(r'`\{([^`]*)\}`', text, re.S).group(1))) == top
    assert set(namespace["result"].to_dict()) == top


# ---- install ------------------------------------------------------------------------------------
def requirement_names(requirements) -> list[str]:
    names = []
    for req in requirements:
        if ";" in req:
            req, marker = req.split(";")
            assert "python_version" in marker
        match = re.match(r"\s*([A-Za-z0-9_.-]+)(\[[^\]]*\])?", req)
        if match.group(1) == "femcapsule":
            names += [f"`[{extra.strip()}]`" for extra in match.group(2).strip("[]").split(",")]
        else:
            names.append(match.group(1) + (match.group(2) or ""))
    return names


def test_extras_table_matches_pyproject():
    import tomllib

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    rows = {row[0]: row[1] for row in table_rows(section(TEXT, "Install"))}
    assert set(rows) == {"`pip install .`"} | {f'`pip install ".[{e}]"`' for e in project["optional-dependencies"]}
    for name in requirement_names(project["dependencies"]):
        assert name in rows["`pip install .`"], name
    for extra, requirements in project["optional-dependencies"].items():
        row = rows[f'`pip install ".[{extra}]"`']
        for name in requirement_names(requirements):
            assert name in row, (extra, name)
    quick = section(TEXT, "Quick start")
    for extra in project["optional-dependencies"]:
        if extra != "test":
            assert f'`".[{extra}]"`' in quick, extra


# ---- links, size, design ------------------------------------------------------------------------
def slug(heading: str) -> str:
    """GitHub's anchor of a heading."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def anchors(path: Path) -> set:
    return {slug(m) for m in re.findall(r"^#+ (.*)$", path.read_text(encoding="utf-8"), re.M)}


def test_every_link_resolves():
    pages = [README, *sorted(DOCS.glob("*.md")), ROOT / "meshes" / "README.md"]
    for page in pages:
        text = page.read_text(encoding="utf-8")
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+:", target):
                continue
            file, _, anchor = target.partition("#")
            resolved = (page.parent / file).resolve() if file else page
            assert resolved.exists(), f"{page.name}: broken link {target}"
            if anchor:
                assert anchor in anchors(resolved), f"{page.name}: no heading for {target}"
    docs_linked = set(re.findall(r"\]\((docs/[^)#\s]+)", TEXT))
    assert {f"docs/{p.name}" for p in DOCS.glob("*.md")} <= docs_linked


def test_readme_is_a_users_page():
    size = len(README.read_bytes())
    assert 10_000 <= size <= 16_000, size
    for page in [README, *DOCS.glob("*.md")]:
        text = page.read_text(encoding="utf-8").lower()
        assert "the seed" not in text and "physics.md" not in text, page.name
    assert "Berk & Evans, Biophys. J. 59, 1991" in flat(TEXT)


def readme_layers() -> dict:
    """module -> (layer, position in the layer), from the Layers of docs/design.md."""
    body = section((DOCS / "design.md").read_text(encoding="utf-8"), "Layers")
    items, current = [], None
    for line in body.splitlines():
        start = re.match(r"^(\d+)\. (.*)", line)
        if start:
            current = [start.group(2)]
            items.append(current)
        elif current is not None and line.startswith("   "):
            current.append(line.strip())
        else:
            current = None
    layers = {}
    for rank, item in enumerate(items):
        text = " ".join(item)
        while re.search(r"\([^()]*\)", text):
            text = re.sub(r"\([^()]*\)", "", text)
        for position, name in enumerate(re.findall(r"`([a-z_]+)/?`", text)):
            layers[name] = (rank, position)
    return layers


def imports_of(path: Path, package: tuple) -> set:
    """Top-level femcapsule modules that the file imports (lazy imports included)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.level:
            base = list(package[: len(package) - (node.level - 1)])
            parts = base + (node.module.split(".") if node.module else [])
            if parts:
                names.add(parts[0])
            else:
                names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("femcapsule."):
            names.add(node.module.split(".")[1])
        elif isinstance(node, ast.Import):
            names.update(a.name.split(".")[1] for a in node.names if a.name.startswith("femcapsule."))
    return names


def test_design_layers_match_the_imports():
    layers = readme_layers()
    assert list(layers)[:4] == ["errors", "membrane", "geometry", "scene"]
    assert layers["cli"][0] == max(rank for rank, _ in layers.values())
    package = ROOT / "femcapsule"
    checked = 0
    for path in sorted(package.rglob("*.py")):
        parts = path.relative_to(package).with_suffix("").parts
        module = parts[0]
        if module in ("__init__", "__main__") or module not in layers:
            continue
        for dep in imports_of(path, parts[:-1]) - {module}:
            if dep in layers:
                checked += 1
                assert layers[dep] < layers[module], f"{'/'.join(parts)} imports {dep}, listed above it"
    assert checked > 30
    modules = {p.relative_to(package).parts[0].removesuffix(".py") for p in package.glob("*") if
               (p.suffix == ".py" or (p.is_dir() and (p / "__init__.py").exists()))}
    assert modules - {"__init__", "__main__"} <= set(layers), modules - set(layers) - {"__init__", "__main__"}


# ---- reports ------------------------------------------------------------------------------------
def test_accuracy_orders_come_from_the_convergence_table():
    from femcapsule.studies import observed_orders

    rows = []
    with open(DOCS / "accuracy" / "convergence.csv", newline="") as f:
        for raw in csv.DictReader(f):
            row = {k: (v if k in ("method", "status") else (float(v) if v else None)) for k, v in raw.items()}
            row["order"] = None if row["order"] is None else int(row["order"])
            row["elements"] = None if row["elements"] is None else int(row["elements"])
            rows.append(row)
    orders = observed_orders(rows)
    text = flat((DOCS / "accuracy.md").read_text(encoding="utf-8"))
    assert f"P1 {orders['fe_p1']:.2f}, P2 {orders['fe_p2']:.2f}, P3 {orders['fe_p3']:.2f}" in text


def test_stability_summary_counts_the_generated_table():
    rows = table_rows((DOCS / "accuracy" / "stability.md").read_text(encoding="utf-8"))
    status = [r[2].lower().replace("_", "") for r in rows]
    ok = [r for r, s in zip(rows, status) if s == "ok"]
    infeasible = sum(s in ("infeasiblegeometry", "infeasible") for s in status)
    not_converged = sum(s == "notconverged" for s in status)
    cases = len({r[0] for r in rows})
    text = flat((DOCS / "accuracy.md").read_text(encoding="utf-8"))
    assert (f"{len(rows)} runs ({cases} cases x 3 methods), {len(ok)} converged, {infeasible} ended in "
            f"InfeasibleGeometry and {not_converged} in NotConverged") in text
    checks = sorted((float(r[6].split()[0]) for r in ok), reverse=True)
    found = re.search(r"agrees with its independent method to (\S+) or better( except one)?", text)
    bound, exceptions = found.group(1), 1 if found.group(2) else 0
    assert checks[exceptions] <= float(bound) and f"{checks[exceptions]:.1e}".replace("e-0", "e-") == bound
    assert exceptions == 0 or checks[0] > float(bound)


def test_performance_numbers_come_from_the_benchmark_results():
    results = (ROOT / "benchmarks" / "results.md").read_text(encoding="utf-8")
    summary = section((DOCS / "performance.md").read_text(encoding="utf-8"), "Summary of the last run")
    date = re.search(r"\((\d{4}-\d\d-\d\d),", summary).group(1)
    assert results.startswith("# femcapsule benchmarks\n\nRun " + date)
    quoted = []
    for row in table_rows(summary):
        quoted += re.findall(r"\d+(?:\.\d+)?(?: ?ms| s|x| points/s)", row[1])
    assert len(quoted) >= 20
    for number in quoted:
        assert number in results, number
