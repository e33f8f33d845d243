"""The records of a reward-design run (:mod:`laenet.design.loop`): the append-only :class:`Journal` that makes
a run resumable, and the :class:`DesignResult` with its ``summary.json`` (scores, execute rates, agreement).

A journal is trusted on ``--resume`` only as far as it proves itself (docs/trust-boundary.md#trust-boundary): every
entry carries an HMAC-SHA256 keyed by the run's own journal key (``journal.key``, 32 random bytes, mode
0600, made with the run), every file an entry refers to is a path inside the run folder (relative, no
``..``, opened without following a link anywhere on the way) with its SHA-256 in the entry, and a journal
of the older, unauthenticated format is refused.  A forged or edited entry, or a referenced file changed
since, stops ``--resume`` with one line.  The key is not the held-out secret (``heldout.key``): that one may
be derived from a passphrase to repeat a run's episodes, and whoever knows it must still not be able to
forge a score; one secret per purpose.
"""

from __future__ import annotations

import errno
import hashlib
import hmac
import json
import os
import secrets
import stat
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path, PurePosixPath
from typing import Any

from laenet.design.sandbox.untrusted import read_regular_file, strict_json
from laenet.errors import LaenetError
from laenet.files import atomic_write_text

JOURNAL_FILE = "journal.jsonl"
KEY_FILE = "journal.key"  # the run's journal key (mode 0600); never in a child, a prompt or an entry
BEST_FILE = "best_reward.py"
SUMMARY_FILE = "summary.json"
BASELINE = "bottleneck"
JOURNAL_FORMAT = "laenet-reward-design/2"  # /1: the same entries without authentication (refused on --resume)
KEY_BYTES = 32
MAC_FIELD = "mac"
MAX_JOURNAL_BYTES = 256 << 20
MAX_REFERENCED_BYTES = 64 << 20  # a prompt file with its answers, or a candidate's code
INVALID_STAGES = ("extract", "static", "runtime", "parse")  # an answer rejected here did not give a valid reward


# ---------------------------------------------------------------------------------------------- journal
def _normalised(data: Any) -> Any:
    try:
        return json.loads(json.dumps(data, allow_nan=False))
    except ValueError as exc:  # NaN or an infinity: not strict JSON, never journaled
        raise LaenetError(f"refusing to journal a value that is not strict JSON ({exc})") from None


def _canonical(event: Mapping[str, Any]) -> bytes:
    return json.dumps(event, sort_keys=True, separators=(",", ":"), allow_nan=False).encode("ascii")


def _differences(old: Any, new: Any, path: str = "") -> list[str]:
    if isinstance(old, dict) and isinstance(new, dict):
        return [
            d
            for key in sorted(set(old) | set(new), key=str)
            for d in _differences(old.get(key), new.get(key), f"{path}.{key}" if path else str(key))
        ]
    return [] if old == new else [f"{path or 'settings'}: {json.dumps(old)[:60]} then, {json.dumps(new)[:60]} now"]


def confined_parts(relative: Any) -> tuple[str, ...]:
    """The parts of ``relative`` if it names a path inside the run folder (a relative POSIX path without
    ``..``, ``.``, empty parts, NUL or backslashes), else a ValueError."""
    if not isinstance(relative, str) or not relative or "\x00" in relative or "\\" in relative:
        raise ValueError("not a relative path")
    path = PurePosixPath(relative)
    parts = relative.split("/")
    if path.is_absolute() or any(part in ("", ".", "..") for part in parts):
        raise ValueError("not a path inside the run folder")
    return tuple(parts)


def _open_confined(folder: Path, parts: Sequence[str]) -> int:
    """A read-only descriptor of ``folder/parts...``, each folder on the way and the file itself opened without
    following a link (``O_NOFOLLOW`` relative to the folder before it)."""
    fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    try:
        for part in parts[:-1]:
            try:
                inner = os.open(part, os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | os.O_CLOEXEC, dir_fd=fd)
            except NotADirectoryError:  # O_NOFOLLOW on a link to a folder: say it is a link
                if stat.S_ISLNK(os.stat(part, dir_fd=fd, follow_symlinks=False).st_mode):
                    raise OSError(errno.ELOOP, "a link", part) from None
                raise
            os.close(fd)
            fd = inner
        return os.open(parts[-1], os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC, dir_fd=fd)
    finally:
        os.close(fd)


def read_confined(folder: Path, relative: str, max_bytes: int = MAX_REFERENCED_BYTES) -> bytes:
    """The bytes of the regular file ``relative`` inside ``folder`` (see :func:`confined_parts`), at most
    ``max_bytes``; an OSError or ValueError says why not."""
    fd = _open_confined(folder, confined_parts(relative))
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise ValueError("not a regular file")
        if info.st_size > max_bytes:
            raise ValueError(f"larger than {max_bytes} bytes")
        os.set_blocking(fd, True)
        with os.fdopen(os.dup(fd), "rb") as handle:
            data = handle.read(max_bytes + 1)
        if len(data) > max_bytes:
            raise ValueError(f"larger than {max_bytes} bytes")
        return data
    finally:
        os.close(fd)


def journal_key(folder: Path, create: bool) -> bytes:
    """The run's journal key: made now (``create``: 32 random bytes, mode 0600, never replacing a file) or
    read back (a regular file of 32 bytes, not through a link)."""
    path = folder / KEY_FILE
    if create:
        key = secrets.token_bytes(KEY_BYTES)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600)
        with os.fdopen(fd, "wb") as handle:
            handle.write(key)
            handle.flush()
            os.fsync(handle.fileno())
        return key
    data = read_regular_file(path, KEY_BYTES)
    if data is None or len(data) != KEY_BYTES:
        raise LaenetError(
            f"{folder}: the run's journal key {KEY_FILE} is missing or unreadable ({KEY_BYTES} bytes expected): "
            "the journal cannot be authenticated, so --resume stops (start a new run with another --out)"
        )
    return data


class Journal:
    """The append-only event log of a design run and the files it refers to, relative to ``folder``; every
    event authenticated with the run's key, every file it refers to hashed in it."""

    def __init__(self, folder: Path, settings: dict[str, Any], resume: bool) -> None:
        self.folder = folder
        self.path = folder / JOURNAL_FILE
        self.events: dict[tuple[str, str], dict[str, Any]] = {}
        settings = _normalised(settings)
        if resume:
            if not self.path.is_file():
                raise LaenetError(f"{folder}: nothing to resume ({JOURNAL_FILE} missing)")
            self._load()
            saved = self.events.get(("run", "settings"), {}).get("settings")
            if saved != settings:
                changes = _differences(saved, settings)
                raise LaenetError(
                    f"--resume continues {folder} with the settings it was started with; "
                    f"these differ: {'; '.join(changes[:3])}"
                )
        else:
            if folder.exists() and (not folder.is_dir() or any(folder.iterdir())):
                raise LaenetError(
                    f"{folder} already exists and is not empty (use --resume to continue it, or choose another --out)"
                )
            folder.mkdir(parents=True, exist_ok=True)
            self._key = journal_key(folder, create=True)
            self.add("run", "settings", format=JOURNAL_FORMAT, settings=settings)

    def _mac(self, event: Mapping[str, Any]) -> str:
        return hmac.new(self._key, _canonical(event), hashlib.sha256).hexdigest()

    def _load(self) -> None:
        data = read_regular_file(self.path, MAX_JOURNAL_BYTES)
        if data is None:
            raise LaenetError(f"{self.path}: not a regular file of at most {MAX_JOURNAL_BYTES >> 20} MB")
        complete = data[: data.rfind(b"\n") + 1]
        lines = complete.splitlines()
        first = _parsed(lines[0]) if lines else None
        if not isinstance(first, dict) or first.get("format") != JOURNAL_FORMAT or MAC_FIELD not in first:
            found = first.get("format") if isinstance(first, dict) and isinstance(first.get("format"), str) else None
            raise LaenetError(
                f"{self.path}: written by "
                + (f"an older laenet (journal format {found[:40]}, unauthenticated)" if found else "no laenet")
                + f"; --resume continues only journals of format {JOURNAL_FORMAT} (start a new run with another --out)"
            )
        self._key = journal_key(self.folder, create=False)
        for number, line in enumerate(lines, 1):
            event = _parsed(line)
            if (
                not isinstance(event, dict)
                or not isinstance(event.get("event"), str)
                or not isinstance(event.get("key"), str)
            ):
                raise LaenetError(f"{self.path}: line {number} is not a journal event; --resume stops here")
            mac = event.pop(MAC_FIELD, None)
            if not isinstance(mac, str) or not hmac.compare_digest(mac, self._mac(event)):
                raise LaenetError(
                    f"{self.path}: line {number} is not authentic (edited, forged or from another run: its "
                    f"HMAC does not match the run's key {KEY_FILE}); --resume stops here"
                )
            self.events[(event["event"], event["key"])] = event
        if complete != data:  # the last line of a run killed while writing it: drop it before appending
            atomic_write_text(self.path, complete.decode("utf-8"))

    def find(self, kind: str, key: str) -> dict[str, Any] | None:
        return self.events.get((kind, key))

    def add(self, kind: str, key: str, file: str | None = None, **data: Any) -> dict[str, Any]:
        """Append an event; ``file``, a path inside the run folder just written, is recorded with its SHA-256."""
        event = _normalised({"event": kind, "key": key, **data})
        if file is not None:
            event["file"] = file
            event["sha256"] = hashlib.sha256(self._read_bytes(file)).hexdigest()
        line = json.dumps({**event, MAC_FIELD: self._mac(event)}, allow_nan=False)
        with open(self.path, "a", encoding="utf-8") as handle:
            handle.write(line + "\n")
            handle.flush()
            os.fsync(handle.fileno())
        self.events[(kind, key)] = event
        return event

    def of_kind(self, kind: str) -> list[dict[str, Any]]:
        return [event for (k, _), event in self.events.items() if k == kind]

    def write(self, relative: str, text: str) -> str:
        """Write ``text`` to ``relative`` inside the run folder (no folder on the way may be a link)."""
        try:
            parts = confined_parts(relative)
        except ValueError as exc:
            raise LaenetError(f"{self.folder}: refusing to write {relative!r} ({exc})") from None
        target = self.folder
        for part in parts[:-1]:
            target = target / part
            if target.is_symlink():
                raise LaenetError(f"{self.folder}: refusing to write {relative} through the link {target}")
        atomic_write_text(self.folder.joinpath(*parts), text)
        return relative

    def _read_bytes(self, relative: Any) -> bytes:
        try:
            return read_confined(self.folder, relative)
        except (OSError, ValueError) as exc:
            why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
            if isinstance(exc, OSError) and exc.errno == errno.ELOOP:
                why = "a link"
            shown = relative if isinstance(relative, str) else repr(relative)
            raise LaenetError(
                f"{self.folder}: the journal refers to {shown[:200]!r}, which cannot be read inside the run folder "
                f"({why}); --resume stops here"
            ) from None

    def read_file(self, event: Mapping[str, Any]) -> str:
        """The text of the file ``event`` refers to, if it is still the one journaled (its SHA-256)."""
        data = self._read_bytes(event.get("file"))
        if not hmac.compare_digest(hashlib.sha256(data).hexdigest(), str(event.get("sha256"))):
            raise LaenetError(
                f"{self.folder}: {event['file']} changed since the journal recorded it (its SHA-256 differs); "
                "--resume stops here"
            )
        return data.decode("utf-8")


def _parsed(line: bytes) -> Any:
    try:
        return strict_json(line)
    except ValueError:
        return None


# ----------------------------------------------------------------------------------------------- result
@dataclass(frozen=True)
class Finalist:
    """A reward retrained on every final seed: its mean latency (None when a training failed)."""

    name: str
    latency_s: float | None
    per_seed: dict[int, float | None]
    error: str | None = None


@dataclass(frozen=True)
class DesignResult:
    """The outcome of :func:`design_reward`."""

    out_dir: Path
    designer: str
    best: Finalist
    baseline: Finalist
    finalists: list[Finalist]
    rounds: list[list[dict[str, Any]]]  # per round: {candidate, stage, latency_s, error} per attempt
    usage: dict[str, int]
    trainings: int

    @property
    def best_file(self) -> Path:
        return self.out_dir / BEST_FILE

    def summary(self) -> dict[str, Any]:
        """The JSON report: best and baseline scores, per-round scores, execute rates and agreement,
        finalists, token usage."""
        best, base = self.best, self.baseline
        every = [row for rows in self.rounds for row in rows]
        return {
            "out_dir": str(self.out_dir),
            "designer": self.designer,
            "best_reward": str(self.best_file),
            "best": asdict(best),
            "baseline": {"reward": BASELINE, **asdict(base)},
            "improvement_s": None
            if base.latency_s is None or best.latency_s is None
            else base.latency_s - best.latency_s,
            "finalists": [asdict(f) for f in self.finalists],
            "rounds": [
                {
                    "round": i,
                    "candidates": rows,
                    "best_latency_s": min((r["latency_s"] for r in rows if r["latency_s"] is not None), default=None),
                    **round_statistics(rows),
                }
                for i, rows in enumerate(self.rounds)
            ],
            **round_statistics(every),
            "usage": self.usage,
            "trainings": self.trainings,
        }


def round_statistics(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Answers, valid answers, the execute rate (valid / answers), candidates trained and scored, and the mean
    rank agreement (Kendall's tau) of the valid structured answers on the reference flights."""
    valid = [r for r in rows if r["stage"] not in INVALID_STAGES]
    taus = [r["agreement"] for r in valid if r.get("agreement") is not None]
    return {
        "answers": len(rows),
        "valid": len(valid),
        "execute_rate": len(valid) / len(rows) if rows else None,
        "trained": sum(r["latency_s"] is not None for r in rows),
        "agreement": sum(taus) / len(taus) if taus else None,
    }
