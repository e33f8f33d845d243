"""``laenet evaluate``: one policy on the common evaluation episodes (docs/mdp.md#policies-and-the-evaluator)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from laenet.commands.common import (
    add_resources_argument,
    add_scenario_argument,
    check_memory,
    emit_json,
    episode_seed,
    episodes_int,
    scenario_with_overrides,
    with_resources,
)
from laenet.errors import LaenetError

if TYPE_CHECKING:
    from laenet.env.evaluation import EvaluationResult
    from laenet.model.scenario import Scenario

PROGRESS_FROM_EPISODES = 500


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate",
        help="evaluate a policy on common random episodes",
        description="Mean and 95 % CI of the episode latency max_n T_total_n, the objective, the "
        "sum of powers and the unfinished users, on episodes with seeds seed..seed+N-1.",
    )
    add_scenario_argument(p)
    p.add_argument("--policy", required=True, help="rp, rp-arpo, gh, hover, offline, or a training run directory")
    p.add_argument(
        "--episodes", type=episodes_int, default=200, help=f"number of episodes ({episodes_int}, default 200)"
    )
    p.add_argument("--seed", type=episode_seed, default=0, help=f"seed of episode 0 ({episode_seed}, default 0)")
    p.add_argument("--fading", choices=("rayleigh", "rician", "none"), default=None, help="override the fading")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="torch device of the environment")
    add_resources_argument(p)
    p.add_argument(
        "--plot",
        type=Path,
        default=None,
        metavar="FILE.png",
        help="draw the horizontal trajectory of episode 0 over the user layout",
    )
    p.add_argument("--json", dest="as_json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> None:
    scenario = with_resources(scenario_with_overrides(args.scenario, fading=args.fading), args.resources)
    check_memory(args.episodes, "--episodes", scenario)
    from laenet.env.evaluation import evaluate_policy
    from laenet.rl.methods import make_policy

    if args.device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise LaenetError("--device cuda: no CUDA device is available to torch")
    if args.plot is not None and not args.plot.resolve().parent.is_dir():
        raise LaenetError(f"--plot {args.plot}: the folder {args.plot.resolve().parent} does not exist")
    policy = make_policy(args.policy, scenario)
    warn_if_trained_elsewhere(Path(args.policy), scenario)
    result = evaluate_policy(
        scenario,
        policy,
        episodes=args.episodes,
        seed=args.seed,
        device=args.device,
        progress=not args.as_json and args.episodes >= PROGRESS_FROM_EPISODES,
    )
    summary = {**result.summary(), "resources": scenario.objective.resources}
    candidates = getattr(policy, "resource_candidates", None)  # set for learned policies with path resources
    if candidates:
        summary["resource_candidates"] = candidates
    if args.plot is not None:
        plot_episode(scenario, result, args.plot, args.seed)
    if args.as_json:
        emit_json({**summary, **details_json(result)}, scenario=scenario, seed=args.seed)
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"{scenario.name}: policy {summary['policy']}, {result.episodes} episodes, seed {args.seed}")
    for col in ("latency (s)", "95 % CI (s)", "objective", "sum of powers (W)", "unfinished users"):
        table.add_column(col, justify="right")
    table.add_row(
        f"{summary['latency_mean_s']:.3f}",
        f"± {summary['latency_ci95_s']:.3f}",
        f"{summary['objective_mean']:.3f}",
        f"{summary['sum_power_w']:.4f}",
        str(summary["unfinished"]),
    )
    Console().print(table)


PERCENTILES = (5, 25, 50, 75, 95)


def details_json(result: Any) -> dict[str, Any]:
    """What ``--json`` adds to the evaluator's summary: spread, percentiles, per-user means and every episode.
    The trajectory of the summary is the one of the first episode (seed ``seed``), batches concatenated."""
    import numpy as np

    latency = result.latency_s
    episodes = np.repeat(np.arange(result.episodes), len(latency) // result.episodes)
    return {
        "latency_std_s": float(latency.std(ddof=1)) if len(latency) > 1 else 0.0,
        "latency_percentiles_s": {f"p{q}": float(np.percentile(latency, q)) for q in PERCENTILES},
        "per_user": [
            {
                "user": n,
                "uplink_mean_s": float(result.uplink_s[:, n].mean()),
                "total_mean_s": float(result.total_s[:, n].mean()),
            }
            for n in range(result.total_s.shape[1])
        ],
        "trajectory_episode": 0,
        "trajectory_episode_seed": result.seed,
        "per_episode": [
            {
                "episode": int(e),
                "episode_seed": result.seed + int(e),
                "batch": int(b),
                "latency_s": float(t),
                "objective": float(o),
                "sum_power_w": float(p),
                "unfinished": int(u),
            }
            for e, b, t, o, p, u in zip(
                episodes, result.batch_index, latency, result.objective, result.sum_power_w, result.unfinished
            )
        ],
    }


# What a set-network policy reads off the scenario it flies (users, UAVs, geometry, channel relative to its
# reference gain, slots): differences in these need no warning (docs/fleets.md#set-network)
SET_NET_HANDLES = frozenset(
    {
        "name",
        "area",
        "uav",
        "uavs",
        "min_separation_m",
        "separation_penalty",
        "association",
        "slot_s",
        "horizon_slots",
        "channel",
        "users",
        "batches",
        "layout",
        "num_users",
        "high_demand_fraction",
        "user_defaults",
    }
)


def warn_if_trained_elsewhere(run_dir: Path, scenario: Any) -> None:
    """One warning line on stderr when a run directory's policy was trained on another scenario (for a
    set-network policy: one that differs in what the policy does not adapt to, :data:`SET_NET_HANDLES`)."""
    config = run_dir / "config.json"
    if not run_dir.is_dir() or not config.is_file():
        return
    try:
        saved = json.loads(config.read_text())
        trained = saved["scenario"]
        handled = SET_NET_HANDLES if saved.get("ppo", {}).get("policy_net") == "set" else frozenset({"name"})
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return
    current = scenario.model_dump(mode="json")
    differ = [key for key in current if key not in handled and trained.get(key) != current[key]]
    if differ:
        sys.stderr.write(
            f"laenet: warning: the policy in {run_dir} was trained on scenario "
            f"'{trained.get('name')}', which differs from '{scenario.name}' in: {', '.join(differ)}\n"
        )


def plot_episode(scenario: Scenario, result: EvaluationResult, path: Path, seed: int) -> None:
    """Top view of episode 0: the UAV path over the users (stars: high demand, triangles: low demand)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from laenet.env.drawing import draw_layout, draw_path, legend_below

    fig, ax = plt.subplots(figsize=(4.5, 5.0))
    user_sets = scenario.fixed_user_sets or [scenario.episode_users(seed)]
    for users in user_sets:
        draw_layout(ax, users, scenario.area, scenario.uav.start)
    paths = [result.trajectory] if result.trajectory.ndim == 2 else list(result.trajectory.swapaxes(0, 1))
    for k, uav_path in enumerate(paths):  # one path per UAV of a fleet
        label = f"{result.policy} (episode 0)" + (f", UAV {k}" if len(paths) > 1 else "")
        draw_path(ax, uav_path, label=label, color="k" if len(paths) == 1 else f"C{k}")
        ax.scatter(
            [uav_path[-1, 0]],
            [uav_path[-1, 1]],
            marker="s",
            s=30,
            color="#9467bd",
            zorder=6,
            label="end" if k == 0 else None,
        )
    legend_below(ax)
    ax.set_title(
        f"{scenario.name}: {result.policy}, mean latency {result.latency_mean_s:.2f} ± "
        f"{result.latency_ci95_s:.2f} s over {result.episodes} episodes\n(path of episode 0: "
        f"{result.latency_s[0]:.2f} s)",
        fontsize=8,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)
