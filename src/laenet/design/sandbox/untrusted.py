"""Reading what an untrusted child left behind or answered (docs/trust-boundary.md#trust-boundary): regular files
only, bounded, never through a link; answers as plain single-line text and finite numbers; text that is no
valid Unicode (lone surrogates) named as such; JSON from outside parsed strictly (:func:`strict_json`)."""

from __future__ import annotations

import json
import math
import os
import re
import stat
from pathlib import Path
from typing import Any

from laenet.design.sandbox.bwrap import SANDBOX_UID, as_root
from laenet.errors import LaenetError

MAX_JSON_DEPTH = 64


def read_regular_file(path: Path, max_bytes: int) -> bytes | None:
    """The contents of ``path`` if it is a regular file of at most ``max_bytes``, else None: opened without
    following a link and without blocking (a FIFO or a device is refused, not waited on), checked by ``fstat``."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError:
        return None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode) or info.st_size > max_bytes:
            return None
        os.set_blocking(fd, True)
        chunks, total = [], 0
        while total <= max_bytes:
            chunk = os.read(fd, min(1 << 20, max_bytes + 1 - total))
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
        return b"".join(chunks) if total <= max_bytes else None
    finally:
        os.close(fd)


def hand_over(folder: Path) -> None:
    """Make ``folder`` (a run folder) the unprivileged child's when laenet runs as root: the folder and the
    regular files and folders in it change owner; anything else in it is removed first (:func:`sanitise`)."""
    sanitise(folder)
    if not as_root():
        return
    for path in [folder, *folder.rglob("*")]:
        os.chown(path, SANDBOX_UID, SANDBOX_UID, follow_symlinks=False)


def sanitise(folder: Path, max_entries: int = 10_000) -> None:
    """What a child left in ``folder``, made safe to keep: only regular files and folders stay (links,
    FIFOs, sockets and devices are removed), no setuid, setgid or sticky bit and no execute or group/other
    write permission survives.  More than ``max_entries`` entries is a LaenetError."""
    count = 0
    pending = [folder]
    while pending:
        with os.scandir(pending.pop()) as entries:
            for entry in entries:
                count += 1
                if count > max_entries:
                    raise LaenetError(f"the run folder {folder} holds more than {max_entries} files")
                info = entry.stat(follow_symlinks=False)
                if stat.S_ISDIR(info.st_mode):
                    os.chmod(entry.path, 0o755, follow_symlinks=False)
                    pending.append(Path(entry.path))
                elif stat.S_ISREG(info.st_mode):
                    os.chmod(entry.path, 0o644, follow_symlinks=False)
                else:
                    os.unlink(entry.path)
    os.chmod(folder, 0o755)


# -------------------------------------------------------------------------------- validating answers
_CONTROL = re.compile(r"[\x00-\x1f\x7f-\x9f\u061c\u200b-\u200f\u2028-\u202e\u2060-\u2069\ufeff]")


def plain_text(value: Any, limit: int = 300) -> str | None:
    """``value`` as a single line of at most ``limit`` printable characters (control, escape and
    bidirectional characters become spaces), or None if it is no string."""
    if not isinstance(value, str):
        return None
    line = "".join(ch if ch.isprintable() else " " for ch in _CONTROL.sub(" ", value[: limit * 4])).strip()
    return line[:limit]


_SURROGATE = re.compile("[\ud800-\udfff]")  # in a str, every surrogate is a lone one (JSON pairs are joined)


def unicode_problem(text: str) -> str | None:
    """Why ``text`` is no valid Unicode text (a lone surrogate, which no UTF-8 file or request can hold), or None."""
    found = _SURROGATE.search(text)
    if found is None:
        return None
    return (
        f"the answer is no valid Unicode text: a lone surrogate U+{ord(found.group()):04X} at character "
        f"{found.start()} (write plain UTF-8 text)"
    )


def valid_text(text: str) -> str:
    """``text`` with every lone surrogate replaced by U+FFFD, so that it can be written and sent back."""
    return _SURROGATE.sub("\ufffd", text)


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a JSON number")


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"the number {text[:40]} is beyond a float")
    return value


def _deeper_than(value: Any, limit: int) -> bool:
    """Whether the parsed JSON ``value`` nests lists and objects more than ``limit`` levels deep (a walk over
    its containers, not its characters)."""
    pending = [(value, 1)]
    while pending:
        item, depth = pending.pop()
        children = item.values() if isinstance(item, dict) else item if isinstance(item, list) else None
        if children is None:
            continue
        if depth > limit:
            return True
        pending.extend((child, depth + 1) for child in children if isinstance(child, (dict, list)))
    return False


def strict_json(data: bytes) -> Any:
    """``data`` parsed as strict JSON: UTF-8, no ``NaN``/``Infinity`` and no number beyond a float (``1e999``),
    at most :data:`MAX_JSON_DEPTH` levels deep; a ValueError says why not."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"not UTF-8 (byte 0x{data[exc.start]:02x} at offset {exc.start})") from None
    try:
        value = json.loads(text, parse_constant=_reject_constant, parse_float=_finite_float)
    except RecursionError:
        raise ValueError(f"nested more than {MAX_JSON_DEPTH} levels deep") from None
    except ValueError as exc:  # json's errors, an integer of > 4300 digits, a constant or a number refused
        raise ValueError(plain_text(str(exc), 120)) from None
    if _deeper_than(value, MAX_JSON_DEPTH):
        raise ValueError(f"nested more than {MAX_JSON_DEPTH} levels deep")
    return value


def finite_number(value: Any) -> float | None:
    """``value`` as a finite float, or None (booleans, non-numbers and integers beyond a float are no numbers)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    try:
        number = float(value)
    except OverflowError:
        return None
    return number if math.isfinite(number) else None
