"""The entry point of an isolated child: ``python -I -m laenet.design.sandbox.child TASK REQUEST_FD ANSWER_FD``.

Started by :class:`laenet.design.sandbox.isolation.Isolation` (through :mod:`laenet.design.sandbox.launcher`), never by
hand.  The child reads its request from a descriptor, sets its limits (hard, so nothing it runs can raise
them), prepares what the task needs, writes the ready byte to ``ANSWER_FD`` and only then runs candidate
code; its answer is one JSON object on ``ANSWER_FD``.  Tasks:

* ``probe``: answers ``{}`` (whether a child can start at all).
* ``check``: the static rules and the runtime check of :mod:`laenet.design.sandbox.check` on one candidate;
  answers ``{"stage", "reason"}``.
* ``reward``: the candidate's reward in a process of its own, with no writable folder: it answers the step
  contexts the training child sends (:func:`laenet.design.sandbox.remote_reward.serve_rewards`) until the training
  ends; answers ``{"calls"}`` or ``{"error"}``.
The process's own limits and its answer pipe are :mod:`laenet.design.sandbox.child_process`; the ``train``
and ``score`` tasks, which run laenet's code on a candidate's results, are
:mod:`laenet.design.sandbox.training_tasks`.

* ``train``: PPO in the run folder with a built-in reward or a
  :class:`~laenet.design.sandbox.remote_reward.RemoteReward` (this process never imports a candidate); answers
  ``{"components", "latency_curve"}`` or ``{"error"}``.
  The policy stays in the run folder as ``policy.pt``.
* ``score``: never imports a candidate; loads the policy file it is handed as a descriptor with
  ``torch.load(weights_only=True)`` into the project's own actor, checks its keys, shapes and values, and
  answers ``{"latency_s"}`` of the held-out episodes (:func:`laenet.env.evaluation.evaluate_policy`), or
  ``{"error"}``.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch

from laenet.design.sandbox.check import check_contexts, exercise, static_check
from laenet.design.sandbox.child_process import Channel, limit_candidate, limit_process
from laenet.design.sandbox.isolation import ChildLimits
from laenet.design.sandbox.limits import SandboxLimits
from laenet.design.sandbox.remote_reward import serve_rewards
from laenet.design.sandbox.training_tasks import score_task, train_task
from laenet.model.rewards import RewardFn, RewardRef

MAX_REQUEST_BYTES = 1 << 22
MAX_CONTEXT_BYTES = 64 << 20  # a step context of the largest batch a training may use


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
    channel = Channel(int(fd), int(envelope["fds"]["go"]))
    TASKS[task](envelope["request"], limits, channel, envelope["fds"])


if __name__ == "__main__":
    main(sys.argv[1:])
