"""The cost of isolating candidate code, per candidate: prints one JSON object.

* ``startup_s``: a child that imports what a check needs (torch, laenet) and answers, under bubblewrap and
  as a plain subprocess (``--no-isolation``); their difference is what bubblewrap itself costs.
* ``check_s``: one full check of an honest candidate (static rules and runtime check) in a bwrap child.
* ``score_s``: the fresh scoring process of one trained policy (``--eval-episodes`` held-out episodes),
  against evaluating the same policy in this process.
* ``reward_split``: the cost of running the reward in a process of its own: PPO (``--split-steps`` steps of
  16 envs, one thread) with the reward called in this process, against the same training whose reward is
  a :class:`~laenet.design.sandbox.remote_reward.RemoteReward` answered by a reward process over pipes (the same
  code path as an isolated training, without the sandbox, which does not change a pipe's cost); the
  difference per PPO iteration and per environment step; ``call_us``: one reward call on a 16-env
  context, in this process and through the reward process (median of 5 x 2000 calls).
  ``isolated_training_s`` is the whole isolated training of a candidate (reward and trainer children,
  then the scoring child) against the same training of the built-in reward (trainer and scoring children only).

* ``steps``: the isolation steps of the fourth round, each on its own (``--only-steps`` measures just these):
  ``cgroup_cap_us``, lowering a child cgroup's memory limit to its usage plus the allowance (the parent's
  step between a child's ready byte and its go byte); ``journal``, appending an authenticated event (HMAC,
  file hash, fsync) against the same append without the HMAC and the hash, loading a journal of
  ``--journal-events`` events (strict JSON and an HMAC each; per event) against ``json.loads`` of its lines,
  and reading a referenced file confined to the run folder and checked against its hash against
  ``read_text``;
  ``request_ms``, one chat completion from a loopback stub server through laenet's bounded client against
  the OpenAI SDK (where installed), and the local server's unauthenticated ``GET /v1/models`` probe over a
  Unix socket, which the server start adds once.

Run: ``OMP_NUM_THREADS=1 python benchmarks/bench_isolation.py [--repeats 5]``; the machine's load (``uptime``)
is printed with the numbers, since a child's start is mostly reading and importing torch.
"""

from __future__ import annotations

import argparse
import json
import os
import socketserver
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import torch

from laenet.design.config import EvaluationConfig
from laenet.design.designers.endpoint import Endpoint
from laenet.design.designers.llm_client import LLMClient, LLMConfig
from laenet.design.evaluation import score_policy, train_isolated
from laenet.design.journal import Journal
from laenet.design.sandbox.bwrap import CHILD_ENV
from laenet.design.sandbox.cgroups import ChildCgroup, cgroup_layout
from laenet.design.sandbox.check import run_check
from laenet.design.sandbox.isolation import Isolation, bwrap_problem
from laenet.design.sandbox.limits import SandboxLimits
from laenet.design.sandbox.remote_reward import RemoteReward
from laenet.env.core import BatchedUAVEnv
from laenet.env.evaluation import evaluate_policy
from laenet.model.rewards import bottleneck_reward
from laenet.model.scenario import load_scenario
from laenet.rl.config import PPOConfig
from laenet.rl.policy_io import POLICY_FILE, load_policy
from laenet.rl.trainer import train

CALLS = 2000  # reward calls per timing of one call
HONEST = "def reward(ctx):\n    return -ctx.backlog_after.amax(dim=-1) / 1e6\n"
SERVER = (
    "import os, sys\nfrom laenet.design.sandbox.remote_reward import serve_rewards\nfrom laenet.model.rewards import "
    "bottleneck_reward\nimport torch\ntorch.set_num_threads(1)\n"
    "serve_rewards(bottleneck_reward, int(sys.argv[1]), int(sys.argv[2]), 64 << 20)\n"
)


def split_training(steps: int) -> dict[str, float]:
    """Seconds of one PPO training with the reward in this process and with it in a reward process."""
    scenario = load_scenario("dist-i")
    config = PPOConfig(total_steps=steps, num_envs=16, eval_every=10_000)
    start = time.perf_counter()
    train(scenario, bottleneck_reward, config, progress=False)
    direct = time.perf_counter() - start
    contexts_read, contexts_write = os.pipe()
    rewards_read, rewards_write = os.pipe()
    server = subprocess.Popen(
        [sys.executable, "-c", SERVER, str(contexts_read), str(rewards_write)],
        pass_fds=(contexts_read, rewards_write),
        env=dict(CHILD_ENV),
    )
    os.close(contexts_read)
    os.close(rewards_write)
    remote = RemoteReward(contexts_write, rewards_read, "bottleneck-remote")
    remote(_warm_context(scenario, 2))  # the reward process has started and answers
    start = time.perf_counter()
    result = train(scenario, remote, config, progress=False)
    split = time.perf_counter() - start
    ctx = _warm_context(scenario, config.num_envs)
    calls = {"in_process": lambda: bottleneck_reward(ctx), "reward_process": lambda: remote(ctx)}
    per_call = {
        name: timed(lambda fn=fn: [fn() for _ in range(CALLS)], 5)["median_s"] / CALLS * 1e6
        for name, fn in calls.items()
    }
    os.close(contexts_write)
    os.close(rewards_read)
    server.wait(30)
    iterations = result.iterations
    return {
        "in_process_s": direct,
        "reward_process_s": split,
        "iterations": iterations,
        "call_us": per_call,
        "calls_per_iteration": result.global_step // config.num_envs // iterations,
        "env_steps": result.global_step,
        "cost_per_iteration_ms": 1e3 * (split - direct) / iterations,
        "cost_per_env_step_us": 1e6 * (split - direct) / result.global_step,
        "relative_cost": split / direct - 1.0,
    }


class _Completions(BaseHTTPRequestHandler):
    """A chat completion of a fixed answer for every POST, and a model list for every GET (benchmarks only)."""

    protocol_version = "HTTP/1.1"
    BODY = json.dumps(
        {
            "choices": [{"index": 0, "message": {"role": "assistant", "content": HONEST}, "finish_reason": "stop"}],
            "usage": {"prompt_tokens": 100, "completion_tokens": 30},
            "object": "chat.completion",
            "id": "bench",
            "model": "bench",
            "created": 0,
        }
    ).encode()

    def _reply(self) -> None:
        self.rfile.read(int(self.headers.get("Content-Length") or 0))
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(self.BODY)))
        self.end_headers()
        self.wfile.write(self.BODY)

    do_GET = do_POST = _reply  # noqa: N815 (http.server's naming)

    def log_message(self, *args: object) -> None:
        pass


def per_operation(timing: dict[str, float], operations: int, unit_s: float) -> dict[str, float]:
    """``timing`` of ``operations`` operations as the median, min and max of one, in units of ``unit_s``."""
    return {k: timing[f"{k}_s"] / operations / unit_s for k in ("median", "min", "max")}


def isolation_steps(repeats: int, journal_events: int) -> dict[str, object]:
    """The cost of each isolation step of the fourth round on its own (see the module's docstring)."""
    result: dict[str, object] = {"repeats": repeats}
    layout, why = cgroup_layout()
    if layout is not None:
        cgroup = ChildCgroup(layout, 2 << 30, 64)
        try:
            result["cgroup_cap_us"] = per_operation(
                timed(lambda: [cgroup.cap(1 << 30) for _ in range(100)], repeats), 100, 1e-6
            )
        finally:
            cgroup.remove()
    else:
        result["cgroup_cap_us"] = f"no cgroup here: {why}"
    with tempfile.TemporaryDirectory() as folder:
        journal = Journal(Path(folder) / "run", {"bench": True}, resume=False)
        code = journal.write("candidates/c.py", HONEST)
        outcome = {"latency_s": 15.8, "components": {"r": {"sum": [1.0] * 8}}, "latency_curve": [16.0] * 8}
        count = iter(range(10**9))
        added = timed(lambda: [journal.add("check", f"c{next(count)}", file=code, ok=True) for _ in range(50)], repeats)
        plain = Path(folder) / "plain.jsonl"

        def plain_add() -> None:
            with open(plain, "a", encoding="utf-8") as handle:
                handle.write(json.dumps({"event": "check", "key": "c", "file": code, "ok": True}) + "\n")
                handle.flush()
                os.fsync(handle.fileno())

        plain_added = timed(lambda: [plain_add() for _ in range(50)], repeats)
        for i in range(journal_events):
            journal.add("training", f"t{i}", outcome=outcome)
        lines = journal.path.read_text().splitlines()
        loaded = timed(lambda: Journal(journal.folder, {"bench": True}, resume=True), repeats)
        parsed = timed(lambda: [json.loads(line) for line in lines], repeats)
        event = journal.find("check", "c0")
        assert event is not None
        confined = timed(lambda: [journal.read_file(event) for _ in range(200)], repeats)
        direct = timed(lambda: [(journal.folder / code).read_text() for _ in range(200)], repeats)
        result["journal"] = {
            "add_ms": {"authenticated": per_operation(added, 50, 1e-3), "plain": per_operation(plain_added, 50, 1e-3)},
            "load_us_per_event": {
                "authenticated": per_operation(loaded, len(lines), 1e-6),
                "json_loads": per_operation(parsed, len(lines), 1e-6),
                "events": len(lines),
            },
            "read_file_us": {
                "confined_hashed": per_operation(confined, 200, 1e-6),
                "read_text": per_operation(direct, 200, 1e-6),
            },
        }
    server = ThreadingHTTPServer(("127.0.0.1", 0), _Completions)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    base_url = f"http://127.0.0.1:{server.server_address[1]}/v1"
    messages = [{"role": "user", "content": "write a reward " * 50}]
    requests: dict[str, object] = {}
    ours = LLMClient(LLMConfig(base_url, "bench", max_retries=0))
    requests["laenet_client"] = per_operation(
        timed(lambda: [ours.sample(messages, 1) for _ in range(20)], repeats), 20, 1e-3
    )
    try:
        import openai

        sdk = openai.OpenAI(base_url=base_url, api_key="bench", max_retries=0)
        requests["openai_sdk"] = per_operation(
            timed(lambda: [sdk.chat.completions.create(model="bench", messages=messages) for _ in range(20)], repeats),
            20,
            1e-3,
        )
    except ImportError:
        requests["openai_sdk"] = "openai is not installed"
    result["request_ms"] = requests
    server.shutdown()
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "server.sock"
        unix = _UnixServer(str(path), _Completions)
        threading.Thread(target=unix.serve_forever, daemon=True).start()
        endpoint = Endpoint("http://localhost/v1", path)

        def probe() -> None:
            with endpoint.exchange("/models", None, {}, 2.0, 1 << 16) as reply:
                reply.read()

        result["token_probe_ms"] = per_operation(timed(lambda: [probe() for _ in range(20)], repeats), 20, 1e-3)
        unix.shutdown()
    return result


class _UnixServer(socketserver.ThreadingMixIn, socketserver.UnixStreamServer):
    daemon_threads = True


def _warm_context(scenario, num_envs: int):
    """A step context of ``num_envs`` envs, as a training's reward receives it."""
    captured = []
    env = BatchedUAVEnv(scenario, num_envs, seed=0, reward_fn=lambda ctx: captured.append(ctx) or ctx.slot.double())
    env.step(torch.zeros(num_envs, env.act_dim, dtype=env.dtype))
    return captured[0]


def timed(fn, repeats: int) -> dict[str, float]:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return {"median_s": statistics.median(times), "min_s": min(times), "max_s": max(times), "repeats": repeats}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--eval-episodes", type=int, default=100)
    parser.add_argument("--split-steps", type=int, default=16_384)
    parser.add_argument("--only-split", action="store_true", help="only the reward_split measurement")
    parser.add_argument("--only-steps", action="store_true", help="only the steps measurement (no torch child)")
    parser.add_argument("--journal-events", type=int, default=1000)
    args = parser.parse_args()
    if args.only_steps:
        print(
            json.dumps(
                {
                    "load_before": os.getloadavg(),
                    "steps": isolation_steps(args.repeats, args.journal_events),
                    "load_after": os.getloadavg(),
                    "cpus": os.cpu_count(),
                },
                indent=2,
            )
        )
        return
    problem = bwrap_problem()
    if problem is not None:
        sys.exit(f"bench_isolation: {problem}")
    torch.set_num_threads(1)
    if args.only_split:
        print(
            json.dumps(
                {
                    "load_before": os.getloadavg(),
                    "reward_split": split_training(args.split_steps),
                    "load_after": os.getloadavg(),
                    "cpus": os.cpu_count(),
                },
                indent=2,
            )
        )
        return
    bwrap, plain = Isolation("bwrap"), Isolation("none")
    limits = SandboxLimits(time_s=30.0)
    trivial = "def reward(ctx):\n    return ctx.rate.sum(dim=-1)\n"
    run_check(trivial, limits, bwrap)  # the first start reads torch from disk
    result: dict[str, object] = {"load_before": os.getloadavg()}
    result["startup_s"] = {
        "bwrap": timed(lambda: run_check(trivial, limits, bwrap), args.repeats),
        "plain_subprocess": timed(lambda: run_check(trivial, limits, plain), args.repeats),
    }
    result["check_s"] = timed(lambda: run_check(HONEST, limits, bwrap), args.repeats)
    scenario = load_scenario("dist-i")
    config = PPOConfig(total_steps=1024, num_envs=16)
    with tempfile.TemporaryDirectory() as folder:
        train(scenario, bottleneck_reward, config, out_dir=Path(folder) / "run", progress=False)
        policy_file = Path(folder) / "run" / POLICY_FILE
        in_process = timed(
            lambda: evaluate_policy(scenario, load_policy(Path(folder) / "run"), args.eval_episodes, 1_000_000),
            args.repeats,
        )
        scored = timed(
            lambda: score_policy(
                scenario.model_dump(mode="json"),
                policy_file,
                config,
                args.eval_episodes,
                1_000_000,
                "bench",
                bwrap,
                600.0,
            ),
            args.repeats,
        )
    result["score_s"] = {"isolated_process": scored, "in_process": in_process, "eval_episodes": args.eval_episodes}
    result["reward_split"] = split_training(args.split_steps)
    tiny = EvaluationConfig(train_steps=2048, num_envs=16, eval_episodes=16)
    with tempfile.TemporaryDirectory() as folder:

        def isolated(code):
            run = Path(folder) / f"run{len(os.listdir(folder))}"
            return train_isolated(
                scenario,
                "bottleneck" if code is None else "/c.py:reward",
                code,
                tiny.ppo_config(0),
                run,
                bwrap,
                16,
                1 << 40,
                600.0,
                "bench",
                {},
            )

        result["isolated_training_s"] = {
            "candidate": timed(lambda: isolated(HONEST), args.repeats),
            "builtin": timed(lambda: isolated(None), args.repeats),
            "train_steps": tiny.train_steps,
        }
    result["steps"] = isolation_steps(args.repeats, args.journal_events)
    result["load_after"] = os.getloadavg()
    result["cpus"] = os.cpu_count()
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
