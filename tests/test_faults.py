"""Faults: crashes mid-write, unwritable output locations, sweeps killed mid-run.

* ``outputs.atomic_write_text`` never leaves a half-written file: a write that fails after
  writing part of the data (disk full, Ctrl-C) or a failing rename leaves the old file intact and
  no temporary file behind; a process killed with SIGKILL mid-write leaves the old file intact.
* ``femcapsule run --out`` on a location that cannot be a directory fails with one ``error:``
  line (exit 2) *before* any computation (``solve`` is never called).
* a sweep killed (SIGKILL) after some batches, or during a torn write, keeps only complete rows
  and resumes to exactly the table of an uninterrupted run.
"""

from __future__ import annotations

import csv
import errno
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from femcapsule import outputs
from femcapsule.cli import main

from .conftest import RED_CELL_TOML as SCENE  # the fluid red cell: cmc solves it in milliseconds


def _listing(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir())


# ---- atomic writes ---------------------------------------------------------------------------
def _half_then_fail(exc):
    """A Path.write_text replacement that writes half of the text, then raises ``exc``."""
    real = Path.write_text

    def write_text(self, data, *args, **kwargs):
        real(self, data[: len(data) // 2], *args, **kwargs)
        raise exc

    return write_text


@pytest.mark.parametrize("exc", [OSError(errno.ENOSPC, "No space left on device"), KeyboardInterrupt()],
                         ids=["disk-full", "ctrl-c"])
def test_crash_mid_write_keeps_the_old_file_and_no_temporary(tmp_path, monkeypatch, exc):
    target = tmp_path / "summary.json"
    target.write_text("old content\n")
    monkeypatch.setattr(Path, "write_text", _half_then_fail(exc))
    with pytest.raises(type(exc)):
        outputs.atomic_write_text(target, "new content " * 1000)
    monkeypatch.undo()
    assert target.read_text() == "old content\n"
    assert _listing(tmp_path) == ["summary.json"]


def test_crash_mid_write_of_a_new_file_leaves_nothing(tmp_path, monkeypatch):
    monkeypatch.setattr(Path, "write_text", _half_then_fail(OSError(errno.EIO, "I/O error")))
    with pytest.raises(OSError):
        outputs.atomic_write_text(tmp_path / "profile.csv", "a,b\n1,2\n" * 100)
    monkeypatch.undo()
    assert _listing(tmp_path) == []


def test_failed_rename_keeps_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    target = tmp_path / "profile.csv"
    target.write_text("old\n")

    def failing_replace(src, dst):
        raise OSError(errno.EXDEV, "Invalid cross-device link")

    monkeypatch.setattr(outputs.os, "replace", failing_replace)
    with pytest.raises(OSError):
        outputs.atomic_write_text(target, "new\n")
    monkeypatch.undo()
    assert target.read_text() == "old\n"
    assert _listing(tmp_path) == ["profile.csv"]


def test_completed_write_replaces_the_file_whole(tmp_path):
    target = tmp_path / "summary.json"
    target.write_text("old\n")
    text = "x" * 100_000 + "\n"
    outputs.atomic_write_text(target, text)
    assert target.read_text() == text
    assert _listing(tmp_path) == ["summary.json"]


def test_sigkill_mid_write_keeps_the_old_file(tmp_path):
    """A real crash: the process dies (SIGKILL) after writing half the temporary file.

    The target keeps its old content. The temporary file (``.summary.json.*``) cannot be removed
    by a killed process and stays behind; it is hidden and never mistaken for the output.
    """
    target = tmp_path / "summary.json"
    target.write_text("old content\n")
    script = textwrap.dedent(f"""
        import os, signal
        from pathlib import Path
        from femcapsule import outputs
        real = Path.write_text
        def write_text(self, data, *args, **kwargs):
            real(self, data[: len(data) // 2], *args, **kwargs)
            os.kill(os.getpid(), signal.SIGKILL)
        Path.write_text = write_text
        outputs.atomic_write_text({str(target)!r}, "new content " * 1000)
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    assert target.read_text() == "old content\n"
    leftovers = [n for n in _listing(tmp_path) if n != "summary.json"]
    assert all(n.startswith(".summary.json.") for n in leftovers), leftovers


# ---- unwritable output locations fail before any computation ------------------------------------
@pytest.fixture
def no_solve(monkeypatch):
    """Record calls of femcapsule.solve.solve (the CLI imports it at call time)."""
    import importlib

    # the package attribute femcapsule.solve is the function; the module is in sys.modules
    solve_module = importlib.import_module("femcapsule.solve")
    calls = []

    def recording_solve(*args, **kwargs):
        calls.append(args)
        raise AssertionError("solve() called before the output location was checked")

    monkeypatch.setattr(solve_module, "solve", recording_solve)
    return calls


def _run_fails_before_computing(capsys, no_solve, scene_path, out):
    status = main(["run", str(scene_path), "--out", str(out)])
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert status == 2
    assert no_solve == [], "computation started before the output location was checked"
    assert len(lines) == 1 and lines[0].startswith("error:"), captured.err
    assert "internal error" not in lines[0] and "--out" in lines[0], lines[0]
    return lines[0]


@pytest.fixture
def scene_file(tmp_path):
    path = tmp_path / "scene.toml"
    path.write_text(SCENE)
    return path


def test_run_out_under_a_regular_file(tmp_path, capsys, no_solve, scene_file):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory\n")
    _run_fails_before_computing(capsys, no_solve, scene_file, blocker / "results")
    assert blocker.read_text() == "not a directory\n"


def test_run_out_is_a_regular_file(tmp_path, capsys, no_solve, scene_file):
    blocker = tmp_path / "a_file"
    blocker.write_text("keep me\n")
    line = _run_fails_before_computing(capsys, no_solve, scene_file, blocker)
    assert "not a directory" in line
    assert blocker.read_text() == "keep me\n"


@pytest.mark.parametrize("base", ["/proc", "/sys"])
def test_run_out_on_a_pseudo_or_read_only_file_system(capsys, no_solve, scene_file, base):
    """/proc refuses new directories (ENOENT) and /sys is read-only in containers (EPERM/EROFS):
    both refuse root too, unlike permission bits. The skips below are environment guards (a
    machine without /proc or /sys, or with them writable), never taken on Linux CI machines."""
    if not os.path.isdir(base):
        pytest.skip(f"{base} not available")
    target = Path(base) / "femcapsule-test-output"
    if target.exists():
        pytest.skip(f"{target} exists")
    try:
        target.mkdir()
    except OSError:
        pass
    else:  # a writable /sys: nothing to test here
        target.rmdir()
        pytest.skip(f"{base} is writable here")
    _run_fails_before_computing(capsys, no_solve, scene_file, target)


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0,
                    reason="root ignores permission bits (CI runs as root); the /proc, /sys and "
                           "file-as-parent variants cover unwritable locations there")
def test_run_out_in_a_read_only_directory(tmp_path, capsys, no_solve, scene_file):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    try:
        _run_fails_before_computing(capsys, no_solve, scene_file, locked / "results")
        _run_fails_before_computing(capsys, no_solve, scene_file, locked)
    finally:
        locked.chmod(0o755)


@pytest.mark.parametrize("key,name", [("mesh", "no/such/dir/capsule.vtu"), ("png", "no/such/dir/capsule.png")])
def test_output_file_in_a_missing_subdirectory_fails_before_computing(tmp_path, capsys, no_solve, key, name):
    """[output] file names are checked with --out before solving (until 4784a34 the CLI computed,
    wrote summary.json and profile.csv, then died with "internal error (FileNotFoundError ...)")."""
    scene = tmp_path / "scene.toml"
    scene.write_text(SCENE + f'[output]\n{key} = "{name}"\n')
    out = tmp_path / "out"
    status = main(["run", str(scene), "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(err) == 1 and err[0].startswith("error:")
    assert "internal error" not in err[0], err[0]
    assert no_solve == [], "computation started before the output file locations were checked"


# ---- sweeps killed mid-run ---------------------------------------------------------------------
SWEEP = SCENE + """
[sweep]
output = "results.csv"
method = "cmc"
chunk = 1
grid = { volume = {start = "118 um^3", stop = "132 um^3", num = 4}, "contact.diameter" = {start = "2 um", stop = "4 um", num = 5} }
"""
SWEEP_POINTS = 20


def _sweep_module():
    return pytest.importorskip("femcapsule.sweep")


def _write_sweep(directory: Path) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / "sweep.toml"
    path.write_text(SWEEP)
    return path


def _table_lines(path: Path) -> list[str]:
    return path.read_text(encoding="utf-8").splitlines(keepends=True)


def _assert_complete_rows(path: Path, columns) -> int:
    """Every line of the CSV is a complete row (right number of cells, newline-terminated)."""
    lines = _table_lines(path)
    assert lines and all(line.endswith("\n") for line in lines), "a partial line in the table"
    rows = list(csv.reader(lines))
    assert rows[0] == list(columns)
    assert all(len(r) == len(columns) for r in rows[1:])
    return len(rows) - 1


def _reference_table(tmp_path_factory):
    sweep = _sweep_module()
    path = _write_sweep(tmp_path_factory.mktemp("uninterrupted"))
    out = sweep.run_sweep(path, workers=1, resume=False, progress=False)
    return sweep.read_table(out)


def _kill_script(sweep_path: Path, torn: bool, after_batches: int) -> str:
    """A sweep run that SIGKILLs itself after ``after_batches`` durable batches (or, torn=True,
    in the middle of writing the next one: half the bytes reach the file)."""
    return textwrap.dedent(f"""
        import os, signal
        from femcapsule import sweep
        done = []
        def on_batch(ids):
            done.append(ids)
            if len(done) == {after_batches} and not {torn}:
                os.kill(os.getpid(), signal.SIGKILL)
        if {torn}:
            real_write = os.write
            def torn_write(fd, data):
                if len(done) == {after_batches}:
                    real_write(fd, data[: max(1, len(data) // 2)])
                    os.kill(os.getpid(), signal.SIGKILL)
                return real_write(fd, data)
            sweep.table.os.write = torn_write  # the os.write the result table appends with
        sweep.run_sweep({str(sweep_path)!r}, workers=1, resume=False, progress=False, on_batch=on_batch)
    """)


@pytest.mark.parametrize("torn", [False, True], ids=["killed-between-batches", "killed-mid-write"])
def test_sweep_killed_keeps_finished_rows_and_resumes_to_the_same_table(tmp_path, tmp_path_factory, torn):
    sweep = _sweep_module()
    reference = _reference_table(tmp_path_factory)
    path = _write_sweep(tmp_path / "killed")
    out = path.parent / "results.csv"
    proc = subprocess.run([sys.executable, "-c", _kill_script(path, torn, after_batches=7)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    if torn:
        text = out.read_text(encoding="utf-8")
        assert not text.endswith("\n"), "the simulated torn write did not reach the file"
    else:
        _assert_complete_rows(out, sweep.COLUMNS)
        points = {row["point_id"] for row in sweep.read_table(out)}
        assert len(points) == 7  # exactly the 7 finished one-point batches
    sweep.run_sweep(path, workers=1, resume=True, progress=False)
    _assert_complete_rows(out, sweep.COLUMNS)
    assert sweep.read_table(out) == reference


@pytest.mark.slow
def test_sweep_parallel_killed_externally_resumes(tmp_path, tmp_path_factory):
    """workers=2 (process pool) killed from outside with SIGKILL while rows are being written."""
    sweep = _sweep_module()
    reference = _reference_table(tmp_path_factory)
    path = _write_sweep(tmp_path / "parallel")
    out = path.parent / "results.csv"
    # slow each point down a little so the kill lands mid-run (cmc points take milliseconds)
    script = textwrap.dedent(f"""
        import time
        from femcapsule import sweep
        real = sweep.solve_chunk
        def slow_chunk(chunk):
            time.sleep(0.3)
            return real(chunk)
        sweep.solve_chunk = slow_chunk
        if __name__ == "__main__":
            sweep.run_sweep({str(path)!r}, workers=2, resume=False, progress=False)
    """)
    runner = tmp_path / "run_sweep_slowly.py"
    runner.write_text(script)
    proc = subprocess.Popen([sys.executable, str(runner)], cwd=tmp_path, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and proc.poll() is None:
            if out.exists() and len(_table_lines(out)) >= 1 + 4:
                break
            time.sleep(0.05)
        assert proc.poll() is None, f"the sweep ended before it could be killed: {proc.stderr.read()}"
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)  # the whole group this test started (pool workers too)
        proc.wait(timeout=30)
        proc.stderr.close()
    _assert_complete_rows(out, sweep.COLUMNS)
    finished = {row["point_id"] for row in sweep.read_table(out)}
    assert 1 <= len(finished) < SWEEP_POINTS
    sweep.run_sweep(path, workers=1, resume=True, progress=False)
    assert sweep.read_table(out) == reference
