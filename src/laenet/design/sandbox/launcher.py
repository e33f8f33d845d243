"""The first step of an isolated child, run by path as ``python -I -S launcher.py SETTINGS COMMAND...``.

It imports nothing of laenet (``-S``: not even the installed packages), so that it can run before the
child's sandbox exists.  :class:`laenet.design.sandbox.isolation.Isolation` writes ``SETTINGS`` (JSON):

* ``cgroups``: the ``cgroup.procs`` files this process joins, so that the whole process tree of the child,
  bubblewrap included, counts against its memory and pids limits;
* ``stage``, ``binds`` and ``tmp`` (only when run as root): in a mount namespace of its own, a small tmpfs
  at ``stage`` with every ``(source, name)`` bind-mounted at ``stage/name``, so that bubblewrap, no longer
  root, can reach the interpreter and the run folder even below a folder only root may enter (``/root``,
  pytest's ``/tmp/pytest-of-root``), and the child's private ``/tmp`` at ``stage/tmp``: a tmpfs of
  ``tmp["size"]`` bytes and ``tmp["files"]`` inodes owned by ``tmp["uid"]``; the mounts end with this
  namespace;
* ``uid``: the unprivileged host uid and gid the child runs as (no supplementary groups), or null.

It always joins a new session keyring, so that the child holds no key of the user that started laenet,
then ``exec``s ``COMMAND`` (bubblewrap, or the child itself without isolation).  Any failure ends it with
exit code 125 and one line on stderr, which the parent shows as the reason the child did not start.
"""

import ctypes
import json
import os
import platform
import sys

FAILED = 125
KEYCTL_JOIN_SESSION_KEYRING = 1
KEYCTL_SYSCALL = {
    "x86_64": 250,
    "aarch64": 219,
    "riscv64": 219,
    "ppc64le": 271,
    "s390x": 280,
    "i686": 288,
    "armv7l": 311,
}
CLONE_NEWNS = 0x00020000
MS_NOSUID, MS_NODEV, MS_BIND, MS_REC, MS_PRIVATE = 0x2, 0x4, 0x1000, 0x4000, 0x40000


def fail(what: str) -> None:
    sys.stderr.write(f"laenet launcher: {what}\n")
    sys.stderr.flush()
    os._exit(FAILED)


def check(result: int, what: str) -> None:
    if result != 0:
        fail(f"{what}: {os.strerror(ctypes.get_errno())}")


def main(argv: list[str]) -> None:
    spec = json.loads(argv[0])
    command = argv[1:]
    for procs in spec["cgroups"]:
        try:
            with open(procs, "w") as handle:
                handle.write(str(os.getpid()))
        except OSError as exc:
            fail(f"cannot join the cgroup {os.path.dirname(procs)}: {exc.strerror}")
    libc = ctypes.CDLL(None, use_errno=True)
    number = KEYCTL_SYSCALL.get(platform.machine())
    if number is None:
        fail(f"no keyctl system call known for {platform.machine()}")
    if libc.syscall(number, KEYCTL_JOIN_SESSION_KEYRING, None) < 0:
        fail(f"cannot join a session keyring of its own: {os.strerror(ctypes.get_errno())}")
    if spec["stage"] is not None:
        stage = spec["stage"]
        check(libc.unshare(CLONE_NEWNS), "cannot create a mount namespace")
        check(libc.mount(None, b"/", None, MS_REC | MS_PRIVATE, None), "cannot make the mounts private")
        check(
            libc.mount(b"tmpfs", stage.encode(), b"tmpfs", MS_NOSUID | MS_NODEV, b"mode=0755,size=65536"),
            f"cannot mount the staging tmpfs on {stage}",
        )
        tmp = spec["tmp"]
        target = os.path.join(stage, "tmp")
        os.mkdir(target)
        options = f"size={tmp['size']},nr_inodes={tmp['files']},mode=0700,uid={tmp['uid']},gid={tmp['uid']}"
        check(
            libc.mount(b"tmpfs", target.encode(), b"tmpfs", MS_NOSUID | MS_NODEV, options.encode()),
            "cannot mount the private /tmp",
        )
        for source, name in spec["binds"]:
            target = os.path.join(stage, name)
            os.mkdir(target)
            check(libc.mount(source.encode(), target.encode(), None, MS_BIND | MS_REC, None), f"cannot bind {source}")
    if spec["uid"] is not None:
        uid = gid = int(spec["uid"])
        os.setgroups([])
        os.setresgid(gid, gid, gid)
        os.setresuid(uid, uid, uid)
        if os.getuid() != uid or os.geteuid() != uid:
            fail(f"cannot drop to uid {uid}")
    try:
        os.execv(command[0], command)
    except OSError as exc:
        fail(f"cannot run {command[0]}: {exc.strerror}")


if __name__ == "__main__":
    main(sys.argv[1:])
