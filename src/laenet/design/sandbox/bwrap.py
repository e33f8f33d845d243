"""The bubblewrap command line of an isolated child (:mod:`laenet.design.sandbox.isolation`): what is bound read-only
(the interpreter, its packages, the system libraries), the private ``/tmp``, the one writable folder, and
the checks that a usable bubblewrap is installed."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

from laenet.errors import LaenetError

SANDBOX_UID = 65534  # the host uid (and gid) of a child when laenet runs as root ("nobody")
BWRAP_PACKAGE = "bubblewrap"
INSTALL_HINT = f"install {BWRAP_PACKAGE} 0.8 or newer (Debian/Ubuntu: apt-get install {BWRAP_PACKAGE})"
MIN_BWRAP = (0, 8)  # --disable-userns and --size
SYSTEM_DIRS = ("/usr", "/bin", "/sbin", "/lib", "/lib32", "/lib64", "/libx32")
SYSTEM_FILES = ("/etc/ld.so.cache",)
MAX_TMP_FILES = 4096  # files and folders in the private /tmp
CHILD_ENV = {
    "PATH": "/usr/local/bin:/usr/bin:/bin",
    "HOME": "/tmp",
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "LC_ALL": "C.UTF-8",
}
TMP_STAGE = "tmp"  # the staged private /tmp of a child started as root


@lru_cache(maxsize=1)
def _python_paths() -> tuple[str, ...]:
    """The folders this interpreter and its packages live in: its prefixes and the ``sys.path`` that an
    isolated-mode child (``-I``: no ``PYTHONPATH``, no current folder) of it gets."""
    probe = subprocess.run(
        [sys.executable, "-I", "-c", "import json, sys; print(json.dumps(sys.path))"],
        capture_output=True,
        text=True,
        timeout=60,
        env=dict(CHILD_ENV),
        check=True,
    )
    paths = [sys.prefix, sys.base_prefix, *json.loads(probe.stdout), os.path.dirname(os.path.realpath(sys.executable))]
    folders = {os.path.realpath(p) for p in paths if p and os.path.isdir(p)} | {sys.prefix}
    return tuple(sorted(p for p in folders if not any(p.startswith(q.rstrip("/") + "/") for q in folders)))


def _system_args() -> list[str]:
    """Read-only binds of the system folders (top-level symlinks kept as symlinks), skipping missing ones."""
    args: list[str] = []
    for path in (*SYSTEM_DIRS, *SYSTEM_FILES):
        if os.path.islink(path) and os.path.dirname(path) == "/":
            args += ["--symlink", os.readlink(path), path]
        elif os.path.exists(path):
            args += ["--ro-bind", path, path]
    return args


def bwrap_version(bwrap: str) -> tuple[int, ...] | None:
    try:
        out = subprocess.run([bwrap, "--version"], capture_output=True, text=True, timeout=30, env={}).stdout
    except (OSError, subprocess.TimeoutExpired):
        return None
    match = re.search(r"(\d+)\.(\d+)(?:\.(\d+))?", out)
    return tuple(int(g) for g in match.groups() if g is not None) if match else None


def as_root() -> bool:
    return os.geteuid() == 0


@dataclass(frozen=True)
class Plan:
    """How to start one child: the command after the launcher, the launcher's spec, and the binds it stages."""

    command: list[str]
    spec: dict[str, Any]


def bwrap_plan(writable: Path | None, tmp_mb: int, stage: Path | None) -> Plan:
    """The ``bwrap`` prefix (namespaces, a private ``/tmp`` of ``tmp_mb``, the read-only system and
    interpreter, ``writable``) and, when ``stage`` is given (root), the binds the launcher stages there."""
    bwrap = shutil.which("bwrap")
    if bwrap is None:
        raise LaenetError(f"bubblewrap (bwrap) is not installed; {INSTALL_HINT}")
    args = [
        bwrap,
        "--unshare-all",
        "--unshare-user",
        "--disable-userns",
        "--unshare-cgroup-try",
        "--uid",
        str(SANDBOX_UID),
        "--gid",
        str(SANDBOX_UID),
        "--cap-drop",
        "ALL",
        "--new-session",
        "--die-with-parent",
        "--hostname",
        "laenet-sandbox",
        "--clearenv",
    ]
    for name, value in CHILD_ENV.items():
        args += ["--setenv", name, value]
    # the private /tmp first, so that an interpreter or a run folder below /tmp is bound on top of it; as
    # root a tmpfs of the launcher's with a file count limit too, else bubblewrap's of a size only
    if stage is None:
        args += ["--size", str(tmp_mb << 20), "--tmpfs", "/tmp"]
    else:
        args += ["--bind", str(stage / TMP_STAGE), "/tmp"]
    args += _system_args()
    binds: list[tuple[str, str]] = []

    def source(path: str) -> str:
        if stage is None:
            return path
        binds.append((path, str(len(binds))))
        return str(stage / binds[-1][1])

    for path in _python_paths():
        args += ["--ro-bind", source(path), path]
    args += ["--proc", "/proc", "--dev", "/dev"]
    if writable is not None:
        args += ["--bind", source(str(writable)), str(writable), "--chdir", str(writable)]
    else:
        args += ["--chdir", "/tmp"]
    tmp = {"size": tmp_mb << 20, "files": MAX_TMP_FILES, "uid": SANDBOX_UID}
    return Plan(args + ["--"], {"stage": None if stage is None else str(stage), "binds": binds, "tmp": tmp})
