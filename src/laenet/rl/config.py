"""The PPO trainer's settings (:class:`PPOConfig`), checked when built."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any

from laenet.errors import LaenetError
from laenet.model import seeds

POLICY_NETS = ("mlp", "set")  # mlp: flat MLPs over the observation; set: the permutation-invariant set network
# the set actor's learned residual (docs/fleets.md#set-network): free, any correction of the move; along, a change
# of speed along the move toward the attended point and of the climb only
SET_RESIDUALS = ("free", "along")
# each net's defaults for the PPO fields where it differs from the class defaults, applied by PPOConfig.for_net
# (what `laenet train --policy-net NET` and the fleet experiment use): the set network trains with a smaller
# width, step and exploration noise, which keep its remaining-weighted start
# (docs/results/set-network.md#a-learned-fleet-policy-ahead-of-arpo-gh-the-set-network)
NET_DEFAULTS: dict[str, dict[str, Any]] = {
    "mlp": {},
    "set": {"hidden": 32, "learning_rate": 5e-4, "init_log_std": -1.0},
}
TEACHERS = ("offline",)  # who teaches the set network (laenet.rl.teacher): the offline plan (laenet.offline)
ROUND_EPISODES = 2**20  # at most this many teacher episodes per round (each round has its own range of them)


@dataclass(frozen=True)
class PPOConfig:
    """Hyper-parameters (defaults of docs/llara.md#gae-ppo-v-a-gae-ppo-strategy; ``total_steps`` from the
    budget study, the batch layout, epochs and learning rate from the time-to-target study)."""

    total_steps: int = 200_000  # environment slots over all envs
    num_envs: int = 256
    num_steps: int = 16  # slots per env and iteration; batch = num_envs * num_steps
    learning_rate: float = 2e-3
    anneal_lr: bool = True
    gamma: float = 0.99
    gae_lambda: float = 0.95
    num_minibatches: int = 4
    update_epochs: int = 5
    norm_adv: bool = True
    clip_coef: float = 0.2
    clip_vloss: bool = True
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    target_kl: float | None = None  # a member ends an update early when its epoch ends above this approximate KL
    hidden: int = 64
    init_log_std: float = 0.0
    norm_obs: bool = True
    obs_clip: float = 10.0
    norm_reward: bool = True
    reward_clip: float = 10.0
    seed: int = 0
    device: str = "cpu"
    eval_every: int = 10  # iterations between evaluations (and after the last one)
    eval_episodes: int = 32
    eval_seed: int = 10_000
    checkpoint_every: int = 10  # iterations between checkpoints written to the run directory
    policy_net: str = "mlp"  # "mlp": flat 64-64 MLPs; "set": the permutation-invariant set network (SetAgent)
    set_residual: str = "free"  # the set actor's residual, one of SET_RESIDUALS
    # torch.compile the loss and its gradient (docs/llara.md#compiling-the-update): slower first iteration
    compile: bool = False

    def __post_init__(self) -> None:
        positive = (
            "total_steps",
            "num_envs",
            "num_steps",
            "num_minibatches",
            "update_epochs",
            "hidden",
            "eval_every",
            "eval_episodes",
            "checkpoint_every",
        )
        for name in positive:
            if getattr(self, name) < 1:
                raise LaenetError(f"PPO setting {name} must be at least 1, got {getattr(self, name)}")
        if self.batch_size % self.num_minibatches:
            raise LaenetError(
                f"num_envs * num_steps = {self.batch_size} is not divisible by num_minibatches = {self.num_minibatches}"
            )
        if not 0 < self.gamma <= 1 or not 0 <= self.gae_lambda <= 1:
            raise LaenetError(f"need 0 < gamma <= 1 and 0 <= gae_lambda <= 1, got {self.gamma}, {self.gae_lambda}")
        if self.policy_net not in POLICY_NETS:
            raise LaenetError(f"policy_net must be one of {', '.join(POLICY_NETS)}, got '{self.policy_net}'")
        if self.set_residual not in SET_RESIDUALS:
            raise LaenetError(f"set_residual must be one of {', '.join(SET_RESIDUALS)}, got '{self.set_residual}'")
        if self.target_kl is not None and not self.target_kl > 0:
            raise LaenetError(f"target_kl must be > 0 (or None), got {self.target_kl}")
        if self.learning_rate <= 0:
            raise LaenetError(f"learning_rate must be > 0, got {self.learning_rate}")
        if not seeds.TRAINING_SEED_MIN <= self.seed <= seeds.TRAINING_SEED_MAX:
            raise LaenetError(
                f"PPO seed must lie in [{seeds.TRAINING_SEED_MIN}, {seeds.TRAINING_SEED_MAX}], got {self.seed}"
            )

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.num_steps

    @property
    def minibatch_size(self) -> int:
        return self.batch_size // self.num_minibatches

    @property
    def num_iterations(self) -> int:
        return max(1, self.total_steps // self.batch_size)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def for_net(cls, **given: Any) -> PPOConfig:
        """A config of the given fields over the defaults of their ``policy_net`` (:data:`NET_DEFAULTS`)
        over the class defaults: what a user who names a net but not its width, learning rate or
        initial log-std gets."""
        net = given.get("policy_net", cls.policy_net)
        if net not in NET_DEFAULTS:
            raise LaenetError(f"policy_net must be one of {', '.join(POLICY_NETS)}, got '{net}'")
        return cls(**{**NET_DEFAULTS[net], **given})

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PPOConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise LaenetError(f"unknown PPO settings: {', '.join(unknown)}")
        return cls(**data)


@dataclass(frozen=True)
class TeacherConfig:
    """What the teacher of the set network does (laenet.rl.teacher; docs/fleets.md#a-teacher-for-the-set-network)."""

    teacher: str = "offline"
    episodes: int = 16  # training episodes planned and cloned (round 0)
    dagger_rounds: int = 1  # rounds of relabelling the learner's own states
    dagger_episodes: int = 8  # episodes the learner flies in each round, every state relabelled
    plan_iterations: int = 400  # Adam steps of a sampled episode's plan (the experiment's offline plans: 400)
    replan_iterations: int = 100  # Adam steps of the plan made again from a visited state
    clone_steps: int = 2000  # Adam steps of behaviour cloning on all the data so far, after every round
    learning_rate: float = 3e-3  # Adam's, for cloning
    minibatch: int = 64  # states per cloning step (every UAV of a state with users left)
    validation_episodes: int = 128  # from seeds.VALIDATION_SEED
    fine_tune: bool = True  # PPO from the cloned actor afterwards

    def __post_init__(self) -> None:
        if self.teacher not in TEACHERS:
            raise LaenetError(f"teacher must be one of {', '.join(TEACHERS)}, got '{self.teacher}'")
        for name in ("episodes", "plan_iterations", "replan_iterations", "clone_steps", "minibatch"):
            if getattr(self, name) < 1:
                raise LaenetError(f"teacher setting {name} must be at least 1, got {getattr(self, name)}")
        for name in ("dagger_rounds", "dagger_episodes"):
            if getattr(self, name) < 0:
                raise LaenetError(f"teacher setting {name} must be at least 0, got {getattr(self, name)}")
        if max(self.episodes, self.dagger_episodes) > ROUND_EPISODES:
            raise LaenetError(f"at most {ROUND_EPISODES} teacher episodes per round")
        if not 1 <= self.validation_episodes <= seeds.VALIDATION_EPISODES_MAX:
            raise LaenetError(f"validation_episodes must lie in [1, {seeds.VALIDATION_EPISODES_MAX}]")
        if self.learning_rate <= 0:
            raise LaenetError(f"the teacher's learning_rate must be > 0, got {self.learning_rate}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TeacherConfig:
        unknown = sorted(set(data) - {f.name for f in fields(cls)})
        if unknown:
            raise LaenetError(f"unknown teacher settings: {', '.join(unknown)}")
        return cls(**data)
