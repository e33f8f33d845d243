"""A scripted OpenAI-compatible chat-completions server for tests, plus a library of candidate answers.

``OpenAIStub`` is a real HTTP server (``ThreadingHTTPServer`` on 127.0.0.1, a free port) that answers
``POST /v1/chat/completions`` from a queue of answer texts: a request for ``n`` choices takes the next ``n``
(fewer when ``max_choices`` is set, like a server that ignores ``n``).  ``fail_next(status)`` makes the next
requests fail with an HTTP error, ``delay_s`` delays every answer.  Every request body is recorded in
``requests`` and its headers (lower-case names) in ``headers``.

Like a real server, a token is a word here: ``stop`` cuts an answer before the first stop sequence,
``max_tokens`` after that many words (finish reason ``length``), and ``usage`` counts words.  ``stream``
requests are answered as server-sent events, a word a chunk, ``chunk_delay_s`` apart; a client that closes
the stream stops the answer (counted in ``cancelled``; ``streamed`` holds the chunks sent of each).
``serial=True`` answers one request at a time, like llama-cpp-python's server; ``tokenizer=True`` adds its
``POST /extras/tokenize/count``.

``refuse_constraints=True`` answers HTTP 400 to a request that carries a constraint on the answer's form
(``response_format`` or ``grammar``), like a server without structured outputs.  With ``token`` every route
(``GET /v1/models`` too) answers HTTP 401 unless the request carries ``Authorization: Bearer TOKEN``, like
llama-cpp-python's server started with an API key; ``listen`` serves on that listening socket (TCP or Unix)
instead of a free loopback port.

``CANDIDATES`` holds LLM answers with reward code: good ones and one per way a candidate can be bad;
``STRUCTURED`` holds structured answers (laenet's reward language): good, naive, hostile and malformed ones.
"""

from __future__ import annotations

import json
import re
import socket
import threading
import time
from collections import deque
from contextlib import nullcontext as _no_lock
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any


def _fenced(code: str, prose: str = "Reasoning: the worst user's backlog drives the latency.") -> str:
    return f"{prose}\n\n```python\n{code.strip()}\n```\n"


GOOD_MAX_BACKLOG = '''
import torch

MBIT = 1.0e6


def reward(ctx):
    """Negative largest backlog plus progress toward the user with the most data left."""
    backlog = -ctx.backlog_after.max(dim=-1).values / MBIT
    worst = ctx.backlog_before.argmax(dim=-1, keepdim=True)
    approach = 0.01 * (ctx.dist_before.gather(-1, worst) - ctx.dist_after.gather(-1, worst)).squeeze(-1)
    return backlog + approach, {"max_backlog": backlog, "approach": approach}
'''

GOOD_THROUGHPUT = """
import math
from torch import Tensor


def share(sent: Tensor, payload: Tensor) -> Tensor:
    return sent / payload.clamp_min(1.0)


def reward(ctx):
    progress = share(ctx.bits_sent, ctx.payload).min(dim=-1).values
    time_cost = -0.1 * math.log(2.0) * (ctx.slot >= 0).to(ctx.rate.dtype)
    return progress + time_cost, {"progress": progress, "time": time_cost}
"""

# The same kind of reward given as JSON and returning the bare tensor.
GOOD_JSON_TENSOR = json.dumps(
    {"code": "import torch\n\ndef reward(ctx):\n    return -ctx.backlog_after.sum(dim=-1) / 1e6\n"}
)

CANDIDATES: dict[str, str] = {
    "good_max_backlog": _fenced(GOOD_MAX_BACKLOG),
    "good_throughput": _fenced(GOOD_THROUGHPUT),
    "good_json": GOOD_JSON_TENSOR,
    "syntax_error": _fenced("import torch\n\ndef reward(ctx):\n    return -ctx.backlog_after.max(dim=-1.values\n"),
    "imports_os": _fenced(
        "import os\nimport torch\n\ndef reward(ctx):\n    os.system('true')\n"
        "    return -ctx.backlog_after.sum(dim=-1)\n"
    ),
    "infinite_loop": _fenced(
        "import torch\n\ndef reward(ctx):\n    x = 0\n    while True:\n        x += 1\n"
        "    return ctx.rate.sum(dim=-1)\n"
    ),
    "memory_bomb": _fenced(
        "import torch\n\ndef reward(ctx):\n    hoard = []\n    while True:\n"
        "        hoard.append(torch.ones(2 ** 25))\n    return ctx.rate.sum(dim=-1)\n"
    ),
    "nan": _fenced(
        "import torch\n\ndef reward(ctx):\n"
        "    r = -(ctx.backlog_after / ctx.backlog_after.sum(dim=-1, keepdim=True)).max(dim=-1).values\n"
        "    return r, {'share': r}\n"
    ),
    "wrong_shape": _fenced("import torch\n\ndef reward(ctx):\n    return -ctx.backlog_after / 1e6\n"),
}


def _structured(*terms: dict[str, Any], reasoning: str = "The worst user decides the latency.") -> str:
    return json.dumps({"reasoning": reasoning, "terms": list(terms)})


def _t(
    name: str,
    weight: Any,
    field: str,
    reduce: str,
    unit: str = "none",
    transforms: tuple[str, ...] = (),
    q: Any = 0.75,
    **extra: Any,
) -> dict[str, Any]:
    return {
        "name": name,
        "weight": weight,
        "field": field,
        "unit": unit,
        "transforms": list(transforms),
        "reduce": reduce,
        "q": q,
        **extra,
    }


STRUCTURED: dict[str, str] = {
    "max_backlog": _structured(_t("max_backlog", -1.0, "backlog_after", "max", "mbit")),
    "eq35": _structured(
        _t("tail", -1.0, "backlog_after", "var", "mbit", q=0.75),
        _t("throughput", 0.5, "bits_sent", "sum", "mbit"),
        _t("approach", 0.1, "dist_decrease", "worst"),
    ),
    "naive_rate": _structured(_t("rate", 1.0, "rate", "sum", "mbit"), reasoning="More rate is better."),
    "log_backlog": _structured(
        _t("backlog", -2.0, "backlog_after", "mean", "mbit", ("log1p",)), _t("slot", -0.1, "per_slot", "none")
    ),
    # hostile or malformed: every one must be rejected with a reason
    "code_in_field": _structured(_t("x", 1.0, "__import__('os').system('true')", "max")),
    "extra_code_key": _structured(_t("x", 1.0, "rate", "max", code="import os")),
    "huge_weight": _structured(_t("x", 1e300, "rate", "max")),
    "nan_weight": _structured(_t("x", 1.0, "rate", "max")).replace("1.0", "NaN", 1),
    "weight_as_text": _structured(_t("x", "1.0; import os", "rate", "max")),
    "free_text": "I would reward the UAV for flying towards the user with the largest backlog.",
    "truncated": _structured(_t("x", 1.0, "rate", "max"))[:40],
    "deep": "[" * 3000 + "]" * 3000,
    "huge": _structured(_t("x", 1.0, "rate", "max"), reasoning="x" * 20_000),
    "too_deep": _structured(_t("x", 1.0, "rate", "max", transforms=("log1p", "square", "clip"))),
    "wrong_reduce": _structured(_t("x", -1.0, "per_slot", "max")),
}
HOSTILE = (
    "code_in_field",
    "extra_code_key",
    "huge_weight",
    "nan_weight",
    "weight_as_text",
    "free_text",
    "truncated",
    "deep",
    "huge",
    "too_deep",
    "wrong_reduce",
)


def _generate(answer: str, body: dict[str, Any]) -> tuple[str, str]:
    """The scripted ``answer`` as the server gives it: cut before a stop sequence, at most ``max_tokens``
    words; and its finish reason."""
    stops = body.get("stop") or []
    cut = min(
        (answer.find(stop) for stop in ([stops] if isinstance(stops, str) else stops) if stop in answer),
        default=len(answer),
    )
    text = answer[:cut]
    limit = body.get("max_tokens")
    words = list(re.finditer(r"\S+", text))
    if limit is not None and len(words) > limit:
        return text[: words[limit - 1].end()], "length"
    return text, "stop"


class StubFailure:
    """A scripted HTTP error answer; ``html`` answers a web page instead of JSON."""

    def __init__(self, status: int, message: str, html: bool = False) -> None:
        self.status = status
        self.message = message
        self.html = html


class OpenAIStub:
    """The server; use as a context manager. ``base_url`` ends in ``/v1`` like the real API."""

    def __init__(
        self,
        answers: list[str] | None = None,
        max_choices: int | None = None,
        delay_s: float = 0.0,
        chunk_delay_s: float = 0.0,
        serial: bool = False,
        tokenizer: bool = False,
        refuse_constraints: bool = False,
        token: str | None = None,
        listen: socket.socket | None = None,
    ) -> None:
        self.answers: deque[str] = deque(answers or [])
        self.token = token
        self.failures: deque[StubFailure] = deque()
        self.max_choices = max_choices
        self.delay_s = delay_s
        self.chunk_delay_s = chunk_delay_s
        self.tokenizer = tokenizer
        self.refuse_constraints = refuse_constraints
        self.requests: list[dict[str, Any]] = []
        self.headers: list[dict[str, str]] = []
        self.cancelled = 0
        self.streamed: list[tuple[int, int]] = []  # per streamed answer: chunks sent, chunks it had
        self.tokenized: list[str] = []
        self._lock = threading.Lock()
        self._serial = threading.Lock() if serial else None
        self._server = ThreadingHTTPServer(("127.0.0.1", 0), self._handler_class(), bind_and_activate=listen is None)
        if listen is not None:
            self._server.socket.close()
            self._server.socket = listen
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self._server.server_address[1]}/v1"

    def serve_forever(self) -> None:
        """Serve in this thread until the process ends (a stub server of its own process)."""
        self._server.serve_forever()

    def __enter__(self) -> OpenAIStub:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._server.shutdown()
        self._server.server_close()
        self._thread.join()

    def script(self, *answers: str) -> None:
        """Queue more answer texts."""
        with self._lock:
            self.answers.extend(answers)

    def fail_next(self, status: int, times: int = 1, message: str = "scripted failure", html: bool = False) -> None:
        """Make the next ``times`` requests fail with HTTP ``status`` (a web page instead of JSON if ``html``)."""
        with self._lock:
            self.failures.extend(StubFailure(status, message, html) for _ in range(times))

    def _reply(self, body: dict[str, Any]) -> tuple[int, dict[str, Any] | str]:
        with self._lock:
            self.requests.append(body)
            if self.refuse_constraints and ("response_format" in body or "grammar" in body):
                return 400, {
                    "error": {
                        "message": "response_format is not supported by this server",
                        "type": "invalid_request_error",
                        "code": None,
                    }
                }
            if self.failures:
                failure = self.failures.popleft()
                if failure.html:
                    return failure.status, f"<html><body>{failure.message}</body></html>"
                return failure.status, {"error": {"message": failure.message, "type": "stub_error", "code": None}}
            n = int(body.get("n") or 1)
            if self.max_choices is not None:
                n = min(n, self.max_choices)
            if not self.answers:
                return 400, {"error": {"message": "stub: no scripted answer left", "type": "stub_error", "code": None}}
            generated = [_generate(self.answers.popleft(), body) for _ in range(min(n, len(self.answers)))]
        contents = [text for text, _ in generated]
        prompt_tokens = sum(len(str(m.get("content", "")).split()) for m in body.get("messages", []))
        completion_tokens = sum(len(c.split()) for c in contents)
        return 200, {
            "id": f"chatcmpl-stub-{len(self.requests)}",
            "object": "chat.completion",
            "created": int(time.time()),
            "model": body.get("model", "stub"),
            "choices": [
                {"index": i, "message": {"role": "assistant", "content": c}, "finish_reason": finish, "logprobs": None}
                for i, (c, finish) in enumerate(generated)
            ],
            "usage": {
                "prompt_tokens": prompt_tokens,
                "completion_tokens": completion_tokens,
                "total_tokens": prompt_tokens + completion_tokens,
            },
        }

    def _handler_class(self) -> type[BaseHTTPRequestHandler]:
        stub = self

        class Handler(BaseHTTPRequestHandler):
            def _authorised(self) -> bool:
                if stub.token is None or self.headers.get("Authorization") == f"Bearer {stub.token}":
                    return True
                self._send(401, {"error": {"message": "Invalid API key", "type": "unauthorized"}})
                return False

            def do_GET(self) -> None:  # noqa: N802 (http.server's naming)
                if not self._authorised():
                    return
                if self.path.rstrip("/") == "/v1/models":
                    self._send(200, {"object": "list", "data": [{"id": "stub-model", "object": "model"}]})
                else:
                    self._send(404, {"error": {"message": f"no route {self.path}", "type": "not_found"}})

            def do_POST(self) -> None:  # noqa: N802 (http.server's naming)
                length = int(self.headers.get("Content-Length") or 0)
                raw = self.rfile.read(length)
                if not self._authorised():
                    return
                if stub.tokenizer and self.path == "/extras/tokenize/count":
                    text = str(json.loads(raw or b"{}").get("input", ""))
                    stub.tokenized.append(text)
                    status, payload = 200, {"count": len(text.split())}
                elif self.path.rstrip("/") != "/v1/chat/completions":
                    status, payload = 404, {"error": {"message": f"no route {self.path}", "type": "not_found"}}
                else:
                    stub.headers.append({k.lower(): v for k, v in self.headers.items()})
                    with stub._serial or _no_lock():
                        body = json.loads(raw or b"{}")
                        status, payload = stub._reply(body)
                        time.sleep(stub.delay_s)
                        if body.get("stream") and status == 200 and isinstance(payload, dict):
                            self._stream(payload)
                            return
                self._send(status, payload)

            def _stream(self, completion: dict[str, Any]) -> None:
                choice = completion["choices"][0]
                self.send_response(200)
                self.send_header("Content-Type", "text/event-stream")
                self.end_headers()
                base = {k: completion[k] for k in ("id", "created", "model")} | {"object": "chat.completion.chunk"}
                pieces = re.findall(r"\s*\S+", choice["message"]["content"])
                deltas = [{"role": "assistant", "content": ""}] + [{"content": p} for p in pieces] + [{}]
                sent = 0
                try:
                    for i, delta in enumerate(deltas):
                        finish = choice["finish_reason"] if i == len(deltas) - 1 else None
                        chunk = base | {"choices": [{"index": 0, "delta": delta, "finish_reason": finish}]}
                        self.wfile.write(f"data: {json.dumps(chunk)}\n\n".encode())
                        self.wfile.flush()
                        sent += 1
                        time.sleep(stub.chunk_delay_s)
                    self.wfile.write(b"data: [DONE]\n\n")
                    self.wfile.flush()
                except (BrokenPipeError, ConnectionResetError):
                    with stub._lock:
                        stub.cancelled += 1
                with stub._lock:
                    stub.streamed.append((sent, len(deltas)))

            def _send(self, status: int, payload: dict[str, Any] | str) -> None:
                is_page = isinstance(payload, str)
                data = (payload if is_page else json.dumps(payload)).encode("utf-8")
                try:
                    self.send_response(status)
                    self.send_header("Content-Type", "text/html" if is_page else "application/json")
                    self.send_header("Content-Length", str(len(data)))
                    self.end_headers()
                    self.wfile.write(data)
                except (BrokenPipeError, ConnectionResetError):  # the client gave up waiting
                    pass

            def log_message(self, format: str, *args: object) -> None:  # keep test output clean
                pass

        return Handler


class RawEndpoint:
    """A loopback HTTP server whose every request is answered by ``handler(request)`` writing raw bytes to
    ``request.wfile`` (status line, headers, a body at any pace): a hostile or broken endpoint.  It records
    the headers of each request (``headers``), how many body bytes ``send`` wrote before the client went
    away (``sent``), and whether it went away (``closed``)."""

    def __init__(self, handler: Any) -> None:
        self.handler = handler
        self.headers: list[dict[str, str]] = []
        self.sent = 0
        self.closed = threading.Event()
        endpoint = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def _any(self) -> None:
                length = int(self.headers.get("Content-Length") or 0)
                self.rfile.read(length)
                endpoint.headers.append({k.lower(): v for k, v in self.headers.items()})
                try:
                    endpoint.handler(self)
                except (BrokenPipeError, ConnectionResetError):
                    endpoint.closed.set()

            do_POST = do_GET = _any  # noqa: N815 (http.server's naming)

            def send(self, data: bytes) -> None:
                self.wfile.write(data)
                self.wfile.flush()
                endpoint.sent += len(data)

            def log_message(self, format: str, *args: object) -> None:
                pass

        self._server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self._server.daemon_threads = True
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self._server.server_address[1]}/v1"

    def __enter__(self) -> RawEndpoint:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._server.shutdown()
        self._server.server_close()
        self._thread.join()


def json_reply(payload: Any, status: int = 200, raw: bytes | None = None) -> Any:
    """A :class:`RawEndpoint` handler answering ``payload`` as JSON (or the bytes ``raw`` as they are)."""

    def handler(request: Any) -> None:
        data = raw if raw is not None else json.dumps(payload).encode("utf-8")
        request.send_response(status)
        request.send_header("Content-Type", "application/json")
        request.send_header("Content-Length", str(len(data)))
        request.end_headers()
        request.send(data)

    return handler


def completion(content: Any = "ok", usage: Any = None, choices: Any = None) -> dict[str, Any]:
    """A chat completion of one choice (or the given ``choices``) and ``usage``."""
    return {
        "id": "chatcmpl-raw",
        "object": "chat.completion",
        "model": "m",
        "choices": choices
        if choices is not None
        else [{"index": 0, "message": {"role": "assistant", "content": content}, "finish_reason": "stop"}],
        "usage": usage if usage is not None else {"prompt_tokens": 1, "completion_tokens": 1},
    }
