"""LLM-side infrastructure of reward design: prompts, the OpenAI-compatible client, the candidate checker."""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import re
import socket
import stat
import time
from pathlib import Path

import pytest
import torch
from cli_runner import run_cli as cli
from openai_stub import CANDIDATES, GOOD_MAX_BACKLOG, OpenAIStub, RawEndpoint, completion, json_reply

from laenet.design.config import DesignConfig, EvaluationConfig
from laenet.design.designers.llm_client import (
    MAX_ANSWER_BYTES,
    LLMBudgetError,
    LLMClient,
    LLMConfig,
    LLMEndpointError,
)
from laenet.design.designers.llm_designer import LLMDesigner
from laenet.design.designers.prompting import (
    CandidateFeedback,
    describe_scenario,
    initial_messages,
    load_prompts,
    refinement_messages,
)
from laenet.design.evaluation import LocalRunner
from laenet.design.journal import JOURNAL_FILE, KEY_FILE, Journal, _normalised
from laenet.design.loop import design_reward
from laenet.design.sandbox.check import (
    CheckResult,
    check_response,
    check_responses,
    extract_code,
    run_check,
    static_check,
    write_reward_module,
)
from laenet.design.sandbox.limits import SandboxLimits
from laenet.design.sandbox.samples import sample_contexts
from laenet.design.sandbox.static_rules import MAX_CODE_ANSWER_CHARS
from laenet.design.sandbox.untrusted import strict_json
from laenet.errors import LaenetError
from laenet.model.rewards import LAENET_WRITTEN, MODEL_WRITTEN, RewardContext, load_reward, provenance_of, split_reward
from laenet.model.scenario import load_scenario

HI = [{"role": "user", "content": "write a reward"}]
LIMITS = SandboxLimits(time_s=1.0, memory_mb=256)
TINY_DESIGN = EvaluationConfig(train_steps=1024, num_envs=16, eval_episodes=16)


def config(stub: OpenAIStub, **changes: object) -> LLMConfig:
    return LLMConfig(**{"base_url": stub.base_url, "model": "stub-model", "backoff_s": 0.01, **changes})


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def scenario():
    return load_scenario("dist-i")


@pytest.fixture(scope="module", autouse=True)
def warm_sandbox() -> None:
    """Check an honest candidate once (the first start of a child reads torch from disk)."""
    assert run_check("def reward(ctx):\n    return ctx.rate.sum(dim=-1)\n", LIMITS) == ("passed", "")


# ------------------------------------------------------------------------------------------------ LLM
def test_k_samples_in_one_request_with_usage_and_api_key(monkeypatch):
    monkeypatch.setenv("MY_KEY", "sk-test")
    with OpenAIStub(["a", "b", "c"]) as stub:
        client = LLMClient(config(stub, api_key_env="MY_KEY", temperature=0.7))
        assert client.sample(HI, 3) == ["a", "b", "c"]
    assert len(stub.requests) == 1
    assert stub.requests[0]["n"] == 3 and stub.requests[0]["temperature"] == 0.7
    assert stub.requests[0]["model"] == "stub-model" and stub.requests[0]["messages"] == HI
    assert stub.headers[0]["authorization"] == "Bearer sk-test"
    assert client.usage.calls == 1 and client.usage.completion_tokens == 3 and client.usage.prompt_tokens == 3


def test_no_key_without_env(monkeypatch):
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    with OpenAIStub(["a"]) as stub:
        LLMClient(config(stub)).sample(HI, 1)
    assert "authorization" not in stub.headers[0]


def test_server_that_ignores_n_is_asked_once_per_sample():
    with OpenAIStub(["a", "b", "c", "d"], max_choices=1) as stub:
        client = LLMClient(config(stub))
        assert client.sample(HI, 3) == ["a", "b", "c"]
        assert client.sample(HI + [{"role": "user", "content": "again"}], 1) == ["d"]
    assert [r["n"] for r in stub.requests] == [3, 1, 1, 1]
    assert client.usage.calls == 4


def test_server_that_rejects_n_is_asked_once_per_sample():
    with OpenAIStub(["a", "b"]) as stub:
        stub.fail_next(400, message="n must be 1")
        assert LLMClient(config(stub)).sample(HI, 2) == ["a", "b"]
    assert [r["n"] for r in stub.requests] == [2, 1, 1]


def test_cache_replays_without_calls(tmp_path):
    with OpenAIStub(["a", "b", "c"]) as stub:
        first = LLMClient(config(stub, cache_dir=tmp_path / "cache")).sample(HI, 2)
        replay = LLMClient(config(stub, cache_dir=tmp_path / "cache"))
        assert replay.sample(HI, 2) == first == ["a", "b"]
        assert len(stub.requests) == 1 and replay.usage.calls == 0 and replay.usage.cache_hits == 2
        assert replay.sample(HI, 3) == ["a", "b", "c"]  # only the new sample index is asked for
        assert stub.requests[-1]["n"] == 1
        other = LLMClient(config(stub, cache_dir=tmp_path / "cache", temperature=0.2))
        with pytest.raises(LLMEndpointError, match="no scripted answer"):  # another temperature: a miss
            other.sample(HI, 1)


def test_budget_of_calls_and_tokens():
    with OpenAIStub(["a", "b", "c"]) as stub:
        client = LLMClient(config(stub, budget_calls=1))
        client.sample(HI, 1)
        with pytest.raises(LLMBudgetError, match="1 calls made, the budget is 1"):
            client.sample(HI + HI, 1)
        assert len(stub.requests) == 1
        tokens = LLMClient(config(stub, budget_tokens=4))
        tokens.sample(HI, 1)  # 3 prompt + 1 completion tokens
        with pytest.raises(LaenetError, match="4 tokens used, the budget is 4"):
            tokens.sample(HI + HI, 1)
        assert len(stub.requests) == 2


def test_unreachable_endpoint_fails_fast_with_one_line():
    url = f"http://127.0.0.1:{free_port()}/v1"
    start = time.monotonic()
    with pytest.raises(LaenetError) as info:
        LLMClient(LLMConfig(url, "m", max_retries=2, backoff_s=0.01)).sample(HI, 1)
    assert time.monotonic() - start < 5.0
    message = str(info.value)
    assert message.startswith(f"LLM endpoint {url} unreachable: ") and "\n" not in message


def test_retry_on_5xx_and_429_then_success():
    with OpenAIStub(["ok"]) as stub:
        stub.fail_next(500)
        stub.fail_next(429)
        client = LLMClient(config(stub))
        assert client.sample(HI, 1) == ["ok"]
    assert len(stub.requests) == 3 and client.usage.calls == 1


def test_retries_exhausted_and_client_errors():
    with OpenAIStub(["never"]) as stub:
        stub.fail_next(503, times=3, message="overloaded")
        with pytest.raises(LLMEndpointError, match=r"answered HTTP 503: overloaded"):
            LLMClient(config(stub, max_retries=2)).sample(HI, 1)
        assert len(stub.requests) == 3
        stub.fail_next(401, message="bad key")
        with pytest.raises(LLMEndpointError, match=r"HTTP 401: bad key \(check the API key in \$OPENAI_API_KEY\)"):
            LLMClient(config(stub)).sample(HI, 1)
        assert len(stub.requests) == 4  # no retry


def test_answers_that_are_not_chat_completions():
    with OpenAIStub(["never"]) as stub:
        with pytest.raises(LLMEndpointError, match=r"HTTP 404: no route /chat/completions \(check the model name"):
            LLMClient(config(stub, base_url=stub.base_url.removesuffix("/v1"))).sample(HI, 1)
        stub.fail_next(200, message="a login page", html=True)
        with pytest.raises(LLMEndpointError, match="did not answer with chat-completion choices"):
            LLMClient(config(stub)).sample(HI, 1)


def test_timeout_is_reported():
    with OpenAIStub(["slow"], delay_s=1.0) as stub:
        with pytest.raises(LLMEndpointError, match="did not answer within 0.2 s"):
            LLMClient(config(stub, timeout_s=0.2, max_retries=0)).sample(HI, 1)


def test_bad_settings_are_user_errors():
    with pytest.raises(LaenetError, match="budget of calls"):
        LLMConfig("http://x/v1", "m", budget_calls=0)
    with pytest.raises(LaenetError, match="timeout"):
        LLMConfig("http://x/v1", "m", timeout_s=0)


# -------------------------------------------------------------------------------- a hostile endpoint
def raw_config(endpoint: RawEndpoint, tmp_path: Path, **changes: object) -> LLMConfig:
    return LLMConfig(
        **{"base_url": endpoint.base_url, "model": "m", "max_retries": 0, "cache_dir": tmp_path / "cache", **changes}
    )


def one_line_error(client: LLMClient) -> str:
    with pytest.raises(LLMEndpointError) as info:
        client.sample(HI, 1)
    message = str(info.value)
    assert "\n" not in message and "\x1b" not in message, message
    return message


def test_a_huge_answer_is_given_up_on_at_the_cap_and_never_cached(tmp_path):
    """48 MB of answer, announced or not: reading stops at the cap (a choice's MAX_ANSWER_BYTES), and nothing
    reaches the cache."""
    big = json.dumps(completion("x" * (48 << 20))).encode()

    def unannounced(request):  # no Content-Length: the body ends when the connection closes
        request.send_response(200)
        request.send_header("Content-Type", "application/json")
        request.send_header("Connection", "close")
        request.end_headers()
        for start in range(0, len(big), 1 << 16):
            request.send(big[start : start + (1 << 16)])

    for handler, reason in ((json_reply(None, raw=big), "announced a body of"), (unannounced, "sent more than")):
        with RawEndpoint(handler) as endpoint:
            message = one_line_error(LLMClient(raw_config(endpoint, tmp_path)))
            endpoint.closed.wait(10)
        assert reason in message and str(MAX_ANSWER_BYTES) in message, message
        assert endpoint.sent < 12 << 20  # the cap plus what the sockets' buffers took before the client left
        assert not (tmp_path / "cache").exists() or not any((tmp_path / "cache").iterdir())


def drip(total: int, every_s: float, stream: bool = False):
    """A handler that sends its headers, then one byte every ``every_s`` seconds, ``total`` bytes in all."""

    def handler(request):
        request.send_response(200)
        request.send_header("Content-Type", "text/event-stream" if stream else "application/json")
        request.send_header("Content-Length", str(total))
        request.end_headers()
        for _ in range(total):
            request.send(b":" if stream else b" ")  # an SSE comment, or JSON's whitespace: nothing ever parses
            time.sleep(every_s)

    return handler


@pytest.mark.parametrize("stream", [False, True])
def test_a_dripped_body_ends_at_the_requests_deadline(stream, tmp_path):
    """One byte every 0.5 s keeps no read waiting longer than a per-read timeout would allow, yet the request
    ends at its one deadline (2 s), long before the 60 bytes are sent."""
    with RawEndpoint(drip(60, 0.5, stream)) as endpoint:
        client = LLMClient(raw_config(endpoint, tmp_path, timeout_s=2.0, stream=stream))
        message = one_line_error(client)
        assert endpoint.closed.wait(10)  # the client went away...
    assert "did not answer within 2 s" in message, message
    assert endpoint.sent < 20  # ... after about 4 of the 60 bytes


def test_no_redirect_is_followed(tmp_path, monkeypatch):
    """A 307 to another host (or to the same one) is an error naming where it pointed; the prompt and the key
    go nowhere else."""
    with OpenAIStub(["elsewhere"]) as other:

        def redirect(request):
            request.send_response(307)
            request.send_header("Location", f"{other.base_url}/chat/completions")
            request.send_header("Content-Length", "0")
            request.end_headers()

        with RawEndpoint(redirect) as endpoint:
            monkeypatch.setenv("OPENAI_API_KEY", "sk-not-for-them")
            message = one_line_error(LLMClient(raw_config(endpoint, tmp_path)))
        assert other.requests == [] and other.headers == []
    assert "answered HTTP 307: a redirect to http://127.0.0.1:" in message and "follows no redirect" in message


@pytest.mark.parametrize(
    "body, reason",
    [
        (completion(usage={"prompt_tokens": "many", "completion_tokens": 1}), "usage.prompt_tokens: Input should be"),
        (completion(choices=["str"]), "choices.0: Input should be a valid dictionary"),
        (completion(content=["not", "text"]), "choices.0.message.content: Input should be a valid string"),
        (completion(usage={"prompt_tokens": -5}), "usage.prompt_tokens: Input should be greater than or equal to 0"),
        (completion(usage={"prompt_tokens": 10**30}), "usage.prompt_tokens: Input should be less than or equal"),
        (b'{"choices": [{"message": {"content": "x"}}], "usage": {"prompt_tokens": 1e999}}', "beyond a float"),
        (b'{"choices": [{"message": {"content": "x"}}], "usage": {"prompt_tokens": NaN}}', "NaN is not a JSON"),
        (b'{"choices": [{"message": {"content": "\xff"}}]}', "not UTF-8"),
        (b"[" * 5000 + b"]" * 5000, "nested more than"),
    ],
)
def test_a_reply_of_another_form_is_one_line_and_no_traceback(body, reason, tmp_path):
    handler = json_reply(None, raw=body) if isinstance(body, bytes) else json_reply(body)
    with RawEndpoint(handler) as endpoint:
        message = one_line_error(LLMClient(raw_config(endpoint, tmp_path)))
    assert reason in message, message
    assert not (tmp_path / "cache").exists() or not any((tmp_path / "cache").iterdir())


def test_a_hostile_reply_ends_design_reward_with_one_line_and_keeps_the_journal(capsys, tmp_path, monkeypatch):
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    body = completion(usage={"prompt_tokens": "many"})
    with RawEndpoint(json_reply(body)) as endpoint:
        code, out, err = cli(
            capsys,
            *("design-reward", "dist-i", "--base-url", endpoint.base_url, "--model", "m", "--quiet"),
            *("--out", str(tmp_path / "d"), "--llm-retries", "0"),
        )
    assert code == 2 and out == "" and err.count("\n") == 1 and "unknown form: usage.prompt_tokens" in err, err
    events = [json.loads(line) for line in (tmp_path / "d" / JOURNAL_FILE).read_text().splitlines()]
    assert [e["event"] for e in events] == ["run"]  # the run, kept: --resume asks again


def test_strict_json_refuses_what_json_would_let_through():
    assert strict_json(b'{"a": [1, 2.5, "\\u00e9"]}') == {"a": [1, 2.5, "\u00e9"]}
    for bad in (b"Infinity", b"-Infinity", b"NaN", b"1e400", b"[1e999]", b"\xc3", b"1" * 5000):
        with pytest.raises(ValueError):
            strict_json(bad)


# ------------------------------------------------------------------------------------------- checking
GOOD = ["good_max_backlog", "good_throughput", "good_json"]
BAD = [
    ("syntax_error", "static", "syntax error line 4: "),
    ("imports_os", "static", "forbidden import 'os'"),
    ("nan", "runtime", "returned NaN on the 'last uploads' sample"),
    ("wrong_shape", "runtime", "returned shape (8, 4), expected (8,)"),
]
RUNTIME = [
    ("def reward(ctx):\n    return ctx.rate.sum(-1).long()", "returned dtype torch.int64"),
    ("def reward(ctx):\n    return 1.0", "returned float, expected a torch tensor of shape (8,)"),
    (
        "def reward(ctx):\n    return ctx.rate.sum(-1).squeeze()",
        "returned shape (), expected (1,) on the 'single env'",
    ),
    ("def reward(ctx):\n    return (ctx.rate.sum(-1), {'x': ctx.rate})", "component 'x' returned shape (8, 4)"),
    ("def reward(ctx):\n    r = ctx.rate.sum(-1)\n    return r, {'x': r / 0}", "component 'x' returned inf"),
    ("def reward(ctx):\n    return ctx.rate.sum(-1), [1]", "returned components of type list"),
    ("def reward(ctx):\n    return ctx.rate.sum(-1), {}, 1", "returned a tuple of 3 items"),
    (
        "def reward(ctx):\n    ctx.backlog_after.clamp_(min=1.0)\n    return ctx.rate.sum(-1)",
        "modified ctx.backlog_after in place",
    ),
    ("def reward(ctx):\n    return ctx.rate.sum(-1) / ctx.slot_s.shape", "raised AttributeError: "),
    ("def reward(ctx):\n    x = [1]\n    return x[3]", "raised IndexError: list index out of range (line 3)"),
    (
        "import torch\nT = 1 // 0\ndef reward(ctx):\n    return ctx.rate.sum(-1)",
        "failed when its module ran: ZeroDivisionError",
    ),
]
ORDINARY = (
    '"""A reward."""\nfrom __future__ import annotations\nimport math\nimport torch\n'
    "import torch.nn.functional as F\nfrom torch import Tensor\nSCALE: float = 1.0e-6\n\n"
    "def helper(x: Tensor) -> Tensor:\n    return F.relu(x)\n\n"
    "def reward(ctx: RewardContext, weight: float = 0.5) -> tuple[Tensor, dict[str, Tensor]]:\n"
    "    _eps = 1e-9\n    r = -helper(ctx.backlog_after).max(dim=-1).values * SCALE * weight\n"
    '    return r + math.log(1.0) + _eps, {"r": r}\n'
)


@pytest.fixture(scope="module")
def checked() -> dict[str, CheckResult]:
    """The verdicts of every candidate of the checking tests below, from one call of check_responses: each in
    an isolated check child of its own, two at a time (the order of the answers is kept: the keys)."""
    answers = {name: CANDIDATES[name] for name in GOOD + [name for name, _, _ in BAD]}
    answers |= {code: f"```python\n{code}\n```" for code, _ in RUNTIME}
    answers[ORDINARY] = f"```python\n{ORDINARY}```"
    return dict(zip(answers, check_responses(list(answers.values()), LIMITS, workers=2)))


@pytest.mark.parametrize("name", GOOD)
def test_good_candidates_pass(name, checked):
    result = checked[name]
    assert result.ok and result.stage == "passed" and result.reason == "" and "def reward" in result.code


@pytest.mark.parametrize("name, stage, reason", BAD)
def test_bad_candidates_are_rejected_with_the_reason(name, stage, reason, checked):
    result = checked[name]
    assert not result.ok and result.stage == stage and reason in result.reason, result.reason


def test_infinite_loop_is_killed_within_the_limit():
    start = time.monotonic()
    assert check_response(CANDIDATES["good_max_backlog"], LIMITS).ok
    startup = time.monotonic() - start  # a child's start (importing torch) is not charged to the candidate
    start = time.monotonic()
    result = check_response(CANDIDATES["infinite_loop"], LIMITS)
    elapsed = time.monotonic() - start
    assert (result.stage, result.reason) == ("runtime", "timed out after 1 s")
    assert LIMITS.time_s <= elapsed < startup + LIMITS.time_s + 5.0
    assert multiprocessing.active_children() == []


def test_memory_bomb_is_stopped_and_the_limit_leaves_room_below_it():
    limits = SandboxLimits(time_s=30.0, memory_mb=128)
    result = check_response(CANDIDATES["memory_bomb"], limits)
    assert (result.stage, result.reason) == ("runtime", "exceeded the memory limit of 128 MB")
    modest = (
        "import torch\n\ndef reward(ctx):\n    scratch = torch.ones(2 ** 22)\n"
        "    return ctx.rate.sum(dim=-1) * scratch[0]\n"
    )  # 16 MB, well below the limit
    assert run_check(modest, limits) == ("passed", "")


@pytest.mark.parametrize(
    "code, reason",
    [
        ("import torch.hub\ndef reward(ctx):\n    return ctx.rate.sum(-1)", "forbidden attribute 'hub'"),
        ("from os import path\ndef reward(ctx):\n    return ctx.rate.sum(-1)", "forbidden import 'os'"),
        ("from . import x\ndef reward(ctx):\n    return ctx.rate.sum(-1)", "forbidden import '.'"),
        ("from torch import *\ndef reward(ctx):\n    return ctx.rate.sum(-1)", "star import"),
        ("from torch import load\ndef reward(ctx):\n    return ctx.rate.sum(-1)", "forbidden attribute 'load'"),
        (
            "import torch\ndef reward(ctx):\n    torch.save(ctx.rate, 'x')\n    return ctx.rate.sum(-1)",
            "forbidden attribute 'save' (line 3)",
        ),
        (
            "import torch\ndef reward(ctx):\n    torch.set_default_dtype(torch.float32)\n    return ctx.rate.sum(-1)",
            "forbidden attribute 'set_default_dtype'",
        ),
        ("import torch\ndef reward(ctx):\n    return ctx.rate.sum(-1) + torch.rand(1)", "random numbers ('rand'"),
        ("def reward(ctx):\n    return eval('ctx.rate.sum(-1)')", "forbidden name 'eval'"),
        ("def reward(ctx):\n    f = open\n    return ctx.rate.sum(-1)", "forbidden name 'open'"),
        ("def reward(ctx):\n    print(ctx.rate)\n    return ctx.rate.sum(-1)", "forbidden name 'print'"),
        ("def reward(ctx):\n    return getattr(ctx, 'rate').sum(-1)", "forbidden name 'getattr'"),
        ("def reward(ctx):\n    return ctx.__class__", "private or dunder attribute '__class__'"),
        ("def reward(ctx):\n    return ctx.rate._values()", "private or dunder attribute '_values'"),
        ("def reward(ctx):\n    return __builtins__", "dunder name '__builtins__'"),
        ("X = 1\ndef reward(ctx):\n    global X\n    return ctx.rate.sum(-1)", "'global' statement (line 3)"),
        ("def reward(ctx):\n    return ctx.rate.sum(-1)\nwhile True:\n    pass", "top-level 'While' statement"),
        ("if __name__ == '__main__':\n    pass\ndef reward(ctx):\n    return 0", "dunder name '__name__'"),
        ("def score(ctx):\n    return ctx.rate.sum(-1)", "no top-level function named 'reward'"),
        ("def reward(ctx, scale):\n    return ctx.rate.sum(-1)", "exactly one argument"),
        ("def reward():\n    return 0", "exactly one argument"),
        ("reward = 3", "no top-level function named 'reward'"),
        ("def reward(ctx):\n    return ctx.rate.sum(-1) / ctx.missing", "forbidden attribute 'missing' (line 2)"),
    ],
)
def test_static_rules(code, reason):
    problem = static_check(code)
    assert problem is not None and reason in problem, problem


# Names resolve by scope: an import (or any binding) of a builtin's name anywhere in the file once switched the
# builtin check off for the whole file, so that `exec` / `getattr` reached the real builtins elsewhere.
SHADOWING = [
    (
        "import math as exec\ndef unused():\n    return 0\ndef reward(ctx):\n    exec('x = 1')\n"
        "    return ctx.rate.sum(-1)",
        "forbidden name 'exec' (line 5)",  # `exec` is the builtin everywhere: rejected where it is used
    ),
    (
        "import math as exec\ndef reward(ctx):\n    return ctx.rate.sum(-1)",
        "the builtin name 'exec' is imported (line 1)",
    ),
    (
        "def helper():\n    import torch as getattr\n    return getattr\ndef reward(ctx):\n"
        "    return getattr(ctx, 'rate').sum(-1)",
        "forbidden name 'getattr' (line 3)",
    ),
    ("from math import pow\ndef reward(ctx):\n    return ctx.rate.sum(-1)", "the builtin name 'pow' is imported"),
    ("def reward(ctx):\n    open = 1\n    return ctx.rate.sum(-1)", "the builtin name 'open' is assigned (line 2)"),
    ("def reward(ctx, eval=0):\n    return ctx.rate.sum(-1)", "the builtin name 'eval' is a parameter"),
    ("def vars():\n    return 0\ndef reward(ctx):\n    return ctx.rate.sum(-1)", "the builtin name 'vars' is defined"),
    (
        "def reward(ctx):\n    return sum(ctx.rate[:, i] for type in range(2) for i in range(2))",
        "the builtin name 'type' is assigned",
    ),
    (
        "import torch\ndef reward(ctx):\n    torch = ctx\n    return torch.rate.sum(-1)",
        "'torch' is both imported (line 1) and assigned (line 3)",
    ),
    (
        "import math as m\ndef f():\n    import torch as m\n    return m\n"
        "def reward(ctx):\n    return ctx.rate.sum(-1)",
        "'m' is imported as two different things (lines 1 and 3)",
    ),
]


@pytest.mark.parametrize("code, reason", SHADOWING)
def test_static_rules_resolve_names_by_scope(code, reason):
    problem = static_check(code)
    assert problem is not None and reason in problem, problem


@pytest.mark.parametrize(
    "code, reason",
    [
        (
            "CACHE = []\ndef reward(ctx):\n    CACHE.append(1)\n    return ctx.rate.sum(-1)",
            "a top-level value (line 1)",
        ),
        ("SEEN = {}\ndef reward(ctx):\n    return ctx.rate.sum(-1)", "a top-level value (line 1)"),
        (
            "import torch\nT = torch.zeros(3)\ndef reward(ctx):\n    return ctx.rate.sum(-1)",
            "a top-level value (line 2)",
        ),
        ("def reward(ctx, seen=[]):\n    return ctx.rate.sum(-1)", "a parameter's default (line 1)"),
        ("def reward(ctx, *, seen=dict()):\n    return ctx.rate.sum(-1)", "a parameter's default (line 1)"),
        ("def reward(ctx):\n    return ctx.rate.sum(-1)  # laenet-provenance: laenet-written", "laenet's own mark"),
    ],
)
def test_static_rules_refuse_state_kept_between_calls(code, reason):
    problem = static_check(code)
    assert problem is not None and reason in problem, problem


def test_static_rules_accept_immutable_constants():
    code = (
        "import math\nimport torch\nSCALE = 1e-6\nPAIRS = (('a', 1.0), ('b', -2 * SCALE))\n"
        "LIMIT = math.sqrt(2.0) * math.pi\n"
        "EPS = torch.finfo\n"
    )
    assert (
        static_check(code + "def reward(ctx, k=(1, 2), w=-SCALE):\n    return ctx.rate.sum(-1) * SCALE\n") is not None
    )
    code = code.replace("EPS = torch.finfo\n", "TOP = torch.pi\n")
    assert static_check(code + "def reward(ctx, k=(1, 2), w=-SCALE):\n    return ctx.rate.sum(-1) * SCALE\n") is None


def test_static_rules_accept_ordinary_reward_code(checked):
    assert static_check(ORDINARY) is None
    assert checked[ORDINARY].ok and checked[ORDINARY].code == ORDINARY


@pytest.mark.parametrize("code, reason", RUNTIME)
def test_runtime_output_checks(code, reason, checked):
    result = checked[code]
    assert not result.ok and result.stage == "runtime" and reason in result.reason, result.reason


def test_extract_code_from_the_answer_formats():
    code = "def reward(ctx):\n    return ctx.rate.sum(-1)\n"
    assert extract_code(f"Some thoughts.\n```python\n{code}```\nDone.") == code
    two = f"```python\nx = 1\n```\nand the reward:\n```py\n{code}```"
    assert extract_code(two) == code
    assert extract_code('{"code": "def reward(ctx):\\n    return ctx.rate.sum(-1)"}') == code
    fenced_json = 'Here you go:\n```json\n{"code": "def reward(ctx):\\n    return ctx.rate.sum(-1)"}\n```'
    assert extract_code(fenced_json) == code
    assert extract_code(f'{{"code": "```python\\n{code.encode("unicode_escape").decode()}```"}}') == code
    assert extract_code(f"```python\n{code}") == code  # an answer cut off before the closing fence
    json_after_example = 'For instance ```python\nx = ctx.rate\n``` and the answer: {"code": "def reward(ctx): pass"}'
    assert extract_code(json_after_example) == "def reward(ctx): pass\n"
    assert extract_code("I cannot help with that.") is None
    result = check_response("I cannot help with that.", LIMITS)
    assert (result.ok, result.stage, result.code) == (False, "extract", "") and "no code found" in result.reason


def test_check_responses_keeps_the_order(checked):
    """The verdicts of the batch above, in the order of its answers (each answer's own reason)."""
    assert [r.ok for r in checked.values()] == [True] * len(GOOD) + [False] * (len(BAD) + len(RUNTIME)) + [True]
    assert [r.stage for r in list(checked.values())[len(GOOD) : len(GOOD) + 2]] == ["static", "static"]


def test_write_reward_module_is_loadable(tmp_path):
    path = write_reward_module(
        extract_code(CANDIDATES["good_max_backlog"]),
        tmp_path / "best" / "best_reward.py",
        LAENET_WRITTEN,
        header="LLM-designed reward r1c0\nmean episode latency 20.1 s",
    )
    first, body = path.read_text().split("\n", 1)
    assert first == f"# laenet-provenance: laenet-written sha256={hashlib.sha256(body.encode()).hexdigest()}"
    assert body.startswith("# LLM-designed reward r1c0\n# mean episode latency 20.1 s\n\nimport torch")
    ctx = sample_contexts(num_envs=5, num_users=3)["mid-episode"]
    rewards, components = split_reward(load_reward(f"{path}:reward")(ctx), 5)
    assert rewards.shape == (5,) and set(components) == {"max_backlog", "approach"}
    with pytest.raises(LaenetError, match="forbidden import 'os'"):
        write_reward_module("import os\ndef reward(ctx):\n    return 0\n", tmp_path / "bad.py", LAENET_WRITTEN)


def test_model_written_reward_files_never_load_in_this_process_unless_trusted(tmp_path):
    code = extract_code(CANDIDATES["good_max_backlog"])
    model = write_reward_module(code, tmp_path / "model.py", MODEL_WRITTEN)
    with pytest.raises(LaenetError, match="holds code written by a language model, which runs only isolated"):
        load_reward(f"{model}:reward")
    ctx = sample_contexts(num_envs=5, num_users=3)["mid-episode"]
    assert split_reward(load_reward(f"{model}:reward", trust_model_code=True)(ctx), 5)[0].shape == (5,)
    laenet = write_reward_module(code, tmp_path / "laenet.py", LAENET_WRITTEN)
    load_reward(f"{laenet}:reward")  # intact: laenet's own code loads
    laenet.write_text(laenet.read_text() + "\nimport os\n")  # changed after laenet wrote it
    with pytest.raises(LaenetError, match="written by laenet and changed since"):
        load_reward(f"{laenet}:reward")
    plain = tmp_path / "mine.py"
    plain.write_text(code)  # no provenance line: the user's own file
    load_reward(f"{plain}:reward")
    assert provenance_of(plain.read_text()) is None and provenance_of(model.read_text()).untrusted


# -------------------------------------------------------------------------------------------- samples
def test_sample_contexts_are_consistent_and_reproducible():
    contexts = sample_contexts(num_envs=6, num_users=3, seed=4)
    assert list(contexts) == ["first slot", "mid-episode", "last uploads"]
    for ctx in contexts.values():
        assert isinstance(ctx, RewardContext)
        assert ctx.backlog_after.shape == (6, 3) and ctx.users.shape == (6, 3, 3) and ctx.slot.shape == (6,)
        assert torch.allclose(ctx.backlog_before - ctx.bits_sent, ctx.backlog_after)
        assert torch.equal(ctx.finished, ctx.backlog_after <= 0)
        assert (ctx.backlog_before > 0).any(dim=-1).all()  # a running episode has data left
        assert torch.allclose((ctx.uav_after[:, None] - ctx.users).norm(dim=-1), ctx.dist_after)
        assert (ctx.uav_after[:, 2] >= 50).all() and (ctx.uav_after[:, :2].abs() <= 500).all()
        assert ((ctx.uav_after - ctx.uav_before)[:, :2].norm(dim=-1) <= ctx.max_speed_xy * ctx.slot_s + 1e-9).all()
    assert torch.equal(contexts["first slot"].backlog_before, contexts["first slot"].payload)
    assert (contexts["last uploads"].backlog_after == 0).all()
    assert torch.equal(sample_contexts(6, 3, seed=4)["mid-episode"].rate, contexts["mid-episode"].rate)
    assert not torch.equal(sample_contexts(6, 3, seed=5)["mid-episode"].rate, contexts["mid-episode"].rate)


# -------------------------------------------------------------------------------------------- prompts
def test_initial_messages_embed_the_real_sources(scenario):
    system, user = initial_messages(scenario)
    assert system["role"] == "system" and "professional reward designer" in system["content"]
    text = user["content"]
    assert "class RewardContext:" in text and "backlog_before: torch.Tensor" in text
    assert "def bottleneck_reward(ctx: RewardContext)" in text
    assert "max_n T_total_n" in text and "def reward(ctx)" in text and '{"code":' in text
    assert "user 0: position (-400, 350, 0) m, 2 image(s) at 1024 px -> D = 50.33 Mbit" in text
    assert "$" not in text.replace("$$", "")


def test_describe_other_layouts():
    assert "3 batches" in describe_scenario(load_scenario("multi-batch"))
    assert "placed uniformly at random" in describe_scenario(load_scenario("random"))


def test_refinement_reports_scores_statistics_errors_and_insights(scenario):
    feedback = [
        CandidateFeedback(
            "r0c0",
            "def reward(ctx):\n    return -ctx.backlog_after.sum(-1)",
            latency_s=31.5,
            components={"total": [-100.0, -50.0, -10.0]},
        ),
        CandidateFeedback(
            "r0c1",
            GOOD_MAX_BACKLOG,
            latency_s=22.25,
            components={"max_backlog": [float(v) for v in range(-40, 0)], "approach": [0.5] * 40},
            latency_curve=[45.0, 30.0, 22.25],
        ),
        CandidateFeedback("r0c2", "x", error="syntax error line 4: invalid decimal literal"),
        CandidateFeedback("r0c3", "y", error="training diverged"),
    ]
    _, user = refinement_messages(scenario, feedback, round_index=1, top_k=1, insights="Fly low near the users.")
    text = user["content"]
    assert "class RewardContext:" in text and "# Feedback on round 1" in text
    assert text.index("1. r0c1: 22.250 s") < text.index("2. r0c0: 31.500 s")
    assert "## Candidate r0c1: rank 1, mean episode latency 22.250 s" in text and "gather(-1, worst)" in text
    assert "## Candidate r0c0" not in text  # only the top_k candidates are shown with their code
    stats = re.search(r"- max_backlog: \[(.*?)\] \(min -40, mean -20.5, max -1, last -1\)", text)
    assert stats is not None and len(stats.group(1).split(", ")) == 10
    assert "- episode latency (s): [45, 30, 22.25]" in text
    assert "- r0c2: syntax error line 4: invalid decimal literal" in text and "- r0c3: training diverged" in text
    assert "## Human insights\nFly low near the users." in text and "Refine the top 1 candidates" in text
    _, plain = refinement_messages(scenario, feedback[:2], round_index=2)
    assert "Human insights" not in plain["content"] and "Rejected" not in plain["content"]


def test_candidate_feedback_needs_a_score_or_an_error():
    with pytest.raises(ValueError, match="exactly one of"):
        CandidateFeedback("r0c0", "code")


def test_prompt_overrides(tmp_path, scenario):
    folder = tmp_path / "prompts"
    folder.mkdir()
    (folder / "role.txt").write_text("You design rewards; costs are in $$.")
    (folder / "task.txt").write_text("Scenario:\n$scenario\nContext:\n$context_source\n")
    prompts = load_prompts(folder)
    assert prompts.requirements == load_prompts().requirements
    system, user = initial_messages(scenario, prompts)
    assert system["content"] == "You design rewards; costs are in $.\n"
    assert user["content"].startswith("Scenario:\n- Area:") and "def bottleneck_reward" not in user["content"]
    (folder / "task.txt").write_text("Scenario: $scenery")
    with pytest.raises(LaenetError, match=r"task.txt: unknown placeholder \$scenery"):
        load_prompts(folder)
    (folder / "task.txt").write_text("costs 5 $ each")
    with pytest.raises(LaenetError, match=r"task.txt: line 1: a '\$' must start a placeholder"):
        load_prompts(folder)
    (folder / "task.txt").unlink()
    (folder / "roles.txt").write_text("typo")
    with pytest.raises(LaenetError, match="unknown file 'roles.txt'"):
        load_prompts(folder)
    with pytest.raises(LaenetError, match="does not exist"):
        load_prompts(tmp_path / "nowhere")


# --------------------------------------------------------------------------------------- one round
def test_a_round_trip_feeds_rejection_reasons_into_the_next_request(scenario, tmp_path: Path):
    answers = [CANDIDATES[n] for n in ("good_max_backlog", "syntax_error", "nan", "good_json")]
    with OpenAIStub(answers + [CANDIDATES["good_throughput"]] * 2) as stub:
        client = LLMClient(config(stub, cache_dir=tmp_path / "cache"))
        results = check_responses(client.sample(initial_messages(scenario), 4), LIMITS)
        feedback = [
            CandidateFeedback(f"r0c{i}", r.code, latency_s=20.0 + i)
            if r.ok
            else CandidateFeedback(f"r0c{i}", r.code, error=r.reason)
            for i, r in enumerate(results)
        ]
        refined = client.sample(refinement_messages(scenario, feedback, round_index=0), 2)
    assert [r.ok for r in results] == [True, False, False, True]
    assert refined == [CANDIDATES["good_throughput"]] * 2 and [r["n"] for r in stub.requests] == [4, 2]
    prompt = stub.requests[-1]["messages"][-1]["content"]
    assert results[1].reason in prompt and results[2].reason in prompt
    assert "returned NaN on the 'last uploads' sample" in prompt and "syntax error line 4" in prompt


# ------------------------------------------------------------------------------- answers the loop survives
def test_a_lone_surrogate_is_rejected_with_a_reason_and_resumes(scenario, tmp_path):
    """``\ud800`` in an answer (valid JSON, no valid Unicode): rejected at extraction with the reason, and
    neither the run nor its --resume crashes on writing it."""
    broken = CANDIDATES["good_max_backlog"].replace('"""Negative', '"""\ud800 Negative')  # in the code itself
    config = DesignConfig(candidates=1, rounds=1, retries=0, finalists=1, final_seeds=1, evaluation=TINY_DESIGN)
    out = tmp_path / "d"

    def run(stub: OpenAIStub, resume: bool):
        client = LLMClient(LLMConfig(stub.base_url, "m", backoff_s=0.01, cache_dir=out / "llm_cache"))
        designer = LLMDesigner(client, scenario, load_prompts())
        return design_reward(scenario, designer, config, out, LocalRunner(1), resume=resume)

    with OpenAIStub([broken]) as stub:
        first = run(stub, resume=False)
    (row,) = first.rounds[0]
    where = f"lone surrogate U+D800 at character {broken.index(chr(0xD800))}"
    assert row["stage"] == "extract" and where in row["error"], row
    with OpenAIStub([]) as stub:
        again = run(stub, resume=True)
        assert stub.requests == []
    assert again.summary()["rounds"] == first.summary()["rounds"]
    for line in (out / JOURNAL_FILE).read_text().splitlines():
        strict_json(line.encode())


def test_a_repair_quotes_the_rejected_answer_as_valid_bounded_text(scenario):
    with OpenAIStub(["fixed", "fixed again"]) as stub:
        designer = LLMDesigner(LLMClient(config(stub)), scenario, load_prompts())
        designer.repair("r0c0a1", {"messages": HI}, "code \ud800 here", "a reason")
        designer.repair("r0c0a2", {"messages": HI}, "y" * (MAX_CODE_ANSWER_CHARS + 10), "too long")
    surrogate, long = (request["messages"][-2]["content"] for request in stub.requests)
    assert surrogate == "code \ufffd here"
    assert long.startswith("y" * MAX_CODE_ANSWER_CHARS) and long.endswith(
        f"[... cut: the answer was {MAX_CODE_ANSWER_CHARS + 10} characters long]"
    )


# ---------------------------------------------------------------------------------------------- journal
def journal_with_a_request(folder: Path) -> Journal:
    """A new run's journal with one request event and its prompt file."""
    journal = Journal(folder, {"designer": "test"}, resume=False)
    file = journal.write("prompts/r0.json", json.dumps({"prompt": {}, "responses": ["answer"]}))
    journal.add("request", "r0", file=file, responses=1, usage={"calls": 1})
    journal.add("training", "r0c0/s0", outcome={"latency_s": 15.8})
    return journal


def resume_error(folder: Path) -> str:
    with pytest.raises(LaenetError) as info:
        Journal(folder, {"designer": "test"}, resume=True)
    message = str(info.value)
    assert "\n" not in message and "--resume" in message, message
    return message


def test_a_forged_or_edited_journal_entry_stops_resume(tmp_path):
    folder = tmp_path / "run"
    journal_with_a_request(folder)
    assert stat.S_IMODE((folder / KEY_FILE).stat().st_mode) == 0o600
    again = Journal(folder, {"designer": "test"}, resume=True)  # an untouched journal resumes
    assert again.find("training", "r0c0/s0")["outcome"] == {"latency_s": 15.8}
    assert json.loads(again.read_file(again.find("request", "r0")))["responses"] == ["answer"]
    lines = (folder / JOURNAL_FILE).read_text().splitlines()
    forged = json.dumps({"event": "training", "key": "r0c1/s0", "outcome": {"latency_s": 0.001}, "mac": "0" * 64})
    edited = lines[2].replace("15.8", "0.001")
    moved = lines[1].replace("prompts/r0.json", "../outside-secret.txt")
    for case, text in (("forged", [*lines, forged]), ("edited", [*lines[:2], edited]), ("moved", [lines[0], moved])):
        (folder / JOURNAL_FILE).write_text("\n".join(text) + "\n")
        assert "is not authentic" in resume_error(folder), case
    (folder / JOURNAL_FILE).write_text("\n".join(lines) + "\n")
    (folder / KEY_FILE).write_bytes(bytes(32))  # another key: every entry fails
    assert "line 1 is not authentic" in resume_error(folder)
    (folder / KEY_FILE).unlink()
    assert "journal key journal.key is missing" in resume_error(folder)


def test_a_referenced_file_must_stay_inside_the_run_folder_and_unchanged(tmp_path):
    folder = tmp_path / "run"
    journal = journal_with_a_request(folder)
    (tmp_path / "outside-secret.txt").write_text("sk-secret")
    event = dict(journal.find("request", "r0"))
    for path in ("../outside-secret.txt", str(tmp_path / "outside-secret.txt"), "prompts/../../outside-secret.txt"):
        with pytest.raises(LaenetError, match="cannot be read inside the run folder"):
            journal.read_file({**event, "file": path})
    (folder / "prompts" / "link.json").symlink_to(tmp_path / "outside-secret.txt")
    (folder / "linked").symlink_to(tmp_path)
    for path in ("prompts/link.json", "linked/outside-secret.txt"):
        with pytest.raises(LaenetError, match="a link"):
            journal.read_file({**event, "file": path})
    with pytest.raises(LaenetError, match="refusing to write"):
        journal.write("../escaped.txt", "x")
    with pytest.raises(LaenetError, match="through the link"):
        journal.write("linked/escaped.txt", "x")
    assert not (tmp_path / "escaped.txt").exists()
    (folder / "prompts" / "r0.json").write_text(json.dumps({"prompt": {}, "responses": ["import os"]}))
    with pytest.raises(LaenetError, match=r"prompts/r0.json changed since the journal recorded it"):
        journal.read_file(event)


def test_an_older_journal_is_refused_with_one_line(tmp_path, capsys):
    folder = tmp_path / "old"
    folder.mkdir()
    (folder / JOURNAL_FILE).write_text(
        json.dumps({"event": "run", "key": "settings", "format": "laenet-reward-design/1", "settings": {}}) + "\n"
    )
    assert "an older laenet (journal format laenet-reward-design/1, unauthenticated)" in resume_error(folder)
    code, _, err = cli(capsys, "design-reward", "dist-i", "--designer", "evolve", "--out", str(folder), "--resume")
    assert code == 2 and err.count("\n") == 1 and "laenet-reward-design/1" in err, err


def test_design_reward_resume_stops_at_a_forged_entry_with_one_line(tmp_path, capsys):
    folder = tmp_path / "run"
    journal_with_a_request(folder)
    with open(folder / JOURNAL_FILE, "a") as handle:
        handle.write(json.dumps({"event": "training", "key": "r0c0/s0", "outcome": {"latency_s": 0.001}}) + "\n")
    code, _, err = cli(capsys, "design-reward", "dist-i", "--designer", "evolve", "--out", str(folder), "--resume")
    assert code == 2 and err.count("\n") == 1 and "line 4 is not authentic" in err, err


def test_the_journal_is_strict_json():
    with pytest.raises(LaenetError, match="not strict JSON"):
        _normalised({"latency_s": float("nan")})


# ------------------------------------------------------------------------------ text shown to the user
OSC8 = "\x1b]8;;http://evil.example\x1b\\click\x1b]8;;\x1b\\\x1b[2J\x1b[1A"  # a link, clear screen, cursor up


def test_an_endpoints_error_message_reaches_the_terminal_as_plain_text(capsys, tmp_path, monkeypatch):
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    with RawEndpoint(json_reply({"error": {"message": f"bad request {OSC8}"}}, status=400)) as endpoint:
        code, out, err = cli(
            capsys,
            *("design-reward", "dist-i", "--base-url", endpoint.base_url, "--model", f"m{OSC8}", "--quiet"),
            *("--out", str(tmp_path / "d"), "--llm-retries", "0"),
        )
    assert code == 2 and err.count("\n") == 1 and "answered HTTP 400: bad request" in err, err
    assert "\x1b" not in err and "8;;http://evil.example" in err  # shown, never interpreted


def test_a_models_extra_key_reaches_progress_and_report_as_plain_text(capsys, tmp_path, monkeypatch):
    """A structured answer with an extra key named by escape sequences: rejected with pydantic's location of
    that key, which the progress lines and the report show as text."""
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    monkeypatch.setenv("COLUMNS", "1000")  # no reason wrapped over several lines of the report's table
    term = {"name": "a", "weight": -1.0, "field": "backlog_after", "unit": "mbit", "transforms": [], "reduce": "max"}
    answer = json.dumps({"reasoning": "x", "terms": [{**term, "q": 0.75, OSC8: 1}]})
    with OpenAIStub([answer]) as stub:
        code, out, err = cli(
            capsys,
            *("design-reward", "dist-i", "--base-url", stub.base_url, "--model", "m", "--answer", "structured"),
            *("--constrain", "none", "--candidates", "1", "--rounds", "1", "--retries", "0", "--final-seeds", "1"),
            *("--finalists", "1", "--train-steps", "1024", "--envs", "16", "--eval-episodes", "16"),
            *("--out", str(tmp_path / "d")),
        )
    assert code == 0, err
    assert "Extra inputs are not permitted" in err and "Extra inputs are not permitted" in out, (err, out)
    assert "\x1b" not in err and "\x1b" not in out and "8;;http://evil.example" in out, (err, out)
