"""Progress of long jobs in logs: plain lines on stderr when it is not a terminal.

In a terminal the commands draw rich's live display; redirected to a file (nohup, a cluster job, CI) that
display prints nothing until the end, so the commands print :class:`ProgressLines` instead: a line per
finished unit (a training, an experiment), or at most one every ``every_s`` seconds for many small units
(PPO iterations), each with the counts, the elapsed time and an estimate of the time left.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO


def is_terminal(stream: TextIO | None = None) -> bool:
    """Whether ``stream`` (default stderr, where progress goes) is an interactive terminal."""
    stream = stream if stream is not None else sys.stderr
    return bool(getattr(stream, "isatty", lambda: False)())


def clock(seconds: float) -> str:
    """``1:05:09`` / ``5:09`` from a duration ``seconds`` (s)."""
    minutes, secs = divmod(int(round(seconds)), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes}:{secs:02d}"


class ProgressLines:
    """Lines ``[job] stage: done/total (p %), elapsed m:ss, ETA m:ss: text`` on ``stream``.

    ``update`` prints when a unit finished and ``every_s`` seconds have passed since the last line (0: every
    unit), and always for the first and the last unit of a stage.  The ETA extrapolates the mean time per
    unit finished in this stage; units that took no time (cache hits) do not count toward it.
    """

    def __init__(self, job: str, every_s: float = 0.0, stream: TextIO | None = None) -> None:
        self.job = job
        self.every_s = every_s
        self.stream = stream if stream is not None else sys.stderr
        self.stage = ""
        self.total: int | None = None
        self.done = 0
        self.skipped = 0
        self._began = self._last = time.monotonic()

    def begin(self, stage: str, total: int | None = None, done: int = 0) -> None:
        """A stage of ``total`` units starts (``done`` of them already finished, e.g. on resume)."""
        self.stage, self.total, self.done, self.skipped = stage, total, done, done
        self._began = time.monotonic()
        self._last = float("-inf")

    def set_total(self, total: int) -> None:
        self.total = total

    def update(self, done: int | None = None, text: str = "", instant: bool = False) -> None:
        """``done`` units are finished (default: one more); ``instant`` marks a unit that took no time."""
        self.done = self.done + 1 if done is None else done
        self.skipped += instant
        now = time.monotonic()
        last_unit = self.total is not None and self.done >= self.total
        if now - self._last >= self.every_s or last_unit or self.done - self.skipped <= 1:
            self._last = now
            self.write(self._counts(now) + (f": {text}" if text else ""))

    def write(self, text: str, in_stage: bool = True) -> None:
        """One line (under the current stage's name unless ``in_stage`` is false), flushed at once."""
        prefix = f"[{self.job}] " + (f"{self.stage}: " if self.stage and in_stage else "")
        self.stream.write(prefix + text + "\n")
        self.stream.flush()

    def _counts(self, now: float) -> str:
        elapsed = now - self._began
        if self.total is None:
            return f"{self.done} done, {clock(elapsed)} elapsed"
        share = f" ({100 * self.done / self.total:.0f} %)" if self.total else ""
        worked = self.done - self.skipped
        left = self.total - self.done
        eta = clock(elapsed / worked * left) if worked > 0 and left > 0 else ("0:00" if left <= 0 else "?")
        return f"{self.done}/{self.total}{share}, {clock(elapsed)} elapsed, ETA {eta}"
