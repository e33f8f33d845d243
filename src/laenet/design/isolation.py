"""Running laenet's own child entry points (:mod:`laenet.design.child`) isolated from this machine.

Candidate reward code only ever runs inside such a child, and nothing that comes out of one is trusted
(docs/model.md#trust-boundary).  :class:`Isolation` starts ``python -I -m laenet.design.child TASK FD``:

* under bubblewrap (``mode="bwrap"``): every namespace unshared (user -> uid 65534 with no capabilities,
  network, pid, ipc, uts, cgroup), only the interpreter, the installed packages and the system libraries
  bound read-only (no ``/etc``, no home, no other files of this machine), the candidate's run folder the
  only writable bind, a private ``/tmp``, a new session, killed with its parent;
* in both modes: an environment cleared down to ``PATH``, ``HOME=/tmp`` and one thread per library, the
  task's request as a read-only JSON file, stdout and stderr into a log file of the parent's (the child
  has the descriptors, not the path), a process group of its own that is killed when the child ends, times
  out or is stopped, and the limits of :class:`ChildLimits` that the child sets on itself (hard limits)
  before it runs any candidate code.

The child answers on a pipe: one byte when it is ready (its start-up, importing torch, is not charged to
the candidate), then one JSON object, read with a size cap.  ``mode="none"`` (``--no-isolation``) keeps the
separate process, the cleared environment, the limits and the JSON boundary but not the namespaces: it is
unsafe for code written by a model.
"""

from __future__ import annotations

import json
import os
import selectors
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Literal

from laenet.errors import LaenetError

CHILD_MODULE = "laenet.design.child"
REQUEST_PATH = "/laenet-request.json"  # where a bwrap child sees its request
READY = b"R"
MAX_RESULT_BYTES = 1 << 20  # a child's JSON answer beyond this is not read
EXIT_GRACE_S = 5.0  # how long a child that closed its answer pipe may take to exit before it is killed
MAX_LOG_BYTES = 4096  # the tail of a child's log shown when the child itself fails to start
INSTALL_HINT = "install bubblewrap (Debian/Ubuntu: apt-get install bubblewrap)"
SYSTEM_DIRS = ("/usr", "/bin", "/sbin", "/lib", "/lib32", "/lib64", "/libx32")
SYSTEM_FILES = ("/etc/ld.so.cache",)
CHILD_ENV = {"PATH": "/usr/local/bin:/usr/bin:/bin", "HOME": "/tmp", "OMP_NUM_THREADS": "1",
             "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "LC_ALL": "C.UTF-8"}
Mode = Literal["bwrap", "none"]


@dataclass(frozen=True)
class ChildLimits:
    """What one child may use: wall and CPU time after it is ready, address space it may add to the ready
    process, size of any file it writes, processes (threads) of its user; and the start-up allowance."""

    time_s: float
    memory_mb: int = 1024
    file_mb: int = 64
    processes: int = 64
    startup_s: float = 300.0

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class ChildExit:
    """How a child ended, as the parent saw it, and its answer (parsed JSON, not yet validated)."""

    ready: bool
    timed_out: bool
    returncode: int | None
    answer: Any  # None when the child sent nothing parsable
    answer_problem: str  # why ``answer`` is None ("" when it is not)
    log_tail: str

    def cause(self) -> str:
        """The exit cause in words: exit code, or signal (a bwrap child's signal is its code minus 128)."""
        code = self.returncode
        if code is not None and code < 0:
            return f"signal {signal.Signals(-code).name}"
        if code is not None and code > 128 and code - 128 in signal.valid_signals():
            return f"signal {signal.Signals(code - 128).name}"
        return f"exit code {code}"


def _bind_args(paths: Sequence[str]) -> list[str]:
    """Read-only binds of ``paths`` (symlinks kept as symlinks), skipping those that do not exist."""
    args: list[str] = []
    for path in dict.fromkeys(paths):
        if os.path.islink(path) and os.path.dirname(path) == "/":
            args += ["--symlink", os.readlink(path), path]
        elif os.path.exists(path):
            args += ["--ro-bind", path, path]
    return args


@lru_cache(maxsize=1)
def _python_paths() -> tuple[str, ...]:
    """The folders this interpreter and its packages live in: its prefixes and every entry of ``sys.path``."""
    paths = [sys.prefix, sys.base_prefix, *sys.path, os.path.dirname(os.path.realpath(sys.executable))]
    return tuple(sorted({os.path.realpath(p) for p in paths if p and os.path.isdir(p)} | {sys.prefix}))


def bwrap_command(writable: Sequence[Path], read_only: Sequence[tuple[Path, str]]) -> list[str]:
    """The ``bwrap`` prefix: namespaces, the read-only system, the writable folders, ``read_only`` files
    (``(source, target)``) and nothing else of the file system."""
    bwrap = shutil.which("bwrap")
    if bwrap is None:
        raise LaenetError(f"bubblewrap (bwrap) is not installed; {INSTALL_HINT}")
    args = [bwrap, "--unshare-all", "--unshare-user", "--unshare-cgroup-try", "--uid", "65534", "--gid", "65534",
            "--cap-drop", "ALL", "--new-session", "--die-with-parent", "--hostname", "laenet-sandbox",
            "--clearenv"]
    for name, value in CHILD_ENV.items():
        args += ["--setenv", name, value]
    args += _bind_args([*SYSTEM_DIRS, *SYSTEM_FILES, *_python_paths()])
    args += ["--proc", "/proc", "--dev", "/dev", "--tmpfs", "/tmp"]
    for folder in writable:
        args += ["--bind", str(folder), str(folder)]
    for source, target in read_only:
        args += ["--ro-bind", str(source), target]
    if writable:
        args += ["--chdir", str(writable[0])]
    return args + ["--"]


@lru_cache(maxsize=1)
def bwrap_problem() -> str | None:
    """Why bubblewrap cannot isolate a child here (missing, or no namespaces allowed), or None."""
    if shutil.which("bwrap") is None:
        return "bubblewrap (bwrap) is not installed"
    try:
        probe = subprocess.run([*bwrap_command([], []), sys.executable, "-I", "-c", "pass"],
                               capture_output=True, timeout=60, env={})
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"bubblewrap cannot start ({type(exc).__name__})"
    if probe.returncode != 0:
        first = (probe.stderr.decode("utf-8", "replace").strip().splitlines() or [""])[0][:200]
        return f"bubblewrap cannot create its namespaces here ({first})"
    return None


class Isolation:
    """Starts children in ``mode`` and kills the ones still running on :meth:`close`."""

    def __init__(self, mode: Mode = "bwrap") -> None:
        if mode not in ("bwrap", "none"):
            raise ValueError(f"unknown isolation mode {mode!r}")
        self.mode = mode
        self._running: set[subprocess.Popen[bytes]] = set()
        self._lock = threading.Lock()

    @classmethod
    def require(cls, unsafe_ok: bool = False, why: str = "running code written by a language model") -> Isolation:
        """bubblewrap isolation, or ``mode="none"`` where it cannot run and ``unsafe_ok``; else a LaenetError."""
        problem = bwrap_problem()
        if problem is None:
            return cls("bwrap")
        if unsafe_ok:
            return cls("none")
        raise LaenetError(f"{problem}: it isolates {why}; {INSTALL_HINT}, or pass --no-isolation (unsafe)")

    def run(self, task: str, request: dict[str, Any], limits: ChildLimits, writable: Path | None = None,
            files: Sequence[tuple[Path, str]] = ()) -> ChildExit:
        """Run ``task`` of :mod:`laenet.design.child` on ``request``; ``writable`` is its only writable folder,
        ``files`` are read-only ``(source, name)`` files it finds at ``/name`` (bwrap) or by the request."""
        with tempfile.TemporaryDirectory(prefix="laenet-child-") as private:
            request_file = Path(private) / "request.json"
            log_file = Path(private) / "log.txt"
            if self.mode == "bwrap":
                request_path = REQUEST_PATH
                mapped = {name: f"/{name}" for _, name in files}
                prefix = bwrap_command([writable] if writable else [],
                                       [(request_file, REQUEST_PATH), *((src, f"/{name}") for src, name in files)])
            else:
                request_path = str(request_file)
                mapped = {name: str(src) for src, name in files}
                prefix = []
            request_file.write_text(json.dumps({"task": task, "limits": limits.to_json(), "files": mapped,
                                                "request": request}), encoding="utf-8")
            return self._start(prefix, task, request_path, writable, log_file, limits)

    def _start(self, prefix: list[str], task: str, request_path: str, writable: Path | None, log_file: Path,
               limits: ChildLimits) -> ChildExit:
        read_end, write_end = os.pipe()
        command = [*prefix, sys.executable, "-I", "-m", CHILD_MODULE, task, request_path, str(write_end)]
        with open(log_file, "wb") as log:
            try:
                process = subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=log, stderr=log,
                                           env=dict(CHILD_ENV), cwd=str(writable) if writable else "/",
                                           start_new_session=True, pass_fds=(write_end,))
            finally:
                os.close(write_end)
        with self._lock:
            self._running.add(process)
        try:
            ready, timed_out, data, too_long = _converse(read_end, limits)
            if not timed_out:
                process.wait(EXIT_GRACE_S)  # a child that has answered exits on its own
        except subprocess.TimeoutExpired:
            pass
        finally:
            _kill_group(process)
            process.wait()
            os.close(read_end)
            with self._lock:
                self._running.discard(process)
        answer, problem = (None, f"its answer is longer than {MAX_RESULT_BYTES} bytes") if too_long \
            else _parse_answer(data)
        return ChildExit(ready, timed_out, process.returncode, answer, problem, _tail(log_file))

    def close(self) -> None:
        """Kill every child still running (an interrupt, a runner that stops)."""
        with self._lock:
            running = list(self._running)
        for process in running:
            _kill_group(process)


def _converse(fd: int, limits: ChildLimits) -> tuple[bool, bool, bytes, bool]:
    """Wait for the ready byte (``startup_s``), then for the end of the answer or ``time_s``: whether it
    was ready, whether it then timed out, the bytes after the ready byte, and whether they were too many."""
    selector = selectors.DefaultSelector()
    selector.register(fd, selectors.EVENT_READ)
    data = bytearray()
    ready = False
    deadline = time.monotonic() + limits.startup_s
    try:
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return ready, ready, bytes(data), False
            if not selector.select(left):
                continue
            chunk = os.read(fd, 65536)
            if not chunk:
                return ready, False, bytes(data), False
            if not ready:
                ready = chunk[:1] == READY
                if not ready:
                    return False, False, b"", False
                chunk = chunk[1:]
                deadline = time.monotonic() + limits.time_s
            data += chunk
            if len(data) > MAX_RESULT_BYTES:
                return ready, False, b"", True
    finally:
        selector.close()


def _parse_answer(data: bytes) -> tuple[Any, str]:
    if not data:
        return None, "it sent no answer"
    try:
        return json.loads(data.decode("utf-8")), ""
    except (UnicodeDecodeError, ValueError, RecursionError):
        return None, "its answer is not JSON"


def _kill_group(process: subprocess.Popen[bytes]) -> None:
    try:
        os.killpg(process.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


def _tail(path: Path) -> str:
    with open(path, "rb") as handle:
        handle.seek(max(0, os.path.getsize(path) - MAX_LOG_BYTES))
        return handle.read().decode("utf-8", "replace")


# -------------------------------------------------------------------------------- validating answers
def plain_text(value: Any, limit: int = 300) -> str | None:
    """``value`` as a single printable line of at most ``limit`` characters, or None if it is no string."""
    if not isinstance(value, str):
        return None
    line = "".join(ch if ch.isprintable() else " " for ch in value[:limit * 4]).strip()
    return line[:limit]


def finite_number(value: Any) -> float | None:
    """``value`` as a finite float, or None (booleans and non-numbers are no numbers)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    number = float(value)
    return number if number == number and abs(number) != float("inf") else None
