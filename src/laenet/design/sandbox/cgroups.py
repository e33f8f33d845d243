"""The cgroups of isolated children (:mod:`laenet.design.sandbox.isolation`): where laenet may create them on this
machine (cgroup v1 or v2, memory and pids controllers), and one per child, whose memory limit is lowered to
what its tree holds when it is ready plus its allowance before any candidate code runs, and whose every
process is killed when the child ends.  Where no usable cgroup exists, isolated children are refused
(:data:`NO_CGROUP_HINT`) unless the caller allows the per-process limits alone."""

from __future__ import annotations

import errno
import os
import signal
import threading
import time
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from laenet.errors import LaenetError

CGROUP_PREFIX = "laenet-"
ALLOW_OPTION = "--allow-no-cgroup"
NO_CGROUP_HINT = (
    "without one, a child's memory is bounded per process only (each of its processes may use the whole "
    f"allowance); pass {ALLOW_OPTION} to accept that"
)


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

    def __init__(self, layout: CgroupLayout, memory_bytes: int, processes: int) -> None:
        with self._counter_lock:
            ChildCgroup._counter += 1
            name = f"{CGROUP_PREFIX}{os.getpid()}-{ChildCgroup._counter}"
        self.layout = layout
        self.folders = [parent / name for _, parent in layout.parents]
        try:
            for (controller, _), folder in zip(layout.parents, self.folders):
                folder.mkdir()
                if layout.version == 1 and controller == "memory":
                    _write(folder / "memory.limit_in_bytes", memory_bytes)
                    if (folder / "memory.memsw.limit_in_bytes").exists():
                        _write(folder / "memory.memsw.limit_in_bytes", memory_bytes)
                elif layout.version == 1:
                    _write(folder / "pids.max", processes)
                else:
                    _write(folder / "memory.max", memory_bytes)
                    if (folder / "memory.swap.max").exists():
                        _write(folder / "memory.swap.max", 0)
                    _write(folder / "pids.max", processes)
        except OSError as exc:
            self.remove()
            raise LaenetError(f"cannot set up the cgroup {exc.filename} of a child ({exc.strerror})") from None

    def cap(self, allowance: int) -> bool:
        """Lower the memory limit to what the tree is charged now plus ``allowance`` bytes (called once the
        child is ready and before it runs candidate code, so that the allowance is the whole tree's); False
        where the kernel refuses (the tree already holds more than the start-up limit allowed)."""
        folder = self.folders[0] if self.layout.version == 2 else self._memory_folder()
        usage_file = "memory.usage_in_bytes" if self.layout.version == 1 else "memory.current"
        try:
            limit = int((folder / usage_file).read_text()) + allowance
            if self.layout.version == 1:  # the limit first: memsw may never be below it
                _write(folder / "memory.limit_in_bytes", limit)
                if (folder / "memory.memsw.limit_in_bytes").exists():
                    _write(folder / "memory.memsw.limit_in_bytes", limit)
            else:
                _write(folder / "memory.max", limit)
        except (OSError, ValueError):  # EBUSY: more is charged than the new limit, and none of it reclaimable
            return False
        return True

    def _memory_folder(self) -> Path:
        return next(
            folder for (controller, _), folder in zip(self.layout.parents, self.folders) if controller == "memory"
        )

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
