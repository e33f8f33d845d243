"""Fig. 5: latency against training episodes for RP, ARPO-GH, ARPO-PPO and ARPO-LLaRA on distribution I.

PPO and LLaRA: the deterministic evaluation of the policy during training (``eval_latency_s`` of
:func:`laenet.rl.trainer.train`, on fixed curve episodes) against the training episodes played so far; mean over
seeds with a band of one standard deviation.  RP and GH learn nothing: flat lines at their evaluator latency.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from matplotlib.ticker import FuncFormatter

from laenet.experiments.common import (
    METHOD_COLORS,
    METHOD_LABELS,
    TOLERANCE_TEXT,
    Comparison,
    Context,
    ExperimentResult,
    figure,
    fmt,
    mean_ci,
    reduction_percent,
    save_figure,
    within,
    write_csv,
)
from laenet.experiments.executor import Run
from laenet.model.scenario import load_scenario

NAME = "convergence"
TITLE = "Convergence (Fig. 5)"
FINAL_WINDOW = 0.1  # the final latency of a curve: mean of its last 10 % of evaluations
EARLY = 0.2  # "faster convergence": the latency after the first 20 % of the training


def learning_curve(history: list[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray]:
    """``(training episodes so far, evaluation latency)`` at every evaluated iteration."""
    episodes = np.cumsum([row.get("episodes", 0.0) for row in history])
    points = [(e, row["eval_latency_s"]) for e, row in zip(episodes, history) if "eval_latency_s" in row]
    return np.array([p[0] for p in points]), np.array([p[1] for p in points])


def early_index(points: int) -> int:
    """The evaluation after the first ``EARLY`` share of the training (point 0 is the untrained policy)."""
    return min(points - 1, max(1, int(round(EARLY * (points - 1)))))


def final_latency(curve: np.ndarray) -> float:
    count = max(1, int(round(FINAL_WINDOW * len(curve))))
    return float(curve[-count:].mean())


def prefetch(ctx: Context) -> list[Run]:
    return list(ctx.training_runs(load_scenario("dist-i")).values())


def seed_comparison(quantity: str, per_seed: dict[str, np.ndarray], digits: int, setting: str) -> Comparison:
    """ "LLaRA below PPO" judged over training seeds: the trend agrees (or not) only when the 95 % CI of the
    difference of the means excludes zero; with one seed or overlapping seeds there is no verdict."""
    (llara, llara_ci), (ppo, ppo_ci) = (mean_ci(per_seed["llara"]), mean_ci(per_seed["ppo"]))
    half = float(np.hypot(llara_ci, ppo_ci))
    resolved = len(per_seed["llara"]) > 1 and len(per_seed["ppo"]) > 1 and abs(llara - ppo) > half
    ours = (
        f"LLaRA {llara:.{digits}f} ± {llara_ci:.{digits}f} s, PPO {ppo:.{digits}f} ± {ppo_ci:.{digits}f} s "
        f"(95 % CI over {len(per_seed['llara'])} seeds)"
    )
    return Comparison(
        quantity,
        "LLaRA below PPO",
        ours,
        setting,
        trend=bool(llara < ppo) if resolved else None,
        note="" if resolved else "not resolved: the 95 % CI of the difference includes 0",
    )


def run(ctx: Context) -> ExperimentResult:
    scenario = load_scenario("dist-i")
    trained = ctx.train_all(scenario)
    flat_runs = {m: ctx.eval_run(scenario, m, f"evaluate {METHOD_LABELS[m]} on dist-i") for m in ("rp", "gh")}
    flat = {m: mean_ci(r["latency_s"]) for m, r in zip(flat_runs, ctx.map(list(flat_runs.values())))}

    rows: list[dict[str, Any]] = []
    curves: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for method in ("ppo", "llara"):
        xs, ys = [], []
        for seed in range(ctx.seeds):
            history = trained[(method, seed)][1]["history"]
            x, y = learning_curve(history)
            xs.append(x)
            ys.append(y)
            rows.extend(
                {
                    "method": method,
                    "seed": seed,
                    "training_episodes": float(e),
                    "latency_s": float(v),
                    "latency_ci95_s": "",
                }
                for e, v in zip(x, y)
            )
        length = min(len(x) for x in xs)
        curves[method] = (np.mean([x[:length] for x in xs], axis=0), np.array([y[:length] for y in ys]))
    for method, (mean, ci) in flat.items():
        rows.append({"method": method, "seed": "", "training_episodes": "", "latency_s": mean, "latency_ci95_s": ci})

    fig, ax = figure("single", 2.5)
    x_max = max(float(c[0][-1]) for c in curves.values())
    for method in ("rp", "gh"):
        ax.axhline(flat[method][0], color=METHOD_COLORS[method], ls="--", label=METHOD_LABELS[method])
    for method in ("ppo", "llara"):
        x, seeds_y = curves[method]
        mean, std = seeds_y.mean(axis=0), seeds_y.std(axis=0)
        ax.plot(x, mean, color=METHOD_COLORS[method], label=METHOD_LABELS[method])
        if len(seeds_y) > 1:
            ax.fill_between(x, mean - std, mean + std, color=METHOD_COLORS[method], alpha=0.2, lw=0)
    ax.set_xlim(0, x_max)
    if x_max >= 10_000:
        ax.xaxis.set_major_formatter(FuncFormatter(lambda value, _: f"{value / 1000:g}k" if value else "0"))
    ax.set_xlabel("Training episodes")
    ax.set_ylabel("Latency (s)")
    ax.set_yscale("log")
    plain = FuncFormatter(lambda value, _: f"{value:g}")
    ax.yaxis.set_major_formatter(plain)
    ax.yaxis.set_minor_formatter(plain)
    ax.grid(alpha=0.3, which="both")
    ax.legend(ncol=2, loc="center right")
    out = ctx.out
    result = ExperimentResult(
        NAME,
        TITLE,
        figures=[save_figure(fig, out, f"{NAME}/fig5_convergence")],
        csvs=[write_csv(out, f"{NAME}/convergence.csv", rows)],
    )

    final = {m: float(np.mean([final_latency(y) for y in curves[m][1]])) for m in ("ppo", "llara")}
    latency = {"rp": flat["rp"][0], "gh": flat["gh"][0], **final}
    setting = (
        f"dist-i, {ctx.seeds} seed(s), {ctx.train_steps:,} PPO steps each; final = mean of the last "
        f"{int(FINAL_WINDOW * 100)} % of evaluations"
    )
    for baseline, paper in (("rp", 45.0), ("gh", 25.0), ("ppo", 13.7)):
        ours = reduction_percent(latency[baseline], latency["llara"])
        result.comparisons.append(
            Comparison(
                f"latency gain of ARPO-LLaRA over {METHOD_LABELS[baseline]}",
                f"≈ {paper:g} %",
                f"{ours:.1f} %",
                setting,
                trend=ours > 0,
                value=within(ours, paper),
                tolerance=TOLERANCE_TEXT,
            )
        )
    early = {m: curves[m][1][:, early_index(curves[m][1].shape[1])] for m in ("ppo", "llara")}
    wobble = {m: np.array([y[len(y) // 2 :].std() for y in curves[m][1]]) for m in ("ppo", "llara")}
    result.comparisons += [
        seed_comparison(f"faster convergence: latency after {int(EARLY * 100)} % of the training", early, 2, setting),
        seed_comparison("stability: std of the curve over the second half of the training", wobble, 3, setting),
    ]
    result.tables.append(
        {
            "title": "Final latency per method",
            "columns": ["method", "latency (s)", "source"],
            "rows": [
                [
                    METHOD_LABELS[m],
                    fmt(latency[m]),
                    f"evaluator, {ctx.budget.episodes} episodes (± {flat[m][1]:.2f} s 95 % CI)"
                    if m in flat
                    else f"end of the learning curves, {ctx.budget.curve_episodes} episodes per point",
                ]
                for m in ("rp", "gh", "ppo", "llara")
            ],
        }
    )
    result.settings = {
        "scenario": "dist-i",
        "seeds": ctx.seeds,
        "ppo_steps": ctx.train_steps,
        "curve_episodes": ctx.budget.curve_episodes,
        "eval_every_iterations": ctx.budget.eval_every,
        "llara_reward": ctx.llara_reward,
        "ppo_reward": "bottleneck",
    }
    result.notes.append(
        "Shaded band: ± one standard deviation over training seeds. The learning curves are "
        "deterministic (mean-action) evaluations on fixed episodes; RP and ARPO-GH are flat lines at "
        "their evaluator latency (log-scale y axis, RP is far above the others)."
    )
    return result
