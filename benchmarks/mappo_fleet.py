"""MAPPO against the fleet's geometric heuristic: train laenet's PPO (MAPPO for a fleet) with the default
budget on a fleet scenario, then evaluate it and ``gh`` on the same episodes; prints one JSON object.

Per seed: training CPU and wall seconds (with the training's own curve evaluations), and on
``--episodes`` evaluator episodes from seed 0 (the same episodes for both policies, so common random
numbers) the mean latency of each with its 95 % interval, the paired difference MAPPO - gh with its 95 %
t-interval, separation violations and unfinished users.

    python benchmarks/mappo_fleet.py [--scenario fleet-2] [--reward bottleneck] [--seeds 3] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import torch
from study_ppo import mean_ci

from laenet.env.evaluation import EvaluationResult, evaluate_policy
from laenet.model.rewards import load_reward
from laenet.model.scenario import load_scenario
from laenet.rl.config import PPOConfig
from laenet.rl.methods import make_policy
from laenet.rl.policy_io import load_policy
from laenet.rl.trainer import train


def described(result: EvaluationResult) -> dict[str, Any]:
    return {
        "latency_s": result.latency_mean_s,
        "ci95": result.latency_ci95_s,
        "separation_violations": int(result.separation_violations.sum()),
        "unfinished": int(result.unfinished.sum()),
        "per_uav": result.summary()["per_uav"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", default="fleet-2")
    parser.add_argument("--reward", default="bottleneck")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--steps", type=int, default=PPOConfig.total_steps, help="training budget (default: laenet's)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", help="keep the run directories here (default: a temporary folder)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    scenario = load_scenario(args.scenario)
    gh = evaluate_policy(scenario, make_policy("gh", scenario), args.episodes, 0)
    report: dict[str, Any] = {
        "scenario": scenario.name,
        "reward": args.reward,
        "episodes": args.episodes,
        "ppo": PPOConfig(total_steps=args.steps).to_dict(),
        "load_at_start": os.getloadavg(),
        "gh": described(gh),
        "mappo": [],
    }
    with tempfile.TemporaryDirectory() as scratch:
        root = Path(args.out or scratch)
        for seed in range(args.seeds):
            run_dir = root / f"{args.reward}-seed{seed}"
            c0, w0 = time.process_time(), time.perf_counter()
            train(
                scenario,
                load_reward(args.reward),
                PPOConfig(total_steps=args.steps, seed=seed),
                out_dir=run_dir,
                progress=False,
                overwrite=True,
            )
            cpu, wall = time.process_time() - c0, time.perf_counter() - w0
            mappo = evaluate_policy(scenario, load_policy(run_dir), args.episodes, 0)
            difference = mean_ci((mappo.latency_s - gh.latency_s).tolist())
            report["mappo"].append(
                {
                    "seed": seed,
                    "train_cpu_s": cpu,
                    "train_wall_s": wall,
                    **described(mappo),
                    "minus_gh_s": difference["mean"],
                    "minus_gh_ci95": difference["ci95"],
                }
            )
    report["load_at_end"] = os.getloadavg()
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
