"""The cost of isolating candidate code, per candidate: prints one JSON object.

* ``startup_s``: a child that imports what a check needs (torch, laenet) and answers, under bubblewrap and
  as a plain subprocess (``--no-isolation``); their difference is what bubblewrap itself costs.
* ``check_s``: one full check of an honest candidate (static rules and runtime check) in a bwrap child.
* ``score_s``: the fresh scoring process of one trained policy (``--eval-episodes`` held-out episodes),
  against evaluating the same policy in this process.
* ``reward_split``: the cost of running the reward in a process of its own: PPO (``--split-steps`` steps of
  16 envs, one thread) with the reward called in this process, against the same training whose reward is
  a :class:`~laenet.design.sandbox.remote_reward.RemoteReward` answered by a reward process over pipes (the same
  code path as an isolated training, without the sandbox, which does not change a pipe's cost); the
  difference per PPO iteration and per environment step; ``call_us``: one reward call on a 16-env
  context, in this process and through the reward process (median of 5 x 2000 calls).
  ``isolated_training_s`` is the whole isolated training of a candidate (reward and trainer children,
  then the scoring child) against the same training of the built-in reward (trainer and scoring children only).

Run: ``OMP_NUM_THREADS=1 python benchmarks/bench_isolation.py [--repeats 5]``; the machine's load (``uptime``)
is printed with the numbers, since a child's start is mostly reading and importing torch.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from laenet.design.evaluation import EvaluationConfig, score_policy, train_isolated
from laenet.design.sandbox.bwrap import CHILD_ENV
from laenet.design.sandbox.check import SandboxLimits, run_check
from laenet.design.sandbox.isolation import Isolation, bwrap_problem
from laenet.design.sandbox.remote_reward import RemoteReward
from laenet.env.core import BatchedUAVEnv
from laenet.env.evaluation import evaluate_policy
from laenet.model.rewards import bottleneck_reward
from laenet.model.scenario import load_scenario
from laenet.rl.config import PPOConfig
from laenet.rl.policy_io import POLICY_FILE, load_policy
from laenet.rl.trainer import train

CALLS = 2000  # reward calls per timing of one call
HONEST = "def reward(ctx):\n    return -ctx.backlog_after.amax(dim=-1) / 1e6\n"
SERVER = (
    "import os, sys\nfrom laenet.design.sandbox.remote_reward import serve_rewards\nfrom laenet.model.rewards import "
    "bottleneck_reward\nimport torch\ntorch.set_num_threads(1)\n"
    "serve_rewards(bottleneck_reward, int(sys.argv[1]), int(sys.argv[2]), 64 << 20)\n"
)


def split_training(steps: int) -> dict[str, float]:
    """Seconds of one PPO training with the reward in this process and with it in a reward process."""
    scenario = load_scenario("dist-i")
    config = PPOConfig(total_steps=steps, num_envs=16, eval_every=10_000)
    start = time.perf_counter()
    train(scenario, bottleneck_reward, config, progress=False)
    direct = time.perf_counter() - start
    contexts_read, contexts_write = os.pipe()
    rewards_read, rewards_write = os.pipe()
    server = subprocess.Popen(
        [sys.executable, "-c", SERVER, str(contexts_read), str(rewards_write)],
        pass_fds=(contexts_read, rewards_write),
        env=dict(CHILD_ENV),
    )
    os.close(contexts_read)
    os.close(rewards_write)
    remote = RemoteReward(contexts_write, rewards_read, "bottleneck-remote")
    remote(_warm_context(scenario, 2))  # the reward process has started and answers
    start = time.perf_counter()
    result = train(scenario, remote, config, progress=False)
    split = time.perf_counter() - start
    ctx = _warm_context(scenario, config.num_envs)
    calls = {"in_process": lambda: bottleneck_reward(ctx), "reward_process": lambda: remote(ctx)}
    per_call = {
        name: timed(lambda fn=fn: [fn() for _ in range(CALLS)], 5)["median_s"] / CALLS * 1e6
        for name, fn in calls.items()
    }
    os.close(contexts_write)
    os.close(rewards_read)
    server.wait(30)
    iterations = result.iterations
    return {
        "in_process_s": direct,
        "reward_process_s": split,
        "iterations": iterations,
        "call_us": per_call,
        "calls_per_iteration": result.global_step // config.num_envs // iterations,
        "env_steps": result.global_step,
        "cost_per_iteration_ms": 1e3 * (split - direct) / iterations,
        "cost_per_env_step_us": 1e6 * (split - direct) / result.global_step,
        "relative_cost": split / direct - 1.0,
    }


def _warm_context(scenario, num_envs: int):
    """A step context of ``num_envs`` envs, as a training's reward receives it."""
    captured = []
    env = BatchedUAVEnv(scenario, num_envs, seed=0, reward_fn=lambda ctx: captured.append(ctx) or ctx.slot.double())
    env.step(torch.zeros(num_envs, env.act_dim, dtype=env.dtype))
    return captured[0]


def timed(fn, repeats: int) -> dict[str, float]:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return {"median_s": statistics.median(times), "min_s": min(times), "max_s": max(times), "repeats": repeats}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--eval-episodes", type=int, default=100)
    parser.add_argument("--split-steps", type=int, default=16_384)
    parser.add_argument("--only-split", action="store_true", help="only the reward_split measurement")
    args = parser.parse_args()
    problem = bwrap_problem()
    if problem is not None:
        sys.exit(f"bench_isolation: {problem}")
    torch.set_num_threads(1)
    if args.only_split:
        print(
            json.dumps(
                {
                    "load_before": os.getloadavg(),
                    "reward_split": split_training(args.split_steps),
                    "load_after": os.getloadavg(),
                    "cpus": os.cpu_count(),
                },
                indent=2,
            )
        )
        return
    bwrap, plain = Isolation("bwrap"), Isolation("none")
    limits = SandboxLimits(time_s=30.0)
    trivial = "def reward(ctx):\n    return ctx.rate.sum(dim=-1)\n"
    run_check(trivial, limits, bwrap)  # the first start reads torch from disk
    result: dict[str, object] = {"load_before": os.getloadavg()}
    result["startup_s"] = {
        "bwrap": timed(lambda: run_check(trivial, limits, bwrap), args.repeats),
        "plain_subprocess": timed(lambda: run_check(trivial, limits, plain), args.repeats),
    }
    result["check_s"] = timed(lambda: run_check(HONEST, limits, bwrap), args.repeats)
    scenario = load_scenario("dist-i")
    config = PPOConfig(total_steps=1024, num_envs=16)
    with tempfile.TemporaryDirectory() as folder:
        train(scenario, bottleneck_reward, config, out_dir=Path(folder) / "run", progress=False)
        policy_file = Path(folder) / "run" / POLICY_FILE
        in_process = timed(
            lambda: evaluate_policy(scenario, load_policy(Path(folder) / "run"), args.eval_episodes, 1_000_000),
            args.repeats,
        )
        scored = timed(
            lambda: score_policy(
                scenario.model_dump(mode="json"),
                policy_file,
                config,
                args.eval_episodes,
                1_000_000,
                "bench",
                bwrap,
                600.0,
            ),
            args.repeats,
        )
    result["score_s"] = {"isolated_process": scored, "in_process": in_process, "eval_episodes": args.eval_episodes}
    result["reward_split"] = split_training(args.split_steps)
    tiny = EvaluationConfig(train_steps=2048, num_envs=16, eval_episodes=16)
    with tempfile.TemporaryDirectory() as folder:

        def isolated(code):
            run = Path(folder) / f"run{len(os.listdir(folder))}"
            return train_isolated(
                scenario,
                "bottleneck" if code is None else "/c.py:reward",
                code,
                tiny.ppo_config(0),
                run,
                bwrap,
                16,
                1 << 40,
                600.0,
                "bench",
                {},
            )

        result["isolated_training_s"] = {
            "candidate": timed(lambda: isolated(HONEST), args.repeats),
            "builtin": timed(lambda: isolated(None), args.repeats),
            "train_steps": tiny.train_steps,
        }
    result["load_after"] = os.getloadavg()
    result["cpus"] = os.cpu_count()
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
