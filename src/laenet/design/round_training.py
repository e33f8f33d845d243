"""A round of structured candidates trained in one go (docs/llara.md#structured-reward-answers).

A structured answer is data: its reward is built from laenet's own building blocks
(:func:`laenet.model.reward_language.build_reward`) and runs no model-written code, so it needs none of
the isolated children of the code path (a check child, a training child and a scoring child per candidate).
:class:`RoundRunner` trains every candidate x seed of a round with laenet's trainer (:func:`laenet.rl.trainer.train`,
one thread each, the candidates' layout of :class:`~laenet.design.evaluation.EvaluationConfig`) and scores
each policy with the common evaluator on the held-out episodes of
:func:`~laenet.design.evaluation.held_out_episodes`, the same episodes as the code path.  With one worker the
trainings run in this process, one after the other; with more, in a pool of that many worker processes
started once per design run, which end with the design process even when it is killed.  Each training
depends only on its own job (seeded generators, one thread), so it is bit for bit the training it would be
alone.  Built-in rewards (the baseline) train the same way.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import select
import shutil
import threading
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

from laenet.design.evaluation import OnDone, TrainingJob, TrainingOutcome, held_out_episodes, term_statistics
from laenet.design.sandbox.training_tasks import component_series
from laenet.env.evaluation import evaluate_policy
from laenet.errors import LaenetError
from laenet.model.reward_language import build_reward, spec_of
from laenet.model.rewards import RewardFn, load_reward
from laenet.model.scenario import parse_scenario
from laenet.offline import single_thread
from laenet.rl.rundir import CHECKPOINT_FILE
from laenet.rl.trainer import train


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
    started = time.perf_counter()
    try:
        scenario = parse_scenario(job.scenario, f"scenario of training {job.key}")
        reward = job_reward(job)
        run_dir = Path(job.run_dir) if job.run_dir is not None else None
        resume = run_dir is not None and (run_dir / CHECKPOINT_FILE).is_file()
        if run_dir is not None and not resume and run_dir.exists():
            shutil.rmtree(run_dir)  # a start that died before its first checkpoint
        with single_thread():
            result = train(
                scenario,
                reward,
                job.config.ppo_config(job.seed),
                out_dir=run_dir,
                progress=False,
                resume=resume,
                run_info={"reward": job.reward, "candidate": job.candidate},
                label=job.candidate,
            )
            episodes, seed = held_out_episodes(job)
            latency = evaluate_policy(scenario, result.policy, episodes, seed).latency_mean_s
    except LaenetError as exc:
        return TrainingOutcome(
            job.key, job.candidate, job.seed, error=f"training failed: {exc}", wall_s=time.perf_counter() - started
        )
    except Exception as exc:  # PPO can fail on a reward's values (e.g. NaN from huge ones); a failure of this job
        message = (str(exc).strip().splitlines() or [""])[0][:300]
        return TrainingOutcome(
            job.key,
            job.candidate,
            job.seed,
            error=f"training failed: {type(exc).__name__}: {message}",
            wall_s=time.perf_counter() - started,
        )
    if not math.isfinite(latency):
        return TrainingOutcome(
            job.key,
            job.candidate,
            job.seed,
            error="the trained policy's latency is not finite",
            wall_s=time.perf_counter() - started,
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
    """Trainings of structured (and built-in) rewards: in this process with one worker, else in a pool of
    ``workers`` processes that lives until :meth:`close`."""

    def __init__(self, workers: int) -> None:
        if workers < 1:
            raise LaenetError(f"--workers must be at least 1, got {workers}")
        self.workers = workers
        self._pool: ProcessPoolExecutor | None = None

    def run(self, jobs: Sequence[TrainingJob], on_done: OnDone) -> dict[str, TrainingOutcome]:
        outcomes: dict[str, TrainingOutcome] = {}
        if self.workers == 1 or len(jobs) == 1:
            for job in jobs:
                outcome = train_structured(job)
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
        futures: list[Future[TrainingOutcome]] = [self._pool.submit(train_structured, job) for job in jobs]
        try:
            for future in as_completed(futures):
                outcome = future.result()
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
