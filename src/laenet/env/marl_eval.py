"""Evaluations in marl-eval's JSON layout (docs/fleets.md#marl-eval-layout), so that laenet's fleets can be
aggregated as MARL benchmarks are (interquartile means, bootstrap confidence intervals, probability of
improvement: InstaDeep's ``marl-eval``, Gorsane et al. 2022, on top of ``rliable``).

The layout, as marl-eval's README documents it::

    {environment: {task: {algorithm: {run: {"step_0": {"step_count": int, metric: [one value per episode]},
                                             ..., "absolute_metrics": {metric: [...]}}}}}}

laenet writes one logged step per run, the evaluation of the final policy (``step_count``: the environment
slots it was trained for, 0 for a policy that is not trained), and the same episodes as its
``absolute_metrics``; the run is the training seed.  Metrics: ``latency_s`` (lower is better) and its negative
``negative_latency_s`` (marl-eval's probability of improvement reads higher as better), ``objective``,
``unfinished`` and ``separation_violations`` per episode.  Keys are lower case and algorithm names hold no
comma, as marl-eval asks.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

ENVIRONMENT = "laenet"
METRICS = ("latency_s", "negative_latency_s", "objective", "unfinished", "separation_violations")
STEP_KEY, ABSOLUTE_KEY, STEP_COUNT = "step_0", "absolute_metrics", "step_count"


def episode_metrics(evaluation: Mapping[str, Any]) -> dict[str, list[float]]:
    """Every metric of :data:`METRICS`, one value per episode (per batch sample), of an evaluation: the fields
    of :class:`laenet.env.evaluation.EvaluationResult` (``vars(result)``) or the experiments' JSON of it."""
    latency = [float(v) for v in evaluation["latency_s"]]
    return {
        "latency_s": latency,
        "negative_latency_s": [-v for v in latency],
        "objective": [float(v) for v in evaluation["objective"]],
        "unfinished": [float(v) for v in evaluation["unfinished"]],
        "separation_violations": [float(v) for v in evaluation["separation_violations"]],
    }


def algorithm_name(name: str) -> str:
    """A method's name as marl-eval takes it: lower case, no comma."""
    return re.sub(r"\s*,\s*", "; ", name).lower()


@dataclass(frozen=True)
class Entry:
    """One run of one algorithm on one task: its per-episode metrics and the slots it was trained for."""

    task: str
    algorithm: str
    run: str
    metrics: dict[str, list[float]]
    step_count: int = 0


def layout(entries: Iterable[Entry], environment: str = ENVIRONMENT) -> dict[str, Any]:
    """The entries in marl-eval's layout under ``environment``; a (task, algorithm, run) given twice is refused."""
    out: dict[str, Any] = {}
    for entry in entries:
        runs = out.setdefault(environment.lower(), {}).setdefault(entry.task.lower(), {})
        runs = runs.setdefault(algorithm_name(entry.algorithm), {})
        if entry.run in runs:
            raise ValueError(f"marl-eval layout: {entry.task} / {entry.algorithm} / run {entry.run} given twice")
        runs[entry.run] = {
            STEP_KEY: {STEP_COUNT: int(entry.step_count), **entry.metrics},
            ABSOLUTE_KEY: dict(entry.metrics),
        }
    return out


def check_layout(data: dict[str, Any]) -> None:
    """Raise ValueError unless ``data`` has marl-eval's documented layout and what its aggregation needs: every
    algorithm of an environment on every task with the same runs, every run with the same steps, each step
    with an integer ``step_count`` and lists of numbers, and ``absolute_metrics`` last."""
    for environment, tasks in data.items():
        shapes = set()
        for task, algorithms in tasks.items():
            for algorithm, runs in algorithms.items():
                if "," in algorithm:
                    raise ValueError(f"{environment}/{task}: algorithm name '{algorithm}' holds a comma")
                for run, steps in runs.items():
                    where = f"{environment}/{task}/{algorithm}/{run}"
                    names = list(steps)
                    if not names or names[-1] != ABSOLUTE_KEY:
                        raise ValueError(f"{where}: '{ABSOLUTE_KEY}' must be the last entry")
                    for step in names[:-1]:
                        if not isinstance(steps[step].get(STEP_COUNT), int):
                            raise ValueError(f"{where}/{step}: no integer '{STEP_COUNT}'")
                    for step, metrics in steps.items():
                        for metric, values in metrics.items():
                            if metric == STEP_COUNT:
                                continue
                            if not isinstance(values, list) or not all(isinstance(v, int | float) for v in values):
                                raise ValueError(f"{where}/{step}/{metric}: not a list of numbers")
                    shapes.add((task, algorithm, len(names)))
        algorithms_per_task = {task: sorted(a for t, a, _ in shapes if t == task) for task in tasks}
        if len({tuple(a) for a in algorithms_per_task.values()}) > 1:
            raise ValueError(f"{environment}: the tasks do not all have the same algorithms")
        run_counts = {len(runs) for algorithms in tasks.values() for runs in algorithms.values()}
        if len(run_counts) > 1 or len({n for _, _, n in shapes}) > 1:
            raise ValueError(f"{environment}: not every algorithm has the same runs and steps on every task")
