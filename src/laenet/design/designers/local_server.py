"""A local GGUF model served by llama-cpp-python for the duration of a reward-design run.

:class:`LocalModelServer` runs ``python -m llama_cpp.server --model FILE --host 127.0.0.1 --port P`` (the
optional extra ``local-llm``) in its own process group on a free loopback port, with its output in a log
file, waits until it answers ``GET /v1/models``, and stops the whole group on :meth:`stop` (the ``with``
block's end: normal exit, an error or Ctrl-C; should this process die without cleaning up, the server gets
SIGTERM from the kernel).  :meth:`LocalModelServer.config` is the client configuration for it: llama-cpp-
python serves one request at a time and ignores ``n``, so answers are streamed (a request given up on is
then cancelled) and asked for one at a time, and prompts are counted by its tokenizer against the context.
The server is started lazily, before the first request that the cache cannot answer
(:meth:`LocalModelServer.before_first_request`), so that a run replayed from its journal starts none.
"""

from __future__ import annotations

import importlib.util
import logging
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from typing import IO, Any

from laenet.design.designers.llm_client import LLMClient, LLMConfig, Speed
from laenet.errors import LaenetError

log = logging.getLogger(__name__)

SERVER_MODULE = "llama_cpp.server"
SERVER_LOG = "llm_server.log"
GGUF_MAGIC = b"GGUF"
STARTUP_S = 300.0  # loading a large model from a slow disk can take minutes
STOP_S = 10.0  # SIGTERM, then SIGKILL after this long
POLL_S = 0.25
PR_SET_PDEATHSIG = 1
EXTRA_HINT = "install the extra: CMAKE_ARGS=\"...\" pip install 'laenet[local-llm]' (the build flags are in the README)"


def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def check_model_file(path: str | Path) -> Path:
    """``path`` as a readable GGUF file, else a one-line :class:`LaenetError`."""
    file = Path(path).expanduser()
    try:
        with open(file, "rb") as handle:
            magic = handle.read(len(GGUF_MAGIC))
    except OSError as exc:
        raise LaenetError(f"--local-model {path}: cannot read the model file ({exc.strerror or exc})") from None
    if magic != GGUF_MAGIC:
        raise LaenetError(f"--local-model {path}: not a GGUF model file (llama.cpp's format, *.gguf)")
    return file.resolve()


def server_installed() -> bool:
    """Whether llama-cpp-python and the packages of its server are importable."""
    try:
        return all(
            importlib.util.find_spec(name) is not None
            for name in ("llama_cpp", "uvicorn", "fastapi", "sse_starlette", "pydantic_settings")
        )
    except (ImportError, ValueError):
        return False


# ``python -c WITH_PARENT PARENT_PID ARGS...`` runs ``python ARGS...`` after asking the kernel for SIGTERM when
# the parent dies (Linux's PR_SET_PDEATHSIG, kept across exec; elsewhere nothing), and exits at once if the
# parent is already gone; a fresh interpreter does it because a preexec_fn is unsafe in a process with threads
WITH_PARENT = (
    "import ctypes, os, signal, sys\n"
    "try:\n"
    f"    ctypes.CDLL(None).prctl({PR_SET_PDEATHSIG}, signal.SIGTERM)\n"
    "except (OSError, AttributeError):\n"
    "    pass\n"
    "if os.getppid() != int(sys.argv[1]):\n"
    "    sys.exit(1)\n"
    "os.execv(sys.executable, [sys.executable, *sys.argv[2:]])\n"
)


class LocalModelServer:
    """llama-cpp-python's OpenAI-compatible server for one GGUF ``model_file``, started on demand."""

    def __init__(
        self,
        model_file: str | Path,
        log_dir: str | Path,
        context_tokens: int,
        threads: int | None = None,
        timeout_s: float | None = None,
        startup_s: float = STARTUP_S,
    ) -> None:
        if not server_installed():
            raise LaenetError(f"--local-model needs llama-cpp-python's server, which is not installed; {EXTRA_HINT}")
        self.model_file = check_model_file(model_file)
        if context_tokens < 1:
            raise LaenetError(f"--context must be at least 1, got {context_tokens}")
        if threads is not None and threads < 1:
            raise LaenetError(f"--threads must be at least 1, got {threads}")
        self.log_path = Path(log_dir) / SERVER_LOG
        self.context_tokens = context_tokens
        self.threads = threads
        self.timeout_s = timeout_s  # of a request; None: derived from the measured speed
        self.startup_s = startup_s
        self.port = free_loopback_port()
        self.speed: Speed | None = None
        self._process: subprocess.Popen[bytes] | None = None
        self._log: IO[bytes] | None = None

    @property
    def model_name(self) -> str:
        """The name the server answers to (its alias for the file)."""
        return self.model_file.stem

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.port}/v1"

    def config(self, **settings: Any) -> LLMConfig:
        """The client configuration for this server (``settings`` as for :class:`LLMConfig`)."""
        if self.timeout_s is not None:
            settings["timeout_s"] = self.timeout_s
        return LLMConfig(
            base_url=self.base_url,
            model=self.model_name,
            stream=True,
            ask_n=False,
            context_tokens=self.context_tokens,
            **settings,
        )

    def command(self) -> list[str]:
        command = [
            sys.executable,
            "-m",
            SERVER_MODULE,
            "--model",
            str(self.model_file),
            "--model_alias",
            self.model_name,
            "--host",
            "127.0.0.1",
            "--port",
            str(self.port),
            "--n_ctx",
            str(self.context_tokens),
        ]
        if self.threads is not None:
            command += ["--n_threads", str(self.threads), "--n_threads_batch", str(self.threads)]
        return command

    # ------------------------------------------------------------------------------------------ life
    def start(self) -> None:
        """Start the server and wait until it answers; a server that fails to start is a one-line error."""
        if self._process is not None:
            return
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(self.log_path, "ab")
        self._log.write(f"$ {' '.join(self.command())}\n".encode())
        self._log.flush()
        self._process = subprocess.Popen(
            [sys.executable, "-c", WITH_PARENT, str(os.getpid()), *self.command()[1:]],
            stdin=subprocess.DEVNULL,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        deadline = time.monotonic() + self.startup_s
        while not self._answers():
            if self._process.poll() is not None:
                code = self._process.returncode
                self.stop()
                raise LaenetError(
                    f"the local model server exited with code {code} while starting: "
                    f"{self._last_log_line()} (log: {self.log_path})"
                )
            if time.monotonic() > deadline:
                self.stop()
                raise LaenetError(
                    f"the local model server did not answer within {self.startup_s:g} s (log: {self.log_path})"
                )
            time.sleep(POLL_S)
        log.info("local model server for %s on %s", self.model_file, self.base_url)

    def _answers(self) -> bool:
        try:
            with urllib.request.urlopen(f"{self.base_url}/models", timeout=2.0) as reply:
                return bool(reply.status == 200)
        except OSError:  # refused while starting, or an HTTP error
            return False

    def _last_log_line(self) -> str:
        try:
            lines = [line for line in self.log_path.read_text(errors="replace").splitlines() if line.strip()]
        except OSError:
            return "no log"
        return lines[-1].strip()[:300] if lines else "no output"

    def stop(self) -> None:
        """Stop the server's process group (SIGTERM, then SIGKILL) and close its log."""
        process, self._process = self._process, None
        if process is not None:
            for sig, wait_s in ((signal.SIGTERM, STOP_S), (signal.SIGKILL, STOP_S)):
                try:
                    os.killpg(process.pid, sig)
                except ProcessLookupError:
                    break
                try:
                    process.wait(wait_s)
                    break
                except subprocess.TimeoutExpired:
                    continue
        if self._log is not None:
            self._log.close()
            self._log = None

    def __enter__(self) -> LocalModelServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def before_first_request(self, client: LLMClient) -> None:
        """The client's hook: start the server, then measure its speed, from which the time limit of a
        request is derived unless one was given."""
        self.start()
        self.speed = client.calibrate(derive_timeout=self.timeout_s is None)
        line = (
            f"laenet: {self.speed.prompt_tokens_per_s:.0f} prompt tokens/s, "
            f"{self.speed.completion_tokens_per_s:.1f} answer tokens/s; "
            f"a request may take {client.timeout_s:.0f} s"
        )
        log.info(line)
        if self._log is not None:
            self._log.write(f"{line}\n".encode())
            self._log.flush()
