"""Training runs and their folders: :func:`train` (one run) and :func:`train_population` (P runs trained at once
by one :class:`~laenet.rl.ppo.PPOTrainer`, docs/llara.md#a-population-trained-at-once), each run with its own run
directory (:mod:`laenet.rl.rundir`), learning curve and checkpoints, resumable alone or together.

A population continues from its members' checkpoints; members that stopped at different iterations (a crash
between two members' checkpoint files, or a member added to a resumed population) first catch up in
populations of their own, so every member's curve is the one of an uninterrupted run.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from laenet.errors import LaenetError
from laenet.files import atomic_write_bytes
from laenet.model.rewards import RewardFn
from laenet.model.scenario import Scenario
from laenet.progress import LINE_EVERY_S, Progress
from laenet.rl.config import PPOConfig
from laenet.rl.policy_io import PPOPolicy
from laenet.rl.ppo import PPOTrainer
from laenet.rl.reward_check import policy_name, validate_reward
from laenet.rl.rollout import Member
from laenet.rl.rundir import CONFIG_FILE, RunWriter, open_run_dir, require_tensorboard


@dataclass
class TrainResult:
    policy: PPOPolicy
    history: list[dict[str, Any]]
    final_eval_latency_s: float
    initial_eval_latency_s: float
    iterations: int
    global_step: int
    wall_s: float
    config: PPOConfig
    run_dir: Path | None = None


@dataclass
class MemberStopped:
    """A member of a population that stopped before the end, and why (its reward failed, or its update was not
    finite); its run directory keeps the checkpoint of its last completed iteration."""

    reason: str
    iterations: int
    history: list[dict[str, Any]]
    config: PPOConfig
    run_dir: Path | None = None


@dataclass
class _Run:
    """One member's run: its folder, curve and last snapshot."""

    member: Member
    config: PPOConfig
    run_dir: Path | None
    checkpoint: dict[str, Any] | None
    writer: RunWriter | None = None
    history: list[dict[str, Any]] = field(default_factory=list)
    wall_before: float = 0.0
    last: dict[str, Any] | None = None
    stopped: str | None = None
    policy: PPOPolicy | None = None

    @property
    def iteration(self) -> int:
        return 0 if self.checkpoint is None else int(self.checkpoint["iteration"])


def train(
    scenario: Scenario,
    reward_fn: RewardFn,
    config: PPOConfig,
    out_dir: str | Path | None = None,
    progress: bool = True,
    resume: bool = False,
    run_info: Mapping[str, Any] | None = None,
    on_iteration: Callable[[dict[str, Any]], None] | None = None,
    label: str = "",
    overwrite: bool = False,
    tensorboard: bool = False,
    initial_actor: Mapping[str, torch.Tensor] | None = None,
) -> TrainResult:
    """Train a PPO policy with ``reward_fn`` on ``scenario`` (a population of one).

    With ``out_dir`` the run directory receives ``config.json`` (``config`` plus ``run_info``),
    ``metrics.csv``, ``checkpoint.pt`` after the first iteration, every ``checkpoint_every`` iterations and at
    the end, and the final ``policy.pt``; ``resume`` continues from its checkpoint.  A run directory left by a
    run stopped before its first checkpoint (with ``overwrite``: by any run) is emptied first, with a notice
    on stderr.  The reward is checked on one step before anything is written; a reward that fails later ends
    the run with a :class:`LaenetError`, its last completed iteration checkpointed.  On KeyboardInterrupt the
    last completed iteration is checkpointed and the interrupt re-raised.  ``on_iteration`` receives each
    iteration's metrics row.  ``tensorboard`` also writes every metrics row as TensorBoard scalars to
    ``out_dir/tensorboard`` (needs the ``tensorboard`` package).  ``initial_actor``: the actor's weights to start
    from instead of its initialisation (a resumed run takes them from its checkpoint).
    """
    result = train_population(
        scenario,
        [Member(reward_fn, config.seed, label, initial_actor)],
        config,
        out_dirs=None if out_dir is None else [out_dir],
        progress=progress,
        resume=resume,
        run_info=None if run_info is None else [run_info],
        on_iteration=None if on_iteration is None else (lambda _, row: on_iteration(row)),
        overwrite=overwrite,
        tensorboard=tensorboard,
    )[0]
    if isinstance(result, MemberStopped):
        raise LaenetError(result.reason)
    return result


def train_population(
    scenario: Scenario,
    members: Sequence[Member],
    config: PPOConfig,
    out_dirs: Sequence[str | Path | None] | None = None,
    progress: bool = True,
    resume: bool | Sequence[bool] = False,
    run_info: Sequence[Mapping[str, Any] | None] | None = None,
    on_iteration: Callable[[int, dict[str, Any]], None] | None = None,
    overwrite: bool = False,
    tensorboard: bool = False,
) -> list[TrainResult | MemberStopped]:
    """Train the ``members`` (each its reward and seed, the other settings ``config``'s) at once, member m in
    ``out_dirs[m]`` as :func:`train` would train it alone; ``resume`` (for all, or per member) continues a
    member from the checkpoint in its folder.  Every reward is checked before anything is written.  A member
    whose reward fails is stopped alone (:class:`MemberStopped`, the reason also in ``RUN_DIR/stopped.txt``)
    and the others go on.  ``on_iteration(m, row)`` receives member m's metrics rows."""
    if tensorboard:
        require_tensorboard()
    for member in members:
        validate_reward(scenario, member.reward_fn, policy_name(member.reward_fn, member.label))
    count = len(members)
    dirs = [None if d is None else Path(d) for d in (out_dirs or [None] * count)]
    resumes = [resume] * count if isinstance(resume, bool) else list(resume)
    infos = list(run_info or [None] * count)
    if not len(dirs) == len(resumes) == len(infos) == count:
        raise ValueError("out_dirs, resume and run_info need one entry per member")
    runs = []
    for member, run_dir, again in zip(members, dirs, resumes, strict=True):
        checkpoint = open_run_dir(run_dir, again, overwrite) if run_dir is not None else None
        runs.append(_Run(member, PPOConfig.from_dict({**config.to_dict(), "seed": member.seed}), run_dir, checkpoint))
    for run, info in zip(runs, infos, strict=True):
        _open(scenario, run, info, tensorboard)
    started = time.perf_counter()
    label = f"training {policy_name(members[0].reward_fn, members[0].label)}" + (
        f" (+{count - 1} members)" if count > 1 else ""
    )
    display = _Display(label, config.num_iterations, min(run.iteration for run in runs), progress)
    try:
        with display:
            while len(iterations := {run.iteration for run in runs if run.stopped is None}) > 1:  # catch up
                low = min(iterations)
                behind = [run for run in runs if run.iteration == low and run.stopped is None]
                _train(scenario, config, behind, min(iterations - {low}), started, on_iteration, runs, display)
            _train(scenario, config, runs, config.num_iterations, started, on_iteration, runs, display)
    except KeyboardInterrupt:
        for run in runs:
            if run.writer is not None:
                if run.last is not None:
                    run.writer.checkpoint(run.last)
                run.writer.close()
        raise
    return [_result(run) for run in runs]


def _open(scenario: Scenario, run: _Run, info: Mapping[str, Any] | None, tensorboard: bool) -> None:
    """Read a member's checkpoint and write its ``config.json``."""
    name = policy_name(run.member.reward_fn, run.member.label)
    if run.checkpoint is not None:
        run.history = list(run.checkpoint["history"])
        run.wall_before = float(run.checkpoint["wall_s"])
        run.last = run.checkpoint
    if run.run_dir is None:
        return
    run.run_dir.mkdir(parents=True, exist_ok=True)
    payload = {
        "scenario": scenario.model_dump(mode="json"),
        "policy_name": name,
        **(info or {}),
        "ppo": run.config.to_dict(),
    }
    atomic_write_bytes(run.run_dir / CONFIG_FILE, (json.dumps(payload, indent=2) + "\n").encode())
    purge = 1 + (0 if run.checkpoint is None else int(run.checkpoint["global_step"]))
    run.writer = RunWriter(run.run_dir, purge_step=purge, tensorboard=tensorboard)
    run.writer.stopped(None)


def _train(
    scenario: Scenario,
    config: PPOConfig,
    runs: list[_Run],
    until: int,
    started: float,
    on_iteration: Callable[[int, dict[str, Any]], None] | None,
    everyone: list[_Run],
    display: _Display,
) -> None:
    """Train the members of ``runs`` (all at one iteration) together until iteration ``until``; members that
    stop are recorded, the others' snapshots and files kept up to date."""
    going = [run for run in runs if run.stopped is None]
    if not going:
        return
    trainer = PPOTrainer(scenario, None, config, members=[run.member for run in going])
    if any(run.checkpoint is not None for run in going):  # members without one start afresh
        initial = trainer.member_states()
        trainer.load_member_states(
            [initial[m] if run.checkpoint is None else run.checkpoint for m, run in enumerate(going)]
        )

    def snapshot(states: list[dict[str, Any]]) -> None:
        wall = time.perf_counter() - started
        for run, state in zip(going, states, strict=True):
            if run.stopped is None:
                run.last = {**state, "history": list(run.history), "wall_s": run.wall_before + wall}
                run.checkpoint = run.last

    unevaluated = [m for m, run in enumerate(going) if not run.history]
    for m, latency in zip(unevaluated, trainer.evaluate_members(unevaluated) if unevaluated else [], strict=True):
        run = going[m]
        run.history.append({"iteration": 0, "global_step": 0, "wall_s": 0.0, "eval_latency_s": latency})
        if run.writer is not None:
            run.writer.metrics(run.history)
    snapshot(trainer.member_states())
    while trainer.iteration < until and any(run.stopped is None for run in going):
        rows = trainer.run_iteration()
        for m, run in enumerate(going):
            if run.stopped is None and m in trainer.stopped:
                _stop(run, trainer.stopped[m])
        on = [m for m, run in enumerate(going) if run.stopped is None]
        if on and (trainer.iteration % config.eval_every == 0 or trainer.iteration == config.num_iterations):
            for m, latency in zip(on, trainer.evaluate_members(on), strict=True):
                rows[m]["eval_latency_s"] = latency
        wall = time.perf_counter() - started
        for m in on:
            rows[m]["wall_s"] = going[m].wall_before + wall
            going[m].history.append(rows[m])
        snapshot(trainer.member_states())
        for run, row in zip(going, rows, strict=True):
            if run.stopped is not None:
                continue
            if run.writer is not None and run.last is not None:
                run.writer.metrics(run.history)
                if trainer.iteration % config.checkpoint_every == 0 or trainer.iteration == 1:
                    run.writer.checkpoint(run.last)
            if on_iteration is not None:
                on_iteration(everyone.index(run), row)
        display.advance(trainer.iteration, everyone)
    if until == config.num_iterations:
        for m, run in enumerate(going):
            if run.stopped is None:
                run.policy = trainer.policy(m)
                if run.writer is not None and run.last is not None:
                    run.writer.checkpoint(run.last)
                    run.writer.policy(run.policy)
                    run.writer.close()


def _stop(run: _Run, reason: str) -> None:
    """Member ``run`` stopped during this iteration: its folder keeps the last completed one, and the reason."""
    run.stopped = reason
    if run.writer is not None:
        if run.last is not None:
            run.writer.checkpoint(run.last)
        run.writer.stopped(reason)
        run.writer.close()


def _result(run: _Run) -> TrainResult | MemberStopped:
    if run.stopped is not None:
        return MemberStopped(run.stopped, len(run.history) - 1, run.history, run.config, run.run_dir)
    evaluated = [r["eval_latency_s"] for r in run.history if "eval_latency_s" in r]
    assert run.last is not None and run.policy is not None
    return TrainResult(
        policy=run.policy,
        history=run.history,
        final_eval_latency_s=evaluated[-1],
        initial_eval_latency_s=evaluated[0],
        iterations=int(run.last["iteration"]),
        global_step=int(run.last["global_step"]),
        wall_s=float(run.last["wall_s"]),
        config=run.config,
        run_dir=run.run_dir,
    )


class _Display:
    """The progress of a population (:class:`laenet.progress.Progress`): a live bar in a terminal, else a line
    every :data:`laenet.progress.LINE_EVERY_S` s."""

    def __init__(self, label: str, total: int, done: int, enabled: bool) -> None:
        self.bar = Progress(label.replace("training ", "train ", 1), every_s=LINE_EVERY_S, enabled=enabled)
        self.total, self.done = total, done

    def __enter__(self) -> _Display:
        self.bar.__enter__()
        self.bar.begin("iterations", self.total, done=self.done)
        return self

    def __exit__(self, *exc: object) -> None:
        self.bar.__exit__(None, None, None)

    def advance(self, iteration: int, runs: list[_Run]) -> None:
        going = [run for run in runs if run.stopped is None]
        status = _status(going[0].history) if going else "every member stopped"
        if len(runs) > 1:
            status += f" (member 1 of {len(runs)}, {len(runs) - len(going)} stopped)"
        done = min(run.iteration for run in runs if run.stopped is None) if going else iteration
        step = going[0].last["global_step"] if going and going[0].last else 0
        self.bar.advance(f"step {step}, {status}", done=done)


def _status(history: list[dict[str, Any]]) -> str:
    latency = next((r["eval_latency_s"] for r in reversed(history) if "eval_latency_s" in r), float("nan"))
    ret = next((r["episode_return"] for r in reversed(history) if "episode_return" in r), float("nan"))
    return f"eval latency {latency:.2f} s  episode return {ret:.1f}"
