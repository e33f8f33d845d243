"""The offline reference table of docs/results/offline.md ("Offline reference (issue 7)").

Run ``python benchmarks/offline_reference.py [--episodes 100] [--layouts 20] [--out FILE]``: for dist-i,
dist-ii, multi-batch and the random layouts of episode seeds 0..L-1 of ``random.yaml`` (each turned into a
fixed scenario with :func:`laenet.offline.fixed_layout`), it evaluates rp, gh, hover and the offline plan on
the same episodes, computes the per-episode lower bound, checks that the bound is below every method in
every episode, and prints a markdown table (mean latency in s with the 95 % CI half width, gaps in %, the
planner's wall time).  A JSON copy of the numbers goes to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import platform
from pathlib import Path
from typing import Any

import numpy as np
import torch

from laenet.env.evaluation import evaluate_policy
from laenet.model.scenario import Scenario, load_scenario
from laenet.offline import OfflinePolicy, fixed_layout, gap_to_bound, gap_to_offline, latency_bound
from laenet.rl.methods import make_policy

METHODS = ("rp", "gh", "hover", "offline")


def reference_row(scenario: Scenario, episodes: int, seed: int) -> dict[str, Any]:
    plan = OfflinePolicy.plan(scenario)
    bound = latency_bound(scenario, episodes, seed)
    row: dict[str, Any] = {
        "scenario": scenario.name,
        "runtime_s": plan.runtime_s,
        "planned_latency_s": plan.planned_latency_s,
        "start": ", ".join(b.start_name for b in plan.batches),
        "bound_s": float(bound.mean()),
    }
    for spec in METHODS:
        result = evaluate_policy(
            scenario, plan if spec == "offline" else make_policy(spec, scenario), episodes=episodes, seed=seed
        )
        violations = int(np.sum(result.latency_s < bound))
        if violations:
            raise AssertionError(f"{scenario.name}: the bound is above {spec}'s latency in {violations} episodes")
        row[spec] = {
            "latency_s": result.latency_mean_s,
            "ci95_s": result.latency_ci95_s,
            "unfinished": int(result.unfinished.sum()),
        }
    return row


def markdown(rows: list[dict[str, Any]]) -> str:
    head = (
        "| scenario | RP | ARPO-GH | hover | offline | bound | GH gap to offline | hover gap to offline "
        "| offline gap to bound | planner (s) | winning start |"
    )
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        offline = r["offline"]["latency_s"]
        cells = [r["scenario"]]
        cells += [f"{r[m]['latency_s']:.2f} ± {r[m]['ci95_s']:.2f}" for m in METHODS]
        cells.append(f"{r['bound_s']:.2f}")
        cells += [f"{100 * gap_to_offline(r[m]['latency_s'], offline):+.1f} %" for m in ("gh", "hover")]
        cells.append(f"{100 * gap_to_bound(offline, r['bound_s']):+.1f} %")
        cells += [f"{r['runtime_s']:.1f}", r["start"]]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--layouts", type=int, default=20)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    random = load_scenario("random")
    scenarios = [load_scenario(n) for n in ("dist-i", "dist-ii", "multi-batch")]
    scenarios += [fixed_layout(random, k) for k in range(args.layouts)]
    rows = []
    for scenario in scenarios:
        rows.append(reference_row(scenario, args.episodes, args.seed))
        print(markdown(rows[-1:]).splitlines()[-1], flush=True)
    print()
    print(markdown(rows))
    if args.out is not None:
        args.out.write_text(
            json.dumps(
                {
                    "episodes": args.episodes,
                    "seed": args.seed,
                    "machine": platform.processor() or platform.machine(),
                    "torch": torch.__version__,
                    "rows": rows,
                },
                indent=2,
            )
        )


if __name__ == "__main__":
    main()
