"""Beyond the paper: a fleet of K UAVs serving N users on random layouts of the 2 km area (``fleet-random``).

Two sweeps on the evaluator's episodes (common random numbers: the same layouts and fading for every method):
the latency against the number of UAVs K = 1 ... 4 at N = 16 users, and against N = 4 ... 64 at K = 4.  A
fleet of K takes the first K UAVs of ``fleet-random`` (150 m above the corners of the area); every user is
served by one UAV for the whole session (docs/fleets.md#fleet-k-uavs-beyond-the-paper).  Methods: RP, hover,
ARPO-GH (each UAV to the centroid of its own users), the shared-actor MAPPO policy (the set network,
docs/fleets.md#set-network) trained at every point, the one policy trained at K = 4, N = 16 and flown at every
point without retraining (the transfer row), the per-episode latency lower bound, and the offline plan of the
first few episodes (a plan is for one layout, so each episode is planned on its own).
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any

import numpy as np
from matplotlib import ticker

from laenet.env.marl_eval import Entry, check_layout, episode_metrics, layout
from laenet.experiments.common import (
    EVAL_SEED,
    METHOD_COLORS,
    Context,
    ExperimentResult,
    figure,
    mean_ci,
    pm,
    save_figure,
    write_csv,
)
from laenet.experiments.executor import Run
from laenet.experiments.tasks import bound_task, scenario_params, teacher_task, untrained_task
from laenet.files import atomic_write_text
from laenet.model.scenario import Scenario, load_scenario
from laenet.offline import episode_layout
from laenet.rl.teacher import TeacherConfig

NAME = "fleet"
TITLE = "Fleet: latency against the number of UAVs and of users (beyond the paper)"
BASE = "fleet-random"
UAV_COUNTS = (1, 2, 3, 4)
USERS_AT_UAV_SWEEP = 16
USER_COUNTS = (4, 8, 16, 32, 64)
UAVS_AT_USER_SWEEP = 4
BASELINES = ("rp", "hover", "gh")
TRAIN_SEED = 0  # one MAPPO training per point, as the sweeps of the paper's figures train one policy per point
POLICY_NET = "set"  # the set network, trained with its own defaults (PPOConfig.for_net, as laenet train's)
# the teacher (laenet.rl.teacher) per budget, over TeacherConfig's defaults (the full budget's)
TEACHER_BUDGETS: dict[str, dict[str, Any]] = {
    "tiny": {
        "episodes": 1,
        "dagger_rounds": 1,
        "dagger_episodes": 1,
        "plan_iterations": 5,
        "replan_iterations": 5,
        "clone_steps": 10,
        "validation_episodes": 2,
    },
    "quick": {
        "episodes": 8,
        "dagger_rounds": 1,
        "dagger_episodes": 4,
        "plan_iterations": 100,
        "replan_iterations": 50,
        "clone_steps": 1000,
        "validation_episodes": 64,
    },
    "full": {},
}
ONE_POLICY_SHARE = 4  # the one policy takes this fraction of a point's teacher episodes from each point
TRANSFER_POINT = (UAVS_AT_USER_SWEEP, USERS_AT_UAV_SWEEP)  # fleet-random itself: where the transfer policy trains
LABELS = {
    "rp": "RP",
    "hover": "Hover",
    "gh": "ARPO-GH",
    "untrained": "set actor (untrained)",
    "mappo": "ARPO-MAPPO (taught)",
    "transfer": "ARPO-MAPPO (taught; one policy)",
    "offline": "Offline",
    "bound": "lower bound",
}
COLORS = {
    **METHOD_COLORS,
    "hover": "#8c564b",
    "untrained": "#9467bd",
    "mappo": METHOD_COLORS["ppo"],
    "transfer": "#17becf",
}
COMPETITIVE = (
    "gh",
    "untrained",
    "mappo",
    "transfer",
)  # drawn as their gap to the bound; RP and Hover in a panel of their own
SWEEPS = {"uavs": "K (UAVs)", "users": "N (users)"}
FINAL_EVALUATION_ONLY = 10**9  # PPO's eval_every: evaluate after the last iteration only


def fleet_scenario(uavs: int, users: int) -> Scenario:
    """``fleet-random`` with its first ``uavs`` UAVs and ``users`` users per episode."""
    base = load_scenario(BASE)
    return base.with_updates(uavs=base.model_dump()["uavs"][:uavs], num_users=users, name=f"{BASE}-k{uavs}-n{users}")


def sweep_points() -> dict[str, list[tuple[int, int]]]:
    """``(K, N)`` of each sweep; (4, 16) lies on both and is run once."""
    return {
        "uavs": [(k, USERS_AT_UAV_SWEEP) for k in UAV_COUNTS],
        "users": [(UAVS_AT_USER_SWEEP, n) for n in USER_COUNTS],
    }


def all_points() -> list[tuple[int, int]]:
    return list(dict.fromkeys(p for points in sweep_points().values() for p in points))


def point_label(point: tuple[int, int]) -> str:
    return f"K = {point[0]}, N = {point[1]}"


def offline_runs(ctx: Context, point: tuple[int, int]) -> list[Run]:
    """The offline plan of each of the first ``fleet_offline_episodes`` evaluation episodes, planned one by one
    (a plan is for one layout) and flown on that episode's fading."""
    runs = []
    for seed in range(EVAL_SEED, EVAL_SEED + min(ctx.budget.fleet_offline_episodes, ctx.budget.episodes)):
        label = f"plan and evaluate Offline at {point_label(point)}, episode {seed}"
        run = ctx.eval_run(episode_layout(fleet_scenario(*point), seed), "offline", label)
        runs.append(Run(run.task, {**run.params, "episodes": 1, "seed": seed}, label))
    return runs


def set_net_ppo(ctx: Context) -> dict[str, Any]:
    """The set network's PPO settings at the budget (its defaults from ``PPOConfig.for_net``), evaluated once at
    the end of a training (no learning curve: this experiment compares final policies)."""
    return {**ctx.ppo_config(TRAIN_SEED, POLICY_NET), "eval_every": FINAL_EVALUATION_ONLY}


def teacher_settings(ctx: Context, points: int) -> dict[str, Any]:
    """The teacher at the budget; the one policy of ``points`` fleets takes 1 / ONE_POLICY_SHARE of a point's
    episodes (planned, relabelled and validated) from each."""
    teacher = TeacherConfig(**TEACHER_BUDGETS[ctx.budget.name])
    if points > 1:

        def share(value: int) -> int:
            return max(1, value // ONE_POLICY_SHARE)

        teacher = dataclasses.replace(
            teacher,
            episodes=share(teacher.episodes),
            dagger_episodes=share(teacher.dagger_episodes),
            validation_episodes=share(teacher.validation_episodes),
        )
    return teacher.to_dict()


def teacher_run(ctx: Context, points: list[tuple[int, int]], label: str) -> Run:
    """MAPPO with the set network taught by the offline plan (laenet.rl.teacher) on the fleets of ``points``,
    fine-tuned with the bottleneck reward (the fleet's team reward) on the first; evaluated on the first."""
    params = {
        "scenarios": [scenario_params(ctx.training_resources(fleet_scenario(*p))) for p in points],
        "reward": "bottleneck",
        "label": "ppo",
        "ppo": set_net_ppo(ctx),
        "teacher": teacher_settings(ctx, len(points)),
        "evaluate": {"episodes": ctx.budget.episodes, "seed": EVAL_SEED},
    }
    run = Run(teacher_task, params, label)
    if ctx.executor.ray_address is None:  # checkpoints and plans on this machine: an interrupted run resumes
        run.attachments["run_dir"] = str(ctx.out / "runs" / f"{run.key}.partial")
        run.attachments["plan_cache"] = str(ctx.out / "plans")
    return run


def mappo_runs(ctx: Context) -> dict[tuple[int, int], Run]:
    """The taught MAPPO training of every point."""
    return {p: teacher_run(ctx, [p], f"teach ARPO-MAPPO at {point_label(p)}") for p in all_points()}


def one_policy_run(ctx: Context) -> Run:
    """The one policy: taught on every point at once, fine-tuned at ``TRANSFER_POINT``."""
    points = [TRANSFER_POINT, *(p for p in all_points() if p != TRANSFER_POINT)]
    return teacher_run(ctx, points, f"teach {LABELS['transfer']} on every point")


def untrained_run(ctx: Context, point: tuple[int, int]) -> Run:
    """The untrained set actor (the start of every training) on the evaluator's episodes."""
    params = {
        "scenario": scenario_params(ctx.with_resources(fleet_scenario(*point))),
        "reward": "bottleneck",
        "ppo": set_net_ppo(ctx),
        "episodes": ctx.budget.episodes,
        "seed": EVAL_SEED,
    }
    return Run(untrained_task, params, f"evaluate the {LABELS['untrained']} at {point_label(point)}")


def prefetch(ctx: Context) -> list[Run]:
    """The taught trainings, the largest point first: a point's training costs about in proportion to K N (the
    actor's user tokens; docs/results/speed.md#laenet-reproduce---quick), and the workers take the runs in order,
    so the longest should not be the last to start."""
    runs = mappo_runs(ctx)
    return [runs[p] for p in sorted(runs, key=lambda p: -p[0] * p[1])]


def _statistics(evaluation: dict[str, Any], bound: dict[str, Any]) -> dict[str, Any]:
    """Mean and 95 % CI over the episodes evaluated (the first ones of the evaluator's), and the mean bound on
    the same episodes."""
    episodes = len(evaluation["latency_s"])
    latency, ci = mean_ci(evaluation["latency_s"])
    objective, objective_ci = mean_ci(evaluation["objective"])
    return {
        "episodes": episodes,
        "latency_mean_s": latency,
        "latency_ci95_s": ci,
        "objective_mean": objective,
        "objective_ci95": objective_ci,
        "sum_power_w": float(np.mean(evaluation["sum_power_w"])),
        "unfinished": int(np.sum(evaluation["unfinished"])),
        "separation_violations": int(np.sum(evaluation["separation_violations"])),
        "bound_s": float(np.mean(bound["bound_s"][:episodes])),
    }


POOLED = ("latency_s", "objective", "sum_power_w", "unfinished", "separation_violations")


def pooled(evaluations: list[dict[str, Any]]) -> dict[str, Any]:
    """Evaluations of single episodes as one evaluation of them all."""
    return {key: [v for e in evaluations for v in e[key]] for key in POOLED}


Evaluations = dict[tuple[tuple[int, int], str], dict[str, Any]]


def evaluate_points(ctx: Context) -> tuple[Evaluations, dict[Any, dict[str, Any]]]:
    """Every method's evaluation and the bound at every point, all submitted at once: ``{(point, method):
    result}`` (``offline``: the episodes planned); and what each taught training recorded (``{point: ...}``,
    ``"one policy"``: the one policy's)."""
    groups: dict[tuple[tuple[int, int], str], list[Run]] = {}
    for point in all_points():
        scenario = fleet_scenario(*point)
        for method in BASELINES:
            groups[(point, method)] = [
                ctx.eval_run(scenario, method, f"evaluate {LABELS[method]} at {point_label(point)}")
            ]
        groups[(point, "bound")] = [
            Run(
                bound_task,
                {
                    "scenario": scenario_params(ctx.with_resources(scenario)),
                    "episodes": ctx.budget.episodes,
                    "seed": EVAL_SEED,
                },
                f"latency lower bound at {point_label(point)}",
            )
        ]
        groups[(point, "untrained")] = [untrained_run(ctx, point)]
    groups.update({(p, "offline"): offline_runs(ctx, p) for p in all_points()})
    groups.update({(p, "mappo"): [r] for p, r in mappo_runs(ctx).items()})
    results = ctx.map_groups(groups)
    for (point, method), runs in groups.items():
        if method == "mappo":
            ctx.policy_dir(runs[0], results[(point, method)][0])
    # the one policy, taught on every point once (after the per-point runs, whose plans it reuses), at every point
    one = one_policy_run(ctx)
    one_result = ctx.map([one])[0]
    ctx.policy_dir(one, one_result)
    transfer = {
        (p, "transfer"): [
            ctx.eval_run(
                fleet_scenario(*p),
                "trained",
                f"evaluate {LABELS['transfer']} at {point_label(p)}",
                trained=(one, one_result),
            )
        ]
        for p in all_points()
    }
    results.update(ctx.map_groups(transfer))
    taught: dict[Any, dict[str, Any]] = {
        key[0]: {k: v for k, v in r[0].items() if k not in ("files", "evaluation")}
        for key, r in results.items()
        if key[1] == "mappo"
    }
    taught["one policy"] = {k: v for k, v in one_result.items() if k not in ("files", "evaluation")}
    evaluations = {
        key: pooled(r) if key[1] == "offline" else r[0].get("evaluation", r[0]) for key, r in results.items()
    }
    return evaluations, taught


def draw(ctx: Context, rows: list[dict[str, Any]], methods: list[str]) -> str:
    """Top: the competitive methods' gap to the bound (%, mean and 95 % CI) against K at N = 16 and against N at
    K = 4; bottom: the latency of RP and Hover (log axis), an order of magnitude above the others."""
    fig, axes = figure("double", 4.6, nrows=2, ncols=2)
    for column, ((sweep, axis_name), panel) in enumerate(zip(SWEEPS.items(), "ab")):
        chosen = [r for r in rows if r["sweep"] == sweep]
        xs = sorted({r[sweep] for r in chosen})
        for row, shown in enumerate(
            ([m for m in methods if m in COMPETITIVE], [m for m in methods if m not in COMPETITIVE])
        ):
            ax = axes[row][column]
            for method in shown:
                line = [r for r in chosen if r["method"] == method]
                if row == 0:
                    y = [100 * (r["latency_mean_s"] / r["bound_s"] - 1) for r in line]
                    err = [100 * r["latency_ci95_s"] / r["bound_s"] for r in line]
                else:
                    y, err = [r["latency_mean_s"] for r in line], [r["latency_ci95_s"] for r in line]
                ax.errorbar(
                    [r[sweep] for r in line],
                    y,
                    yerr=err,
                    marker="o",
                    ms=3,
                    capsize=2,
                    lw=1.0,
                    color=COLORS[method],
                    label=LABELS[method],
                )
            if row == 0:
                ax.axhline(0.0, ls=":", lw=1.0, color="k", label=f"{LABELS['bound']} (0 %)")
                ax.set_ylabel("Gap to the lower bound (%)")
            else:
                ax.set_yscale("log")
                ax.yaxis.set_major_formatter(ticker.FuncFormatter(lambda value, _: f"{value:g}"))
                ax.yaxis.set_minor_formatter(ticker.NullFormatter())
                ax.set_ylabel("Latency (s)")
            if sweep == "users":
                ax.set_xscale("log", base=2)
            ax.set_xticks(xs, [str(x) for x in xs])
            ax.set_xlabel(axis_name)
            ax.set_title(
                f"({panel}{row + 1}) "
                + (f"N = {USERS_AT_UAV_SWEEP} users" if sweep == "uavs" else f"K = {UAVS_AT_USER_SWEEP} UAVs"),
                fontsize=8,
            )
            ax.grid(alpha=0.3, which="both")
            if column == 0:
                ax.legend(fontsize=6)
    fig.tight_layout()
    return save_figure(fig, ctx.out, f"{NAME}/fleet_latency")


def tables(rows: list[dict[str, Any]], methods: list[str]) -> list[dict[str, Any]]:
    """Per sweep: every method's latency (mean ± 95 % CI), the bound and the separation violations; then the
    offline plans against ARPO-GH and the bound on the episodes planned."""
    out = []
    for sweep, points in sweep_points().items():
        table_rows = []
        for point in points:
            cells = {r["method"]: r for r in rows if r["sweep"] == sweep and (r["uavs"], r["users"]) == point}
            table_rows.append(
                [
                    str(point[0] if sweep == "uavs" else point[1]),
                    *[pm(cells[m]) for m in methods],
                    f"{cells[methods[0]]['bound_s']:.2f}",
                    " / ".join(str(cells[m]["separation_violations"]) for m in methods),
                ]
            )
        out.append(
            {
                "title": f"Latency (s, mean ± 95 % CI) against {SWEEPS[sweep]}"
                + (f" at N = {USERS_AT_UAV_SWEEP}" if sweep == "uavs" else f" at K = {UAVS_AT_USER_SWEEP}"),
                "columns": [
                    SWEEPS[sweep],
                    *[LABELS[m] for m in methods],
                    LABELS["bound"],
                    "separation violations (" + " / ".join(LABELS[m] for m in methods) + ")",
                ],
                "rows": table_rows,
            }
        )
    planned = [r for r in rows if r["method"] == "offline-gh"]
    if planned:
        offline = {(r["sweep"], r["uavs"], r["users"]): r for r in rows if r["method"] == "offline"}
        out.append(
            {
                "title": f"Offline plan of the first {planned[0]['episodes']} episodes against ARPO-GH on the same "
                "episodes (latency in s, mean ± 95 % CI)",
                "columns": ["K", "N", "Offline", "ARPO-GH", LABELS["bound"], "separation violations (Offline)"],
                "rows": [
                    [
                        str(r["uavs"]),
                        str(r["users"]),
                        pm(offline[(r["sweep"], r["uavs"], r["users"])]),
                        pm(r),
                        f"{r['bound_s']:.2f}",
                        str(offline[(r["sweep"], r["uavs"], r["users"])]["separation_violations"]),
                    ]
                    for r in planned
                    if r["sweep"] == "uavs" or (r["uavs"], r["users"]) != (4, 16)
                ],
            }
        )
    return out


def paired(evaluations: Evaluations, point: tuple[int, int], method: str, other: str) -> tuple[float, float]:
    """Mean and 95 % t-interval half width of ``method`` minus ``other``, episode by episode, at ``point``."""
    a, b = (np.asarray(evaluations[(point, m)]["latency_s"]) for m in (method, other))
    return mean_ci(a - b)


def taught_table(evaluations: Evaluations, taught: dict[Any, dict[str, Any]]) -> dict[str, Any]:
    """Per point: the taught policy and the one policy against the untrained set actor (paired, s), their gap to
    the bound, which stage was kept, and what the teacher's plans cost."""
    rows = []
    for point in all_points():
        info = taught[point]
        bound = float(np.mean(evaluations[(point, "bound")]["bound_s"]))
        cells = [point_label(point)]
        for method in ("mappo", "transfer"):
            mean, ci = paired(evaluations, point, method, "untrained")
            latency = float(np.mean(evaluations[(point, method)]["latency_s"]))
            cells += [f"{mean:+.3f} ± {ci:.3f}", f"{100 * (latency / bound - 1):.1f} %"]
        one_minus, one_ci = paired(evaluations, point, "transfer", "mappo")
        cost = info["teacher"]["plans"]
        cells += [
            f"{one_minus:+.3f} ± {one_ci:.3f}",
            info["kept"],
            f"{cost['episodes_planned']} × {cost['plan_s'] / max(cost['episodes_planned'], 1):.2f}",
            f"{cost['replans']} × {cost['replan_s'] / max(cost['replans'], 1):.2f}",
        ]
        rows.append(cells)
    return {
        "title": "Taught MAPPO against the untrained set actor (paired over the episodes, s), gap to the bound, the "
        "stage kept and the teacher's plans (count × wall s each)",
        "columns": [
            "point",
            "per point − untrained",
            "per point: gap to bound",
            "one policy − untrained",
            "one policy: gap to bound",
            "one policy − per point",
            "kept (per point)",
            "episode plans",
            "re-plans",
        ],
        "rows": rows,
    }


def marl_eval_entries(ctx: Context, evaluations: Evaluations, methods: list[str]) -> list[Entry]:
    """Every method at every point as marl-eval runs (one run per method: the training seed, or 0)."""
    entries = []
    for point in all_points():
        for method in methods:
            trained = method in ("mappo", "transfer")
            entries.append(
                Entry(
                    task=fleet_scenario(*point).name,
                    algorithm=LABELS[method],
                    run=str(TRAIN_SEED),
                    metrics=episode_metrics(evaluations[(point, method)]),
                    step_count=ctx.train_steps if trained else 0,
                )
            )
    return entries


def run(ctx: Context) -> ExperimentResult:
    evaluations, taught = evaluate_points(ctx)
    methods = [m for m in (*BASELINES, "untrained", "mappo", "transfer") if any(key[1] == m for key in evaluations)]
    if any(key[1] == "offline" for key in evaluations):  # ARPO-GH on the episodes planned, for the comparison
        planned = len(next(e for key, e in evaluations.items() if key[1] == "offline")["latency_s"])
        evaluations.update(
            {(p, "offline-gh"): {k: evaluations[(p, "gh")][k][:planned] for k in POOLED} for p in all_points()}
        )
    shown = [*methods, *(m for m in ("offline", "offline-gh") if any(key[1] == m for key in evaluations))]
    rows = [
        {
            "sweep": sweep,
            "uavs": point[0],
            "users": point[1],
            "method": method,
            **_statistics(evaluations[(point, method)], evaluations[(point, "bound")]),
            "kept": taught[point]["kept"]
            if method == "mappo"
            else taught["one policy"]["kept"]
            if method == "transfer"
            else "",
        }
        for sweep, points in sweep_points().items()
        for point in points
        for method in shown
    ]
    marl = layout(marl_eval_entries(ctx, evaluations, methods), environment=BASE)
    check_layout(marl)
    (ctx.out / NAME).mkdir(parents=True, exist_ok=True)
    atomic_write_text(ctx.out / NAME / "marl_eval.json", json.dumps(marl))
    result = ExperimentResult(
        NAME,
        TITLE,
        figures=[draw(ctx, rows, methods)],
        csvs=[write_csv(ctx.out, f"{NAME}/fleet.csv", rows)],
        tables=[*tables(rows, methods), taught_table(evaluations, taught)],
    )
    gh = {(r["uavs"], r["users"]): r["latency_mean_s"] for r in rows if r["method"] == "gh"}
    one, four = gh[(1, USERS_AT_UAV_SWEEP)], gh[(UAVS_AT_USER_SWEEP, USERS_AT_UAV_SWEEP)]
    result.notes += [
        "Beyond the paper: the paper serves four users with one UAV; these fleets are laenet's extension "
        "(docs/fleets.md#fleet-k-uavs-beyond-the-paper), on random layouts drawn for every episode, the same "
        "episodes for every method.",
        f"ARPO-GH at N = {USERS_AT_UAV_SWEEP}: {one:.2f} s with one UAV, {four:.2f} s with "
        f"{UAVS_AT_USER_SWEEP} ({100 * (one - four) / one:.0f} % lower).",
        f"Every evaluation also in marl-eval's JSON layout: {NAME}/marl_eval.json (docs/fleets.md#marl-eval-layout).",
    ]
    result.settings = {
        "scenario": BASE,
        "uav_counts": list(UAV_COUNTS),
        "users_at_uav_sweep": USERS_AT_UAV_SWEEP,
        "user_counts": list(USER_COUNTS),
        "uavs_at_user_sweep": UAVS_AT_USER_SWEEP,
        "methods": [LABELS[m] for m in methods],
        "episodes": ctx.budget.episodes,
        "marl_eval": f"{NAME}/marl_eval.json",
    }
    if "offline" in shown:
        result.settings["offline"] = (
            f"the first {min(ctx.budget.fleet_offline_episodes, ctx.budget.episodes)} "
            f"episodes planned one by one, {ctx.budget.offline_iterations} Adam steps"
        )
    ppo = set_net_ppo(ctx)
    net = {k: ppo[k] for k in ("policy_net", "hidden", "learning_rate", "init_log_std")}
    result.settings["mappo_training"] = (
        f"one training per point (seed {TRAIN_SEED}): the set network {net} taught by the offline plan "
        f"({teacher_settings(ctx, 1)}), then {ctx.train_steps:,} steps of PPO with the bottleneck reward, the stage "
        "kept by its validation (docs/fleets.md#a-teacher-for-the-set-network); the separation shield at "
        "evaluation (docs/fleets.md#separation-shield)"
    )
    result.settings["transfer"] = (
        f"one policy taught on every point at once ({teacher_settings(ctx, len(all_points()))} per point), "
        f"fine-tuned at {point_label(TRANSFER_POINT)} ({BASE}), flown at every point without retraining"
    )
    result.settings["kept"] = {point_label(p): taught[p]["kept"] for p in all_points()} | {
        "one policy": taught["one policy"]["kept"]
    }
    return result
