"""What an isolated child does to itself before any candidate code runs (:mod:`laenet.design.sandbox.child`):
its hard limits, and its answer pipe (the ready byte, then one JSON object)."""

from __future__ import annotations

import ctypes
import json
import math
import os
import resource
import signal
from collections.abc import Mapping
from typing import Any

from laenet.design.sandbox.isolation import GO, READY, ChildLimits

PR_SET_PDEATHSIG = 1
PROCESSES_PER_UID = 1024  # RLIMIT_NPROC counts every process of the (unprivileged) uid on the machine


class Channel:
    """The answer pipe: the ready byte, then one JSON object; and the parent's go byte, awaited after ready."""

    def __init__(self, fd: int, go_fd: int) -> None:
        self.fd = fd
        self.go_fd = go_fd

    def ready(self) -> None:
        """Say that the child is ready, and wait until the parent has capped its tree's memory (its go byte);
        without it, end here: no candidate code runs uncapped."""
        os.write(self.fd, READY)
        go = os.read(self.go_fd, 1)
        os.close(self.go_fd)
        if go != GO:
            os._exit(1)

    def answer(self, data: Mapping[str, Any]) -> None:
        payload = json.dumps(data, allow_nan=False).encode("utf-8")
        while payload:
            payload = payload[os.write(self.fd, payload) :]
        os.close(self.fd)


def _set_limit(which: int, value: int) -> None:
    resource.setrlimit(which, (value, value))


def limit_process(limits: ChildLimits) -> None:
    """Limits that hold from the start: file size, processes of the (unprivileged) uid, no core files; end
    with the parent."""
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails instead of killing
    _set_limit(resource.RLIMIT_FSIZE, limits.file_mb << 20)
    _set_limit(resource.RLIMIT_NPROC, PROCESSES_PER_UID)
    _set_limit(resource.RLIMIT_CORE, 0)
    try:
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    except (OSError, AttributeError):
        pass
    if os.getppid() == 1 and os.getpid() != 2:  # the parent died before the line above (not bwrap's init)
        os._exit(1)


def limit_candidate(limits: ChildLimits) -> None:
    """Address space: what the ready process uses plus ``memory_mb``; CPU time: what it used plus ``time_s``."""
    with open("/proc/self/statm") as statm:
        current = int(statm.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")
    _set_limit(resource.RLIMIT_AS, current + (limits.memory_mb << 20))
    usage = resource.getrusage(resource.RUSAGE_SELF)
    _set_limit(resource.RLIMIT_CPU, math.ceil(usage.ru_utime + usage.ru_stime + limits.time_s) + 2)
