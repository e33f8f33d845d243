"""Scoring candidate rewards (paper eq. 38, ``F_Eval``) and the reflection on their training (Eureka-style).

A candidate is scored by what the paper optimises, never by its own reward: PPO is trained with it for a
fixed budget (:class:`EvaluationConfig`), and the trained policy's mean episode latency ``max_n T_total_n``
on held-out episodes is its score, lower is better.  The held-out episodes of a design run start at a
seed drawn in this process from a secret of the run (:func:`heldout_seed`) that no child but the scoring
one ever sees, in a seed range disjoint from the training episodes.  :func:`train_candidate` does one
training with :func:`train_isolated`: the candidate's reward runs in an isolated child of its own with no
writable folder (:mod:`laenet.design.sandbox.remote_reward`), PPO in another isolated child that never imports it
and whose only writable folder is the run folder, and the policy file left there is scored by a fresh
isolated process that loads it as plain tensors (docs/trust-boundary.md#trust-boundary).  The score is that
process's number; what the training child reports (its reward components and evaluation curve) is
validated and only shown to the designer.  A reward that breaks training (an exception, NaN, a timeout, a
dead process, a limit) yields an outcome with ``error`` instead of a score.

Trainings run on a :class:`LocalRunner` (``workers`` at a time, each in children of its own) or a
:class:`RayRunner` (one Ray task per training, running the same children on its node), both behind
:func:`make_runner`.

:func:`reflection_notes` turns the per-component statistics of a training into the findings the refinement
prompt reports: each component's share of the reward, and flags for a constant or a dominating component.
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import math
import os
import secrets
import shutil
import tempfile
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol

from laenet.design.config import EvaluationConfig
from laenet.design.sandbox.check import default_isolation
from laenet.design.sandbox.isolation import (
    EXIT_GRACE_S,
    Child,
    ChildExit,
    ChildLimits,
    Isolation,
    Mode,
    memory_file,
)
from laenet.design.sandbox.untrusted import finite_number, hand_over, plain_text, read_regular_file, sanitise
from laenet.errors import LaenetError
from laenet.model.rewards import RewardRef
from laenet.model.scenario import Scenario, parse_scenario
from laenet.parallel import check_workers, connect_ray, ray_completed
from laenet.rl.config import PPOConfig
from laenet.rl.policy_io import POLICY_FILE
from laenet.rl.rundir import CHECKPOINT_FILE

CONSTANT_SPREAD = 0.02  # a component whose range over training is below 2 % of its mean magnitude is constant
DOMINANT_SHARE = 0.8  # a component with 80 % of the reward's magnitude dominates it
MIN_POINTS_FOR_TREND = 3
CONSTANT_RELATIVE = 1e-9  # a term statistic's spread below this share of the mean's magnitude is rounding noise
MAX_COMPONENTS = 32  # statistics a training child may report back
MAX_SERIES = 10_000
MAX_NAME_CHARS = 64
MAX_POLICY_BYTES = 16 << 20
TRAIN_MEMORY_MB = 4096  # memory a training may add to its ready process
TRAIN_FILE_MB = 256  # largest file a training may write (checkpoints, metrics)
REWARD_MEMORY_MB = 1024  # memory a candidate's reward process may add to its ready process
HELDOUT_FILE = "heldout.key"  # the run's secret, in the design run's folder (mode 0600), never in a child
HELDOUT_SECRET_ENV = "LAENET_HELDOUT_SECRET"  # a passphrase that fixes a new run's secret (to repeat a run)
HELDOUT_BASE = 1 << 40  # held-out episodes start in [2^40, 2^40 + 2^60): evaluation seeds, none of laenet's defaults
HELDOUT_SPAN = 1 << 60


@dataclass(frozen=True)
class TrainingJob:
    """One training of one reward on one seed, self-contained so that it can travel to a worker."""

    key: str  # "<candidate>/s<seed>"
    candidate: str
    seed: int
    reward: str  # a built-in reward name or an absolute "FILE.py:reward"
    scenario: dict[str, Any]  # Scenario.model_dump(mode="json")
    config: EvaluationConfig
    code: str | None = None  # the candidate's source (else FILE is read); the reward child runs this code
    run_dir: str | None = None  # checkpoints go here, and a training found here is continued
    heldout_seed: int | None = None  # first held-out episode (from the run's secret); None: config.eval_seed
    spec: dict[str, Any] | None = None  # a structured answer (laenet.model.reward_language): built, not run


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
    heldout_episodes: int = 0  # held-out episodes that scored it (0 when it was not scored)
    term_stats: dict[str, dict[str, float | None]] = field(default_factory=dict)  # term_statistics of its training

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> TrainingOutcome:
        return cls(**{name: data[name] for name in cls.__dataclass_fields__ if name in data})


def held_out_episodes(job: TrainingJob) -> tuple[int, int]:
    """``(episodes, first seed)`` of the held-out episodes that score a training (eq. 38), whichever way it
    was trained: the one source of the scoring seeds (the run's secret seed, else ``config.eval_seed``)."""
    seed = job.config.eval_seed if job.heldout_seed is None else job.heldout_seed
    return job.config.eval_episodes, seed


# ------------------------------------------------------------------------------------ isolated training
@dataclass(frozen=True)
class IsolatedTraining:
    """What came of a training in an isolated child: the scoring process's latency (trusted), or an error,
    and the child's own statistics (validated, but only ever shown to the designer)."""

    latency_s: float | None
    error: str | None
    components: dict[str, list[float]]
    latency_curve: list[float]


def reward_source(reward: str, code: str | None) -> tuple[str | None, str]:
    """``(code, function)`` of a reward: None and the name for a built-in, else the candidate's ``code`` when
    given (an accepted answer, bounded by the sandbox) or the source of ``FILE.py`` (:meth:`RewardRef.read`)
    and the function's name."""
    if not RewardRef.is_ref(reward):
        return None, reward
    ref = RewardRef.parse(reward)
    return (ref.read() if code is None else code), ref.function


def _components(value: Any) -> dict[str, list[float]] | None:
    if not isinstance(value, dict) or len(value) > MAX_COMPONENTS:
        return None
    series = {}
    for name, values in value.items():
        label = plain_text(name, MAX_NAME_CHARS)
        if not label or not isinstance(values, list) or len(values) > MAX_SERIES:
            return None
        numbers = [finite_number(v) for v in values]
        if any(v is None for v in numbers):
            return None
        series[label] = [float(v) for v in numbers if v is not None]
    return series


def _numbers(value: Any) -> list[float] | None:
    if not isinstance(value, list) or len(value) > MAX_SERIES:
        return None
    numbers = [finite_number(v) for v in value]
    return None if any(v is None for v in numbers) else [float(v) for v in numbers if v is not None]


def heldout_secret(folder: Path) -> bytes:
    """The secret of the design run in ``folder`` (created on its first use, mode 0600: random, or the
    SHA-256 of ``$LAENET_HELDOUT_SECRET`` to repeat a run's episodes): it decides the held-out episodes and
    never leaves this process, except as the seed in a scoring child's request (children get no environment)."""
    path = folder / HELDOUT_FILE
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        data = read_regular_file(path, 64)
        if data is None or len(data) != 32:
            raise LaenetError(f"{path}: the run's held-out secret is unreadable (32 bytes expected)") from None
        return data
    passphrase = os.environ.get(HELDOUT_SECRET_ENV)
    secret = hashlib.sha256(passphrase.encode("utf-8")).digest() if passphrase else secrets.token_bytes(32)
    with os.fdopen(fd, "wb") as handle:
        handle.write(secret)
    return secret


def heldout_seed(secret: bytes) -> int:
    """The first held-out episode of a run: ``2^40 + HMAC-SHA256(secret) mod 2^60``, an evaluation seed
    (docs/mdp.md#seeds) that neither the training episodes nor any default evaluation of laenet uses."""
    digest = hmac.new(secret, b"laenet held-out episodes", hashlib.sha256).digest()
    return HELDOUT_BASE + int.from_bytes(digest[:8], "big") % HELDOUT_SPAN


def _failure(end: ChildExit, limits: ChildLimits, what: str) -> str:
    """Why a child ended without a valid answer, in the parent's words."""
    if end.timed_out:
        return f"exceeded the time limit of {limits.time_s:g} s"
    limit = end.limit_hit(limits)
    if limit or end.returncode != 0:
        hint = limit or (
            "e.g. killed by the system for using too much memory" if end.cause() == "signal SIGKILL" else ""
        )
        return f"{what} died ({end.cause()}" + (f"; {hint})" if hint else ")")
    return f"{what} gave {end.answer_problem or 'an answer of unknown form'}"


def _reward_failure(end: ChildExit, limits: ChildLimits) -> str | None:
    """Why the reward's process ended before its training did, or None if it did not."""
    if end.stopped and not end.timed_out:
        return None
    answer = end.answer if isinstance(end.answer, dict) else {}
    if set(answer) == {"error"} and plain_text(answer["error"]) is not None:
        return f"training failed: the reward's {plain_text(answer['error'])}"
    if set(answer) == {"calls"} and finite_number(answer["calls"]) is not None and end.returncode == 0:
        return None
    return f"training failed: {_failure(end, limits, 'the reward process')}"


def train_isolated(
    scenario: Scenario,
    reward: str,
    code: str | None,
    ppo: PPOConfig,
    run_dir: Path,
    isolation: Isolation,
    eval_episodes: int,
    eval_seed: int,
    timeout_s: float,
    label: str,
    run_info: Mapping[str, Any],
    resume: bool = False,
) -> IsolatedTraining:
    """PPO with ``reward`` in an isolated child writing into ``run_dir`` (its only writable folder), the
    reward of a candidate (``code``) in an isolated child of its own, then the policy left in ``run_dir``
    scored on ``eval_episodes`` held-out episodes from ``eval_seed`` by a fresh isolated process."""
    code, function = reward_source(reward, code)
    scenario_json = scenario.model_dump(mode="json")
    run_dir.mkdir(parents=True, exist_ok=True)
    hand_over(run_dir)
    limits = ChildLimits(time_s=timeout_s, memory_mb=TRAIN_MEMORY_MB, file_mb=TRAIN_FILE_MB)
    request = {
        "scenario": scenario_json,
        "ppo": ppo.to_dict(),
        "reward": reward,
        "remote": code is not None,
        "label": label,
        "resume": resume,
        "run_dir": str(run_dir),
        "run_info": dict(run_info),
    }
    reward_limits = ChildLimits(time_s=timeout_s, memory_mb=REWARD_MEMORY_MB, file_mb=1)
    reward_child: Child | None = None
    reward_end: list[ChildExit] = []
    waiter = None
    try:
        fds: dict[str, int] = {}
        if code is not None:
            contexts_read, contexts_write = os.pipe()
            rewards_read, rewards_write = os.pipe()
            fds = {"contexts": contexts_write, "rewards": rewards_read}
            try:
                reward_child = isolation.start(
                    "reward",
                    {"code": code, "function": function, "label": label},
                    reward_limits,
                    fds={"contexts": contexts_read, "rewards": rewards_write},
                )
            except BaseException:
                for fd in fds.values():
                    os.close(fd)
                raise
            waiter = threading.Thread(target=lambda: reward_end.append(reward_child.wait()), daemon=True)
            waiter.start()
        end = isolation.run("train", request, limits, writable=run_dir, fds=fds)
    finally:
        if waiter is not None and reward_child is not None:
            waiter.join(EXIT_GRACE_S)
            if waiter.is_alive():
                reward_child.kill(stopped=True)
                waiter.join()
        sanitise(run_dir)
    if not end.ready:
        raise end.start_problem("training")
    if reward_end and not reward_end[0].ready:
        raise reward_end[0].start_problem("reward")
    answer = end.answer if isinstance(end.answer, dict) else {}
    components = _components(answer.get("components"))
    curve = _numbers(answer.get("latency_curve"))
    if set(answer) != {"components", "latency_curve"} or components is None or curve is None:
        blamed = _reward_failure(reward_end[0], reward_limits) if reward_end else None
        if blamed is not None:
            return IsolatedTraining(None, blamed, {}, [])
        if set(answer) == {"error"} and plain_text(answer["error"]) is not None:
            return IsolatedTraining(None, plain_text(answer["error"]), {}, [])
        return IsolatedTraining(None, f"training failed: {_failure(end, limits, 'its process')}", {}, [])
    latency, error = score_policy(
        scenario_json, run_dir / POLICY_FILE, ppo, eval_episodes, eval_seed, label, isolation, timeout_s
    )
    return IsolatedTraining(latency, error, components, curve)


def score_policy(
    scenario: Mapping[str, Any],
    policy: Path,
    ppo: PPOConfig,
    eval_episodes: int,
    eval_seed: int,
    label: str,
    isolation: Isolation,
    timeout_s: float,
) -> tuple[float | None, str | None]:
    """``(latency_s, None)`` of the policy file on the held-out episodes, from a fresh scoring process, or
    ``(None, why not)``.  The file is read here (a regular file, not through a link, without blocking, at
    most :data:`MAX_POLICY_BYTES`) and handed to the child as an in-memory copy."""
    data = read_regular_file(policy, MAX_POLICY_BYTES)
    if data is None:
        return None, f"training failed: it left no policy file of at most {MAX_POLICY_BYTES >> 20} MB"
    request = {
        "scenario": dict(scenario),
        "eval_episodes": eval_episodes,
        "eval_seed": eval_seed,
        "hidden": ppo.hidden,
        "norm_obs": ppo.norm_obs,
        "obs_clip": ppo.obs_clip,
        "name": label,
    }
    limits = ChildLimits(time_s=timeout_s, memory_mb=TRAIN_MEMORY_MB, file_mb=1)
    end = isolation.run("score", request, limits, fds={"policy": memory_file(POLICY_FILE, data)})
    if not end.ready:
        raise end.start_problem("scoring")
    answer = end.answer if isinstance(end.answer, dict) else {}
    latency = finite_number(answer.get("latency_s"))
    if set(answer) == {"latency_s"} and latency is not None and latency > 0:
        return latency, None
    if set(answer) == {"error"} and plain_text(answer["error"]) is not None:
        return None, f"scoring failed: {plain_text(answer['error'])}"
    return None, f"scoring failed: {_failure(end, limits, 'its process')}"


def train_candidate(job: TrainingJob, isolation: Isolation | None = None) -> TrainingOutcome:
    """Train PPO with the job's reward in isolated children and score the policy on the held-out episodes
    (eq. 38) in a fresh one; an interrupted training found in the job's run folder is continued."""
    started = time.perf_counter()
    cfg = job.config
    try:
        scenario = parse_scenario(job.scenario, f"scenario of training {job.key}")
        with tempfile.TemporaryDirectory(prefix="laenet-run-") as scratch:
            run_dir = Path(job.run_dir) if job.run_dir is not None else Path(scratch) / "run"
            resume = (run_dir / CHECKPOINT_FILE).is_file()
            if not resume and run_dir.exists():
                shutil.rmtree(run_dir)  # a start that died before its first checkpoint
            done = train_isolated(
                scenario,
                job.reward,
                job.code,
                cfg.ppo_config(job.seed),
                run_dir,
                isolation or default_isolation(),
                *held_out_episodes(job),
                cfg.train_timeout_s,
                job.candidate,
                {"reward": job.reward, "candidate": job.candidate},
                resume=resume,
            )
    except LaenetError as exc:
        return TrainingOutcome(
            job.key, job.candidate, job.seed, error=f"training failed: {exc}", wall_s=time.perf_counter() - started
        )
    scored = done.latency_s is not None
    return TrainingOutcome(
        job.key,
        job.candidate,
        job.seed,
        latency_s=done.latency_s,
        error=done.error,
        components=done.components if scored else {},
        latency_curve=done.latency_curve if scored else [],
        wall_s=time.perf_counter() - started,
        heldout_episodes=cfg.eval_episodes if scored else 0,
    )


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


def term_statistics(history: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, float | None]]:
    """Each reward component's statistics over a training (what the hybrid designer shows the model): over the
    iterations that finished episodes, the mean and the spread (the population standard deviation) of the
    component's per-episode sum, and its Pearson correlation with the mean latency of those episodes
    (``episode_latency_s``; None with fewer than 2 such iterations or a constant series: one whose spread is
    below :data:`CONSTANT_RELATIVE` of its magnitude, rounding noise, reported as 0)."""
    names = list(dict.fromkeys(key[len("reward/") :] for row in history for key in row if key.startswith("reward/")))
    stats: dict[str, dict[str, float | None]] = {}
    for name in names[:MAX_COMPONENTS]:
        pairs = [
            (float(row[f"reward/{name}"]), float(row["episode_latency_s"]))
            for row in history
            if f"reward/{name}" in row and "episode_latency_s" in row
        ]
        pairs = [(v, t) for v, t in pairs if math.isfinite(v) and math.isfinite(t)]
        if not pairs:
            continue
        values = [v for v, _ in pairs]
        mean = sum(values) / len(values)
        spread = math.sqrt(sum((v - mean) ** 2 for v in values) / len(values))
        if spread <= CONSTANT_RELATIVE * max(1.0, abs(mean)):  # rounding noise of a constant (e.g. the bits an
            stats[name] = {"mean": mean, "spread": 0.0, "correlation": None}  # episode uploads in all)
            continue
        stats[name] = {"mean": mean, "spread": spread, "correlation": _pearson(pairs)}
    return stats


def _pearson(pairs: Sequence[tuple[float, float]]) -> float | None:
    if len(pairs) < 2:
        return None
    mx = sum(x for x, _ in pairs) / len(pairs)
    my = sum(y for _, y in pairs) / len(pairs)
    sxy = sum((x - mx) * (y - my) for x, y in pairs)
    sxx = sum((x - mx) ** 2 for x, _ in pairs)
    syy = sum((y - my) ** 2 for _, y in pairs)
    if sxx <= 0 or syy <= 0:
        return None
    return max(-1.0, min(1.0, sxy / math.sqrt(sxx * syy)))


# -------------------------------------------------------------------------------------------- runners
OnDone = Callable[[TrainingOutcome], None]


class Runner(Protocol):
    """Runs trainings and reports each outcome as it arrives; ``close`` stops whatever still runs."""

    def run(self, jobs: Sequence[TrainingJob], on_done: OnDone) -> dict[str, TrainingOutcome]: ...

    def close(self) -> None: ...


class LocalRunner:
    """Trainings on this machine, at most ``workers`` at a time, each in isolated children of its own
    (:func:`train_candidate`): a training stopped by its time limit, killed for memory or crashed in native
    code is a failure of exactly that candidate, and an interrupt kills the running children (their last
    checkpoints stay)."""

    def __init__(self, workers: int, isolation: Isolation | None = None) -> None:
        self.workers = check_workers(workers)
        self.isolation = isolation or default_isolation()

    def run(self, jobs: Sequence[TrainingJob], on_done: OnDone) -> dict[str, TrainingOutcome]:
        outcomes: dict[str, TrainingOutcome] = {}
        pool = ThreadPoolExecutor(max_workers=self.workers, thread_name_prefix="laenet-training")
        try:
            futures = [pool.submit(train_candidate, job, self.isolation) for job in jobs]
            for future in as_completed(futures):
                outcome = future.result()
                outcomes[outcome.key] = outcome
                on_done(outcome)
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            self.close()
            raise
        pool.shutdown()
        return outcomes

    def close(self) -> None:
        """Kill the trainings still running."""
        self.isolation.close()


class RayRunner:
    """Trainings as Ray tasks (one CPU each) on the cluster at ``address`` (``local`` starts one here).

    Workers need ``laenet`` (and bubblewrap, unless ``isolation`` is ``"none"``) installed; a job carries the
    candidate's code, so no shared file system is needed.  A Ray task runs :func:`train_candidate`, the same
    isolated children as a local training, and never imports the candidate itself, so that what it returns
    (through Ray's own serialisation) comes from laenet's code.  Ray trainings keep no checkpoints: an
    interrupted one starts again when resumed.
    """

    def __init__(self, address: str, isolation: Isolation | None = None) -> None:
        chosen = isolation or default_isolation()
        self._mode = (chosen.mode, chosen.allow_no_cgroup)
        self._ray = connect_ray(address)
        self._task = self._ray.remote(num_cpus=1, max_retries=0)(_train_on_ray)

    def run(self, jobs: Sequence[TrainingJob], on_done: OnDone) -> dict[str, TrainingOutcome]:
        ray = self._ray
        refs = {self._task.remote(replace(job, run_dir=None), self._mode): job for job in jobs}
        outcomes: dict[str, TrainingOutcome] = {}
        try:
            # stopped early (an interrupt, a failing on_done): the trainings still running are killed
            with contextlib.closing(ray_completed(ray, list(refs), force=True)) as completed:
                for ref in completed:
                    job = refs[ref]
                    try:
                        outcome = ray.get(ref)
                    except ray.exceptions.RayError as exc:
                        first = (str(exc).strip().splitlines() or [""])[0][:300]
                        outcome = TrainingOutcome(
                            job.key, job.candidate, job.seed, error=f"training failed: the Ray task failed ({first})"
                        )
                    outcomes[job.key] = outcome
                    on_done(outcome)
        except BaseException:
            self.close()
            raise
        return outcomes

    def close(self) -> None:
        """Disconnect from the cluster (a ``local`` one ends); :meth:`run` cancels what it leaves running."""
        self._ray.shutdown()


def _train_on_ray(job: TrainingJob, mode: tuple[Mode, bool]) -> TrainingOutcome:
    return train_candidate(job, Isolation(*mode))


def make_runner(workers: int, ray_address: str | None, isolation: Isolation | None = None) -> Runner:
    """A :class:`RayRunner` when an address is given (or ``RAY_ADDRESS`` is set), else a :class:`LocalRunner`."""
    address = ray_address or os.environ.get("RAY_ADDRESS")
    return RayRunner(address, isolation) if address else LocalRunner(workers, isolation)
