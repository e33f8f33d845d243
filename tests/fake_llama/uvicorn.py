"""``uvicorn.run`` of the stand-in: serves tests/openai_stub.py's stub on the inherited socket ``fd`` or on
``host:port`` (bound here, as uvicorn does: a port taken by another process ends it with exit code 1)."""

from __future__ import annotations

import json
import os
import socket
import sys
from typing import Any

from openai_stub import OpenAIStub


def run(app: dict[str, Any], fd: int | None = None, host: str = "127.0.0.1", port: int = 8000, **_: Any) -> None:
    if fd is not None:
        listen = socket.socket(fileno=fd)
    else:
        listen = socket.socket()
        try:
            listen.bind((host, port))
        except OSError as exc:
            sys.stderr.write(f"ERROR: [Errno {exc.errno}] error while attempting to bind on address: {exc.strerror}\n")
            sys.exit(1)
        listen.listen(16)
    answers = json.loads(os.environ.get("LAENET_FAKE_ANSWERS", "[]"))
    stub = OpenAIStub(answers, tokenizer=True, serial=True, token=app["api_key"], listen=listen)
    sys.stderr.write("INFO: the stand-in server is serving\n")
    sys.stderr.flush()
    stub.serve_forever()
