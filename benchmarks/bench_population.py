"""A population trained at once against its members trained one at a time, each part one JSON object
(docs/results/speed.md#a-population-trained-at-once).

    python benchmarks/bench_population.py round [--repeats 2]       # a design round of 8 candidates x 20 000 steps
    python benchmarks/bench_population.py seeds [--seeds 8]         # laenet train dist-i --seeds 0-7, default budget
    python benchmarks/bench_population.py autograd [--before REV]   # laenet train dist-i before/after autograd
    python benchmarks/bench_population.py distribution [--seeds 16] # final latencies: population vs trainer before
    python benchmarks/bench_population.py memory [--members 1 8 32 128]
    python benchmarks/bench_population.py nets [--members 8 --rows 256]   # batched products, vmap, a loop
    python benchmarks/bench_population.py profile [--members 8 --iterations 3]   # where an iteration's time goes
    python benchmarks/bench_population.py compile [--members 8 --repeats 50]   # torch.compile of a gradient step

* ``round``: the structured round of ``bench_design_round.py`` (8 rewards of the reward language on dist-i, 20 000
  steps each) trained by :class:`~laenet.design.round_training.RoundRunner` with the code of ``--before`` (today's:
  one training at a time, one and two workers) and with this tree one training at a time (``population=False``)
  and as populations (one in one process; two of four in two worker processes; one with two torch threads), each
  a fresh process that first runs a warm-up round (its one-time costs, its pool started, as in a design run
  after its first round), interleaved ``--repeats`` times; every candidate's held-out latency must be the same
  on every path of this tree.
* ``seeds``: ``laenet train dist-i --reward bottleneck --seeds 0-7`` at the default budget as one population (one
  and two torch threads) against ``--population off`` (one torch thread: today's one-at-a-time path; with two
  threads), each a fresh process, interleaved; the policy files must be the same bit for bit.
* ``autograd``: ``laenet train dist-i --reward bottleneck`` at the default budget with the code of ``--before``
  (a git revision with the hand-derived backward, extracted with ``git archive``) and with this tree, seed by
  seed, interleaved; the iteration time is the mean of ``rollout_s + update_s`` over ``metrics.csv``.  The final
  curve latencies of both sides are the distribution test at the default budget.
* ``distribution``: the design layout at 20 000 steps on ``--seeds`` seeds: the trainer of ``--before`` (each seed
  alone) against one population of all seeds with this tree; the final latencies on 100 held-out episodes are
  compared by a two-sided Mann-Whitney U test, Welch's t-test and a Kolmogorov-Smirnov test.
* ``nets``: one forward (no graph) and one forward and backward of P actors, three ways: the population's
  (batched products for the MLP, vmap for the set network), ``torch.func.vmap`` over ``functional_call``, and a
  loop over the members' modules.
* ``profile``: cProfile over ``--iterations`` iterations of a population of ``--members`` (dist-i, the design round's
  layout, one torch thread) after one unprofiled iteration: the seconds of the rollout, the update and autograd's
  backward inside it, and the functions of largest own time (cProfile's overhead included); then one more
  update under ``torch.profiler``: the operators of largest own time, and the share of the batched matrix
  products (``baddbmm`` forward, ``bmm`` backward) with their floating-point rate.
* ``compile``: one gradient step of the PPO loss (forward, loss, autograd's backward) of a population of
  ``--members`` on a minibatch of its first rollout, eager against the loss compiled by ``torch.compile``
  (Inductor's default mode), for the MLP in the design round's layout (dist-i) and the set network in the
  default layout at K = 4, N = 16: the seconds of the first compiled call (the compilation) and the median
  milliseconds of ``--repeats`` steps each way, interleaved; the compiled gradient must agree with the eager
  one to 1e-4.
* ``memory``: the peak resident memory of a process that builds a population of P members (dist-i, the design
  round's layout) and trains it two iterations, a fresh process per P, with the seconds per iteration.

Wall times on a shared machine move with its load: every part reports the load averages at its start and end.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import scipy.stats

REPO = Path(__file__).resolve().parents[1]
BEFORE = "7675984"  # the last revision with the hand-derived backward (rl/fast_grad.py)


def machine() -> str:
    names = [
        line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines() if "model name" in line
    ]
    return f"{names[0] if names else platform.machine()}, {os.cpu_count()} cores"


def mean_ci(values: list[float]) -> dict[str, float]:
    """Mean and 95 % Student-t half width."""
    array = np.asarray(values, dtype=np.float64)
    half = (
        float(scipy.stats.t.ppf(0.975, len(array) - 1) * array.std(ddof=1) / np.sqrt(len(array)))
        if len(array) > 1
        else 0.0
    )
    return {"mean": float(array.mean()), "ci95": half, "n": len(array)}


def header(part: str) -> dict[str, Any]:
    import torch

    return {
        "benchmark": f"population_{part}",
        "machine": machine(),
        "torch": torch.__version__,
        "load_at_start": os.getloadavg(),
    }


def extracted(revision: str, folder: Path) -> Path:
    """The ``src`` folder of ``revision`` of the repository (``LAENET_REPO``, default this script's), extracted
    into ``folder`` with its benchmarks."""
    command = ["git", "-C", os.environ.get("LAENET_REPO", str(REPO)), "archive", revision, "src", "benchmarks"]
    archive = subprocess.run(command, check=True, capture_output=True)
    subprocess.run(["tar", "-x", "-C", str(folder)], input=archive.stdout, check=True)
    return folder / "src"


def laenet(args: list[str], src: Path | None = None, threads: int = 1) -> float:
    """Run ``laenet ARGS`` in a fresh process (the code of ``src``, default this tree); its wall seconds."""
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    if src is not None:
        env["PYTHONPATH"] = str(src)
    began = time.perf_counter()
    subprocess.run(
        [sys.executable, "-c", "from laenet.cli import main; main()", *args, "--threads", str(threads), "--quiet"],
        check=True,
        env=env,
        stdout=subprocess.DEVNULL,
    )
    return time.perf_counter() - began


def metrics(run_dir: Path) -> list[dict[str, str]]:
    with (run_dir / "metrics.csv").open() as handle:
        return list(csv.DictReader(handle))


def two_samples(a: list[float], b: list[float]) -> dict[str, Any]:
    """Whether two samples of final latencies have one distribution: three two-sided tests."""
    return {
        "a": mean_ci(a),
        "b": mean_ci(b),
        "mann_whitney_p": float(scipy.stats.mannwhitneyu(a, b, alternative="two-sided").pvalue),
        "welch_t_p": float(scipy.stats.ttest_ind(a, b, equal_var=False).pvalue),
        "ks_p": float(scipy.stats.ks_2samp(a, b).pvalue),
    }


# ------------------------------------------------------------------------------------------------- parts
ROUND_SCRIPT = """
import inspect, json, sys, tempfile, time
from pathlib import Path
import torch
sys.path.insert(0, sys.argv[1])
from bench_design_round import answers, structured_jobs
from laenet.design.config import EvaluationConfig
from laenet.design.round_training import RoundRunner
from laenet.model.reward_language import spec_of
from laenet.model.scenario import load_scenario
candidates, steps, workers, population, threads = (int(a) for a in sys.argv[2:7])
torch.set_num_threads(1)
scenario = load_scenario("dist-i").model_dump(mode="json")
texts = [json.dumps(spec_of(a).to_json()) for a in answers(candidates)]
kwargs = {"population": bool(population)} if "population" in inspect.signature(RoundRunner).parameters else {}
runner = RoundRunner(workers, **kwargs)
with tempfile.TemporaryDirectory() as folder:
    warm = structured_jobs(texts[:2], scenario, EvaluationConfig(train_steps=2048), Path(folder) / "warm")
    runner.run(warm, lambda outcome: None)  # one-time costs: torch._dynamo, the pool
    jobs = structured_jobs(texts, scenario, EvaluationConfig(train_steps=steps), Path(folder) / "round")
    torch.set_num_threads(threads)
    began = time.perf_counter()
    outcomes = runner.run(jobs, lambda outcome: None)
    seconds = time.perf_counter() - began
    runner.close()
print(json.dumps({"seconds": seconds, "latency_s": {k: o.latency_s for k, o in sorted(outcomes.items())}}))
"""


def part_round(args: argparse.Namespace) -> dict[str, Any]:
    report = header("round") | {"candidates": args.candidates, "train_steps": args.train_steps, "before": args.before}
    # (code: None this tree, else --before; workers; population; torch threads)
    variants: dict[str, tuple[str | None, int, int, int]] = {
        f"today ({args.before}), 1 worker": (args.before, 1, 0, 1),
        f"today ({args.before}), 2 workers": (args.before, 2, 0, 1),
        "one at a time, 1 worker": (None, 1, 0, 1),
        "one at a time, 2 workers": (None, 2, 0, 1),
        "population, 1 worker": (None, 1, 1, 1),
        "population, 1 worker, 2 threads": (None, 1, 1, 2),
        "populations, 2 workers": (None, 2, 1, 1),
    }
    seconds: dict[str, list[float]] = {name: [] for name in variants}
    latencies: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="laenet-bench-population-") as folder:
        old = extracted(args.before, Path(folder))
        for _ in range(args.repeats):
            for name, (code, workers, population, threads) in variants.items():
                env = {**os.environ, "OMP_NUM_THREADS": "1"} | ({"PYTHONPATH": str(old)} if code else {})
                numbers = [args.candidates, args.train_steps, workers, population, threads]
                done = subprocess.run(
                    [
                        sys.executable,
                        "-c",
                        ROUND_SCRIPT,
                        str((old.parent if code else REPO) / "benchmarks"),
                        *map(str, numbers),
                    ],
                    check=True,
                    capture_output=True,
                    text=True,
                    env=env,
                )
                result = json.loads(done.stdout.strip().splitlines()[-1])
                seconds[name].append(result["seconds"])
                latencies[name] = result["latency_s"]
    today = min(statistics.fmean(seconds[n]) for n in seconds if n.startswith("today"))
    report["seconds"] = {
        name: {"runs": [round(s, 2) for s in values], **mean_ci(values)} for name, values in seconds.items()
    }
    report["speedup_over_best_today"] = {name: round(today / statistics.fmean(v), 2) for name, v in seconds.items()}
    now = {name: v for name, v in latencies.items() if not name.startswith("today")}
    report["same_latency_on_every_path_of_this_tree"] = len({json.dumps(v) for v in now.values()}) == 1
    report["latency_s"] = latencies
    report["load_at_end"] = os.getloadavg()
    return report


def part_seeds(args: argparse.Namespace) -> dict[str, Any]:
    seeds = f"0-{args.seeds - 1}"
    base = ["train", "dist-i", "--reward", "bottleneck", "--seeds", seeds]
    if args.steps is not None:
        base += ["--steps", str(args.steps)]
    variants = {
        "one at a time, 1 thread": (["--population", "off"], 1),
        "population, 1 thread": ([], 1),
        "one at a time, 2 threads": (["--population", "off"], 2),
        "population, 2 threads": ([], 2),
    }
    report = header("seeds") | {"command": "laenet " + " ".join(base), "seeds": args.seeds}
    seconds: dict[str, list[float]] = {name: [] for name in variants}
    same = True
    with tempfile.TemporaryDirectory(prefix="laenet-bench-population-") as folder:
        for repeat in range(args.repeats):
            for name, (extra, threads) in variants.items():
                out = Path(folder) / f"{repeat}-{name.replace(' ', '_').replace(',', '')}"
                seconds[name].append(laenet([*base, *extra, "--out", str(out)], threads=threads))
            policies = {
                name: [
                    (
                        Path(folder) / f"{repeat}-{name.replace(' ', '_').replace(',', '')}" / f"seed-{s}" / "policy.pt"
                    ).read_bytes()
                    for s in range(args.seeds)
                ]
                for name in variants
                if variants[name][1] == 1
            }
            same = same and len({tuple(p) for p in policies.values()}) == 1
    report["seconds"] = {
        name: {"runs": [round(s, 2) for s in values], **mean_ci(values)} for name, values in seconds.items()
    }
    sequential = statistics.fmean(seconds["one at a time, 1 thread"])
    report["speedup_over_one_at_a_time_1_thread"] = {
        name: round(sequential / statistics.fmean(values), 2) for name, values in seconds.items()
    }
    report["same_policies_one_thread"] = same
    report["load_at_end"] = os.getloadavg()
    return report


def part_autograd(args: argparse.Namespace) -> dict[str, Any]:
    report = header("autograd") | {"before": args.before, "seeds": args.seeds}
    iteration = {"before": [], "after": []}
    wall = {"before": [], "after": []}
    final = {"before": [], "after": []}
    with tempfile.TemporaryDirectory(prefix="laenet-bench-autograd-") as folder:
        old = extracted(args.before, Path(folder))
        for seed in range(args.seeds):
            for side, src in (("before", old), ("after", None)):
                out = Path(folder) / f"{side}-{seed}"
                command = ["train", "dist-i", "--reward", "bottleneck", "--seed", str(seed), "--out", str(out)]
                if args.steps is not None:
                    command += ["--steps", str(args.steps)]
                wall[side].append(laenet(command, src))
                rows = [r for r in metrics(out) if r.get("update_s")]
                iteration[side].append(statistics.fmean(float(r["rollout_s"]) + float(r["update_s"]) for r in rows))
                final[side].append(float([r for r in metrics(out) if r.get("eval_latency_s")][-1]["eval_latency_s"]))
    report["iteration_s"] = {side: mean_ci(v) for side, v in iteration.items()}
    report["iteration_s_per_seed"] = iteration
    report["after_over_before"] = statistics.fmean(iteration["after"]) / statistics.fmean(iteration["before"])
    report["wall_s"] = {side: mean_ci(v) for side, v in wall.items()}
    report["final_curve_latency"] = two_samples(final["before"], final["after"])
    report["final_curve_latency_per_seed"] = final
    report["load_at_end"] = os.getloadavg()
    return report


DISTRIBUTION_SCRIPT = """
import json, sys, torch
torch.set_num_threads(1)
from laenet.design.config import EvaluationConfig
from laenet.env.evaluation import evaluate_policy
from laenet.model.rewards import bottleneck_reward
from laenet.model.scenario import load_scenario
from laenet.rl.config import PPOConfig
from laenet.rl import trainer
seeds, steps = json.loads(sys.argv[1]), int(sys.argv[2])
scenario = load_scenario("dist-i")
config = EvaluationConfig(train_steps=steps).ppo_config(0)
if hasattr(trainer, "train_population"):
    members = [trainer.Member(bottleneck_reward, s) for s in seeds]
    policies = [r.policy for r in trainer.train_population(scenario, members, config, progress=False)]
else:
    policies = [trainer.train(scenario, bottleneck_reward, PPOConfig.from_dict({**config.to_dict(), "seed": s}),
                              progress=False).policy for s in seeds]
print(json.dumps([evaluate_policy(scenario, p, 100, 1_000_000).latency_mean_s for p in policies]))
"""


def part_distribution(args: argparse.Namespace) -> dict[str, Any]:
    report = header("distribution") | {"before": args.before, "seeds": args.seeds, "train_steps": args.train_steps}
    seeds = list(range(args.seeds))
    with tempfile.TemporaryDirectory(prefix="laenet-bench-distribution-") as folder:
        old = extracted(args.before, Path(folder))
        latencies = {}
        for side, src in (("before_one_at_a_time", old), ("population", None)):
            env = {**os.environ, "OMP_NUM_THREADS": "1"} | ({"PYTHONPATH": str(src)} if src else {})
            done = subprocess.run(
                [sys.executable, "-c", DISTRIBUTION_SCRIPT, json.dumps(seeds), str(args.train_steps)],
                check=True,
                capture_output=True,
                text=True,
                env=env,
            )
            latencies[side] = json.loads(done.stdout.strip().splitlines()[-1])
    report["heldout_latency"] = two_samples(latencies["before_one_at_a_time"], latencies["population"])
    report["heldout_latency_per_seed"] = latencies
    report["load_at_end"] = os.getloadavg()
    return report


MEMORY_SCRIPT = """
import json, resource, sys, time, torch
torch.set_num_threads(1)
from laenet.design.config import EvaluationConfig
from laenet.model.rewards import bottleneck_reward
from laenet.model.scenario import load_scenario
from laenet.rl.ppo import PPOTrainer
from laenet.rl.rollout import Member
members = int(sys.argv[1])
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
config = EvaluationConfig(train_steps=20_000).ppo_config(0)
population = [Member(bottleneck_reward, s) for s in range(members)]
trainer = PPOTrainer(load_scenario("dist-i"), None, config, members=population)
trainer.run_iteration()
began = time.perf_counter()
trainer.run_iteration()
seconds = time.perf_counter() - began
print(json.dumps({"members": members, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "rss_after_import_mb": before / 1024, "iteration_s": seconds,
                  "steps_per_s": members * config.batch_size / seconds}))
"""


def part_memory(args: argparse.Namespace) -> dict[str, Any]:
    report = header("memory") | {"layout": "dist-i, design round layout (32 envs x 64 slots per member)"}
    rows = []
    for members in args.members:
        done = subprocess.run(
            [sys.executable, "-c", MEMORY_SCRIPT, str(members)],
            check=True,
            capture_output=True,
            text=True,
            env={**os.environ, "OMP_NUM_THREADS": "1"},
        )
        rows.append(json.loads(done.stdout.strip().splitlines()[-1]))
    report["points"] = rows
    report["load_at_end"] = os.getloadavg()
    return report


def part_nets(args: argparse.Namespace) -> dict[str, Any]:
    """Forward (no graph) and forward + backward of P members' actors three ways (:func:`time_nets`)."""
    import torch

    torch.set_num_threads(1)
    report = header("nets") | {"members": args.members, "rows": args.rows, "repeats": args.repeats}
    report["points"] = [time_nets(net, args.members, args.rows, args.repeats) for net in ("mlp", "set")]
    report["load_at_end"] = os.getloadavg()
    return report


def time_nets(net: str, members: int, rows: int, repeats: int) -> dict[str, Any]:
    """The population's forward (batched products for the MLP, vmap for the set network), torch.func.vmap over
    functional_call of one member's module, and a loop over the members' modules: median milliseconds of
    ``repeats`` interleaved timings."""
    import torch
    from torch.func import functional_call, stack_module_state, vmap

    from laenet.env.core import BatchedUAVEnv
    from laenet.experiments.fleet import fleet_scenario
    from laenet.rl.agent import Agent
    from laenet.rl.population import PopulationAgent
    from laenet.rl.set_agent import SetAgent, SetLayout

    layout = None
    if net == "mlp":
        agents: list[Any] = [Agent(29, 3, 64, seed=s) for s in range(members)]
        x = torch.randn(members, rows, 29)
    else:
        env = BatchedUAVEnv(fleet_scenario(2, 8), rows // 2, seed=0)
        layout = SetLayout.of(env)
        agents = [SetAgent(layout, 3, 32, -1.0, seed=s) for s in range(members)]
        x = env.reset().float().reshape(1, rows, -1).expand(members, -1, -1).contiguous()
    population = PopulationAgent(agents)
    stacked, _ = stack_module_state(agents)
    actor = {k.removeprefix("actor_mean."): v for k, v in stacked.items() if k.startswith("actor_mean.")}
    module = agents[0].actor_mean

    def member(p: dict[str, torch.Tensor], own: torch.Tensor) -> torch.Tensor:
        return functional_call(module, p, (own,) if layout is None else (own, layout))

    ways = {
        "population": lambda grad: population.action_mean(x, population.parameters(grad)),
        "vmap": lambda grad: vmap(member)(actor if grad else {k: v.detach() for k, v in actor.items()}, x),
        "loop": lambda grad: torch.stack([a.action_mean(x[m]) for m, a in enumerate(agents)]),
    }
    times: dict[str, dict[str, list[float]]] = {way: {"forward": [], "backward": []} for way in ways}
    for _ in range(repeats):
        for way, call in ways.items():
            with torch.no_grad():
                began = time.perf_counter()
                call(False)
                times[way]["forward"].append(time.perf_counter() - began)
            began = time.perf_counter()
            call(True).square().sum().backward()
            times[way]["backward"].append(time.perf_counter() - began)
    return {
        "net": net,
        **{
            f"{way}_{what}_ms": round(1e3 * statistics.median(values), 3)
            for way, parts in times.items()
            for what, values in parts.items()
        },
    }


def part_compile(args: argparse.Namespace) -> dict[str, Any]:
    import torch

    from laenet.design.config import EvaluationConfig
    from laenet.experiments.fleet import fleet_scenario
    from laenet.model.scenario import load_scenario
    from laenet.rl.config import PPOConfig

    torch.set_num_threads(1)
    report = header("compile") | {"members": args.members, "repeats": args.repeats}
    layouts = {
        "mlp, dist-i, design round layout": (load_scenario("dist-i"), EvaluationConfig().ppo_config(0)),
        "set, K = 4, N = 16, default layout": (fleet_scenario(4, 16), PPOConfig.for_net(policy_net="set")),
    }
    report["points"] = [
        {"layout": name, **time_compiled(scenario, config, args.members, args.repeats)}
        for name, (scenario, config) in layouts.items()
    ]
    report["load_at_end"] = os.getloadavg()
    return report


def time_compiled(scenario: Any, config: Any, members: int, repeats: int) -> dict[str, float]:
    """Eager against compiled gradient steps of one minibatch of ``members`` (``part_compile``)."""
    import torch

    from laenet.model.rewards import bottleneck_reward
    from laenet.rl.loss import ppo_loss
    from laenet.rl.ppo import PPOTrainer
    from laenet.rl.rollout import Member, RolloutBatch

    trainer = PPOTrainer(scenario, None, config, members=[Member(bottleneck_reward, s) for s in range(members)])
    batch = RolloutBatch(trainer.collect_rollout(), trainer.env.obs_dim, trainer.env.act_dim, trainer.num_uavs)
    generator = torch.Generator().manual_seed(0)
    order = torch.stack([torch.randperm(config.batch_size, generator=generator) for _ in range(members)])
    minibatch = batch.minibatch(order[:, : config.minibatch_size])
    agent = trainer.agent

    def loss(flat: torch.Tensor) -> torch.Tensor:
        return ppo_loss(agent, minibatch, config, agent.views(flat)).loss.sum()

    def step(fn: Any) -> torch.Tensor:
        (grad,) = torch.autograd.grad(fn(agent.flat), agent.flat)
        return grad

    compiled = torch.compile(loss)
    began = time.perf_counter()
    first = step(compiled)
    compile_s = time.perf_counter() - began
    torch.testing.assert_close(first, step(loss), rtol=1e-4, atol=1e-6)
    times: dict[str, list[float]] = {"eager": [], "compiled": []}
    for _ in range(repeats):
        for way, fn in (("eager", loss), ("compiled", compiled)):
            began = time.perf_counter()
            step(fn)
            times[way].append(time.perf_counter() - began)
    eager, fast = (1e3 * statistics.median(times[way]) for way in ("eager", "compiled"))
    return {
        "compile_s": compile_s,
        "eager_ms": eager,
        "compiled_ms": fast,
        "speed_up": eager / fast,
        "steps_to_repay_compile": compile_s / max((eager - fast) / 1e3, 1e-9),
    }


def part_profile(args: argparse.Namespace) -> dict[str, Any]:
    import cProfile
    import pstats

    import torch

    from laenet.design.config import EvaluationConfig
    from laenet.model.rewards import bottleneck_reward
    from laenet.model.scenario import load_scenario
    from laenet.rl.ppo import PPOTrainer
    from laenet.rl.rollout import Member

    torch.set_num_threads(1)
    report = header("profile") | {"members": args.members, "iterations": args.iterations}
    config = EvaluationConfig(train_steps=20_000).ppo_config(0)
    members = [Member(bottleneck_reward, s) for s in range(args.members)]
    trainer = PPOTrainer(load_scenario("dist-i"), None, config, members=members)
    trainer.run_iteration()
    profile = cProfile.Profile()
    profile.enable()
    for _ in range(args.iterations):
        trainer.run_iteration()
    profile.disable()
    stats = pstats.Stats(profile).stats  # type: ignore[attr-defined]

    def seconds(name: str, cumulative: bool) -> float:
        return sum(v[3] if cumulative else v[2] for k, v in stats.items() if k[2] == name)

    total = sum(v[2] for v in stats.values())
    report["seconds"] = {
        "total": total,
        "collect_rollout": seconds("collect_rollout", True),
        "update": seconds("update", True),
        "autograd_backward": seconds("<method 'run_backward' of 'torch._C._EngineBase' objects>", False),
    }
    top = sorted(stats.items(), key=lambda item: -item[1][2])[:12]
    report["largest_own_time"] = [
        {"function": f"{k[0]}:{k[1]}({k[2]})", "calls": v[1], "seconds": v[2]} for k, v in top
    ]
    report["update_operators"] = operator_profile(trainer, config, args.members)
    report["load_at_end"] = os.getloadavg()
    return report


def operator_profile(trainer: Any, config: Any, members: int) -> dict[str, Any]:
    """One update of ``trainer`` under ``torch.profiler``: operators by own time, and the matrix products' share
    and rate (their floating-point operations counted from the layer shapes of the MLP agent)."""
    from torch.profiler import ProfilerActivity, profile

    rollout = trainer.collect_rollout()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        trainer.update(rollout)
    events = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)
    total_us = sum(e.self_cpu_time_total for e in events)
    products_us = sum(e.self_cpu_time_total for e in events if e.key in ("aten::baddbmm", "aten::bmm", "aten::addmm"))
    # every layer of actor and critic with more than one output (one output is a product and a sum): forward
    # 2 B in out, the weight's gradient as much again, the input's too but for a first layer (its input, the
    # observation, needs none)
    weights = {n: p.shape for n, p in trainer.agent.views(trainer.agent.flat.detach()).items() if n.endswith("weight")}
    flops_per_step = sum(
        (4 if name.endswith(".0.weight") else 6) * config.minibatch_size * members * shape[1] * shape[2]
        for name, shape in weights.items()
        if shape[1] > 1
    )
    steps = config.update_epochs * config.num_minibatches
    return {
        "total_s": total_us / 1e6,
        "matrix_products_s": products_us / 1e6,
        "matrix_products_share": products_us / total_us,
        "matrix_products_gflop_per_s": flops_per_step * steps / (products_us * 1e3),
        "largest_own_time": [
            {"operator": e.key, "calls": e.count, "seconds": e.self_cpu_time_total / 1e6} for e in events[:15]
        ],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="part", required=True)
    p = sub.add_parser("round")
    p.add_argument("--before", default=BEFORE)
    p.add_argument("--candidates", type=int, default=8)
    p.add_argument("--train-steps", type=int, default=20_000)
    p.add_argument("--repeats", type=int, default=2)
    p = sub.add_parser("seeds")
    p.add_argument("--seeds", type=int, default=8)
    p.add_argument("--steps", type=int, default=None, help="default: laenet train's")
    p.add_argument("--repeats", type=int, default=1)
    p = sub.add_parser("autograd")
    p.add_argument("--before", default=BEFORE)
    p.add_argument("--seeds", type=int, default=8)
    p.add_argument("--steps", type=int, default=None, help="default: laenet train's")
    p = sub.add_parser("distribution")
    p.add_argument("--before", default=BEFORE)
    p.add_argument("--seeds", type=int, default=16)
    p.add_argument("--train-steps", type=int, default=20_000)
    p = sub.add_parser("nets")
    p.add_argument("--members", type=int, default=8)
    p.add_argument("--rows", type=int, default=256)
    p.add_argument("--repeats", type=int, default=30)
    p = sub.add_parser("memory")
    p.add_argument("--members", type=int, nargs="+", default=[1, 8, 32, 128])
    p = sub.add_parser("compile")
    p.add_argument("--members", type=int, default=8)
    p.add_argument("--repeats", type=int, default=50)
    p = sub.add_parser("profile")
    p.add_argument("--members", type=int, default=8)
    p.add_argument("--iterations", type=int, default=3)
    args = parser.parse_args()
    part = {
        "round": part_round,
        "seeds": part_seeds,
        "autograd": part_autograd,
        "distribution": part_distribution,
        "memory": part_memory,
        "nets": part_nets,
        "profile": part_profile,
        "compile": part_compile,
    }[args.part]
    print(json.dumps(part(args), indent=1))


if __name__ == "__main__":
    main()
