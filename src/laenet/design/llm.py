"""A chat-completions client for any OpenAI-compatible endpoint (OpenAI, vLLM, llama.cpp, Ollama, ...).

:class:`LLMClient` asks for K samples of one prompt with the ``n`` parameter and falls back to one call per
sample when a server returns fewer choices or rejects ``n``.  It retries connection errors, HTTP 5xx and 429
with exponential backoff, accumulates token usage, enforces a budget of calls and tokens
(:class:`LLMBudgetError`) and caches every sample on disk under a hash of (model, messages, temperature,
sample index), so a rerun with the same prompts replays the answers without any call.  Every failure is a
:class:`~laenet.errors.LaenetError` with one line that names the endpoint.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import openai
from openai.types.chat import ChatCompletion

from laenet.errors import LaenetError

log = logging.getLogger(__name__)

PLACEHOLDER_API_KEY = "not-needed"  # local servers ignore the key, the client library insists on one
CHARS_PER_TOKEN = 4  # usage estimate for servers that report none

Message = dict[str, str]


class LLMEndpointError(LaenetError):
    """The endpoint cannot be used: unreachable, or it answered with an HTTP error (``status``)."""

    def __init__(self, message: str, status: int | None = None) -> None:
        super().__init__(message)
        self.status = status


class LLMBudgetError(LaenetError):
    """The configured budget of calls or tokens is spent."""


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

    def __post_init__(self) -> None:
        if self.cache_dir is not None:
            object.__setattr__(self, "cache_dir", Path(self.cache_dir))
        if self.timeout_s <= 0:
            raise LaenetError(f"LLM timeout must be positive, got {self.timeout_s} s")
        if self.max_retries < 0 or self.backoff_s < 0 or self.max_backoff_s < 0:
            raise LaenetError("LLM retries and backoff must be >= 0")
        for name, value in (("calls", self.budget_calls), ("tokens", self.budget_tokens)):
            if value is not None and value < 1:
                raise LaenetError(f"LLM budget of {name} must be at least 1, got {value}")


@dataclass
class Usage:
    """What the client has spent so far (cache hits cost nothing and are counted apart)."""

    calls: int = 0
    prompt_tokens: int = 0
    completion_tokens: int = 0
    cache_hits: int = 0

    @property
    def total_tokens(self) -> int:
        return self.prompt_tokens + self.completion_tokens


class LLMClient:
    """K samples per prompt from an OpenAI-compatible chat endpoint, with retries, budget and cache."""

    def __init__(self, config: LLMConfig) -> None:
        self.config = config
        self.usage = Usage()
        self._use_n = True  # cleared once the server shows that it does not honour n
        self._client = openai.OpenAI(base_url=config.base_url,
                                     api_key=os.environ.get(config.api_key_env) or PLACEHOLDER_API_KEY,
                                     timeout=config.timeout_s, max_retries=0)

    def sample(self, messages: Sequence[Message], k: int) -> list[str]:
        """``k`` completions of ``messages`` (the answer texts, in sample order), from the cache where present."""
        if k < 1:
            raise ValueError(f"k must be at least 1, got {k}")
        keys = [self._cache_key(messages, i) for i in range(k)]
        answers: list[str | None] = [self._cache_get(key) for key in keys]
        self.usage.cache_hits += sum(a is not None for a in answers)
        missing = [i for i, answer in enumerate(answers) if answer is None]
        while missing:
            n = len(missing) if self._use_n else 1
            contents = self._complete(messages, n)
            if len(contents) < n:
                log.info("%s returned %d of %d choices; asking once per sample from now on",
                         self.config.base_url, len(contents), n)
                self._use_n = False
            for i, content in zip(missing, contents):
                answers[i] = content
                self._cache_put(keys[i], content)
            missing = missing[len(contents):]
        done = [answer for answer in answers if answer is not None]
        assert len(done) == k
        return done

    # ------------------------------------------------------------------------------------------- requests
    def _complete(self, messages: Sequence[Message], n: int) -> list[str]:
        """One successful request for ``n`` choices; a server that rejects ``n`` > 1 is asked for one."""
        try:
            response = self._request(messages, n)
        except LLMEndpointError as exc:
            if n == 1 or exc.status not in (400, 422):
                raise
            log.info("%s rejected n=%d (%s); asking once per sample from now on", self.config.base_url, n, exc)
            self._use_n = False
            return self._complete(messages, 1)
        if not isinstance(response, ChatCompletion) or not response.choices:
            raise LLMEndpointError(f"LLM endpoint {self.config.base_url} did not answer with chat-completion "
                                   "choices (is it OpenAI-compatible, and does the URL end in /v1?)")
        contents = [getattr(choice.message, "content", None) or "" for choice in response.choices]
        self.usage.calls += 1
        if response.usage is not None:
            self.usage.prompt_tokens += response.usage.prompt_tokens or 0
            self.usage.completion_tokens += response.usage.completion_tokens or 0
        else:
            self.usage.prompt_tokens += sum(len(m["content"]) for m in messages) // CHARS_PER_TOKEN
            self.usage.completion_tokens += sum(len(c) for c in contents) // CHARS_PER_TOKEN
        return contents

    def _request(self, messages: Sequence[Message], n: int) -> ChatCompletion:
        """The HTTP call with retries on connection errors, 5xx and 429; other HTTP errors end at once."""
        cfg = self.config
        for attempt in range(cfg.max_retries + 1):
            self._check_budget()
            try:
                return self._client.chat.completions.create(model=cfg.model, messages=list(messages), n=n,
                                                            temperature=cfg.temperature)
            except openai.APITimeoutError:
                failure = LLMEndpointError(f"LLM endpoint {cfg.base_url} did not answer within {cfg.timeout_s:g} s")
            except openai.APIConnectionError as exc:
                cause = exc.__cause__ or exc
                failure = LLMEndpointError(f"LLM endpoint {cfg.base_url} unreachable: {cause}")
            except openai.APIStatusError as exc:
                failure = self._status_error(exc)
                if exc.status_code != 429 and exc.status_code < 500:
                    raise failure from None
            except (openai.APIError, ValueError) as exc:  # a body the client cannot parse
                raise LLMEndpointError(f"LLM endpoint {cfg.base_url} gave an unreadable answer: "
                                       f"{type(exc).__name__}: {exc}") from None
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
        hint = {401: f" (check the API key in ${cfg.api_key_env})",
                403: f" (check the API key in ${cfg.api_key_env})",
                404: f" (check the model name '{cfg.model}' and that the URL ends in /v1)"}.get(exc.status_code, "")
        return LLMEndpointError(f"LLM endpoint {cfg.base_url} answered HTTP {exc.status_code}: {detail}{hint}",
                                status=exc.status_code)

    def _check_budget(self) -> None:
        cfg, used = self.config, self.usage
        if cfg.budget_calls is not None and used.calls >= cfg.budget_calls:
            raise LLMBudgetError(f"LLM budget spent: {used.calls} calls made, the budget is {cfg.budget_calls}")
        if cfg.budget_tokens is not None and used.total_tokens >= cfg.budget_tokens:
            raise LLMBudgetError(f"LLM budget spent: {used.total_tokens} tokens used, "
                                 f"the budget is {cfg.budget_tokens}")

    # ---------------------------------------------------------------------------------------------- cache
    def _cache_key(self, messages: Sequence[Message], index: int) -> str:
        blob = json.dumps({"model": self.config.model, "messages": list(messages),
                           "temperature": self.config.temperature, "index": index}, sort_keys=True)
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
