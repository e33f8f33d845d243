"""The reward-design loop (Algorithm 2): LLM designer against the HTTP stub, evolve designer, journal, resume."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from cli_runner import run_cli as cli
from openai_stub import CANDIDATES, GOOD_MAX_BACKLOG, OpenAIStub
from processes import alive, descendants

from laenet.design.config import DesignConfig, EvaluationConfig
from laenet.design.designers.evolve import (
    BOTTLENECK,
    RISK_AWARE,
    EvolveDesigner,
    Genome,
    crossover,
    genome_of,
    mutate,
    random_genome,
)
from laenet.design.designers.llm_client import LLMClient, LLMConfig
from laenet.design.designers.llm_designer import LLMDesigner
from laenet.design.designers.prompting import CandidateFeedback, load_prompts
from laenet.design.designers.terms import spec_of_answer
from laenet.design.evaluation import (
    HELDOUT_SECRET_ENV,
    LocalRunner,
    TrainingJob,
    make_runner,
    reflection_notes,
    train_candidate,
)
from laenet.design.journal import BEST_FILE, JOURNAL_FILE
from laenet.design.loop import design_reward
from laenet.design.round_training import RoundRunner
from laenet.design.sandbox.check import static_check
from laenet.design.sandbox.samples import sample_contexts
from laenet.errors import LaenetError
from laenet.model.reward_language import (
    BOTTLENECK_ANSWER,
    build_reward,
    parse_answer,
    render,
    risk_aware_answer,
    spec_of,
)
from laenet.model.rewards import (
    LAENET_WRITTEN,
    MODEL_WRITTEN,
    bottleneck_reward,
    load_reward,
    provenance_of,
    risk_aware_reward,
    split_reward,
)
from laenet.model.scenario import load_scenario
from laenet.progress import Progress

TINY = EvaluationConfig(train_steps=1024, num_envs=16, eval_episodes=16)  # one PPO iteration per training
# a check time far above what the bad candidates need, so that their verdicts do not depend on the machine's load
CONFIG = DesignConfig(candidates=8, rounds=2, retries=1, finalists=1, final_seeds=2, check_time_s=5.0, evaluation=TINY)
NO_CODE = "I cannot help with that."

# passes the sandbox (8 and 1 envs) and PPO's one-step check (2 envs), breaks on the 16 envs of training
CRASHES_IN_TRAINING = (
    "```python\nimport torch\n\ndef reward(ctx):\n    e = ctx.rate.shape[0]\n"
    "    return -ctx.backlog_after.sum(dim=-1)[: min(e, 8)] / 1e6\n```\n"
)
GOOD_VARIANT = "```python\n" + GOOD_MAX_BACKLOG.replace("0.01 *", "0.05 *").strip() + "\n```\n"
ROUND0 = [
    "good_max_backlog",
    "syntax_error",
    "imports_os",
    "infinite_loop",
    "memory_bomb",
    "nan",
    "wrong_shape",
    "good_throughput",
]
ROUND0_REASONS = {
    "r0c1": ("static", "syntax error line 4"),
    "r0c2": ("static", "forbidden import 'os'"),
    "r0c3": ("runtime", "timed out after 5 s"),
    "r0c4": ("runtime", "exceeded the memory limit of 512 MB"),
    "r0c5": ("runtime", "returned NaN on the 'last uploads' sample"),
    "r0c6": ("runtime", "returned shape (8, 4), expected (8,)"),
}
# round 0: 8 answers, then one repair per rejected slot (1..6): slot 1 is fixed, the others answer without code;
# round 1: 8 answers, 6 rejected without code (each bad code has its verdict in round 0; the six answers differ, so
# that no repair prompt is the cached one of another), each repaired without code
SCRIPT = (
    [CANDIDATES[n] for n in ROUND0]
    + [CANDIDATES["good_json"]]
    + [NO_CODE] * 5
    + [GOOD_VARIANT, CRASHES_IN_TRAINING]
    + [f"{NO_CODE} (slot {slot})" for slot in range(2, 8)]
    + [NO_CODE] * 6
)
STUB_MODEL = "stub-model"


@pytest.fixture(scope="module")
def scenario():
    return load_scenario("dist-i")


def llm_designer(stub: OpenAIStub, scenario, out_dir: Path) -> LLMDesigner:
    config = LLMConfig(base_url=stub.base_url, model=STUB_MODEL, backoff_s=0.01, cache_dir=out_dir / "llm_cache")
    return LLMDesigner(LLMClient(config), scenario, load_prompts())


def comparable(summary: dict) -> dict:
    """A run's summary without what names its folder."""
    return {k: v for k, v in summary.items() if k not in ("out_dir", "best_reward")}


def decisions(summary: dict) -> dict:
    """What a run decided: scores, verdict stages, finalists, winner (not the wording of wall-clock verdicts
    such as "timed out" against "exceeded the memory limit", which two separate runs may word differently)."""
    rounds = [[(c["candidate"], c["stage"], c["latency_s"]) for c in r["candidates"]] for r in summary["rounds"]]
    return {
        "best": summary["best"],
        "baseline": summary["baseline"],
        "finalists": summary["finalists"],
        "rounds": rounds,
        "trainings": summary["trainings"],
        "calls": summary["usage"]["calls"],
    }


def journal_events(out_dir: Path, kind: str) -> dict[str, dict]:
    events = [json.loads(line) for line in (out_dir / JOURNAL_FILE).read_text().splitlines()]
    return {e["key"]: e for e in events if e["event"] == kind}


@pytest.fixture(scope="module", autouse=True)
def repeatable_heldout_episodes():
    """Every run of this module scores on the same held-out episodes, so that two runs can be compared."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv(HELDOUT_SECRET_ENV, "test_design_loop")
        yield


@pytest.fixture(scope="module")
def llm_run(scenario, tmp_path_factory):
    out_dir = tmp_path_factory.mktemp("llm") / "design"
    with OpenAIStub(list(SCRIPT)) as stub:
        result = design_reward(scenario, llm_designer(stub, scenario, out_dir), CONFIG, out_dir, LocalRunner(2))
    return result, stub.requests, out_dir


# --------------------------------------------------------------------------------------- LLM designer
def test_the_loop_rejects_each_bad_candidate_with_its_reason(llm_run):
    result, _, out_dir = llm_run
    checks = journal_events(out_dir, "check")
    for name, (stage, reason) in ROUND0_REASONS.items():
        assert not checks[name]["ok"] and checks[name]["stage"] == stage and reason in checks[name]["reason"], name
    assert checks["r0c1a1"]["ok"]  # the syntax error was repaired with the reason fed back
    assert checks["r0c2a1"]["stage"] == "extract"
    rows = {row["candidate"]: row for rows in result.rounds for row in rows}
    assert rows["r1c1"]["stage"] == "training" and "returned shape (8,), expected (16,)" in rows["r1c1"]["error"]
    scored = [name for name, row in rows.items() if row["latency_s"] is not None]
    assert sorted(scored) == ["r0c0", "r0c1a1", "r0c7", "r1c0"]
    assert all(rows[name]["latency_s"] > 0 for name in scored)


def test_the_reasons_are_fed_back_in_the_next_requests(llm_run):
    _, requests, _ = llm_run
    assert [r["n"] for r in requests] == [8] + [1] * 6 + [8] + [1] * 6
    repair = requests[1]["messages"]
    assert [m["role"] for m in repair] == ["system", "user", "assistant", "user"]
    assert repair[2]["content"] == CANDIDATES["syntax_error"] and "syntax error line 4" in repair[3]["content"]
    refinement = requests[7]["messages"][-1]["content"]
    assert "# Feedback on round 0" in refinement
    for name, (_, reason) in ROUND0_REASONS.items():
        assert f"- {name}: rejected: " in refinement and reason in refinement
    for name in ("r0c0", "r0c1a1", "r0c7"):
        assert f"{name}: " in refinement.split("## Scores of all candidates")[1].split("##")[0]
    assert "Training statistics" in refinement and "of the reward's magnitude" in refinement
    assert "- episode latency (s): [" in refinement


def test_a_good_candidate_is_selected_on_several_seeds_against_the_baseline(llm_run, tmp_path):
    result, requests, out_dir = llm_run
    (finalist,) = result.finalists
    assert finalist.name in {"r0c0", "r0c1a1", "r0c7", "r1c0"}
    assert set(finalist.per_seed) == {0, 1} and finalist.latency_s == pytest.approx(sum(finalist.per_seed.values()) / 2)
    assert result.baseline.name == "bottleneck" and result.baseline.latency_s is not None
    # the finalist is the result only if it beats the baseline on the final seeds
    assert result.best == (finalist if finalist.latency_s < result.baseline.latency_s else result.baseline)
    summary = result.summary()
    assert summary["best"]["latency_s"] == result.best.latency_s
    assert summary["baseline"]["reward"] == "bottleneck" and len(summary["rounds"]) == 2
    assert summary["usage"]["calls"] == len(requests) and summary["usage"]["completion_tokens"] > 0
    assert summary["trainings"] == 4 + 1 + 1 + 2  # round 0, round 1, second seed of the finalist, baseline
    assert json.loads((out_dir / "summary.json").read_text()) == json.loads(json.dumps(summary))
    # the winner is a standalone module that says who wrote it: the model (the finalist) or laenet (the baseline)
    best = out_dir / BEST_FILE
    provenance = provenance_of(best.read_text())
    assert provenance is not None and provenance.intact
    if result.best.name == "bottleneck":
        assert provenance.kind == LAENET_WRITTEN and provenance.body.startswith("# No candidate of 'laenet design")
        rewards, _ = split_reward(load_reward(f"{best}:reward")(sample_contexts(3, 4)["mid-episode"]), 3)
        assert rewards.shape == (3,)
    else:
        assert provenance.kind == MODEL_WRITTEN and provenance.body.startswith(f"# Reward {finalist.name} selected")
        with pytest.raises(LaenetError, match="written by a language model"):
            load_reward(f"{best}:reward")  # never in this process without the opt-in


def test_laenet_train_trains_a_model_written_reward_isolated_by_default(llm_run, tmp_path, capsys):
    _, _, out_dir = llm_run
    candidate = out_dir / "candidates" / "r0c0.py"  # a code answer: model-written
    assert provenance_of(candidate.read_text()).kind == MODEL_WRITTEN
    command = ["train", "dist-i", "--reward", f"{candidate}:reward", "--steps", "1024", "--envs", "16", "--json"]
    code, out, err = cli(capsys, *command, "--out", str(tmp_path / "run"))
    assert code == 0, err
    assert json.loads(out)["isolated"] is True and "training it isolated (--trust-model-code" in err
    assert (tmp_path / "run" / "policy.pt").is_file()
    code, out, err = cli(capsys, *command, "--trust-model-code", "--out", str(tmp_path / "trusted"))
    assert code == 0 and "isolated" not in json.loads(out), err  # the explicit opt-in runs it in this process
    code, _, err = cli(capsys, *command, "--trust-model-code", "--isolated", "--out", str(tmp_path / "both"))
    assert code == 2 and "give one of them" in err


def test_the_journal_holds_every_prompt_answer_candidate_and_score(llm_run):
    _, requests, out_dir = llm_run
    prompts = sorted(p.stem for p in (out_dir / "prompts").glob("*.json"))
    assert len(prompts) == len(requests) and "r0" in prompts and "r0c1a1" in prompts
    r0 = json.loads((out_dir / "prompts" / "r0.json").read_text())
    assert r0["prompt"]["messages"] == requests[0]["messages"] and r0["responses"] == SCRIPT[:8]
    first, code = (out_dir / "candidates" / "r0c1.py").read_text().split("\n", 1)
    assert first.startswith("# laenet-provenance: model-written sha256=") and code.startswith("import torch")
    assert not (out_dir / "candidates" / "r0c2a1.py").exists()  # an answer without code
    trainings = journal_events(out_dir, "training")
    assert {"r0c0/s0", "bottleneck/s0", "bottleneck/s1"} <= set(trainings)
    outcome = trainings["r0c0/s0"]["outcome"]
    assert outcome["seed"] == 0 and set(outcome["components"]) == {"max_backlog", "approach"}
    assert len(outcome["latency_curve"]) == 2  # before and after the single iteration


@pytest.mark.slow  # over two minutes: run by .ci/run after the default suite
def test_killed_mid_round_and_resumed_gives_the_same_result(llm_run, tmp_path):
    result, _, _ = llm_run
    out_dir = tmp_path / "design"
    with OpenAIStub(list(SCRIPT)) as stub:
        command = [
            sys.executable,
            "-m",
            "laenet.cli",
            "design-reward",
            "dist-i",
            "--out",
            str(out_dir),
            "--base-url",
            stub.base_url,
            "--model",
            STUB_MODEL,
            "--candidates",
            "8",
            "--rounds",
            "2",
            "--retries",
            "1",
            "--finalists",
            "1",
            "--final-seeds",
            "2",
            "--train-steps",
            "1024",
            "--envs",
            "16",
            "--eval-episodes",
            "16",
            "--check-timeout",
            "5",
            "--workers",
            "2",
            "--quiet",
            "--json",
        ]
        process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        journal = out_dir / JOURNAL_FILE
        deadline = time.monotonic() + 300
        while '"event": "training"' not in (journal.read_text() if journal.exists() else ""):
            assert process.poll() is None and time.monotonic() < deadline, process.stderr.read()
            time.sleep(0.2)
        workers = descendants(process.pid)
        process.kill()
        process.wait()
        assert len(journal_events(out_dir, "training")) < 3  # killed in the middle of round 0's trainings
        asked_before = len(stub.requests)
        deadline = time.monotonic() + 10.0  # children die with their parent (bubblewrap --die-with-parent)
        while any(alive(pid) for pid in workers) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert workers and not [pid for pid in workers if alive(pid)], "orphaned training workers"
        finished = subprocess.run(command + ["--resume"], capture_output=True, text=True, timeout=600)
    assert finished.returncode == 0, finished.stderr
    assert asked_before == 7 and len(stub.requests) == 14  # nothing answered before the kill is asked again
    assert decisions(json.loads(finished.stdout)) == decisions(json.loads(json.dumps(result.summary())))
    lines = [json.loads(line) for line in journal.read_text().splitlines()]
    assert len({(e["event"], e["key"]) for e in lines}) == len(lines)  # no step was done twice
    assert (out_dir / BEST_FILE).read_text().split("\n", 4)[4] == (result.best_file).read_text().split("\n", 4)[4]


# ------------------------------------------------------------------------------------ evolve designer
EVOLVE = DesignConfig(
    candidates=2, rounds=2, retries=0, finalists=1, final_seeds=1, evaluation=TINY, answer="structured"
)


class InterruptAfter(Progress):
    """Ctrl-C after ``trainings`` finished trainings."""

    def __init__(self, trainings: int) -> None:
        super().__init__("design-reward", enabled=False)
        self.left = trainings

    def advance(self, text: str = "", *, done: int | None = None, cached: bool = False) -> None:
        super().advance(text, done=done, cached=cached)
        if "/s" in text.split(":")[0]:
            self.left -= 1
            if self.left == 0:
                raise KeyboardInterrupt


@pytest.mark.slow  # about 10 s on a quiet machine, 40 s on a loaded one: run by .ci/run after the default suite
def test_evolve_designer_runs_the_loop_offline_and_survives_ctrl_c(scenario, tmp_path):
    """Evolve's candidates are structured answers: validated, trained in one go in this process, journaled as
    data; an interrupted run resumes bit for bit."""
    uninterrupted = design_reward(scenario, EvolveDesigner(seed=0), EVOLVE, tmp_path / "a", RoundRunner(1))
    assert uninterrupted.designer == "evolve" and uninterrupted.usage == {}
    rows = uninterrupted.rounds
    assert [r["candidate"] for r in rows[0]] == ["r0c0", "r0c1"] and all(r["latency_s"] for r in rows[1])
    # round 0 is seeded with the bottleneck reward: it trains as the baseline does, to the same score
    assert rows[0][0]["latency_s"] == uninterrupted.baseline.per_seed[0]
    checks = journal_events(tmp_path / "a", "check")
    assert genome_of(spec_of(checks["r0c1"]["spec"])) == RISK_AWARE
    assert spec_of(checks["r0c1"]["spec"]).terms == spec_of(risk_aware_answer()).terms
    assert all(e["ok"] and e["stage"] == "passed" and e["agreement"] is not None for e in checks.values())
    first = (tmp_path / "a" / "candidates" / "r0c1.py").read_text()
    assert provenance_of(first).kind == LAENET_WRITTEN and "def reward(ctx):" in first  # laenet wrote the file

    with pytest.raises(KeyboardInterrupt):
        design_reward(
            scenario, EvolveDesigner(seed=0), EVOLVE, tmp_path / "b", RoundRunner(1), progress=InterruptAfter(3)
        )
    assert len(journal_events(tmp_path / "b", "training")) == 3
    resumed = design_reward(scenario, EvolveDesigner(seed=0), EVOLVE, tmp_path / "b", RoundRunner(1), resume=True)
    assert comparable(resumed.summary()) == comparable(uninterrupted.summary())
    for name in ("r0", "r1"):  # the same candidates, asked once
        assert (tmp_path / "a" / "prompts" / f"{name}.json").read_text() == (
            tmp_path / "b" / "prompts" / f"{name}.json"
        ).read_text()


def test_evolve_genomes_are_reward_specs():
    ctx = sample_contexts(num_envs=5, num_users=4)["mid-episode"]
    assert BOTTLENECK.spec().terms == spec_spec(BOTTLENECK_ANSWER).terms
    assert torch.equal(build_reward(BOTTLENECK.spec())(ctx)[0], bottleneck_reward(ctx)[0])
    assert torch.allclose(build_reward(RISK_AWARE.spec())(ctx)[0], risk_aware_reward(ctx)[0])
    rng = np.random.default_rng(3)
    for _ in range(30):
        genome = mutate(crossover(random_genome(rng), random_genome(rng), rng), rng)
        spec = genome.spec()
        parsed = parse_answer(json.dumps(spec.to_json()))  # the answer text validates like a model's
        assert parsed.spec == spec and genome_of(spec) == genome
        assert static_check(render(spec)) is None  # its readable file passes the sandbox's rules
        rewards, components = split_reward(build_reward(spec)(ctx), 5)
        assert set(components) == set(genome.active) and torch.isfinite(rewards).all()
        for term in spec.terms:  # each gene's weight keeps its sign: costs negative, bonuses positive
            assert (term.weight < 0) == (term.name in ("max_backlog", "tail_backlog", "mean_backlog", "slot_penalty"))
    assert (
        genome_of(spec_spec({"reasoning": "", "terms": [{**BOTTLENECK_ANSWER["terms"][0], "reduce": "sum"}]})) is None
    )
    assert Genome.of({"max_backlog": 1.23456, "approach": 0.0}, q=0.5) == Genome((("max_backlog", 1.23),), 0.75)


def spec_spec(answer: dict):
    return spec_of(answer)


def test_evolve_offspring_are_new_and_reproducible():
    designer = EvolveDesigner(seed=7)
    first = designer.initial("r0", 4)
    assert json.loads(first.responses[0])["reasoning"].startswith("seed: the hand-made bottleneck reward")
    feedback = [
        CandidateFeedback(f"r0c{i}", a, latency_s=20.0 - i, language="json") for i, a in enumerate(first.responses)
    ]
    one = designer.refine("r1", 0, feedback, 4)
    assert one == EvolveDesigner(seed=7).refine("r1", 0, feedback, 4)
    assert one != EvolveDesigner(seed=8).refine("r1", 0, feedback, 4)
    assert [p["name"] for p in one.prompt["pool"]] == ["r0c3", "r0c2", "r0c1", "r0c0"]  # best first
    parents = {genome_of(spec_of_answer(a)) for a in first.responses}
    children = [genome_of(spec_of_answer(a)) for a in one.responses]
    assert len(set(children)) == 4 and not parents & set(children) and None not in children
    repaired = designer.repair("r1c0a1", one.prompt, one.responses[0], "training failed")
    assert len(repaired.responses) == 1 and "replacement" in repaired.prompt["operator"]


# ---------------------------------------------------------------------------------------- numeric search
NUMERIC_TINY = ["--train-steps", "512", "--envs", "8", "--eval-episodes", "8", "--workers", "1", "--quiet"]


def numeric_args(out: Path, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "laenet.cli",
        "design-reward",
        "dist-i",
        "--designer",
        "numeric",
        "--out",
        str(out),
        "--candidates",
        "3",
        "--rounds",
        "3",
        "--finalists",
        "1",
        "--final-seeds",
        "1",
        *NUMERIC_TINY,
        "--json",
        *extra,
    ]


@pytest.mark.slow  # two design runs in processes of their own (about 70 s)
def test_a_killed_numeric_run_resumes_with_the_same_candidates(tmp_path):
    env = {**os.environ, HELDOUT_SECRET_ENV: "numeric-resume", "OMP_NUM_THREADS": "1"}
    whole = subprocess.run(numeric_args(tmp_path / "whole"), capture_output=True, text=True, env=env, timeout=600)
    assert whole.returncode == 0, whole.stderr
    out = tmp_path / "killed"
    process = subprocess.Popen(numeric_args(out), stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    deadline = time.monotonic() + 300
    journal = out / JOURNAL_FILE
    while '"key": "r1c0/s0"' not in (journal.read_text() if journal.exists() else ""):  # inside round 1
        assert process.poll() is None and time.monotonic() < deadline, process.stderr.read()
        time.sleep(0.05)
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert "r2" not in journal_events(out, "request")
    resumed = subprocess.run(numeric_args(out, "--resume"), capture_output=True, text=True, env=env, timeout=600)
    assert resumed.returncode == 0, resumed.stderr
    for key in ("r0", "r1", "r2"):  # round 2's request was made after the kill, from the journal: the same
        a = json.loads((tmp_path / "whole" / "prompts" / f"{key}.json").read_text())
        b = json.loads((out / "prompts" / f"{key}.json").read_text())
        assert a["responses"] == b["responses"] and a["prompt"] == b["prompt"]
    assert json.loads(resumed.stdout)["best"] == json.loads(whole.stdout)["best"]


# ------------------------------------------------------------------------------ evaluation, reflection
def test_reflection_reports_shares_and_flags():
    notes = reflection_notes({"backlog": [-100.0, -90.0, -80.0], "bonus": [1.0, 1.0, 1.0]})
    assert notes[0].startswith("backlog: 99% of the reward's magnitude") and "dominates" in notes[0]
    assert notes[1].startswith("bonus: 1%") and "nearly constant" in notes[1]
    assert "dominates" not in reflection_notes({"a": [1.0, 2.0, 3.0], "b": [-2.0, -1.0, -3.0]})[0]
    assert "nearly constant" not in reflection_notes({"a": [1.0, 1.0]})[0]  # too few points to tell
    assert "no components" in reflection_notes({})[0]


def write_reward(folder: Path, name: str, body: str) -> str:
    path = folder / f"{name}.py"
    path.write_text("import os\nimport signal\nimport time\nimport torch\n\n\ndef reward(ctx):\n" + body)
    return f"{path}:reward"


def job(scenario, key: str, reward: str, config: EvaluationConfig = TINY, code: str | None = None) -> TrainingJob:
    return TrainingJob(
        key=key,
        candidate=key.split("/")[0],
        seed=0,
        reward=reward,
        scenario=scenario.model_dump(mode="json"),
        config=config,
        code=code,
    )


def test_a_training_that_kills_its_process_is_a_failure_and_spares_the_others(scenario, tmp_path):
    killer = write_reward(
        tmp_path,
        "killer",
        "    if ctx.rate.shape[0] == 16:\n"
        "        os.kill(os.getpid(), signal.SIGKILL)\n"
        "    return -ctx.backlog_after.max(dim=-1).values / 1e6\n",
    )
    seen = []
    outcomes = LocalRunner(2).run(
        [job(scenario, "killer/s0", killer), job(scenario, "bottleneck/s0", "bottleneck")], seen.append
    )
    assert "the reward process died (signal SIGKILL" in outcomes["killer/s0"].error
    assert outcomes["killer/s0"].latency_s is None
    assert outcomes["bottleneck/s0"].latency_s is not None and len(seen) == 2


def test_training_time_limit_and_remote_code(scenario, tmp_path):
    slow = write_reward(tmp_path, "slow", "    time.sleep(0.05)\n    return -ctx.backlog_after.sum(dim=-1)\n")
    # in a process of its own: the time limit interrupts whatever runs, even an import
    limited = EvaluationConfig(1024, 16, 16, train_timeout_s=0.5)
    outcome = LocalRunner(1).run([job(scenario, "slow/s0", slow, limited)], lambda outcome: None)["slow/s0"]
    assert outcome.error == "training failed: exceeded the time limit of 0.5 s"
    # a worker that cannot read the file (another machine) trains the code the job carries
    code = "import torch\n\ndef reward(ctx):\n    return -ctx.backlog_after.max(dim=-1).values / 1e6\n"
    remote = train_candidate(
        job(
            scenario,
            "remote/s0",
            str(tmp_path / "elsewhere" / "r.py") + ":reward",
            EvaluationConfig(1024, 16, 4),
            code=code,
        )
    )
    assert remote.error is None and remote.latency_s is not None


# ------------------------------------------------------------------------------------------------ CLI
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_endpoint_is_one_line_and_exit_2(capsys, tmp_path, monkeypatch):
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    url = f"http://127.0.0.1:{free_port()}/v1"
    code, out, err = cli(
        capsys,
        "design-reward",
        "dist-i",
        "--out",
        str(tmp_path / "d"),
        "--base-url",
        url,
        "--model",
        "m",
        "--llm-retries",
        "0",
        "--quiet",
    )
    assert code == 2 and out == "" and err.count("\n") == 1
    assert err.startswith(f"laenet: error: LLM endpoint {url} unreachable")
    assert journal_events(tmp_path / "d", "run")  # the folder keeps what was done: here, the settings


def test_cli_choices_and_user_errors(capsys, tmp_path, monkeypatch):
    monkeypatch.delenv("OPENAI_BASE_URL", raising=False)
    code, _, err = cli(capsys, "design-reward", "dist-i", "--out", str(tmp_path / "d"), "--designer", "llm")
    assert code == 2 and "--designer llm needs a model: --base-url URL" in err
    monkeypatch.setenv("OPENAI_BASE_URL", "http://127.0.0.1:9/v1")
    code, _, err = cli(capsys, "design-reward", "dist-i", "--out", str(tmp_path / "d"))
    assert code == 2 and "needs --model" in err  # an endpoint in the environment selects the LLM designer
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    code, _, err = cli(capsys, "design-reward", "dist-i", "--out", str(tmp_path / "full"), "--designer", "evolve")
    assert code == 2 and "not empty (use --resume" in err
    code, _, err = cli(
        capsys, "design-reward", "dist-i", "--out", str(tmp_path / "none"), "--designer", "evolve", "--resume"
    )
    assert code == 2 and "nothing to resume" in err


def test_resume_with_other_settings_is_refused(scenario, tmp_path):
    config = DesignConfig(candidates=1, rounds=1, retries=0, final_seeds=1, evaluation=TINY, answer="structured")
    # no candidate has code to run: the baseline, a built-in reward, trains in this process
    result = design_reward(scenario, NoCodeDesigner(), config, tmp_path, RoundRunner(1))
    assert result.best.name == "bottleneck"  # no candidate survived: the baseline stands
    with pytest.raises(LaenetError, match=r"designer evolve answers structured"):
        design_reward(scenario, EvolveDesigner(), replace(config, answer="code"), tmp_path / "x", RoundRunner(1))
    with pytest.raises(LaenetError, match=r"these differ: config.candidates: 1 then, 2 now"):
        design_reward(scenario, NoCodeDesigner(), replace(config, candidates=2), tmp_path, RoundRunner(1), resume=True)


class NoCodeDesigner(EvolveDesigner):
    """Answers that are no reward: every candidate is rejected before training."""

    def initial(self, key, k):
        proposal = super().initial(key, k)
        return type(proposal)(proposal.prompt, [NO_CODE] * k)


@pytest.mark.slow
def test_ray_runner_trains_on_a_local_cluster(scenario, tmp_path, monkeypatch):
    pytest.importorskip("ray")
    monkeypatch.setenv("RAY_ADDRESS", "local")
    runner = make_runner(1, None)
    config = DesignConfig(candidates=1, rounds=1, retries=0, finalists=1, final_seeds=1, evaluation=TINY)
    local = design_reward(scenario, GoodCodeDesigner(), config, tmp_path / "local", LocalRunner(1))
    on_ray = design_reward(scenario, GoodCodeDesigner(), config, tmp_path / "ray", runner)
    assert comparable(on_ray.summary()) == comparable(local.summary())


class GoodCodeDesigner(NoCodeDesigner):
    """Answers with one good code reward (a model's answer, trained in isolated children)."""

    answer_kind = None

    def initial(self, key, k):
        proposal = super().initial(key, k)
        return type(proposal)(proposal.prompt, [CANDIDATES["good_max_backlog"]] * k)
