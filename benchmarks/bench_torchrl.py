"""Steps per second of the TorchRL adapter: a TorchRL collector on ``laenet.env.torchrl.make_env`` against the
batched core alone and against Gymnasium's SyncVectorEnv of single envs; prints one JSON object.

Every configuration plays the same kind of random actions in [-1, 1]^3 (a bank of 64 action batches cycled
through) with the ``bottleneck`` reward on CPU, one torch thread, timed as ``bench_env.py`` times the core
(best and median round by process time, best by wall time).  Rows: the core's ``step``; the adapter stepped by
TorchRL's ``step_and_maybe_reset`` (what its collectors call, the automatic resets included); the adapter in a
TorchRL ``Collector`` of ``E x 16`` frames per batch (the PPO trainer's rollout length), which also stacks the
frames into one TensorDict; SyncVectorEnv of 64 single envs (its steps/s do not depend on E).  The overhead is
``1 - adapter / core``.

    python benchmarks/bench_torchrl.py [--scenario dist-i] [--seconds 0.4] [--rounds 9]
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform

import torch
from bench_env import ACTION_BANK, SYNC_SIZE, bench_core, bench_sync, timed
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.collectors import Collector

from laenet.env.torchrl import LaenetTorchRLEnv, make_env

SIZES = (1024, 4096)
FRAMES_PER_ENV = 16  # slots per env in one collector batch


class ActionBank(TensorDictModuleBase):
    """A TorchRL policy that cycles through fixed random action batches, whatever it observes, written straight
    into the TensorDict (no module wrapper's cost)."""

    def __init__(self, actions: torch.Tensor, obs_key: NestedKey, action_key: NestedKey) -> None:
        super().__init__()
        self.in_keys, self.out_keys = [obs_key], [action_key]
        self.actions, self.calls = actions, 0

    def forward(self, data: TensorDictBase) -> TensorDictBase:
        self.calls += 1
        return data.set(self.out_keys[0], self.actions[self.calls % ACTION_BANK])


def bank_policy(scenario: str, num_envs: int) -> tuple[LaenetTorchRLEnv, ActionBank]:
    env = make_env(scenario, num_envs, seed=0)
    shape = (ACTION_BANK, num_envs, *((env.num_uavs,) if env.fleet else ()), 3)
    actions = 2.0 * torch.rand(shape, generator=torch.Generator().manual_seed(0)) - 1.0
    return env, ActionBank(actions, env.observation_key, env.action_key)


def bench_adapter(scenario: str, num_envs: int, seconds: float, rounds: int) -> dict[str, float]:
    env, policy = bank_policy(scenario, num_envs)
    state = {"data": env.reset()}

    def step(_: int) -> None:
        _, state["data"] = env.step_and_maybe_reset(policy(state["data"]))

    with torch.no_grad():
        return timed(step, num_envs, seconds, rounds)


def bench_collector(scenario: str, num_envs: int, seconds: float, rounds: int) -> dict[str, float]:
    env, policy = bank_policy(scenario, num_envs)
    frames = num_envs * FRAMES_PER_ENV
    collector = Collector(env, policy, frames_per_batch=frames, total_frames=-1, auto_register_policy_transforms=False)
    batches = iter(collector)
    result = timed(lambda _: next(batches), frames, seconds, rounds)
    collector.shutdown()
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="dist-i")
    parser.add_argument("--seconds", type=float, default=0.4, help="CPU seconds per timed round")
    parser.add_argument("--rounds", type=int, default=9)
    args = parser.parse_args()
    torch.set_num_threads(1)
    logging.getLogger("torchrl").setLevel(logging.WARNING)  # its INFO lines go to stdout, where the JSON goes
    rows: dict[str, dict[str, dict[str, float]]] = {}
    for e in SIZES:
        rows[str(e)] = {
            "core": bench_core(args.scenario, e, args.seconds, args.rounds),
            "adapter_step_and_maybe_reset": bench_adapter(args.scenario, e, args.seconds, args.rounds),
            "adapter_in_collector": bench_collector(args.scenario, e, args.seconds, args.rounds),
        }
    sync = bench_sync(args.scenario, SYNC_SIZE, args.seconds, args.rounds)
    overhead = {
        f"E{e}": {
            name: round(1.0 - row[name]["steps_per_s_cpu"] / row["core"]["steps_per_s_cpu"], 3)
            for name in ("adapter_step_and_maybe_reset", "adapter_in_collector")
        }
        for e, row in rows.items()
    }
    over_sync = {
        f"collector_E{e}_over_sync_E{SYNC_SIZE}": round(
            row["adapter_in_collector"]["steps_per_s_cpu"] / sync["steps_per_s_cpu"], 1
        )
        for e, row in rows.items()
    }
    print(
        json.dumps(
            {
                "scenario": args.scenario,
                "reward": "bottleneck",
                "actions": "uniform in [-1, 1]^3",
                "frames_per_collector_batch": {str(e): e * FRAMES_PER_ENV for e in SIZES},
                "machine": {
                    "cpus": os.cpu_count(),
                    "torch_threads": torch.get_num_threads(),
                    "torch": torch.__version__,
                    "python": platform.python_version(),
                    "processor": platform.processor() or platform.machine(),
                },
                "steps_per_s": rows,
                f"sync_vector_env_E{SYNC_SIZE}": sync,
                "overhead_by_cpu_time": overhead,
                "ratios_by_cpu_time": over_sync,
                "load_average": os.getloadavg(),
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
