"""The TOML text of a generated scene dict (tomllib only reads), for the command-line tests."""

from __future__ import annotations

import json
import math


def toml_text(scene: dict) -> str | None:
    """The TOML document of ``scene``, or None if TOML cannot represent it (None, huge ints...)."""
    if not isinstance(scene, dict) or _not_toml(scene):
        return None
    lines = []
    for table, body in scene.items():
        if isinstance(body, dict):
            lines.append(f"[{_toml_key(table)}]")
            lines += [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in body.items()]
        else:
            lines.insert(0, f"{_toml_key(table)} = {_toml_value(body)}")  # top-level keys first
    return "\n".join(lines) + "\n"


def _toml_key(key) -> str:
    key = str(key)
    if key and all(c.isascii() and (c.isalnum() or c in "_-") for c in key):
        return key
    return json.dumps(key)


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        text = repr(value)
        return text if any(c in text for c in ".en") else text + ".0"
    if isinstance(value, str):
        return json.dumps(value)  # JSON string escapes are valid TOML basic-string escapes
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in value.items()) + "}"
    raise TypeError(f"no TOML form for {type(value).__name__}")


def _not_toml(value) -> bool:
    """Values a TOML document cannot hold (tested through from_dict only)."""
    if value is None:
        return True
    if isinstance(value, int) and not isinstance(value, bool):
        return not -(2**63) <= value < 2**63
    if isinstance(value, (list, tuple)):
        return any(_not_toml(v) for v in value)
    if isinstance(value, dict):
        return any(_not_toml(v) for v in value.values())
    return False
