"""The one executor of ``laenet reproduce``: independent runs on a local process pool or on Ray, cached.

A :class:`Run` is a top-level task function and its JSON parameters; its key is a hash of both.  A finished
run is stored as ``CACHE/<key>.json`` (written atomically), so an interrupted reproduction resumes where
it stopped and a second one reuses everything.  Runs execute

* in this process when ``workers == 1`` (no pool, easiest to debug),
* on a ``ProcessPoolExecutor`` with the ``spawn`` context and one torch thread per worker otherwise,
* as Ray tasks (``num_cpus=1`` each) when a Ray address is given, so a sweep that outgrows one machine runs
  unchanged on a cluster (every node needs ``laenet`` installed; results come back to the driver, so no
  shared file system is needed).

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
from typing import Any, Protocol, cast

from laenet.files import atomic_write_text
from laenet.parallel import check_workers, connect_ray, ray_completed

Task = Callable[[dict[str, Any], dict[str, Any]], dict[str, Any]]
Outcome = Callable[[], tuple[dict[str, Any], float]]  # the result of a run and its seconds, or its exception
KEY_LENGTH = 20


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


class RunListener(Protocol):
    def run_done(self, run: Run, cached: bool) -> None: ...


def _init_worker() -> None:
    """One torch thread per worker: the workers, not torch, use the cores."""
    import torch

    torch.set_num_threads(1)


def _execute(task: Task, params: dict[str, Any], attachments: dict[str, Any]) -> tuple[dict[str, Any], float]:
    began = time.perf_counter()
    return task(params, attachments), time.perf_counter() - began


def _execute_on_ray(task: Task, params: dict[str, Any], attachments: dict[str, Any]) -> tuple[dict[str, Any], float]:
    _init_worker()
    return _execute(task, params, attachments)


class Executor:
    """Runs :class:`Run` s with caching; ``executed`` and ``cached`` count what happened (``cached``: runs
    finished by an earlier invocation; ``reused``: runs this invocation executed and was asked for again).
    ``used`` maps the key of every run asked for since it was last cleared to the seconds that run took."""

    def __init__(self, cache_dir: Path, workers: int = 1, ray_address: str | None = None) -> None:
        check_workers(workers)
        self.cache_dir = Path(cache_dir)
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        self.workers = min(workers, os.cpu_count() or 1)
        self.ray_address = ray_address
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

    def map(self, runs: Sequence[Run], listener: RunListener | None = None) -> list[dict[str, Any]]:
        """Results of ``runs`` in their order; cached ones are read, the others executed in parallel."""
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
                if listener is not None:
                    listener.run_done(run, cached=True)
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
            if listener is not None:
                listener.run_done(run, cached=False)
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
            yield from self._execute_here(runs)
        else:
            yield from self._execute_pool(runs)

    def _execute_here(self, runs: list[Run]) -> Iterator[tuple[Run, Outcome]]:
        """In this process, with one torch thread as in the workers (small networks run fastest so)."""
        import torch

        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            for run in runs:
                yield run, functools.partial(_execute, run.task, run.params, run.attachments)
        finally:
            torch.set_num_threads(threads)

    def _execute_pool(self, runs: list[Run]) -> Iterator[tuple[Run, Outcome]]:
        if self._pool is None:
            self._pool = concurrent.futures.ProcessPoolExecutor(
                max_workers=self.workers, mp_context=multiprocessing.get_context("spawn"), initializer=_init_worker
            )
        futures = {self._pool.submit(_execute, run.task, run.params, run.attachments): run for run in runs}
        try:
            for future in concurrent.futures.as_completed(futures):
                yield futures[future], future.result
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
