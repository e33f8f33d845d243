"""The progress of long jobs, on stderr: one reporter for every command.

A job runs in stages (the iterations of a training, the trainings of a design round, the runs of an
experiment); each stage has units, of a known total or not.  In a terminal :class:`Progress` draws rich's live
bar per stage.  Redirected to a file (nohup, a cluster job, CI), where that display prints nothing until the
end, it prints plain lines instead: a line per finished unit, or at most one every ``every_s`` seconds for many
small units (PPO iterations), each ``[job] stage: done/total (p %), elapsed m:ss, ETA m:ss: text``.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from types import TracebackType
from typing import Any, TextIO

LINE_EVERY_S = 10.0  # seconds between progress lines for many small units (PPO iterations, evaluated batches)


def is_terminal(stream: TextIO | None = None) -> bool:
    """Whether ``stream`` (default stderr, where progress goes) is an interactive terminal."""
    stream = stream if stream is not None else sys.stderr
    return bool(getattr(stream, "isatty", lambda: False)())


def clock(seconds: float) -> str:
    """``1:05:09`` / ``5:09`` from a duration ``seconds`` (s)."""
    minutes, secs = divmod(int(round(seconds)), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes}:{secs:02d}"


class Progress:
    """A job's progress: :meth:`begin` a stage, :meth:`advance` per finished unit, :meth:`message` for a line
    worth keeping, :meth:`finish` a stage with its status.  Use it as a context manager (the live bar runs
    inside it).

    ``live`` (default: whether stderr is a terminal) picks rich's bar over lines; ``keep_units`` also prints
    each unit's text above the bar (the design loop's scores); ``clean`` rewrites every text before it is
    shown (design-reward's makes what a model wrote one printable line); ``enabled=False`` reports nothing.  In lines,
    :meth:`advance` prints when ``every_s`` seconds have passed since the last line (0: every unit), and always
    for a stage's first and last unit; the ETA extrapolates the mean time of the units finished in this stage,
    leaving out units that took no time (``cached``: results found on disk).
    """

    def __init__(
        self,
        job: str,
        *,
        every_s: float = 0.0,
        live: bool | None = None,
        keep_units: bool = False,
        enabled: bool = True,
        clean: Callable[[str], str] = str,
        stream: TextIO | None = None,
    ) -> None:
        self.job = job
        self.clean = clean
        self.every_s = every_s
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.live = enabled and (is_terminal(self.stream) if live is None else live)
        self.keep_units = keep_units
        self.stage = ""
        self.total: int | None = None
        self.done = 0
        self.cached = 0  # units found on disk in this stage (shown)
        self._idle = 0  # units that took no time: cached or finished before a resume (left out of the ETA)
        self._began = self._last = time.monotonic()
        self._bar: Any = None
        self._task: Any = None

    def __enter__(self) -> Progress:
        if self.live:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn
            from rich.progress import Progress as Bar

            self._bar = Bar(
                TextColumn("{task.description}"),
                BarColumn(bar_width=20),
                MofNCompleteColumn(),
                TimeElapsedColumn(),
                TextColumn("{task.fields[last]}"),
                console=Console(file=self.stream),
            )
            self._bar.start()
        return self

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, trace: TracebackType | None
    ) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None

    def begin(self, stage: str, total: int | None = None, done: int = 0) -> None:
        """A stage of ``total`` units (None: not known yet) starts, ``done`` of them already finished (on
        resume)."""
        stage = self.clean(stage)
        self.stage, self.total, self.done, self.cached, self._idle = stage, total, done, 0, done
        self._began = time.monotonic()
        self._last = float("-inf")
        if self._bar is not None:
            self._task = self._bar.add_task(stage, total=total, completed=done, last="")
        elif self.enabled and total is None:
            self.write("starting")

    def add_total(self, units: int) -> None:
        """``units`` more units belong to the stage (runs submitted as an experiment goes)."""
        self.total = (self.total or 0) + units
        if self._bar is not None:
            self._bar.update(self._task, total=self.total)

    def advance(self, text: str = "", *, done: int | None = None, cached: bool = False) -> None:
        """A unit is finished (``done``: the count of finished units instead of one more); ``cached``: it took
        no time."""
        text = self.clean(text)
        self.done = self.done + 1 if done is None else done
        self.cached += cached
        self._idle += cached
        if self.cached and text:
            text += f" ({self.cached} cached)"
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.update(self._task, completed=self.done, last=text)
            if self.keep_units and text:
                self._bar.console.print(f"  {text}", highlight=False, markup=False)
            return
        now = time.monotonic()
        last_unit = self.total is not None and self.done >= self.total
        if now - self._last >= self.every_s or last_unit or self.done - self._idle <= 1:
            self._last = now
            self.write(self._counts(now) + (f": {text}" if text else ""))

    def message(self, text: str) -> None:
        """A line worth keeping (a round's scores, the winner), outside the stage."""
        if not self.enabled:
            return
        text = self.clean(text)
        if self._bar is not None:
            self._bar.console.print(text, highlight=False, markup=False)
        else:
            self.write(text, in_stage=False)

    def finish(self, status: str) -> None:
        """The stage ends with ``status`` (``ok``, ``failed: …``)."""
        if not self.enabled:
            return
        status = self.clean(status)
        if self._bar is not None:
            total = max(self.total or 0, 1)
            self._bar.update(self._task, total=total, completed=total, last=status)
        else:
            self.write(status)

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
        worked = self.done - self._idle
        left = self.total - self.done
        eta = clock(elapsed / worked * left) if worked > 0 and left > 0 else ("0:00" if left <= 0 else "?")
        return f"{self.done}/{self.total}{share}, {clock(elapsed)} elapsed, ETA {eta}"
