"""PPO training speed and quality: laenet's PPO against Stable-Baselines3 PPO, printed as one JSON object.

All trainers use the same network (separate 64-64 tanh actor and critic, state-independent log-std), the
same PPO settings (laenet's :class:`~laenet.rl.config.PPOConfig`: clipping, GAE, learning rate and its linear
decay, observation and reward normalisation) and the same number of environment steps; each has its own
batch layout (parallel episodes, rollout length, minibatch size, epochs) and learning rate:

* ``laenet``: laenet's PPO (:class:`laenet.rl.trainer.PPOTrainer`, what ``laenet train`` runs) with its default
  configuration on the batched tensor environment;
* ``sb3_batched``: SB3 PPO on :mod:`laenet.env.sb3`, the SB3 ``VecEnv`` adapter over the same batched env,
  with the layout of ``--sb3-grid`` (``n_envs``, ``n_steps``, ``batch_size``, ``n_epochs`` and optionally the
  learning rate; each tried once with seed 0, reported under ``sb3_grid``) that came soonest, in CPU
  seconds, within 2 % of laenet's seed-0 final curve latency;
* ``sb3_gym``: SB3 PPO on 64 copies of the single Gymnasium env ``laenet/UAVInference-v0`` in a
  ``DummyVecEnv`` (64 x 64 steps, minibatches of 512, 10 epochs), seed 0 only.

laenet and the chosen SB3 layout are trained with ``--seeds`` seeds, interleaved (seed by seed), so that
load from other jobs hits both alike.  The learning curve of each run is the common evaluator (mean
action, ``--curve-episodes`` episodes from seed 10 000) about every ``--eval-steps`` environment steps;
evaluation time is excluded from the training time, which is measured both as wall time and as this
process's CPU time (steadier on a shared machine).  The converged latency is the lower of the two trainers'
mean final curve latencies; the target is ``--margin`` above it.  Reported per trainer, as mean and 95 %
t-interval over the seeds that reached the target: environment steps, CPU seconds and wall seconds to the
target (``time_to_target_s`` is the mean wall time), and over all seeds the final curve latency and the
latency on 200 evaluator episodes (seed 0); ``laenet_over_sb3`` gives the ratios.
``laenet_iteration_split`` times one laenet iteration: env steps and policy work in the rollout, and the
update.  ``load_at_start``/``load_at_end`` are the machine's load averages.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from study_ppo import mean_ci, timed_training, to_target

from laenet.env.core import BatchedUAVEnv
from laenet.env.evaluation import evaluate_policy
from laenet.model.rewards import load_reward
from laenet.model.scenario import Scenario, load_scenario
from laenet.rl.config import PPOConfig
from laenet.rl.ppo import PPOTrainer

FINAL_EPISODES, FINAL_SEED = 200, 0
TARGET_MARGIN = 0.02
SB3_GRID = (
    "64:64:512:10:3e-4",
    "256:16:512:10:3e-4",
    "256:32:1024:10:3e-4",
    "256:16:1024:5:3e-4",
    "1024:16:4096:4:3e-4",
    "256:16:1024:5:6e-4",
    "256:16:1024:5:1e-3",
    "256:16:1024:5:2e-3",
    "256:16:1024:3:3e-3",
    "256:16:2048:3:3e-3",
    "256:16:2048:2:5e-3",
)
SB3_GYM_ENVS = 64
Curve = list[tuple[int, float, float, float]]  # (env steps, CPU s, wall s, latency) of training so far


class SB3Policy:
    """An SB3 model (and its VecNormalize statistics) as a laenet policy, acting with the mean action."""

    resources = "arpo"

    def __init__(self, name: str, model: Any, vecnormalize: Any) -> None:
        self.name = name
        self.model = model
        self.vecnormalize = vecnormalize

    def act(self, obs: torch.Tensor, env: BatchedUAVEnv) -> torch.Tensor:
        array = self.vecnormalize.normalize_obs(obs.cpu().numpy())
        action, _ = self.model.predict(array, deterministic=True)
        return torch.as_tensor(action, device=env.device)


def machine() -> str:
    """CPU model and core count, e.g. for the results table."""
    model = platform.processor() or platform.machine()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        names = [
            line.split(":", 1)[1].strip() for line in cpuinfo.read_text().splitlines() if line.startswith("model name")
        ]
        model = names[0] if names else model
    return f"{model}, {os.cpu_count()} cores, {torch.get_num_threads()} torch thread(s)"


def finish(scenario: Scenario, policy: Any, curve: Curve, settings: dict[str, Any], seed: int) -> dict[str, Any]:
    steps, cpu, wall, latency = curve[-1]
    final = evaluate_policy(scenario, policy, FINAL_EPISODES, FINAL_SEED).latency_mean_s
    return {
        "settings": settings,
        "seed": seed,
        "steps": steps,
        "train_cpu_s": cpu,
        "train_s": wall,
        "steps_per_s": steps / wall,
        "final_curve_latency_s": latency,
        "latency_200_s": final,
        "curve": curve,
    }


def run_laenet(scenario: Scenario, reward: str, config: PPOConfig) -> dict[str, Any]:
    """laenet's trainer (the loop of :func:`laenet.rl.trainer.train` without its files), timed per iteration."""
    trainer = PPOTrainer(scenario, load_reward(reward), config)
    curve = timed_training(trainer, config.eval_every)
    settings = {
        k: getattr(config, k)
        for k in ("num_envs", "num_steps", "num_minibatches", "minibatch_size", "update_epochs", "learning_rate")
    }
    return finish(scenario, trainer.policy(), curve, settings, config.seed)


def sb3_settings(
    config: PPOConfig,
    n_envs: int | None = None,
    n_steps: int | None = None,
    batch_size: int | None = None,
    n_epochs: int | None = None,
    learning_rate: float | None = None,
) -> dict[str, Any]:
    """SB3's batch layout and learning rate: laenet's (``config``) where not given."""
    return {
        "n_envs": n_envs or config.num_envs,
        "n_steps": n_steps or config.num_steps,
        "batch_size": batch_size or config.minibatch_size,
        "n_epochs": n_epochs or config.update_epochs,
        "learning_rate": learning_rate or config.learning_rate,
    }


def run_sb3(
    scenario: Scenario, venv: Any, name: str, config: PPOConfig, layout: dict[str, Any], eval_steps: int
) -> dict[str, Any]:
    """SB3 PPO with laenet's settings but the batch ``layout`` and learning rate (:func:`sb3_settings`) on
    ``venv``; curve points from a rollout-end callback about every ``eval_steps`` environment steps."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecNormalize

    env = VecNormalize(
        venv,
        norm_obs=True,
        norm_reward=True,
        clip_obs=config.obs_clip,
        clip_reward=config.reward_clip,
        gamma=config.gamma,
    )
    batch = layout["n_envs"] * layout["n_steps"]
    iterations = max(1, config.total_steps // batch)
    eval_every = max(1, eval_steps // batch)
    lr = layout["learning_rate"]
    model = PPO(
        "MlpPolicy",
        env,
        learning_rate=lambda progress: lr * progress,
        n_steps=layout["n_steps"],
        batch_size=layout["batch_size"],
        n_epochs=layout["n_epochs"],
        gamma=config.gamma,
        gae_lambda=config.gae_lambda,
        clip_range=config.clip_coef,
        clip_range_vf=config.clip_coef,
        ent_coef=config.ent_coef,
        vf_coef=config.vf_coef,
        max_grad_norm=config.max_grad_norm,
        normalize_advantage=config.norm_adv,
        seed=config.seed,
        device="cpu",
        policy_kwargs={
            "net_arch": {"pi": [config.hidden] * 2, "vf": [config.hidden] * 2},
            "activation_fn": torch.nn.Tanh,
            "log_std_init": config.init_log_std,
            "ortho_init": True,
        },
    )
    policy = SB3Policy(name, model, env)
    curve: Curve = []

    def evaluate() -> float:
        return evaluate_policy(scenario, policy, config.eval_episodes, config.eval_seed).latency_mean_s

    class CurveCallback(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.iteration = 0
            self.eval_cpu = self.eval_wall = 0.0
            self.began_cpu = self.began_wall = 0.0

        def _on_training_start(self) -> None:
            self.began_cpu, self.began_wall = time.process_time(), time.perf_counter()

        def _on_step(self) -> bool:
            return True

        def _on_rollout_start(self) -> None:  # the update of the previous rollout is done
            if self.iteration and (self.iteration % eval_every == 0):
                self.record()
            self.iteration += 1

        def elapsed(self) -> tuple[float, float]:
            return (
                time.process_time() - self.began_cpu - self.eval_cpu,
                time.perf_counter() - self.began_wall - self.eval_wall,
            )

        def record(self) -> None:
            c0, w0 = time.process_time(), time.perf_counter()
            cpu, wall = self.elapsed()
            curve.append((int(self.num_timesteps), cpu, wall, evaluate()))
            self.eval_cpu += time.process_time() - c0
            self.eval_wall += time.perf_counter() - w0

    callback = CurveCallback()
    curve.append((0, 0.0, 0.0, evaluate()))
    model.learn(total_timesteps=iterations * batch, callback=callback)
    cpu, wall = callback.elapsed()
    curve.append((int(model.num_timesteps), cpu, wall, evaluate()))
    return finish(scenario, policy, curve, {**layout, "minibatches": batch // layout["batch_size"]}, config.seed)


def sb3_batched_venv(scenario: Scenario, reward: str, config: PPOConfig, num_envs: int) -> Any:
    from laenet.env.sb3 import SB3UAVVecEnv

    return SB3UAVVecEnv(scenario, num_envs, reward=reward, seed=config.seed)


def sb3_gym_venv(scenario_name: str, reward: str, config: PPOConfig, num_envs: int) -> Any:
    import gymnasium
    from stable_baselines3.common.vec_env import DummyVecEnv

    import laenet.env  # noqa: F401  (registers laenet/UAVInference-v0)

    def make(i: int) -> Any:
        def thunk() -> Any:
            env = gymnasium.make("laenet/UAVInference-v0", scenario=scenario_name, reward=reward)
            env.reset(seed=config.seed + i)
            return env

        return thunk

    return DummyVecEnv([make(i) for i in range(num_envs)])


def iteration_split(scenario: Scenario, reward: str, config: PPOConfig, iterations: int) -> dict[str, float]:
    """Mean seconds per laenet iteration in env steps, the rest of the rollout (policy, GAE) and the update."""
    trainer = PPOTrainer(scenario, load_reward(reward), config)
    env_step = trainer.env.step
    spent = {"env": 0.0}

    def timed_step(action: torch.Tensor) -> Any:
        t0 = time.perf_counter()
        out = env_step(action)
        spent["env"] += time.perf_counter() - t0
        return out

    trainer.env.step = timed_step  # type: ignore[method-assign]
    rollout_s = update_s = 0.0
    for _ in range(iterations):
        t0 = time.perf_counter()
        rollout = trainer.collect_rollout()
        t1 = time.perf_counter()
        trainer.update(rollout)
        rollout_s += t1 - t0
        update_s += time.perf_counter() - t1
    total = rollout_s + update_s
    return {
        "iterations": iterations,
        "batch": config.batch_size,
        "iteration_s": total / iterations,
        "rollout_env_s": spent["env"] / iterations,
        "rollout_policy_s": (rollout_s - spent["env"]) / iterations,
        "update_s": update_s / iterations,
        "rollout_fraction": rollout_s / total,
        "env_fraction": spent["env"] / total,
    }


def parse_layout(text: str) -> dict[str, Any]:
    """``N_ENVS:N_STEPS:BATCH_SIZE:N_EPOCHS[:LEARNING_RATE]`` as an SB3 batch layout."""
    parts = text.split(":")
    try:
        values = [int(v) for v in parts[:4]]
        lr = float(parts[4]) if len(parts) == 5 else None
    except ValueError:
        values, lr = [], None
    if len(values) != 4 or len(parts) > 5 or min(values) < 1 or (lr is not None and lr <= 0):
        raise argparse.ArgumentTypeError(f"expected N_ENVS:N_STEPS:BATCH_SIZE:N_EPOCHS[:LR], got {text!r}")
    layout: dict[str, Any] = dict(zip(("n_envs", "n_steps", "batch_size", "n_epochs"), values))
    if lr is not None:
        layout["learning_rate"] = lr
    return layout


def summarise(runs: list[dict[str, Any]], target: float) -> dict[str, Any]:
    """Mean and 95 % t-interval over seeds of the steps, CPU and wall seconds to ``target`` (over the seeds
    that reached it) and of the final latencies; the runs themselves without their curves' timings."""
    hits = [to_target(r["curve"], target) for r in runs]
    reached = [h for h in hits if h is not None]
    wall = mean_ci([h[2] for h in reached])
    return {
        "settings": runs[0]["settings"],
        "seeds": [r["seed"] for r in runs],
        "reached": f"{len(reached)}/{len(runs)}",
        "steps_to_target": mean_ci([float(h[0]) for h in reached]),
        "cpu_s_to_target": mean_ci([h[1] for h in reached]),
        "wall_s_to_target": wall,
        "time_to_target_s": wall["mean"] if reached else None,
        "final_curve_latency_s": mean_ci([r["final_curve_latency_s"] for r in runs]),
        "latency_200_s": mean_ci([r["latency_200_s"] for r in runs])["mean"],
        "latency_200": mean_ci([r["latency_200_s"] for r in runs]),
        "train_s": mean_ci([r["train_s"] for r in runs]),
        "train_cpu_s": mean_ci([r["train_cpu_s"] for r in runs]),
        "steps_per_s": statistics.fmean(r["steps_per_s"] for r in runs),
        "per_seed": [
            {k: v for k, v in r.items() if k not in ("curve", "settings")} | {"to_target": h}
            for r, h in zip(runs, hits)
        ],
        "curves": {r["seed"]: r["curve"] for r in runs},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", default="dist-i")
    parser.add_argument("--reward", default="bottleneck")
    parser.add_argument("--steps", type=int, default=PPOConfig.total_steps, help="environment steps per trainer")
    parser.add_argument("--seeds", type=int, default=5, help="seeds of laenet and of SB3's chosen layout")
    parser.add_argument("--eval-steps", type=int, default=8192, help="environment steps between curve points")
    parser.add_argument("--curve-episodes", type=int, default=32)
    parser.add_argument("--margin", type=float, default=TARGET_MARGIN)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--sb3-grid",
        nargs="*",
        type=parse_layout,
        default=[parse_layout(g) for g in SB3_GRID],
        help="SB3 layouts N_ENVS:N_STEPS:BATCH_SIZE:N_EPOCHS[:LR] tried once each (seed 0); the "
        "one soonest at the target in CPU seconds is sb3_batched",
    )
    parser.add_argument("--skip", nargs="*", default=[], choices=("sb3_batched", "sb3_gym"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    scenario = load_scenario(args.scenario)
    config = PPOConfig(total_steps=args.steps, eval_episodes=args.curve_episodes)
    config = PPOConfig(**{**config.to_dict(), "eval_every": max(1, args.eval_steps // config.batch_size)})
    seeds = range(args.seeds)
    report: dict[str, Any] = {
        "scenario": scenario.name,
        "reward": args.reward,
        "steps": config.num_iterations * config.batch_size,
        "config": config.to_dict(),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "machine": machine(),
        "load_at_start": os.getloadavg(),
    }
    seeded = lambda seed: PPOConfig(**{**config.to_dict(), "seed": seed})  # noqa: E731
    runs: dict[str, list[dict[str, Any]]] = {"laenet": [run_laenet(scenario, args.reward, seeded(0))]}
    provisional = runs["laenet"][0]["final_curve_latency_s"] * (1.0 + args.margin)
    best = sb3_settings(config)
    if "sb3_batched" not in args.skip:
        grid = [
            run_sb3(
                scenario,
                sb3_batched_venv(scenario, args.reward, config, g["n_envs"]),
                "sb3_batched",
                config,
                sb3_settings(config, **g),
                args.eval_steps,
            )
            for g in args.sb3_grid
        ]
        for result in grid:
            result["cpu_s_to_target"] = (to_target(result["curve"], provisional) or (None, None))[1]
        report["sb3_grid"] = [{k: v for k, v in r.items() if k != "curve"} for r in grid]
        reached = [r for r in grid if r["cpu_s_to_target"] is not None]
        chosen = (
            min(reached, key=lambda r: r["cpu_s_to_target"])
            if reached
            else min(grid, key=lambda r: r["final_curve_latency_s"])
        )
        best = {k: v for k, v in chosen["settings"].items() if k != "minibatches"}
        runs["sb3_batched"] = [chosen]
        for seed in seeds[1:]:  # interleaved, so that load from other jobs hits both trainers alike
            runs["laenet"].append(run_laenet(scenario, args.reward, seeded(seed)))
            runs["sb3_batched"].append(
                run_sb3(
                    scenario,
                    sb3_batched_venv(scenario, args.reward, seeded(seed), best["n_envs"]),
                    "sb3_batched",
                    seeded(seed),
                    best,
                    args.eval_steps,
                )
            )
    else:
        report["sb3_batched"] = {"unavailable": "skipped (--skip)"}
        runs["laenet"] += [run_laenet(scenario, args.reward, seeded(seed)) for seed in seeds[1:]]
    if "sb3_gym" in args.skip:
        report["sb3_gym"] = {"unavailable": "skipped (--skip)"}
    else:
        runs["sb3_gym"] = [
            run_sb3(
                scenario,
                sb3_gym_venv(args.scenario, args.reward, config, SB3_GYM_ENVS),
                "sb3_gym",
                config,
                sb3_settings(config, SB3_GYM_ENVS, 64, 512, 10),
                args.eval_steps,
            )
        ]
    converged = min(
        statistics.fmean(r["final_curve_latency_s"] for r in runs[name])
        for name in ("laenet", "sb3_batched")
        if name in runs
    )
    target = converged * (1.0 + args.margin)
    report.update({"converged_latency_s": converged, "target_latency_s": target})
    for name, results in runs.items():
        report[name] = summarise(results, target)
    laenet, sb3 = report["laenet"], report["sb3_batched"]
    if "settings" in sb3:
        report["laenet_over_sb3"] = {
            f"{what}_to_target": sb3[f"{what}_to_target"]["mean"] / laenet[f"{what}_to_target"]["mean"]
            for what in ("steps", "cpu_s", "wall_s")
        }
        report["sb3_batched_over_laenet_time_to_target"] = report["laenet_over_sb3"]["wall_s_to_target"]
        report["laenet_latency_200_minus_sb3_s"] = laenet["latency_200_s"] - sb3["latency_200_s"]
    report["laenet_iteration_split"] = iteration_split(scenario, args.reward, config, iterations=5)
    report["load_at_end"] = os.getloadavg()
    print(json.dumps(report, indent=2, default=lambda x: float(x) if isinstance(x, np.floating) else str(x)))


if __name__ == "__main__":
    main()
