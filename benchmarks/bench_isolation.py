"""The cost of isolating candidate code, per candidate: prints one JSON object.

* ``startup_s``: a child that imports what a check needs (torch, laenet) and answers, under bubblewrap and
  as a plain subprocess (``--no-isolation``); their difference is what bubblewrap itself costs.
* ``check_s``: one full check of an honest candidate (static rules and runtime check) in a bwrap child.
* ``score_s``: the fresh scoring process of one trained policy (``--eval-episodes`` held-out episodes),
  against evaluating the same policy in this process.

Run: ``OMP_NUM_THREADS=1 python benchmarks/bench_isolation.py [--repeats 5]``; the machine's load (``uptime``)
is printed with the numbers, since a child's start is mostly reading and importing torch.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

from laenet.design.evaluation import score_policy
from laenet.design.isolation import Isolation, bwrap_problem
from laenet.design.sandbox import SandboxLimits, run_check
from laenet.evaluate import evaluate_policy
from laenet.ppo import POLICY_FILE, PPOConfig, load_policy, train
from laenet.rewards import bottleneck_reward
from laenet.scenario import load_scenario

HONEST = "def reward(ctx):\n    return -ctx.backlog_after.amax(dim=-1) / 1e6\n"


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
    args = parser.parse_args()
    problem = bwrap_problem()
    if problem is not None:
        sys.exit(f"bench_isolation: {problem}")
    torch.set_num_threads(1)
    bwrap, plain = Isolation("bwrap"), Isolation("none")
    limits = SandboxLimits(time_s=30.0)
    trivial = "def reward(ctx):\n    return ctx.rate.sum(dim=-1)\n"
    run_check(trivial, limits, bwrap)  # the first start reads torch from disk
    result: dict[str, object] = {"load_before": os.getloadavg()}
    result["startup_s"] = {"bwrap": timed(lambda: run_check(trivial, limits, bwrap), args.repeats),
                           "plain_subprocess": timed(lambda: run_check(trivial, limits, plain), args.repeats)}
    result["check_s"] = timed(lambda: run_check(HONEST, limits, bwrap), args.repeats)
    scenario = load_scenario("dist-i")
    config = PPOConfig(total_steps=1024, num_envs=16)
    with tempfile.TemporaryDirectory() as folder:
        train(scenario, bottleneck_reward, config, out_dir=Path(folder) / "run", progress=False)
        policy_file = Path(folder) / "run" / POLICY_FILE
        in_process = timed(lambda: evaluate_policy(scenario, load_policy(Path(folder) / "run"), args.eval_episodes,
                                                   1_000_000), args.repeats)
        scored = timed(lambda: score_policy(scenario.model_dump(mode="json"), policy_file, config,
                                            args.eval_episodes, 1_000_000, "bench", bwrap, 600.0), args.repeats)
    result["score_s"] = {"isolated_process": scored, "in_process": in_process, "eval_episodes": args.eval_episodes}
    result["load_after"] = os.getloadavg()
    result["cpus"] = os.cpu_count()
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
