"""``--set key.path=value``: assignments applied to the raw (unvalidated) mapping of a config.

The key path is split at dots; a list item is named by its index (negative indices count from the end); missing
mappings on the way are created. The value is parsed as YAML (:func:`ilcrun.config.safe_yaml.parse_yaml`, with its
limits). :func:`override_for` finds the assignment responsible for a failing field, so that error lines can say
``FILE (--set KEY)``.
"""

from __future__ import annotations

from typing import Any

from pydantic import ValidationError

from ilcrun.config.safe_yaml import parse_yaml
from ilcrun.errors import ConfigError


def clip(text: str, n: int = 100) -> str:
    """A --set as the error line names it: at most n characters."""
    return text if len(text) <= n else text[: n - 3] + "..."


def apply_override(raw: dict, assignment: str, source: str = "--set") -> None:
    """Apply ``key.path=value`` to the raw (unvalidated) mapping; list items by index."""
    if "=" not in assignment:
        raise ConfigError(f"{source}: {assignment!r}: expected key.path=value")
    key, _, value_text = assignment.partition("=")
    key = key.strip()
    if not key:
        raise ConfigError(f"{source}: {assignment!r}: empty key path")
    value = parse_yaml(value_text, f"{source} {key}")
    parts = key.split(".")
    cur: Any = raw
    for i, part in enumerate(parts):
        last = i == len(parts) - 1
        where = ".".join(parts[: i + 1])
        if isinstance(cur, list):
            try:
                idx = int(part)
            except ValueError:
                raise ConfigError(f"{source}: {where}: '{part}' is not a list index") from None
            if not -len(cur) <= idx < len(cur):
                raise ConfigError(f"{source}: {where}: index {idx} out of range (list has {len(cur)} items)")
            if last:
                cur[idx] = value
            else:
                cur = cur[idx]
        elif isinstance(cur, dict):
            if last:
                cur[part] = value
            else:
                if part not in cur or cur[part] is None:
                    cur[part] = {}
                cur = cur[part]
        else:
            raise ConfigError(f"{source}: {where}: cannot set a field inside a {type(cur).__name__} value")


def override_for(err: ValidationError | list, overrides: list[str]) -> str | None:
    """The last --set whose key path is the failing field (a ValidationError or a path), inside it, or contains it."""
    loc = err if isinstance(err, list) else err.errors()[0]["loc"]
    loc = [str(x) for x in loc if not (isinstance(x, str) and x.startswith("function-"))]
    for ov in reversed(overrides):
        key = ov.partition("=")[0].strip().split(".")
        n = min(len(key), len(loc))
        if n and key[:n] == loc[:n]:
            return ov
    return None

