"""A further round of attacks on the fourth round's defences, written apart from the tests of each class
(``test_design_infra.py``, ``test_local_llm_client.py``, ``test_isolation.py``): other ways in through the
endpoint, the journal, the local server, the memory quota and the text shown to the user.  Each attack
must get nothing through: at most a one-line error (exit status 2 through the command line), no traceback,
no file outside the run folder read or written, no request to anyone but the endpoint given, no escape
sequence on the terminal, no tree beyond its memory allowance.
"""

from __future__ import annotations

import gzip
import hashlib
import hmac
import json
import os
import re
import threading
import time
from pathlib import Path

import pytest
from openai_stub import OpenAIStub, RawEndpoint, completion

from laenet.commands.design_reward import print_report, shown
from laenet.design.designers.llm_client import MAX_STREAM_BYTES, LLMClient, LLMConfig, LLMEndpointError
from laenet.design.journal import JOURNAL_FILE, KEY_FILE, DesignResult, Finalist, Journal
from laenet.design.sandbox.cgroups import cgroup_layout
from laenet.design.sandbox.check import check_responses
from laenet.design.sandbox.isolation import bwrap_problem
from laenet.design.sandbox.limits import SandboxLimits
from laenet.errors import LaenetError

HI = [{"role": "user", "content": "write a reward"}]
SETTINGS = {"designer": "round4"}


def client_for(endpoint, tmp_path: Path, **changes) -> LLMClient:
    settings = {"model": "m", "max_retries": 0, "timeout_s": 5.0, "cache_dir": tmp_path / "cache", **changes}
    return LLMClient(LLMConfig(endpoint.base_url, **settings))


def refused(client: LLMClient) -> str:
    """The one line a hostile answer ends in; nothing reached the cache."""
    with pytest.raises(LLMEndpointError) as info:
        client.sample(HI, 1)
    message = str(info.value)
    assert "\n" not in message and "\x1b" not in message and "\u202e" not in message, message
    cache = client.config.cache_dir
    assert cache is None or not cache.exists() or not any(cache.iterdir())
    return message


def raw_handler(status: bytes, headers: list[bytes], body_parts: list[bytes] = (), pause_s: float = 0.0):
    """A handler writing a status line, headers and body parts exactly as given."""

    def handler(request):
        request.wfile.write(b"HTTP/1.1 " + status + b"\r\n" + b"".join(h + b"\r\n" for h in headers) + b"\r\n")
        request.wfile.flush()
        for part in body_parts:
            request.send(part)
            time.sleep(pause_s)
        request.close_connection = True

    return handler


# -------------------------------------------------------------------------------------- the endpoint
def test_a_flood_of_headers_is_one_line(tmp_path):
    headers = [b"Content-Type: application/json"] + [b"X-Pad-%d: %s" % (i, b"y" * 100) for i in range(5000)]
    with RawEndpoint(raw_handler(b"200 OK", headers)) as endpoint:
        message = refused(client_for(endpoint, tmp_path))
    assert "unreachable" in message or "headers" in message, message


def test_a_header_line_beyond_any_bound_is_one_line(tmp_path):
    with RawEndpoint(raw_handler(b"200 OK", [b"X-Long: " + b"z" * 200_000])) as endpoint:
        refused(client_for(endpoint, tmp_path))


def test_an_endless_chunked_body_stops_at_the_cap(tmp_path):
    """A chunk announcing far more than the cap, then sent: reading stops at the cap whatever the framing."""
    size = 64 << 20
    header = [b"Content-Type: application/json", b"Transfer-Encoding: chunked"]
    body = [b"%x\r\n" % size] + [b"{" + b" " * ((1 << 20) - 1) for _ in range(size >> 20)]
    with RawEndpoint(raw_handler(b"200 OK", header, body)) as endpoint:
        message = refused(client_for(endpoint, tmp_path, timeout_s=60.0))
        endpoint.closed.wait(10)
    assert "sent more than" in message, message
    assert endpoint.sent < 16 << 20


def test_a_gzip_bomb_is_never_inflated(tmp_path):
    bomb = gzip.compress(b" " * (200 << 20))  # 200 MB of whitespace in about 200 KB
    headers = [b"Content-Type: application/json", b"Content-Encoding: gzip", b"Content-Length: %d" % len(bomb)]
    with RawEndpoint(raw_handler(b"200 OK", headers, [bomb])) as endpoint:
        message = refused(client_for(endpoint, tmp_path))
    assert "no JSON (not UTF-8" in message, message  # taken as the bytes sent: no inflation, no 200 MB


def test_an_event_without_an_end_and_a_stream_without_one_are_cut(tmp_path):
    long_line = [b"data: " + b"x" * (2 << 20)]
    endless = [b": keep-alive\n" * (1 << 16) for _ in range((MAX_STREAM_BYTES >> 20) + 4)]  # 832 KB each
    for parts, reason in ((long_line, "an event of more than"), (endless, "sent more than")):
        headers = [b"Content-Type: text/event-stream", b"Connection: close"]
        with RawEndpoint(raw_handler(b"200 OK", headers, parts)) as endpoint:
            message = refused(client_for(endpoint, tmp_path, stream=True, timeout_s=60.0))
        assert reason in message, message


@pytest.mark.parametrize(
    "location",
    ["file:///etc/passwd", "http://169.254.169.254/latest/meta-data/", "/v1/elsewhere", "http://[::1]:9/v1"],
)
def test_no_redirect_of_any_kind_is_followed(location, tmp_path):
    headers = [b"Location: " + location.encode(), b"Content-Length: 0"]
    with RawEndpoint(raw_handler(b"308 Permanent Redirect", headers)) as endpoint:
        message = refused(client_for(endpoint, tmp_path))
        assert len(endpoint.headers) == 1  # asked once; nothing followed the redirect
    assert "HTTP 308: a redirect to" in message and "follows no redirect" in message


def test_escapes_and_bidi_in_an_error_and_a_location_are_plain_text(tmp_path):
    nasty = "\u202edetaerc tnuocca\u202c \x1b]0;pwned\x07\x1b[31mred\r\ninjected: line"
    body = json.dumps({"detail": nasty}).encode()
    handler = raw_handler(b"418 Teapot", [b"Content-Type: application/json", b"Content-Length: %d" % len(body)], [body])
    with RawEndpoint(handler) as endpoint:
        message = refused(client_for(endpoint, tmp_path))
    assert "HTTP 418" in message and "red" in message and "\x07" not in message and "\r" not in message
    location = [b"Location: http://x/\x1b[2J\x1b]8;;http://evil\x1b\\", b"Content-Length: 0"]
    with RawEndpoint(raw_handler(b"302 Found", location)) as endpoint:
        message = refused(client_for(endpoint, tmp_path))
    assert "a redirect to http://x/" in message


@pytest.mark.parametrize(
    "headers, body",
    [
        ([b"Content-Length: -5"], []),
        ([b"Content-Length: lots"], []),
        ([b"Content-Length: 500", b"Content-Type: application/json"], [b'{"choices": ']),  # cut off mid-body
        ([b"Content-Type: application/json", b"Content-Length: 4"], [b"null"]),
        ([b"Content-Type: application/json", b"Content-Length: 2"], [b"{}"]),
    ],
)
def test_malformed_framing_is_one_line(headers, body, tmp_path):
    with RawEndpoint(raw_handler(b"200 OK", headers, body)) as endpoint:
        refused(client_for(endpoint, tmp_path))


def test_choices_of_the_wrong_kind_and_counts_beyond_a_count_are_refused(tmp_path):
    for body in (
        completion(choices=[{"message": "text"}]),
        completion(choices=[{"message": {"content": "x"}, "finish_reason": "stop" * 100}]),
        completion(usage={"prompt_tokens": True}),
        completion(usage={"prompt_tokens": 2**63}),
        completion(usage=[1, 2]),
        {"choices": [{"message": {"content": "x"}}] * 2000},
    ):
        data = json.dumps(body).encode()
        headers = [b"Content-Type: application/json", b"Content-Length: %d" % len(data)]
        with RawEndpoint(raw_handler(b"200 OK", headers, [data])) as endpoint:
            assert "unknown form" in refused(client_for(endpoint, tmp_path)), body


def test_a_key_is_sent_to_the_url_given_only(tmp_path, monkeypatch):
    """Over a redirect, and with a proxy of the environment for another scheme, the user's key goes to the
    endpoint given, and to no one else."""
    monkeypatch.setenv("OPENAI_API_KEY", "sk-round4-canary")
    with OpenAIStub(["elsewhere"]) as other:
        monkeypatch.setenv("https_proxy", other.base_url.removesuffix("/v1"))  # an https proxy: not for http
        location = [b"Location: " + other.base_url.encode() + b"/chat/completions", b"Content-Length: 0"]
        with RawEndpoint(raw_handler(b"307 Temporary Redirect", location)) as endpoint:
            refused(client_for(endpoint, tmp_path))
            assert endpoint.headers[0]["authorization"] == "Bearer sk-round4-canary"
        assert other.headers == [] and other.requests == []


# --------------------------------------------------------------------------------------- the journal
def a_run(folder: Path) -> Journal:
    journal = Journal(folder, SETTINGS, resume=False)
    file = journal.write("candidates/r0c0.py", "def reward(ctx):\n    return ctx.rate.sum(-1)\n")
    journal.add("check", "r0c0", ok=True, stage="passed", reason="", file=file)
    journal.add("training", "r0c0/s0", outcome={"latency_s": 15.8})
    return journal


def resume_fails(folder: Path, *fragments: str) -> None:
    with pytest.raises(LaenetError) as info:
        Journal(folder, SETTINGS, resume=True)
    message = str(info.value)
    assert "\n" not in message and all(f in message for f in fragments), message


def test_an_entry_from_another_run_is_not_authentic(tmp_path):
    a_run(tmp_path / "a")
    other = a_run(tmp_path / "b")
    other.add("training", "r0c1/s0", outcome={"latency_s": 0.001})
    stolen = (tmp_path / "b" / JOURNAL_FILE).read_text().splitlines()[-1]
    with open(tmp_path / "a" / JOURNAL_FILE, "a") as handle:
        handle.write(stolen + "\n")
    resume_fails(tmp_path / "a", "line 4 is not authentic")


def test_an_entry_moved_to_another_key_is_not_authentic(tmp_path):
    a_run(tmp_path / "run")
    lines = (tmp_path / "run" / JOURNAL_FILE).read_text().splitlines()
    lines[2] = lines[2].replace('"r0c0/s0"', '"r0c9/s0"')
    (tmp_path / "run" / JOURNAL_FILE).write_text("\n".join(lines) + "\n")
    resume_fails(tmp_path / "run", "line 3 is not authentic")


def test_an_entry_with_a_mac_computed_without_the_key_is_not_authentic(tmp_path):
    """A forger who knows the format but not the key: HMAC with an empty key, a plain SHA-256 of the line."""
    a_run(tmp_path / "run")
    event = {"event": "training", "key": "r0c2/s0", "outcome": {"latency_s": 0.001}}
    canonical = json.dumps(event, sort_keys=True, separators=(",", ":")).encode()
    for mac in (hmac.new(b"", canonical, hashlib.sha256).hexdigest(), hashlib.sha256(canonical).hexdigest()):
        text = (tmp_path / "run" / JOURNAL_FILE).read_text().splitlines()[:3]
        (tmp_path / "run" / JOURNAL_FILE).write_text("\n".join([*text, json.dumps({**event, "mac": mac})]) + "\n")
        resume_fails(tmp_path / "run", "line 4 is not authentic")


def test_links_in_place_of_the_journal_its_key_or_a_folder_are_refused(tmp_path):
    journal = a_run(tmp_path / "run")
    folder = journal.folder
    (tmp_path / "elsewhere").mkdir()
    real_key = (folder / KEY_FILE).read_bytes()
    (tmp_path / "elsewhere" / KEY_FILE).write_bytes(real_key)
    (folder / KEY_FILE).unlink()
    (folder / KEY_FILE).symlink_to(tmp_path / "elsewhere" / KEY_FILE)  # the same bytes, through a link
    resume_fails(folder, "journal key journal.key is missing or unreadable")
    (folder / KEY_FILE).unlink()
    (folder / KEY_FILE).write_bytes(real_key)
    os.chmod(folder / KEY_FILE, 0o600)
    (tmp_path / "elsewhere" / JOURNAL_FILE).write_bytes((folder / JOURNAL_FILE).read_bytes())
    (folder / JOURNAL_FILE).unlink()
    (folder / JOURNAL_FILE).symlink_to(tmp_path / "elsewhere" / JOURNAL_FILE)
    with pytest.raises(LaenetError):  # a link is no regular file: not read
        Journal(folder, SETTINGS, resume=True)
    (folder / JOURNAL_FILE).unlink()
    (folder / JOURNAL_FILE).write_bytes((tmp_path / "elsewhere" / JOURNAL_FILE).read_bytes())
    again = Journal(folder, SETTINGS, resume=True)
    code = (folder / "candidates" / "r0c0.py").read_text()
    (tmp_path / "elsewhere" / "r0c0.py").write_text(code)  # the same content, behind a linked folder
    (folder / "candidates" / "r0c0.py").unlink()
    (folder / "candidates").rmdir()
    (folder / "candidates").symlink_to(tmp_path / "elsewhere")
    with pytest.raises(LaenetError, match="a link"):
        again.read_file(again.find("check", "r0c0"))


def test_a_half_written_last_line_is_dropped_not_trusted(tmp_path):
    a_run(tmp_path / "run")
    with open(tmp_path / "run" / JOURNAL_FILE, "a") as handle:
        handle.write('{"event": "training", "key": "r0c3/s0", "outcome": {"latency_s": 0.001}')
    again = Journal(tmp_path / "run", SETTINGS, resume=True)
    assert again.find("training", "r0c3/s0") is None
    assert (tmp_path / "run" / JOURNAL_FILE).read_text().endswith("}\n")  # cut back to its last whole line


def test_a_fifo_in_place_of_a_referenced_file_is_not_waited_on(tmp_path):
    journal = a_run(tmp_path / "run")
    (journal.folder / "candidates" / "r0c0.py").unlink()
    os.mkfifo(journal.folder / "candidates" / "r0c0.py")
    result: list[object] = []
    reader = threading.Thread(
        target=lambda: result.append(pytest.raises(LaenetError, journal.read_file, journal.find("check", "r0c0"))),
        daemon=True,
    )
    reader.start()
    reader.join(10)
    assert not reader.is_alive() and result, "the read of a FIFO blocked"


# ---------------------------------------------------------------------------------- the memory quota
def require_sandbox() -> None:
    problem = bwrap_problem()
    if problem is not None:
        if os.environ.get("CI"):
            pytest.fail(f"bubblewrap cannot isolate children here: {problem}")
        pytest.skip(f"bubblewrap cannot isolate children here: {problem}")
    if cgroup_layout()[0] is None:
        pytest.skip(f"no cgroup for laenet's children here: {cgroup_layout()[1]}")


TREE = {
    # shared anonymous memory (shmem, not anon) in three forks
    "shared_mmap": (
        "import mmap, os, time\npids = []\nfor i in range(3):\n    pid = os.fork()\n    if pid == 0:\n"
        "        m = mmap.mmap(-1, 600 << 20)\n        m.write(b'x' * (600 << 20))\n        time.sleep(4)\n"
        "        os._exit(0)\n    pids.append(pid)\n    time.sleep(0.5)\n"
        "raise ValueError('statuses ' + str([os.waitpid(p, 0)[1] for p in pids]))\n"
    ),
    # a process started anew (exec), not a fork of the ready child, each holding 600 MB
    "exec": (
        "import os, subprocess, sys, time\n"
        "code = 'import time; b = bytearray(600 << 20); b[::4096] = b\"x\" * len(b[::4096]); time.sleep(4)'\n"
        "procs = [subprocess.Popen([sys.executable, '-c', code]) for _ in range(3)]\n"
        "raise ValueError('statuses ' + str([p.wait() for p in procs]))\n"
    ),
    # threads of one process: each touches 600 MB of its own
    "threads": (
        "import threading, time\nheld = []\n\ndef hold():\n    held.append(b'x' * (600 << 20))\n"
        "    time.sleep(4)\n\n"
        "ts = [threading.Thread(target=hold) for _ in range(3)]\n[t.start() for t in ts]\n[t.join() for t in ts]\n"
        "raise ValueError(f'held {len(held)}')\n"
    ),
}


@pytest.fixture(scope="module")
def tree_reasons() -> dict[str, str]:
    require_sandbox()
    limits = SandboxLimits(time_s=60.0, memory_mb=1536, static_rules=False)
    fenced = [f"```python\n{code}\n```\n" for code in TREE.values()]
    return {name: result.reason for name, result in zip(TREE, check_responses(fenced, limits, 1))}


@pytest.mark.parametrize("name", list(TREE))
def test_no_way_of_holding_memory_gets_past_the_trees_allowance(name, tree_reasons):
    """Three holders of 600 MB never all hold it at once under an allowance of 1536 MB: one is killed (the
    tree's cgroup), or refused (a process's address space), or the whole check is."""
    reason = tree_reasons[name]
    statuses = re.search(r"statuses (\[[-\d, ]*\])", reason)
    held = re.search(r"held (\d)", reason)
    if statuses is not None:
        assert any(status != 0 for status in json.loads(statuses.group(1))), reason
    elif held is not None:
        assert int(held.group(1)) < 3, reason
    else:
        assert "memory limit" in reason or "MemoryError" in reason or "SIGKILL" in reason, reason


def test_a_candidate_cannot_reach_its_cgroup_to_raise_the_limit():
    require_sandbox()
    code = (
        "import glob\nfound = glob.glob('/sys/fs/cgroup/**/memory.limit_in_bytes', recursive=True)"
        " + glob.glob('/sys/fs/cgroup/**/memory.max', recursive=True)\n"
        "for path in found:\n    try:\n        open(path, 'w').write('-1')\n"
        "        raise ValueError('raised ' + path)\n"
        "    except OSError:\n        pass\nraise ValueError(f'found {len(found)}')\n"
    )
    (result,) = check_responses([f"```python\n{code}\n```\n"], SandboxLimits(time_s=30.0, static_rules=False), 1)
    assert "found 0" in result.reason, result.reason


# ------------------------------------------------------------------------------------ text shown to you
def test_every_cell_and_line_of_the_report_is_plain_text(capsys, monkeypatch):
    monkeypatch.setenv("FORCE_COLOR", "1")
    monkeypatch.setenv("COLUMNS", "500")
    evil = "\x1b]8;;http://evil\x1b\\x\x1b]8;;\x1b\\\x1b[2J\u202e\x9b31m"
    result = DesignResult(
        out_dir=Path("/tmp/x"),
        designer="llm",
        best=Finalist(f"r0c0{evil}", 15.0, {0: 15.0}),
        baseline=Finalist("bottleneck", 16.0, {0: 16.0}),
        finalists=[Finalist(f"r0c0{evil}", 15.0, {0: 15.0})],
        rounds=[[{"candidate": f"r0c1{evil}", "stage": "parse", "latency_s": None, "error": evil, "agreement": None}]],
        usage={},
        trainings=2,
    )
    print_report(result)
    out = capsys.readouterr().out
    assert "\x1b]" not in out and "\x1b[2J" not in out and "\u202e" not in out and "\x9b" not in out
    assert "8;;http://evil" in out
    assert shown("a\x1b[1Ab\nc") == "a [1Ab c"
