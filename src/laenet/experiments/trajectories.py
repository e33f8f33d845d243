"""Figs. 6-7: UAV trajectories of the methods over the user layout, and the achieved latency with 95 % CIs,
for user distributions I and II.

Every method flies the evaluator's episodes (common random numbers).  The learned methods are trained per
distribution and seed; their latency pools the episodes of every seed, the trajectory shown is episode 0 of
seed 0.  The offline planner (when available) is the near-optimal reference, drawn dashed.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from laenet.env.drawing import draw_layout, draw_path, legend_below
from laenet.experiments.common import (
    EVAL_SEED,
    METHOD_COLORS,
    METHOD_LABELS,
    TOLERANCE_TEXT,
    Comparison,
    Context,
    ExperimentResult,
    figure,
    fmt,
    mean_ci,
    pm,
    reduction_percent,
    save_figure,
    within,
    write_csv,
)
from laenet.experiments.executor import Run
from laenet.experiments.tasks import bound_task, scenario_params
from laenet.model.scenario import Scenario, load_scenario

NAME = "trajectories"
TITLE = "Trajectories and latency, distributions I and II (Figs. 6-7)"
DISTRIBUTIONS = {"dist-i": ("I", "fig6_dist_i"), "dist-ii": ("II", "fig7_dist_ii")}
METHODS = ("rp", "gh", "ppo", "llara")
OFF_SCALE = 1.6  # the latency axis ends at 1.6 x the slowest method but RP; RP's bar is cut there


def evaluate_distribution(ctx: Context, scenario: Scenario) -> tuple[dict[str, list[dict[str, Any]]], float]:
    """Evaluations per method (one per seed for the learned ones) and the mean latency lower bound on the same
    episodes."""
    trained = ctx.train_all(scenario)
    runs = {m: ctx.eval_run(scenario, m, f"evaluate {METHOD_LABELS[m]} on {scenario.name}") for m in ("rp", "gh")}
    runs["offline"] = ctx.eval_run(scenario, "offline", f"plan and evaluate Offline on {scenario.name}")
    runs["bound"] = Run(
        bound_task,
        {"scenario": scenario_params(scenario), "episodes": ctx.budget.episodes, "seed": EVAL_SEED},
        f"latency lower bound on {scenario.name}",
    )
    evaluations = {m: [r] for m, r in zip(runs, ctx.map(list(runs.values())))}
    bound = evaluations.pop("bound")
    for method in ("ppo", "llara"):
        evaluations[method] = [trained[(method, s)][1]["evaluation"] for s in range(ctx.seeds)]
        for seed in range(ctx.seeds):
            ctx.policy_dir(*trained[(method, seed)])
    return evaluations, float(np.mean(bound[0]["bound_s"]))


def prefetch(ctx: Context) -> list[Run]:
    return [run for name in DISTRIBUTIONS for run in ctx.training_runs(load_scenario(name)).values()]


def run(ctx: Context) -> ExperimentResult:
    result = ExperimentResult(NAME, TITLE)
    rows: list[dict[str, Any]] = []
    for name, (roman, stem) in DISTRIBUTIONS.items():
        scenario = load_scenario(name)
        evaluations, bound = evaluate_distribution(ctx, scenario)
        stats = {m: mean_ci(np.concatenate([e["latency_s"] for e in evs])) for m, evs in evaluations.items()}
        for method, evs in evaluations.items():
            latencies = np.concatenate([e["latency_s"] for e in evs])
            rows.append(
                {
                    "distribution": name,
                    "method": method,
                    "samples": len(latencies),
                    "latency_mean_s": stats[method][0],
                    "latency_ci95_s": stats[method][1],
                    "unfinished": int(sum(np.sum(e["unfinished"]) for e in evs)),
                    "sum_power_w": float(np.mean(evs[0]["sum_power_w"])),
                }
            )

        fig, (ax_path, ax_bar) = figure("double", 3.0, ncols=2, gridspec_kw={"width_ratios": [1.1, 1.0]})
        draw_layout(ax_path, scenario.fixed_user_sets[0], scenario.area, scenario.uav.start)
        for method in (*METHODS, "offline"):
            if method in evaluations:
                draw_path(
                    ax_path,
                    np.asarray(evaluations[method][0]["trajectory"]),
                    METHOD_LABELS[method],
                    METHOD_COLORS[method],
                    dashed=method == "offline",
                )
        legend_below(ax_path)
        ax_path.set_title(f"(a) UAV horizontal trajectory, distribution {roman}")
        shown = [m for m in (*METHODS, "offline") if m in stats]
        positions = np.arange(len(shown))
        ax_bar.bar(
            positions,
            [stats[m][0] for m in shown],
            yerr=[stats[m][1] for m in shown],
            capsize=3,
            color=[METHOD_COLORS[m] for m in shown],
        )
        top = OFF_SCALE * max(stats[m][0] + stats[m][1] for m in shown if m != "rp")
        for x, m in zip(positions, shown):
            mean, ci = stats[m]
            clipped = mean + ci > top
            ax_bar.text(
                x,
                min(mean + ci, 0.93 * top),
                f"{mean:.2f}" + (" ↑\n(off scale)" if clipped else ""),
                ha="center",
                va="bottom" if not clipped else "top",
                fontsize=6,
            )
        ax_bar.set_ylim(0, min(top, 1.1 * max(stats[m][0] + stats[m][1] for m in shown)))
        if bound is not None:
            ax_bar.axhline(bound, color="k", ls=":", lw=0.9, label=f"lower bound {bound:.2f} s")
            ax_bar.legend(loc="upper right", fontsize=6)
        ax_bar.set_xticks(positions, [METHOD_LABELS[m] for m in shown], rotation=20)
        ax_bar.set_ylabel("Latency (s)")
        ax_bar.set_title(f"(b) Achieved latency (mean, 95 % CI), distribution {roman}")
        ax_bar.grid(axis="y", alpha=0.3)
        result.figures.append(save_figure(fig, ctx.out, f"{NAME}/{stem}"))

        latency = {m: s[0] for m, s in stats.items()}
        setting = (
            f"{name}, {ctx.budget.episodes} episodes per method and seed, {ctx.seeds} seed(s) × "
            f"{ctx.train_steps:,} PPO steps"
        )
        steps = (
            [("gh", "rp", 27.4), ("ppo", "gh", 10.8), ("llara", "ppo", 11.7)]
            if name == "dist-i"
            else [("llara", "ppo", 11.7)]
        )
        for method, baseline, paper in steps:
            ours = reduction_percent(latency[baseline], latency[method])
            result.comparisons.append(
                Comparison(
                    f"distribution {roman}: latency reduction of {METHOD_LABELS[method]} vs {METHOD_LABELS[baseline]}",
                    f"{paper:g} %",
                    f"{ours:.1f} %",
                    setting,
                    trend=ours > 0,
                    value=within(ours, paper),
                    tolerance=TOLERANCE_TEXT,
                )
            )
        if name == "dist-ii":
            result.comparisons.append(
                Comparison(
                    "distribution II: ARPO-GH below RP, ARPO-PPO below ARPO-GH",
                    "yes (no numbers given)",
                    f"GH {fmt(latency['gh'], 's')} vs RP {fmt(latency['rp'], 's')}; PPO {fmt(latency['ppo'], 's')}",
                    setting,
                    trend=latency["gh"] < latency["rp"] and latency["ppo"] < latency["gh"],
                )
            )
        if bound is not None:
            gap = {m: 100 * (latency[m] / latency["offline"] - 1) for m in ("gh", "ppo", "llara")}
            result.notes.append(
                f"{name}: the offline plan (near-optimal reference) reaches {fmt(latency['offline'], 's')}; ARPO-GH is "
                f"{gap['gh']:.1f} %, ARPO-PPO {gap['ppo']:.1f} % and ARPO-LLaRA {gap['llara']:.1f} % above it. No "
                f"trajectory beats the lower bound of {fmt(bound, 's')} (mean over the same episodes, "
                "laenet.offline.latency_bound)."
            )
            rows.append(
                {
                    "distribution": name,
                    "method": "bound",
                    "samples": ctx.budget.episodes,
                    "latency_mean_s": bound,
                    "latency_ci95_s": "",
                    "unfinished": "",
                    "sum_power_w": "",
                }
            )
    result.csvs.append(write_csv(ctx.out, f"{NAME}/latency.csv", rows))
    result.tables.append(
        {
            "title": "Latency per method (s, mean ± 95 % CI)",
            "columns": ["distribution", "method", "latency (s)", "unfinished uploads"],
            "rows": [
                [
                    r["distribution"],
                    METHOD_LABELS.get(r["method"], "lower bound"),
                    pm(r) if r["method"] != "bound" else f"{r['latency_mean_s']:.2f}",
                    str(r["unfinished"]),
                ]
                for r in rows
            ],
        }
    )
    result.settings = {
        "episodes": ctx.budget.episodes,
        "seeds": ctx.seeds,
        "ppo_steps": ctx.train_steps,
        "offline_iterations": ctx.budget.offline_iterations,
        "llara_reward": ctx.llara_reward,
    }
    return result
