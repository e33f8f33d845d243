"""GAE-PPO for the trajectory MDP with a pluggable reward: ARPO-PPO (``bottleneck``) and ARPO-LLaRA
(``risk_aware``, eq. 44), read top to bottom like CleanRL's ``ppo_continuous_action.py``.

:class:`PPOTrainer` holds one run; :meth:`PPOTrainer.run_iteration` is the algorithm: rollouts of
``num_steps`` slots in ``num_envs`` batched episodes (:class:`laenet.env.core.BatchedUAVEnv`, no per-env
Python loop), GAE (:func:`laenet.rl.gae.compute_gae`) with bootstrapping on truncation, then ``update_epochs``
epochs of shuffled minibatches of the clipped surrogate (:func:`laenet.rl.loss.ppo_loss`, its gradient by
:func:`laenet.rl.fast_grad.ppo_gradients`) with Adam, linear learning-rate decay and gradient-norm clipping.
:func:`train` runs it with a run directory (:mod:`laenet.rl.rundir`), evaluations and a progress bar.

All randomness of training comes from one ``torch.Generator`` (action noise, minibatch order) and the
environment's counter-based streams, so the same seed on the same device gives bitwise the same policy,
and a run resumed from a checkpoint continues exactly the curve of an uninterrupted one.
"""

from __future__ import annotations

import copy
import json
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from torch import nn

from laenet.env.core import BatchedUAVEnv
from laenet.env.evaluation import evaluate_policy
from laenet.errors import LaenetError
from laenet.files import atomic_write_bytes
from laenet.model import seeds
from laenet.model.rewards import RewardFn
from laenet.model.scenario import Scenario
from laenet.optim.resources import training_allocator
from laenet.progress import ProgressLines, is_terminal
from laenet.rl.agent import Agent
from laenet.rl.config import PPOConfig
from laenet.rl.fast_grad import autograd_gradients, ppo_gradients
from laenet.rl.gae import compute_gae
from laenet.rl.loss import DIAGNOSTICS, Minibatch
from laenet.rl.normalize import RewardScaler, RunningMeanStd, normalize_obs
from laenet.rl.policy_io import PPOPolicy
from laenet.rl.reward_check import checked_reward, policy_name, validate_reward
from laenet.rl.rundir import CHECKPOINT_FORMAT, CONFIG_FILE, RunWriter, open_run_dir, require_tensorboard
from laenet.rl.set_agent import SetAgent, SetLayout

PROGRESS_EVERY_S = 10.0  # seconds between progress lines when stderr is not a terminal


@dataclass
class Rollout:
    """One iteration's data, tensors of shape ``(num_steps, num_envs, ...)``: per UAV ``obs`` ``(.., K * obs_dim)``,
    ``actions`` ``(.., K * act_dim)``, ``logprobs`` ``(.., K)``; per env ``states`` ``(.., state_dim)`` (None for
    one UAV, whose critic sees ``obs``), ``dones``, and ``rewards``, ``values``, ``advantages``, ``returns``
    ``(T, E)`` for a team reward or ``(T, E, K)`` for rewards per UAV."""

    obs: torch.Tensor
    actions: torch.Tensor
    logprobs: torch.Tensor
    rewards: torch.Tensor
    dones: torch.Tensor
    values: torch.Tensor
    advantages: torch.Tensor
    returns: torch.Tensor
    episode_stats: dict[str, float]
    states: torch.Tensor | None = None


class RolloutBatch:
    """A rollout's (slot, env) pairs as the rows of one tensor, its fields side by side, so that a minibatch is
    one gather (:meth:`minibatch`); a minibatch holds every UAV of its pairs, and a team advantage is shared by
    the UAVs of its env."""

    PACKED = ("obs", "actions", "logprobs", "states", "advantages", "returns", "values")

    def __init__(self, rollout: Rollout, obs_dim: int, act_dim: int, num_uavs: int) -> None:
        self.obs_dim, self.act_dim, self.num_uavs = obs_dim, act_dim, num_uavs
        self.value_shape = rollout.values.shape[2:]  # () for a team reward, (W,) for W reward columns
        self.size = rollout.obs.shape[0] * rollout.obs.shape[1]
        fields = {name: getattr(rollout, name) for name in self.PACKED}
        rows = {name: value.reshape(self.size, -1) for name, value in fields.items() if value is not None}
        self.names = list(rows)
        self.widths = [value.shape[1] for value in rows.values()]
        self.packed = torch.cat(list(rows.values()), dim=1)

    def minibatch(self, pairs: torch.Tensor) -> Minibatch:
        """The minibatch of the (slot, env) pairs ``pairs``: actor rows one per UAV, critic rows one per pair."""
        field = dict(zip(self.names, self.packed.index_select(0, pairs).split(self.widths, dim=1), strict=True))
        rows = pairs.shape[0]
        return Minibatch(
            obs=field["obs"].reshape(-1, self.obs_dim),
            actions=field["actions"].reshape(-1, self.act_dim),
            logprobs=field["logprobs"].reshape(-1),
            advantages=field["advantages"].expand(-1, self.num_uavs).reshape(-1),  # (rows, 1) or (rows, K)
            returns=field["returns"].reshape(rows, *self.value_shape),
            values=field["values"].reshape(rows, *self.value_shape),
            states=field.get("states"),
        )


class PPOTrainer:
    """The state of one PPO run (agent, optimiser, normalisers, generator, environments) and its steps.

    With a fleet of K > 1 UAVs this is MAPPO (docs/fleets.md#mappo): the actor is shared by the UAVs (one row
    per UAV and env, on the UAV's own observation), the critic is centralised (the env's global state, one
    row per env) and GAE runs on the team reward, or on each UAV's reward when the reward gives one per UAV.
    With one UAV the critic reads the observation (the one UAV's global state is its observation) and every
    tensor and operation is the single-agent PPO's.
    """

    def __init__(self, scenario: Scenario, reward_fn: RewardFn, config: PPOConfig, label: str = "") -> None:
        self.scenario = scenario
        self.config = config
        self.device = torch.device(config.device)
        self.name = policy_name(reward_fn, label)
        self.env = BatchedUAVEnv(
            scenario,
            config.num_envs,
            seed=seeds.training_episode_seed(config.seed),
            device=self.device,
            reward_fn=checked_reward(reward_fn, self.name),
            allocator=training_allocator(scenario),
        )
        self.num_uavs = self.env.num_uavs
        self.centralised = self.num_uavs > 1  # the critic reads the global state, not the observation
        self.reward_columns = validate_reward(scenario, reward_fn, self.name) if self.centralised else 1
        self.set_net = config.policy_net == "set"
        self.agent = (
            SetAgent(
                SetLayout.of(self.env),
                self.env.act_dim,
                config.hidden,
                config.init_log_std,
                config.seed,
                per_uav=self.reward_columns > 1,
                residual=config.set_residual,
            ).to(self.device)
            if self.set_net
            else Agent(
                self.env.obs_dim,
                self.env.act_dim,
                config.hidden,
                config.init_log_std,
                config.seed,
                state_dim=self.env.state_dim if self.centralised else None,
                value_dim=self.reward_columns,
            ).to(self.device)
        )
        self.flat_params = self.agent.flatten_parameters()
        self.optimizer = torch.optim.Adam(
            [self.flat_params], lr=config.learning_rate, eps=1e-5, fused=self.device.type in ("cpu", "cuda")
        )
        self.generator = torch.Generator(device=self.device).manual_seed(config.seed)
        norm_obs = config.norm_obs and not self.set_net  # the set network reads raw features (SetAgent)
        self.obs_rms = RunningMeanStd((self.env.obs_dim,), self.device) if norm_obs else None
        self.state_rms = RunningMeanStd((self.env.state_dim,), self.device) if norm_obs and self.centralised else None
        returns_shape = (config.num_envs,) if self.reward_columns == 1 else (config.num_envs, self.reward_columns)
        self.reward_scaler = (
            RewardScaler(returns_shape, config.gamma, config.reward_clip, self.device) if config.norm_reward else None
        )
        self.iteration = 0
        self.global_step = 0
        self.raw_obs = self.env.reset()
        self.raw_state = self.env.global_state if self.centralised else None
        if self.obs_rms is not None:
            self.obs_rms.update(self._rows(self.raw_obs))
        if self.state_rms is not None and self.raw_state is not None:
            self.state_rms.update(self.raw_state)
        self.episode_sums: dict[str, torch.Tensor] = {"return": self._zeros()}

    def _rows(self, obs: torch.Tensor) -> torch.Tensor:
        """Observations ``(E, obs_dim)`` or ``(E, K, obs_dim)`` as the actor's rows ``(E * K, obs_dim)``."""
        return obs.reshape(-1, self.env.obs_dim)

    def _zeros(self) -> torch.Tensor:
        return torch.zeros(self.config.num_envs, dtype=torch.float64, device=self.device)

    def observe(self, raw: torch.Tensor, update: bool) -> torch.Tensor:
        """Normalised actor rows ``(E * K, obs_dim)``; ``update`` folds them into the running statistics first."""
        rows = self._rows(raw)
        if update and self.obs_rms is not None:
            self.obs_rms.update(rows)
        return normalize_obs(rows, self.obs_rms, self.config.obs_clip)

    def observe_state(self, raw: torch.Tensor | None, update: bool) -> torch.Tensor | None:
        """Normalised global state ``(E, state_dim)`` of a fleet (None for one UAV)."""
        if raw is None:
            return None
        if update and self.state_rms is not None:
            self.state_rms.update(raw)
        return normalize_obs(raw, self.state_rms, self.config.obs_clip)

    def policy(self) -> PPOPolicy:
        """The current actor as a deterministic policy (a copy, unaffected by further training)."""
        rms = None
        if self.obs_rms is not None:
            rms = RunningMeanStd((self.env.obs_dim,), self.device)
            rms.load_state_dict(self.obs_rms.state_dict())
        return PPOPolicy(
            self.name,
            copy.deepcopy(self.agent.actor_mean),
            rms,
            self.config.obs_clip,
            self.env.obs_dim,
            self.config.policy_net,
        )

    # --------------------------------------------------------------------------------- one iteration
    def run_iteration(self) -> dict[str, float]:
        """One PPO iteration: learning rate, rollout (with GAE), update; returns its metrics."""
        lr = self.set_learning_rate()
        t0 = time.perf_counter()
        rollout = self.collect_rollout()
        t1 = time.perf_counter()
        stats = self.update(rollout)
        t2 = time.perf_counter()
        self.iteration += 1
        return {
            "iteration": self.iteration,
            "global_step": self.global_step,
            "learning_rate": lr,
            **rollout.episode_stats,
            **stats,
            "rollout_s": t1 - t0,
            "update_s": t2 - t1,
            "steps_per_s": self.config.batch_size / (t2 - t0),
        }

    def set_learning_rate(self) -> float:
        """Linear decay from ``learning_rate`` (iteration 1) towards 0 (after the last one)."""
        lr = self.config.learning_rate
        if self.config.anneal_lr:
            lr *= 1.0 - self.iteration / self.config.num_iterations
        self.optimizer.param_groups[0]["lr"] = lr
        return lr

    def collect_rollout(self) -> Rollout:
        """``num_steps`` slots of every env with the stochastic policy, then GAE."""
        cfg, env, k = self.config, self.env, self.num_uavs
        shape = (cfg.num_steps, cfg.num_envs)
        value_shape = shape if self.reward_columns == 1 else (*shape, self.reward_columns)
        obs_buf = torch.zeros(*shape, k * env.obs_dim, device=self.device)
        actions = torch.zeros(*shape, k * env.act_dim, device=self.device)
        logprobs = torch.zeros(*shape, k, device=self.device)
        states = torch.zeros(*shape, env.state_dim, device=self.device) if self.centralised else None
        rewards, values = torch.zeros(value_shape, device=self.device), torch.zeros(value_shape, device=self.device)
        dones = torch.zeros(shape, dtype=torch.bool, device=self.device)
        finished: dict[str, torch.Tensor] = {}
        episodes = torch.zeros((), device=self.device)
        latency_sum = torch.zeros((), dtype=torch.float64, device=self.device)
        length_sum = torch.zeros((), dtype=torch.float64, device=self.device)
        unfinished_sum = torch.zeros((), dtype=torch.float64, device=self.device)
        obs = self.observe(self.raw_obs, update=False)
        state = self.observe_state(self.raw_state, update=False)
        for step in range(cfg.num_steps):
            obs_buf[step] = obs.reshape(cfg.num_envs, -1)
            if states is not None and state is not None:  # a fleet's centralised critic rows
                states[step] = state
            with torch.no_grad():
                action, logprob, _, value = self.agent.get_action_and_value(obs, generator=self.generator, state=state)
            out = env.step(action.reshape(cfg.num_envs, k, env.act_dim))
            done = out.terminated | out.truncated
            reward = out.reward.to(torch.float64)
            for name, part in {"return": reward, **out.components}.items():
                part = part.to(torch.float64)  # a team's episode return sums its UAVs' rewards
                self.episode_sums[name] = self.episode_sums.get(name, self._zeros()) + (
                    part if part.ndim == 1 else part.sum(dim=1)
                )
            scaled = self.reward_scaler(reward, done) if self.reward_scaler is not None else reward
            scaled = scaled.to(torch.float32)
            if bool(out.truncated.any()):  # bootstrap: add gamma V(last observation) to a cut episode's reward
                with torch.no_grad():
                    final_state = self.observe_state(out.final_state, update=False) if self.centralised else None
                    final = self.observe(out.final_obs, update=False) if final_state is None else final_state
                    final_value = self.agent.get_value(final)
                truncated = out.truncated if scaled.ndim == 1 else out.truncated[:, None]
                scaled = scaled + cfg.gamma * final_value * truncated
            if out.episodes is not None:
                episodes = episodes + len(out.episodes)
                latency_sum = latency_sum + out.episodes.latency_s.sum()
                length_sum = length_sum + out.episodes.length.to(torch.float64).sum()
                unfinished_sum = unfinished_sum + out.episodes.unfinished.to(torch.float64).sum()
            for name, total in self.episode_sums.items():
                finished[name] = (
                    finished.get(name, torch.zeros((), dtype=torch.float64, device=self.device))
                    + torch.where(done, total, 0.0).sum()
                )
                self.episode_sums[name] = torch.where(done, 0.0, total)
            actions[step] = action.reshape(cfg.num_envs, -1)
            logprobs[step], values[step] = logprob.reshape(cfg.num_envs, k), value
            rewards[step], dones[step] = scaled, done
            self.raw_obs, self.raw_state = out.obs, (out.state if self.centralised else None)
            obs = self.observe(out.obs, update=True)
            state = self.observe_state(self.raw_state, update=True)
        with torch.no_grad():
            next_value = self.agent.get_value(obs if state is None else state)
        advantages, returns = compute_gae(rewards, values, dones, next_value, cfg.gamma, cfg.gae_lambda)
        self.global_step += cfg.batch_size
        count = float(episodes)
        stats = {"episodes": count}
        if count:
            stats.update(
                {
                    "episode_latency_s": float(latency_sum) / count,
                    "episode_length": float(length_sum) / count,
                    "episode_unfinished": float(unfinished_sum) / count,
                }
            )
            stats.update(
                {
                    f"episode_{name}" if name == "return" else f"reward/{name}": float(total) / count
                    for name, total in finished.items()
                }
            )
        return Rollout(obs_buf, actions, logprobs, rewards, dones, values, advantages, returns, stats, states)

    def update(self, rollout: Rollout) -> dict[str, float]:
        """``update_epochs`` epochs of Adam on shuffled minibatches of the clipped PPO loss (its gradient by
        :func:`~laenet.rl.fast_grad.ppo_gradients`, by autograd for the set network), clipped to ``max_grad_norm``."""
        cfg = self.config
        batch = RolloutBatch(rollout, self.env.obs_dim, self.env.act_dim, self.num_uavs)
        sums = torch.zeros(len(DIAGNOSTICS), device=self.device)  # one read-back per update, not per minibatch
        updates = 0
        for _ in range(cfg.update_epochs):
            order = torch.randperm(cfg.batch_size, generator=self.generator, device=self.device)
            for start in range(0, cfg.batch_size, cfg.minibatch_size):
                minibatch = batch.minibatch(order[start : start + cfg.minibatch_size])
                if self.set_net:
                    grads, diagnostics = autograd_gradients(self.agent, minibatch, cfg)
                else:
                    with torch.no_grad():
                        grads, diagnostics = ppo_gradients(self.agent, minibatch, cfg)
                self.flat_params.grad = torch.cat([grad.reshape(-1) for grad in grads])
                nn.utils.clip_grad_norm_(self.flat_params, cfg.max_grad_norm)
                self.optimizer.step()
                sums += diagnostics
                updates += 1
        stats = dict(zip(DIAGNOSTICS, (sums / updates).tolist(), strict=True))
        returns, values = rollout.returns.reshape(-1), rollout.values.reshape(-1)
        var_returns = returns.var()
        stats["explained_variance"] = (
            float("nan") if float(var_returns) == 0 else float(1.0 - (returns - values).var() / var_returns)
        )
        stats["log_std"] = float(self.agent.actor_logstd.mean().detach())
        return stats

    def evaluate(self) -> float:
        """Mean latency of the deterministic policy on the fixed evaluation episodes."""
        result = evaluate_policy(
            self.scenario, self.policy(), self.config.eval_episodes, self.config.eval_seed, device=str(self.device)
        )
        return result.latency_mean_s

    # ------------------------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue bitwise where this iteration ended (tensors cloned)."""
        return {
            "format": CHECKPOINT_FORMAT,
            "config": self.config.to_dict(),
            "iteration": self.iteration,
            "global_step": self.global_step,
            "agent": copy.deepcopy(self.agent.state_dict()),
            "optimizer": copy.deepcopy(self.optimizer.state_dict()),
            "generator": self.generator.get_state(),
            "obs_rms": None if self.obs_rms is None else self.obs_rms.state_dict(),
            "state_rms": None if self.state_rms is None else self.state_rms.state_dict(),
            "reward_scaler": None if self.reward_scaler is None else self.reward_scaler.state_dict(),
            "env": self.env.state_dict(),
            "raw_obs": self.raw_obs.clone(),
            "raw_state": None if self.raw_state is None else self.raw_state.clone(),
            "episode_sums": {k: v.clone() for k, v in self.episode_sums.items()},
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        # checkpoints written before the set network, and before its residual could be restricted
        saved = {"policy_net": "mlp", "set_residual": "free", **state["config"]}
        if saved != self.config.to_dict():
            changed = sorted(k for k, v in self.config.to_dict().items() if saved.get(k) != v)
            raise LaenetError(f"checkpoint was written with other PPO settings ({', '.join(changed)})")
        self.iteration, self.global_step = int(state["iteration"]), int(state["global_step"])
        self.agent.load_state_dict(state["agent"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"].cpu())
        if self.obs_rms is not None:
            self.obs_rms.load_state_dict(state["obs_rms"])
        if self.state_rms is not None:
            self.state_rms.load_state_dict(state["state_rms"])
        if self.reward_scaler is not None:
            self.reward_scaler.load_state_dict(state["reward_scaler"])
        self.env.load_state_dict(state["env"])
        self.raw_obs = state["raw_obs"].to(self.device)
        self.raw_state = None if state["raw_state"] is None else state["raw_state"].to(self.device)
        self.episode_sums = {k: v.to(self.device) for k, v in state["episode_sums"].items()}


@dataclass
class TrainResult:
    policy: PPOPolicy
    history: list[dict[str, Any]]
    final_eval_latency_s: float
    initial_eval_latency_s: float
    iterations: int
    global_step: int
    wall_s: float
    config: PPOConfig
    run_dir: Path | None = None


def train(
    scenario: Scenario,
    reward_fn: RewardFn,
    config: PPOConfig,
    out_dir: str | Path | None = None,
    progress: bool = True,
    resume: bool = False,
    run_info: Mapping[str, Any] | None = None,
    on_iteration: Callable[[dict[str, Any]], None] | None = None,
    label: str = "",
    overwrite: bool = False,
    tensorboard: bool = False,
) -> TrainResult:
    """Train a PPO policy with ``reward_fn`` on ``scenario``.

    With ``out_dir`` the run directory receives ``config.json`` (``config`` plus ``run_info``),
    ``metrics.csv``, ``checkpoint.pt`` after the first iteration, every ``checkpoint_every`` iterations and at
    the end, and the final ``policy.pt``; ``resume`` continues from its checkpoint.  A run directory left by a
    run stopped before its first checkpoint (with ``overwrite``: by any run) is emptied first, with a notice
    on stderr.  The reward is checked on one step before
    anything is written.  On KeyboardInterrupt the last completed iteration is checkpointed and the
    interrupt re-raised.  ``on_iteration`` receives each iteration's metrics row.  ``tensorboard`` also writes
    every metrics row as TensorBoard scalars to ``out_dir/tensorboard`` (needs the ``tensorboard`` package).
    """
    if tensorboard:
        require_tensorboard()
    validate_reward(scenario, reward_fn, policy_name(reward_fn, label))
    run_dir = Path(out_dir) if out_dir is not None else None
    checkpoint = open_run_dir(run_dir, resume, overwrite) if run_dir is not None else None
    trainer = PPOTrainer(scenario, reward_fn, config, label)
    history: list[dict[str, Any]] = []
    wall_before = 0.0
    if checkpoint is not None:
        trainer.load_state_dict(checkpoint)
        history = list(checkpoint["history"])
        wall_before = float(checkpoint["wall_s"])
    writer = None
    if run_dir is not None:
        run_dir.mkdir(parents=True, exist_ok=True)
        info = {
            "scenario": scenario.model_dump(mode="json"),
            "policy_name": trainer.name,
            **(run_info or {}),
            "ppo": config.to_dict(),
        }
        atomic_write_bytes(run_dir / CONFIG_FILE, (json.dumps(info, indent=2) + "\n").encode())
        writer = RunWriter(run_dir, purge_step=trainer.global_step + 1, tensorboard=tensorboard)
    start = time.perf_counter()

    def snapshot() -> dict[str, Any]:
        return {**trainer.state_dict(), "history": list(history), "wall_s": wall_before + time.perf_counter() - start}

    last = snapshot()
    columns = (
        TextColumn(f"training {trainer.name}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        TextColumn("{task.fields[status]}"),
    )
    try:
        if not history:
            history.append({"iteration": 0, "global_step": 0, "wall_s": 0.0, "eval_latency_s": trainer.evaluate()})
            last = snapshot()
            if writer is not None:
                writer.metrics(history)
        live = progress and is_terminal()
        lines = ProgressLines(f"train {trainer.name}", every_s=PROGRESS_EVERY_S) if progress and not live else None
        if lines is not None:
            lines.begin("iterations", config.num_iterations, done=trainer.iteration)
        with Progress(*columns, disable=not live, console=Console(stderr=True)) as bar:
            task = bar.add_task(
                "train", total=config.num_iterations, completed=trainer.iteration, status=_status(history)
            )
            while trainer.iteration < config.num_iterations:
                row: dict[str, Any] = trainer.run_iteration()
                if trainer.iteration % config.eval_every == 0 or trainer.iteration == config.num_iterations:
                    row["eval_latency_s"] = trainer.evaluate()
                row["wall_s"] = wall_before + time.perf_counter() - start
                history.append(row)
                last = snapshot()
                if writer is not None:
                    writer.metrics(history)
                    if trainer.iteration % config.checkpoint_every == 0 or trainer.iteration == 1:
                        writer.checkpoint(last)
                if on_iteration is not None:
                    on_iteration(row)
                bar.update(task, completed=trainer.iteration, status=_status(history))
                if lines is not None:
                    lines.update(trainer.iteration, f"step {trainer.global_step}, {_status(history)}")
    except KeyboardInterrupt:
        if writer is not None:
            writer.checkpoint(last)
            writer.close()
        raise
    policy = trainer.policy()
    if writer is not None:
        writer.checkpoint(last)
        writer.policy(policy)
        writer.close()
    evaluated = [r["eval_latency_s"] for r in history if "eval_latency_s" in r]
    return TrainResult(
        policy=policy,
        history=history,
        final_eval_latency_s=evaluated[-1],
        initial_eval_latency_s=evaluated[0],
        iterations=trainer.iteration,
        global_step=trainer.global_step,
        wall_s=float(last["wall_s"]),
        config=config,
        run_dir=run_dir,
    )


def _status(history: list[dict[str, Any]]) -> str:
    latency = next((r["eval_latency_s"] for r in reversed(history) if "eval_latency_s" in r), float("nan"))
    ret = next((r["episode_return"] for r in reversed(history) if "episode_return" in r), float("nan"))
    return f"eval latency {latency:.2f} s  episode return {ret:.1f}"
