"""A local GGUF model served by llama-cpp-python for the duration of a reward-design run.

:class:`LocalModelServer` runs llama-cpp-python's OpenAI-compatible server (the optional extra ``local-llm``)
in its own process group, with its output in a log file, and stops the whole group on :meth:`stop` (the
``with`` block's end: normal exit, an error or Ctrl-C; should this process die without cleaning up, the
server gets SIGTERM from the kernel).  Nobody else can stand in for it (docs/trust-boundary.md#trust-boundary):

* it listens on a Unix socket in a private folder (mode 0700, a fresh random name) that laenet binds itself
  and hands to the server as an open descriptor (:data:`SERVE`: ``uvicorn.run(app, fd=...)``), so there is
  no moment between choosing the address and the server's start when another process could take it, and no
  other user can even connect to it;
* the server is started with a per-run random token as its API key (given in its environment, never on its
  command line); the client sends it as the Bearer key, and laenet refuses a server that answers
  ``/v1/models`` without it (:meth:`LocalModelServer.start`);
* the user's ``$OPENAI_API_KEY`` (or ``--api-key-env``) is never read for it, nor given to it.

:meth:`LocalModelServer.config` is the client configuration for it: llama-cpp-python serves one request at a
time and ignores ``n``, so answers are streamed (a request given up on is then cancelled) and asked for one
at a time, and prompts are counted by its tokenizer against the context.  The server is started lazily,
before the first request that the cache cannot answer (:meth:`LocalModelServer.before_first_request`), so
that a run replayed from its journal starts none.
"""

from __future__ import annotations

import importlib.util
import json
import logging
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import weakref
from pathlib import Path
from typing import IO, Any

from laenet.design.designers.endpoint import Endpoint, EndpointFailure, EndpointStatus
from laenet.design.designers.llm_client import LLMClient, LLMConfig, Speed
from laenet.design.sandbox.untrusted import plain_text
from laenet.errors import LaenetError

log = logging.getLogger(__name__)

SERVER_LOG = "llm_server.log"
SOCKET_NAME = "server.sock"
TOKEN_ENV = "LAENET_LLM_SERVER_TOKEN"  # how the token reaches the server (its environment, not its command line)
LOCAL_URL = "http://localhost/v1"  # the URL of requests over the socket (its host is the Host header only)
GGUF_MAGIC = b"GGUF"
STARTUP_S = 300.0  # loading a large model from a slow disk can take minutes
STOP_S = 10.0  # SIGTERM, then SIGKILL after this long
POLL_S = 0.25
PR_SET_PDEATHSIG = 1
EXTRA_HINT = "install the extra: CMAKE_ARGS=\"...\" pip install 'laenet[local-llm]' (the build flags are in the README)"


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


# ``python -c SERVE FD MODEL_SETTINGS`` serves llama-cpp-python's app on the listening socket FD (inherited),
# with the token of $LAENET_LLM_SERVER_TOKEN as its API key and MODEL_SETTINGS (JSON) as its one model
SERVE = (
    "import json, os, sys\n"
    "import uvicorn\n"
    "from llama_cpp.server.app import create_app\n"
    "from llama_cpp.server.settings import ModelSettings, ServerSettings\n"
    f"token = os.environ.pop({TOKEN_ENV!r})\n"
    "os.environ.pop('CONFIG_FILE', None)\n"
    "model = ModelSettings(**json.loads(sys.argv[2]))\n"
    "app = create_app(server_settings=ServerSettings(api_key=token), model_settings=[model])\n"
    "uvicorn.run(app, fd=int(sys.argv[1]))\n"
)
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
        self.folder = Path(tempfile.mkdtemp(prefix="laenet-llm-"))  # mode 0700, a fresh random name
        self._remove_folder = weakref.finalize(self, shutil.rmtree, str(self.folder), True)  # also if never started
        self.socket_path = self.folder / SOCKET_NAME
        self.token = secrets.token_urlsafe(32)  # the run's API key of the server; never journaled or logged
        self.speed: Speed | None = None
        self._process: subprocess.Popen[bytes] | None = None
        self._log: IO[bytes] | None = None

    @property
    def model_name(self) -> str:
        """The name the server answers to (its alias for the file)."""
        return self.model_file.stem

    @property
    def base_url(self) -> str:
        return LOCAL_URL

    def config(self, **settings: Any) -> LLMConfig:
        """The client configuration for this server (``settings`` as for :class:`LLMConfig`): over its socket,
        with its token as the key (the environment's key is never read)."""
        if self.timeout_s is not None:
            settings["timeout_s"] = self.timeout_s
        return LLMConfig(
            base_url=self.base_url,
            model=self.model_name,
            stream=True,
            ask_n=False,
            context_tokens=self.context_tokens,
            api_key=self.token,
            unix_socket=self.socket_path,
            **settings,
        )

    def model_settings(self) -> dict[str, Any]:
        """llama-cpp-python's ``ModelSettings`` of this run."""
        settings: dict[str, Any] = {
            "model": str(self.model_file),
            "model_alias": self.model_name,
            "n_ctx": self.context_tokens,
        }
        if self.threads is not None:
            settings |= {"n_threads": self.threads, "n_threads_batch": self.threads}
        return settings

    # ------------------------------------------------------------------------------------------ life
    def start(self) -> None:
        """Bind the socket, start the server on it and wait until it answers with the token (and refuses
        without it); a server that fails to start is a one-line error."""
        if self._process is not None:
            return
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(self.log_path, "ab")
        listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            listener.bind(str(self.socket_path))
            listener.listen(16)
            os.set_inheritable(listener.fileno(), True)
            settings = json.dumps(self.model_settings())
            self._log.write(f"$ python -c SERVE {listener.fileno()} '{settings}'  # on {self.socket_path}\n".encode())
            self._log.flush()
            env = {k: v for k, v in os.environ.items() if k not in (TOKEN_ENV, "OPENAI_API_KEY", "CONFIG_FILE")}
            self._process = subprocess.Popen(
                [
                    sys.executable,
                    "-c",
                    WITH_PARENT,
                    str(os.getpid()),
                    "-c",
                    SERVE,
                    str(listener.fileno()),
                    settings,
                ],
                stdin=subprocess.DEVNULL,
                stdout=self._log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
                pass_fds=(listener.fileno(),),
                env={**env, TOKEN_ENV: self.token},
            )
        except OSError as exc:
            self.stop()
            raise LaenetError(
                f"cannot start the local model server on {self.socket_path} ({exc.strerror or exc})"
            ) from None
        finally:
            listener.close()  # the server holds its copy; the socket's path stays taken until stop()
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
        if self._status(with_token=False) != 401:
            self.stop()
            raise LaenetError(
                f"the local model server on {self.socket_path} answers without the run's token: it is not the "
                "server laenet started with that token (or it ignores its API key); refusing to use it"
            )
        log.info("local model server for %s on %s", self.model_file, self.socket_path)

    def _status(self, with_token: bool) -> int | None:
        """The HTTP status of ``GET /v1/models`` (with or without the token), or None where nothing answers."""
        headers = {"Authorization": f"Bearer {self.token}"} if with_token else {}
        try:
            with Endpoint(self.base_url, self.socket_path).exchange("/models", None, headers, 2.0, 1 << 16) as reply:
                reply.read()
                return 200
        except EndpointStatus as exc:
            return exc.status
        except EndpointFailure:  # refused or reset while starting, or a timeout
            return None

    def _answers(self) -> bool:
        return self._status(with_token=True) == 200

    def _last_log_line(self) -> str:
        try:
            lines = [line for line in self.log_path.read_text(errors="replace").splitlines() if line.strip()]
        except OSError:
            return "no log"
        return plain_text(lines[-1], 300) or "no output" if lines else "no output"

    def stop(self) -> None:
        """Stop the server's process group (SIGTERM, then SIGKILL), close its log and remove its socket."""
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
        self._remove_folder()  # the socket and its folder: a stopped server is not started again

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
