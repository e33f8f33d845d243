"""``laenet sweep``: methods over a grid of scenario (and reward) settings, on the reproduce executor.

A ``--set PATH=V1,V2,...`` names a field by a dotted path into the scenario (``objective.zeta``,
``users[*].bandwidth_hz``, ``users[2].position``, ``channel.preset``) or a built-in reward parameter
(``reward.q``, ``reward.mu``, ``reward.gamma_d``: eq. 44's weights, used by ``llara``).  The grid is the product
of the sets; every point's scenario is validated before anything runs.  Each point x method x seed is one cached
:class:`~laenet.experiments.executor.Run` (an evaluation, or a training whose result carries the evaluation of
the trained policy), so an interrupted sweep resumes and a second one is read from ``DIR/cache``.
Output: ``DIR/results.csv`` (one row per point x method x seed), a figure per swept field, ``DIR/report.md``.
"""

from __future__ import annotations

import copy
import itertools
import re
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from laenet.env.evaluation import confidence_half_width
from laenet.errors import LaenetError, ScenarioError
from laenet.experiments.common import (
    BUDGETS,
    EVAL_SEED,
    METHOD_COLORS,
    METHOD_LABELS,
    Context,
    figure,
    save_figure,
    write_csv,
)
from laenet.experiments.executor import Executor, Run
from laenet.experiments.tasks import bound_task, evaluate_task, pack_dir, scenario_params
from laenet.files import atomic_write_text
from laenet.model.rewards import REWARD_PARAMETERS
from laenet.model.scenario import PRESETS, Scenario, User, parse_scenario
from laenet.progress import Progress

BUILTIN_METHODS = ("rp", "rp-arpo", "gh", "hover", "offline")
LEARNED_METHODS = ("ppo", "llara")
POLICY_FILES = ("policy.pt", "config.json", "metrics.csv")
PLOTTED = (
    ("objective_mean", "objective_ci95", "objective"),
    ("latency_mean_s", "latency_ci95_s", "latency (s)"),
    ("sum_power_w", None, "sum of powers (W)"),
)
COLORS = {**METHOD_COLORS, "hover": "#8c564b"}
_STEP = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)(?:\[(\*|\d+)\])?")


@dataclass(frozen=True)
class Setting:
    """One ``--set``: a path and its values (parsed as YAML scalars or lists)."""

    path: str
    values: tuple[Any, ...]

    @property
    def is_reward(self) -> bool:
        return self.path.startswith("reward.")


def _split_values(text: str) -> list[str]:
    """Split on the commas outside brackets: ``[1, 2, 0],[3, 4, 0]`` is two values."""
    parts, depth, current = [], 0, ""
    for char in text:
        depth += char in "[{"
        depth -= char in "]}"
        if char == "," and depth == 0:
            parts.append(current)
            current = ""
        else:
            current += char
    parts.append(current)
    return [p.strip() for p in parts]


def parse_setting(text: str) -> Setting:
    """``PATH=V1,V2,...`` -> :class:`Setting`; a malformed one is a user error."""
    path, sep, values = text.partition("=")
    path = path.strip()
    if not sep or not path or not values.strip():
        raise LaenetError(f"--set {text!r}: expected PATH=V1,V2,... (e.g. objective.zeta=100,500)")
    parsed = []
    for raw in _split_values(values):
        if not raw:
            raise LaenetError(f"--set {text!r}: an empty value")
        try:
            parsed.append(yaml.safe_load(raw))
        except yaml.YAMLError:
            raise LaenetError(f"--set {path}: cannot read the value {raw!r}") from None
    return Setting(path, tuple(parsed))


def _set_path(data: dict[str, Any], path: str, value: Any) -> None:
    """Write ``value`` at the dotted ``path`` of a scenario mapping (``users[*]``: every user)."""
    steps = path.split(".")
    nodes: list[Any] = [data]
    for i, step in enumerate(steps):
        match = _STEP.fullmatch(step)
        if match is None:
            raise LaenetError(f"--set {path}: '{step}' is not a field name (use a.b, a[2].b or a[*].b)")
        name, index = match.groups()
        last = i == len(steps) - 1
        following: list[Any] = []
        for node in nodes:
            if not isinstance(node, dict) or name not in node:
                raise LaenetError(f"--set {path}: the scenario has no field '{'.'.join(steps[: i + 1])}'")
            if index is None:
                if last:
                    node[name] = value
                else:
                    if node[name] is None:
                        node[name] = {}
                    following.append(node[name])
                continue
            items = node[name]
            if not isinstance(items, list):
                raise LaenetError(f"--set {path}: '{name}' is not a list in this scenario")
            chosen = range(len(items)) if index == "*" else [int(index)]
            for k in chosen:
                if k >= len(items):
                    raise LaenetError(f"--set {path}: '{name}' has {len(items)} entries, no [{k}]")
                if last:
                    items[k] = value
                else:
                    following.append(items[k])
        nodes = following


def point_scenario(base: Scenario, assignment: dict[str, Any]) -> Scenario:
    """The validated scenario of one grid point (reward settings are not part of it)."""
    data = base.model_dump(mode="json")
    if data.get("user_defaults") is None and any(p.startswith("user_defaults.") for p in assignment):
        data["user_defaults"] = User(position=(0.0, 0.0, 0.0)).model_dump(mode="json")  # a random layout's users
    if "channel.preset" in assignment:  # a new preset brings its own LoS parameters (unless also swept)
        for key in PRESETS["paper"]:
            data["channel"][key] = None
    for path, value in assignment.items():
        if not path.startswith("reward."):
            _set_path(data, path, copy.deepcopy(value))
    label = ", ".join(f"{k}={v}" for k, v in assignment.items())
    try:
        return parse_scenario(data, f"--set {label}")
    except ScenarioError as exc:
        raise LaenetError(str(exc)) from None


@dataclass
class SweepSpec:
    scenario: Scenario
    settings: list[Setting]
    methods: list[str]
    episodes: int
    seeds: int
    train_steps: int
    offline_iterations: int
    command: str = ""
    points: list[dict[str, Any]] = field(default_factory=list)


def build_spec(
    scenario: Scenario,
    sets: Sequence[str],
    methods: Sequence[str],
    resources: Sequence[str] | None,
    episodes: int,
    seeds: int,
    train_steps: int,
    offline_iterations: int,
    command: str = "",
) -> SweepSpec:
    """Parse and validate everything before any run: paths, values, methods, every point's scenario."""
    settings = [parse_setting(s) for s in sets]
    if resources:
        bad = [r for r in resources if r not in ("start", "path")]
        if bad:
            raise LaenetError(f"--resources: expected start and/or path, got {', '.join(bad)}")
        settings.append(Setting("objective.resources", tuple(resources)))
    paths = [s.path for s in settings]
    if len(set(paths)) != len(paths):
        raise LaenetError(f"--set: a path is given twice ({', '.join(paths)})")
    if not settings:
        raise LaenetError("give at least one --set PATH=V1,V2,...")
    for s in settings:
        if s.is_reward:
            name = s.path.removeprefix("reward.")
            allowed = REWARD_PARAMETERS["risk_aware"]
            if name not in allowed:
                raise LaenetError(
                    f"--set {s.path}: the built-in rewards have the parameters "
                    f"{', '.join('reward.' + k for k in allowed)}"
                )
            low, high = allowed[name]
            for v in s.values:
                if isinstance(v, bool) or not isinstance(v, int | float) or not low <= v <= high:
                    raise LaenetError(f"--set {s.path}: {v!r} is not a number in [{low:g}, {high:g}]")
    if not methods:
        raise LaenetError("--methods: give at least one method")
    for m in methods:
        if m not in (*BUILTIN_METHODS, *LEARNED_METHODS) and not (Path(m) / "policy.pt").is_file():
            raise LaenetError(
                f"--methods: '{m}' is neither one of {', '.join((*BUILTIN_METHODS, *LEARNED_METHODS))} "
                "nor a training run directory with policy.pt"
            )
    spec = SweepSpec(scenario, settings, list(methods), episodes, seeds, train_steps, offline_iterations, command)
    for values in itertools.product(*(s.values for s in settings)):
        assignment = dict(zip(paths, values))
        point = point_scenario(scenario, assignment)
        if "offline" in methods and point.layout == "random":
            raise LaenetError("--methods offline needs a fixed layout; this scenario draws new users every episode")
        spec.points.append(assignment)
    return spec


def _runs(ctx: Context, spec: SweepSpec) -> list[tuple[dict[str, Any], str, int, Run, Run]]:
    """(assignment, method, seed, method run, bound run) for every row of the table."""
    rows = []
    for assignment in spec.points:
        scenario = point_scenario(spec.scenario, assignment)
        reward = {k.removeprefix("reward."): v for k, v in assignment.items() if k.startswith("reward.")}
        where = ", ".join(f"{k}={v}" for k, v in assignment.items())
        bound = Run(
            bound_task,
            {"scenario": scenario_params(scenario), "episodes": spec.episodes, "seed": EVAL_SEED},
            f"bound at {where}",
        )
        for method in spec.methods:
            for seed in range(spec.seeds if method in LEARNED_METHODS else 1):
                label = f"{method} at {where}" + (f", seed {seed}" if method in LEARNED_METHODS else "")
                if method in LEARNED_METHODS:
                    run = ctx.train_run(scenario, method, seed, label=f"train {label}")
                    if method == "llara" and reward:
                        run = Run(run.task, {**run.params, "reward_parameters": reward}, run.label, run.attachments)
                elif method in BUILTIN_METHODS:
                    run = ctx.eval_run(scenario, method, label)
                else:
                    run = Run(
                        evaluate_task,
                        {
                            "scenario": scenario_params(scenario),
                            "policy": "trained",
                            "trained_run": str(Path(method).resolve()),
                            "episodes": spec.episodes,
                            "seed": EVAL_SEED,
                        },
                        label,
                        {"policy_files": pack_dir(Path(method), POLICY_FILES)},
                    )
                rows.append((assignment, method, seed, run, bound))
    return rows


def _metrics(result: dict[str, Any], bound: dict[str, Any]) -> dict[str, Any]:
    evaluation = result.get("evaluation", result)
    latency, objective = np.asarray(evaluation["latency_s"]), np.asarray(evaluation["objective"])
    return {
        "policy": evaluation["policy"],
        "episodes": evaluation["episodes"],
        "latency_mean_s": float(latency.mean()),
        "latency_ci95_s": confidence_half_width(latency),
        "objective_mean": float(objective.mean()),
        "objective_ci95": confidence_half_width(objective),
        "sum_power_w": float(np.mean(evaluation["sum_power_w"])),
        "unfinished": int(np.sum(evaluation["unfinished"])),
        "bound_s": float(np.mean(bound["bound_s"])),
        "objective_bound": float(np.mean(bound["objective_bound"])),
        "bound_violations": int(np.sum(objective < np.asarray(bound["objective_bound"]))),
    }


def _label(value: Any) -> str:
    return str(value).replace(" ", "")


def _figures(out: Path, spec: SweepSpec, rows: list[dict[str, Any]]) -> list[str]:
    """Per swept field: each metric of :data:`PLOTTED` against its values, one line per method (and per value
    of the other fields), mean over seeds with 95 % CIs (across seeds when several, else across episodes)."""
    files = []
    for setting in spec.settings:
        others = [s.path for s in spec.settings if s.path != setting.path]
        fig, axes = figure("double", 2.6, ncols=len(PLOTTED))
        numeric = all(isinstance(v, int | float) and not isinstance(v, bool) for v in setting.values)
        xs = list(setting.values) if numeric else list(range(len(setting.values)))
        groups = sorted({(r["method"], tuple(_label(r[o]) for o in others)) for r in rows}, key=str)
        for ax, (metric, ci, name) in zip(axes, PLOTTED):
            for method, rest in groups:
                means, cis = [], []
                for v in setting.values:
                    sel = [
                        r
                        for r in rows
                        if r["method"] == method
                        and _label(r[setting.path]) == _label(v)
                        and tuple(_label(r[o]) for o in others) == rest
                    ]
                    vals = np.array([r[metric] for r in sel])
                    means.append(vals.mean() if len(vals) else np.nan)
                    if len(vals) > 1:
                        cis.append(confidence_half_width(vals))
                    else:
                        cis.append(sel[0][ci] if sel and ci else 0.0)
                base = method if method in COLORS else Path(method).name
                label = METHOD_LABELS.get(base, base) + (f" ({', '.join(rest)})" if rest else "")
                ax.errorbar(
                    xs,
                    means,
                    yerr=cis,
                    marker="o",
                    ms=3,
                    capsize=2,
                    lw=1.0,
                    label=label,
                    color=COLORS.get(base) if not rest else None,
                )
            if metric == "objective_mean":
                bounds = [
                    np.mean([r["objective_bound"] for r in rows if _label(r[setting.path]) == _label(v)])
                    for v in setting.values
                ]
                ax.plot(xs, bounds, ls=":", color="k", lw=1.0, label="objective bound (mean)")
            ax.set(xlabel=setting.path, ylabel=name)
            if not numeric:
                ax.set_xticks(xs, [_label(v) for v in setting.values], fontsize=7)
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=6, loc="best")
        fig.tight_layout()
        files.append(save_figure(fig, out, "fig_" + re.sub(r"[^A-Za-z0-9_]+", "-", setting.path).strip("-")) + ".png")
    return files


def _report(
    out: Path, spec: SweepSpec, rows: list[dict[str, Any]], figures: list[str], executor: Executor, seconds: float
) -> Path:
    lines = [f"# Sweep of {spec.scenario.name}", ""]
    if spec.command:
        lines += [f"Command: `{spec.command}`", ""]
    lines += [
        f"Grid: {' x '.join(f'{s.path} in {list(s.values)}' for s in spec.settings)} "
        f"({len(spec.points)} points); methods {', '.join(spec.methods)}; {spec.episodes} episodes per "
        f"evaluation (common random numbers, seeds {EVAL_SEED}..{EVAL_SEED + spec.episodes - 1}); "
        f"{spec.seeds} training seed(s) of {spec.train_steps} steps for ppo/llara; "
        f"{executor.executed} runs executed, {executor.cached} read from the cache, {seconds:.0f} s.",
        "",
    ]
    paths = [s.path for s in spec.settings]
    header = [*paths, "method", "seed", "latency (s)", "objective", "objective bound", "sum P (W)", "unfinished"]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        lines.append(
            "| "
            + " | ".join(
                [
                    *(_label(r[p]) for p in paths),
                    r["method"],
                    str(r["seed"]),
                    f"{r['latency_mean_s']:.3f} ± {r['latency_ci95_s']:.3f}",
                    f"{r['objective_mean']:.3f} ± {r['objective_ci95']:.3f}",
                    f"{r['objective_bound']:.3f}",
                    f"{r['sum_power_w']:.4f}",
                    str(r["unfinished"]),
                ]
            )
            + " |"
        )
    lines += ["", *(f"![{f}]({f})" for f in figures), ""]
    path = out / "report.md"
    atomic_write_text(path, "\n".join(lines))
    return path


def run_sweep(
    spec: SweepSpec, out: Path, workers: int = 1, ray_address: str | None = None, population: bool = True
) -> dict[str, Any]:
    """Run (or read from the cache) every row of the sweep, then write the CSV, figures and report."""
    began = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    executor = Executor(out / "cache", workers=workers, ray_address=ray_address, population=population)
    budget = BUDGETS["quick"].__class__(
        **{
            **vars(BUDGETS["quick"]),
            "name": "sweep",
            "train_steps": spec.train_steps,
            "episodes": spec.episodes,
            "offline_iterations": spec.offline_iterations,
            "eval_every": max(spec.train_steps // 4096, 1),
            "curve_episodes": 8,
        }
    )
    progress = Progress("sweep")
    ctx = Context(out=out, budget=budget, executor=executor, seeds=spec.seeds, progress=progress, resources=None)
    table = _runs(ctx, spec)
    runs = [run for *_, run, _ in table] + [bound for *_, bound in table]
    try:
        with progress:
            progress.begin("runs")
            results = ctx.map(runs)
            progress.finish(f"{len(results)} runs")
    finally:
        executor.close()
    n = len(table)
    rows = []
    for (assignment, method, seed, _, _), result, bound in zip(table, results[:n], results[n:]):
        rows.append(
            {
                **{k: (_label(v) if isinstance(v, list | dict) else v) for k, v in assignment.items()},
                "method": method,
                "seed": seed,
                **_metrics(result, bound),
            }
        )
    csv_file = write_csv(out, "results.csv", rows)
    figures = _figures(out, spec, rows)
    report = _report(out, spec, rows, figures, executor, time.perf_counter() - began)
    return {
        "out": str(out),
        "rows": len(rows),
        "csv": str(out / csv_file),
        "figures": figures,
        "report_md": str(report),
        "executed": executor.executed,
        "cached": executor.cached,
    }
