"""Writing results: atomic file replacement, output directories, CSV tables.

Nothing a user wrote is lost: every file is written to a temporary file in the destination
directory and moved into place with ``os.replace`` (atomic on POSIX), so a crash or a full disk
leaves either the old file or the new one, never half of one.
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


@contextlib.contextmanager
def atomic_path(path, suffix: str | None = None):
    """Yield a temporary path beside ``path``; on success it replaces ``path`` atomically.

    On an exception the temporary file is removed and ``path`` is left as it was.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix or path.suffix or ".tmp", dir=path.parent or ".")
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_text(path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (UTF-8)."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def atomic_write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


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
