"""A trained actor as a policy (:class:`PPOPolicy`) and its file, ``RUN_DIR/policy.pt`` (:func:`load_policy`):
format ``laenet-ppo-policy/1``, the actor's weights, its net (``mlp`` or ``set``) and sizes, and the
observation statistics it was trained with."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from laenet.env.core import BatchedUAVEnv, ResourceMode
from laenet.env.safety import separation_shield
from laenet.errors import LaenetError
from laenet.rl.agent import mlp, mlp_apply, mlp_layers
from laenet.rl.normalize import RunningMeanStd, normalize_obs
from laenet.rl.set_agent import SetActor, SetLayout

POLICY_FILE = "policy.pt"
POLICY_FORMAT = "laenet-ppo-policy/1"


class PPOPolicy:
    """A trained actor as a :class:`laenet.env.policies.Policy`: the mean action on normalised observations,
    with ARPO's ``(r, P)``."""

    resources: ResourceMode = "arpo"

    def __init__(
        self,
        name: str,
        actor_mean: nn.Module,
        obs_rms: RunningMeanStd | None,
        obs_clip: float,
        obs_dim: int,
        policy_net: str = "mlp",
    ) -> None:
        self.name = name
        self.actor_mean = actor_mean
        self.obs_rms = obs_rms
        self.obs_clip = obs_clip
        self.obs_dim = obs_dim  # of the training scenario (the set network takes any)
        self.policy_net = policy_net
        self.device = next(actor_mean.parameters()).device
        # with path resources: the (r, P) candidates of the path it flies (laenet.rl.methods.make_policy)
        self.resource_candidates: dict[str, float] | None = None

    def act(self, obs: torch.Tensor, env: BatchedUAVEnv) -> torch.Tensor:
        """The mean action; a fleet's joint action goes through the separation shield
        (:func:`laenet.env.safety.separation_shield`)."""
        if self.policy_net == "mlp" and obs.shape[-1] != self.obs_dim:
            raise LaenetError(
                f"policy '{self.name}' was trained on observations of size {self.obs_dim} "
                f"but this scenario gives {obs.shape[-1]} ({env.num_users} users, {env.num_uavs} "
                "UAV(s)); a policy trained with --policy-net set serves any number of users and UAVs"
            )
        with torch.no_grad():
            x = normalize_obs(obs.to(self.device), self.obs_rms, self.obs_clip)
            rows = x.reshape(-1, x.shape[-1])
            if self.policy_net == "set":
                mean = self.actor_mean(rows, SetLayout.of(env))
            else:  # the trainer's forward (a population of one), so that its evaluations are this policy's
                layers = [(w[None], b[None]) for w, b in mlp_layers(self.actor_mean)]  # type: ignore[arg-type]  # an mlp
                mean = mlp_apply(layers, rows[None])[0]
            mean = mean.view(*x.shape[:-1], -1)
        action = mean.clamp(-1.0, 1.0).to(obs.device)
        return separation_shield(env, action)  # a fleet's joint action; one UAV's is returned as given

    def state_dict(self) -> dict[str, Any]:
        actor: Any = self.actor_mean
        set_net = self.policy_net == "set"
        act_dim, first = (actor.act_dim, actor.user_in) if set_net else (actor[-1].out_features, actor[0])
        return {
            "format": POLICY_FORMAT,
            "name": self.name,
            "obs_dim": self.obs_dim,
            "policy_net": self.policy_net,
            **({"set_residual": actor.residual} if set_net else {}),
            "act_dim": int(act_dim),
            "hidden": int(first.out_features),
            "actor_mean": {k: v.detach().cpu().clone() for k, v in self.actor_mean.state_dict().items()},
            "obs_rms": None
            if self.obs_rms is None
            else {k: (v.cpu() if isinstance(v, torch.Tensor) else v) for k, v in self.obs_rms.state_dict().items()},
            "obs_clip": self.obs_clip,
        }

    @classmethod
    def from_state_dict(cls, state: Mapping[str, Any], device: str | torch.device = "cpu") -> PPOPolicy:
        device = torch.device(device)
        policy_net = state.get("policy_net", "mlp")  # files written before the set network hold an MLP
        residual = state.get("set_residual", "free")  # and those before the residual could be restricted, a free one
        actor: nn.Module = (
            SetActor(state["hidden"], state["act_dim"], torch.Generator(), residual)
            if policy_net == "set"
            else mlp(state["obs_dim"], state["hidden"], state["act_dim"], 0.01, torch.Generator())
        )
        actor.load_state_dict(state["actor_mean"])
        actor.to(device)
        rms = None
        if state["obs_rms"] is not None:
            rms = RunningMeanStd((state["obs_dim"],), device)
            rms.load_state_dict(state["obs_rms"])
        return cls(state["name"], actor, rms, float(state["obs_clip"]), int(state["obs_dim"]), policy_net)


def load_policy(run_dir: str | Path, device: str | torch.device = "cpu") -> PPOPolicy:
    """The trained policy of a run directory (``RUN_DIR/policy.pt``)."""
    path = Path(run_dir) / POLICY_FILE
    if not path.is_file():
        raise LaenetError(
            f"{run_dir}: no policy found (expected {POLICY_FILE}; train one with "
            f"'laenet train SCENARIO --out {run_dir}')"
        )
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # any unreadable file is the user's to fix
        raise LaenetError(f"{path}: cannot read the policy ({type(exc).__name__}: {exc})") from None
    if not isinstance(state, dict) or state.get("format") != POLICY_FORMAT:
        raise LaenetError(f"{path}: not a laenet PPO policy file")
    return PPOPolicy.from_state_dict(state, device)
