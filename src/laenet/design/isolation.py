"""Running laenet's own child entry points (:mod:`laenet.design.child`) isolated from this machine.

Candidate reward code only ever runs inside such a child, and nothing that comes out of one is trusted
(docs/model.md#trust-boundary).  :class:`Isolation` starts :mod:`laenet.design.launcher`, which joins the
child's cgroups and a session keyring of its own, drops to an unprivileged uid when laenet runs as root, and
``exec``s ``python -I -m laenet.design.child TASK REQUEST_FD ANSWER_FD``:

* under bubblewrap (``mode="bwrap"``): every namespace unshared (user, network, pid, ipc, uts, cgroup), no
  capabilities, no user namespace inside (``--disable-userns``), only the interpreter, the installed
  packages and the system libraries bound read-only (no ``/etc``, no home, no other files of this
  machine), a private ``/tmp`` of :attr:`ChildLimits.tmp_mb`, at most one writable folder (a training's run
  folder; a check, a reward process and a scoring have none), a new session, killed with its parent;
* in both modes: an environment cleared down to ``PATH``, ``HOME=/tmp`` and one thread per library, the
  request and any other input as read-only descriptors (no path of the parent's), stdout and stderr into a
  log file of the parent's, a process group and cgroups of its own whose every process is killed when the
  child ends, times out or is stopped, and the limits of :class:`ChildLimits`: memory and processes of the
  whole tree by cgroup where the machine has one for laenet (:func:`cgroup_layout`), and hard rlimits the
  child sets on itself before it runs any candidate code.

The child answers on a pipe: one byte when it is ready (its start-up, importing torch, is not charged to
the candidate), then one JSON object, read with a size cap.  ``mode="none"`` (``--no-isolation``) keeps the
separate process, the cleared environment, the cgroups, the limits and the JSON boundary but not the
namespaces nor the unprivileged uid: it is unsafe for code written by a model.
"""

from __future__ import annotations

import errno
import json
import math
import os
import re
import selectors
import shutil
import signal
import stat
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Literal

from laenet.errors import LaenetError

CHILD_MODULE = "laenet.design.child"
LAUNCHER = str(Path(__file__).with_name("launcher.py"))
LAUNCH_FAILED = 125  # the launcher's exit code when it could not set the child up
READY = b"R"
MAX_RESULT_BYTES = 1 << 20  # a child's JSON answer beyond this is not read
EXIT_GRACE_S = 5.0  # how long a child that closed its answer pipe may take to exit before it is killed
MAX_LOG_BYTES = 4096  # the tail of a child's log shown when the child itself fails to start
SANDBOX_UID = 65534  # the host uid (and gid) of a child when laenet runs as root ("nobody")
BWRAP_PACKAGE = "bubblewrap"
INSTALL_HINT = f"install {BWRAP_PACKAGE} 0.8 or newer (Debian/Ubuntu: apt-get install {BWRAP_PACKAGE})"
MIN_BWRAP = (0, 8)  # --disable-userns and --size
SYSTEM_DIRS = ("/usr", "/bin", "/sbin", "/lib", "/lib32", "/lib64", "/libx32")
SYSTEM_FILES = ("/etc/ld.so.cache",)
CHILD_ENV = {
    "PATH": "/usr/local/bin:/usr/bin:/bin",
    "HOME": "/tmp",
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "LC_ALL": "C.UTF-8",
}
STARTUP_MEMORY_MB = 768  # what a ready child (interpreter, torch, laenet) may hold besides memory_mb
CGROUP_PREFIX = "laenet-"
TMP_STAGE = "tmp"  # the staged private /tmp of a child started as root
MAX_TMP_FILES = 4096  # files and folders in that /tmp
Mode = Literal["bwrap", "none"]


@dataclass(frozen=True)
class ChildLimits:
    """What one child may use: wall and CPU time after it is ready; memory beyond its start-up (the whole
    process tree by cgroup, and as address space per process); size of any file it writes; processes and
    threads of its tree (cgroup; else a per-uid rlimit); size of its private ``/tmp``; the start-up allowance."""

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


# -------------------------------------------------------------------------------------------- cgroups
@dataclass(frozen=True)
class CgroupLayout:
    """Where laenet creates the cgroups of its children: one folder per controller (``memory``, ``pids``)
    of cgroup v1, or one folder of a cgroup v2 whose memory and pids controllers are enabled for its children."""

    version: int
    parents: tuple[tuple[str, Path], ...]  # (controller or "unified", folder)


def _mounts() -> list[tuple[str, str, str, set[str]]]:
    """``(mount point, root, file system type, super options)`` of every cgroup mount."""
    found = []
    with open("/proc/self/mountinfo", encoding="utf-8") as handle:
        for line in handle:
            head, _, tail = line.partition(" - ")
            fields, rest = head.split(), tail.split()
            if len(fields) >= 5 and len(rest) >= 3 and rest[0] in ("cgroup", "cgroup2"):
                found.append((fields[4].replace("\\040", " "), fields[3], rest[0], set(rest[2].split(","))))
    return found


def _own_cgroups() -> dict[str, str]:
    """This process's cgroup path per v1 controller, and under ``""`` its v2 path."""
    paths = {}
    with open("/proc/self/cgroup", encoding="utf-8") as handle:
        for line in handle:
            _, controllers, path = line.rstrip("\n").split(":", 2)
            for name in controllers.split(",") if controllers else [""]:
                paths[name] = path
    return paths


def _below(mount: str, root: str, path: str) -> Path | None:
    if path != root and not path.startswith(root.rstrip("/") + "/"):
        return None
    return Path(mount) / os.path.relpath(path, root)


def _probe(layout: CgroupLayout) -> str | None:
    """Create and remove one child cgroup under every parent; why that fails, or None."""
    made = []
    try:
        for _, parent in layout.parents:
            folder = parent / f"{CGROUP_PREFIX}probe-{os.getpid()}"
            folder.mkdir()
            made.append(folder)
        return None
    except OSError as exc:
        return f"cannot create a cgroup under {exc.filename} ({exc.strerror})"
    finally:
        for folder in made:
            folder.rmdir()


@lru_cache(maxsize=1)
def cgroup_layout() -> tuple[CgroupLayout | None, str]:
    """Where children's cgroups go, or None and why not (then only the rlimits of the child bound it)."""
    try:
        mounts, own = _mounts(), _own_cgroups()
    except OSError as exc:
        return None, f"cannot read this process's cgroups ({exc.strerror})"
    v1 = {}
    for mount, root, kind, options in mounts:
        for controller in ("memory", "pids"):
            if kind == "cgroup" and controller in options and controller in own:
                folder = _below(mount, root, own[controller])
                if folder is not None:
                    v1[controller] = folder
    layout = None
    if len(v1) == 2:
        layout = CgroupLayout(1, tuple(sorted(v1.items())))
    else:
        for mount, root, kind, _ in mounts:
            folder = _below(mount, root, own.get("", "")) if kind == "cgroup2" and "" in own else None
            if folder is None:
                continue
            try:
                enabled = (folder / "cgroup.subtree_control").read_text().split()
            except OSError:
                continue
            if {"memory", "pids"} <= set(enabled):
                layout = CgroupLayout(2, (("unified", folder),))
                break
    if layout is None:
        return None, "no cgroup v1 memory and pids hierarchies and no cgroup v2 with both controllers delegated"
    problem = _probe(layout)
    if problem:
        return None, problem
    remove_stale_cgroups(layout)
    return layout, ""


def remove_stale_cgroups(layout: CgroupLayout) -> None:
    """Remove the cgroups of children whose laenet process died before it could (e.g. killed), killing
    whatever still runs in them."""
    for _, parent in layout.parents:
        for folder in parent.glob(f"{CGROUP_PREFIX}*-*"):
            owner = folder.name[len(CGROUP_PREFIX) :].split("-")[0]
            if owner.isdigit() and not Path(f"/proc/{owner}").exists():
                _empty_and_remove(folder, time.monotonic() + 5.0)


class ChildCgroup:
    """The cgroups of one child: limits written before it starts, every process in them killed at its end."""

    _counter = 0
    _counter_lock = threading.Lock()

    def __init__(self, layout: CgroupLayout, limits: ChildLimits) -> None:
        with self._counter_lock:
            ChildCgroup._counter += 1
            name = f"{CGROUP_PREFIX}{os.getpid()}-{ChildCgroup._counter}"
        self.layout = layout
        self.folders = [parent / name for _, parent in layout.parents]
        memory = (limits.memory_mb + STARTUP_MEMORY_MB) << 20
        try:
            for (controller, _), folder in zip(layout.parents, self.folders):
                folder.mkdir()
                if layout.version == 1 and controller == "memory":
                    _write(folder / "memory.limit_in_bytes", memory)
                    if (folder / "memory.memsw.limit_in_bytes").exists():
                        _write(folder / "memory.memsw.limit_in_bytes", memory)
                elif layout.version == 1:
                    _write(folder / "pids.max", limits.processes)
                else:
                    _write(folder / "memory.max", memory)
                    if (folder / "memory.swap.max").exists():
                        _write(folder / "memory.swap.max", 0)
                    _write(folder / "pids.max", limits.processes)
        except OSError as exc:
            self.remove()
            raise LaenetError(f"cannot set up the cgroup {exc.filename} of a child ({exc.strerror})") from None

    @property
    def procs(self) -> list[str]:
        return [str(folder / "cgroup.procs") for folder in self.folders]

    def _counter_of(self, file: str, key: str) -> int:
        for folder in self.folders:
            try:
                for line in (folder / file).read_text().splitlines():
                    name, _, value = line.partition(" ")
                    if name == key and value.strip().isdigit():
                        return int(value)
            except OSError:
                continue
        return 0

    def events(self) -> tuple[bool, bool]:
        """Whether the OOM killer ended a process of the tree, and whether the pids limit refused one."""
        oom = self._counter_of("memory.oom_control" if self.layout.version == 1 else "memory.events", "oom_kill")
        return oom > 0, self._counter_of("pids.events", "max") > 0

    def remove(self) -> None:
        """Kill whatever still runs in the cgroups (a process that left the child's session), then remove them."""
        deadline = time.monotonic() + 5.0
        for folder in self.folders:
            _empty_and_remove(folder, deadline)


def _empty_and_remove(folder: Path, deadline: float) -> None:
    while folder.exists():
        try:
            pids = [int(p) for p in (folder / "cgroup.procs").read_text().split()]
        except OSError:
            pids = []
        for pid in pids:
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass
        try:
            folder.rmdir()
        except OSError as exc:
            if exc.errno == errno.ENOENT:
                break
            if exc.errno != errno.EBUSY or time.monotonic() > deadline:
                raise LaenetError(f"cannot remove the cgroup {folder} of a child ({exc.strerror})") from None
            time.sleep(0.01)


def _write(path: Path, value: int) -> None:
    path.write_text(str(value))


# ------------------------------------------------------------------------------------------ bubblewrap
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
        end = Isolation("bwrap").probe()
    except LaenetError as exc:
        return str(exc)
    if end is not None:
        return end
    return None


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
        layout, _ = cgroup_layout()
        self.cgroup = ChildCgroup(layout, limits) if layout is not None else None
        handed = dict(fds)
        try:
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
        if hasattr(self, "_read_end"):
            _close(self._read_end)
        if self.cgroup is not None:
            self.cgroup.remove()
        self._private.cleanup()

    def kill(self, stopped: bool = False) -> None:
        """Kill the child's process group (and, through its pid namespace, everything it started)."""
        self.stopped = self.stopped or stopped
        try:
            os.killpg(self.process.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass

    def wait(self) -> ChildExit:
        """The child's ready byte and answer within its limits, then its end; every process of it is killed."""
        try:
            ready, timed_out, data, too_long = _converse(self._read_end, self.limits)
            if not timed_out:
                self.process.wait(EXIT_GRACE_S)  # a child that has answered exits on its own
        except subprocess.TimeoutExpired:
            pass
        finally:
            self.kill()
            self.process.wait()
            _close(self._read_end)
            oom, pids = self.cgroup.events() if self.cgroup is not None else (False, False)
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

    def __init__(self, mode: Mode = "bwrap") -> None:
        if mode not in ("bwrap", "none"):
            raise ValueError(f"unknown isolation mode {mode!r}")
        self.mode = mode
        self._running: set[Child] = set()
        self._lock = threading.Lock()

    @classmethod
    def require(cls, unsafe_ok: bool = False, why: str = "running code written by a language model") -> Isolation:
        """bubblewrap isolation, or ``mode="none"`` where it cannot run and ``unsafe_ok``; else a LaenetError."""
        problem = bwrap_problem()
        if problem is None:
            return cls("bwrap")
        if unsafe_ok:
            return cls("none")
        hint = (
            INSTALL_HINT
            if "not installed" in problem or "too old" in problem
            else "see docs/model.md#trust-boundary for what the isolation needs"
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
        """Start ``task`` of :mod:`laenet.design.child` on ``request``; ``writable`` is its only writable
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
    except (UnicodeDecodeError, ValueError, RecursionError):  # ValueError: also an integer of > 4300 digits
        return None, "its answer is not JSON"


def _tail(path: Path) -> str:
    with open(path, "rb") as handle:
        handle.seek(max(0, os.path.getsize(path) - MAX_LOG_BYTES))
        return handle.read().decode("utf-8", "replace")


# ----------------------------------------------------------------------------- what a child leaves behind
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
