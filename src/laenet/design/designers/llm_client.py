"""A chat-completions client for any OpenAI-compatible endpoint (OpenAI, vLLM, llama.cpp, Ollama, ...).

:class:`LLMClient` asks for K samples of one prompt with the ``n`` parameter and falls back to one call per
sample when a server returns fewer choices or rejects ``n`` (``ask_n=False`` skips the probe for a server
known to ignore it).  It retries connection errors, HTTP 5xx and 429 with exponential backoff, accumulates
token usage, enforces a budget of calls and tokens (:class:`LLMBudgetError`) and caches every sample on disk
under a hash of (model, messages, temperature, sample index), so a rerun with the same prompts replays the
answers without any call.  Every failure is a :class:`~laenet.errors.LaenetError` with one line that names
the endpoint.

Requests are sized for the model (docs/llara.md#llm-requests): ``max_tokens`` caps an answer, ``stop`` ends
it after the code block, and with ``context_tokens`` the prompt is counted (the server's tokenizer where it
has one, llama-cpp-python's ``/extras/tokenize/count``, else :data:`CHARS_PER_TOKEN`) and refused with
:class:`LLMContextError` when it does not fit together with the answer.  ``stream=True`` streams the answer:
a request past its time limit is then closed, which makes a server that serves one request at a time (such
as llama-cpp-python's) stop generating, so that the retry does not queue behind it.  Without streaming a
timed-out request is not retried, for the same reason.  :meth:`LLMClient.calibrate` measures the endpoint's
speed and derives the time limit of a request from it.

A :class:`Constraint` makes the server enforce the form of the answer while it decodes
(docs/llara.md#structured-reward-answers): a JSON schema as ``response_format`` (OpenAI's structured outputs,
vLLM, Ollama, llama.cpp's servers) or a GBNF ``grammar`` (llama.cpp's servers).  An endpoint that refuses it
(HTTP 400 or 422) ends the run with one line naming the alternatives.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, TypeVar

import openai
from openai.types.chat import ChatCompletion, ChatCompletionUserMessageParam

from laenet.errors import LaenetError

log = logging.getLogger(__name__)

PLACEHOLDER_API_KEY = "not-needed"  # local servers ignore the key, the client library insists on one
# estimate without a tokenizer: SmolLM2 reads the prompts at 2.9-3.1 (docs/results/reward-design.md)
CHARS_PER_TOKEN = 2.8
MESSAGE_TOKENS = 8  # what a chat template adds per message (role markers), on top of its content
TOKENIZE_PATH = "/extras/tokenize/count"  # llama-cpp-python's tokenizer, beside /v1
CALIBRATION_WORDS = 300  # the speed probe's prompt (about 300 tokens) ...
CALIBRATION_TOKENS = 48  # ... and answer
TIMEOUT_FACTOR = 4.0  # a request may take this many times what the calibrated speed predicts ...
TIMEOUT_SLACK_S = 30.0  # ... plus this

Message = dict[str, str]
_T = TypeVar("_T")


class LLMEndpointError(LaenetError):
    """The endpoint cannot be used: unreachable, or it answered with an HTTP error (``status``)."""

    def __init__(self, message: str, status: int | None = None) -> None:
        super().__init__(message)
        self.status = status


class LLMBudgetError(LaenetError):
    """The configured budget of calls or tokens is spent."""


class LLMContextError(LaenetError):
    """A prompt and the answer it may get do not fit in the model's context."""


@dataclass(frozen=True)
class LLMConfig:
    """Where and how to ask; ``budget_*`` of None means unlimited, ``cache_dir`` of None disables the cache."""

    base_url: str
    model: str
    api_key_env: str = "OPENAI_API_KEY"
    temperature: float = 1.0
    timeout_s: float = 120.0
    max_retries: int = 4
    backoff_s: float = 2.0  # the k-th retry waits backoff_s * 2**k seconds, at most max_backoff_s
    max_backoff_s: float = 60.0
    budget_calls: int | None = None
    budget_tokens: int | None = None
    cache_dir: Path | None = None
    max_tokens: int | None = None  # cap on the length of one answer
    stop: tuple[str, ...] = ()  # stop sequences
    stream: bool = False  # stream answers, so that a request given up on is cancelled on the server
    ask_n: bool = True  # ask for several choices in one request (False for servers known to ignore n)
    context_tokens: int | None = None  # the model's context: prompt + max_tokens must fit in it
    seed: int | None = None  # sampling seed: sample i of a prompt is asked with seed + i (a local server's answers
    # are then reproducible); None leaves the server's own

    def __post_init__(self) -> None:
        if self.cache_dir is not None:
            object.__setattr__(self, "cache_dir", Path(self.cache_dir))
        object.__setattr__(self, "stop", tuple(self.stop))
        if self.timeout_s <= 0:
            raise LaenetError(f"LLM timeout must be positive, got {self.timeout_s} s")
        for name, value in (("--max-tokens", self.max_tokens), ("--context", self.context_tokens)):
            if value is not None and value < 1:
                raise LaenetError(f"{name} must be at least 1, got {value}")
        if self.max_retries < 0 or self.backoff_s < 0 or self.max_backoff_s < 0:
            raise LaenetError("LLM retries and backoff must be >= 0")
        for name, value in (("calls", self.budget_calls), ("tokens", self.budget_tokens)):
            if value is not None and value < 1:
                raise LaenetError(f"LLM budget of {name} must be at least 1, got {value}")


@dataclass(frozen=True)
class Constraint:
    """The form a server must give every answer: a JSON ``schema`` (``kind="schema"``) or a GBNF ``grammar``."""

    kind: Literal["schema", "grammar"]
    schema: dict[str, Any] | None = None
    grammar: str | None = None
    name: str = "reward"

    def __post_init__(self) -> None:
        given = {"schema": self.schema is not None, "grammar": self.grammar is not None}
        if given != {"schema": self.kind == "schema", "grammar": self.kind == "grammar"}:
            raise ValueError(f"a {self.kind} constraint needs exactly its {self.kind}")

    def arguments(self) -> dict[str, Any]:
        """The request's arguments that carry the constraint."""
        if self.kind == "schema":
            return {
                "response_format": {
                    "type": "json_schema",
                    "json_schema": {"name": self.name, "schema": self.schema, "strict": True},
                }
            }
        return {"extra_body": {"grammar": self.grammar}}

    def fingerprint(self) -> str:
        return hashlib.sha256(
            json.dumps([self.kind, self.schema, self.grammar, self.name], sort_keys=True).encode("utf-8")
        ).hexdigest()


class LLMConstraintError(LLMEndpointError):
    """The endpoint refused the constraint on the form of the answers."""


@dataclass
class Usage:
    """What the client has spent so far (cache hits cost nothing and are counted apart)."""

    calls: int = 0
    prompt_tokens: int = 0
    completion_tokens: int = 0
    cache_hits: int = 0
    truncated: int = 0  # answers cut off at max_tokens
    seconds: float = 0.0  # wall time of the successful requests

    @property
    def total_tokens(self) -> int:
        return self.prompt_tokens + self.completion_tokens


@dataclass(frozen=True)
class Speed:
    """An endpoint's measured speed: prompt tokens read and answer tokens written per second."""

    prompt_tokens_per_s: float
    completion_tokens_per_s: float


@dataclass(frozen=True)
class _Answer:
    content: str
    truncated: bool  # ended by max_tokens


class LLMClient:
    """K samples per prompt from an OpenAI-compatible chat endpoint, with retries, budget and cache.

    ``before_first_request`` is called once, before the first request that the cache cannot answer (a local
    server is started there, so that a run replayed from its journal starts none).
    """

    def __init__(self, config: LLMConfig, before_first_request: Callable[[LLMClient], None] | None = None) -> None:
        self.config = config
        self.usage = Usage()
        self.timeout_s = config.timeout_s  # per request; :meth:`calibrate` may derive it from the speed
        self._use_n = config.ask_n and not config.stream  # cleared once the server shows that it ignores n
        self._tokenizer: bool | None = None  # whether the server counts tokens (None: not yet asked)
        self._sample_index = 0  # of the next request's first answer, for the seed
        self._before_first_request = before_first_request
        self._client = openai.OpenAI(
            base_url=config.base_url,
            api_key=os.environ.get(config.api_key_env) or PLACEHOLDER_API_KEY,
            timeout=config.timeout_s,
            max_retries=0,
        )

    def sample(self, messages: Sequence[Message], k: int, constraint: Constraint | None = None) -> list[str]:
        """``k`` completions of ``messages`` (the answer texts, in sample order), from the cache where present;
        with ``constraint``, of the form the server is asked to enforce."""
        if k < 1:
            raise ValueError(f"k must be at least 1, got {k}")
        keys = [self._cache_key(messages, i, constraint) for i in range(k)]
        answers: list[str | None] = [self._cache_get(key) for key in keys]
        self.usage.cache_hits += sum(a is not None for a in answers)
        missing = [i for i, answer in enumerate(answers) if answer is None]
        if missing:
            self._prepare()
            prompt_tokens = self._fitting_prompt_tokens(messages)
        while missing:
            n = len(missing) if self._use_n else 1
            self._sample_index = missing[0]
            contents = self._complete(messages, n, prompt_tokens, constraint)
            if len(contents) < n:
                log.info(
                    "%s returned %d of %d choices; asking once per sample from now on",
                    self.config.base_url,
                    len(contents),
                    n,
                )
                self._use_n = False
            for i, content in zip(missing, contents):
                answers[i] = content
                self._cache_put(keys[i], content)
            missing = missing[len(contents) :]
        done = [answer for answer in answers if answer is not None]
        assert len(done) == k
        return done

    def _prepare(self) -> None:
        if self._before_first_request is not None:
            hook, self._before_first_request = self._before_first_request, None
            hook(self)

    # ----------------------------------------------------------------------------------------- tokens
    def count_tokens(self, messages: Sequence[Message]) -> int | None:
        """Tokens of ``messages`` by the server's tokenizer (contents plus :data:`MESSAGE_TOKENS` a message),
        or None where the server has no tokenizer endpoint."""
        if self._tokenizer is False:
            return None
        url = self.config.base_url.rstrip("/").removesuffix("/v1") + TOKENIZE_PATH
        total = 0
        for message in messages:
            body = json.dumps({"input": message["content"], "model": self.config.model}).encode("utf-8")
            request = urllib.request.Request(url, data=body, headers={"Content-Type": "application/json"})
            try:
                with urllib.request.urlopen(request, timeout=self.timeout_s) as reply:
                    count = json.loads(reply.read())["count"]
            except (OSError, ValueError, KeyError, TypeError):  # urllib's errors are OSErrors
                count = None
            if not isinstance(count, int):
                self._tokenizer = False
                return None
            total += count + MESSAGE_TOKENS
        self._tokenizer = True
        return total

    def estimate_tokens(self, messages: Sequence[Message]) -> int:
        """Tokens of ``messages`` by the server's tokenizer, else estimated from their length."""
        counted = self.count_tokens(messages)
        if counted is not None:
            return counted
        return sum(math.ceil(len(m["content"]) / CHARS_PER_TOKEN) + MESSAGE_TOKENS for m in messages)

    def _fitting_prompt_tokens(self, messages: Sequence[Message]) -> int | None:
        """The prompt's tokens where they are needed (a context to check, or a stream that reports none);
        raises :class:`LLMContextError` when prompt and answer do not fit in the context."""
        cfg = self.config
        if cfg.context_tokens is None and not cfg.stream:
            return None
        tokens = self.estimate_tokens(messages)
        if cfg.context_tokens is not None:
            answer = cfg.max_tokens or 0
            if tokens + answer > cfg.context_tokens:
                counted = "counted by the server" if self._tokenizer else "estimated"
                raise LLMContextError(
                    f"the prompt has {tokens} tokens ({counted}) and the answer may take {answer}: "
                    f"{tokens + answer} > the model's context of {cfg.context_tokens} tokens "
                    "(use a larger --context, --prompt compact or a smaller --max-tokens)"
                )
        return tokens

    def calibrate(self, derive_timeout: bool = True) -> Speed:
        """Measure the endpoint's speed with one short streamed request (not counted in :attr:`usage`); with
        ``derive_timeout``, set the time limit of a request to :data:`TIMEOUT_FACTOR` times the time that a
        full context and ``max_tokens`` take at that speed, plus :data:`TIMEOUT_SLACK_S`."""
        cfg = self.config
        words = " ".join(f"w{i}" for i in range(CALIBRATION_WORDS))
        nonce = time.time_ns()  # first, so that no cached prompt prefix shortens the measurement
        content = f"{nonce} {words}\nRepeat the words above, separated by spaces."
        prompt = self.estimate_tokens([{"role": "user", "content": content}])
        start = time.monotonic()
        first = last = None
        chunks = 0
        try:
            stream = self._client.chat.completions.create(
                model=cfg.model,
                messages=[ChatCompletionUserMessageParam(role="user", content=content)],
                max_tokens=CALIBRATION_TOKENS,
                temperature=0.0,
                stream=True,
                timeout=self.timeout_s,
            )
            with stream:
                for chunk in stream:
                    if chunk.choices and chunk.choices[0].delta.content:
                        last = time.monotonic()
                        first = first or last
                        chunks += 1
        except openai.APIError as exc:
            raise LLMEndpointError(
                f"LLM endpoint {cfg.base_url}: the speed probe failed: {type(exc).__name__}: {exc}"
            ) from None
        if first is None or last is None or chunks < 2 or last <= first:
            raise LLMEndpointError(f"LLM endpoint {cfg.base_url}: the speed probe got no answer to time")
        speed = Speed(prompt / max(first - start, 1e-3), (chunks - 1) / (last - first))
        expected = (cfg.context_tokens or prompt) / speed.prompt_tokens_per_s + (
            cfg.max_tokens or CALIBRATION_TOKENS
        ) / speed.completion_tokens_per_s
        if derive_timeout:
            self.timeout_s = TIMEOUT_FACTOR * expected + TIMEOUT_SLACK_S
        return speed

    # ------------------------------------------------------------------------------------------- requests
    def _complete(
        self, messages: Sequence[Message], n: int, prompt_tokens: int | None, constraint: Constraint | None = None
    ) -> list[str]:
        """One successful request for ``n`` choices; a server that rejects ``n`` > 1 is asked for one, and
        one that rejects the constraint ends the run with :class:`LLMConstraintError`."""
        start = time.monotonic()
        try:
            answers, usage = (
                self._streamed(messages, prompt_tokens, constraint)
                if self.config.stream
                else self._request(messages, n, constraint)
            )
        except LLMEndpointError as exc:
            if exc.status not in (400, 422):
                raise
            if n > 1:
                log.info("%s rejected n=%d (%s); asking once per sample from now on", self.config.base_url, n, exc)
                self._use_n = False
                return self._complete(messages, 1, prompt_tokens, constraint)
            if constraint is None:
                raise
            other = "--constrain grammar (llama.cpp servers)" if constraint.kind == "schema" else "--constrain schema"
            raise LLMConstraintError(
                f"{exc}; the endpoint refuses the {constraint.kind} constraint of structured "
                f"answers: try {other}, or --answer code",
                status=exc.status,
            ) from None
        self.usage.calls += 1
        self.usage.seconds += time.monotonic() - start
        self.usage.truncated += sum(answer.truncated for answer in answers)
        contents = [answer.content for answer in answers]
        if usage is not None:
            self.usage.prompt_tokens += usage[0]
            self.usage.completion_tokens += usage[1]
        else:
            self.usage.prompt_tokens += sum(len(m["content"]) for m in messages) // round(CHARS_PER_TOKEN)
            self.usage.completion_tokens += sum(len(c) for c in contents) // round(CHARS_PER_TOKEN)
        return contents

    def _request(
        self, messages: Sequence[Message], n: int, constraint: Constraint | None = None
    ) -> tuple[list[_Answer], tuple[int, int] | None]:
        """``n`` choices in one request, and the usage the server reports."""
        response = self._with_retries(
            lambda: self._client.chat.completions.create(n=n, **self._arguments(messages, constraint)),
            retry_timeouts=False,
        )
        if not isinstance(response, ChatCompletion) or not response.choices:
            raise LLMEndpointError(
                f"LLM endpoint {self.config.base_url} did not answer with chat-completion "
                "choices (is it OpenAI-compatible, and does the URL end in /v1?)"
            )
        answers = [_Answer(_content(choice.message), choice.finish_reason == "length") for choice in response.choices]
        used = response.usage
        return answers, None if used is None else (used.prompt_tokens or 0, used.completion_tokens or 0)

    def _streamed(
        self, messages: Sequence[Message], prompt_tokens: int | None, constraint: Constraint | None = None
    ) -> tuple[list[_Answer], tuple[int, int] | None]:
        """One choice, streamed; closed (so cancelled on the server) when it runs past the time limit.  The
        usage is ``prompt_tokens`` and the chunks received (a token each on llama.cpp-based servers)."""
        cfg = self.config

        def receive() -> tuple[list[_Answer], tuple[int, int] | None]:
            deadline = time.monotonic() + self.timeout_s
            parts: list[str] = []
            finish = None
            tokens = 0
            with self._client.chat.completions.create(stream=True, **self._arguments(messages, constraint)) as stream:
                for chunk in stream:
                    if time.monotonic() > deadline:
                        raise openai.APITimeoutError(request=stream.response.request)
                    if not chunk.choices:
                        continue
                    choice = chunk.choices[0]
                    if choice.delta is not None and choice.delta.content:
                        parts.append(choice.delta.content)
                        tokens += 1
                    finish = choice.finish_reason or finish
            if finish is None:
                raise LLMEndpointError(
                    f"LLM endpoint {cfg.base_url} ended its streamed answer without a "
                    "finish reason (is it OpenAI-compatible?)"
                )
            prompt = prompt_tokens if prompt_tokens is not None else self.estimate_tokens(messages)
            return [_Answer("".join(parts), finish == "length")], (prompt, tokens)

        return self._with_retries(receive, retry_timeouts=True)

    def _arguments(self, messages: Sequence[Message], constraint: Constraint | None = None) -> dict[str, Any]:
        cfg = self.config
        arguments: dict[str, Any] = {
            "model": cfg.model,
            "messages": list(messages),
            "temperature": cfg.temperature,
            "timeout": self.timeout_s,
        }
        if cfg.max_tokens is not None:
            arguments["max_tokens"] = cfg.max_tokens
        if cfg.seed is not None:
            arguments["seed"] = cfg.seed + self._sample_index
        if cfg.stop and constraint is None:  # the stop sequences end a code block; a constrained answer ends itself
            arguments["stop"] = list(cfg.stop)
        if constraint is not None:
            arguments.update(constraint.arguments())
        return arguments

    def _with_retries(self, call: Callable[[], _T], retry_timeouts: bool) -> _T:
        """``call()`` with retries on connection errors, 5xx and 429 (and timeouts where ``retry_timeouts``:
        only where the request given up on was closed, so that the retry does not wait behind it)."""
        cfg = self.config
        for attempt in range(cfg.max_retries + 1):
            self._check_budget()
            try:
                return call()
            except openai.APITimeoutError:
                failure = LLMEndpointError(f"LLM endpoint {cfg.base_url} did not answer within {self.timeout_s:g} s")
                if not retry_timeouts:
                    raise LLMEndpointError(
                        f"{failure} (not asked again: a server that answers one request at a "
                        "time would still be busy with it; raise --llm-timeout)"
                    ) from None
            except openai.APIConnectionError as exc:
                cause = exc.__cause__ or exc
                failure = LLMEndpointError(f"LLM endpoint {cfg.base_url} unreachable: {cause}")
            except openai.APIStatusError as exc:
                failure = self._status_error(exc)
                if exc.status_code != 429 and exc.status_code < 500:
                    raise failure from None
            except (openai.APIError, ValueError) as exc:  # a body the client cannot parse
                raise LLMEndpointError(
                    f"LLM endpoint {cfg.base_url} gave an unreadable answer: {type(exc).__name__}: {exc}"
                ) from None
            if attempt < cfg.max_retries:
                delay = min(cfg.backoff_s * 2**attempt, cfg.max_backoff_s)
                log.warning("%s; retry %d of %d in %.3g s", failure, attempt + 1, cfg.max_retries, delay)
                time.sleep(delay)
        raise failure

    def _status_error(self, exc: openai.APIStatusError) -> LLMEndpointError:
        cfg = self.config
        body = exc.body.get("message") if isinstance(exc.body, dict) else None
        text = str(body or exc.message or "").strip()
        detail = text.splitlines()[0] if text else "no message"
        hint = {
            401: f" (check the API key in ${cfg.api_key_env})",
            403: f" (check the API key in ${cfg.api_key_env})",
            404: f" (check the model name '{cfg.model}' and that the URL ends in /v1)",
        }.get(exc.status_code, "")
        return LLMEndpointError(
            f"LLM endpoint {cfg.base_url} answered HTTP {exc.status_code}: {detail}{hint}", status=exc.status_code
        )

    def _check_budget(self) -> None:
        cfg, used = self.config, self.usage
        if cfg.budget_calls is not None and used.calls >= cfg.budget_calls:
            raise LLMBudgetError(f"LLM budget spent: {used.calls} calls made, the budget is {cfg.budget_calls}")
        if cfg.budget_tokens is not None and used.total_tokens >= cfg.budget_tokens:
            raise LLMBudgetError(
                f"LLM budget spent: {used.total_tokens} tokens used, the budget is {cfg.budget_tokens}"
            )

    # ---------------------------------------------------------------------------------------------- cache
    def _cache_key(self, messages: Sequence[Message], index: int, constraint: Constraint | None = None) -> str:
        key: dict[str, Any] = {
            "model": self.config.model,
            "messages": list(messages),
            "temperature": self.config.temperature,
            "index": index,
        }
        if constraint is not None:
            key["constraint"] = constraint.fingerprint()
        if self.config.seed is not None:
            key["seed"] = self.config.seed
        blob = json.dumps(key, sort_keys=True)
        return hashlib.sha256(blob.encode("utf-8")).hexdigest()

    def _cache_get(self, key: str) -> str | None:
        if self.config.cache_dir is None:
            return None
        path = self.config.cache_dir / f"{key}.json"
        try:
            content = json.loads(path.read_text(encoding="utf-8"))["content"]
        except (OSError, ValueError, KeyError, TypeError):  # absent or unreadable: ask again
            return None
        return content if isinstance(content, str) else None

    def _cache_put(self, key: str, content: str) -> None:
        if self.config.cache_dir is None:
            return
        folder = self.config.cache_dir
        try:
            folder.mkdir(parents=True, exist_ok=True)
            tmp = folder / f"{key}.json.tmp"
            tmp.write_text(json.dumps({"model": self.config.model, "content": content}), encoding="utf-8")
            tmp.replace(folder / f"{key}.json")
        except OSError as exc:
            raise LaenetError(f"cannot write the LLM cache in '{folder}': {exc.strerror or exc}") from None


def _content(message: Any) -> str:
    """A choice's text; a refusal (OpenAI's ``refusal`` field) is its text, so that it is rejected with it."""
    content = getattr(message, "content", None)
    if content:
        return str(content)
    refusal = getattr(message, "refusal", None)
    return f"(the model refused: {refusal})" if refusal else ""
