"""``laenet sweep``: methods over a grid of scenario and reward settings (docs/beyond-the-paper.md "Sweeps")."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from laenet.commands.common import (
    add_population_argument,
    add_scenario_argument,
    check_memory,
    emit_json,
    episodes_int,
    positive_int,
    steps_int,
    workers_int,
)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sweep",
        help="methods over a grid of scenario settings: results.csv, figures, report.md",
        description="Evaluate methods on every point of the product of the --set grids (a dotted path into the "
        "scenario, e.g. objective.zeta, users[*].bandwidth_hz, users[2].position, channel.preset, or "
        "a built-in reward parameter reward.q, reward.mu, reward.gamma_d). Every point x method x "
        "seed is a cached run in DIR/cache: an interrupted sweep resumes, a repeated one is read back.",
    )
    add_scenario_argument(p)
    p.add_argument(
        "--set",
        dest="sets",
        action="append",
        default=[],
        metavar="PATH=V1,V2,...",
        help="a swept field and its values (repeatable; the grid is the product)",
    )
    p.add_argument(
        "--methods",
        required=True,
        help="comma-separated: gh, hover, rp, offline, ppo, llara, or training run directories",
    )
    p.add_argument(
        "--episodes", type=episodes_int, default=100, help=f"evaluation episodes per run ({episodes_int}, default 100)"
    )
    p.add_argument(
        "--seeds", type=positive_int, default=1, help=f"training seeds of ppo/llara ({positive_int}, default 1)"
    )
    p.add_argument(
        "--resources",
        default=None,
        metavar="start,path",
        help="resource modes to sweep (objective.resources): start, path or start,path",
    )
    p.add_argument(
        "--train-steps",
        type=steps_int,
        default=20_000,
        help=f"PPO environment steps per training of ppo/llara ({steps_int}, default 20000)",
    )
    p.add_argument(
        "--offline-iterations",
        type=positive_int,
        default=150,
        help=f"Adam steps of the offline planner ({positive_int}, default 150)",
    )
    p.add_argument("--out", required=True, type=Path, help="output folder (its cache/ is reused)")
    p.add_argument("--workers", type=workers_int, default=1, help=f"local worker processes ({workers_int}, default 1)")
    p.add_argument("--ray-address", default=None, help="run on a Ray cluster (e.g. 'auto')")
    add_population_argument(
        p,
        "on (default) trains the ppo/llara runs of one scenario and training setting at once, their seeds and "
        "rewards as one population (docs/llara.md#a-population-trained-at-once; the same results); off one at a time",
    )
    p.add_argument("--json", dest="as_json", action="store_true", help="print one JSON object at the end")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> None:
    from laenet.commands.common import scenario_with_overrides
    from laenet.experiments.sweep import build_spec, run_sweep

    scenario = scenario_with_overrides(args.scenario)
    check_memory(args.episodes, "--episodes", scenario)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    resources = [r.strip() for r in args.resources.split(",")] if args.resources else None
    spec = build_spec(
        scenario,
        args.sets,
        methods,
        resources,
        args.episodes,
        args.seeds,
        args.train_steps,
        args.offline_iterations,
        command="laenet " + shlex.join(sys.argv[1:]) if sys.argv[1:] else "",
    )
    summary = run_sweep(
        spec, args.out, workers=args.workers, ray_address=args.ray_address, population=args.population == "on"
    )
    if args.as_json:
        emit_json(summary)
    else:
        sys.stdout.write(
            f"sweep: {summary['rows']} rows in {summary['csv']} ({summary['executed']} runs executed, "
            f"{summary['cached']} cached); report {summary['report_md']}\n"
        )
