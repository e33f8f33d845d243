"""PPO training speed and quality: laenet's PPO against Stable-Baselines3 PPO, printed as one JSON object.

All trainers use the same network (separate 64-64 tanh actor and critic, state-independent log-std), the
same PPO settings (laenet's :class:`~laenet.ppo.PPOConfig`: clipping, GAE, learning rate and its linear
decay, observation and reward normalisation) and the same number of environment steps; each has its own
batch layout (parallel episodes, rollout length, minibatch size, epochs):

* ``laenet``: :func:`laenet.ppo.train` with laenet's default layout on the batched tensor environment;
* ``sb3_batched``: SB3 PPO on :mod:`laenet.env.sb3`, the SB3 ``VecEnv`` adapter over the same batched env,
  with the layout of ``--sb3-grid`` (``n_envs``, ``n_steps``, ``batch_size``, ``n_epochs``; each tried once,
  reported under ``sb3_grid``) that came soonest within 2 % of laenet's final curve latency;
* ``sb3_gym``: SB3 PPO on 64 copies of the single Gymnasium env ``laenet/UAVInference-v0`` in a
  ``DummyVecEnv`` (64 x 64 steps, minibatches of 512, 10 epochs).

The learning curve of each is the common evaluator (mean action, ``--curve-episodes`` episodes from seed
10 000) about every ``--eval-steps`` environment steps; evaluation time is excluded from the training wall
time.  Reported per trainer: its settings, training env-steps/s, the final curve latency, the latency on 200
evaluator episodes (seed 0) and the training wall time until the curve first comes within 2 % of laenet's
final latency (``time_to_target_s``).  laenet and the chosen SB3 layout run ``--repeats`` times,
interleaved; the fastest repeat is reported (the machine may be shared), with every repeat's training time.
``laenet_iteration_split`` times one laenet iteration: env steps and policy work in the rollout, and the
update.  ``load_at_start``/``load_at_end`` are the machine's load averages.
"""


from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from laenet.env.core import BatchedUAVEnv
from laenet.evaluate import evaluate_policy
from laenet.ppo import PPOConfig, PPOTrainer, train
from laenet.rewards import load_reward
from laenet.scenario import Scenario, load_scenario

FINAL_EPISODES, FINAL_SEED = 200, 0
TARGET_MARGIN = 0.02
SB3_GRID = ("64:64:512:10", "256:16:512:10", "256:32:1024:10", "256:16:1024:5", "1024:16:4096:4")
SB3_GYM_ENVS = 64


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
        names = [line.split(":", 1)[1].strip() for line in cpuinfo.read_text().splitlines()
                 if line.startswith("model name")]
        model = names[0] if names else model
    return f"{model}, {os.cpu_count()} cores, {torch.get_num_threads()} torch thread(s)"


def time_to_target(curve: list[tuple[int, float, float]], target: float) -> float | None:
    """Training wall time of the first curve point at or below ``target`` (None if never)."""
    return next((wall for _, wall, latency in curve if latency <= target), None)


def fastest(results: list[dict[str, Any]]) -> dict[str, Any]:
    """The repeat with the least training time (the one least disturbed by other jobs), with every
    repeat's time and whether the repeats learned the same curve."""
    best = dict(min(results, key=lambda r: r["train_s"]))
    best["train_s_repeats"] = [r["train_s"] for r in results]
    best["same_curve_every_repeat"] = all([p[2] for p in r["curve"]] == [p[2] for p in best["curve"]]
                                          for r in results)
    return best


def run_laenet(scenario: Scenario, reward: str, config: PPOConfig) -> dict[str, Any]:
    result = train(scenario, load_reward(reward), config, progress=False)
    curve, wall = [], 0.0
    for row in result.history:
        wall += row.get("rollout_s", 0.0) + row.get("update_s", 0.0)
        if "eval_latency_s" in row:
            curve.append((int(row["global_step"]), wall, float(row["eval_latency_s"])))
    final = evaluate_policy(scenario, result.policy, FINAL_EPISODES, FINAL_SEED).latency_mean_s
    return {"steps": result.global_step, "train_s": wall, "steps_per_s": result.global_step / wall,
            "final_curve_latency_s": curve[-1][2], "latency_200_s": final, "curve": curve}


def sb3_settings(config: PPOConfig, n_envs: int | None = None, n_steps: int | None = None,
                 batch_size: int | None = None, n_epochs: int | None = None) -> dict[str, int]:
    """SB3's batch layout: laenet's (``config``) where not given."""
    return {"n_envs": n_envs or config.num_envs, "n_steps": n_steps or config.num_steps,
            "batch_size": batch_size or config.minibatch_size, "n_epochs": n_epochs or config.update_epochs}


def run_sb3(scenario: Scenario, venv: Any, name: str, config: PPOConfig, layout: dict[str, int],
            eval_steps: int) -> dict[str, Any]:
    """SB3 PPO with laenet's settings but the batch ``layout`` (:func:`sb3_settings`) on ``venv``; curve
    points from a rollout-end callback about every ``eval_steps`` environment steps."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecNormalize

    env = VecNormalize(venv, norm_obs=True, norm_reward=True, clip_obs=config.obs_clip,
                       clip_reward=config.reward_clip, gamma=config.gamma)
    batch = layout["n_envs"] * layout["n_steps"]
    iterations = max(1, config.total_steps // batch)
    eval_every = max(1, eval_steps // batch)
    model = PPO("MlpPolicy", env, learning_rate=lambda progress: config.learning_rate * progress,
                n_steps=layout["n_steps"], batch_size=layout["batch_size"], n_epochs=layout["n_epochs"],
                gamma=config.gamma, gae_lambda=config.gae_lambda, clip_range=config.clip_coef,
                clip_range_vf=config.clip_coef, ent_coef=config.ent_coef, vf_coef=config.vf_coef,
                max_grad_norm=config.max_grad_norm, normalize_advantage=config.norm_adv, seed=config.seed,
                device="cpu", policy_kwargs={"net_arch": {"pi": [config.hidden] * 2, "vf": [config.hidden] * 2},
                                             "activation_fn": torch.nn.Tanh, "log_std_init": config.init_log_std,
                                             "ortho_init": True})
    policy = SB3Policy(name, model, env)
    curve: list[tuple[int, float, float]] = []

    def evaluate() -> float:
        return evaluate_policy(scenario, policy, config.eval_episodes, config.eval_seed).latency_mean_s

    class Curve(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.iteration = 0
            self.eval_s = 0.0
            self.began = 0.0

        def _on_training_start(self) -> None:
            self.began = time.perf_counter()

        def _on_step(self) -> bool:
            return True

        def _on_rollout_start(self) -> None:  # the update of the previous rollout is done
            if self.iteration and (self.iteration % eval_every == 0):
                self.record()
            self.iteration += 1

        def record(self) -> None:
            t0 = time.perf_counter()
            wall = t0 - self.began - self.eval_s
            curve.append((int(self.num_timesteps), wall, evaluate()))
            self.eval_s += time.perf_counter() - t0

    callback = Curve()
    curve.append((0, 0.0, evaluate()))
    began = time.perf_counter()
    model.learn(total_timesteps=iterations * batch, callback=callback)
    train_s = time.perf_counter() - began - callback.eval_s
    curve.append((int(model.num_timesteps), train_s, evaluate()))
    final = evaluate_policy(scenario, policy, FINAL_EPISODES, FINAL_SEED).latency_mean_s
    return {"settings": layout, "steps": int(model.num_timesteps), "train_s": train_s,
            "steps_per_s": model.num_timesteps / train_s, "final_curve_latency_s": curve[-1][2],
            "latency_200_s": final, "curve": curve}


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
    return {"iterations": iterations, "batch": config.batch_size, "iteration_s": total / iterations,
            "rollout_env_s": spent["env"] / iterations, "rollout_policy_s": (rollout_s - spent["env"]) / iterations,
            "update_s": update_s / iterations, "rollout_fraction": rollout_s / total,
            "env_fraction": spent["env"] / total}


def parse_layout(text: str) -> dict[str, int]:
    """``N_ENVS:N_STEPS:BATCH_SIZE:N_EPOCHS`` as an SB3 batch layout."""
    values = [int(v) for v in text.split(":")]
    if len(values) != 4 or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected N_ENVS:N_STEPS:BATCH_SIZE:N_EPOCHS, got {text!r}")
    return dict(zip(("n_envs", "n_steps", "batch_size", "n_epochs"), values))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", default="dist-i")
    parser.add_argument("--reward", default="bottleneck")
    parser.add_argument("--steps", type=int, default=PPOConfig.total_steps, help="environment steps per trainer")
    parser.add_argument("--envs", type=int, default=None, help="laenet's parallel episodes (default: its own)")
    parser.add_argument("--eval-steps", type=int, default=8192, help="environment steps between curve points")
    parser.add_argument("--curve-episodes", type=int, default=32)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=2, help="runs of each trainer; the fastest is reported")
    parser.add_argument("--sb3-grid", nargs="*", type=parse_layout, default=[parse_layout(g) for g in SB3_GRID],
                        help="SB3 layouts N_ENVS:N_STEPS:BATCH_SIZE:N_EPOCHS tried once each; the one soonest "
                             "at the target is sb3_batched")
    parser.add_argument("--skip", nargs="*", default=[], choices=("sb3_batched", "sb3_gym"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    scenario = load_scenario(args.scenario)
    layout = {"total_steps": args.steps, "eval_episodes": args.curve_episodes}
    if args.envs is not None:
        layout["num_envs"] = args.envs
    config = PPOConfig(**layout)
    config = PPOConfig(**{**config.to_dict(), "eval_every": max(1, args.eval_steps // config.batch_size)})
    report: dict[str, Any] = {
        "scenario": scenario.name, "reward": args.reward, "steps": config.num_iterations * config.batch_size,
        "config": config.to_dict(), "torch_threads": torch.get_num_threads(), "torch": torch.__version__,
        "machine": machine(), "load_at_start": os.getloadavg(),
    }
    runs: dict[str, list[dict[str, Any]]] = {"laenet": [run_laenet(scenario, args.reward, config)]}
    target = runs["laenet"][0]["final_curve_latency_s"] * (1.0 + TARGET_MARGIN)
    best = sb3_settings(config)
    if "sb3_batched" not in args.skip and args.sb3_grid:
        grid = [run_sb3(scenario, sb3_batched_venv(scenario, args.reward, config, g["n_envs"]), "sb3_batched",
                        config, g, args.eval_steps) for g in args.sb3_grid]
        for result in grid:
            result["time_to_target_s"] = time_to_target(result["curve"], target)
        report["sb3_grid"] = [{k: v for k, v in r.items() if k != "curve"} for r in grid]
        reached = [r for r in grid if r["time_to_target_s"] is not None]
        best = min(reached, key=lambda r: r["time_to_target_s"])["settings"] if reached else \
            min(grid, key=lambda r: r["final_curve_latency_s"])["settings"]
    venvs = {"sb3_batched": (lambda: sb3_batched_venv(scenario, args.reward, config, best["n_envs"]), best),
             "sb3_gym": (lambda: sb3_gym_venv(args.scenario, args.reward, config, SB3_GYM_ENVS),
                         sb3_settings(config, SB3_GYM_ENVS, 64, 512, 10))}
    runs.update({name: [] for name in venvs})
    for repeat in range(args.repeats):  # interleaved, so that load from other jobs hits every trainer alike
        if repeat:
            runs["laenet"].append(run_laenet(scenario, args.reward, config))
        for name, (make_venv, settings) in venvs.items():
            if name in args.skip:
                report[name] = {"unavailable": "skipped (--skip)"}
                continue
            try:
                venv = make_venv()
            except Exception as exc:  # the adapter is missing or its interface differs: report, go on
                report[name] = {"unavailable": f"{type(exc).__name__}: {exc}"}
                continue
            runs[name].append(run_sb3(scenario, venv, name, config, settings, args.eval_steps))
    for name, results in runs.items():
        if results:
            report[name] = fastest(results)
    target = report["laenet"]["final_curve_latency_s"] * (1.0 + TARGET_MARGIN)
    report["target_latency_s"] = target
    for name in runs:
        if "curve" in report[name]:
            report[name]["time_to_target_s"] = time_to_target(report[name]["curve"], target)
    laenet, sb3 = report["laenet"], report.get("sb3_batched", {})
    if laenet.get("time_to_target_s") and sb3.get("time_to_target_s"):
        report["sb3_batched_over_laenet_time_to_target"] = sb3["time_to_target_s"] / laenet["time_to_target_s"]
    if "latency_200_s" in sb3:
        report["laenet_latency_200_minus_sb3_s"] = laenet["latency_200_s"] - sb3["latency_200_s"]
    report["laenet_iteration_split"] = iteration_split(scenario, args.reward, config, iterations=5)
    report["load_at_end"] = os.getloadavg()
    print(json.dumps(report, indent=2, default=lambda x: float(x) if isinstance(x, np.floating) else str(x)))


if __name__ == "__main__":
    main()
