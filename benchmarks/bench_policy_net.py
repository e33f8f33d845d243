"""Cost of the set network against the flat MLP in laenet's PPO trainer, side by side; one JSON object.

For each scenario point ``KxN`` (``fleet-random`` with its first K UAVs and N users; ``dist-i`` by name) and
each ``--policy-net``, a trainer with the default batch layout (256 envs x 16 slots, 4 minibatches, 5 epochs)
runs ``--iterations`` PPO iterations, the nets interleaved iteration by iteration so that load from other jobs
hits both alike.  Reported per (point, net): the median over iterations of the rollout seconds (env steps plus
the policy's forward passes) and of the update seconds, both in CPU seconds of this process and in wall
seconds, the update's wall seconds of every iteration (with ``--compile`` the first one holds the compilation),
the env slots per CPU second of a whole iteration, and the parameter count.

    python benchmarks/bench_policy_net.py [--points dist-i,1x16,4x16,4x64] [--iterations 3] [--nets mlp:64,set:32]
        [--before REV --repeats 3] [--compile]

``--before REV`` times another revision's trainer (its ``src`` extracted with ``git archive`` by
``bench_population.extracted``) against this tree's:
each side a fresh process running this script, the two alternated ``--repeats`` times so that load from other
jobs hits both alike; each row then gives the median over the repeats of each side's medians, the nets of the
revision named ``NET:HIDDEN@REV``.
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
from typing import Any

import torch
from bench_population import extracted

from laenet.experiments.fleet import fleet_scenario
from laenet.model.rewards import load_reward
from laenet.model.scenario import Scenario, load_scenario
from laenet.rl import trainer as trainer_module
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
    parser.add_argument("--compile", action="store_true", help="train with PPOConfig.compile (torch.compile)")
    parser.add_argument("--before", default=None, help="a git revision whose trainer to time against this tree's")
    parser.add_argument("--repeats", type=int, default=3, help="with --before: fresh processes per side")
    args = parser.parse_args()
    if args.before:
        print(json.dumps(paired(args), indent=2))
        return
    print(json.dumps(measure(args), indent=2))


def measure(args: argparse.Namespace) -> dict[str, Any]:
    """Every (point, net) of this process's laenet, interleaved iteration by iteration."""
    torch.set_num_threads(args.threads)
    report: dict[str, Any] = {"load_at_start": os.getloadavg(), "threads": args.threads, "points": []}
    for point in args.points.split(","):
        scenario = scenario_of(point)
        nets = [tuple(spec.split(":")) for spec in args.nets.split(",")]
        trainers = {
            f"{net}:{hidden}": trainer_module.PPOTrainer(
                scenario,
                load_reward("bottleneck"),
                PPOConfig(policy_net=net, hidden=int(hidden), eval_every=10**9, compile=args.compile),
            )
            for net, hidden in nets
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
                    "update_wall_s_iterations": times[name]["update_wall_s"],
                    "slots_per_cpu_s": batch / (median["rollout_cpu_s"] + median["update_cpu_s"]),
                }
            )
    report["load_at_end"] = os.getloadavg()
    return report


def paired(args: argparse.Namespace) -> dict[str, Any]:
    """This tree against ``args.before``, each side a fresh process of this script, alternated."""
    repo = Path(__file__).resolve().parents[1]
    flags = ["--points", args.points, "--nets", args.nets, "--iterations", str(args.iterations)]
    flags += ["--threads", str(args.threads)]
    runs: dict[str, list[dict[str, Any]]] = {"": [], f"@{args.before}": []}
    loads = [os.getloadavg()]
    with tempfile.TemporaryDirectory() as tmp:
        sources = {"": repo / "src", f"@{args.before}": extracted(args.before, Path(tmp))}
        for _ in range(args.repeats):
            for tag, src in sources.items():
                env = {**os.environ, "PYTHONPATH": str(src), "OMP_NUM_THREADS": str(args.threads)}
                out = subprocess.run(
                    [sys.executable, __file__, *flags], check=True, capture_output=True, text=True, env=env
                )
                runs[tag].append(json.loads(out.stdout))
                loads.append(os.getloadavg())
    points = []
    for tag, reports in runs.items():
        for i, row in enumerate(reports[0]["points"]):
            rows = [report["points"][i] for report in reports]
            keys = [k for k, v in row.items() if isinstance(v, float)]
            points.append(
                {
                    "point": row["point"],
                    "net": row["net"] + tag,
                    "parameters": row["parameters"],
                    **{k: statistics.median(r[k] for r in rows) for k in keys},
                    "update_wall_s_runs": [r["update_wall_s"] for r in rows],
                }
            )
    return {"before": args.before, "repeats": args.repeats, "threads": args.threads, "loads": loads, "points": points}


if __name__ == "__main__":
    main()
