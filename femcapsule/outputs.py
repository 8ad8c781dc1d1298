"""Writing results: atomic file replacement, output directories, CSV and JSON text.

Nothing a user wrote is lost: every file is written to a temporary file in the destination
directory, flushed to disk (``fsync``) and moved into place with ``os.replace`` (atomic on
POSIX), so a crash, a power cut or a full disk leaves either the old file or the new one, never
half of one. :func:`atomic_write_all` is the one implementation; the other writers call it.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import tempfile
from pathlib import Path

from .errors import SceneError


def _umask_mode() -> int:
    # mkstemp makes 0600 files; give the result the mode a plain open() would
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def _fsync(path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _temporary(path: Path, suffix: str) -> Path:
    """A fresh hidden temporary file ``.<name>.<random><suffix>`` beside ``path``."""
    directory = path.parent if str(path.parent) else Path(".")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=directory)
    os.close(fd)
    return Path(tmp)


def _commit(temps) -> None:
    """Flush every (temporary, destination) pair to disk, then move them all into place."""
    mode = _umask_mode()
    for tmp, _ in temps:
        _fsync(tmp)
        os.chmod(tmp, mode)
    for tmp, path in temps:
        os.replace(tmp, path)
    for directory in {path.parent for _, path in temps}:
        with contextlib.suppress(OSError):   # not every file system lets a directory be flushed
            _fsync(directory if str(directory) else ".")


def _discard(temps) -> None:
    for tmp, _ in temps:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)


def atomic_write_all(jobs, suffix: str = ".tmp") -> list[Path]:
    """Write several files all-or-nothing, each atomically: the one implementation of atomic writes.

    Parameters
    ----------
    jobs : iterable of (path, write) pairs
        ``write(tmp_path)`` must create the file's full content at ``tmp_path``, a fresh
        temporary file in the destination's directory (hidden name ``.<name>.<random><suffix>``).
    suffix : str
        Suffix of the temporary names (writers that pick a format from the name need the
        destination's, e.g. ".png").

    Every temporary is written and flushed to disk (``fsync``) first; only when all succeeded are
    they moved into place with ``os.replace`` and their directory is flushed. On any exception,
    Ctrl-C included, every temporary is removed and the destination files are left exactly as
    they were. Returns the destination paths.
    """
    temps: list[tuple[Path, Path]] = []
    try:
        for path, write in jobs:
            path = Path(path)
            temps.append((_temporary(path, suffix), path))
            write(temps[-1][0])
        _commit(temps)
    except BaseException:
        _discard(temps)
        raise
    return [path for _, path in temps]


@contextlib.contextmanager
def atomic_path(path, suffix: str | None = None):
    """Yield a temporary path beside ``path``; when the block succeeds it replaces ``path``
    atomically, as :func:`atomic_write_all` does. On an exception the temporary file is removed
    and ``path`` is left as it was."""
    path = Path(path)
    temps = [(_temporary(path, suffix or path.suffix or ".tmp"), path)]
    try:
        yield temps[0][0]
        _commit(temps)
    except BaseException:
        _discard(temps)
        raise


def atomic_write_text(path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (UTF-8)."""
    return atomic_write_all([(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))])[0]


def atomic_write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically."""
    return atomic_write_all([(path, lambda tmp: tmp.write_bytes(data))])[0]


def ensure_output_dir(directory, key: str = "--out") -> Path:
    """Create ``directory`` if needed and check it is writable, before any computation.

    Raises SceneError naming ``key`` when it is a file, cannot be created, or is read-only.
    """
    d = Path(directory)
    if d.exists() and not d.is_dir():
        raise SceneError(f"{key}: {str(d)!r} exists and is not a directory", key)
    try:
        d.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".femcapsule-write-test.", dir=d)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise SceneError(f"{key}: output directory {str(d)!r} is not writable ({exc.strerror})", key) from None
    return d


def ensure_parent_writable(path, key: str) -> Path:
    """Check the directory that will hold output file ``path`` exists and is writable."""
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise SceneError(f"{key}: directory {str(parent)!r} of output file {p.name!r} does not exist", key)
    if not os.access(parent, os.W_OK):
        raise SceneError(f"{key}: directory {str(parent)!r} is not writable", key)
    return p


def csv_text(columns: dict) -> str:
    """A CSV document from ``{name: sequence}`` (equal lengths); floats written with repr precision."""
    names = list(columns)
    rows = zip(*(columns[n] for n in names))
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(names)
    for row in rows:
        writer.writerow([_cell(v) for v in row])
    return buf.getvalue()


def _cell(v):
    if isinstance(v, float) or hasattr(v, "dtype") and getattr(v.dtype, "kind", "") == "f":
        return repr(float(v))
    return v.item() if hasattr(v, "item") else v


def json_text(document) -> str:
    """JSON with no NaN or infinity (a ValueError if one slipped through: a bug, never output)."""
    return json.dumps(document, indent=2, allow_nan=False, default=_json_default) + "\n"


def _json_default(obj):
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")
