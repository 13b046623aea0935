"""Reading config and sweep files safely: bounded size, regular files only, ``yaml.safe_load`` with limits.

:func:`read_text_file` reads at most :data:`MAX_FILE_BYTES` bytes of a regular file (devices, FIFOs and sockets are
refused before they are opened) as UTF-8. :func:`parse_yaml` composes the YAML node graph and checks it before
anything is constructed: duplicate keys (both lines named), recursive aliases, nesting beyond :data:`MAX_YAML_DEPTH`
levels and more than :data:`MAX_YAML_NODES` values after alias expansion (an alias bomb). Every failure is one
ConfigError line naming the file (and the line, for YAML errors).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import yaml

from ilcrun.errors import ConfigError

#: limits on what a config, sweep file or --set value may hold (a config is a few kB)
MAX_FILE_BYTES = 1 << 20         # bytes of a config or sweep file
MAX_YAML_NODES = 200_000         # YAML nodes after alias expansion (an alias bomb expands to billions)
MAX_YAML_DEPTH = 64              # nesting of mappings and lists


def _check_nodes(root: yaml.Node, source: str, loader: yaml.SafeLoader) -> None:
    """Duplicate keys (both lines named), recursive aliases, nesting depth and the size after alias expansion.

    Works on the composed node graph (aliases are shared node objects), iteratively, in time linear in the
    number of distinct nodes, before anything is constructed or validated."""
    size: dict[int, int] = {}
    stack: list[tuple[yaml.Node, int, str, bool]] = [(root, 1, "", False)]
    on_path: set[int] = set()
    while stack:
        node, depth, path, leaving = stack.pop()
        nid = id(node)
        if leaving:
            on_path.discard(nid)
            kids = _children(node)
            size[nid] = 1 + sum(size[id(c)] for c in kids)
            if size[nid] > MAX_YAML_NODES:
                raise ConfigError(
                    f"{source}: {_short(path) or '(top level)'}: expands (through aliases) to more than "
                    f"{MAX_YAML_NODES} "
                    "YAML values; a file holds at most that many"
                )
            continue
        if nid in size:
            continue
        if nid in on_path:
            raise ConfigError(
                f"{source}: {_short(path) or '(top level)'}: a recursive alias (the value contains itself) at "
                f"line {node.start_mark.line + 1}"
            )
        if depth > MAX_YAML_DEPTH:
            raise ConfigError(f"{source}: {_short(path)}: nested more than {MAX_YAML_DEPTH} levels deep (line "
                              f"{node.start_mark.line + 1})")
        if isinstance(node, yaml.MappingNode):
            seen: dict[Any, int] = {}
            for k, _ in node.value:
                if not isinstance(k, yaml.ScalarNode) or k.tag == "tag:yaml.org,2002:merge":
                    continue
                key = _scalar_key(k, loader)
                line = k.start_mark.line + 1
                if key in seen:
                    where = f"{path}.{k.value}" if path else str(k.value)
                    raise ConfigError(f"{source}: {where}: duplicate key at line {line} (first at line {seen[key]}); "
                                      "each key may appear once in a mapping")
                seen[key] = line
        on_path.add(nid)
        stack.append((node, depth, path, True))
        if isinstance(node, yaml.MappingNode):
            for k, v in node.value:
                kp = str(k.value) if isinstance(k, yaml.ScalarNode) else "?"
                stack.append((k, depth + 1, path, False))
                stack.append((v, depth + 1, f"{path}.{kp}" if path else kp, False))
        elif isinstance(node, yaml.SequenceNode):
            for i, v in enumerate(node.value):
                stack.append((v, depth + 1, f"{path}.{i}" if path else str(i), False))


def _short(path: str) -> str:
    return path if len(path) <= 60 else path[:57] + "..."


def _children(node: yaml.Node) -> list:
    if isinstance(node, yaml.MappingNode):
        return [x for kv in node.value for x in kv]
    if isinstance(node, yaml.SequenceNode):
        return list(node.value)
    return []


def _scalar_key(k: yaml.ScalarNode, loader: yaml.SafeLoader) -> Any:
    """What a scalar key constructs to (1 and 1.0 are the same key of a mapping), else its text."""
    try:
        v = loader.construct_object(k)
        hash(v)
        return v
    except Exception:  # noqa: BLE001 - an unusual scalar: compare by tag and text
        return (k.tag, k.value)


def parse_yaml(text: str, source: str) -> Any:
    """``yaml.safe_load`` with one-line errors and limits: duplicate keys rejected (both lines named), aliases may
    not expand beyond :data:`MAX_YAML_NODES` values, nesting beyond :data:`MAX_YAML_DEPTH` levels."""
    try:
        loader = yaml.SafeLoader(text)
        try:
            node = loader.get_single_node()
            if node is None:
                return None
            _check_nodes(node, source, loader)
            return loader.construct_document(node)
        finally:
            loader.dispose()
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark is not None else "unknown position"
        problem = " ".join(str(exc.problem or exc.context or exc.__class__.__name__).split())
        raise ConfigError(f"{source}: YAML syntax error at {where}: {problem}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{source}: YAML error: {' '.join(str(exc).split())}") from None
    except RecursionError:
        raise ConfigError(f"{source}: YAML nested too deeply (at most {MAX_YAML_DEPTH} levels)") from None


def read_text_file(path: str | Path, limit: int | None = None) -> str:
    """The text of a config or sweep file, or one ConfigError line saying why it cannot be read: only regular files
    (a device, FIFO or socket is refused before it is opened) of at most ``limit`` bytes (:data:`MAX_FILE_BYTES`)."""
    import stat

    source = str(path)
    limit = MAX_FILE_BYTES if limit is None else limit
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise ConfigError(f"{source}: file not found") from None
    except (PermissionError, NotADirectoryError, OSError) as exc:
        raise ConfigError(f"{source}: cannot read: {exc.__class__.__name__}") from None
    if stat.S_ISDIR(st.st_mode):
        raise ConfigError(f"{source}: cannot read: IsADirectoryError")
    if not stat.S_ISREG(st.st_mode):
        kind = ("character device" if stat.S_ISCHR(st.st_mode) else "block device" if stat.S_ISBLK(st.st_mode)
                else "FIFO" if stat.S_ISFIFO(st.st_mode) else "socket" if stat.S_ISSOCK(st.st_mode) else "special file")
        raise ConfigError(f"{source}: is a {kind}, not a regular file")
    if st.st_size > limit:
        raise ConfigError(f"{source}: the file has {st.st_size} bytes; at most {limit} are read")
    try:
        with open(path, "rb") as fh:
            data = fh.read(limit + 1)
    except (IsADirectoryError, PermissionError, OSError) as exc:
        raise ConfigError(f"{source}: cannot read: {exc.__class__.__name__}") from None
    if len(data) > limit:  # grew while being read
        raise ConfigError(f"{source}: the file has more than {limit} bytes; at most {limit} are read")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{source}: {not_text(data, exc)}") from None


HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


def not_text(data: bytes, exc: UnicodeDecodeError) -> str:
    """Why bytes that do not decode as UTF-8 are no text file: an HDF5 file (an ilcrun result or sweep file, given
    where a YAML or URDF text is read) or another binary file, with the first offending byte's offset."""
    if data.startswith(HDF5_SIGNATURE):
        return ("is an HDF5 file (an ilcrun result or sweep file?), not a text file; this takes a YAML config (or a "
                "URDF where one is asked for)")
    return f"is not UTF-8 text (byte 0x{data[exc.start]:02x} at offset {exc.start}): a binary file?"
