"""Learned fleet policies against ARPO-GH at the points of the fleet experiment, on the same episodes.

Each ``--policy`` is a training run directory (a policy trained once, flown at every point: the transfer
reading), ``prior:NET`` (the untrained actor of ``--policy-net NET``, seed 0, e.g. the set network's
remaining-weighted target) or ``train:STEPS`` (a set-network training of STEPS slots at every point, seed 0,
with ``--reward``, the per-point reading; ``--ppo`` sets its PPO fields over the set network's defaults).  Per
point and policy: the mean latency with its 95 % interval, the paired difference to ARPO-GH with its 95 %
t-interval, separation violations, and for a training its wall and CPU seconds and its validation latency (the
trainer's evaluation episodes) at the start and the end; one JSON line per (point, policy), then nothing else.

    python benchmarks/fleet_points.py --policy RUN_DIR --policy prior:set --episodes 1000 \
        [--points 1x16,2x16,3x16,4x16,4x4,4x8,4x32,4x64]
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
from laenet.env.policies import Policy
from laenet.experiments.fleet import all_points, fleet_scenario
from laenet.model.rewards import load_reward
from laenet.model.scenario import Scenario
from laenet.rl.config import PPOConfig
from laenet.rl.methods import make_policy
from laenet.rl.policy_io import load_policy
from laenet.rl.trainer import PPOTrainer, train


def policy_for(
    spec: str, scenario: Scenario, ppo: dict[str, Any], reward: str, scratch: Path
) -> tuple[Policy, dict[str, Any]]:
    """The policy named by ``spec`` at ``scenario`` and what its making cost (``ppo``: PPOConfig fields;
    ``reward``: the reward of ``train:``, e.g. ``bottleneck`` or ``uav_bottleneck``)."""
    if spec.startswith("prior:"):
        config = PPOConfig.for_net(**{**ppo, "policy_net": spec.split(":", 1)[1], "num_envs": 8})
        return PPOTrainer(scenario, load_reward("bottleneck"), config).policy(), {}
    if spec.startswith("train:"):
        config = PPOConfig.for_net(
            **{**ppo, "total_steps": int(spec.split(":", 1)[1]), "policy_net": "set", "eval_every": 10**9}
        )
        c0, w0 = time.process_time(), time.perf_counter()
        run_dir = scratch / f"{scenario.name}-{spec.replace(':', '')}"
        result = train(scenario, load_reward(reward), config, out_dir=run_dir, progress=False, overwrite=True)
        return result.policy, {
            "train_cpu_s": time.process_time() - c0,
            "train_wall_s": time.perf_counter() - w0,
            "validation_start_s": result.initial_eval_latency_s,
            "validation_final_s": result.final_eval_latency_s,
        }
    return load_policy(spec), {}


def described(result: EvaluationResult, gh: EvaluationResult) -> dict[str, Any]:
    difference = mean_ci((result.latency_s - gh.latency_s).tolist())
    return {
        "latency_s": result.latency_mean_s,
        "ci95": result.latency_ci95_s,
        "minus_gh_s": difference["mean"],
        "minus_gh_ci95": difference["ci95"],
        "separation_violations": int(result.separation_violations.sum()),
        "unfinished": int(result.unfinished.sum()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--policy", action="append", required=True)
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0, help="first evaluation episode (the experiment's: 0)")
    parser.add_argument("--points", default=",".join(f"{k}x{n}" for k, n in all_points()))
    parser.add_argument(
        "--ppo",
        type=json.loads,
        default={},
        help="PPOConfig fields of prior: and train: as JSON, over the net's defaults (PPOConfig.for_net)",
    )
    parser.add_argument("--reward", default="bottleneck", help="the reward of train: (default: bottleneck)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--runs", default=None, help="keep the train: run directories here (default: a scratch folder)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    points = [tuple(int(v) for v in p.split("x")) for p in args.points.split(",")]
    with tempfile.TemporaryDirectory() as temporary:
        scratch = args.runs or temporary
        for k, n in points:
            scenario = fleet_scenario(k, n)
            gh = evaluate_policy(scenario, make_policy("gh", scenario), args.episodes, args.seed)
            row = {"uavs": k, "users": n, "episodes": args.episodes, "load": os.getloadavg()[0]}
            print(json.dumps({**row, "policy": "gh", **described(gh, gh)}), flush=True)
            for spec in args.policy:
                policy, cost = policy_for(spec, scenario, args.ppo, args.reward, Path(scratch))
                result = evaluate_policy(scenario, policy, args.episodes, args.seed)
                trained = {"reward": args.reward} if spec.startswith("train:") else {}
                print(json.dumps({**row, "policy": spec, **trained, **described(result, gh), **cost}), flush=True)


if __name__ == "__main__":
    main()
