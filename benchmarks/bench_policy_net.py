"""Cost of the set network against the flat MLP in laenet's PPO trainer, side by side; one JSON object.

For each scenario point ``KxN`` (``fleet-random`` with its first K UAVs and N users; ``dist-i`` by name) and
each ``--policy-net``, a trainer with the default batch layout (256 envs x 16 slots, 4 minibatches, 5 epochs)
runs ``--iterations`` PPO iterations, the nets interleaved iteration by iteration so that load from other jobs
hits both alike.  Reported per (point, net): the median over iterations of the rollout seconds (env steps plus
the policy's forward passes) and of the update seconds, both in CPU seconds of this process and in wall
seconds, the env slots per CPU second of a whole iteration, and the parameter count.

    python benchmarks/bench_policy_net.py [--points dist-i,1x16,4x16,4x64] [--iterations 3] [--hidden 64 32]
        [--baseline OLD/src/laenet/rl/trainer.py]

``--baseline`` runs another version's trainer module (e.g. ``git show REF:src/laenet/rl/trainer.py > old.py``)
beside this one's, in the same process and interleaved the same way, as nets named ``NET:HIDDEN@baseline``: old
and new side by side under the same load.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import statistics
import sys
import time
from types import ModuleType
from typing import Any

import torch

from laenet.experiments.fleet import fleet_scenario
from laenet.model.rewards import load_reward
from laenet.model.scenario import Scenario, load_scenario
from laenet.rl import trainer as this_trainer
from laenet.rl.config import PPOConfig


def parameter_count(trainer: Any) -> int:
    """One member's parameters: a population trainer's row of stacked weights, or an older trainer's module."""
    agent = trainer.agent
    return int(agent.flat.shape[1]) if hasattr(agent, "flat") else sum(p.numel() for p in agent.parameters())


def scenario_of(point: str) -> Scenario:
    if "x" in point and point.replace("x", "").isdigit():
        k, n = (int(v) for v in point.split("x"))
        return fleet_scenario(k, n)
    return load_scenario(point)


def load_baseline(path: str) -> ModuleType:
    """The trainer module in ``path``, importing the rest of laenet from this tree."""
    spec = importlib.util.spec_from_file_location("baseline_ppo", path)
    if spec is None or spec.loader is None:
        raise SystemExit(f"--baseline: cannot load {path}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def timed(call: Any) -> tuple[Any, float, float]:
    c0, w0 = time.process_time(), time.perf_counter()
    out = call()
    return out, time.process_time() - c0, time.perf_counter() - w0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--points", default="dist-i,1x16,4x16,4x64")
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--nets", default="mlp:64,set:64,set:32", help="NET:HIDDEN pairs")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--baseline", default=None, help="another version's rl/trainer.py, run beside this one's")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    versions = {"": this_trainer, **({"@baseline": load_baseline(args.baseline)} if args.baseline else {})}
    report: dict[str, Any] = {"load_at_start": os.getloadavg(), "threads": args.threads, "points": []}
    for point in args.points.split(","):
        scenario = scenario_of(point)
        nets = [tuple(spec.split(":")) for spec in args.nets.split(",")]
        trainers = {
            f"{net}:{hidden}{tag}": module.PPOTrainer(
                scenario, load_reward("bottleneck"), PPOConfig(policy_net=net, hidden=int(hidden), eval_every=10**9)
            )
            for net, hidden in nets
            for tag, module in versions.items()
        }
        times: dict[str, dict[str, list[float]]] = {
            name: {"rollout_cpu_s": [], "rollout_wall_s": [], "update_cpu_s": [], "update_wall_s": []}
            for name in trainers
        }
        for _ in range(args.iterations):
            for name, trainer in trainers.items():
                rollout, cpu, wall = timed(trainer.collect_rollout)
                times[name]["rollout_cpu_s"].append(cpu)
                times[name]["rollout_wall_s"].append(wall)
                _, cpu, wall = timed(lambda: trainer.update(rollout))  # noqa: B023 (called at once)
                times[name]["update_cpu_s"].append(cpu)
                times[name]["update_wall_s"].append(wall)
        for name, trainer in trainers.items():
            median = {key: statistics.median(values) for key, values in times[name].items()}
            batch = trainer.config.batch_size
            report["points"].append(
                {
                    "point": point,
                    "net": name,
                    "parameters": parameter_count(trainer),
                    **median,
                    "slots_per_cpu_s": batch / (median["rollout_cpu_s"] + median["update_cpu_s"]),
                }
            )
    report["load_at_end"] = os.getloadavg()
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
