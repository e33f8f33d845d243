"""Wall time of one reward-design round: K candidates as code answers against the same K as structured ones.

The same K rewards (the bottleneck reward, eq. 44 and variants of both, written in laenet's reward language)
go through a round twice: as code answers (the Python that ``render`` writes, fenced like an LLM answer:
checked in isolated children, each trained in an isolated child and scored by a fresh isolated process, the
path of ``design-reward --answer code``) and as structured answers (parsed and built in this process, trained
and scored by :class:`laenet.design.round_training.RoundRunner`, the path of ``--answer structured``), with
the same number of workers.  It prints one JSON object: both wall times, their ratio, and each candidate's
latency on both paths (the same held-out episodes), and the load average at the end.

    python benchmarks/bench_design_round.py [--candidates 8] [--train-steps 20000] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import torch

from laenet.design.evaluation import EvaluationConfig, LocalRunner, TrainingJob
from laenet.design.reward_language import parse_answer, render, risk_aware_answer, spec_of
from laenet.design.round_training import RoundRunner
from laenet.design.sandbox import SandboxLimits, check_responses, default_isolation
from laenet.scenario import load_scenario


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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="dist-i")
    parser.add_argument("--candidates", type=int, default=8)
    parser.add_argument("--train-steps", type=int, default=20_000)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(1)
    scenario = load_scenario(args.scenario)
    config = EvaluationConfig(train_steps=args.train_steps)
    specs = [spec_of(a) for a in answers(args.candidates)]
    texts = [json.dumps(s.to_json()) for s in specs]
    codes = [f"Reasoning.\n\n```python\n{render(s)}```\n" for s in specs]
    scenario_json = scenario.model_dump(mode="json")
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

        started = time.perf_counter()
        parsed = [parse_answer(text) for text in texts]
        assert all(p.spec is not None for p in parsed)
        jobs = [
            TrainingJob(
                key=f"c{i}/s0",
                candidate=f"c{i}",
                seed=0,
                reward=f"c{i}.py:reward",
                scenario=scenario_json,
                config=config,
                spec=p.spec.to_json(),
                run_dir=str(base / "structured" / f"run{i}"),
            )
            for i, p in enumerate(parsed)
            if p.spec is not None
        ]
        runner = RoundRunner(args.workers)
        try:
            structured_outcomes = runner.run(jobs, lambda outcome: None)
        finally:
            runner.close()
        structured_s = time.perf_counter() - started
    latencies = {
        key: {"code": code_outcomes[key].latency_s, "structured": structured_outcomes[key].latency_s}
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
                "structured_round_s": round(structured_s, 2),
                "ratio": round(code_s / structured_s, 2),
                "load_average": os.getloadavg(),
                "same_latency": all(v["code"] == v["structured"] for v in latencies.values()),
                "latency_s": latencies,
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
