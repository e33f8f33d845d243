"""The records of a reward-design run (:mod:`laenet.design.loop`): the append-only :class:`Journal` that makes
a run resumable, and the :class:`DesignResult` with its ``summary.json`` (scores, execute rates, agreement).
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from laenet.errors import LaenetError
from laenet.files import atomic_write_text

JOURNAL_FILE = "journal.jsonl"
BEST_FILE = "best_reward.py"
SUMMARY_FILE = "summary.json"
BASELINE = "bottleneck"
JOURNAL_FORMAT = "laenet-reward-design/1"
INVALID_STAGES = ("extract", "static", "runtime", "parse")  # an answer rejected here did not give a valid reward


# ---------------------------------------------------------------------------------------------- journal
def _normalised(data: Any) -> Any:
    return json.loads(json.dumps(data))


def _differences(old: Any, new: Any, path: str = "") -> list[str]:
    if isinstance(old, dict) and isinstance(new, dict):
        return [
            d
            for key in sorted(set(old) | set(new), key=str)
            for d in _differences(old.get(key), new.get(key), f"{path}.{key}" if path else str(key))
        ]
    return [] if old == new else [f"{path or 'settings'}: {json.dumps(old)[:60]} then, {json.dumps(new)[:60]} now"]


class Journal:
    """The append-only event log of a design run and the files it refers to, relative to ``folder``."""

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
            self.add("run", "settings", format=JOURNAL_FORMAT, settings=settings)

    def _load(self) -> None:
        text = self.path.read_text(encoding="utf-8")
        complete = text[: text.rfind("\n") + 1]
        if complete != text:  # the last line of a run killed while writing it: drop it before appending
            atomic_write_text(self.path, complete)
        for number, line in enumerate(complete.splitlines(), 1):
            try:
                event = json.loads(line)
            except ValueError:
                event = None
            if not isinstance(event, dict) or "event" not in event or "key" not in event:
                raise LaenetError(f"{self.path}: line {number} is not a journal event")
            self.events[(event["event"], event["key"])] = event

    def find(self, kind: str, key: str) -> dict[str, Any] | None:
        return self.events.get((kind, key))

    def add(self, kind: str, key: str, **data: Any) -> dict[str, Any]:
        event = _normalised({"event": kind, "key": key, **data})
        with open(self.path, "a", encoding="utf-8") as handle:
            handle.write(json.dumps(event) + "\n")
            handle.flush()
            os.fsync(handle.fileno())
        self.events[(kind, key)] = event
        return event

    def of_kind(self, kind: str) -> list[dict[str, Any]]:
        return [event for (k, _), event in self.events.items() if k == kind]

    def write(self, relative: str, text: str) -> str:
        atomic_write_text(self.folder / relative, text)
        return relative

    def read(self, relative: str) -> str:
        try:
            return (self.folder / relative).read_text(encoding="utf-8")
        except OSError as exc:
            raise LaenetError(
                f"{self.folder}: the journal refers to {relative}, which cannot be read ({exc.strerror or exc})"
            ) from None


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
