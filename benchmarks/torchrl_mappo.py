"""An outside MAPPO against laenet's: TorchRL's multi-agent PPO (shared actor, centralised critic, its MAPPO
tutorial's shape: :func:`laenet.rl.torchrl_ppo.train_ppo`) and laenet's PPO trainer (MAPPO for a fleet), both with
laenet's default budget and settings and the same training seeds, then both and ``gh`` on the same evaluator
episodes (common random numbers); prints one JSON object.

Per scenario and seed: training CPU and wall seconds, mean latency with its 95 % interval over ``--episodes``
episodes from seed 0, the paired difference to ``gh``, separation violations and unfinished users; per
scenario the mean over seeds with its 95 % t-interval.

    python benchmarks/torchrl_mappo.py [--scenarios fleet-2 fleet-random] [--seeds 3] [--first-seed 0]
        [--episodes 200]
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import tempfile
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import torch
from mappo_fleet import described
from study_ppo import mean_ci

from laenet.env.evaluation import EvaluationResult, evaluate_policy
from laenet.env.policies import Policy
from laenet.model.rewards import load_reward
from laenet.model.scenario import Scenario, load_scenario
from laenet.rl.config import PPOConfig
from laenet.rl.methods import make_policy
from laenet.rl.policy_io import load_policy
from laenet.rl.torchrl_ppo import TorchRLPPOConfig, train_ppo
from laenet.rl.trainer import train


def timed(fit: Callable[[], Policy]) -> tuple[Policy, float, float]:
    c0, w0 = time.process_time(), time.perf_counter()
    policy = fit()
    return policy, time.process_time() - c0, time.perf_counter() - w0


def laenet_mappo(scenario: Scenario, reward: str, steps: int, seed: int, root: Path) -> Policy:
    run_dir = root / f"{scenario.name}-{reward}-seed{seed}"
    train(
        scenario,
        load_reward(reward),
        PPOConfig(total_steps=steps, seed=seed),
        out_dir=run_dir,
        progress=False,
        overwrite=True,
    )
    return load_policy(run_dir)


def torchrl_mappo(scenario: Scenario, reward: str, steps: int, seed: int) -> Policy:
    return train_ppo(scenario, TorchRLPPOConfig(total_steps=steps, seed=seed), reward=reward).policy


def row(
    method: str, seed: int, cpu: float, wall: float, result: EvaluationResult, gh: EvaluationResult
) -> dict[str, Any]:
    difference = mean_ci((result.latency_s - gh.latency_s).tolist())
    return {
        "method": method,
        "seed": seed,
        "train_cpu_s": cpu,
        "train_wall_s": wall,
        **described(result),
        "minus_gh_s": difference["mean"],
        "minus_gh_ci95": difference["ci95"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenarios", nargs="+", default=["fleet-2", "fleet-random"])
    parser.add_argument("--reward", default="bottleneck")
    parser.add_argument("--seeds", type=int, default=3, help="training seeds first-seed, first-seed + 1, ...")
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--steps", type=int, default=PPOConfig.total_steps, help="training budget (default: laenet's)")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    logging.getLogger("torchrl").setLevel(logging.WARNING)  # its INFO lines go to stdout, where the JSON goes
    report: dict[str, Any] = {
        "reward": args.reward,
        "episodes": args.episodes,
        "steps": args.steps,
        "laenet_ppo": PPOConfig(total_steps=args.steps).to_dict(),
        "torchrl_ppo": vars(TorchRLPPOConfig(total_steps=args.steps)),
        "load_at_start": os.getloadavg(),
        "scenarios": {},
    }
    with tempfile.TemporaryDirectory() as scratch:
        for name in args.scenarios:
            scenario = load_scenario(name)
            gh = evaluate_policy(scenario, make_policy("gh", scenario), args.episodes, 0)
            rows = []
            for seed in range(args.first_seed, args.first_seed + args.seeds):
                fits = {
                    "laenet MAPPO": partial(laenet_mappo, scenario, args.reward, args.steps, seed, Path(scratch)),
                    "TorchRL MAPPO": partial(torchrl_mappo, scenario, args.reward, args.steps, seed),
                }
                for method, fit in fits.items():
                    policy, cpu, wall = timed(fit)
                    rows.append(row(method, seed, cpu, wall, evaluate_policy(scenario, policy, args.episodes, 0), gh))
            over_seeds = {
                method: mean_ci([r["latency_s"] for r in rows if r["method"] == method])
                for method in ("laenet MAPPO", "TorchRL MAPPO")
            }
            report["scenarios"][name] = {"gh": described(gh), "runs": rows, "over_seeds": over_seeds}
    report["load_at_end"] = os.getloadavg()
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
