"""Time to a good policy: a study of PPO batch layouts and epochs on laenet's batched env, printed as JSON.

Each configuration (a set of :class:`~laenet.rl.config.PPOConfig` overrides of the defaults) is trained for
``--steps`` environment steps with ``--seeds`` seeds.  After every iteration the mean action is evaluated
on ``--curve-episodes`` episodes from seed 10 000 (time not counted).  Reported per configuration, as the
mean and a 95 % t-interval over seeds: final curve latency, latency on 200 evaluator episodes (seed 0),
and the environment steps, training CPU seconds and wall seconds until the curve first comes within
``--margin`` of the converged latency.  The converged latency is the mean final curve latency of the
reference configuration (``--reference``) over the seeds; a seed that never reaches it counts as not
reached (the mean is then over the seeds that did, and ``reached`` says how many).  CPU seconds are this
process's, so steadier than wall seconds when other jobs share the cores.

    python benchmarks/study_ppo.py [--scenario dist-i] [--steps 393216] [--seeds 3] [--first-seed 0]
                                   [--configs a b ...]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from laenet.env.evaluation import confidence_half_width, evaluate_policy
from laenet.model.rewards import load_reward
from laenet.model.scenario import load_scenario
from laenet.rl.config import PPOConfig
from laenet.rl.ppo import PPOTrainer

FINAL_EPISODES, FINAL_SEED = 200, 0

CONFIGS: dict[str, dict[str, Any]] = {
    "e64_t64_mb8_ep10": {
        "num_envs": 64,
        "num_steps": 64,
        "num_minibatches": 8,
        "update_epochs": 10,
        "learning_rate": 3e-4,
    },
    "e256_t16_mb2_ep10": {
        "num_envs": 256,
        "num_steps": 16,
        "num_minibatches": 2,
        "update_epochs": 10,
        "learning_rate": 3e-4,
    },
    "e1024_t16_mb4_ep4": {
        "num_envs": 1024,
        "num_steps": 16,
        "num_minibatches": 4,
        "update_epochs": 4,
        "learning_rate": 3e-4,
    },
    "e1024_t16_mb4_ep2": {
        "num_envs": 1024,
        "num_steps": 16,
        "num_minibatches": 4,
        "update_epochs": 2,
        "learning_rate": 3e-4,
    },
    "e1024_t16_mb2_ep2": {
        "num_envs": 1024,
        "num_steps": 16,
        "num_minibatches": 2,
        "update_epochs": 2,
        "learning_rate": 3e-4,
    },
    "e1024_t16_mb8_ep1": {
        "num_envs": 1024,
        "num_steps": 16,
        "num_minibatches": 8,
        "update_epochs": 1,
        "learning_rate": 3e-4,
    },
    "e4096_t4_mb4_ep2": {
        "num_envs": 4096,
        "num_steps": 4,
        "num_minibatches": 4,
        "update_epochs": 2,
        "learning_rate": 3e-4,
    },
    "e256_t32_mb4_ep4": {
        "num_envs": 256,
        "num_steps": 32,
        "num_minibatches": 4,
        "update_epochs": 4,
        "learning_rate": 3e-4,
    },
    "e256_t16_mb8_ep10": {
        "num_envs": 256,
        "num_steps": 16,
        "num_minibatches": 8,
        "update_epochs": 10,
        "learning_rate": 3e-4,
    },
    "e256_t16_mb16_ep5": {
        "num_envs": 256,
        "num_steps": 16,
        "num_minibatches": 16,
        "update_epochs": 5,
        "learning_rate": 3e-4,
    },
    "e1024_t4_mb8_ep10": {
        "num_envs": 1024,
        "num_steps": 4,
        "num_minibatches": 8,
        "update_epochs": 10,
        "learning_rate": 3e-4,
    },
    "e256_t16_mb4_ep5": {
        "num_envs": 256,
        "num_steps": 16,
        "num_minibatches": 4,
        "update_epochs": 5,
        "learning_rate": 3e-4,
    },
    "e256_t16_mb8_ep5": {
        "num_envs": 256,
        "num_steps": 16,
        "num_minibatches": 8,
        "update_epochs": 5,
        "learning_rate": 3e-4,
    },
    "e256_t16_mb4_ep10": {
        "num_envs": 256,
        "num_steps": 16,
        "num_minibatches": 4,
        "update_epochs": 10,
        "learning_rate": 3e-4,
    },
    "e256_t16_mb4_ep5_lr6e-4": {
        "num_envs": 256,
        "num_steps": 16,
        "num_minibatches": 4,
        "update_epochs": 5,
        "learning_rate": 6e-4,
    },
    "e256_t16_mb4_ep5_lr1e-3": {
        "num_envs": 256,
        "num_steps": 16,
        "num_minibatches": 4,
        "update_epochs": 5,
        "learning_rate": 1e-3,
    },
    "e256_t16_mb8_ep5_lr6e-4": {
        "num_envs": 256,
        "num_steps": 16,
        "num_minibatches": 8,
        "update_epochs": 5,
        "learning_rate": 6e-4,
    },
    "e256_t16_mb4_ep10_lr6e-4": {
        "num_envs": 256,
        "num_steps": 16,
        "num_minibatches": 4,
        "update_epochs": 10,
        "learning_rate": 6e-4,
    },
    "e256_t16_mb2_ep5_lr1e-3": {
        "num_envs": 256,
        "num_steps": 16,
        "num_minibatches": 2,
        "update_epochs": 5,
        "learning_rate": 1e-3,
    },
    "e256_t16_mb4_ep3_lr1e-3": {
        "num_envs": 256,
        "num_steps": 16,
        "num_minibatches": 4,
        "update_epochs": 3,
        "learning_rate": 1e-3,
    },
    "e256_t16_mb4_ep5_lr2e-3": {
        "num_envs": 256,
        "num_steps": 16,
        "num_minibatches": 4,
        "update_epochs": 5,
        "learning_rate": 2e-3,
    },
    "e512_t16_mb4_ep5_lr1e-3": {
        "num_envs": 512,
        "num_steps": 16,
        "num_minibatches": 4,
        "update_epochs": 5,
        "learning_rate": 1e-3,
    },
    "e256_t16_mb4_ep3_lr2e-3": {
        "num_envs": 256,
        "num_steps": 16,
        "num_minibatches": 4,
        "update_epochs": 3,
        "learning_rate": 2e-3,
    },
    "e256_t16_mb4_ep4_lr2e-3": {
        "num_envs": 256,
        "num_steps": 16,
        "num_minibatches": 4,
        "update_epochs": 4,
        "learning_rate": 2e-3,
    },
    "e256_t16_mb4_ep3_lr3e-3": {
        "num_envs": 256,
        "num_steps": 16,
        "num_minibatches": 4,
        "update_epochs": 3,
        "learning_rate": 3e-3,
    },
    "e256_t16_mb2_ep3_lr3e-3": {
        "num_envs": 256,
        "num_steps": 16,
        "num_minibatches": 2,
        "update_epochs": 3,
        "learning_rate": 3e-3,
    },
    "e512_t8_mb2_ep3_lr3e-3": {
        "num_envs": 512,
        "num_steps": 8,
        "num_minibatches": 2,
        "update_epochs": 3,
        "learning_rate": 3e-3,
    },
    "e512_t8_mb4_ep5_lr2e-3": {
        "num_envs": 512,
        "num_steps": 8,
        "num_minibatches": 4,
        "update_epochs": 5,
        "learning_rate": 2e-3,
    },
    "e1024_t4_mb2_ep3_lr3e-3": {
        "num_envs": 1024,
        "num_steps": 4,
        "num_minibatches": 2,
        "update_epochs": 3,
        "learning_rate": 3e-3,
    },
    "e1024_t4_mb4_ep5_lr2e-3": {
        "num_envs": 1024,
        "num_steps": 4,
        "num_minibatches": 4,
        "update_epochs": 5,
        "learning_rate": 2e-3,
    },
    "e1024_t4_mb2_ep4_lr3e-3": {
        "num_envs": 1024,
        "num_steps": 4,
        "num_minibatches": 2,
        "update_epochs": 4,
        "learning_rate": 3e-3,
    },
    "e256_t16_mb1_ep3_lr3e-3": {
        "num_envs": 256,
        "num_steps": 16,
        "num_minibatches": 1,
        "update_epochs": 3,
        "learning_rate": 3e-3,
    },
    "e256_t16_mb2_ep2_lr5e-3": {
        "num_envs": 256,
        "num_steps": 16,
        "num_minibatches": 2,
        "update_epochs": 2,
        "learning_rate": 5e-3,
    },
    "e256_t16_mb2_ep4_lr3e-3": {
        "num_envs": 256,
        "num_steps": 16,
        "num_minibatches": 2,
        "update_epochs": 4,
        "learning_rate": 3e-3,
    },
    "e256_t16_mb2_ep3_lr5e-3": {
        "num_envs": 256,
        "num_steps": 16,
        "num_minibatches": 2,
        "update_epochs": 3,
        "learning_rate": 5e-3,
    },
}


def mean_ci(values: list[float]) -> dict[str, float | int]:
    """Mean and the half-width of its 95 % t-interval (nan with fewer than two values)."""
    if not values:
        return {"mean": math.nan, "ci95": math.nan, "n": 0}
    mean = statistics.fmean(values)
    if len(values) < 2:
        return {"mean": mean, "ci95": math.nan, "n": 1}
    return {"mean": mean, "ci95": confidence_half_width(np.asarray(values)), "n": len(values)}


def timed_training(trainer: PPOTrainer, eval_every: int = 1) -> list[tuple[int, float, float, float]]:
    """Train to the end; the curve (steps, CPU s, wall s, latency) before training, every ``eval_every``
    iterations and after the last, the evaluation time not counted."""
    curve = [(0, 0.0, 0.0, trainer.evaluate())]
    cpu = wall = 0.0
    iterations = trainer.config.num_iterations
    while trainer.iteration < iterations:
        c0, w0 = time.process_time(), time.perf_counter()
        trainer.run_iteration()
        cpu += time.process_time() - c0
        wall += time.perf_counter() - w0
        if trainer.iteration % eval_every == 0 or trainer.iteration == iterations:
            curve.append((trainer.global_step, cpu, wall, trainer.evaluate()))
    return curve


def run(
    scenario_name: str, reward: str, overrides: dict[str, Any], steps: int, seed: int, curve_episodes: int
) -> dict[str, Any]:
    """One training run; the curve is (steps, CPU s, wall s, latency) after every iteration."""
    scenario = load_scenario(scenario_name)
    config = PPOConfig(**{**overrides, "total_steps": steps, "seed": seed, "eval_episodes": curve_episodes})
    trainer = PPOTrainer(scenario, load_reward(reward), config)
    curve = timed_training(trainer)
    cpu, wall = curve[-1][1], curve[-1][2]
    final = evaluate_policy(scenario, trainer.policy(), FINAL_EPISODES, FINAL_SEED).latency_mean_s
    return {
        "seed": seed,
        "curve": curve,
        "final_curve_latency_s": curve[-1][3],
        "latency_200_s": final,
        "train_cpu_s": cpu,
        "train_wall_s": wall,
    }


def to_target(curve: list[tuple[int, float, float, float]], target: float) -> tuple[int, float, float] | None:
    return next(((s, c, w) for s, c, w, latency in curve if latency <= target), None)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", default="dist-i")
    parser.add_argument("--reward", default="bottleneck")
    parser.add_argument("--steps", type=int, default=393_216)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--first-seed", type=int, default=0, help="seeds are first-seed, first-seed + 1, ...")
    parser.add_argument("--curve-episodes", type=int, default=32)
    parser.add_argument("--margin", type=float, default=0.02)
    parser.add_argument("--reference", default="e64_t64_mb8_ep10")
    parser.add_argument("--configs", nargs="*", default=list(CONFIGS), choices=list(CONFIGS))
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--raw", help="write every run's curve to this JSON file")
    parser.add_argument("--merge", nargs="*", default=[], help="--raw files of earlier runs to include")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    runs: dict[str, list[dict[str, Any]]] = {}
    for path in args.merge:  # runs of earlier invocations (their --raw files)
        runs.update(json.loads(Path(path).read_text()))
    for name in args.configs:
        if name not in runs:
            runs[name] = [
                run(args.scenario, args.reward, CONFIGS[name], args.steps, seed, args.curve_episodes)
                for seed in range(args.first_seed, args.first_seed + args.seeds)
            ]
            if args.raw:  # after every configuration, so that an interrupted study keeps what it finished
                Path(args.raw).write_text(json.dumps(runs))
    if args.reference not in runs:
        return
    converged = statistics.fmean(r["final_curve_latency_s"] for r in runs[args.reference])
    target = converged * (1.0 + args.margin)
    report: dict[str, Any] = {
        "scenario": args.scenario,
        "reward": args.reward,
        "steps": args.steps,
        "seeds": len(runs[args.reference]),
        "reference": args.reference,
        "converged_latency_s": converged,
        "target_latency_s": target,
        "torch": torch.__version__,
        "cpus": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "load_at_end": os.getloadavg(),
        "configs": {},
    }
    for name, results in runs.items():
        hits = [to_target(r["curve"], target) for r in results]
        reached = [h for h in hits if h is not None]
        report["configs"][name] = {
            "overrides": CONFIGS[name],
            "seeds": len(results),
            "reached": f"{len(reached)}/{len(results)}",
            "steps_to_target": mean_ci([float(h[0]) for h in reached]),
            "cpu_s_to_target": mean_ci([h[1] for h in reached]),
            "wall_s_to_target": mean_ci([h[2] for h in reached]),
            "final_curve_latency_s": mean_ci([r["final_curve_latency_s"] for r in results]),
            "latency_200_s": mean_ci([r["latency_200_s"] for r in results]),
            "train_cpu_s": mean_ci([r["train_cpu_s"] for r in results]),
            "per_seed": [
                {k: v for k, v in r.items() if k != "curve"} | {"to_target": h} for r, h in zip(results, hits)
            ],
        }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
