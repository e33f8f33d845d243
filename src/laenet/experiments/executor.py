"""The one executor of ``laenet reproduce``: independent runs on a local process pool or on Ray, cached.

A :class:`Run` is a top-level task function and its JSON parameters; its key is a hash of both.  A finished
run is stored as ``CACHE/<key>.json`` (written atomically), so an interrupted reproduction resumes where
it stopped and a second one reuses everything.  Runs execute

* in this process when ``workers == 1`` (no pool, easiest to debug),
* on a ``ProcessPoolExecutor`` with the ``spawn`` context and one torch thread per worker otherwise,
* as Ray tasks (``num_cpus=1`` each) when a Ray address is given, so a sweep that outgrows one machine runs
  unchanged on a cluster (every node needs ``laenet`` installed; results come back to the driver, so no
  shared file system is needed).

Runs of a task with a :class:`Population` (the trainings, :func:`laenet.experiments.tasks.train_population_task`)
whose parameters differ only where the population allows (a training's seed and reward) execute locally as one
call, a population trained at once (docs/llara.md#a-population-trained-at-once); each is cached as its own run,
with the same result as alone.

Tasks must be deterministic functions of their parameters and of the model code: the cache and the equality
of local and Ray results rely on it.  A run's key therefore also covers :func:`code_fingerprint`, so cached
results never outlive a change of the code that computed them.  ``attachments`` travel with a run but are
not part of its key (e.g. the files of a trained policy, identified by the key of the run that trained it).
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import functools
import hashlib
import json
import multiprocessing
import os
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

from laenet.files import atomic_write_text
from laenet.parallel import check_workers, connect_ray, ray_completed

Task = Callable[[dict[str, Any], dict[str, Any]], dict[str, Any]]
# several runs of one task at once: one result, or the exception of that run, per run
BatchTask = Callable[[list[dict[str, Any]], list[dict[str, Any]]], list[dict[str, Any] | Exception]]
Outcome = Callable[[], tuple[dict[str, Any], float]]  # the result of a run and its seconds, or its exception
KEY_LENGTH = 20
MAX_POPULATION = 32  # runs of one call at most


@dataclass(frozen=True)
class Population:
    """How the runs of one task execute together: ``key(params)`` is equal for runs that may share one call of
    ``task`` (None: this run executes alone), and ``task`` gives each run the result it would have alone."""

    key: Callable[[dict[str, Any]], str | None]
    task: BatchTask


POPULATIONS: dict[str, Population] = {}  # by task name (register_population)


def register_population(task: Task, population: Population) -> None:
    """Let the runs of ``task`` execute as populations."""
    POPULATIONS[f"{task.__module__}.{task.__qualname__}"] = population


@dataclass(frozen=True)
class Run:
    """One independent unit of work: ``task(params, attachments) -> JSON-able dict``."""

    task: Task
    params: dict[str, Any]
    label: str
    attachments: dict[str, Any] = field(default_factory=dict, compare=False)

    @property
    def task_name(self) -> str:
        return f"{self.task.__module__}.{self.task.__qualname__}"

    @property
    def key(self) -> str:
        text = json.dumps(
            {"task": self.task_name, "params": self.params, "code": code_fingerprint()},
            sort_keys=True,
            separators=(",", ":"),
        )
        return hashlib.sha256(text.encode()).hexdigest()[:KEY_LENGTH]


NOT_MODEL_CODE = ("commands", "design", "experiments", "env/drawing.py")  # ... whose files do not change a result
MODEL_CODE_IN_EXPERIMENTS = ("tasks.py",)


@functools.cache
def code_fingerprint() -> str:
    """A hash of the package files the runs compute with (everything but the command line, the reward
    designer and the experiments' figure and report code), part of every run's cache key."""
    root = Path(__file__).resolve().parents[1]
    digest = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.suffix in (".py", ".yaml", ".csv") and p.is_file()):
        relative = path.relative_to(root)
        left_out = relative.parts[0] in NOT_MODEL_CODE or relative.as_posix() in NOT_MODEL_CODE
        if left_out and relative.as_posix() not in {f"experiments/{name}" for name in MODEL_CODE_IN_EXPERIMENTS}:
            continue
        digest.update(relative.as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()[:KEY_LENGTH]


class RunFailed(Exception):
    """One or more runs raised; the others of the same call were still finished and cached."""


def _init_worker() -> None:
    """One torch thread per worker: the workers, not torch, use the cores."""
    import torch

    torch.set_num_threads(1)


def _execute(task: Task, params: dict[str, Any], attachments: dict[str, Any]) -> tuple[dict[str, Any], float]:
    began = time.perf_counter()
    return task(params, attachments), time.perf_counter() - began


def _execute_batch(
    task: BatchTask, params: list[dict[str, Any]], attachments: list[dict[str, Any]]
) -> tuple[list[dict[str, Any] | Exception], float]:
    began = time.perf_counter()
    return task(params, attachments), time.perf_counter() - began


def _member(results: list[dict[str, Any] | Exception], seconds: float, index: int) -> Outcome:
    """Run ``index`` of a population's call: its result and its share of the seconds, or its exception."""

    def outcome() -> tuple[dict[str, Any], float]:
        result = results[index]
        if isinstance(result, Exception):
            raise result
        return result, seconds / len(results)

    return outcome


def _execute_on_ray(task: Task, params: dict[str, Any], attachments: dict[str, Any]) -> tuple[dict[str, Any], float]:
    _init_worker()
    return _execute(task, params, attachments)


class Executor:
    """Runs :class:`Run` s with caching; ``executed`` and ``cached`` count what happened (``cached``: runs
    finished by an earlier invocation; ``reused``: runs this invocation executed and was asked for again).
    ``used`` maps the key of every run asked for since it was last cleared to the seconds that run took.
    ``population=False`` executes every run alone."""

    def __init__(
        self, cache_dir: Path, workers: int = 1, ray_address: str | None = None, population: bool = True
    ) -> None:
        check_workers(workers)
        self.cache_dir = Path(cache_dir)
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        self.workers = min(workers, os.cpu_count() or 1)
        self.ray_address = ray_address
        self.population = population
        self.executed = 0
        self.cached = 0
        self.reused = 0
        self.run_seconds = 0.0
        self.used: dict[str, float] = {}
        self._done_here: set[str] = set()
        self._pool: concurrent.futures.ProcessPoolExecutor | None = None
        self._ray_task: Any = None

    @property
    def backend(self) -> str:
        if self.ray_address is not None:
            return f"ray ({self.ray_address})"
        return "in-process" if self.workers == 1 else f"process pool ({self.workers} workers, spawn)"

    def cache_path(self, run: Run) -> Path:
        return self.cache_dir / f"{run.key}.json"

    def _cached_entry(self, run: Run) -> dict[str, Any] | None:
        path = self.cache_path(run)
        if not path.is_file():
            return None
        try:
            entry = json.loads(path.read_text())
            return {"result": entry["result"], "seconds": float(entry.get("seconds", 0.0))}
        except (OSError, ValueError, KeyError, TypeError):
            return None  # a damaged entry is recomputed

    def _store(self, run: Run, result: dict[str, Any], seconds: float) -> None:
        entry = {"task": run.task_name, "label": run.label, "params": run.params, "seconds": seconds, "result": result}
        atomic_write_text(self.cache_path(run), json.dumps(entry))
        self.executed += 1
        self.run_seconds += seconds
        self.used[run.key] = seconds
        self._done_here.add(run.key)

    def map(self, runs: Sequence[Run], on_done: Callable[[Run, bool], None] | None = None) -> list[dict[str, Any]]:
        """Results of ``runs`` in their order; cached ones are read, the others executed in parallel;
        ``on_done(run, cached)`` is told of each finished run."""
        results: dict[str, dict[str, Any]] = {}
        pending: dict[str, Run] = {}
        for run in runs:
            if run.key in results or run.key in pending:
                continue
            hit = self._cached_entry(run)
            if hit is not None:
                results[run.key] = hit["result"]
                self.used[run.key] = hit["seconds"]
                if run.key in self._done_here:
                    self.reused += 1
                else:
                    self.cached += 1
                if on_done is not None:
                    on_done(run, True)
            else:
                pending[run.key] = run
        failures: list[tuple[Run, Exception]] = []
        for run, outcome in self._execute_all(list(pending.values())):
            try:
                result, seconds = outcome()
            except Exception as exc:  # a failing run must not cost the runs still going
                failures.append((run, exc))
                continue
            self._store(run, result, seconds)
            results[run.key] = result
            if on_done is not None:
                on_done(run, False)
        if failures:
            failed, error = failures[0]
            raise RunFailed(
                f"{len(failures)} run(s) failed; '{failed.label}': {type(error).__name__}: {error}"
            ) from error
        return [results[run.key] for run in runs]

    def _execute_all(self, runs: list[Run]) -> Iterator[tuple[Run, Outcome]]:
        if not runs:
            return
        if self.ray_address is not None:
            yield from self._execute_ray(runs)
        elif self.workers == 1:
            yield from self._execute_here(self.units(runs))
        else:
            yield from self._execute_pool(self.units(runs))

    def units(self, runs: list[Run]) -> list[list[Run]]:
        """The calls that execute ``runs``: one run each, or the runs of one :class:`Population` key together
        (at most :data:`MAX_POPULATION`, and split further while there are fewer calls than workers)."""
        groups: dict[tuple[str, str], list[Run]] = {}
        units: list[list[Run]] = []
        for run in runs:
            population = POPULATIONS.get(run.task_name) if self.population else None
            key = None if population is None else population.key(run.params)
            if key is None:
                units.append([run])
            else:
                groups.setdefault((run.task_name, key), []).append(run)
        for group in groups.values():
            units.extend(group[i : i + MAX_POPULATION] for i in range(0, len(group), MAX_POPULATION))
        while len(units) < self.workers and max(len(unit) for unit in units) > 1:
            largest = max(units, key=len)
            units.remove(largest)
            half = (len(largest) + 1) // 2
            units += [largest[:half], largest[half:]]
        return units

    def _execute_here(self, units: list[list[Run]]) -> Iterator[tuple[Run, Outcome]]:
        """In this process, with one torch thread as in the workers (small networks run fastest so)."""
        import torch

        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            for unit in units:
                if len(unit) == 1:
                    run = unit[0]
                    yield run, functools.partial(_execute, run.task, run.params, run.attachments)
                    continue
                try:
                    results, seconds = _execute_batch(*self._batch(unit))
                except Exception as exc:  # the whole call failed: each of its runs did
                    results, seconds = [exc] * len(unit), 0.0
                for i, run in enumerate(unit):
                    yield run, _member(results, seconds, i)
        finally:
            torch.set_num_threads(threads)

    @staticmethod
    def _batch(unit: list[Run]) -> tuple[BatchTask, list[dict[str, Any]], list[dict[str, Any]]]:
        return POPULATIONS[unit[0].task_name].task, [run.params for run in unit], [run.attachments for run in unit]

    def _execute_pool(self, units: list[list[Run]]) -> Iterator[tuple[Run, Outcome]]:
        if self._pool is None:
            self._pool = concurrent.futures.ProcessPoolExecutor(
                max_workers=self.workers, mp_context=multiprocessing.get_context("spawn"), initializer=_init_worker
            )
        futures: dict[concurrent.futures.Future[Any], list[Run]] = {}
        for unit in units:
            if len(unit) == 1:
                run = unit[0]
                futures[self._pool.submit(_execute, run.task, run.params, run.attachments)] = unit
            else:
                futures[self._pool.submit(_execute_batch, *self._batch(unit))] = unit
        try:
            for future in concurrent.futures.as_completed(futures):
                unit = futures[future]
                if len(unit) == 1:
                    yield unit[0], future.result
                    continue
                try:
                    results, seconds = future.result()
                except Exception as exc:  # the whole call failed (e.g. a worker died): each of its runs did
                    results, seconds = [exc] * len(unit), 0.0
                for i, run in enumerate(unit):
                    yield run, _member(results, seconds, i)
        except BaseException:
            for future in futures:
                future.cancel()
            raise

    def _execute_ray(self, runs: list[Run]) -> Iterator[tuple[Run, Outcome]]:
        assert self.ray_address is not None
        ray = connect_ray(self.ray_address)
        if self._ray_task is None:
            self._ray_task = ray.remote(num_cpus=1)(_execute_on_ray)
        refs = {self._ray_task.remote(run.task, run.params, run.attachments): run for run in runs}
        with contextlib.closing(ray_completed(ray, list(refs))) as completed:  # stopped early: the rest cancelled
            for ref in completed:
                yield refs[ref], cast(Outcome, functools.partial(ray.get, ref))

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None
