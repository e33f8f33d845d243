"""Scoring candidate rewards (paper eq. 28, ``F_Eval``) and the reflection on their training (Eureka-style).

A candidate is scored by what the paper optimises, never by its own reward: PPO is trained with it for a
fixed budget (:class:`EvaluationConfig`), and the trained policy's mean episode latency ``max_n T_total_n``
on held-out episodes (docs/model.md#policies-and-the-evaluator: ``eval_episodes`` episodes from ``eval_seed``, far
from the training seeds)
is its score, lower is better.  :func:`train_candidate` does one such training; it runs in a worker process
and loads the candidate from its file with :func:`laenet.rewards.load_reward`.  A reward that breaks
training (an exception, NaN, a timeout) yields an outcome with ``error`` instead of a score.

Trainings run on a :class:`LocalRunner` (a process per training forked from the sandbox's preloaded
forkserver, ``workers`` at a time, one torch thread each, ending themselves when the main process dies) or a
:class:`RayRunner` (one Ray task per training), both behind :func:`make_runner`.

:func:`reflection_notes` turns the per-component statistics of a training into the findings the refinement
prompt reports: each component's share of the reward, and flags for a constant or a dominating component.
"""

from __future__ import annotations

import math
import os
import shutil
import signal
import tempfile
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from multiprocessing.connection import Connection, wait
from multiprocessing.process import BaseProcess
from pathlib import Path
from typing import Any, Protocol

import torch

from laenet.design.sandbox import forkserver_context
from laenet.errors import LaenetError
from laenet.evaluate import evaluate_policy
from laenet.ppo import CHECKPOINT_FILE, PPOConfig, TrainResult, train
from laenet.rewards import RewardFn, load_reward
from laenet.scenario import Scenario, parse_scenario

ROLLOUT_SLOTS = PPOConfig().num_steps  # slots per env and PPO iteration
CONSTANT_SPREAD = 0.02  # a component whose range over training is below 2 % of its mean magnitude is constant
DOMINANT_SHARE = 0.8  # a component with 80 % of the reward's magnitude dominates it
MIN_POINTS_FOR_TREND = 3
WATCH_MAIN_S = 1.0


@dataclass(frozen=True)
class EvaluationConfig:
    """The evaluation configuration ``Phi`` of eq. 28: training budget, held-out episodes, time limit."""

    train_steps: int = 16_384  # environment slots of one training, over all envs
    num_envs: int = 32
    eval_episodes: int = 100
    eval_seed: int = 1_000_000  # episodes eval_seed, eval_seed + 1, ...; training uses seeds >= 2**32
    curve_points: int = 8  # deterministic evaluations during training, for the latency curve
    train_timeout_s: float = 1800.0

    def __post_init__(self) -> None:
        for name in ("train_steps", "num_envs", "eval_episodes", "curve_points"):
            if getattr(self, name) < 1:
                raise LaenetError(f"{name.replace('_', '-')} must be at least 1, got {getattr(self, name)}")
        if self.train_timeout_s <= 0:
            raise LaenetError(f"the training time limit must be positive, got {self.train_timeout_s} s")

    def ppo_config(self, seed: int) -> PPOConfig:
        """PPO with the defaults of docs/model.md#gae-ppo-v-a-gae-ppo-strategy and this budget; a checkpoint after
        every iteration."""
        iterations = max(1, self.train_steps // (self.num_envs * ROLLOUT_SLOTS))
        return PPOConfig(total_steps=self.train_steps, num_envs=self.num_envs, seed=seed,
                         eval_every=max(1, iterations // self.curve_points), checkpoint_every=1)


@dataclass(frozen=True)
class TrainingJob:
    """One training of one reward on one seed, self-contained so that it can travel to a worker."""

    key: str  # "<candidate>/s<seed>"
    candidate: str
    seed: int
    reward: str  # a built-in reward name or an absolute "FILE.py:reward"
    scenario: dict[str, Any]  # Scenario.model_dump(mode="json")
    config: EvaluationConfig
    code: str | None = None  # the candidate's source, for a worker that cannot read FILE (a remote Ray node)
    run_dir: str | None = None  # checkpoints go here, and a training found here is continued


@dataclass(frozen=True)
class TrainingOutcome:
    """The score of one training (``latency_s``) or why it failed (``error``), with its statistics."""

    key: str
    candidate: str
    seed: int
    latency_s: float | None = None
    error: str | None = None
    components: dict[str, list[float]] = field(default_factory=dict)  # per-episode sums, one per iteration
    latency_curve: list[float] = field(default_factory=list)  # deterministic evaluations during training
    wall_s: float = 0.0

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> TrainingOutcome:
        return cls(**{name: data[name] for name in cls.__dataclass_fields__ if name in data})


class TrainingTimeout(LaenetError):
    """A training ran past ``train_timeout_s``."""


# ------------------------------------------------------------------------------------------- the worker
def _reward_fn(job: TrainingJob) -> RewardFn:
    """The job's reward, from its file, or from its code where the file is not on this machine."""
    if ":" not in job.reward or job.code is None or Path(job.reward.rsplit(":", 1)[0]).is_file():
        return load_reward(job.reward)
    file_name, func = job.reward.rsplit(":", 1)
    with tempfile.TemporaryDirectory(prefix="laenet-reward-") as folder:
        path = Path(folder) / Path(file_name).name
        path.write_text(job.code, encoding="utf-8")
        return load_reward(f"{path}:{func}")


def _alarm(seconds: float) -> None:
    """Raise :class:`TrainingTimeout` in ``seconds`` (0 cancels); only the main thread can take signals."""
    if threading.current_thread() is not threading.main_thread():
        return

    def expire(signum: int, frame: object) -> None:
        raise TrainingTimeout(f"exceeded the time limit of {seconds:g} s")

    if seconds > 0:
        signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)


def _train(job: TrainingJob, scenario: Scenario, reward_fn: RewardFn) -> TrainResult:
    """PPO in the job's run directory, continuing the training found there."""
    run_dir = Path(job.run_dir) if job.run_dir is not None else None
    resume = run_dir is not None and (run_dir / CHECKPOINT_FILE).is_file()
    if run_dir is not None and not resume and run_dir.exists():
        shutil.rmtree(run_dir)  # a start that died before its first checkpoint
    return train(scenario, reward_fn, job.config.ppo_config(job.seed), out_dir=run_dir, progress=False,
                 resume=resume, run_info={"reward": job.reward, "candidate": job.candidate}, label=job.candidate)


def component_series(history: Sequence[Mapping[str, Any]]) -> dict[str, list[float]]:
    """Each reward component's per-episode sum, one value per training iteration that finished episodes."""
    names = list(dict.fromkeys(key[len("reward/"):] for row in history for key in row if key.startswith("reward/")))
    return {name: [float(row[f"reward/{name}"]) for row in history if f"reward/{name}" in row] for name in names}


def train_candidate(job: TrainingJob) -> TrainingOutcome:
    """Train PPO with the job's reward and score the policy on the held-out episodes (eq. 28)."""
    started = time.perf_counter()
    cfg = job.config
    _alarm(cfg.train_timeout_s)
    try:
        scenario = parse_scenario(job.scenario, f"scenario of training {job.key}")
        result = _train(job, scenario, _reward_fn(job))
        latency = evaluate_policy(scenario, result.policy, cfg.eval_episodes, cfg.eval_seed).latency_mean_s
    except LaenetError as exc:
        return TrainingOutcome(job.key, job.candidate, job.seed, error=f"training failed: {exc}",
                               wall_s=time.perf_counter() - started)
    except Exception as exc:  # a reward can break training anywhere (e.g. huge values that turn into NaN)
        message = (str(exc).strip().splitlines() or [""])[0][:300]
        return TrainingOutcome(job.key, job.candidate, job.seed,
                               error=f"training failed: {type(exc).__name__}: {message}",
                               wall_s=time.perf_counter() - started)
    finally:
        _alarm(0)
    if not math.isfinite(latency):
        return TrainingOutcome(job.key, job.candidate, job.seed, error="the trained policy's latency is not finite",
                               wall_s=time.perf_counter() - started)
    curve = [float(row["eval_latency_s"]) for row in result.history if "eval_latency_s" in row]
    return TrainingOutcome(job.key, job.candidate, job.seed, latency_s=latency,
                           components=component_series(result.history), latency_curve=curve,
                           wall_s=time.perf_counter() - started)


# ------------------------------------------------------------------------------------------ reflection
def reflection_notes(components: Mapping[str, Sequence[float]]) -> list[str]:
    """Each component's share of the reward's magnitude, and flags for constant or dominating components."""
    series = {name: list(values) for name, values in components.items() if values}
    if not series:
        return ["the reward reports no components: return (rewards, components) to see each term's statistics"]
    magnitude = {name: sum(abs(v) for v in values) / len(values) for name, values in series.items()}
    total = sum(magnitude.values())
    notes = []
    for name, values in series.items():
        share = magnitude[name] / total if total > 0 else 0.0
        note = f"{name}: {share:.0%} of the reward's magnitude"
        spread = max(values) - min(values)
        if len(values) >= MIN_POINTS_FOR_TREND and spread <= CONSTANT_SPREAD * magnitude[name]:
            note += "; nearly constant over training, so it gives the policy little signal"
        if len(series) > 1 and share >= DOMINANT_SHARE:
            note += "; it dominates the reward, the other terms barely matter"
        notes.append(note)
    return notes


# -------------------------------------------------------------------------------------------- runners
OnDone = Callable[[TrainingOutcome], None]


class Runner(Protocol):
    """Runs trainings and reports each outcome as it arrives; ``close`` stops whatever still runs."""

    def run(self, jobs: Sequence[TrainingJob], on_done: OnDone) -> dict[str, TrainingOutcome]: ...

    def close(self) -> None: ...


def _running(pid: int) -> bool:
    """Whether process ``pid`` exists and is not a zombie (Linux ``/proc``)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state not in ("Z", "X")


def _watch_main(pid: int) -> None:
    """End this worker once the main process is gone (a killed ``design-reward``): the forkserver it was
    forked from outlives the main process while any of its children lives, so the parent tells nothing."""
    while _running(pid):
        time.sleep(WATCH_MAIN_S)
    os._exit(1)


def _init_worker(main_pid: int) -> None:
    """One torch thread per worker; Ctrl-C is the main process's to handle (it kills the workers)."""
    torch.set_num_threads(1)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    threading.Thread(target=_watch_main, args=(main_pid,), daemon=True).start()


class LocalRunner:
    """Trainings on this machine, at most ``workers`` at a time, each in a process of its own forked from the
    sandbox's preloaded forkserver (milliseconds, no re-import of torch).

    A process per training means that a training stopped by its time limit in the middle of anything leaves
    no half-initialised state behind, that a training whose process dies (killed for memory, a crash in
    native code) is a failure of exactly that candidate, and that an interrupt ends the running trainings
    by killing their processes (their last checkpoints stay).
    """

    def __init__(self, workers: int) -> None:
        if workers < 1:
            raise LaenetError(f"--workers must be at least 1, got {workers}")
        self.workers = workers
        self._running: dict[Connection, tuple[BaseProcess, TrainingJob]] = {}

    def run(self, jobs: Sequence[TrainingJob], on_done: OnDone) -> dict[str, TrainingOutcome]:
        context = forkserver_context()
        waiting = list(jobs)
        outcomes: dict[str, TrainingOutcome] = {}
        try:
            while waiting or self._running:
                while waiting and len(self._running) < self.workers:
                    job = waiting.pop(0)
                    receiver, sender = context.Pipe(duplex=False)
                    process = context.Process(target=_worker_main, args=(sender, job, os.getpid()), daemon=True,
                                              name=f"laenet-training-{job.key}")
                    process.start()
                    sender.close()
                    self._running[receiver] = (process, job)
                for receiver in wait(list(self._running)):
                    process, job = self._running.pop(receiver)
                    outcome = _receive(receiver, process, job)
                    outcomes[job.key] = outcome
                    on_done(outcome)
        except BaseException:
            self.close()
            raise
        return outcomes

    def close(self) -> None:
        """Kill the trainings still running."""
        running, self._running = self._running, {}
        for process, _ in running.values():
            process.kill()
        for receiver, (process, _) in running.items():
            process.join()
            receiver.close()


def _worker_main(conn: Connection, job: TrainingJob, main_pid: int) -> None:
    """Body of a training process."""
    _init_worker(main_pid)
    conn.send(train_candidate(job))


def _receive(receiver: Connection, process: BaseProcess, job: TrainingJob) -> TrainingOutcome:
    """The outcome a training process sent, or the failure of one that died without sending it."""
    try:
        outcome = receiver.recv()
    except EOFError:
        process.join()
        code = process.exitcode
        how = f"signal {signal.Signals(-code).name}" if code is not None and code < 0 else f"exit code {code}"
        outcome = TrainingOutcome(job.key, job.candidate, job.seed,
                                  error=f"training failed: its process died ({how}; e.g. killed by the system "
                                        "for using too much memory)")
    receiver.close()
    process.join()
    return outcome


class RayRunner:
    """Trainings as Ray tasks (one CPU each) on the cluster at ``address`` (``local`` starts one here).

    Workers need ``laenet`` installed; a job carries the candidate's code, so no shared file system is needed.
    Ray trainings keep no checkpoints: an interrupted one starts again when resumed.
    """

    def __init__(self, address: str) -> None:
        try:
            import ray
        except ImportError:
            raise LaenetError(f"--ray-address {address}: Ray is not installed (pip install 'laenet[ray]')") from None
        self._ray = ray
        try:
            ray.init(address=address, ignore_reinit_error=True, log_to_driver=False, include_dashboard=False)
        except Exception as exc:  # Ray raises many kinds of errors for an unusable address
            raise LaenetError(f"cannot connect to Ray at '{address}': {type(exc).__name__}: {exc}") from None
        self._task = ray.remote(num_cpus=1, max_retries=0)(_train_on_ray)
        self._pending: list[Any] = []

    def run(self, jobs: Sequence[TrainingJob], on_done: OnDone) -> dict[str, TrainingOutcome]:
        ray = self._ray
        refs = {self._task.remote(job): job for job in jobs}
        self._pending = list(refs)
        outcomes: dict[str, TrainingOutcome] = {}
        try:
            while self._pending:
                done, self._pending = ray.wait(self._pending, num_returns=1)
                for ref in done:
                    job = refs[ref]
                    try:
                        outcome = ray.get(ref)
                    except ray.exceptions.RayError as exc:
                        first = (str(exc).strip().splitlines() or [""])[0][:300]
                        outcome = TrainingOutcome(job.key, job.candidate, job.seed,
                                                  error=f"training failed: the Ray task failed ({first})")
                    outcomes[job.key] = outcome
                    on_done(outcome)
        except BaseException:
            self.close()
            raise
        return outcomes

    def close(self) -> None:
        """Cancel the trainings still running and disconnect from the cluster (a ``local`` one ends)."""
        for ref in self._pending:
            self._ray.cancel(ref, force=True)
        self._pending = []
        self._ray.shutdown()


def _train_on_ray(job: TrainingJob) -> TrainingOutcome:
    torch.set_num_threads(1)
    return train_candidate(job)


def make_runner(workers: int, ray_address: str | None) -> Runner:
    """A :class:`RayRunner` when an address is given (or ``RAY_ADDRESS`` is set), else a :class:`LocalRunner`."""
    address = ray_address or os.environ.get("RAY_ADDRESS")
    return RayRunner(address) if address else LocalRunner(workers)
