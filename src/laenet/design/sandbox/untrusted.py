"""Reading what an untrusted child left behind or answered (docs/trust-boundary.md#trust-boundary): regular files
only, bounded, never through a link; answers as plain single-line text and finite numbers."""

from __future__ import annotations

import math
import os
import re
import stat
from pathlib import Path
from typing import Any

from laenet.design.sandbox.bwrap import SANDBOX_UID, as_root
from laenet.errors import LaenetError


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


def finite_number(value: Any) -> float | None:
    """``value`` as a finite float, or None (booleans, non-numbers and integers beyond a float are no numbers)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    try:
        number = float(value)
    except OverflowError:
        return None
    return number if math.isfinite(number) else None
