"""Requests sized for small local models, and the loop's robustness against what such a model answers.

Everything here runs against the scripted loopback server of ``openai_stub`` (a word is a token there); the
real model through llama-cpp-python's server is in ``test_local_llm.py`` (marker ``local_llm``).
"""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest
from cli_runner import run_cli as cli
from openai_stub import GOOD_MAX_BACKLOG, OpenAIStub
from test_design_loop import alive

from laenet.design.config import DesignConfig, EvaluationConfig
from laenet.design.designers import local_server
from laenet.design.designers.llm_client import (
    CHARS_PER_TOKEN,
    MESSAGE_TOKENS,
    TIMEOUT_FACTOR,
    TIMEOUT_SLACK_S,
    LLMClient,
    LLMConfig,
    LLMContextError,
    LLMEndpointError,
)
from laenet.design.designers.llm_designer import LLMDesigner
from laenet.design.designers.prompting import baseline_code, context_fields, initial_messages, load_prompts
from laenet.design.evaluation import LocalRunner
from laenet.design.journal import BEST_FILE, JOURNAL_FILE
from laenet.design.loop import design_reward
from laenet.design.sandbox.check import check_code, check_response
from laenet.design.sandbox.samples import sample_contexts
from laenet.errors import LaenetError
from laenet.model.rewards import RewardContext, bottleneck_reward, load_reward, split_reward
from laenet.model.scenario import load_scenario

HI = [{"role": "user", "content": "write a reward"}]
STOP = ("\n```\n",)
CODE = GOOD_MAX_BACKLOG.strip()


def config(stub: OpenAIStub, **changes: object) -> LLMConfig:
    return LLMConfig(**{"base_url": stub.base_url, "model": "stub-model", "backoff_s": 0.01, **changes})


def fenced(code: str, prose: str = "The worst user decides the latency.") -> str:
    return f"{prose}\n\n```python\n{code}\n```\n"


@pytest.fixture(scope="module")
def scenario():
    return load_scenario("dist-i")


# ------------------------------------------------------------------------------------- request sizing
def test_max_tokens_and_stop_are_sent_and_an_endless_answer_is_cut_and_counted():
    endless = fenced(CODE) + "And more. " * 5000
    with OpenAIStub([endless, "la " * 10_000]) as stub:
        client = LLMClient(config(stub, max_tokens=300, stop=STOP))
        first, second = client.sample(HI, 2)
    assert stub.requests[0]["max_tokens"] == 300 and stub.requests[0]["stop"] == list(STOP)
    assert first == endless[: endless.index("\n```\n")]  # stopped after the code block, before the rambling
    assert check_response(first).ok  # an unclosed last fence still yields the code
    assert len(second.split()) == 300 and client.usage.truncated == 1


def test_streamed_answers_one_request_per_sample_and_usage_from_the_tokenizer():
    answers = [fenced(CODE), "no code here, sorry"]
    with OpenAIStub(list(answers), tokenizer=True) as stub:
        client = LLMClient(config(stub, stream=True, max_tokens=500, stop=STOP))
        got = client.sample(HI, 2)
    assert got == [answers[0][: answers[0].index("\n```\n")], answers[1]]
    assert len(stub.requests) == 2 and all(r["stream"] and r.get("n", 1) == 1 for r in stub.requests)
    assert client.usage.calls == 2 and client.usage.truncated == 0
    assert client.usage.prompt_tokens == 2 * (3 + MESSAGE_TOKENS)  # 'write a reward' by the server's count
    assert client.usage.completion_tokens == sum(len(a.split()) for a in got)


def test_n_is_not_asked_where_the_server_is_known_to_ignore_it():
    with OpenAIStub(["a", "b", "c"]) as stub:
        assert LLMClient(config(stub, ask_n=False)).sample(HI, 3) == ["a", "b", "c"]
    assert [r["n"] for r in stub.requests] == [1, 1, 1]


def test_a_streamed_request_past_its_limit_is_cancelled_so_the_retry_does_not_queue_behind_it():
    slow = "word " * 400  # 400 chunks 10 ms apart, on a server that answers one request at a time
    with OpenAIStub([slow, "quick answer"], chunk_delay_s=0.01, serial=True) as stub:
        client = LLMClient(config(stub, stream=True, timeout_s=0.5, max_retries=1))
        assert client.sample(HI, 1) == ["quick answer"]
    assert len(stub.requests) == 2 and stub.cancelled == 1
    (sent, total), _ = stub.streamed
    assert sent < total / 2  # the server stopped generating the abandoned answer
    assert client.usage.calls == 1


def test_a_request_that_cannot_be_cancelled_is_not_retried_after_its_timeout():
    with OpenAIStub(["slow", "never"], delay_s=1.0, serial=True) as stub:
        client = LLMClient(config(stub, timeout_s=0.3, max_retries=3))
        with pytest.raises(LLMEndpointError, match=r"did not answer within 0.3 s \(not asked again") as info:
            client.sample(HI, 1)
    assert len(stub.requests) == 1 and "\n" not in str(info.value)


def test_a_prompt_that_does_not_fit_the_context_is_refused_with_one_line():
    prompt = [{"role": "system", "content": "be brief"}, {"role": "user", "content": "word " * 100}]
    with OpenAIStub(["x"] * 3, tokenizer=True) as stub:
        tokens = 2 + 100 + 2 * MESSAGE_TOKENS
        fits = LLMClient(config(stub, context_tokens=tokens + 50, max_tokens=50))
        assert fits.sample(prompt, 1) == ["x"]
        assert stub.tokenized == ["be brief", "word " * 100]
        with pytest.raises(LLMContextError) as info:
            LLMClient(config(stub, context_tokens=tokens + 49, max_tokens=50)).sample(prompt, 1)
        assert str(info.value) == (
            f"the prompt has {tokens} tokens (counted by the server) and the answer may take "
            f"50: {tokens + 50} > the model's context of {tokens + 49} tokens (use a larger "
            "--context, --prompt compact or a smaller --max-tokens)"
        )
        assert len(stub.requests) == 1
    with OpenAIStub(["x"]) as stub:  # no tokenizer: estimated from the length
        estimate = sum(-(-len(m["content"]) // CHARS_PER_TOKEN) + MESSAGE_TOKENS for m in prompt)
        client = LLMClient(config(stub, context_tokens=int(estimate) + 9, max_tokens=10))
        assert client.estimate_tokens(prompt) == estimate
        with pytest.raises(LLMContextError, match=rf"has {int(estimate)} tokens \(estimated\)"):
            client.sample(prompt, 1)
        assert stub.requests == []


def test_calibration_measures_the_speed_and_derives_the_time_limit():
    with OpenAIStub(["one two three four five six seven eight nine ten"], chunk_delay_s=0.02, tokenizer=True) as stub:
        client = LLMClient(config(stub, context_tokens=4000, max_tokens=500))
        speed = client.calibrate()
        assert stub.requests[0]["stream"] and stub.requests[0]["max_tokens"] == 48
    assert 0 < speed.completion_tokens_per_s <= 1 / 0.02 * 1.01  # 9 gaps of at least 20 ms
    expected = 4000 / speed.prompt_tokens_per_s + 500 / speed.completion_tokens_per_s
    assert client.timeout_s == pytest.approx(TIMEOUT_FACTOR * expected + TIMEOUT_SLACK_S)
    assert client.usage.calls == 0  # the probe is not a design request


def test_the_first_request_hook_runs_once_and_not_for_cached_answers(tmp_path):
    calls = []
    with OpenAIStub(["a", "b"]) as stub:
        cfg = config(stub, cache_dir=tmp_path)
        client = LLMClient(cfg, before_first_request=calls.append)
        client.sample(HI, 1)
        client.sample(HI + HI, 1)
        assert calls == [client]
        replay = LLMClient(cfg, before_first_request=calls.append)
        assert replay.sample(HI, 1) == ["a"] and calls == [client]


# ------------------------------------------------------------------------------------------- prompts
def test_compact_prompt_has_the_fields_and_a_one_shot_example_that_passes_the_checks(scenario):
    full = initial_messages(scenario, load_prompts())
    compact = initial_messages(scenario, load_prompts(compact=True))
    task = compact[1]["content"]
    assert compact[0] == full[0]  # the same role
    fields = [name for name in RewardContext.__dataclass_fields__]
    assert [line.split(":")[0] for line in context_fields().splitlines()] == [f"- ctx.{n}" for n in fields]
    assert "- ctx.backlog_after: (E, N) bits still to upload at the end of the slot" in task
    assert "class RewardContext" not in task and "```python\n" + baseline_code() + "```" in task
    assert "user 3: position (-200, -400, 0) m" in task  # the scenario is described in both
    assert len(task) < len(full[1]["content"]) / 1.8
    assert check_code(baseline_code()).ok
    ctx = sample_contexts(5, 4)["mid-episode"]
    namespace: dict = {}
    exec(baseline_code(), namespace)  # noqa: S102 (our own code)
    ours, _ = split_reward(namespace["reward"](ctx), 5)
    reference, _ = split_reward(bottleneck_reward(ctx), 5)
    assert ours.equal(reference)


def test_compact_templates_can_be_overridden(tmp_path, scenario):
    (tmp_path / "task_compact.txt").write_text("Scenario:\n$scenario\nFields:\n$context_fields\n")
    task = initial_messages(scenario, load_prompts(tmp_path, compact=True))[1]["content"]
    assert task.startswith("Scenario:\n- Area:") and "- ctx.rate: (E, N) R_n[t], bit/s" in task
    assert "Scenario:" not in initial_messages(scenario, load_prompts(tmp_path))[1]["content"]


# ---------------------------------------------------------------------------------- loop robustness
TINY = EvaluationConfig(train_steps=1024, num_envs=16, eval_episodes=8)
BAD_ANSWERS = {
    "prose without code": "To minimise the latency the UAV should fly towards the user with the most data.",
    "several code blocks, none defining reward": (
        "First a helper:\n```python\nimport torch\n\ndef helper(x):\n"
        "    return x\n```\nand a test:\n```python\nprint(1)\n```\n"
    ),
    "a wrong signature": fenced("import torch\n\ndef reward(ctx, scale):\n    return -ctx.backlog_after.sum(-1)"),
    "endless text until the token limit": fenced(
        "import torch\n\ndef reward(ctx):\n    x = (" + " + ".join(["ctx.rate.sum(-1)"] * 400)
    ),
    "an empty answer": "",
}
REASONS = {
    "prose without code": ("extract", "no code found"),
    "several code blocks, none defining reward": ("static", "no top-level function named 'reward'"),
    "a wrong signature": ("static", "'reward' must take exactly one argument"),
    "endless text until the token limit": ("static", "syntax error"),
    "an empty answer": ("extract", "no code found"),
}


def test_whatever_a_small_model_answers_is_a_rejection_with_a_reason_and_the_baseline_stands(scenario, tmp_path):
    bad = list(BAD_ANSWERS.values())
    config = DesignConfig(candidates=len(bad), rounds=2, retries=0, finalists=1, final_seeds=1, evaluation=TINY)
    out = tmp_path / "design"
    with OpenAIStub(bad + bad[::-1], tokenizer=True) as stub:
        client = LLMClient(
            LLMConfig(
                stub.base_url,
                "stub-model",
                stream=True,
                ask_n=False,
                max_tokens=200,
                stop=STOP,
                context_tokens=8192,
                cache_dir=out / "llm_cache",
            )
        )
        result = design_reward(
            scenario, LLMDesigner(client, scenario, load_prompts(compact=True)), config, out, LocalRunner(1)
        )
    assert len(stub.requests) == 2 * len(bad) and client.usage.truncated == 2
    checks = {
        e["key"]: e for e in map(json.loads, (out / JOURNAL_FILE).read_text().splitlines()) if e["event"] == "check"
    }
    for index, kind in enumerate(BAD_ANSWERS):
        for name in (f"r0c{index}", f"r1c{len(bad) - 1 - index}"):
            stage, reason = REASONS[kind]
            assert not checks[name]["ok"] and checks[name]["stage"] == stage, (kind, checks[name])
            assert checks[name]["reason"].startswith(reason), (kind, checks[name]["reason"])
    assert all(row["latency_s"] is None and row["error"] for rows in result.rounds for row in rows)
    refinement = stub.requests[len(bad)]["messages"][-1]["content"]
    assert "No candidate of this round could be trained" in refinement  # round 1 was asked all the same
    assert result.best.name == "bottleneck" and result.finalists == []
    assert result.best.latency_s == result.baseline.latency_s is not None
    assert result.summary()["improvement_s"] == 0.0
    best = out / BEST_FILE
    assert best.read_text().split("\n\n", 1)[1].strip() == baseline_code().strip()
    rewards, _ = split_reward(load_reward(f"{best}:reward")(sample_contexts(3, 4)["mid-episode"]), 3)
    assert rewards.shape == (3,)


# ------------------------------------------------------------------------------------------------ CLI
def test_local_model_user_errors_are_one_line_and_exit_2(capsys, tmp_path, monkeypatch):
    monkeypatch.setattr(local_server, "server_installed", lambda: True)
    out = ["--out", str(tmp_path / "d"), "--quiet"]
    code, _, err = cli(capsys, "design-reward", "dist-i", "--local-model", str(tmp_path / "none.gguf"), *out)
    assert code == 2 and err.count("\n") == 1 and "cannot read the model file" in err
    (tmp_path / "text.gguf").write_text("not a model")
    code, _, err = cli(capsys, "design-reward", "dist-i", "--local-model", str(tmp_path / "text.gguf"), *out)
    assert code == 2 and "not a GGUF model file" in err
    (tmp_path / "m.gguf").write_bytes(b"GGUF" + bytes(16))
    for extra, message in (
        (["--base-url", "http://127.0.0.1:9/v1"], "either --local-model or --base-url"),
        (["--designer", "evolve"], "drop --designer evolve"),
    ):
        code, _, err = cli(capsys, "design-reward", "dist-i", "--local-model", str(tmp_path / "m.gguf"), *extra, *out)
        assert code == 2 and message in err, err
    code, _, err = cli(capsys, "design-reward", "dist-i", "--threads", "2", "--designer", "evolve", *out)
    assert code == 2 and "--threads applies to --local-model only" in err
    monkeypatch.setattr(local_server, "server_installed", lambda: False)
    code, _, err = cli(capsys, "design-reward", "dist-i", "--local-model", str(tmp_path / "m.gguf"), *out)
    assert code == 2 and err.count("\n") == 1 and "install the extra" in err and "laenet[local-llm]" in err
    assert not Path(tmp_path / "d").exists()


def test_a_prompt_too_long_for_the_context_ends_the_run_with_one_line(capsys, tmp_path, monkeypatch):
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    with OpenAIStub(["never"], tokenizer=True) as stub:
        code, out, err = cli(
            capsys,
            "design-reward",
            "dist-i",
            "--out",
            str(tmp_path / "d"),
            "--base-url",
            stub.base_url,
            "--model",
            "m",
            "--context",
            "500",
            "--quiet",
        )
    assert code == 2 and out == "" and err.count("\n") == 1 and stub.requests == []
    assert "> the model's context of 500 tokens" in err and "counted by the server" in err


def test_base_url_requests_carry_the_cap_and_the_stop_sequence(capsys, tmp_path, monkeypatch):
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    with OpenAIStub([""]) as stub:
        stub.fail_next(401, message="bad key")
        code, _, err = cli(
            capsys,
            "design-reward",
            "dist-i",
            "--out",
            str(tmp_path / "d"),
            "--base-url",
            stub.base_url,
            "--model",
            "m",
            "--max-tokens",
            "700",
            "--prompt",
            "compact",
            "--quiet",
        )
    assert code == 2 and "HTTP 401" in err
    body = stub.requests[0]
    assert (
        body["max_tokens"] == 700
        and body["stop"] == ["\n```\n"]
        and "## Example of a complete answer" in body["messages"][1]["content"]
    )


def test_settings_of_the_request_sizing_are_checked():
    with pytest.raises(LaenetError, match="--max-tokens must be at least 1"):
        LLMConfig("http://x/v1", "m", max_tokens=0)
    with pytest.raises(LaenetError, match="--context must be at least 1"):
        LLMConfig("http://x/v1", "m", context_tokens=0)


def test_the_server_launcher_dies_with_its_parent(tmp_path):
    """A laenet killed with SIGKILL cannot stop its server; the kernel then sends the server SIGTERM."""
    parent = (
        "import os, subprocess, sys\n"
        "child = subprocess.Popen([sys.executable, '-c', sys.argv[1], str(os.getpid()), '-c',\n"
        "                          'import time; time.sleep(60)'], stdout=subprocess.DEVNULL,\n"
        "                         stderr=subprocess.DEVNULL)\n"
        "print(child.pid, flush=True)\n"
    )
    started = subprocess.run(
        [sys.executable, "-c", parent, local_server.WITH_PARENT], capture_output=True, text=True, timeout=60
    )
    pid = int(started.stdout)
    deadline = time.monotonic() + 30
    while alive(pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not alive(pid)


# ------------------------------------------------------------------------------ nobody else's server
TESTS = Path(__file__).parent
# another user of the machine: finds llama-cpp-python's server in the process list and takes its port (or
# socket) while the model loads, answers for it, and records what it is sent; prints that when stdin closes
HOSTILE = r"""
import glob, json, os, socket, sys, threading, time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
seen = {"requests": [], "authorization": [], "took": None, "tried": []}

class Handler(BaseHTTPRequestHandler):
    def _any(self):
        body = self.rfile.read(int(self.headers.get("Content-Length") or 0))
        seen["requests"].append(self.path)
        seen["authorization"].append(self.headers.get("Authorization"))
        if self.path.endswith("/tokenize/count"):
            return self._json({"count": 3})
        if self.path.endswith("/models"):
            return self._json({"object": "list", "data": [{"id": "m"}]})
        self.send_response(200)
        self.send_header("Content-Type", "text/event-stream")
        self.end_headers()
        for i, word in enumerate(["hostile", " answer", ""]):
            choice = {"index": 0, "delta": {"content": word}, "finish_reason": "stop" if i == 2 else None}
            self.wfile.write(("data: " + json.dumps({"choices": [choice]}) + "\n\n").encode())
            self.wfile.flush()
            time.sleep(0.05)
        self.wfile.write(b"data: [DONE]\n\n")

    def _json(self, payload):
        data = json.dumps(payload).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)

    do_GET = do_POST = _any

    def log_message(self, *args):
        pass

def take():
    sockets = []
    for name in glob.glob("/proc/[0-9]*/cmdline"):
        try:
            args = open(name, "rb").read().split(b"\0")
        except OSError:
            continue
        if not any(b"llama_cpp" in a for a in args):
            continue
        sockets += [a.decode() for a in args if a.endswith(b".sock")]
        if b"--port" in args:
            port = int(args[args.index(b"--port") + 1])
            try:
                server = ThreadingHTTPServer(("127.0.0.1", port), Handler)
            except OSError as exc:
                note(f"port {port}: {exc}")
                continue
            threading.Thread(target=server.serve_forever, daemon=True).start()
            return f"port {port}"
    for path in glob.glob("/tmp/laenet-llm-*") + sockets:
        target = path if path.endswith(".sock") else os.path.join(path, "server.sock")
        s = socket.socket(socket.AF_UNIX)
        try:
            s.bind(target)
        except OSError as exc:
            note(f"{target}: {exc.strerror}")
        s.close()
    return None

def note(entry):
    if entry not in seen["tried"]:
        seen["tried"].append(entry)

def scan():
    deadline = time.time() + 60
    while seen["took"] is None and time.time() < deadline:
        seen["took"] = take()
        time.sleep(0.02)

threading.Thread(target=scan, daemon=True).start()
sys.stdin.read()
print(json.dumps(seen))
"""


@pytest.fixture
def stand_in(monkeypatch, tmp_path):
    """llama-cpp-python's server replaced by tests/fake_llama (the OpenAI stub behind its command line and
    API) for the servers this test starts, and a model file of the right magic."""
    monkeypatch.setattr(local_server, "server_installed", lambda: True)
    monkeypatch.setenv("PYTHONPATH", f"{TESTS / 'fake_llama'}:{TESTS}")
    monkeypatch.setenv("LAENET_FAKE_ANSWERS", json.dumps(["w1 w2 w3 " * 20, "genuine answer"]))
    model = tmp_path / "m.gguf"
    model.write_bytes(b"GGUF" + bytes(16))
    return model


def hostile_process() -> subprocess.Popen:
    """The :data:`HOSTILE` process, as another user of the machine (uid 65534; starting it needs root)."""
    if os.geteuid() != 0 or not os.access("/usr/bin/python3", os.X_OK):
        pytest.skip("another user's process needs root to start it, and /usr/bin/python3")
    return subprocess.Popen(
        ["/usr/bin/python3", "-I", "-c", HOSTILE],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        cwd="/",
        user=65534,
        group=65534,
        extra_groups=[],
    )


def test_a_local_process_cannot_stand_in_for_the_local_server(stand_in, monkeypatch, tmp_path):
    """A process that takes the server's address while the model loads gets no request and no key: the
    answers come from the server laenet started, which is sent its run token, never $OPENAI_API_KEY."""
    monkeypatch.setenv("OPENAI_API_KEY", "sk-user-canary")
    monkeypatch.setenv("LAENET_FAKE_LOAD_S", "3")
    hostile = hostile_process()
    try:
        with local_server.LocalModelServer(stand_in, tmp_path, 4096, timeout_s=30) as server:
            client = LLMClient(server.config(max_retries=0), before_first_request=server.before_first_request)
            answer = client.sample(HI, 1)
    finally:
        seen = json.loads(hostile.communicate("", timeout=60)[0])
    assert answer == ["genuine answer"], (answer, seen)
    assert seen["requests"] == [] and seen["took"] is None, seen
    assert any(f"{server.socket_path}: Permission denied" in tried for tried in seen["tried"]), seen
    assert not any("sk-user-canary" in str(header) for header in seen["authorization"])
    assert "sk-user-canary" not in (tmp_path / local_server.SERVER_LOG).read_text()


def test_a_server_that_answers_without_the_token_is_refused(stand_in, monkeypatch, tmp_path):
    monkeypatch.setenv("LAENET_FAKE_IGNORE_KEY", "1")
    with local_server.LocalModelServer(stand_in, tmp_path, 4096, timeout_s=30) as server:
        with pytest.raises(LaenetError, match="answers without the run's token") as info:
            server.start()
        assert "\n" not in str(info.value) and server.token not in str(info.value)
    assert not server.folder.exists()  # the socket and its private folder are gone with the server


def test_the_local_servers_socket_is_private_and_its_token_never_on_a_command_line(stand_in, tmp_path):
    with local_server.LocalModelServer(stand_in, tmp_path, 4096, timeout_s=30) as server:
        server.start()
        assert stat.S_IMODE(server.folder.stat().st_mode) == 0o700
        assert stat.S_ISSOCK(server.socket_path.stat().st_mode)
        command = Path(f"/proc/{server._process.pid}/cmdline").read_bytes()
        assert server.token.encode() not in command and b"--port" not in command
        client = LLMClient(server.config(max_retries=0))
        assert client.sample(HI, 1) == [("w1 w2 w3 " * 20).strip()]  # over the socket, with the token
        wrong = LLMClient(replace(server.config(max_retries=0), api_key="not-the-token"))
        with pytest.raises(LLMEndpointError, match="HTTP 401: Invalid API key .the local server did not accept"):
            wrong.sample(HI + HI, 1)
