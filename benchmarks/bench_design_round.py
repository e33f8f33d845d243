"""Wall time of one reward-design round: K candidates as code answers against the same K as structured ones.

The same K rewards (the bottleneck reward, eq. 44 and variants of both, written in laenet's reward language)
go through a round twice: as code answers (the Python that ``render`` writes, fenced like an LLM answer:
checked in isolated children, each trained in an isolated child and scored by a fresh isolated process, the
path of ``design-reward --answer code``) and as structured answers (parsed and built in this process, trained
and scored by :class:`laenet.design.round_training.RoundRunner`, the path of ``--answer structured``), with
the same number of workers.  The structured round runs twice with the same runner: the first round of a
design run, which pays the process's one-time costs (importing ``torch._dynamo``, which torch's optimiser
does at its first use), and the next one, which does not (a code candidate's children pay them every time).
It prints one JSON object: the wall times, their ratios, each candidate's latency on both paths (the same
held-out episodes; ``same_latency`` also covers the second structured round), and the load average at the end.

    python benchmarks/bench_design_round.py [--candidates 8] [--train-steps 20000] [--workers 2]

With ``--profile`` it runs only the structured round, in this process under cProfile, and prints where its
time goes instead: PPO's rollouts and updates, the evaluations of the latency curve during training, the
held-out scoring, the run folder's files (each written with an fsync) and the rest.
"""

from __future__ import annotations

import argparse
import cProfile
import inspect
import json
import os
import platform
import pstats
import tempfile
import time
from pathlib import Path

import torch

from laenet.design.config import EvaluationConfig
from laenet.design.evaluation import LocalRunner, TrainingJob
from laenet.design.round_training import RoundRunner
from laenet.design.sandbox.check import check_responses, default_isolation
from laenet.design.sandbox.limits import SandboxLimits
from laenet.env.evaluation import evaluate_policy
from laenet.files import atomic_write_bytes
from laenet.model.reward_language import parse_answer, render, risk_aware_answer, spec_of
from laenet.model.scenario import load_scenario
from laenet.rl.ppo import PPOTrainer
from laenet.rl.trainer import train_population


def structured_jobs(texts: list[str], scenario_json: dict, config: EvaluationConfig, folder: Path) -> list[TrainingJob]:
    """The trainings of a round of structured answers (parsed here, as the loop does)."""
    parsed = [parse_answer(text) for text in texts]
    assert all(p.spec is not None for p in parsed)
    return [
        TrainingJob(
            key=f"c{i}/s0",
            candidate=f"c{i}",
            seed=0,
            reward=f"c{i}.py:reward",
            scenario=scenario_json,
            config=config,
            spec=p.spec.to_json(),
            run_dir=str(folder / f"run{i}"),
        )
        for i, p in enumerate(parsed)
        if p.spec is not None
    ]


def answers(k: int) -> list[dict]:
    """K distinct structured answers: the bottleneck reward, eq. 44 and their variants."""
    out = []
    for i in range(k):
        if i % 2 == 0:
            out.append(
                {
                    "reasoning": f"variant {i}",
                    "terms": [
                        {
                            "name": "max_backlog",
                            "weight": -1.0 - 0.25 * i,
                            "field": "backlog_after",
                            "unit": "mbit",
                            "transforms": [],
                            "reduce": "max",
                            "q": 0.75,
                        },
                        {
                            "name": "approach",
                            "weight": 0.02 * i,
                            "field": "dist_decrease",
                            "unit": "none",
                            "transforms": [],
                            "reduce": "worst",
                            "q": 0.75,
                        },
                    ][: 1 + (i > 0)],
                }
            )
        else:
            out.append(risk_aware_answer(q=(0.5, 0.75, 1.0)[i % 3], mu=0.25 * (1 + i % 4), gamma_d=0.05 * (1 + i % 3)))
    return out


# the parts --profile reports, by their code objects (cumulative time); "held-out scoring" is the calls of
# evaluate_policy that are not the curve's (PPOTrainer.evaluate)
PROFILED = {
    "trainings (laenet.rl.trainer.train_population)": train_population,
    "PPO rollouts": PPOTrainer.collect_rollout,
    "PPO updates": PPOTrainer.update,
    "latency curve (evaluations during training)": PPOTrainer.evaluate,
    "every evaluate_policy": evaluate_policy,
    "run folder files (atomic writes, fsync)": atomic_write_bytes,
    "checkpoint snapshots (member state copies)": PPOTrainer.member_states,
    "the optimiser's first import of torch._dynamo": torch.optim.Optimizer.__init__,
}


def profile_structured(jobs: list[TrainingJob]) -> dict[str, float]:
    """Seconds of the structured round (one worker, this process) in each part of :data:`PROFILED`."""
    profiler = cProfile.Profile()
    started = time.perf_counter()
    profiler.enable()
    RoundRunner(1).run(jobs, lambda outcome: None)
    profiler.disable()
    total = time.perf_counter() - started
    stats = pstats.Stats(profiler).stats  # type: ignore[attr-defined]  # the raw table: (file, line, name) -> times
    parts = {"round (wall)": total}
    for label, function in PROFILED.items():
        code = inspect.unwrap(function).__code__
        parts[label] = sum(
            row[3] for key, row in stats.items() if key == (code.co_filename, code.co_firstlineno, code.co_name)
        )
    parts["held-out scoring"] = parts["every evaluate_policy"] - parts["latency curve (evaluations during training)"]
    return {k: round(v, 3) for k, v in parts.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="dist-i")
    parser.add_argument("--candidates", type=int, default=8)
    parser.add_argument("--train-steps", type=int, default=20_000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--profile", action="store_true", help="profile the structured round instead")
    args = parser.parse_args()
    torch.set_num_threads(1)
    scenario = load_scenario(args.scenario)
    config = EvaluationConfig(train_steps=args.train_steps)
    specs = [spec_of(a) for a in answers(args.candidates)]
    texts = [json.dumps(s.to_json()) for s in specs]
    codes = [f"Reasoning.\n\n```python\n{render(s)}```\n" for s in specs]
    scenario_json = scenario.model_dump(mode="json")
    if args.profile:
        with tempfile.TemporaryDirectory(prefix="laenet-bench-round-") as folder:
            parts = profile_structured(structured_jobs(texts, scenario_json, config, Path(folder)))
        print(
            json.dumps(
                {
                    "benchmark": "design_round_profile",
                    "candidates": args.candidates,
                    "train_steps": args.train_steps,
                    "seconds": parts,
                    "load_average": os.getloadavg(),
                },
                indent=1,
            )
        )
        return
    isolation = default_isolation()
    limits = SandboxLimits(num_users=scenario.num_users_per_episode)
    with tempfile.TemporaryDirectory(prefix="laenet-bench-round-") as folder:
        base = Path(folder)
        started = time.perf_counter()
        verdicts = check_responses(codes, limits, args.workers, isolation)
        assert all(v.ok for v in verdicts), [v.reason for v in verdicts if not v.ok]
        jobs = []
        for i, verdict in enumerate(verdicts):
            file = base / "code" / f"c{i}.py"
            file.parent.mkdir(parents=True, exist_ok=True)
            file.write_text(verdict.code, encoding="utf-8")
            jobs.append(
                TrainingJob(
                    key=f"c{i}/s0",
                    candidate=f"c{i}",
                    seed=0,
                    reward=f"{file}:reward",
                    scenario=scenario_json,
                    config=config,
                    code=verdict.code,
                    run_dir=str(base / "code" / f"run{i}"),
                )
            )
        code_outcomes = LocalRunner(args.workers, isolation).run(jobs, lambda outcome: None)
        code_s = time.perf_counter() - started

        # the first structured round of a design run, then the next one (the same runner, as in the loop: the
        # process and its pool have paid their one-time costs, e.g. torch._dynamo, imported by the first optimiser)
        runner = RoundRunner(args.workers)
        structured_s, outcomes = [], []
        try:
            for round_index in range(2):
                started = time.perf_counter()
                jobs = structured_jobs(texts, scenario_json, config, base / f"structured{round_index}")
                outcomes.append(runner.run(jobs, lambda outcome: None))
                structured_s.append(time.perf_counter() - started)
        finally:
            runner.close()
    latencies = {
        key: {"code": code_outcomes[key].latency_s, "structured": outcomes[0][key].latency_s}
        for key in sorted(code_outcomes)
    }
    print(
        json.dumps(
            {
                "benchmark": "design_round",
                "scenario": args.scenario,
                "candidates": args.candidates,
                "train_steps": args.train_steps,
                "workers": args.workers,
                "machine": platform.machine(),
                "code_round_s": round(code_s, 2),
                "structured_round_s": round(structured_s[0], 2),
                "ratio": round(code_s / structured_s[0], 2),
                "structured_next_round_s": round(structured_s[1], 2),
                "ratio_next_round": round(code_s / structured_s[1], 2),
                "load_average": os.getloadavg(),
                "same_latency": all(v["code"] == v["structured"] for v in latencies.values())
                and all(outcomes[1][key].latency_s == v["structured"] for key, v in latencies.items()),
                "latency_s": latencies,
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
