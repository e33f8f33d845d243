"""``laenet optimize-trajectory``: the offline near-optimal plan, its evaluation and the latency lower bound."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from laenet.commands.common import (
    add_override_arguments,
    add_resources_argument,
    add_scenario_argument,
    check_memory,
    emit_json,
    episode_seed,
    episodes_int,
    positive_int,
    scenario_with_overrides,
    with_resources,
)
from laenet.progress import Progress

BASELINES = ("rp", "gh", "hover")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "optimize-trajectory",
        help="offline near-optimal trajectory (ergodic rates) and a latency lower bound",
        description="Plan the whole trajectory in advance with ARPO's (r, P) (gradient descent on the ergodic "
        "worst-user latency from several starts), evaluate the plan with the common evaluator, and "
        "compute a per-episode lower bound that no trajectory can beat.",
    )
    add_scenario_argument(p)
    add_override_arguments(p)
    p.add_argument(
        "--fading", choices=("rayleigh", "rician", "none"), default=None, help="fading model (overrides the file)"
    )
    add_resources_argument(p)
    p.add_argument(
        "--episodes", type=episodes_int, default=100, help=f"evaluation episodes ({episodes_int}, default 100)"
    )
    p.add_argument(
        "--seed", type=episode_seed, default=0, help=f"seed of the first evaluation episode ({episode_seed}, default 0)"
    )
    p.add_argument(
        "--layout-seed",
        type=episode_seed,
        default=None,
        metavar="K",
        help="for 'layout: random': plan for the users of episode seed K, kept fixed in every episode "
        f"({episode_seed})",
    )
    p.add_argument(
        "--iterations", type=positive_int, default=None, help=f"Adam steps per start ({positive_int}, default 300)"
    )
    p.add_argument(
        "--compare",
        action="store_true",
        help="also evaluate rp, gh, hover (and --policy-dir runs) on the same episodes",
    )
    p.add_argument(
        "--policy-dir",
        action="append",
        default=[],
        metavar="RUN_DIR",
        help="a trained policy to add to --compare (repeatable)",
    )
    p.add_argument("--plot", type=Path, default=None, metavar="FILE", help="draw the planned trajectory to FILE")
    p.add_argument("--json", dest="as_json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> None:
    scenario = scenario_with_overrides(
        args.scenario, zeta=args.zeta, bandwidth_hz=args.bandwidth_hz, max_power_w=args.max_power_w, fading=args.fading
    )
    scenario = with_resources(scenario, args.resources)
    check_memory(args.episodes, "--episodes", scenario)
    import numpy as np

    from laenet.env.evaluation import confidence_half_width, evaluate_policy
    from laenet.errors import LaenetError
    from laenet.offline import (
        OfflinePolicy,
        OptimiserSettings,
        fixed_layout,
        gap_to_bound,
        gap_to_offline,
        latency_bound,
        objective_bound,
    )
    from laenet.rl.methods import make_policy

    if args.layout_seed is not None:
        if scenario.layout != "random":
            raise LaenetError(
                f"--layout-seed applies to 'layout: random' scenarios only; {scenario.name} has a fixed layout"
            )
        scenario = fixed_layout(scenario, args.layout_seed)
    if args.policy_dir and not args.compare:
        raise LaenetError("--policy-dir only adds a policy to --compare; give --compare as well")
    if args.plot is not None and not args.plot.resolve().parent.is_dir():
        raise LaenetError(f"--plot {args.plot}: the folder {args.plot.resolve().parent} does not exist")
    settings = OptimiserSettings() if args.iterations is None else OptimiserSettings(iterations=args.iterations)
    compared = (*BASELINES, *args.policy_dir) if args.compare else ()
    with Progress("optimize-trajectory") as progress:
        progress.begin("steps", 3 + len(compared))
        plan = OfflinePolicy.plan(scenario, settings)
        progress.advance(text=f"planned in {plan.runtime_s:.1f} s, planned latency {plan.planned_latency_s:.3f} s")
        result = evaluate_policy(scenario, plan, episodes=args.episodes, seed=args.seed)
        progress.advance(text=f"evaluated the plan on {args.episodes} episodes: {result.latency_mean_s:.3f} s")
        bound = latency_bound(scenario, args.episodes, args.seed)
        objective_lb = objective_bound(scenario, args.episodes, args.seed)
        progress.advance(text=f"lower bound {bound.mean():.3f} s")
        out: dict[str, Any] = {
            "scenario": scenario.name,
            "policy": plan.name,
            "episodes": args.episodes,
            "seed": args.seed,
            "latency_s": result.latency_mean_s,
            "latency_ci95_s": result.latency_ci95_s,
            "bound_s": float(bound.mean()),
            "bound_ci95_s": confidence_half_width(bound),
            "planned_latency_s": plan.planned_latency_s,
            "runtime_s": plan.runtime_s,
            "unfinished": int(result.unfinished.sum()),
            "objective_mean": float(result.objective.mean()),
            "objective": float(result.objective.mean()),
            "objective_ci95": confidence_half_width(result.objective),
            "objective_bound": float(objective_lb.mean()),
            "objective_bound_ci95": confidence_half_width(objective_lb),
            "resources": scenario.objective.resources,
            "planned_objective": plan.planned_objective(scenario.objective.zeta),
            "alternation": plan.histories,
            "sum_power_w": float(result.sum_power_w.mean()),
            "batches": [
                {
                    "planned_latency_s": b.planned_latency_s,
                    "completion_slot": b.completion_slot,
                    "start": b.start_name,
                    "separation_violations": b.separation_violations,
                }
                for b in plan.batches
            ],
            "separation_violations": int(result.separation_violations.sum()),
            "trajectory": plan.trajectory.tolist(),
        }
        evaluated = []
        for spec in compared:
            evaluated.append(
                (spec, evaluate_policy(scenario, make_policy(spec, scenario), episodes=args.episodes, seed=args.seed))
            )
            progress.advance(text=f"evaluated {spec}: {evaluated[-1][1].latency_mean_s:.3f} s")
    rows = [
        {
            "policy": spec,
            "latency_mean_s": r.latency_mean_s,
            "latency_ci95_s": r.latency_ci95_s,
            "gap_to_offline": gap_to_offline(r.latency_mean_s, result.latency_mean_s),
            "gap_to_bound": gap_to_bound(r.latency_mean_s, out["bound_s"]),
            "unfinished": int(r.unfinished.sum()),
            "bound_violations": int(np.sum(r.latency_s < bound)),
            "objective_mean": float(r.objective.mean()),
            "objective_bound_violations": int(np.sum(r.objective < objective_lb)),
        }
        for spec, r in [*evaluated, ("offline", result)]
    ]
    if args.compare:
        out["compare"] = rows
    if args.plot is not None:
        _plot(scenario, plan, result, args.plot)
    if args.as_json:
        emit_json(out, scenario=scenario, seed=args.seed)
        return
    _print(out, rows)


def _print(out: dict[str, Any], rows: list[dict[str, Any]]) -> None:
    from rich.console import Console
    from rich.table import Table

    from laenet.offline import gap_to_offline

    console = Console()
    starts = ", ".join(b["start"] for b in out["batches"])
    console.print(
        f"[bold]{out['scenario']}[/bold]: offline plan in {out['runtime_s']:.1f} s (best start: {starts}); "
        f"planned (ergodic) latency {out['planned_latency_s']:.3f} s"
    )
    table = Table(title=f"{out['episodes']} episodes from seed {out['seed']}, common random numbers")
    for col in ("method", "latency (s)", "95 % CI (s)", "gap to offline", "gap to bound", "unfinished"):
        table.add_column(col, justify="right")
    for row in rows:
        table.add_row(
            row["policy"],
            f"{row['latency_mean_s']:.3f}",
            f"±{row['latency_ci95_s']:.3f}",
            f"{100 * row['gap_to_offline']:+.1f} %",
            f"{100 * row['gap_to_bound']:+.1f} %",
            str(row["unfinished"]),
        )
    table.add_row(
        "lower bound",
        f"{out['bound_s']:.3f}",
        f"±{out['bound_ci95_s']:.3f}",
        f"{100 * gap_to_offline(out['bound_s'], out['latency_s']):+.1f} %",
        "+0.0 %",
        "",
    )
    console.print(table)


def _plot(scenario: Any, plan: Any, result: Any, path: Path) -> None:
    """Top view of the users and the planned path (the colours of ``laenet evaluate --plot``), and the planned
    altitude over the slots."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from laenet.env.drawing import draw_layout, draw_path, legend_below
    from laenet.errors import LaenetError

    trajectory = plan.trajectory
    paths = [trajectory] if trajectory.ndim == 2 else list(trajectory.swapaxes(0, 1))  # one per UAV of a fleet
    fig, (top, side) = plt.subplots(1, 2, figsize=(10, 5.0), gridspec_kw={"width_ratios": [1.2, 1]})
    for users in scenario.fixed_user_sets:
        draw_layout(top, users, scenario.area, scenario.uav.start)
    for k, uav_path in enumerate(paths):
        color = "k" if len(paths) == 1 else f"C{k}"
        draw_path(top, uav_path, label="offline plan" + (f", UAV {k}" if len(paths) > 1 else ""), color=color)
        side.plot(np.arange(len(uav_path)) * scenario.slot_s, uav_path[:, 2], "-", marker=".", color=color)
    legend_below(top, ncol=4)
    top.set_title(
        f"{scenario.name}: mean latency {result.latency_mean_s:.2f} ± {result.latency_ci95_s:.2f} s over "
        f"{result.episodes} episodes\n(planned, ergodic: {plan.planned_latency_s:.2f} s)",
        fontsize=9,
    )
    low, high = min(u.altitude[0] for u in scenario.fleet), max(u.altitude[1] for u in scenario.fleet)
    pad = 0.05 * (high - low)
    side.set(xlabel="time (s)", ylabel="altitude (m)", title="planned altitude", ylim=(low - pad, high + pad))
    side.grid(alpha=0.3)
    fig.tight_layout()
    try:
        fig.savefig(path, dpi=150)
    except (OSError, ValueError) as exc:
        raise LaenetError(f"--plot {path}: cannot write the figure ({exc})") from None
    finally:
        plt.close(fig)
