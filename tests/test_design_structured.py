"""Reward design with structured answers: constrained requests, validation in the parent, reference flights,
the round trained in one go, resume, and the readable reward file."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import scipy.stats
import torch
from cli_runner import run_cli
from openai_stub import HOSTILE, STRUCTURED, OpenAIStub
from processes import alive, descendants

from laenet.design.config import DesignConfig, EvaluationConfig
from laenet.design.designers.llm_client import Constraint, LLMClient, LLMConfig
from laenet.design.designers.llm_designer import LLMDesigner
from laenet.design.designers.prompting import load_prompts
from laenet.design.evaluation import HELDOUT_SECRET_ENV, TrainingJob
from laenet.design.journal import JOURNAL_FILE
from laenet.design.loop import design_reward
from laenet.design.reference import INVERSION_MARGIN, agreement, reference_flights
from laenet.design.round_training import RoundRunner, train_structured
from laenet.model.reward_language import build_reward, gbnf_grammar, json_schema, parse_answer, render, spec_of
from laenet.model.rewards import LAENET_WRITTEN, bottleneck_reward, load_reward, with_provenance
from laenet.model.scenario import load_scenario
from laenet.rl.policy_io import POLICY_FILE
from laenet.rl.trainer import train

TINY = EvaluationConfig(train_steps=1024, num_envs=16, eval_episodes=16)
TINY_ARGS = ("--train-steps", "1024", "--envs", "16", "--eval-episodes", "16", "--workers", "1", "--quiet")
# round 0: 3 answers, slots 1 and 2 rejected and repaired once (slot 1 again rejected); round 1: 3 answers, slot 2
# rejected and repaired into another rejection
SCRIPT = [
    STRUCTURED[n]
    for n in (
        "max_backlog",
        "code_in_field",
        "free_text",
        "huge_weight",
        "naive_rate",
        "eq35",
        "log_backlog",
        "deep",
        "wrong_reduce",
    )
]
VALID = {"r0c0": "max_backlog", "r0c2a1": "naive_rate", "r1c0": "eq35", "r1c1": "log_backlog"}
REJECTED = ("r0c1", "r0c1a1", "r0c2", "r1c2", "r1c2a1")


@pytest.fixture(scope="module")
def scenario():
    return load_scenario("dist-i")


def design_args(out: Path, stub: OpenAIStub, *extra: str) -> list[str]:
    return [
        "design-reward",
        "dist-i",
        "--out",
        str(out),
        "--base-url",
        stub.base_url,
        "--model",
        "m",
        "--answer",
        "structured",
        "--candidates",
        "3",
        "--rounds",
        "2",
        "--retries",
        "1",
        "--finalists",
        "1",
        "--final-seeds",
        "1",
        *TINY_ARGS,
        "--json",
        *extra,
    ]


def events(out: Path, kind: str) -> dict[str, dict]:
    lines = [json.loads(line) for line in (out / JOURNAL_FILE).read_text().splitlines()]
    return {e["key"]: e for e in lines if e["event"] == kind}


def test_structured_answers_end_to_end_through_the_stub(capsys, tmp_path, scenario):
    out = tmp_path / "design"
    with OpenAIStub(list(SCRIPT)) as stub:
        code, stdout, err = run_cli(capsys, *design_args(out, stub))
        assert code == 0, err
        summary = json.loads(stdout)
        requests = list(stub.requests)
        # every request carries the schema, and no stop sequence (the constrained answer ends itself)
        assert len(requests) == 5
        for body in requests:
            assert body["response_format"] == {
                "type": "json_schema",
                "json_schema": {"name": "reward", "schema": json_schema(), "strict": True},
            }
            assert "stop" not in body
        checks = events(out, "check")
        for name in REJECTED:  # hostile and malformed: each rejected with a reason, none trained
            assert not checks[name]["ok"] and checks[name]["stage"] == "parse" and checks[name]["reason"]
            assert not (out / "candidates" / f"{name}.py").exists()
        for name, answer in VALID.items():
            spec = spec_of(json.loads(STRUCTURED[answer]))
            assert checks[name]["ok"] and checks[name]["spec"] == spec.to_json()
            assert (out / "candidates" / f"{name}.py").read_text() == with_provenance(render(spec), LAENET_WRITTEN)
        assert "Field required" not in checks["r0c1"]["reason"] and "field" in checks["r0c1"]["reason"]
        # the reasons and the reference flights are fed back
        refinement = requests[3]["messages"][-1]["content"]
        assert "r0c1a1: rejected: terms.0.weight" in refinement
        assert "Kendall tau" in refinement and "it prefers the slower flight" in refinement
        repair = requests[1]["messages"]
        assert repair[-2] == {"role": "assistant", "content": STRUCTURED["code_in_field"]}
        # execute rate and agreement, by hand: round 0 has 5 answers of which 2 are valid, round 1 4 and 2
        assert [r["execute_rate"] for r in summary["rounds"]] == [2 / 5, 2 / 4]
        assert summary["execute_rate"] == 4 / 9 and summary["valid"] == 4 and summary["trained"] == 4
        taus = {name: checks[name]["agreement"] for name in VALID}
        assert summary["agreement"] == pytest.approx(sum(taus.values()) / 4)
        flights = reference_flights(scenario, TINY.ppo_config(0).gamma)
        returns = checks["r0c0"]["returns"]
        assert returns == pytest.approx(agreement(bottleneck_reward, flights).returns)  # eq. bottleneck
        assert taus["r0c0"] == pytest.approx(scipy.stats.kendalltau(returns, -flights.latency_s).statistic)
        assert taus["r0c2a1"] < 0 < taus["r0c0"]  # rewarding the rate ranks slow hovering high
        # resume: nothing asked, nothing trained again, the same summary
        trainings = events(out, "training")
        code, again, err = run_cli(capsys, *design_args(out, stub, "--resume"))
        assert code == 0, err and len(stub.requests) == 5
    assert json.loads(again) == summary and events(out, "training") == trainings
    # best_reward.py is the rendered answer and trains exactly as the built reward does
    best = summary["best"]["name"]
    assert best in VALID or best == "bottleneck"  # the baseline when no candidate beats it
    reward = bottleneck_reward if best == "bottleneck" else build_reward(spec_of(checks[best]["spec"]))
    config = TINY.ppo_config(0)
    from_file = train(scenario, load_reward(f"{out / 'best_reward.py'}:reward"), config, progress=False)
    built = train(scenario, reward, config, progress=False)
    assert all(
        torch.equal(a, b)
        for a, b in zip(
            from_file.policy.state_dict()["actor_mean"].values(), built.policy.state_dict()["actor_mean"].values()
        )
    )
    assert from_file.history[-1]["eval_latency_s"] == built.history[-1]["eval_latency_s"]


def test_population_off_trains_one_candidate_at_a_time_with_the_same_results(capsys, tmp_path, monkeypatch):
    """``--population off`` trains every job alone, ``on`` a round's jobs in one call; the outcomes are the same."""
    from laenet.design import round_training

    monkeypatch.setenv(HELDOUT_SECRET_ENV, "population")  # the same held-out episodes in both runs
    sizes: dict[str, list[int]] = {"on": [], "off": []}
    outcomes = {}
    for mode in ("on", "off"):
        real = round_training.train_round

        def counted(jobs, mode=mode, real=real):
            sizes[mode].append(len(jobs))
            return real(jobs)

        monkeypatch.setattr(round_training, "train_round", counted)
        out = tmp_path / mode
        with OpenAIStub(list(SCRIPT)) as stub:
            code, stdout, err = run_cli(capsys, *design_args(out, stub, "--population", mode))
        monkeypatch.setattr(round_training, "train_round", real)
        assert code == 0, err
        outcomes[mode] = {k: e["outcome"] for k, e in events(out, "training").items()}
    assert sizes["off"] and set(sizes["off"]) == {1}
    assert max(sizes["on"]) > 1 and sum(sizes["on"]) == sum(sizes["off"]) == len(outcomes["on"])
    assert outcomes["on"].keys() == outcomes["off"].keys()
    for key, outcome in outcomes["on"].items():
        assert outcome["latency_s"] is not None and outcome.pop("wall_s") >= 0 and outcomes["off"][key].pop("wall_s")
        assert outcome == outcomes["off"][key], key  # latency, curve and components, bit for bit


def test_the_grammar_is_sent_to_llama_cpp_servers_streamed_or_not():
    grammar = Constraint("grammar", grammar=gbnf_grammar())
    for stream in (False, True):
        with OpenAIStub([STRUCTURED["eq35"]]) as stub:
            config = LLMConfig(base_url=stub.base_url, model="m", stream=stream, ask_n=False, stop=("\n```\n",))
            assert LLMClient(config).sample([{"role": "user", "content": "hi"}], 1, grammar) == [STRUCTURED["eq35"]]
        assert stub.requests[0]["grammar"] == gbnf_grammar() and "response_format" not in stub.requests[0]
        assert "stop" not in stub.requests[0]


def test_an_endpoint_that_refuses_the_constraint_is_one_line_naming_the_alternatives(capsys, tmp_path):
    with OpenAIStub([STRUCTURED["eq35"]] * 3, refuse_constraints=True) as stub:
        code, out, err = run_cli(capsys, *design_args(tmp_path / "d", stub, "--llm-retries", "0"))
    assert code == 2 and out == "" and err.count("\n") == 1
    assert "refuses the schema constraint" in err and "--constrain grammar" in err and "--answer code" in err


def test_cli_rejects_inconsistent_answer_options(capsys, tmp_path):
    with OpenAIStub([]) as stub:
        base = ["design-reward", "dist-i", "--base-url", stub.base_url, "--model", "m", "--quiet"]
        code, _, err = run_cli(capsys, *base, "--out", str(tmp_path / "a"), "--precheck")
        assert code == 2 and "--precheck needs --answer structured" in err
        code, _, err = run_cli(capsys, *base, "--out", str(tmp_path / "b"), "--constrain", "grammar")
        assert code == 2 and "--constrain applies to --answer structured" in err
    code, _, err = run_cli(
        capsys,
        "design-reward",
        "dist-i",
        "--out",
        str(tmp_path / "c"),
        "--designer",
        "evolve",
        "--answer",
        "code",
    )
    assert code == 2 and "evolve writes answers in the reward language; drop --answer code" in err


def test_precheck_rejects_a_reward_that_prefers_a_slower_flight(scenario, tmp_path):
    flights = reference_flights(scenario, TINY.ppo_config(0).gamma)
    for answer in ("max_backlog", "eq35"):  # the built-ins rank every same-episode pair correctly
        assert agreement(build_reward(spec_of(json.loads(STRUCTURED[answer]))), flights).inversion is None
    with OpenAIStub([STRUCTURED["naive_rate"], STRUCTURED["max_backlog"]]) as stub:
        client = LLMClient(LLMConfig(base_url=stub.base_url, model="m", cache_dir=tmp_path / "cache"))
        designer = LLMDesigner(
            client, scenario, load_prompts(structured=True), constraint=Constraint("schema", schema=json_schema())
        )
        config = DesignConfig(
            candidates=2,
            rounds=1,
            retries=0,
            finalists=1,
            final_seeds=1,
            evaluation=TINY,
            answer="structured",
            precheck=True,
        )
        result = design_reward(scenario, designer, config, tmp_path / "d", RoundRunner(1))
    rows = {row["candidate"]: row for row in result.rounds[0]}
    assert rows["r0c0"]["stage"] == "precheck" and rows["r0c0"]["latency_s"] is None
    slow, fast = (float(x) for x in re.findall(r"latency ([0-9.]+) s", rows["r0c0"]["error"]))
    assert slow >= (1 + INVERSION_MARGIN) * fast - 0.01
    assert rows["r0c1"]["stage"] == "trained" and result.summary()["execute_rate"] == 1.0  # precheck: valid


def job(scenario, name: str, answer: str, seed: int = 0, run_dir: Path | None = None) -> TrainingJob:
    return TrainingJob(
        key=f"{name}/s{seed}",
        candidate=name,
        seed=seed,
        reward=f"{name}.py:reward",
        scenario=scenario.model_dump(mode="json"),
        config=TINY,
        spec=spec_of(json.loads(STRUCTURED[answer])).to_json(),
        run_dir=None if run_dir is None else str(run_dir),
    )


@pytest.mark.parametrize("workers", [1, pytest.param(2, marks=pytest.mark.slow)])  # 2: a spawned pool, ~40 s
def test_a_round_in_one_go_trains_each_candidate_as_it_trains_alone(scenario, tmp_path, workers):
    alone = train_structured(job(scenario, "a", "eq35", run_dir=tmp_path / "alone"))
    jobs = [
        job(scenario, "b", "log_backlog", run_dir=tmp_path / "b"),
        job(scenario, "a", "eq35", run_dir=tmp_path / "a"),
        job(scenario, "c", "max_backlog", seed=1, run_dir=tmp_path / "c"),
    ]
    seen = []
    runner = RoundRunner(workers)
    try:
        outcomes = runner.run(jobs, seen.append)
    finally:
        runner.close()
    assert sorted(o.key for o in seen) == sorted(j.key for j in jobs)
    assert outcomes["a/s0"].latency_s == alone.latency_s and outcomes["a/s0"].components == alone.components
    first = torch.load(tmp_path / "alone" / POLICY_FILE, weights_only=True)
    second = torch.load(tmp_path / "a" / POLICY_FILE, weights_only=True)
    assert all(torch.equal(first["actor_mean"][k], second["actor_mean"][k]) for k in first["actor_mean"])
    # the structured max backlog is the built-in bottleneck reward, bit for bit: the same training
    baseline = train_structured(
        TrainingJob(
            key="bottleneck/s1",
            candidate="bottleneck",
            seed=1,
            reward="bottleneck",
            scenario=scenario.model_dump(mode="json"),
            config=TINY,
        )
    )
    assert outcomes["c/s1"].latency_s == baseline.latency_s


def test_no_answer_crashes_the_parent():
    for name in HOSTILE:
        parsed = parse_answer(STRUCTURED[name])
        assert parsed.spec is None and parsed.reason, name


POOL_SCRIPT = """
import json, time
from laenet.design.config import EvaluationConfig
from laenet.design.evaluation import TrainingJob
from laenet.design.round_training import RoundRunner

# an empty scenario is refused at once: the pool's two workers start, and no training runs
jobs = [TrainingJob(f"c/s{s}", "c", s, "bottleneck", {}, EvaluationConfig()) for s in (0, 1)]
runner = RoundRunner(2)
outcomes = runner.run(jobs, lambda outcome: None)
print(json.dumps(sorted(o.error for o in outcomes.values())), flush=True)
time.sleep(600)
"""


@pytest.mark.skipif(not Path("/proc/self/stat").is_file(), reason="needs Linux's /proc")
def test_the_worker_pool_ends_with_a_killed_design_process():
    """SIGKILL leaves the design process no chance to stop its pool (SIGTERM, without a handler in laenet,
    ends it the same way); the workers and the forkserver end by themselves."""
    process = subprocess.Popen(
        [sys.executable, "-c", POOL_SCRIPT],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    try:
        errors = json.loads(process.stdout.readline())
        assert len(errors) == 2 and all(e.startswith("training failed: scenario of") for e in errors)
        below = descendants(process.pid)
        assert len(below) >= 3  # the forkserver and two workers
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=30)
        deadline = time.monotonic() + 30
        while any(alive(pid) for pid in below) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not [pid for pid in below if alive(pid)], "processes of the killed run still run"
    finally:
        process.kill()
        process.wait()
