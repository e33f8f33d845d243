"""``laenet reproduce`` without the command line: prefetch the trainings, run each experiment, report.

An experiment that fails (a missing component, an error in a run) is recorded as failed with its reason;
the others still run.  Every run goes through one :class:`~laenet.experiments.executor.Executor`, so a
second reproduction into the same folder reuses every finished run.
"""

from __future__ import annotations

import importlib
import os
import platform
import time
import traceback
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import torch

from laenet.errors import LaenetError
from laenet.experiments import EXPERIMENTS
from laenet.experiments.common import BUDGETS, Budget, Context, ExperimentResult, Progress
from laenet.experiments.executor import Executor, Run
from laenet.experiments.report import write_report
from laenet.model.rewards import TRUST_OPTION, RewardRef
from laenet.optim.resources import RESOURCE_CHOICES

RESOURCE_MODES = {
    "start": "start: (r, P) by ARPO at the start pose (the paper)",
    "path": "path: (r, P) by path-aware ARPO for the path flown "
    "(beyond the paper, docs/beyond-the-paper.md#resource-modes)",
}


@dataclass
class Reproduction:
    """What one ``reproduce`` call did."""

    out: Path
    results: list[ExperimentResult]
    executed: int
    cached: int
    seconds: float
    report_md: Path
    report_html: Path

    @property
    def failed(self) -> list[ExperimentResult]:
        return [r for r in self.results if r.status != "ok"]


def prefetch_runs(ctx: Context, names: Sequence[str]) -> list[Run]:
    """The trainings the chosen experiments will ask for, submitted together so that they run in parallel."""
    runs: list[Run] = []
    for name in names:
        module = importlib.import_module(f"laenet.experiments.{name}")
        if hasattr(module, "prefetch"):
            runs.extend(module.prefetch(ctx))
    return runs


def _begin(progress: Progress | None, name: str) -> None:
    if progress is not None:
        progress.begin(name)


def _finish(progress: Progress | None, status: str) -> None:
    if progress is not None:
        progress.finish(status)


def machine_description() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as handle:
            cpu = next((line.split(":", 1)[1].strip() for line in handle if line.startswith("model name")), cpu)
    except OSError:
        pass
    return (
        f"{platform.node()}: {cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, "
        f"torch {torch.__version__}"
    )


def reproduce(
    out: Path,
    budget: str | Budget = "full",
    only: Sequence[str] | None = None,
    seeds: int | None = None,
    workers: int | None = None,
    ray_address: str | None = None,
    llara_reward: str = "risk_aware",
    progress: Progress | None = None,
    command: str = "",
    resources: str = "start",
    trust_model_code: bool = False,
) -> Reproduction:
    """Run the experiments ``only`` (default: all) with ``budget`` (a name or a :class:`Budget`) and the resource
    mode ``resources`` (``start``: the paper; ``path``: docs/beyond-the-paper.md#resource-modes) into ``out`` and
    write the report."""
    if isinstance(budget, str) and budget not in BUDGETS:
        raise LaenetError(f"unknown budget '{budget}' (choose from {', '.join(BUDGETS)})")
    plan = BUDGETS[budget] if isinstance(budget, str) else budget
    names = list(only or EXPERIMENTS)
    unknown = [n for n in names if n not in EXPERIMENTS]
    if unknown:
        raise LaenetError(f"unknown experiment(s) {', '.join(unknown)} (choose from {', '.join(EXPERIMENTS)})")
    if seeds is not None and seeds < 1:
        raise LaenetError(f"--seeds must be at least 1, got {seeds}")
    if resources not in RESOURCE_CHOICES:
        raise LaenetError(f"--resources: expected {' or '.join(RESOURCE_CHOICES)}, got '{resources}'")
    if RewardRef.is_ref(llara_reward) and not trust_model_code:
        provenance = RewardRef.parse(llara_reward).provenance()
        if provenance is not None and provenance.untrusted:
            raise LaenetError(
                f"--llara-reward {llara_reward}: {provenance.describe()}, and reproduce trains in its own processes, "
                f"outside any sandbox; train it with laenet train (isolated), or pass {TRUST_OPTION} to run it here"
            )
    out.mkdir(parents=True, exist_ok=True)
    executor = Executor(out / "cache", workers=workers or os.cpu_count() or 1, ray_address=ray_address)
    ctx = Context(
        out=out,
        budget=plan,
        executor=executor,
        seeds=seeds or plan.seeds,
        llara_reward=llara_reward,
        progress=progress,
        resources=resources,
        trust_model_code=trust_model_code,
    )
    load = os.getloadavg()[0]
    began = time.perf_counter()
    results = []
    try:
        prefetch = prefetch_runs(ctx, names)
        if prefetch:
            _begin(progress, "trainings")
            try:
                ctx.map(prefetch)
                _finish(progress, f"{len(prefetch)} trainings ready")
            except Exception as exc:  # the experiments that need the failed training report it themselves
                _finish(progress, f"failed: {type(exc).__name__}: {exc}")
        for name in names:
            _begin(progress, name)
            result = run_experiment(ctx, name)
            _finish(progress, result.status if result.status == "ok" else f"failed: {result.error}")
            results.append(result)
    finally:
        executor.close()
    seconds = time.perf_counter() - began
    meta: dict[str, Any] = {
        "command": command or f"laenet reproduce --budget {plan.name} --out {out}",
        "budget": plan.name,
        "seeds": ctx.seeds,
        "llara_reward": llara_reward,
        "resources": RESOURCE_MODES[resources],
        "executor": executor.backend,
        "machine": machine_description(),
        "load average at start (1 min)": f"{load:.1f}",
        "finished": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "wall time": f"{seconds:.0f} s ({seconds / 60:.1f} min)",
        "runs": f"{executor.executed} executed ({executor.run_seconds:.0f} s of run time), "
        f"{executor.cached} from the cache of earlier invocations"
        + (f", {executor.reused} reused within this one" if executor.reused else ""),
        "experiments in this invocation": ", ".join(names),
    }
    md, page = write_report(out, meta)
    return Reproduction(out, results, executor.executed, executor.cached, seconds, md, page)


def run_experiment(ctx: Context, name: str) -> ExperimentResult:
    """One experiment; a failure becomes a failed result with a one-line reason (details in its log)."""
    module = importlib.import_module(f"laenet.experiments.{name}")
    began = time.perf_counter()
    ctx.executor.used.clear()
    try:
        result = module.run(ctx)
    except Exception as exc:  # a bug in one experiment must not cost the others
        log = ctx.folder(name) / "error.log"
        log.write_text(traceback.format_exc())
        result = ExperimentResult(
            name,
            module.TITLE,
            status="failed",
            error=f"{type(exc).__name__}: {exc} (traceback in {log.relative_to(ctx.out)})",
        )
    result.seconds = time.perf_counter() - began
    result.run_seconds = sum(ctx.executor.used.values())
    result.runs = len(ctx.executor.used)
    result.settings = {"budget": ctx.budget.name, "resources": ctx.resources, **result.settings}
    result.save(ctx.out)
    return result
