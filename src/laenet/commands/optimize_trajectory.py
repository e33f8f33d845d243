"""``laenet optimize-trajectory``: the offline near-optimal plan, its evaluation and the latency lower bound."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from laenet.commands.common import (
    add_override_arguments,
    add_scenario_argument,
    check_memory,
    emit_json,
    episode_seed,
    episodes_int,
    positive_int,
    scenario_with_overrides,
)

BASELINES = ("rp", "gh", "hover")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "optimize-trajectory", help="offline near-optimal trajectory (ergodic rates) and a latency lower bound",
        description="Plan the whole trajectory in advance with ARPO's (r, P) (gradient descent on the ergodic "
                    "worst-user latency from several starts), evaluate the plan with the common evaluator, and "
                    "compute a per-episode lower bound that no trajectory can beat.")
    add_scenario_argument(p)
    add_override_arguments(p)
    p.add_argument("--fading", choices=("rayleigh", "rician", "none"), default=None,
                   help="fading model (overrides the file)")
    p.add_argument("--episodes", type=episodes_int, default=100,
                   help=f"evaluation episodes ({episodes_int}, default 100)")
    p.add_argument("--seed", type=episode_seed, default=0,
                   help=f"seed of the first evaluation episode ({episode_seed}, default 0)")
    p.add_argument("--layout-seed", type=episode_seed, default=None, metavar="K",
                   help="for 'layout: random': plan for the users of episode seed K, kept fixed in every episode "
                        f"({episode_seed})")
    p.add_argument("--iterations", type=positive_int, default=None,
                   help=f"Adam steps per start ({positive_int}, default 300)")
    p.add_argument("--compare", action="store_true",
                   help="also evaluate rp, gh, hover (and --policy-dir runs) on the same episodes")
    p.add_argument("--policy-dir", action="append", default=[], metavar="RUN_DIR",
                   help="a trained policy to add to --compare (repeatable)")
    p.add_argument("--plot", type=Path, default=None, metavar="FILE", help="draw the planned trajectory to FILE")
    p.add_argument("--json", dest="as_json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> None:
    scenario = scenario_with_overrides(args.scenario, zeta=args.zeta, bandwidth_hz=args.bandwidth_hz,
                                       max_power_w=args.max_power_w, fading=args.fading)
    check_memory(args.episodes, "--episodes", scenario)
    import numpy as np

    from laenet.errors import LaenetError
    from laenet.evaluate import confidence_half_width, evaluate_policy
    from laenet.offline import (
        OfflinePolicy,
        OptimiserSettings,
        fixed_layout,
        gap_to_bound,
        gap_to_offline,
        latency_bound,
    )
    from laenet.policies import make_policy

    if args.layout_seed is not None:
        if scenario.layout != "random":
            raise LaenetError(f"--layout-seed applies to 'layout: random' scenarios only; {scenario.name} has a "
                              "fixed layout")
        scenario = fixed_layout(scenario, args.layout_seed)
    if args.policy_dir and not args.compare:
        raise LaenetError("--policy-dir only adds a policy to --compare; give --compare as well")
    if args.plot is not None and not args.plot.resolve().parent.is_dir():
        raise LaenetError(f"--plot {args.plot}: the folder {args.plot.resolve().parent} does not exist")
    settings = OptimiserSettings() if args.iterations is None else OptimiserSettings(iterations=args.iterations)
    plan = OfflinePolicy.plan(scenario, settings)
    result = evaluate_policy(scenario, plan, episodes=args.episodes, seed=args.seed)
    bound = latency_bound(scenario, args.episodes, args.seed)
    out: dict[str, Any] = {
        "scenario": scenario.name, "policy": plan.name, "episodes": args.episodes, "seed": args.seed,
        "latency_s": result.latency_mean_s, "latency_ci95_s": result.latency_ci95_s,
        "bound_s": float(bound.mean()), "bound_ci95_s": confidence_half_width(bound),
        "planned_latency_s": plan.planned_latency_s, "runtime_s": plan.runtime_s,
        "unfinished": int(result.unfinished.sum()), "objective_mean": float(result.objective.mean()),
        "sum_power_w": float(result.sum_power_w.mean()),
        "batches": [{"planned_latency_s": b.planned_latency_s, "completion_slot": b.completion_slot,
                     "start": b.start_name} for b in plan.batches],
        "trajectory": plan.trajectory.tolist(),
    }
    evaluated = [(spec, evaluate_policy(scenario, make_policy(spec, scenario), episodes=args.episodes,
                                        seed=args.seed))
                 for spec in ((*BASELINES, *args.policy_dir) if args.compare else ())]
    rows = [{
        "policy": spec, "latency_mean_s": r.latency_mean_s, "latency_ci95_s": r.latency_ci95_s,
        "gap_to_offline": gap_to_offline(r.latency_mean_s, result.latency_mean_s),
        "gap_to_bound": gap_to_bound(r.latency_mean_s, out["bound_s"]),
        "unfinished": int(r.unfinished.sum()),
        "bound_violations": int(np.sum(r.latency_s < bound)),
    } for spec, r in [*evaluated, ("offline", result)]]
    if args.compare:
        out["compare"] = rows
    if args.plot is not None:
        _plot(scenario, plan, args.plot)
    if args.as_json:
        emit_json(out)
        return
    _print(out, rows)


def _print(out: dict[str, Any], rows: list[dict[str, Any]]) -> None:
    from rich.console import Console
    from rich.table import Table

    from laenet.offline import gap_to_offline

    console = Console()
    starts = ", ".join(b["start"] for b in out["batches"])
    console.print(f"[bold]{out['scenario']}[/bold]: offline plan in {out['runtime_s']:.1f} s (best start: {starts}); "
                  f"planned (ergodic) latency {out['planned_latency_s']:.3f} s")
    table = Table(title=f"{out['episodes']} episodes from seed {out['seed']}, common random numbers")
    for col in ("method", "latency (s)", "95 % CI (s)", "gap to offline", "gap to bound", "unfinished"):
        table.add_column(col, justify="right")
    for row in rows:
        table.add_row(row["policy"], f"{row['latency_mean_s']:.3f}", f"±{row['latency_ci95_s']:.3f}",
                      f"{100 * row['gap_to_offline']:+.1f} %", f"{100 * row['gap_to_bound']:+.1f} %",
                      str(row["unfinished"]))
    table.add_row("lower bound", f"{out['bound_s']:.3f}", f"±{out['bound_ci95_s']:.3f}",
                  f"{100 * gap_to_offline(out['bound_s'], out['latency_s']):+.1f} %", "+0.0 %", "")
    console.print(table)


def _plot(scenario: Any, plan: Any, path: Path) -> None:
    """Top view of the users and the planned path, and the planned altitude over the slots."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from laenet.errors import LaenetError

    trajectory = plan.trajectory
    fig, (top, side) = plt.subplots(1, 2, figsize=(10, 4.5), gridspec_kw={"width_ratios": [1.2, 1]})
    for b, users in enumerate(scenario.fixed_user_sets):
        xy = np.array([u.position[:2] for u in users])
        high = np.array([u.queries > 1 for u in users])
        label = f"batch {b} " if len(scenario.fixed_user_sets) > 1 else ""
        top.scatter(xy[high, 0], xy[high, 1], marker="*", s=110, edgecolor="k", lw=0.4, label=f"{label}high demand")
        top.scatter(xy[~high, 0], xy[~high, 1], marker="^", s=50, edgecolor="k", lw=0.4, label=f"{label}low demand")
    top.plot(trajectory[:, 0], trajectory[:, 1], "-", marker=".", color="#2ca02c", label="offline plan")
    top.scatter(*trajectory[0, :2], marker="o", s=50, color="k", zorder=5, label="start")
    top.set(xlim=scenario.area.x, ylim=scenario.area.y, xlabel="x (m)", ylabel="y (m)", aspect="equal",
            title=f"{scenario.name}: planned latency {plan.planned_latency_s:.2f} s")
    top.grid(alpha=0.3)
    top.legend(fontsize=7, loc="best")
    side.plot(np.arange(len(trajectory)) * scenario.slot_s, trajectory[:, 2], "-", marker=".", color="#2ca02c")
    side.set(xlabel="time (s)", ylabel="altitude (m)", ylim=scenario.uav.altitude, title="altitude")
    side.grid(alpha=0.3)
    fig.tight_layout()
    try:
        fig.savefig(path, dpi=150)
    except (OSError, ValueError) as exc:
        raise LaenetError(f"--plot {path}: cannot write the figure ({exc})") from None
    finally:
        plt.close(fig)
