"""What every experiment of ``laenet reproduce`` shares: budgets, the run context, the runs it submits,
figure and CSV output, and the result record the report is built from."""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.typing import RcKeyType  # noqa: E402

from laenet.env.evaluation import confidence_half_width  # noqa: E402
from laenet.experiments.executor import Executor, Run, RunListener  # noqa: E402
from laenet.experiments.tasks import evaluate_task, scenario_params, train_task, unpack_dir  # noqa: E402
from laenet.files import atomic_write_text  # noqa: E402
from laenet.model.rewards import RewardRef  # noqa: E402
from laenet.model.scenario import Scenario, load_scenario  # noqa: E402

SINGLE_COLUMN_IN = 3.5
DOUBLE_COLUMN_IN = 7.16
PNG_DPI = 200

METHOD_LABELS = {"rp": "RP", "gh": "ARPO-GH", "ppo": "ARPO-PPO", "llara": "ARPO-LLaRA", "offline": "Offline"}
METHOD_COLORS = {"rp": "#7f7f7f", "gh": "#1f77b4", "ppo": "#ff7f0e", "llara": "#d62728", "offline": "#2ca02c"}
REWARDS = {"ppo": "bottleneck", "llara": "risk_aware"}


@dataclass(frozen=True)
class Budget:
    """How much work one reproduction does. ``tiny`` exists for the tests (``--budget tiny``)."""

    name: str
    train_steps: int | None  # PPO environment slots per training run; None: PPOConfig's default
    eval_every: int  # PPO iterations between the deterministic evaluations of the learning curve
    curve_episodes: int  # episodes of each point of the learning curve
    episodes: int  # evaluator episodes per method and setting
    seeds: int  # training seeds
    offline_iterations: int  # Adam steps of the offline planner
    complexity_users: tuple[int, ...]
    complexity_repeats: int
    complexity_batch: int  # instances solved at once by the batched ARPO
    fleet_offline_episodes: int = 5  # episodes planned one by one for the offline reference on random fleet layouts
    sweep_policy: str = "gh"  # trajectory policy of the ζ and (P^max, B) sweeps: gh, or llara (trained on dist-i)
    ppo: dict[str, Any] = field(default_factory=dict)  # other PPOConfig fields; PPOConfig's defaults otherwise


ALL_USERS = tuple(2**k for k in range(1, 11))
BUDGETS = {
    "tiny": Budget(
        "tiny",
        train_steps=512,
        eval_every=1,
        curve_episodes=4,
        episodes=8,
        seeds=1,
        offline_iterations=5,
        complexity_users=(2, 16, 32),
        complexity_repeats=3,
        complexity_batch=16,
        fleet_offline_episodes=1,
        ppo={"num_envs": 8, "num_steps": 32, "num_minibatches": 2, "update_epochs": 2},
    ),
    "quick": Budget(
        "quick",
        train_steps=None,
        eval_every=1,
        curve_episodes=64,
        episodes=200,
        seeds=2,
        offline_iterations=400,
        complexity_users=ALL_USERS,
        complexity_repeats=20,
        complexity_batch=256,
    ),
    "full": Budget(
        "full",
        train_steps=500_000,
        eval_every=2,
        curve_episodes=100,
        episodes=1000,
        seeds=5,
        offline_iterations=400,
        complexity_users=ALL_USERS,
        complexity_repeats=100,
        complexity_batch=1024,
        fleet_offline_episodes=20,
        sweep_policy="llara",
    ),
}

EVAL_SEED = 0  # evaluator episodes 0, 1, ... for every method (common random numbers)
CURVE_SEED = 10_000  # episodes of the learning curves (disjoint from the evaluation episodes)


@dataclass
class Comparison:
    """One number the paper states, next to ours."""

    quantity: str
    paper: str
    ours: str
    setting: str
    trend: bool | None = None  # the direction matches (sign of a gain, sense of a trend); None: not judged
    value: bool | None = None  # ours within ``tolerance`` of the paper's number; None: no number to match
    tolerance: str = ""  # what "within" means for ``value``, e.g. "±10 %"
    note: str = ""


@dataclass
class ExperimentResult:
    """What an experiment produced; saved as ``DIR/<name>/result.json`` and read by the report."""

    name: str
    title: str
    figures: list[str] = field(default_factory=list)  # paths relative to DIR, without suffix
    csvs: list[str] = field(default_factory=list)  # paths relative to DIR
    comparisons: list[Comparison] = field(default_factory=list)
    tables: list[dict[str, Any]] = field(default_factory=list)  # {"title", "columns", "rows"}
    settings: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    status: str = "ok"  # ok | failed
    error: str = ""
    seconds: float = 0.0  # wall time of the experiment itself (its prefetched trainings ran before)
    run_seconds: float = 0.0  # seconds the runs it used took when they were executed (now or earlier)
    runs: int = 0

    def save(self, out: Path) -> None:
        (out / self.name).mkdir(parents=True, exist_ok=True)
        atomic_write_text(out / self.name / "result.json", json.dumps(asdict(self), indent=2))

    @classmethod
    def load(cls, path: Path) -> ExperimentResult:
        data = json.loads(path.read_text())
        data["comparisons"] = [Comparison(**c) for c in data["comparisons"]]
        return cls(**data)


class Progress(RunListener, Protocol):
    """What the display is told: an experiment (or the prefetch stage) begins, runs are submitted and done,
    the experiment ends with a status.  The command draws it with rich."""

    def begin(self, name: str) -> None: ...

    def submitted(self, runs: Sequence[Run]) -> None: ...

    def finish(self, status: str) -> None: ...


@dataclass
class Context:
    """Everything an experiment needs: the output folder, the budget, the executor, the settings."""

    out: Path
    budget: Budget
    executor: Executor
    seeds: int
    llara_reward: str = "risk_aware"  # a built-in name or FILE.py:FUNC (e.g. design-reward's best_reward.py)
    progress: Progress | None = None
    resources: str | None = "start"  # (r, P) of every run: start (the paper) or path
    # (docs/beyond-the-paper.md#resource-modes); None: every scenario keeps its own mode (a sweep, whose points
    # set objective.resources)
    # a model-written llara_reward runs in the workers (docs/trust-boundary.md#trust-boundary)
    trust_model_code: bool = False

    def map(self, runs: Sequence[Run]) -> list[dict[str, Any]]:
        if self.progress is not None:
            self.progress.submitted(runs)
        return self.executor.map(runs, self.progress)

    def map_groups(self, groups: dict[Any, list[Run]]) -> dict[Any, list[dict[str, Any]]]:
        """:meth:`map` over groups of runs at once (one submission, so all run in parallel)."""
        flat = self.map([run for runs in groups.values() for run in runs])
        out, i = {}, 0
        for key, runs in groups.items():
            out[key], i = flat[i : i + len(runs)], i + len(runs)
        return out

    def folder(self, name: str) -> Path:
        path = self.out / name
        path.mkdir(parents=True, exist_ok=True)
        return path

    # ---------------------------------------------------------------------------------------- runs
    def with_resources(self, scenario: Scenario) -> Scenario:
        """``scenario`` with the reproduction's resource mode (unchanged, so the same cache key, when it has it)."""
        return scenario if self.resources is None else scenario.with_resources(self.resources)

    def training_resources(self, scenario: Scenario) -> Scenario:
        """The scenario a learner trains on: with the resource mode, but path resources only on fixed layouts
        (on a random layout they would need a path-aware ARPO solve per new episode; it trains at the start)."""
        return scenario.with_resources("start") if scenario.layout == "random" else self.with_resources(scenario)

    def reward_params(self, method: str) -> dict[str, Any]:
        """The reward of ``ppo`` / ``llara`` as run parameters (a user file travels as its source)."""
        spec = REWARDS[method] if method == "ppo" else self.llara_reward
        if not RewardRef.is_ref(spec):
            return {"reward": spec}
        ref = RewardRef.parse(spec)
        params = {"reward": ref.file.name, "reward_function": ref.function, "reward_source": ref.read()}
        return params | ({"trust_model_code": True} if self.trust_model_code else {})

    def ppo_config(self, seed: int) -> dict[str, Any]:
        from laenet.rl.config import PPOConfig

        b = self.budget
        return PPOConfig(
            total_steps=self.train_steps,
            eval_every=b.eval_every,
            eval_episodes=b.curve_episodes,
            eval_seed=CURVE_SEED,
            seed=seed,
            **b.ppo,
        ).to_dict()

    @property
    def train_steps(self) -> int:
        """PPO environment slots per training run (the budget's, or PPOConfig's default)."""
        if self.budget.train_steps is not None:
            return self.budget.train_steps
        from laenet.rl.config import PPOConfig

        return PPOConfig().total_steps

    def train_run(self, scenario: Scenario, method: str, seed: int, label: str | None = None) -> Run:
        """PPO (``ppo``: bottleneck reward) or LLaRA (``llara``) on ``scenario`` with seed ``seed``; the
        final policy is evaluated on the evaluator's episodes of the same scenario.  ``label`` names the
        run in the progress display (default: method, scenario and seed)."""
        scenario = self.training_resources(scenario)
        params: dict[str, Any] = {
            "scenario": scenario_params(scenario),
            **self.reward_params(method),
            "label": method,
            "ppo": self.ppo_config(seed),
            "evaluate": {"episodes": self.budget.episodes, "seed": EVAL_SEED},
        }
        run = Run(train_task, params, label or f"train {METHOD_LABELS[method]} on {scenario.name}, seed {seed}")
        if self.executor.ray_address is None:  # checkpoints on this machine: an interrupted training resumes
            run.attachments["run_dir"] = str(self.out / "runs" / f"{run.key}.partial")
        return run

    def training_runs(
        self, scenario: Scenario, methods: Sequence[str] = ("ppo", "llara"), seeds: int | None = None
    ) -> dict[tuple[str, int], Run]:
        """The training run of every (method, seed) on ``scenario``."""
        return {(m, s): self.train_run(scenario, m, s) for m in methods for s in range(seeds or self.seeds)}

    def train_all(
        self, scenario: Scenario, methods: Sequence[str] = ("ppo", "llara"), seeds: int | None = None
    ) -> dict[tuple[str, int], tuple[Run, dict[str, Any]]]:
        """Every (method, seed) training on ``scenario``: ``{(method, seed): (run, result)}``."""
        runs = self.training_runs(scenario, methods, seeds)
        return {k: (run, result) for (k, run), result in zip(runs.items(), self.map(list(runs.values())))}

    def policy_dir(self, run: Run, result: dict[str, Any]) -> Path:
        """The trained policy of ``run`` as a run directory under ``DIR/runs`` (usable by ``laenet evaluate``)."""
        path = self.out / "runs" / run.key
        if not (path / "policy.pt").is_file():
            unpack_dir(result["files"], path)
        return path

    def eval_run(
        self, scenario: Scenario, policy: str, label: str, trained: tuple[Run, dict[str, Any]] | None = None
    ) -> Run:
        """The common evaluator for a built-in policy, ``offline`` or a trained policy ``(run, result)``."""
        params: dict[str, Any] = {
            "scenario": scenario_params(self.with_resources(scenario)),
            "policy": policy,
            "episodes": self.budget.episodes,
            "seed": EVAL_SEED,
        }
        attachments: dict[str, Any] = {}
        if policy == "offline":
            params["offline_iterations"] = self.budget.offline_iterations
        if trained is not None:
            params["policy"] = "trained"
            params["trained_run"] = trained[0].key
            attachments["policy_files"] = trained[1]["files"]
        return Run(evaluate_task, params, label, attachments)


# -------------------------------------------------------------------------------------- scenarios
def random_three_users() -> Scenario:
    """``random.yaml`` with 3 users per episode, the batch size of ``multi-batch.yaml``."""
    return load_scenario("random").with_updates(num_users=3, name="random-3")


# --------------------------------------------------------------------------------------- statistics
def mean_ci(values: Sequence[float] | np.ndarray) -> tuple[float, float]:
    array = np.asarray(values, dtype=np.float64)
    return float(array.mean()), confidence_half_width(array)


TOLERANCE = 0.1  # relative tolerance of the report's "value within tolerance"
TOLERANCE_TEXT = f"±{100 * TOLERANCE:g} % of the paper's value"


def within(ours: float, paper: float, tolerance: float = TOLERANCE) -> bool:
    """Ours within ``tolerance`` (relative) of the paper's value: the report's test for absolute numbers."""
    return abs(ours - paper) <= tolerance * abs(paper)


def reduction_percent(baseline: float, method: float) -> float:
    """How much lower ``method`` is than ``baseline``, in percent of ``baseline``."""
    return 100.0 * (baseline - method) / baseline


# ------------------------------------------------------------------------------------------ output
STYLE: dict[RcKeyType, Any] = {
    "font.size": 8,
    "axes.labelsize": 8,
    "legend.fontsize": 7,
    "xtick.labelsize": 7,
    "ytick.labelsize": 7,
    "axes.titlesize": 8,
    "lines.linewidth": 1.2,
    "savefig.bbox": "tight",
    "pdf.fonttype": 42,
}


def blank_figure(width: str = "single", height_in: float = 2.6) -> plt.Figure:
    """An empty figure of IEEE width (``single``: 3.5 in, ``double``: 7.16 in) in the house style."""
    plt.rcParams.update(STYLE)
    return plt.figure(figsize=(SINGLE_COLUMN_IN if width == "single" else DOUBLE_COLUMN_IN, height_in))


def figure(width: str = "single", height_in: float = 2.6, **kwargs: Any) -> tuple[plt.Figure, Any]:
    """:func:`blank_figure` with ``plt.subplots`` axes (``kwargs``: ncols, gridspec_kw, ...)."""
    fig = blank_figure(width, height_in)
    return fig, fig.subplots(**kwargs)


def save_figure(fig: plt.Figure, out: Path, relative: str) -> str:
    """Write ``relative``.png and .pdf under ``out``; returns ``relative`` for the result record."""
    path = out / relative
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path.with_suffix(".png"), dpi=PNG_DPI)
    fig.savefig(path.with_suffix(".pdf"))
    plt.close(fig)
    return relative


def write_csv(out: Path, relative: str, rows: Sequence[dict[str, Any]]) -> str:
    """Rows (dicts with the same keys) as CSV; returns ``relative``."""
    path = out / relative
    path.parent.mkdir(parents=True, exist_ok=True)
    columns = list(rows[0]) if rows else []
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns, lineterminator="\n")
        writer.writeheader()
        writer.writerows({k: _csv_value(v) for k, v in row.items()} for row in rows)
    return relative


def _csv_value(value: Any) -> Any:
    return f"{value:.6g}" if isinstance(value, float) else value


def fmt(value: float, unit: str = "", digits: int = 2) -> str:
    return f"{value:.{digits}f}{(' ' + unit) if unit else ''}"


def pm(row: dict[str, Any]) -> str:
    """``mean ± ci`` of a row with ``latency_mean_s`` and ``latency_ci95_s``."""
    return f"{row['latency_mean_s']:.2f} ± {row['latency_ci95_s']:.2f}"


# ------------------------------------------------------------------------------------------- sweeps
SWEEP_SEED = 0  # the sweeps train one ARPO-LLaRA policy per point


@dataclass(frozen=True)
class SweepPolicy:
    """The trajectory policy of the ζ and (P^max, B) sweeps: ARPO-GH, or ARPO-LLaRA trained at every point
    (ARPO's powers and the rates change from point to point, so a policy trained at one point does not fit
    another)."""

    method: str  # gh | llara
    description: str

    def run(self, ctx: Context, scenario: Scenario, label: str) -> Run:
        if self.method == "gh":
            return ctx.eval_run(scenario, "gh", f"{label}: ARPO-GH")
        return ctx.train_run(scenario, "llara", SWEEP_SEED, f"{label}: train ARPO-LLaRA")

    def evaluate(self, ctx: Context, points: dict[Any, tuple[Scenario, str]]) -> dict[Any, dict[str, Any]]:
        """The evaluator's result at every sweep point ``{key: (scenario, label)}``, all submitted at once."""
        runs = {key: self.run(ctx, scenario, label) for key, (scenario, label) in points.items()}
        results = dict(zip(runs, ctx.map(list(runs.values()))))
        return {key: r if self.method == "gh" else r["evaluation"] for key, r in results.items()}


def sweep_policy(ctx: Context) -> SweepPolicy:
    """ARPO-GH for the quick and tiny budgets; ARPO-LLaRA trained per point for the full one when PPO is
    available (ARPO-GH otherwise, saying why)."""
    if ctx.budget.sweep_policy != "llara":
        return SweepPolicy("gh", f"ARPO-GH (the {ctx.budget.name} budget sweeps with the heuristic trajectory)")
    return SweepPolicy("llara", f"ARPO-LLaRA trained at every point (seed {SWEEP_SEED}, {ctx.train_steps:,} steps)")


def sweep_prefetch(ctx: Context, points: dict[Any, tuple[Scenario, str]]) -> list[Run]:
    """The trainings of a sweep, for the runner to start early (none when the sweep flies ARPO-GH)."""
    policy = sweep_policy(ctx)
    return [policy.run(ctx, scenario, label) for scenario, label in points.values()] if policy.method == "llara" else []
