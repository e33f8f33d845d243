"""Environment steps per second: the batched core against Gymnasium's SyncVectorEnv of single envs.

Prints one JSON object.  Every configuration plays random actions in [-1, 1]^3 with the ``bottleneck``
reward on CPU, one torch thread, and is timed for several short rounds; each reports its best and median
round by process time (CPU seconds of this process: steadier when other jobs share the cores) and its best
round by wall-clock time.  The fleet rows play ``fleet-random`` (random layouts, re-associated every episode)
with N = 32 users and K = 4 UAVs next to its first UAV alone (K = 1, the same users): env steps/s and
UAV-steps/s (env steps times K).

    python benchmarks/bench_env.py [--scenario dist-i] [--seconds 0.4] [--rounds 9]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from laenet.env.core import BatchedUAVEnv
from laenet.env.gym_env import UAVInferenceEnv
from laenet.model.rewards import load_reward
from laenet.model.scenario import Scenario, load_scenario

CORE_SIZES = (1, 64, 1024, 4096)
SYNC_SIZE = 64
FLEET_SIZES = (1024, 4096)
FLEET_USERS = 32
ACTION_BANK = 64  # distinct random action batches cycled through


def timed(step: Callable[[int], None], num_envs: int, seconds: float, rounds: int) -> dict[str, float]:
    """Steps/s over ``rounds`` rounds of about ``seconds`` CPU seconds: best and median by process time, best
    by wall time."""
    for i in range(20):  # warm-up, past the first resets
        step(i)
    calls = 20
    start = time.process_time()
    while time.process_time() - start < 0.1 * seconds:
        step(calls)
        calls += 1
    per_round = max(1, int(calls / max(time.process_time() - start, 1e-9) * seconds))
    by_cpu, by_wall = [], []
    for _ in range(rounds):
        cpu, wall = time.process_time(), time.perf_counter()
        for i in range(per_round):
            step(i)
        by_cpu.append(num_envs * per_round / (time.process_time() - cpu))
        by_wall.append(num_envs * per_round / (time.perf_counter() - wall))
    return {
        "steps_per_s_cpu": round(max(by_cpu)),
        "steps_per_s_cpu_median": round(statistics.median(by_cpu)),
        "steps_per_s_wall": round(max(by_wall)),
        "steps_per_round": per_round,
    }


def bench_core(
    scenario_name: str, num_envs: int, seconds: float, rounds: int, dtype: torch.dtype = torch.float64
) -> dict[str, float]:
    env = BatchedUAVEnv(load_scenario(scenario_name), num_envs, reward_fn=load_reward("bottleneck"), dtype=dtype)
    gen = torch.Generator().manual_seed(0)
    actions = 2.0 * torch.rand(ACTION_BANK, num_envs, 3, generator=gen, dtype=dtype) - 1.0
    with torch.no_grad():
        return timed(lambda i: env.step(actions[i % ACTION_BANK]), num_envs, seconds, rounds)


def fleet_scenario(num_uavs: int) -> Scenario:
    """``fleet-random`` with :data:`FLEET_USERS` users and its first ``num_uavs`` UAVs."""
    data = load_scenario("fleet-random").model_dump()
    data["num_users"], data["uavs"] = FLEET_USERS, data["uavs"][:num_uavs]
    return Scenario.model_validate(data)


def bench_fleet(num_uavs: int, num_envs: int, seconds: float, rounds: int) -> dict[str, float]:
    env = BatchedUAVEnv(fleet_scenario(num_uavs), num_envs, reward_fn=load_reward("bottleneck"))
    gen = torch.Generator().manual_seed(0)
    actions = 2.0 * torch.rand(ACTION_BANK, num_envs, num_uavs, 3, generator=gen, dtype=torch.float64) - 1.0
    with torch.no_grad():
        result = timed(lambda i: env.step(actions[i % ACTION_BANK]), num_envs, seconds, rounds)
    return {**result, "uav_steps_per_s_cpu": result["steps_per_s_cpu"] * num_uavs}


def bench_sync(scenario_name: str, num_envs: int, seconds: float, rounds: int) -> dict[str, float]:
    scenario = load_scenario(scenario_name)
    envs = SyncVectorEnv(
        [lambda: UAVInferenceEnv(scenario) for _ in range(num_envs)], autoreset_mode=AutoresetMode.SAME_STEP
    )
    envs.reset(seed=0)
    actions = np.random.default_rng(0).uniform(-1.0, 1.0, size=(ACTION_BANK, num_envs, 3)).astype(np.float32)
    return timed(lambda i: envs.step(actions[i % ACTION_BANK]), num_envs, seconds, rounds)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="dist-i")
    parser.add_argument("--seconds", type=float, default=0.4, help="CPU seconds per timed round")
    parser.add_argument("--rounds", type=int, default=9)
    args = parser.parse_args()
    torch.set_num_threads(1)
    core = {str(e): bench_core(args.scenario, e, args.seconds, args.rounds) for e in CORE_SIZES}
    core32 = {str(e): bench_core(args.scenario, e, args.seconds, args.rounds, torch.float32) for e in (1024, 4096)}
    sync = bench_sync(args.scenario, SYNC_SIZE, args.seconds, args.rounds)
    fleet = {
        f"K{k}_N{FLEET_USERS}_E{e}": bench_fleet(k, e, args.seconds, args.rounds) for e in FLEET_SIZES for k in (1, 4)
    }
    ratios = {
        f"core_E{e}_over_sync_E{SYNC_SIZE}": round(core[str(e)]["steps_per_s_cpu"] / sync["steps_per_s_cpu"], 1)
        for e in CORE_SIZES
    }  # best rounds by process time
    ratios32 = {
        f"core_float32_E{e}_over_sync_E{SYNC_SIZE}": round(
            core32[str(e)]["steps_per_s_cpu"] / sync["steps_per_s_cpu"], 1
        )
        for e in (1024, 4096)
    }
    print(
        json.dumps(
            {
                "scenario": args.scenario,
                "reward": "bottleneck",
                "actions": "uniform in [-1, 1]^3",
                "machine": {
                    "cpus": os.cpu_count(),
                    "torch_threads": torch.get_num_threads(),
                    "torch": torch.__version__,
                    "python": platform.python_version(),
                    "processor": platform.processor() or platform.machine(),
                },
                "core_float64": core,
                "core_float32": core32,
                f"sync_vector_env_E{SYNC_SIZE}": sync,
                "ratios_by_cpu_time": ratios,
                "ratios_float32_by_cpu_time": ratios32,
                "fleet_random_float64": fleet,
                "targets": {
                    "core_E1024_over_sync_E64_at_least_100": ratios[f"core_E1024_over_sync_E{SYNC_SIZE}"] >= 100,
                    "core_E1024_at_least_1e6_steps_per_s": core["1024"]["steps_per_s_cpu"] >= 1e6,
                    "core_float32_E1024_at_least_1e6_steps_per_s": core32["1024"]["steps_per_s_cpu"] >= 1e6,
                    "core_float32_E4096_at_least_3e6_steps_per_s": core32["4096"]["steps_per_s_cpu"] >= 3e6,
                },
                "load_average": os.getloadavg(),
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
