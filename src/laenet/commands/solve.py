"""``laenet solve``: ARPO (or the exact solver) at the UAV start pose."""

from __future__ import annotations

import argparse
from typing import Any

from laenet.commands.common import (
    add_override_arguments,
    add_scenario_argument,
    emit_json,
    episode_seed,
    scenario_with_overrides,
    start_problem,
)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "solve",
        help="ARPO: resolutions and powers at the start pose (no fading)",
        description="Algorithm 1 (ARPO) at the UAV start pose, no fading.",
    )
    add_scenario_argument(p)
    add_override_arguments(p)
    p.add_argument("--exact", action="store_true", help="enumerate resolution vectors (certifies ARPO)")
    p.add_argument(
        "--seed",
        type=episode_seed,
        default=0,
        help=f"seed of the user layout for 'layout: random' ({episode_seed}, default 0)",
    )
    p.add_argument("--json", dest="as_json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def inputs_json(users: Any, scenario: Any) -> dict[str, Any]:
    """The inputs ARPO solved for: the pose (a fleet: every UAV's), zeta and every user's fields (the drawn ones
    for a random layout)."""
    fleet = {} if scenario.num_uavs == 1 else {"uav_starts": [list(uav.start) for uav in scenario.fleet]}
    return {
        "uav_start": list(scenario.uav.start),
        **fleet,
        "zeta": scenario.objective.zeta,
        "users": [{"user": n, **u.model_dump(mode="json")} for n, u in enumerate(users)],
    }


def allocation_json(alloc: Any) -> dict[str, Any]:
    return {
        "tau_s": alloc.tau_s,
        "objective": alloc.objective,
        "sum_power_w": alloc.sum_power_w,
        "zeta": alloc.zeta,
        "users": [
            {"user": n, "resolution": int(side), "power_w": float(p), "latency_s": float(t)}
            for n, (side, p, t) in enumerate(zip(alloc.resolution_side, alloc.power_w, alloc.latency_s))
        ],
    }


def run(args: argparse.Namespace) -> None:
    sc = scenario_with_overrides(
        args.scenario, zeta=args.zeta, bandwidth_hz=args.bandwidth_hz, max_power_w=args.max_power_w
    )
    from rich.console import Console
    from rich.table import Table

    from laenet.optim.arpo import arpo, exact_solve

    user_sets = sc.fixed_user_sets or [sc.episode_users(args.seed)]
    solver = exact_solve if args.exact else arpo
    results = [solver(start_problem(sc, users, args.seed), sc.objective.zeta) for users in user_sets]
    if args.as_json:
        out = {
            "scenario": sc.name,
            "solver": "exact" if args.exact else "arpo",
            **allocation_json(results[0]),
            "inputs": inputs_json(user_sets[0], sc),
        }
        if len(results) > 1:
            out["batches"] = [{**allocation_json(r), "inputs": inputs_json(u, sc)} for r, u in zip(results, user_sets)]
        emit_json(out, scenario=sc, seed=args.seed if sc.layout == "random" else None)
        return
    console = Console()
    for b, alloc in enumerate(results):
        table = Table(
            title=f"{sc.name}: {'exact solver' if args.exact else 'ARPO'}"
            + (f", batch {b}" if len(results) > 1 else "")
        )
        for col in ("user", "resolution (px)", "power (W)", "latency (s)"):
            table.add_column(col, justify="right")
        for n, (side, p, t) in enumerate(zip(alloc.resolution_side, alloc.power_w, alloc.latency_s)):
            table.add_row(str(n), f"{int(side)}", f"{p:.5f}", f"{t:.4f}")
        console.print(table)
        console.print(
            f"tau* = {alloc.tau_s:.4f} s   sum P = {alloc.sum_power_w:.5f} W   "
            f"objective = {alloc.objective:.4f}   (zeta = {alloc.zeta:g})",
            soft_wrap=True,
        )
