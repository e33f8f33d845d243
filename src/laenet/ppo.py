"""The names of laenet's PPO trainer where scripts written before :mod:`laenet.rl` import them: a re-export of
:mod:`laenet.rl`'s modules (``from laenet.ppo import PPOConfig, train`` keeps working)."""

from laenet.rl.agent import Agent, layer_init, mlp
from laenet.rl.config import POLICY_NETS, PPOConfig
from laenet.rl.fast_grad import autograd_gradients, ppo_gradients
from laenet.rl.gae import compute_gae
from laenet.rl.loss import DIAGNOSTICS, LossTerms, Minibatch, ppo_loss
from laenet.rl.normalize import RewardScaler, RunningMeanStd, normalize_obs
from laenet.rl.policy_io import POLICY_FILE, POLICY_FORMAT, PPOPolicy, load_policy
from laenet.rl.reward_check import POLICY_NAMES, checked_reward, policy_name, validate_reward
from laenet.rl.rundir import (
    CHECKPOINT_FILE,
    CHECKPOINT_FORMAT,
    CONFIG_FILE,
    METRICS_FILE,
    RUN_FILES,
    clear_run_dir,
    metrics_csv,
    open_run_dir,
    prepare_run_dir,
)
from laenet.rl.set_agent import REMAINING_POWER, USER_TOKEN, SetActor, SetAgent, SetCritic, SetLayout
from laenet.rl.trainer import PPOTrainer, Rollout, TrainResult, train

__all__ = [
    "CHECKPOINT_FILE",
    "CHECKPOINT_FORMAT",
    "CONFIG_FILE",
    "DIAGNOSTICS",
    "METRICS_FILE",
    "POLICY_FILE",
    "POLICY_FORMAT",
    "POLICY_NAMES",
    "POLICY_NETS",
    "REMAINING_POWER",
    "RUN_FILES",
    "USER_TOKEN",
    "Agent",
    "LossTerms",
    "Minibatch",
    "PPOConfig",
    "PPOPolicy",
    "PPOTrainer",
    "RewardScaler",
    "Rollout",
    "RunningMeanStd",
    "SetActor",
    "SetAgent",
    "SetCritic",
    "SetLayout",
    "TrainResult",
    "autograd_gradients",
    "checked_reward",
    "clear_run_dir",
    "compute_gae",
    "layer_init",
    "load_policy",
    "metrics_csv",
    "mlp",
    "normalize_obs",
    "open_run_dir",
    "policy_name",
    "ppo_gradients",
    "ppo_loss",
    "prepare_run_dir",
    "train",
    "validate_reward",
]
