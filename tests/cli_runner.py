"""Running ``laenet`` in-process in tests: exit status, stdout and stderr of one command line, and a Ctrl-C in
the middle of a training."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import pytest

from laenet.cli import main
from laenet.rl.ppo import PPOTrainer


def run_cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    try:
        main(list(argv))
        code = 0
    except SystemExit as exc:
        code = int(exc.code or 0)
    out, err = capsys.readouterr()
    return code, out, err


@contextmanager
def ctrl_c_at_iteration(monkeypatch: pytest.MonkeyPatch, n: int = 2) -> Iterator[None]:
    """Inside the block the ``n``-th PPO iteration started raises KeyboardInterrupt, as a Ctrl-C would."""
    original = PPOTrainer.run_iteration
    calls = {"n": 0}

    def interrupted(self: PPOTrainer) -> list[dict]:
        calls["n"] += 1
        if calls["n"] == n:
            raise KeyboardInterrupt
        return original(self)

    monkeypatch.setattr(PPOTrainer, "run_iteration", interrupted)
    try:
        yield
    finally:
        monkeypatch.setattr(PPOTrainer, "run_iteration", original)
