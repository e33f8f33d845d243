"""A chat-completions client for any OpenAI-compatible endpoint (OpenAI, vLLM, llama.cpp, Ollama, ...).

:class:`LLMClient` asks for K samples of one prompt with the ``n`` parameter and falls back to one call per
sample when a server returns fewer choices or rejects ``n`` (``ask_n=False`` skips the probe for a server
known to ignore it).  It retries connection errors, HTTP 5xx and 429 with exponential backoff, accumulates
token usage, enforces a budget of calls and tokens (:class:`LLMBudgetError`) and caches every sample on disk
under a hash of (model, messages, temperature, sample index), so a rerun with the same prompts replays the
answers without any call.  Every failure is a :class:`~laenet.errors.LaenetError` with one line that names
the endpoint, and nothing the endpoint wrote reaches that line but as plain text.

Requests go through :class:`~laenet.design.designers.endpoint.Endpoint` (docs/trust-boundary.md#trust-boundary): one
deadline per request (``timeout_s``) across every read, a size cap while reading (:data:`MAX_ANSWER_BYTES` a
choice asked for, :data:`MAX_STREAM_BYTES` a stream), no redirect followed, strict JSON, and the answer
checked against the typed models of :mod:`laenet.design.designers.chat_reply` before anything is cached: a
body of another form ends the run with one line and no retry.  The key is ``api_key`` where given (a local
server's per-run token: the environment's key is then never read nor sent), else ``$api_key_env``.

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
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar

from laenet.design.designers.chat_reply import (
    ChatReply,
    ReplyError,
    StreamChunk,
    TokenCountReply,
    parse_reply,
)
from laenet.design.designers.endpoint import Endpoint, EndpointFailure, EndpointStatus, EndpointTimeout
from laenet.design.sandbox.untrusted import plain_text, strict_json
from laenet.errors import LaenetError

log = logging.getLogger(__name__)

MAX_ANSWER_BYTES = 1 << 20  # of a reply's body, per choice asked for (a code answer is at most 65 536 characters)
MAX_STREAM_BYTES = 8 << 20  # of a streamed reply (an event per token, each with its own JSON around it)
MAX_TOKENIZE_BYTES = 4096
CHARS_PER_TOKEN = 2.8  # estimate without a tokenizer: SmolLM2 reads the prompts at 2.9-3.1 (docs/results.md)
MESSAGE_TOKENS = 8  # what a chat template adds per message (role markers), on top of its content
TOKENIZE_PATH = "/extras/tokenize/count"  # llama-cpp-python's tokenizer, beside /v1
CHAT_PATH = "/chat/completions"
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
    api_key: str | None = field(default=None, repr=False)  # the key itself (a local server's run token), which
    # replaces $api_key_env: the environment's key is then never sent
    unix_socket: Path | None = None  # connect to this Unix socket instead of base_url's host and port

    def __post_init__(self) -> None:
        if self.cache_dir is not None:
            object.__setattr__(self, "cache_dir", Path(self.cache_dir))
        if self.unix_socket is not None:
            object.__setattr__(self, "unix_socket", Path(self.unix_socket))
        try:
            Endpoint(self.base_url)
        except ValueError:
            raise LaenetError(
                f"--base-url {plain_text(self.base_url, 200)}: not an http:// or https:// URL "
                "(e.g. http://localhost:8000/v1)"
            ) from None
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
        """The keys of the request's body that carry the constraint."""
        if self.kind == "schema":
            return {
                "response_format": {
                    "type": "json_schema",
                    "json_schema": {"name": self.name, "schema": self.schema, "strict": True},
                }
            }
        return {"grammar": self.grammar}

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
        self._endpoint = Endpoint(config.base_url, config.unix_socket)
        self._root = Endpoint(config.base_url.rstrip("/").removesuffix("/v1"), config.unix_socket)

    @property
    def name(self) -> str:
        """The endpoint in messages: its URL (and the socket it is reached through)."""
        where = plain_text(self.config.base_url, 200) or "?"
        return where if self.config.unix_socket is None else f"{where} (socket {self.config.unix_socket})"

    def _headers(self) -> dict[str, str]:
        cfg = self.config
        key = cfg.api_key if cfg.api_key is not None else os.environ.get(cfg.api_key_env)
        return {"Authorization": f"Bearer {key}"} if key else {}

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
                    "%s returned %d of %d choices; asking once per sample from now on", self.name, len(contents), n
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
        total = 0
        for message in messages:
            body = {"input": message["content"], "model": self.config.model}
            try:
                with self._root.exchange(TOKENIZE_PATH, body, self._headers(), self.timeout_s, MAX_TOKENIZE_BYTES) as r:
                    count: int | None = parse_reply(TokenCountReply, strict_json(r.read())).count
            except (EndpointFailure, ValueError):  # no such route, or no count in the answer
                count = None
            if count is None:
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
        body = {
            "model": cfg.model,
            "messages": [{"role": "user", "content": content}],
            "max_tokens": CALIBRATION_TOKENS,
            "temperature": 0.0,
            "stream": True,
        }
        start = time.monotonic()
        first = last = None
        chunks = 0
        try:
            for chunk in self._stream(body):
                if chunk.choices and chunk.choices[0].delta is not None and chunk.choices[0].delta.content:
                    last = time.monotonic()
                    first = first or last
                    chunks += 1
        except LLMEndpointError as exc:
            raise LLMEndpointError(f"{exc} (the speed probe)", status=exc.status) from None
        if first is None or last is None or chunks < 2 or last <= first:
            raise LLMEndpointError(f"LLM endpoint {self.name}: the speed probe got no answer to time")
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
                log.info("%s rejected n=%d (%s); asking once per sample from now on", self.name, n, exc)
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
        body = {**self._body(messages, constraint), "n": n}

        def call() -> bytes:
            with self._endpoint.exchange(
                CHAT_PATH, body, self._headers(), self.timeout_s, n * MAX_ANSWER_BYTES
            ) as reply:
                return reply.read()

        raw = self._with_retries(call, retry_timeouts=False)
        try:
            data = strict_json(raw)
        except ValueError as exc:
            data, problem = None, f": its answer is no JSON ({exc})"
        else:
            problem = ""
        if not isinstance(data, dict) or not data.get("choices"):
            raise LLMEndpointError(
                f"LLM endpoint {self.name} did not answer with chat-completion "
                f"choices (is it OpenAI-compatible, and does the URL end in /v1?){problem}"
            )
        reply = self._typed(ChatReply, data)
        answers = [_Answer(choice.message.text(), choice.finish_reason == "length") for choice in reply.choices]
        used = reply.usage
        return answers, None if used is None else (used.prompt_tokens or 0, used.completion_tokens or 0)

    def _streamed(
        self, messages: Sequence[Message], prompt_tokens: int | None, constraint: Constraint | None = None
    ) -> tuple[list[_Answer], tuple[int, int] | None]:
        """One choice, streamed; closed (so cancelled on the server) when it runs past the time limit.  The
        usage is ``prompt_tokens`` and the chunks received (a token each on llama.cpp-based servers)."""
        body = {**self._body(messages, constraint), "stream": True}

        def receive() -> tuple[list[_Answer], tuple[int, int] | None]:
            parts: list[str] = []
            finish = None
            tokens = 0
            for chunk in self._stream(body, retried=False):
                if not chunk.choices:
                    continue
                choice = chunk.choices[0]
                if choice.delta is not None and choice.delta.content:
                    parts.append(choice.delta.content)
                    tokens += 1
                finish = choice.finish_reason or finish
            if finish is None:
                raise LLMEndpointError(
                    f"LLM endpoint {self.name} ended its streamed answer without a finish reason "
                    "(is it OpenAI-compatible?)"
                )
            prompt = prompt_tokens if prompt_tokens is not None else self.estimate_tokens(messages)
            return [_Answer("".join(parts), finish == "length")], (prompt, tokens)

        return self._with_retries(receive, retry_timeouts=True)

    def _stream(self, body: dict[str, Any], retried: bool = True) -> Iterator[StreamChunk]:
        """The typed chunks of one streamed request (all within one deadline and :data:`MAX_STREAM_BYTES`);
        endpoint failures are raised as they are (``retried=False``, for :meth:`_with_retries`) or as
        :class:`LLMEndpointError`."""
        try:
            with self._endpoint.exchange(CHAT_PATH, body, self._headers(), self.timeout_s, MAX_STREAM_BYTES) as reply:
                for event in reply.events():
                    yield self._typed(StreamChunk, event)
        except EndpointFailure as exc:
            if not retried:
                raise
            raise self._failure(exc) from None
        except ValueError as exc:  # an event that is no strict JSON
            raise LLMEndpointError(f"LLM endpoint {self.name} gave an unreadable answer: {exc}") from None

    def _typed(self, model: Any, data: Any) -> Any:
        try:
            return parse_reply(model, data)
        except ReplyError as exc:
            raise LLMEndpointError(f"LLM endpoint {self.name} gave an answer of unknown form: {exc}") from None

    def _body(self, messages: Sequence[Message], constraint: Constraint | None = None) -> dict[str, Any]:
        """The request's JSON body (without ``n`` and ``stream``)."""
        cfg = self.config
        body: dict[str, Any] = {"model": cfg.model, "messages": list(messages), "temperature": cfg.temperature}
        if cfg.max_tokens is not None:
            body["max_tokens"] = cfg.max_tokens
        if cfg.seed is not None:
            body["seed"] = cfg.seed + self._sample_index
        if cfg.stop and constraint is None:  # the stop sequences end a code block; a constrained answer ends itself
            body["stop"] = list(cfg.stop)
        if constraint is not None:
            body.update(constraint.arguments())
        return body

    def _with_retries(self, call: Callable[[], _T], retry_timeouts: bool) -> _T:
        """``call()`` with retries on connection errors, 5xx and 429 (and timeouts where ``retry_timeouts``:
        only where the request given up on was streamed, so that the server stopped generating it and the
        retry does not wait behind it)."""
        cfg = self.config
        for attempt in range(cfg.max_retries + 1):
            self._check_budget()
            try:
                return call()
            except EndpointTimeout as exc:
                failure = self._failure(exc)
                if not retry_timeouts:
                    raise LLMEndpointError(
                        f"{failure} (not asked again: a server that answers one request at a "
                        "time would still be busy with it; raise --llm-timeout)"
                    ) from None
            except EndpointFailure as exc:
                failure = self._failure(exc)
                if not exc.retry:
                    raise failure from None
            if attempt < cfg.max_retries:
                delay = min(cfg.backoff_s * 2**attempt, cfg.max_backoff_s)
                log.warning("%s; retry %d of %d in %.3g s", failure, attempt + 1, cfg.max_retries, delay)
                time.sleep(delay)
        raise failure

    def _failure(self, exc: EndpointFailure) -> LLMEndpointError:
        """The one-line error of a failed exchange (every part from the endpoint is plain text already)."""
        if isinstance(exc, EndpointTimeout):
            return LLMEndpointError(f"LLM endpoint {self.name} did not answer within {self.timeout_s:g} s")
        if isinstance(exc, EndpointStatus):
            return self._status_error(exc)
        if exc.retry:
            return LLMEndpointError(f"LLM endpoint {self.name} unreachable: {exc}")
        return LLMEndpointError(f"LLM endpoint {self.name} {exc}")

    def _status_error(self, exc: EndpointStatus) -> LLMEndpointError:
        cfg = self.config
        model = plain_text(cfg.model, 100)
        hint = {
            401: " (the local server did not accept laenet's run token)"
            if cfg.api_key is not None
            else f" (check the API key in ${cfg.api_key_env})",
            403: f" (check the API key in ${cfg.api_key_env})",
            404: f" (check the model name '{model}' and that the URL ends in /v1)",
        }.get(exc.status, "")
        return LLMEndpointError(f"LLM endpoint {self.name} answered HTTP {exc.status}: {exc}{hint}", status=exc.status)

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
            content = strict_json(path.read_bytes())["content"]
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
