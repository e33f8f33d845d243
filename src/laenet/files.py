"""Files of the user and of runs: bounded, strict reading of input files; atomic writes of outputs.

Every input file (scenario, VLM table, reward, insights) is read by :func:`read_text_file`: at most
:data:`MAX_INPUT_BYTES`, UTF-8 only.  YAML goes through :func:`parse_yaml`, which refuses duplicate keys and
aliases (an alias "bomb" of a few KB expands to millions of nodes) and caps the number of values.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import yaml

from laenet.errors import LaenetError

MAX_INPUT_BYTES = 10 * 1024 * 1024
MAX_YAML_EVENTS = 100_000


def read_text_file(path: Path, source: str | None = None, max_bytes: int = MAX_INPUT_BYTES) -> str:
    """The text of a user's input file; a :class:`LaenetError` naming ``source`` (default: the path) if it is
    missing, unreadable, larger than ``max_bytes`` (default :data:`MAX_INPUT_BYTES`) or not UTF-8."""
    source = source or str(path)
    try:
        with open(path, "rb") as handle:
            data = handle.read(max_bytes + 1)
    except OSError as exc:
        raise LaenetError(f"{source}: cannot read file ({exc.strerror or exc})") from None
    if len(data) > max_bytes:
        raise LaenetError(f"{source}: file larger than {_size(max_bytes)}; input files are capped at that size")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise LaenetError(
            f"{source}: not a UTF-8 text file (byte 0x{data[exc.start]:02x} at offset {exc.start})"
        ) from None


def _size(n: int) -> str:
    """``n`` bytes as ``10 MB`` or ``256 KB`` (binary units)."""
    return f"{n >> 20} MB" if n >= 1 << 20 and n % (1 << 20) == 0 else f"{n >> 10} KB"


_Base: type = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


class StrictLoader(_Base):
    """YAML's safe loader refusing duplicate keys (the last one would silently win)."""

    def construct_mapping(self, node: yaml.Node, deep: bool = False) -> dict[Any, Any]:
        if not isinstance(node, yaml.MappingNode):
            raise yaml.constructor.ConstructorError(None, None, f"expected a mapping, found {node.id}", node.start_mark)
        mapping: dict[Any, Any] = {}
        for key_node, value_node in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                raise yaml.constructor.ConstructorError(
                    None, None, "YAML merge keys (<<) are not accepted", key_node.start_mark
                )
            key = self.construct_object(key_node, deep=True)
            try:
                duplicate = key in mapping
            except TypeError:
                raise yaml.constructor.ConstructorError(
                    None, None, "a mapping key must be a plain value", key_node.start_mark
                ) from None
            if duplicate:
                raise yaml.constructor.ConstructorError(None, None, f"duplicate key '{key}'", key_node.start_mark)
            mapping[key] = self.construct_object(value_node, deep=deep)
        return mapping


def _check_events(text: str, source: str) -> None:
    """One pass over the parser's events, before any node is built: no alias, at most
    :data:`MAX_YAML_EVENTS` values (so a hostile document fails in well under a second, in little memory)."""
    parser = _Base(text)
    try:
        count = 0
        while parser.check_event():
            event = parser.get_event()
            if isinstance(event, yaml.AliasEvent):
                raise LaenetError(
                    f"{source}: line {event.start_mark.line + 1}: YAML aliases (*{event.anchor}) are "
                    "not accepted; write the value out"
                )
            count += 1
            if count > MAX_YAML_EVENTS:
                raise LaenetError(
                    f"{source}: line {event.start_mark.line + 1}: more than {MAX_YAML_EVENTS} YAML values in one file"
                )
    finally:
        parser.dispose()


def parse_yaml(text: str, source: str) -> Any:
    """The one document in ``text`` (:func:`_check_events`, :class:`StrictLoader`); a :class:`LaenetError`
    names ``source``, the line and the problem."""
    try:
        _check_events(text, source)
        loader = StrictLoader(text)
        try:
            return loader.get_single_data()
        finally:
            loader.dispose()
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}" if mark is not None else "file"
        problem = getattr(exc, "problem", None) or "malformed YAML"
        if isinstance(exc, yaml.constructor.ConstructorError):
            raise LaenetError(f"{source}: {where}: {problem}") from None
        raise LaenetError(f"{source}: {where}: malformed YAML ({problem})") from None
    except RecursionError:
        raise LaenetError(f"{source}: YAML nested too deeply") from None


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``path`` via a temporary file in the same folder and a rename: readers never see half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as handle:
        handle.write(data)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)


def atomic_write_text(path: Path, text: str) -> None:
    """:func:`atomic_write_bytes` for UTF-8 text."""
    atomic_write_bytes(path, text.encode("utf-8"))
