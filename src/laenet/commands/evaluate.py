"""``laenet evaluate``: one policy on the common evaluation episodes (SPEC §10-11)."""

from __future__ import annotations

import argparse
from pathlib import Path

from laenet.commands.common import (
    add_scenario_argument,
    check_memory,
    emit_json,
    episode_seed,
    episodes_int,
    scenario_with_overrides,
)
from laenet.errors import LaenetError

PROGRESS_FROM_EPISODES = 500


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="evaluate a policy on common random episodes",
                       description="Mean and 95 %% CI of the episode latency max_n T_total_n, the objective, the "
                                   "sum of powers and the unfinished users, on episodes with seeds seed..seed+N-1.")
    add_scenario_argument(p)
    p.add_argument("--policy", required=True, help="rp, gh, hover, offline, or a training run directory")
    p.add_argument("--episodes", type=episodes_int, default=200,
                   help=f"number of episodes ({episodes_int}, default 200)")
    p.add_argument("--seed", type=episode_seed, default=0, help=f"seed of episode 0 ({episode_seed}, default 0)")
    p.add_argument("--fading", choices=("rayleigh", "rician", "none"), default=None, help="override the fading")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="torch device of the environment")
    p.add_argument("--plot", type=Path, default=None, metavar="FILE.png",
                   help="draw the horizontal trajectory of episode 0 over the user layout")
    p.add_argument("--json", dest="as_json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> None:
    scenario = scenario_with_overrides(args.scenario, fading=args.fading)
    check_memory(args.episodes, "--episodes", scenario)
    from laenet.evaluate import evaluate_policy
    from laenet.policies import make_policy

    if args.device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise LaenetError("--device cuda: no CUDA device is available to torch")
    if args.plot is not None and not args.plot.resolve().parent.is_dir():
        raise LaenetError(f"--plot {args.plot}: the folder {args.plot.resolve().parent} does not exist")
    policy = make_policy(args.policy, scenario)
    result = evaluate_policy(scenario, policy, episodes=args.episodes, seed=args.seed, device=args.device,
                             progress=not args.as_json and args.episodes >= PROGRESS_FROM_EPISODES)
    summary = result.summary()
    if args.plot is not None:
        plot_episode(scenario, result, args.plot, args.seed)
    if args.as_json:
        emit_json(summary)
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"{scenario.name}: policy {summary['policy']}, {result.episodes} episodes, seed {args.seed}")
    for col in ("latency (s)", "95 % CI (s)", "objective", "sum of powers (W)", "unfinished users"):
        table.add_column(col, justify="right")
    table.add_row(f"{summary['latency_mean_s']:.3f}", f"± {summary['latency_ci95_s']:.3f}",
                  f"{summary['objective_mean']:.3f}", f"{summary['sum_power_w']:.4f}", str(summary["unfinished"]))
    Console().print(table)


def plot_episode(scenario: object, result: object, path: Path, seed: int) -> None:
    """Top view of episode 0: the UAV path over the users (stars: high demand, triangles: low demand)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from laenet.experiments.drawing import draw_layout, draw_path

    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    user_sets = scenario.fixed_user_sets or [scenario.episode_users(seed)]
    for users in user_sets:
        draw_layout(ax, users, scenario.area, scenario.uav.start)
    draw_path(ax, result.trajectory, label=f"{result.policy} (episode 0)", color="k")
    ax.scatter([result.trajectory[-1, 0]], [result.trajectory[-1, 1]], marker="s", s=30, color="#9467bd",
               zorder=6, label="end")
    handles, labels = ax.get_legend_handles_labels()
    unique = dict(zip(labels, handles))
    ax.legend(unique.values(), unique.keys(), fontsize=7, loc="best")
    ax.set_title(f"{scenario.name}: {result.policy}, latency {result.latency_s[0]:.2f} s", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)
