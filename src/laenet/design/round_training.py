"""A round of structured candidates trained in one go (docs/llara.md#structured-reward-answers).

A structured answer is data: its reward is built from laenet's own building blocks
(:func:`laenet.model.reward_language.build_reward`) and runs no model-written code, so it needs none of
the isolated children of the code path (a check child, a training child and a scoring child per candidate).
:class:`RoundRunner` trains the candidates x seeds of a round with laenet's trainer as populations
(:func:`laenet.rl.trainer.train_population`, one thread each, the candidates' layout of
:class:`~laenet.design.evaluation.EvaluationConfig`, docs/llara.md#a-population-trained-at-once) and scores each
policy with the common evaluator on the held-out episodes of :func:`~laenet.design.evaluation.held_out_episodes`,
the same episodes as the code path.  With one worker the round is one population in this process; with more,
the round is split into that many populations, trained in a pool of worker processes started once per design
run, which end with the design process even when it is killed.  With ``population=False`` every training is a
population of its own (one after the other, or one per worker at a time).  A member of a population trains bit
for bit as it would alone (seeded generators, one thread, no reduction over two members' rows), so the
outcomes do not depend on how the round is split.  Built-in rewards (the baseline) train the same way.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import select
import shutil
import threading
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from dataclasses import asdict
from pathlib import Path
from typing import Any

from laenet.design.evaluation import OnDone, TrainingJob, TrainingOutcome, held_out_episodes, term_statistics
from laenet.design.sandbox.training_tasks import component_series
from laenet.env.evaluation import evaluate_policy
from laenet.errors import LaenetError
from laenet.model.reward_language import build_reward, spec_of
from laenet.model.rewards import RewardFn, load_reward
from laenet.model.scenario import Scenario, parse_scenario
from laenet.offline import single_thread
from laenet.rl.reward_check import validate_reward
from laenet.rl.rollout import Member
from laenet.rl.rundir import CHECKPOINT_FILE
from laenet.rl.trainer import MemberStopped, TrainResult, train_population


def job_reward(job: TrainingJob) -> RewardFn:
    """The reward of a structured job (built from its answer) or of a built-in one; code is refused here."""
    if job.spec is not None:
        return build_reward(spec_of(job.spec))
    if ":" in job.reward:
        raise LaenetError(f"training {job.key}: a code answer trains in its isolated children, not in a round")
    return load_reward(job.reward)


def train_structured(job: TrainingJob) -> TrainingOutcome:
    """Train PPO with the job's built reward in this process, on one thread, and score the policy on the
    held-out episodes (eq. 38); an interrupted training found in the job's run folder is continued."""
    return train_round([job])[0]


def train_round(jobs: Sequence[TrainingJob]) -> list[TrainingOutcome]:
    """Train the jobs (of one scenario and evaluation configuration) as one population in this process, on one
    thread, and score each policy on its held-out episodes; a job whose reward cannot be built or fails is a
    failed outcome of its own, the others go on.  An interrupted training found in a job's run folder is
    continued."""
    started = time.perf_counter()
    outcomes: dict[str, TrainingOutcome] = {}

    def failed(job: TrainingJob, error: str) -> None:
        outcomes[job.key] = TrainingOutcome(
            job.key, job.candidate, job.seed, error=f"training failed: {error}", wall_s=time.perf_counter() - started
        )

    try:
        scenario = parse_scenario(jobs[0].scenario, f"scenario of training {jobs[0].key}")
    except LaenetError as exc:
        for job in jobs:
            failed(job, str(exc))
        return [outcomes[job.key] for job in jobs]
    members, kept = [], []
    for job in jobs:
        try:
            reward = job_reward(job)
            validate_reward(scenario, reward, job.candidate)
        except LaenetError as exc:
            failed(job, str(exc))
            continue
        members.append(Member(reward, job.seed, job.candidate))
        kept.append(job)
    if kept:
        dirs = [None if job.run_dir is None else Path(job.run_dir) for job in kept]
        resume = [run_dir is not None and (run_dir / CHECKPOINT_FILE).is_file() for run_dir in dirs]
        for run_dir, again in zip(dirs, resume, strict=True):
            if run_dir is not None and not again and run_dir.exists():
                shutil.rmtree(run_dir)  # a start that died before its first checkpoint
        try:
            with single_thread():
                results = train_population(
                    scenario,
                    members,
                    kept[0].config.ppo_config(kept[0].seed),
                    out_dirs=dirs,
                    progress=False,
                    resume=resume,
                    run_info=[{"reward": job.reward, "candidate": job.candidate} for job in kept],
                )
                for job, result in zip(kept, results, strict=True):
                    outcomes[job.key] = _scored(job, scenario, result, started)
        except LaenetError as exc:
            for job in kept:
                failed(job, str(exc))
        except Exception as exc:  # PPO can fail on a reward's values (e.g. NaN from huge ones): these jobs fail
            message = (str(exc).strip().splitlines() or [""])[0][:300]
            for job in kept:
                failed(job, f"{type(exc).__name__}: {message}")
    return [outcomes[job.key] for job in jobs]


def _scored(
    job: TrainingJob, scenario: Scenario, result: TrainResult | MemberStopped, started: float
) -> TrainingOutcome:
    """A member's outcome: its policy's held-out latency (eq. 38) and its training statistics, or why it stopped."""
    wall_s = time.perf_counter() - started  # the population's: every member took it
    if isinstance(result, MemberStopped):
        return TrainingOutcome(
            job.key, job.candidate, job.seed, error=f"training failed: {result.reason}", wall_s=wall_s
        )
    episodes, seed = held_out_episodes(job)
    latency = evaluate_policy(scenario, result.policy, episodes, seed).latency_mean_s
    if not math.isfinite(latency):
        return TrainingOutcome(
            job.key, job.candidate, job.seed, error="the trained policy's latency is not finite", wall_s=wall_s
        )
    history: list[Mapping[str, Any]] = list(result.history)
    curve = [float(row["eval_latency_s"]) for row in history if "eval_latency_s" in row]
    components = {name: [v for v in values if math.isfinite(v)] for name, values in component_series(history).items()}
    return TrainingOutcome(
        job.key,
        job.candidate,
        job.seed,
        latency_s=latency,
        components=components,
        latency_curve=[v for v in curve if math.isfinite(v)],
        wall_s=time.perf_counter() - started,
        heldout_episodes=episodes,
        term_stats=term_statistics(history),
    )


def split_round(jobs: Sequence[TrainingJob], parts: int) -> list[list[TrainingJob]]:
    """The jobs as populations: those of one scenario and evaluation configuration together, each group cut
    into at most ``parts`` populations of consecutive jobs of about equal size."""
    groups: dict[str, list[TrainingJob]] = {}
    for job in jobs:
        key = json.dumps({"scenario": job.scenario, "config": asdict(job.config)}, sort_keys=True)
        groups.setdefault(key, []).append(job)
    out = []
    for group in groups.values():
        count = min(parts, len(group))
        size, extra = divmod(len(group), count)
        start = 0
        for i in range(count):
            stop = start + size + (i < extra)
            out.append(group[start:stop])
            start = stop
    return out


PARENT_POLL_S = 0.5  # how often a worker looks for its design process where pidfd_open is missing


def end_with(design_pid: int) -> None:
    """Pool worker initialiser: end this worker as soon as the design process ``design_pid`` ends, even by
    SIGTERM or SIGKILL.  A worker's parent is the forkserver, which lives as long as its workers do, so the
    worker watches the design process itself: a thread waits on its pidfd (Linux), else polls it every
    :data:`PARENT_POLL_S` s.  A worker whose design process is already gone ends at once."""
    try:
        watched = os.pidfd_open(design_pid)
    except ProcessLookupError:
        os._exit(1)
    except (AttributeError, OSError):  # no pidfd_open on this platform or kernel
        watcher = threading.Thread(target=_poll_until_gone, args=(design_pid,), daemon=True)
    else:
        watcher = threading.Thread(target=_wait_until_readable, args=(watched,), daemon=True)
    watcher.start()


def _wait_until_readable(pidfd: int) -> None:
    select.select([pidfd], [], [])  # a pidfd is readable once its process has ended
    os._exit(1)


def _poll_until_gone(pid: int) -> None:
    while True:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            os._exit(1)
        time.sleep(PARENT_POLL_S)


class RoundRunner:
    """Trainings of structured (and built-in) rewards: a round as ``workers`` populations (:func:`split_round`),
    in this process with one worker, else in a pool of ``workers`` processes that lives until :meth:`close`;
    ``population=False`` trains every job as a population of its own."""

    def __init__(self, workers: int, population: bool = True) -> None:
        if workers < 1:
            raise LaenetError(f"--workers must be at least 1, got {workers}")
        self.workers = workers
        self.population = population
        self._pool: ProcessPoolExecutor | None = None

    def run(self, jobs: Sequence[TrainingJob], on_done: OnDone) -> dict[str, TrainingOutcome]:
        outcomes: dict[str, TrainingOutcome] = {}
        parts = split_round(jobs, self.workers) if self.population else [[job] for job in jobs]
        if self.workers == 1 or len(parts) == 1:
            for part in parts:
                for outcome in train_round(part):
                    outcomes[outcome.key] = outcome
                    on_done(outcome)
            return outcomes
        if self._pool is None:
            # forked from a fresh server that imported laenet and torch once (not from this process, whose threads
            # make a fork unsafe), so that the workers start without importing torch again
            context = multiprocessing.get_context("forkserver")
            context.set_forkserver_preload([__name__])
            self._pool = ProcessPoolExecutor(
                max_workers=self.workers, mp_context=context, initializer=end_with, initargs=(os.getpid(),)
            )
        futures: list[Future[list[TrainingOutcome]]] = [self._pool.submit(train_round, part) for part in parts]
        try:
            for future in as_completed(futures):
                for outcome in future.result():
                    outcomes[outcome.key] = outcome
                    on_done(outcome)
        except BaseException:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None
            raise
        return outcomes

    def close(self) -> None:
        """Stop the worker processes once their trainings are done (pending ones are cancelled)."""
        pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
