"""The entry point of an isolated child: ``python -I -m laenet.design.child TASK REQUEST_FD ANSWER_FD``.

Started by :class:`laenet.design.isolation.Isolation` (through :mod:`laenet.design.launcher`), never by
hand.  The child reads its request from a descriptor, sets its limits (hard, so nothing it runs can raise
them), prepares what the task needs, writes the ready byte to ``ANSWER_FD`` and only then runs candidate
code; its answer is one JSON object on ``ANSWER_FD``.  Tasks:

* ``probe``: answers ``{}`` (whether a child can start at all).
* ``check``: the static rules and the runtime check of :mod:`laenet.design.sandbox` on one candidate;
  answers ``{"stage", "reason"}``.
* ``reward``: the candidate's reward in a process of its own, with no writable folder: it answers the step
  contexts the training child sends (:func:`laenet.design.remote_reward.serve_rewards`) until the training
  ends; answers ``{"calls"}`` or ``{"error"}``.
* ``train``: PPO in the run folder with a built-in reward or a :class:`~laenet.design.remote_reward.RemoteReward`
  (this process never imports a candidate); answers ``{"components", "latency_curve"}`` or ``{"error"}``.
  The policy stays in the run folder as ``policy.pt``.
* ``score``: never imports a candidate; loads the policy file it is handed as a descriptor with
  ``torch.load(weights_only=True)`` into the project's own actor, checks its keys, shapes and values, and
  answers ``{"latency_s"}`` of the held-out episodes (:func:`laenet.evaluate.evaluate_policy`), or
  ``{"error"}``.
"""

from __future__ import annotations

import ctypes
import json
import math
import os
import resource
import signal
import sys
import tempfile
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from laenet.design.isolation import READY, ChildLimits
from laenet.design.remote_reward import RemoteReward, serve_rewards
from laenet.design.sandbox import SandboxLimits, check_contexts, exercise, static_check
from laenet.env.core import BatchedUAVEnv
from laenet.errors import LaenetError
from laenet.evaluate import evaluate_policy
from laenet.rewards import RewardFn, RewardRef, load_reward
from laenet.rl.agent import mlp
from laenet.rl.config import PPOConfig
from laenet.rl.normalize import RunningMeanStd
from laenet.rl.policy_io import PPOPolicy
from laenet.rl.trainer import train
from laenet.scenario import Scenario, parse_scenario

PR_SET_PDEATHSIG = 1
MAX_COMPONENTS = 32
MAX_POLICY_BYTES = 16 << 20
MAX_REQUEST_BYTES = 1 << 22
PROCESSES_PER_UID = 1024  # RLIMIT_NPROC counts every process of the (unprivileged) uid on the machine
MAX_CONTEXT_BYTES = 64 << 20  # a step context of the largest batch a training may use


class Channel:
    """The answer pipe: the ready byte, then one JSON object."""

    def __init__(self, fd: int) -> None:
        self.fd = fd

    def ready(self) -> None:
        os.write(self.fd, READY)

    def answer(self, data: Mapping[str, Any]) -> None:
        payload = json.dumps(data, allow_nan=False).encode("utf-8")
        while payload:
            payload = payload[os.write(self.fd, payload) :]
        os.close(self.fd)


def _set_limit(which: int, value: int) -> None:
    resource.setrlimit(which, (value, value))


def limit_process(limits: ChildLimits) -> None:
    """Limits that hold from the start: file size, processes of the (unprivileged) uid, no core files; end
    with the parent."""
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails instead of killing
    _set_limit(resource.RLIMIT_FSIZE, limits.file_mb << 20)
    _set_limit(resource.RLIMIT_NPROC, PROCESSES_PER_UID)
    _set_limit(resource.RLIMIT_CORE, 0)
    try:
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    except (OSError, AttributeError):
        pass
    if os.getppid() == 1 and os.getpid() != 2:  # the parent died before the line above (not bwrap's init)
        os._exit(1)


def limit_candidate(limits: ChildLimits) -> None:
    """Address space: what the ready process uses plus ``memory_mb``; CPU time: what it used plus ``time_s``."""
    with open("/proc/self/statm") as statm:
        current = int(statm.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")
    _set_limit(resource.RLIMIT_AS, current + (limits.memory_mb << 20))
    usage = resource.getrusage(resource.RUSAGE_SELF)
    _set_limit(resource.RLIMIT_CPU, math.ceil(usage.ru_utime + usage.ru_stime + limits.time_s) + 2)


# ----------------------------------------------------------------------------------------------- check
def check(request: Mapping[str, Any], limits: ChildLimits, channel: Channel, fds: Mapping[str, int]) -> None:
    sandbox = SandboxLimits(
        num_envs=int(request["num_envs"]), num_users=int(request["num_users"]), seed=int(request["seed"])
    )
    contexts = check_contexts(sandbox)
    code = str(request["code"])
    limit_candidate(limits)
    channel.ready()
    problem = static_check(code) if request["static_rules"] else None
    if problem:
        channel.answer({"stage": "static", "reason": problem})
        return
    try:
        reason = exercise(code, contexts)
    except MemoryError:  # leaving the handler frees the candidate's frames and their memory
        reason = f"exceeded the memory limit of {limits.memory_mb} MB"
    channel.answer({"stage": "runtime" if reason else "passed", "reason": reason})


# ---------------------------------------------------------------------------------------------- reward
def candidate_module(request: Mapping[str, Any]) -> RewardFn:
    """The candidate's reward function, its code written to this child's private ``/tmp`` and loaded."""
    folder = Path(tempfile.mkdtemp(prefix="laenet-candidate-"))
    path = folder / f"{request['label']}.py"
    path.write_text(str(request["code"]), encoding="utf-8")
    return RewardRef(path, str(request["function"])).load(trust_model_code=True)  # this child is the sandbox


def reward_task(request: Mapping[str, Any], limits: ChildLimits, channel: Channel, fds: Mapping[str, int]) -> None:
    torch.set_num_threads(1)
    limit_candidate(limits)
    channel.ready()
    try:
        reward_fn = candidate_module(request)
    except Exception as exc:  # the candidate's module may fail in any way
        message = (str(exc).strip().splitlines() or [""])[0][:300]
        channel.answer({"error": f"its module failed: {type(exc).__name__}: {message}"})
        return
    calls = serve_rewards(reward_fn, fds["contexts"], fds["rewards"], MAX_CONTEXT_BYTES)
    channel.answer({"calls": calls})


# ----------------------------------------------------------------------------------------------- train
def component_series(history: Sequence[Mapping[str, Any]]) -> dict[str, list[float]]:
    """Each reward component's per-episode sum, one value per training iteration that finished episodes."""
    names = list(dict.fromkeys(key[len("reward/") :] for row in history for key in row if key.startswith("reward/")))
    return {
        name: [float(row[f"reward/{name}"]) for row in history if f"reward/{name}" in row]
        for name in names[:MAX_COMPONENTS]
    }


def train_task(request: Mapping[str, Any], limits: ChildLimits, channel: Channel, fds: Mapping[str, int]) -> None:
    scenario = parse_scenario(request["scenario"], "scenario of the training")
    config = PPOConfig.from_dict(request["ppo"])
    torch.set_num_threads(1)
    limit_candidate(limits)
    channel.ready()
    reward_fn = (
        RemoteReward(fds["contexts"], fds["rewards"], str(request["label"]))
        if request["remote"]
        else load_reward(str(request["reward"]))
    )
    try:
        result = train(
            scenario,
            reward_fn,
            config,
            out_dir=Path(request["run_dir"]),
            progress=False,
            resume=bool(request["resume"]),
            run_info=request["run_info"],
            label=str(request["label"]),
        )
    except LaenetError as exc:
        channel.answer({"error": f"training failed: {exc}"})
        return
    except Exception as exc:  # a reward can break training anywhere (e.g. huge values that turn into NaN)
        message = (str(exc).strip().splitlines() or [""])[0][:300]
        channel.answer({"error": f"training failed: {type(exc).__name__}: {message}"})
        return
    curve = [float(row["eval_latency_s"]) for row in result.history if "eval_latency_s" in row]
    components = {
        name: [v for v in values if math.isfinite(v)] for name, values in component_series(result.history).items()
    }
    channel.answer({"components": components, "latency_curve": [v for v in curve if math.isfinite(v)]})


# ----------------------------------------------------------------------------------------------- score
def _tensor(state: Mapping[str, Any], key: str, shape: tuple[int, ...]) -> torch.Tensor:
    value = state.get(key)
    if not isinstance(value, torch.Tensor) or tuple(value.shape) != shape or not value.is_floating_point():
        raise LaenetError(f"the policy's '{key}' is not a float tensor of shape {shape}")
    if not torch.isfinite(value).all():
        raise LaenetError(f"the policy's '{key}' is not finite")
    return value


def checked_policy(
    state: Any, scenario: Scenario, hidden: int, norm_obs: bool, obs_clip: float, name: str
) -> PPOPolicy:
    """The project's own actor with the weights of ``state``, once every key, shape and value is checked."""
    env = BatchedUAVEnv(scenario, 1, seed=0)
    if not isinstance(state, dict):
        raise LaenetError("the policy file holds no dictionary")
    actor = mlp(env.obs_dim, hidden, env.act_dim, 0.01, torch.Generator())
    expected = actor.state_dict()
    weights = state.get("actor_mean")
    if not isinstance(weights, dict) or set(weights) != set(expected):
        raise LaenetError("the policy's actor has other layers than the project's network")
    actor.load_state_dict({key: _tensor(weights, key, tuple(value.shape)) for key, value in expected.items()})
    rms_state = state.get("obs_rms")
    rms = None
    if norm_obs:
        if not isinstance(rms_state, dict):
            raise LaenetError("the policy has no observation statistics")
        var = _tensor(rms_state, "var", (env.obs_dim,))
        if (var < 0).any():
            raise LaenetError("the policy's observation variance is negative")
        rms = RunningMeanStd((env.obs_dim,), torch.device("cpu"))
        rms.load_state_dict(
            {
                "mean": _tensor(rms_state, "mean", (env.obs_dim,)).to(torch.float64),
                "var": var.to(torch.float64),
                "count": 1.0,
            }
        )
    return PPOPolicy(name, actor, rms, obs_clip, env.obs_dim)


def score_task(request: Mapping[str, Any], limits: ChildLimits, channel: Channel, fds: Mapping[str, int]) -> None:
    scenario = parse_scenario(request["scenario"], "scenario of the scoring")
    torch.set_num_threads(1)
    limit_candidate(limits)
    channel.ready()
    try:
        with os.fdopen(fds["policy"], "rb") as handle:
            if os.fstat(handle.fileno()).st_size > MAX_POLICY_BYTES:
                raise LaenetError(f"the policy file is larger than {MAX_POLICY_BYTES >> 20} MB")
            try:
                state = torch.load(handle, map_location="cpu", weights_only=True)
            except Exception as exc:  # any unreadable file: the training produced no usable policy
                raise LaenetError(f"the policy file cannot be read ({type(exc).__name__})") from None
        policy = checked_policy(
            state,
            scenario,
            int(request["hidden"]),
            bool(request["norm_obs"]),
            float(request["obs_clip"]),
            str(request["name"]),
        )
        latency = evaluate_policy(
            scenario, policy, int(request["eval_episodes"]), int(request["eval_seed"])
        ).latency_mean_s
    except LaenetError as exc:
        channel.answer({"error": str(exc)})
        return
    if not math.isfinite(latency):
        channel.answer({"error": "the trained policy's latency is not finite"})
        return
    channel.answer({"latency_s": latency})


def probe(request: Mapping[str, Any], limits: ChildLimits, channel: Channel, fds: Mapping[str, int]) -> None:
    channel.ready()
    channel.answer({})


TASKS: dict[str, Callable[[Mapping[str, Any], ChildLimits, Channel, Mapping[str, int]], None]] = {
    "probe": probe,
    "check": check,
    "reward": reward_task,
    "train": train_task,
    "score": score_task,
}


def main(argv: list[str]) -> None:
    task, request_fd, fd = argv
    with os.fdopen(int(request_fd), "rb") as request:
        envelope = json.loads(request.read(MAX_REQUEST_BYTES).decode("utf-8"))
    limits = ChildLimits(**envelope["limits"])
    limit_process(limits)
    channel = Channel(int(fd))
    TASKS[task](envelope["request"], limits, channel, envelope["fds"])


if __name__ == "__main__":
    main(sys.argv[1:])
