"""The tasks of an isolated child that run laenet's own code on what a candidate produced
(:mod:`laenet.design.sandbox.child` starts them): ``train`` (PPO with the candidate's reward in a process of its
own) and ``score`` (the trained policy, loaded as plain tensors, on the held-out episodes)."""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from laenet.design.sandbox.child_process import Channel, limit_candidate
from laenet.design.sandbox.isolation import ChildLimits
from laenet.design.sandbox.remote_reward import RemoteReward
from laenet.env.core import BatchedUAVEnv
from laenet.env.evaluation import evaluate_policy
from laenet.errors import LaenetError
from laenet.model.rewards import load_reward
from laenet.model.scenario import Scenario, parse_scenario
from laenet.rl.agent import mlp
from laenet.rl.config import PPOConfig
from laenet.rl.normalize import RunningMeanStd
from laenet.rl.policy_io import PPOPolicy
from laenet.rl.trainer import train

MAX_COMPONENTS = 32
MAX_POLICY_BYTES = 16 << 20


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
