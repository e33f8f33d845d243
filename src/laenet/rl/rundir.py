"""The run directory of ``laenet train``: ``config.json``, ``metrics.csv``, ``checkpoint.pt``, ``policy.pt`` and,
when asked for, TensorBoard event files in ``tensorboard/`` (:class:`RunWriter`); checking, clearing and
resuming one (:func:`open_run_dir`).  Every file is written to a temporary name and renamed."""

from __future__ import annotations

import csv
import importlib.util
import io
import math
import shutil
import sys
from pathlib import Path
from typing import Any

import torch

from laenet.errors import LaenetError
from laenet.files import atomic_write_bytes
from laenet.rl.policy_io import POLICY_FILE, PPOPolicy

CHECKPOINT_FILE = "checkpoint.pt"
METRICS_FILE = "metrics.csv"
CONFIG_FILE = "config.json"
STOPPED_FILE = "stopped.txt"  # why a member of a population stopped (its reward failed), one line
# /2: the environment's own state_dict; /3: Adam on one vector; /4: the environment's typed state (laenet-env-state/2)
CHECKPOINT_FORMAT = "laenet-ppo-checkpoint/4"
RUN_FILES = (CONFIG_FILE, METRICS_FILE, CHECKPOINT_FILE, POLICY_FILE, STOPPED_FILE, "tensorboard")


def atomic_torch_save(obj: Any, path: Path) -> None:
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    atomic_write_bytes(path, buffer.getvalue())


def metrics_csv(history: list[dict[str, Any]]) -> bytes:
    """The metrics history as CSV (columns: the union of every row's keys, in order of appearance)."""
    columns: list[str] = []
    for row in history:
        columns.extend(k for k in row if k not in columns)
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=columns, restval="", lineterminator="\n")
    writer.writeheader()
    writer.writerows(history)
    return text.getvalue().encode()


def require_tensorboard() -> None:
    """Refuse ``--tensorboard`` with one line where the optional ``tensorboard`` package is missing."""
    if importlib.util.find_spec("tensorboard") is None:
        raise LaenetError("--tensorboard needs the tensorboard package: pip install 'laenet[tensorboard]'")


class RunWriter:
    """The files of a run directory: config, metrics, checkpoint, policy (and TensorBoard event files in
    ``tensorboard/`` when asked for)."""

    def __init__(self, run_dir: Path, purge_step: int, tensorboard: bool) -> None:
        self.run_dir = run_dir
        self.tensorboard = None
        if tensorboard:
            require_tensorboard()
            from torch.utils.tensorboard import SummaryWriter

            self.tensorboard = SummaryWriter(str(run_dir / "tensorboard"), purge_step=purge_step)

    def metrics(self, history: list[dict[str, Any]]) -> None:
        atomic_write_bytes(self.run_dir / METRICS_FILE, metrics_csv(history))
        if self.tensorboard is not None and history:
            row = history[-1]
            for key, value in row.items():
                if key not in ("iteration", "global_step") and isinstance(value, float) and math.isfinite(value):
                    self.tensorboard.add_scalar(key, value, int(row["global_step"]))

    def checkpoint(self, state: dict[str, Any]) -> None:
        atomic_torch_save(state, self.run_dir / CHECKPOINT_FILE)

    def policy(self, policy: PPOPolicy) -> None:
        atomic_torch_save(policy.state_dict(), self.run_dir / POLICY_FILE)

    def stopped(self, reason: str | None) -> None:
        """Record why the run stopped (None: it goes on, the record of an earlier stop is removed)."""
        path = self.run_dir / STOPPED_FILE
        if reason is None:
            path.unlink(missing_ok=True)
        else:
            atomic_write_bytes(path, (reason + "\n").encode())

    def close(self) -> None:
        if self.tensorboard is not None:
            self.tensorboard.close()


def clear_run_dir(run_dir: Path, overwrite: bool = False) -> bool:
    """Empty a run directory left by a run stopped before its first checkpoint (with ``overwrite``: by any
    run), so that a new run can start there; True if files were removed.  A folder holding anything but a
    run's files is left alone (and :func:`prepare_run_dir` refuses it)."""
    if not run_dir.is_dir():
        return False
    entries = list(run_dir.iterdir())
    names = {p.name for p in entries}
    is_run = all(name in RUN_FILES or (name.startswith(".") and name.endswith(".tmp")) for name in names)
    if not names or not is_run or (not overwrite and names & {CHECKPOINT_FILE, POLICY_FILE}):
        return False
    for entry in entries:
        if entry.is_dir():
            shutil.rmtree(entry)
        else:
            entry.unlink()
    return True


def prepare_run_dir(run_dir: Path, resume: bool) -> dict[str, Any] | None:
    """Check the run directory; with ``resume``, return its checkpoint."""
    if resume:
        path = run_dir / CHECKPOINT_FILE
        if not path.is_file():
            raise LaenetError(
                f"{run_dir}: no checkpoint to resume ({CHECKPOINT_FILE} missing; a run stopped before "
                "its first checkpoint starts afresh without --resume)"
            )
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # a truncated or foreign file
            raise LaenetError(f"{path}: cannot read the checkpoint ({type(exc).__name__}: {exc})") from None
        if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
            found = state.get("format") if isinstance(state, dict) else None
            raise LaenetError(
                f"{path}: not a laenet PPO checkpoint of this version"
                + (f" (format {found}, this laenet reads {CHECKPOINT_FORMAT})" if found else "")
            )
        return state
    if run_dir.exists() and (not run_dir.is_dir() or any(run_dir.iterdir())):
        raise LaenetError(
            f"{run_dir} already exists and is not empty (use --resume to continue it, --overwrite "
            "to replace a run in it, or choose another --out)"
        )
    return None


def open_run_dir(run_dir: Path, resume: bool, overwrite: bool = False) -> dict[str, Any] | None:
    """Make ``run_dir`` ready for a run: empty it where :func:`clear_run_dir` may (with a notice on stderr),
    then check it with :func:`prepare_run_dir`; with ``resume``, return its checkpoint."""
    if not resume and clear_run_dir(run_dir, overwrite):
        what = "the previous run (--overwrite)" if overwrite else "a run stopped before its first checkpoint"
        sys.stderr.write(f"laenet: notice: {run_dir} held {what}; starting afresh\n")
    return prepare_run_dir(run_dir, resume)
