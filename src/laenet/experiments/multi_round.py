"""Fig. 9: the three batches of ``multi-batch.yaml`` served in turn, each from where the last one ended.

The environment chains the batches (ARPO is solved again at each batch's start position).  The trajectory
policy is ARPO-LLaRA trained on random 3-user layouts (``random.yaml`` with ``num_users: 3``), so it has
never seen these users; without PPO it is ARPO-GH.  ARPO-GH and the offline plan are evaluated alongside.
"""

from __future__ import annotations

from typing import Any, cast

import numpy as np
from mpl_toolkits.mplot3d.axes3d import Axes3D

from laenet.env.drawing import draw_layout, legend_below
from laenet.experiments.common import (
    METHOD_COLORS,
    METHOD_LABELS,
    Context,
    ExperimentResult,
    blank_figure,
    mean_ci,
    pm,
    random_three_users,
    save_figure,
    write_csv,
)
from laenet.experiments.executor import Run
from laenet.model.scenario import load_scenario

NAME = "multi_round"
TITLE = "Multi-round service of three batches (Fig. 9)"
BATCH_COLORS = ("#ff7f0e", "#e6c229", "#9467bd")  # orange, yellow, purple stars as in the paper


def prefetch(ctx: Context) -> list[Run]:
    return list(ctx.training_runs(random_three_users(), methods=("llara",), seeds=1).values())


def run(ctx: Context) -> ExperimentResult:
    scenario = load_scenario("multi-batch")
    notes: list[str] = []
    runs = {"gh": ctx.eval_run(scenario, "gh", "evaluate ARPO-GH on multi-batch")}
    trained = ctx.train_all(random_three_users(), methods=("llara",), seeds=1)[("llara", 0)]
    runs["llara"] = ctx.eval_run(
        scenario, "trained", "evaluate ARPO-LLaRA (random 3-user) on multi-batch", trained=trained
    )
    ctx.policy_dir(*trained)
    shown = "llara"
    notes.append(
        f"ARPO-LLaRA was trained on random 3-user layouts (seed 0, {ctx.train_steps:,} steps); "
        f"on its own training distribution it reaches "
        f"{np.mean(trained[1]['evaluation']['latency_s']):.2f} s."
    )
    runs["offline"] = ctx.eval_run(scenario, "offline", "plan and evaluate Offline on multi-batch")
    evaluations = dict(zip(runs, ctx.map(list(runs.values()))))

    rows: list[dict[str, Any]] = []
    for method, ev in evaluations.items():
        latency, batch = np.asarray(ev["latency_s"]), np.asarray(ev["batch_index"])
        for b in range(len(scenario.fixed_user_sets)):
            mean, ci = mean_ci(latency[batch == b])
            rows.append({"method": method, "batch": b + 1, "latency_mean_s": mean, "latency_ci95_s": ci})

    trajectory = np.asarray(evaluations[shown]["trajectory"])
    fig = blank_figure("double", 3.0)
    ax_top = fig.add_axes((0.07, 0.3, 0.36, 0.62))
    for b, users in enumerate(scenario.fixed_user_sets):
        draw_layout(
            ax_top, users, scenario.area, scenario.uav.start, marker_color=BATCH_COLORS[b], label=f"batch {b + 1}"
        )
    ax_top.plot(
        trajectory[:, 0],
        trajectory[:, 1],
        color=METHOD_COLORS[shown],
        marker=".",
        ms=2.5,
        lw=1.0,
        label=METHOD_LABELS[shown],
    )
    ax_top.scatter(
        [trajectory[-1, 0]],
        [trajectory[-1, 1]],
        color="#d62728",
        edgecolor="k",
        lw=0.4,
        s=40,
        zorder=6,
        label="final position",
    )
    legend_below(ax_top)
    ax_top.set_title("(a) Top view of the UAV horizontal trajectory")

    ax_3d = cast(Axes3D, fig.add_axes((0.45, 0.06, 0.44, 0.88), projection="3d"))
    slots = np.arange(len(trajectory))
    ax_3d.plot(trajectory[:, 0], trajectory[:, 1], trajectory[:, 2], color="0.6", lw=0.8)
    points = ax_3d.scatter(trajectory[:, 0], trajectory[:, 1], trajectory[:, 2], c=slots, cmap="viridis", s=6)
    for b, users in enumerate(scenario.fixed_user_sets):
        xy = np.array([u.position for u in users])
        ax_3d.scatter(xy[:, 0], xy[:, 1], xy[:, 2], marker="*", s=50, color=BATCH_COLORS[b], edgecolor="k", lw=0.3)
    for index, color in ((0, "#2ca02c"), (-1, "#d62728")):
        ax_3d.scatter(*trajectory[index], color=color, edgecolor="k", lw=0.4, s=30)
    ax_3d.set_xlim(*scenario.area.x)
    ax_3d.set_ylim(*scenario.area.y)
    ax_3d.set_zlim(0, scenario.uav.altitude[1])
    ax_3d.set_xlabel("x (m)")
    ax_3d.set_ylabel("y (m)")
    ax_3d.set_zlabel("z (m)")
    ax_3d.set_title("(b) 3-D trajectory")
    ax_3d.set_box_aspect((1, 1, 0.6))
    ax_3d.tick_params(labelsize=6, pad=0)
    colorbar = fig.colorbar(points, cax=fig.add_axes((0.96, 0.25, 0.012, 0.5)))
    colorbar.set_label("Time slot", fontsize=7)
    colorbar.ax.tick_params(labelsize=6)
    result = ExperimentResult(
        NAME,
        TITLE,
        figures=[save_figure(fig, ctx.out, f"{NAME}/fig9_multi_round")],
        csvs=[write_csv(ctx.out, f"{NAME}/multi_round.csv", rows)],
        notes=notes,
    )
    result.tables.append(
        {
            "title": "Latency per batch (s, mean ± 95 % CI)",
            "columns": ["method", *[f"batch {b + 1}" for b in range(len(scenario.fixed_user_sets))]],
            "rows": [[METHOD_LABELS[m], *[pm(r) for r in rows if r["method"] == m]] for m in evaluations],
        }
    )
    result.settings = {
        "scenario": "multi-batch",
        "trajectory_shown": METHOD_LABELS[shown],
        "training_scenario": "random.yaml with num_users = 3",
        "training_resources": ctx.training_resources(random_three_users()).objective.resources,
        "episodes": ctx.budget.episodes,
    }
    if ctx.resources == "path" and "llara" in evaluations:
        result.notes.append(
            "Resources: path-aware on multi-batch for every method, but ARPO-LLaRA trained with ARPO "
            "at the start pose: its random training layouts would need a path-aware ARPO solve for "
            "every new episode (laenet train refuses path resources on random layouts)."
        )
    result.notes.append(
        "The paper states no numbers for this figure; it shows that the UAV serves the batches in "
        "turn and moves on from where each batch ended."
    )
    return result
