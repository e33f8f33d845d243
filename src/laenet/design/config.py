"""The reward-design loop's settings, without torch, so that ``laenet design-reward`` states its defaults and
help from them: :class:`DesignConfig` (Algorithm 2's rounds, candidates and final selection),
:class:`EvaluationConfig` (the evaluation configuration ``Phi`` of eq. 38) and the PPO layout of a
candidate's training."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, TypedDict

from laenet.design.sandbox.limits import SandboxLimits
from laenet.errors import LaenetError
from laenet.rl.config import PPOConfig


class TrainingLayout(TypedDict):
    """The rollout and update layout of a candidate's training (fields of :class:`PPOConfig`)."""

    num_steps: int
    num_minibatches: int
    update_epochs: int
    learning_rate: float


# the candidates' trainings keep the layout they were calibrated with (64 slots per env and iteration, 8
# minibatches, 10 epochs, learning rate 3e-4), not laenet train's default (docs/llara.md#gae-ppo-v-a-gae-ppo-strategy)
TRAINING_LAYOUT = TrainingLayout(num_steps=64, num_minibatches=8, update_epochs=10, learning_rate=3e-4)
ROLLOUT_SLOTS = TRAINING_LAYOUT["num_steps"]  # slots per env and PPO iteration


@dataclass(frozen=True)
class EvaluationConfig:
    """The evaluation configuration ``Phi`` of eq. 38: training budget, held-out episodes, time limit."""

    train_steps: int = 16_384  # environment slots of one training, over all envs
    num_envs: int = 32
    eval_episodes: int = 100
    eval_seed: int = 1_000_000  # held-out episodes eval_seed, ... of a job without a secret seed (heldout_seed)
    curve_points: int = 8  # deterministic evaluations during training, for the latency curve
    train_timeout_s: float = 1800.0

    def __post_init__(self) -> None:
        for name in ("train_steps", "num_envs", "eval_episodes", "curve_points"):
            if getattr(self, name) < 1:
                raise LaenetError(f"{name.replace('_', '-')} must be at least 1, got {getattr(self, name)}")
        if self.train_timeout_s <= 0:
            raise LaenetError(f"the training time limit must be positive, got {self.train_timeout_s} s")

    def ppo_config(self, seed: int) -> PPOConfig:
        """PPO with :data:`TRAINING_LAYOUT`, the other defaults of docs/llara.md#gae-ppo-v-a-gae-ppo-strategy and
        this budget; a checkpoint after every iteration."""
        iterations = max(1, self.train_steps // (self.num_envs * ROLLOUT_SLOTS))
        return PPOConfig(
            total_steps=self.train_steps,
            num_envs=self.num_envs,
            seed=seed,
            **TRAINING_LAYOUT,
            eval_every=max(1, iterations // self.curve_points),
            checkpoint_every=1,
        )


@dataclass(frozen=True)
class DesignConfig:
    """The loop's settings: I rounds of K candidates, retries, archive, final selection, evaluation."""

    candidates: int = 4  # K
    rounds: int = 2  # I
    retries: int = 1  # re-asks of a rejected answer, per candidate
    archive_size: int = 4  # best candidates kept in view of the refinement
    finalists: int = 2  # best of the archive retrained on every final seed
    final_seeds: int = 3
    seed: int = 0  # training seed of the rounds; the final seeds are seed, seed + 1, ...
    check_time_s: float = SandboxLimits.time_s  # wall time of a candidate's run in the sandbox
    static_rules: bool = True  # False only to show that the isolation holds without them (tests)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    answer: Literal["code", "structured"] = "code"  # the form of the designer's answers
    precheck: bool = False  # reject a structured candidate that ranks a slower reference flight higher

    def __post_init__(self) -> None:
        if self.answer not in ("code", "structured"):
            raise LaenetError(f"--answer must be code or structured, got {self.answer!r}")
        if self.precheck and self.answer != "structured":
            raise LaenetError("--precheck needs --answer structured (code answers are only run isolated)")
        for name in ("candidates", "rounds", "archive_size", "finalists", "final_seeds"):
            if getattr(self, name) < 1:
                raise LaenetError(f"--{name.replace('_', '-')} must be at least 1, got {getattr(self, name)}")
        if self.retries < 0:
            raise LaenetError(f"--retries must be >= 0, got {self.retries}")
        if self.check_time_s <= 0:
            raise LaenetError(f"--check-timeout must be positive, got {self.check_time_s}")

    @property
    def final_seed_list(self) -> list[int]:
        return [self.seed + i for i in range(self.final_seeds)]
