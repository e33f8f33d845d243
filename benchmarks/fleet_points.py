"""Learned fleet policies against ARPO-GH at the points of the fleet experiment, on the same episodes.

Each ``--policy`` is a training run directory (a policy trained once, flown at every point: the transfer
reading), ``prior:NET`` (the untrained actor of ``--policy-net NET``, seed 0, e.g. the set network's
remaining-weighted target), ``train:STEPS`` (a set-network training of STEPS slots at every point, seed 0,
with ``--reward``, the per-point reading; ``--ppo`` sets its PPO fields over the set network's defaults) or
``teach:STEPS`` (the same taught by the offline plan first, laenet.rl.teacher, with ``--teacher`` fields over
TeacherConfig's defaults; the kept stage, every stage's validation latency and the plans' cost are printed);
the teachers themselves: ``replan:ITERATIONS`` (the plan made again from every state, every slot, flown as a
policy: laenet.offline.replan.replan_moves) and ``plan:ITERATIONS`` (each episode's own offline plan, open
loop).  ``--seed validation`` flies the validation episodes (laenet.model.seeds.VALIDATION_SEED), and every row
after the first policy also gives its paired difference to the first (``minus_first_s``).
Per point and policy: the mean latency with its 95 % interval, the paired difference to ARPO-GH with its 95 %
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

import numpy as np
import torch
from study_ppo import mean_ci

from laenet.env.core import BatchedUAVEnv
from laenet.env.evaluation import EvaluationResult, evaluate_policy
from laenet.env.policies import Policy
from laenet.experiments.fleet import all_points, fleet_scenario
from laenet.model import seeds
from laenet.model.rewards import load_reward
from laenet.model.scenario import Scenario
from laenet.offline import OfflinePolicy, OptimiserSettings, episode_layout
from laenet.offline.replan import PlanCost, replan_moves
from laenet.rl.config import PPOConfig, TeacherConfig
from laenet.rl.methods import make_policy
from laenet.rl.policy_io import load_policy
from laenet.rl.ppo import PPOTrainer
from laenet.rl.teacher import train_with_teacher
from laenet.rl.trainer import train


def policy_for(
    spec: str, scenario: Scenario, ppo: dict[str, Any], reward: str, scratch: Path, teacher: dict[str, Any]
) -> tuple[Policy, dict[str, Any]]:
    """The policy named by ``spec`` at ``scenario`` and what its making cost (``ppo``: PPOConfig fields;
    ``reward``: the reward of ``train:``, e.g. ``bottleneck`` or ``uav_bottleneck``; ``teacher``: TeacherConfig
    fields of ``teach:``)."""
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
    if spec.startswith("teach:"):
        config = PPOConfig.for_net(
            **{**ppo, "total_steps": int(spec.split(":", 1)[1]), "policy_net": "set", "eval_every": 10**9}
        )
        c0, w0 = time.process_time(), time.perf_counter()
        run_dir = scratch / f"{scenario.name}-{spec.replace(':', '')}"
        taught = train_with_teacher(
            [scenario],
            load_reward(reward),
            config,
            TeacherConfig(**teacher),
            out_dir=run_dir,
            progress=False,
            overwrite=True,
        )
        return taught.policy, {
            "train_cpu_s": time.process_time() - c0,
            "train_wall_s": time.perf_counter() - w0,
            "kept": taught.kept,
            "validation_s": taught.validation_s,
            "plans": taught.summary["plans"],
        }
    return load_policy(spec), {}


class Replanner:
    """The re-plan teacher as a policy: every UAV's first move of the plan made again from the current state."""

    name, resources = "replan", "arpo"

    def __init__(self, iterations: int) -> None:
        self.settings, self.cost = OptimiserSettings(iterations=iterations), PlanCost()

    def act(self, obs: torch.Tensor, env: BatchedUAVEnv) -> torch.Tensor:
        moves, _, cost = replan_moves(env, torch.arange(env.num_envs), self.settings)
        self.cost.add(cost)
        return moves.to(env.device, env.dtype)


def evaluate_spec(
    spec: str, scenario: Scenario, policy: Policy | None, episodes: int, seed: int
) -> tuple[EvaluationResult | dict[str, np.ndarray], dict[str, Any]]:
    """The evaluation of ``policy``, or of the teachers ``replan:`` and ``plan:`` (each episode planned alone)."""
    if spec.startswith("replan:"):
        replanner = Replanner(int(spec.split(":", 1)[1]))
        result = evaluate_policy(scenario, replanner, episodes, seed)
        return result, {"plans": replanner.cost.plans, "plan_s_per_plan": replanner.cost.per_plan_s}
    if spec.startswith("plan:"):
        settings = OptimiserSettings(iterations=int(spec.split(":", 1)[1]))
        runs, planning_s = [], []
        for s in range(seed, seed + episodes):
            fixed = episode_layout(scenario, s)
            plan = OfflinePolicy.plan(fixed, settings)
            runs.append(evaluate_policy(fixed, plan, 1, s))
            planning_s.append(plan.runtime_s)
        fields = ("latency_s", "separation_violations", "unfinished")
        pooled = {k: np.concatenate([getattr(r, k) for r in runs]) for k in fields}
        return pooled, {"plan_s_per_episode": float(np.mean(planning_s))}
    assert policy is not None
    return evaluate_policy(scenario, policy, episodes, seed), {}


def described(result: Any, gh: Any, first: Any = None) -> dict[str, Any]:
    latency = np.asarray(result["latency_s"] if isinstance(result, dict) else result.latency_s)
    difference = mean_ci((latency - gh.latency_s).tolist())
    out = {
        "latency_s": float(latency.mean()),
        "ci95": mean_ci(latency.tolist())["ci95"],
        "minus_gh_s": difference["mean"],
        "minus_gh_ci95": difference["ci95"],
        "separation_violations": int(
            np.sum(result["separation_violations"] if isinstance(result, dict) else result.separation_violations)
        ),
        "unfinished": int(np.sum(result["unfinished"] if isinstance(result, dict) else result.unfinished)),
    }
    if first is not None:
        other = np.asarray(first["latency_s"] if isinstance(first, dict) else first.latency_s)
        versus = mean_ci((latency - other).tolist())
        out |= {"minus_first_s": versus["mean"], "minus_first_ci95": versus["ci95"]}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--policy", action="append", required=True)
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument(
        "--seed",
        default="0",
        help="first evaluation episode (the experiment's: 0), or 'validation' (seeds.VALIDATION_SEED)",
    )
    parser.add_argument("--points", default=",".join(f"{k}x{n}" for k, n in all_points()))
    parser.add_argument(
        "--ppo",
        type=json.loads,
        default={},
        help="PPOConfig fields of prior: and train: as JSON, over the net's defaults (PPOConfig.for_net)",
    )
    parser.add_argument("--reward", default="bottleneck", help="the reward of train: (default: bottleneck)")
    parser.add_argument(
        "--teacher", type=json.loads, default={}, help="TeacherConfig fields of teach: as JSON, over its defaults"
    )
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--runs", default=None, help="keep the train: run directories here (default: a scratch folder)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    points = [tuple(int(v) for v in p.split("x")) for p in args.points.split(",")]
    seed = seeds.VALIDATION_SEED if args.seed == "validation" else int(args.seed)
    with tempfile.TemporaryDirectory() as temporary:
        scratch = args.runs or temporary
        for k, n in points:
            scenario = fleet_scenario(k, n)
            gh = evaluate_policy(scenario, make_policy("gh", scenario), args.episodes, seed)
            row = {"uavs": k, "users": n, "episodes": args.episodes, "seed": seed, "load": os.getloadavg()[0]}
            print(json.dumps({**row, "policy": "gh", **described(gh, gh)}), flush=True)
            first = None
            for spec in args.policy:
                teacher = spec.startswith(("replan:", "plan:"))
                policy, cost = (
                    (None, {})
                    if teacher
                    else policy_for(spec, scenario, args.ppo, args.reward, Path(scratch), args.teacher)
                )
                result, spent = evaluate_spec(spec, scenario, policy, args.episodes, seed)
                trained = {"reward": args.reward} if spec.startswith(("train:", "teach:")) else {}
                described_row = described(result, gh, first)
                first = result if first is None else first
                print(json.dumps({**row, "policy": spec, **trained, **described_row, **cost, **spent}), flush=True)


if __name__ == "__main__":
    main()
