"""Running laenet's own child entry points (:mod:`laenet.design.sandbox.child`) isolated from this machine.

Candidate reward code only ever runs inside such a child, and nothing that comes out of one is trusted
(docs/trust-boundary.md#trust-boundary).  :class:`Isolation` starts :mod:`laenet.design.sandbox.launcher`, which
joins the child's cgroups and a session keyring of its own, drops to an unprivileged uid when laenet runs as root, and
``exec``s ``python -I -m laenet.design.sandbox.child TASK REQUEST_FD ANSWER_FD``:

* under bubblewrap (``mode="bwrap"``): every namespace unshared (user, network, pid, ipc, uts, cgroup), no
  capabilities, no user namespace inside (``--disable-userns``), only the interpreter, the installed
  packages and the system libraries bound read-only (no ``/etc``, no home, no other files of this
  machine), a private ``/tmp`` of :attr:`ChildLimits.tmp_mb`, at most one writable folder (a training's run
  folder; a check, a reward process and a scoring have none), a new session, killed with its parent;
* in both modes: an environment cleared down to ``PATH``, ``HOME=/tmp`` and one thread per library, the
  request and any other input as read-only descriptors (no path of the parent's), stdout and stderr into a
  log file of the parent's, a process group and cgroups of its own whose every process is killed when the
  child ends, times out or is stopped, and the limits of :class:`ChildLimits`: memory and processes of the
  whole tree by cgroup (:func:`cgroup_layout`; a machine without one is refused unless
  ``allow_no_cgroup``), and hard rlimits the child sets on itself before it runs any candidate code.

The child answers on a pipe: one byte when it is ready (its start-up, importing torch, is not charged to
the candidate); the parent then lowers the tree's memory limit to what it holds plus
:attr:`ChildLimits.memory_mb` (and :data:`TREE_SLACK_MB`) and only then sends the go byte on a second pipe,
which the child waits for before it runs candidate code; then the child's one JSON object, read with a size
cap.  ``mode="none"``
(``--no-isolation``) keeps the separate process, the cleared environment, the cgroups, the limits and the
JSON boundary but not the namespaces nor the unprivileged uid: it is unsafe for code written by a model.

:mod:`laenet.design.sandbox.bwrap` builds bubblewrap's command line, :mod:`laenet.design.sandbox.cgroups` the
cgroups, and :mod:`laenet.design.sandbox.untrusted` checks what a child leaves behind and answers.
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
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Literal

from laenet.design.sandbox.bwrap import (
    CHILD_ENV,
    INSTALL_HINT,
    MIN_BWRAP,
    SANDBOX_UID,
    Plan,
    as_root,
    bwrap_plan,
    bwrap_version,
)
from laenet.design.sandbox.cgroups import NO_CGROUP_HINT, ChildCgroup, cgroup_layout
from laenet.design.sandbox.untrusted import plain_text
from laenet.errors import LaenetError

CHILD_MODULE = "laenet.design.sandbox.child"
LAUNCHER = str(Path(__file__).with_name("launcher.py"))
READY = b"R"
GO = b"G"  # the parent's answer to READY: the tree's memory limit is set, candidate code may run
MAX_RESULT_BYTES = 1 << 20  # a child's JSON answer beyond this is not read
EXIT_GRACE_S = 5.0  # how long a child that closed its answer pipe may take to exit before it is killed
MAX_LOG_BYTES = 4096  # the tail of a child's log shown when the child itself fails to start
STARTUP_MEMORY_MB = 768  # what a starting child (interpreter, torch, laenet) may hold besides memory_mb, until ready
TREE_SLACK_MB = 64  # what the tree may hold beyond memory_mb once ready: the kernel memory and page cache that a
# process's growth brings along, so that one process meets its address-space limit (a MemoryError it can
# report) before the tree's limit (the OOM killer)
Mode = Literal["bwrap", "none"]


@dataclass(frozen=True)
class ChildLimits:
    """What one child may use: wall and CPU time after it is ready; memory beyond what it holds when ready
    (the whole process tree by cgroup, and as address space per process); size of any file it writes;
    processes and threads of its tree (cgroup; else a per-uid rlimit); size of its private ``/tmp``; the
    start-up allowance."""

    time_s: float
    memory_mb: int = 1024
    file_mb: int = 64
    processes: int = 64
    tmp_mb: int = 64
    startup_s: float = 300.0

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def signal_name(number: int) -> str:
    """``SIGKILL`` for 9, ``SIGRTMIN+1`` for 35, ``200`` for a number no signal has."""
    try:
        return signal.Signals(number).name
    except ValueError:
        if signal.SIGRTMIN <= number <= signal.SIGRTMAX:
            return f"SIGRTMIN+{number - signal.SIGRTMIN}"
        return str(number)


@dataclass(frozen=True)
class ChildExit:
    """How a child ended, as the parent saw it, and its answer (parsed JSON, not yet validated)."""

    ready: bool
    timed_out: bool
    returncode: int | None
    answer: Any  # None when the child sent nothing parsable
    answer_problem: str  # why ``answer`` is None ("" when it is not)
    log_tail: str
    out_of_memory: bool = False  # the cgroup's OOM killer ended a process of the child's tree
    out_of_processes: bool = False  # a fork or thread of the tree was refused by the cgroup's pids limit
    stopped: bool = False  # the parent killed it (the training it served had ended)

    def cause(self) -> str:
        """The exit cause in words: exit code, or signal (a bwrap child's signal is its code minus 128)."""
        code = self.returncode
        if code is not None and code < 0:
            return f"signal {signal_name(-code)}"
        if code is not None and 128 < code < 128 + 65:
            return f"signal {signal_name(code - 128)}"
        return f"exit code {code}"

    def limit_hit(self, limits: ChildLimits) -> str:
        """``it exceeded ...`` when a cgroup limit explains the end, else ``""``."""
        if self.out_of_memory:
            return f"it exceeded the memory limit of {limits.memory_mb} MB of its process tree"
        if self.out_of_processes:
            return f"it reached the limit of {limits.processes} processes and threads"
        return ""

    def start_problem(self, what: str) -> LaenetError:
        """The error for a child that never became ready: the launcher's or the child's last log line."""
        last = plain_text((self.log_tail.strip().splitlines() or [""])[-1], 300)
        return LaenetError(f"the {what} process did not start ({self.cause()}): {last}")


# --------------------------------------------------------------------------------------------- children
class Child:
    """One started child: :meth:`wait` for its answer and end, :meth:`kill` it from any thread."""

    def __init__(
        self,
        isolation: Isolation,
        task: str,
        request: Mapping[str, Any],
        limits: ChildLimits,
        writable: Path | None,
        fds: Mapping[str, int],
    ) -> None:
        self.limits = limits
        self.isolation = isolation
        self._private = tempfile.TemporaryDirectory(prefix="laenet-child-")
        self._log_file = Path(self._private.name) / "log.txt"
        self.stopped = False
        layout, why = cgroup_layout()
        if layout is None and not isolation.allow_no_cgroup:
            _close_all(fds.values())
            self._private.cleanup()
            raise LaenetError(no_cgroup_problem(why))
        memory = (limits.memory_mb + STARTUP_MEMORY_MB) << 20
        self.cgroup = ChildCgroup(layout, memory, limits.processes) if layout is not None else None
        handed = dict(fds)
        try:
            go_read, self._go = os.pipe()
            handed["go"] = go_read
            request_fd = memory_file(
                "laenet-request",
                json.dumps({"task": task, "limits": limits.to_json(), "fds": handed, "request": request}).encode(
                    "utf-8"
                ),
            )
            handed["request"] = request_fd
            self._read_end, write_end = os.pipe()
            handed["answer"] = write_end
            if isolation.mode == "bwrap":
                stage = Path(self._private.name) / "stage" if as_root() else None
                if stage is not None:
                    stage.mkdir()
                    os.chmod(self._private.name, 0o711)  # the unprivileged bwrap must reach the stage
                plan = bwrap_plan(writable, limits.tmp_mb, stage)
            else:
                plan = Plan([], {"stage": None, "binds": [], "tmp": None})
            spec = {
                **plan.spec,
                "cgroups": self.cgroup.procs if self.cgroup else [],
                "uid": SANDBOX_UID if isolation.mode == "bwrap" and as_root() else None,
            }
            command = [
                sys.executable,
                "-I",
                "-S",
                LAUNCHER,
                json.dumps(spec),
                *plan.command,
                sys.executable,
                "-I",
                "-m",
                CHILD_MODULE,
                task,
                str(request_fd),
                str(write_end),
            ]
            with open(self._log_file, "wb", opener=lambda path, flags: os.open(path, flags, 0o600)) as log:
                self.process = subprocess.Popen(
                    command,
                    stdin=subprocess.DEVNULL,
                    stdout=log,
                    stderr=log,
                    env=dict(CHILD_ENV),
                    cwd="/",
                    start_new_session=True,
                    pass_fds=tuple(handed.values()),
                )
        except BaseException:
            self._cleanup_setup(handed)
            raise
        finally:
            for fd in handed.values():  # the child has its copies now: EOF on a pipe means the child ended
                _close(fd)
        with isolation._lock:
            isolation._running.add(self)

    def _cleanup_setup(self, handed: Mapping[str, int]) -> None:
        for name in ("_read_end", "_go"):
            if hasattr(self, name):
                _close(getattr(self, name))
        if self.cgroup is not None:
            self.cgroup.remove()
        self._private.cleanup()

    def _close_go(self) -> None:
        """Close the go pipe once (a descriptor closed twice may by then be another child's)."""
        fd, self._go = self._go, -1
        if fd >= 0:
            _close(fd)

    def kill(self, stopped: bool = False) -> None:
        """Kill the child's process group (and, through its pid namespace, everything it started)."""
        self.stopped = self.stopped or stopped
        try:
            os.killpg(self.process.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass

    def wait(self) -> ChildExit:
        """The child's ready byte and answer within its limits, then its end; every process of it is killed."""
        capped = True

        def go() -> bool:
            nonlocal capped
            capped = self.cgroup is None or self.cgroup.cap((self.limits.memory_mb + TREE_SLACK_MB) << 20)
            if capped:
                _write_all(self._go, GO)
            self._close_go()
            return capped

        try:
            ready, timed_out, data, too_long = _converse(self._read_end, self.limits, go)
            if not timed_out:
                self.process.wait(EXIT_GRACE_S)  # a child that has answered exits on its own
        except subprocess.TimeoutExpired:
            pass
        finally:
            self.kill()
            self.process.wait()
            _close(self._read_end)
            self._close_go()
            oom, pids = self.cgroup.events() if self.cgroup is not None else (False, False)
            oom = oom or not capped
            if self.cgroup is not None:
                self.cgroup.remove()
            with self.isolation._lock:
                self.isolation._running.discard(self)
        answer, problem = (
            (None, f"its answer is longer than {MAX_RESULT_BYTES} bytes") if too_long else _parse_answer(data)
        )
        tail = _tail(self._log_file)
        self._private.cleanup()
        return ChildExit(ready, timed_out, self.process.returncode, answer, problem, tail, oom, pids, self.stopped)


class Isolation:
    """Starts children in ``mode`` and kills the ones still running on :meth:`close`."""

    def __init__(self, mode: Mode = "bwrap", allow_no_cgroup: bool = False) -> None:
        if mode not in ("bwrap", "none"):
            raise ValueError(f"unknown isolation mode {mode!r}")
        self.mode = mode
        self.allow_no_cgroup = allow_no_cgroup  # start children where no cgroup caps their process tree
        self._running: set[Child] = set()
        self._lock = threading.Lock()

    @classmethod
    def require(
        cls,
        unsafe_ok: bool = False,
        why: str = "running code written by a language model",
        allow_no_cgroup: bool = False,
    ) -> Isolation:
        """bubblewrap isolation, or ``mode="none"`` where it cannot run and ``unsafe_ok``; else a LaenetError.
        A machine without a usable cgroup is refused too, unless ``allow_no_cgroup`` (or ``unsafe_ok``, for
        laenet's own code)."""
        allow_no_cgroup = allow_no_cgroup or unsafe_ok
        layout, reason = cgroup_layout()
        if layout is None and not allow_no_cgroup:
            raise LaenetError(no_cgroup_problem(reason))
        problem = bwrap_problem()
        if problem is None:
            return cls("bwrap", allow_no_cgroup)
        if unsafe_ok:
            return cls("none", allow_no_cgroup)
        hint = (
            INSTALL_HINT
            if "not installed" in problem or "too old" in problem
            else "see docs/trust-boundary.md#trust-boundary for what the isolation needs"
        )
        raise LaenetError(f"{problem}: it isolates {why}; {hint}, or pass --no-isolation (unsafe)")

    def start(
        self,
        task: str,
        request: Mapping[str, Any],
        limits: ChildLimits,
        writable: Path | None = None,
        fds: Mapping[str, int] | None = None,
    ) -> Child:
        """Start ``task`` of :mod:`laenet.design.sandbox.child` on ``request``; ``writable`` is its only writable
        folder; ``fds`` are descriptors handed to it by name (closed here once the child has them)."""
        return Child(self, task, request, limits, writable, fds or {})

    def run(
        self,
        task: str,
        request: Mapping[str, Any],
        limits: ChildLimits,
        writable: Path | None = None,
        fds: Mapping[str, int] | None = None,
    ) -> ChildExit:
        """:meth:`start` and :meth:`Child.wait`."""
        return self.start(task, request, limits, writable, fds).wait()

    def probe(self) -> str | None:
        """Start a child that only says it is ready: why that fails, or None."""
        end = self.run("probe", {}, ChildLimits(time_s=30.0, startup_s=60.0))
        if end.ready and end.returncode == 0:
            return None
        last = plain_text((end.log_tail.strip().splitlines() or [""])[-1], 200) or end.cause()
        if "launcher" in last:
            return f"the isolation cannot be set up here ({last})"
        if "bwrap" in last or "namespace" in last:
            return f"bubblewrap cannot create its namespaces here ({last})"
        return f"an isolated child cannot start ({last})"

    def close(self) -> None:
        """Kill every child still running (an interrupt, a runner that stops)."""
        with self._lock:
            running = list(self._running)
        for child in running:
            child.kill()


def no_cgroup_problem(reason: str) -> str:
    """The one line that refuses isolated children on a machine without a usable cgroup."""
    return f"no cgroup can cap the memory of an isolated child's process tree here ({reason}); {NO_CGROUP_HINT}"


def memory_file(name: str, data: bytes) -> int:
    """A read-only descriptor of an anonymous in-memory file holding ``data``."""
    fd = os.memfd_create(name, os.MFD_CLOEXEC)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view) :]
        return os.open(f"/proc/self/fd/{fd}", os.O_RDONLY | os.O_CLOEXEC)
    finally:
        os.close(fd)


def _close(fd: int) -> None:
    try:
        os.close(fd)
    except OSError:
        pass


def _close_all(fds: Any) -> None:
    for fd in fds:
        _close(fd)


def _write_all(fd: int, data: bytes) -> None:
    try:
        os.write(fd, data)
    except OSError:  # the child is gone: its end is seen when the answer pipe closes
        pass


def _converse(fd: int, limits: ChildLimits, go: Callable[[], bool]) -> tuple[bool, bool, bytes, bool]:
    """Wait for the ready byte (``startup_s``), call ``go`` (which lets the child run; False: it may not),
    then wait for the end of the answer or ``time_s``: whether it was ready, whether it then timed out, the
    bytes after the ready byte, and whether they were too many."""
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
                if not go():
                    return True, False, b"", False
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
    except (UnicodeDecodeError, ValueError, RecursionError):  # ValueError: also an integer of > 4300 digits
        return None, "its answer is not JSON"


def _tail(path: Path) -> str:
    with open(path, "rb") as handle:
        handle.seek(max(0, os.path.getsize(path) - MAX_LOG_BYTES))
        return handle.read().decode("utf-8", "replace")


@lru_cache(maxsize=1)
def bwrap_problem() -> str | None:
    """Why bubblewrap cannot isolate a child here (missing, too old, or no namespaces allowed), or None."""
    bwrap = shutil.which("bwrap")
    if bwrap is None:
        return "bubblewrap (bwrap) is not installed"
    version = bwrap_version(bwrap)
    if version is None:
        return f"{bwrap} does not run (its --version fails)"
    if version[:2] < MIN_BWRAP:
        return f"bubblewrap {'.'.join(map(str, version))} is too old (--disable-userns and --size need 0.8)"
    try:
        end = Isolation("bwrap", allow_no_cgroup=True).probe()  # the probe runs no candidate code
    except LaenetError as exc:
        return str(exc)
    if end is not None:
        return end
    return None
