"""``laenet reproduce``: every figure, CSV and the report of the paper's experiments (§VI-VII)."""

from __future__ import annotations

import argparse
import shlex
import sys

from laenet.commands.common import add_population_argument, emit_json, positive_int, workers_int
from laenet.experiments import EXPERIMENTS
from laenet.progress import Progress, is_terminal

FIGURE_EXPERIMENTS = {
    "fig4": "resolution",
    "fig5": "convergence",
    "fig6": "trajectories",
    "fig7": "trajectories",
    "fig8": "zeta",
    "fig9": "multi_round",
    "fig10": "power_bandwidth",
}


def experiment_name(value: str) -> str:
    """``--only``: an experiment's name, or a figure's (``fig8``, ``Fig. 8``) for the experiment drawing it."""
    key = value.lower().replace(" ", "").replace(".", "")
    if value in EXPERIMENTS:
        return value
    if key in FIGURE_EXPERIMENTS:
        return FIGURE_EXPERIMENTS[key]
    raise argparse.ArgumentTypeError(
        f"unknown experiment or figure '{value}' (choose from {', '.join(EXPERIMENTS)}, "
        f"{', '.join(FIGURE_EXPERIMENTS)})"
    )


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "reproduce",
        help="run the paper's experiments: figures, CSVs and a report",
        description="Run the paper's experiments (Figs. 4-10, §VI) and the fleet experiment beyond the paper "
        "(latency against the number of UAVs and of users; --only fleet) into --out: per experiment a "
        "CSV and a figure "
        "(PNG and PDF), plus report.md and a self-contained report.html putting the paper's numbers "
        "next to ours. Finished runs are cached in --out/cache, so an interrupted reproduction "
        "resumes where it stopped. Budgets: full (default), quick (--quick, minutes on a laptop), "
        "tiny (--budget tiny: seconds, for tests; the numbers mean nothing).",
    )
    p.add_argument("--out", required=True, help="output folder (created; reused runs are read from it)")
    size = p.add_mutually_exclusive_group()
    size.add_argument("--quick", action="store_true", help="the quick budget (same as --budget quick)")
    size.add_argument(
        "--budget",
        choices=("tiny", "quick", "full"),
        default=None,
        help="how much work: tiny (for tests: seconds, meaningless numbers), quick, full (default)",
    )
    p.add_argument(
        "--only",
        nargs="+",
        type=experiment_name,
        metavar="NAME",
        help=f"run only these experiments ({', '.join(EXPERIMENTS)}) or the ones of these figures "
        f"({', '.join(FIGURE_EXPERIMENTS)})",
    )
    p.add_argument(
        "--seeds", type=positive_int, default=None, help=f"training seeds ({positive_int}, default: 2 quick, 5 full)"
    )
    p.add_argument(
        "--workers",
        type=workers_int,
        default=None,
        help=f"local worker processes ({workers_int}, default: all cores; 1 runs everything in this process)",
    )
    p.add_argument(
        "--ray-address",
        default=None,
        help="run on a Ray cluster (e.g. 'auto' or ray://HOST:10001); needs pip install 'laenet[ray]'",
    )
    add_population_argument(
        p,
        "on (default) trains the seeds and rewards of one training configuration at once, as one population "
        "(docs/llara.md#a-population-trained-at-once; the same results); off one training at a time",
    )
    p.add_argument(
        "--llara-reward",
        default="risk_aware",
        help="ARPO-LLaRA's reward: risk_aware (eq. 44, default) or FILE.py:FUNC "
        "(e.g. DIR/best_reward.py:reward from design-reward; a model-written file needs --trust-model-code)",
    )
    p.add_argument(
        "--trust-model-code",
        action="store_true",
        help="run a model-written --llara-reward file in the worker processes, with your permissions and outside "
        "any sandbox (only for code you have read and trust)",
    )
    p.add_argument(
        "--resources",
        choices=("start", "path"),
        default="start",
        help="(r, P) of every experiment: start (default, the paper: ARPO at the start pose) or path "
        "(path-aware ARPO for the path flown, docs/beyond-the-paper.md#resource-modes; Fig. 4 and the ARPO "
        "timing are about ARPO itself and do not change)",
    )
    p.add_argument("--json", dest="as_json", action="store_true", help="print one JSON object at the end")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> None:
    from pathlib import Path

    from rich.console import Console

    from laenet.experiments import runner

    budget = args.budget or ("quick" if args.quick else "full")
    # a bar in a terminal, lines in a log; nothing but the JSON where a terminal asked for --json
    with Progress("reproduce", enabled=not (args.as_json and is_terminal())) as progress:
        result = runner.reproduce(
            Path(args.out),
            budget=budget,
            only=list(dict.fromkeys(args.only or [])) or None,
            seeds=args.seeds,
            workers=args.workers,
            ray_address=args.ray_address,
            population=args.population == "on",
            llara_reward=args.llara_reward,
            progress=progress,
            resources=args.resources,
            trust_model_code=args.trust_model_code,
            command="laenet " + shlex.join(sys.argv[1:]) if sys.argv[1:] else "",
        )
    summary = {
        "out": str(result.out),
        "budget": budget,
        "resources": args.resources,
        "seconds": result.seconds,
        "executed": result.executed,
        "cached": result.cached,
        "report_md": str(result.report_md),
        "report_html": str(result.report_html),
        "experiments": {
            r.name: {"status": r.status, "error": r.error, "seconds": r.seconds, "figures": r.figures, "csvs": r.csvs}
            for r in result.results
        },
    }
    console = Console(stderr=True)
    if args.as_json:
        emit_json(summary)
    else:
        for r in result.results:
            console.print(f"{r.name:<16} {r.status:<7} {r.seconds:6.0f} s  {r.error}")
        console.print(
            f"report: {result.report_md} and {result.report_html} ({result.seconds:.0f} s, "
            f"{result.executed} runs executed, {result.cached} from the cache)"
        )
    for r in result.failed:
        sys.stderr.write(f"laenet: {r.name} not reproduced: {r.error}\n")
    if result.failed:
        sys.exit(1)
