"""GAE-PPO for the trajectory MDP with a pluggable reward: ARPO-PPO (``bottleneck``) and ARPO-LLaRA
(``risk_aware``, eq. 44), read top to bottom like CleanRL's ``ppo_continuous_action.py``, for a population of
P members at once (docs/llara.md#a-population-trained-at-once); one run is a population of one.

:class:`PPOTrainer` holds the members' state; :meth:`PPOTrainer.run_iteration` is the algorithm: rollouts of
``num_steps`` slots in ``num_envs`` batched episodes per member, all members' episodes one
:class:`laenet.env.core.BatchedUAVEnv` of P x ``num_envs`` envs (member m's are envs m E .. (m + 1) E - 1, played
with its own episode seeds), each member's reward on its own envs, GAE (:func:`laenet.rl.gae.compute_gae`) with
bootstrapping on truncation, then ``update_epochs`` epochs of shuffled minibatches of the clipped surrogate
(:func:`laenet.rl.loss.ppo_loss`, its gradient by autograd) with Adam, linear learning-rate decay and
gradient-norm clipping.  :func:`laenet.rl.trainer.train` and :func:`~laenet.rl.trainer.train_population` run
it with run directories (:mod:`laenet.rl.rundir`), evaluations and a progress bar.

Each member's randomness comes from its own ``torch.Generator`` (action noise, minibatch order) and its
episodes' counter-based streams, and every reduction (advantage normalisation, losses, gradient norms,
running statistics) is over one member's rows: a member trains the same policy, bit for bit on one thread,
whatever the other members are (``tests/test_population.py``), the same seed on the same device gives bitwise
the same policy, and a run resumed from its checkpoint continues exactly the curve of an uninterrupted one.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import replace
from typing import Any

import torch

from laenet.env.core import BatchedUAVEnv, ResourceMode
from laenet.env.evaluation import evaluate_policy
from laenet.env.safety import separation_shield
from laenet.env.state import group_state, stack_group_states
from laenet.errors import LaenetError
from laenet.model import seeds
from laenet.model.rewards import RewardContext, RewardFn
from laenet.model.scenario import Scenario
from laenet.optim.resources import training_allocator
from laenet.rl.agent import Agent
from laenet.rl.config import PPOConfig
from laenet.rl.gae import compute_gae
from laenet.rl.loss import DIAGNOSTICS, Minibatch, ppo_loss
from laenet.rl.normalize import RewardScaler, RunningMeanStd, normalize_obs, variance
from laenet.rl.policy_io import PPOPolicy
from laenet.rl.population import PopulationAgent, member_optimizer_state, stack_optimizer_states
from laenet.rl.reward_check import checked_reward, policy_name, validate_reward
from laenet.rl.rollout import Member, Rollout, RolloutBatch, context_rows
from laenet.rl.rundir import CHECKPOINT_FORMAT
from laenet.rl.set_agent import SetAgent, SetLayout

# settings added after checkpoints were written: their value in an older checkpoint
SETTINGS_SINCE = {"policy_net": "mlp", "set_residual": "free", "target_kl": None, "compile": False}


class PPOTrainer:
    """The state of P PPO runs trained at once (agents, optimiser, normalisers, generators, environments) and
    their steps; ``PPOTrainer(scenario, reward_fn, config, label)`` is one run, ``members`` a population that
    shares ``config`` but for each member's seed and reward.

    With a fleet of K > 1 UAVs this is MAPPO (docs/fleets.md#mappo): the actor is shared by the UAVs (one row
    per UAV and env, on the UAV's own observation), the critic is centralised (the env's global state, one
    row per env) and GAE runs on the team reward, or on each UAV's reward when the reward gives one per UAV.
    With one UAV the critic reads the observation (the one UAV's global state is its observation) and every
    tensor and operation is the single-agent PPO's.  A member whose reward fails (an exception, a wrong shape,
    NaN) or whose update is not finite is stopped (:attr:`stopped`): it takes no more Adam steps and its
    UAVs hover, while the others go on.
    """

    def __init__(
        self,
        scenario: Scenario,
        reward_fn: RewardFn | None,
        config: PPOConfig,
        label: str = "",
        members: Sequence[Member] | None = None,
    ) -> None:
        if members is None:
            if reward_fn is None:
                raise ValueError("PPOTrainer needs a reward_fn or members")
            members = [Member(reward_fn, config.seed, label)]
        if not members:
            raise ValueError("a population needs at least one member")
        self.scenario = scenario
        self.config = config
        self.members = list(members)
        self.num_members = p = len(self.members)
        self.configs = [replace(config, seed=member.seed) for member in self.members]
        self.device = torch.device(config.device)
        self.names = [policy_name(member.reward_fn, member.label) for member in self.members]
        self.name = self.names[0]
        self.reward_fns = [checked_reward(m.reward_fn, name) for m, name in zip(self.members, self.names, strict=True)]
        episode_seeds = [seeds.training_episode_seed(member.seed) for member in self.members]
        self.env = BatchedUAVEnv(
            scenario,
            p * config.num_envs,
            seed=episode_seeds[0] if p == 1 else episode_seeds,
            device=self.device,
            allocator=training_allocator(scenario),
        )
        self.num_uavs = self.env.num_uavs
        self.centralised = self.num_uavs > 1  # the critic reads the global state, not the observation
        columns = {
            validate_reward(scenario, m.reward_fn, name) if self.centralised else 1
            for m, name in zip(self.members, self.names, strict=True)
        }
        if len(columns) > 1:
            raise LaenetError("the members of a population must all give team rewards or all rewards per UAV")
        self.reward_columns = columns.pop()
        self.set_net = config.policy_net == "set"
        self.agent = PopulationAgent([self._member_agent(member) for member in self.members])
        self.optimizer = torch.optim.Adam(
            self.agent.member_parameters,
            lr=config.learning_rate,
            eps=1e-5,
            fused=self.device.type in ("cpu", "cuda"),
        )
        self.generators = [torch.Generator(device=self.device).manual_seed(m.seed) for m in self.members]
        self.minibatch_loss = torch.compile(self._minibatch_loss) if config.compile else self._minibatch_loss
        norm_obs = config.norm_obs and not self.set_net  # the set network reads raw features (SetAgent)
        self.obs_rms = RunningMeanStd((self.env.obs_dim,), self.device, p) if norm_obs else None
        self.state_rms = (
            RunningMeanStd((self.env.state_dim,), self.device, p) if norm_obs and self.centralised else None
        )
        returns_shape = (p, config.num_envs) + ((self.reward_columns,) if self.reward_columns > 1 else ())
        self.reward_scaler = (
            RewardScaler(returns_shape, config.gamma, config.reward_clip, self.device, p)
            if config.norm_reward
            else None
        )
        self.stopped: dict[int, str] = {}  # member -> why it stopped
        self.iteration = 0
        self.global_step = 0
        self.raw_obs = self.env.reset()
        self.raw_state = self.env.global_state if self.centralised else None
        if self.obs_rms is not None:
            self.obs_rms.update(self._rows(self.raw_obs))
        if self.state_rms is not None and self.raw_state is not None:
            self.state_rms.update(self._rows(self.raw_state))
        self.episode_sums: dict[str, torch.Tensor] = {"return": self._zeros()}
        self.components: list[set[str]] = [set() for _ in range(p)]  # each member's reward components

    def _member_agent(self, member: Member) -> Agent:
        """One member's networks, initialised from its seed (the agent it would have alone), its actor from
        ``member.initial_actor`` where given."""
        cfg, seed = self.config, member.seed
        agent: Agent
        if self.set_net:
            agent = SetAgent(
                SetLayout.of(self.env),
                self.env.act_dim,
                cfg.hidden,
                cfg.init_log_std,
                seed,
                per_uav=self.reward_columns > 1,
                residual=cfg.set_residual,
            ).to(self.device)
        else:
            agent = Agent(
                self.env.obs_dim,
                self.env.act_dim,
                cfg.hidden,
                cfg.init_log_std,
                seed,
                state_dim=self.env.state_dim if self.centralised else None,
                value_dim=self.reward_columns,
            ).to(self.device)
        if member.initial_actor is not None:  # a start of the actor's own, e.g. a cloned policy (laenet.rl.teacher)
            agent.actor_mean.load_state_dict(member.initial_actor)
        return agent

    @property
    def active(self) -> list[bool]:
        """Whether each member is still training."""
        return [m not in self.stopped for m in range(self.num_members)]

    def _rows(self, raw: torch.Tensor) -> torch.Tensor:
        """Env rows ``(P E, ...)`` (observations ``(P E, obs_dim)`` or ``(P E, K, obs_dim)``, global states) as
        each member's rows ``(P, E K, width)``."""
        return raw.reshape(self.num_members, -1, raw.shape[-1])

    def _zeros(self) -> torch.Tensor:
        return torch.zeros(self.env.num_envs, dtype=torch.float64, device=self.device)

    def observe(self, raw: torch.Tensor, update: bool) -> torch.Tensor:
        """Normalised actor rows ``(P, E K, obs_dim)``; ``update`` folds them into the running statistics first."""
        rows = self._rows(raw)
        if update and self.obs_rms is not None:
            self.obs_rms.update(rows)
        return normalize_obs(rows, self.obs_rms, self.config.obs_clip)

    def observe_state(self, raw: torch.Tensor | None, update: bool) -> torch.Tensor | None:
        """Normalised global states ``(P, E, state_dim)`` of a fleet (None for one UAV)."""
        if raw is None:
            return None
        rows = self._rows(raw)
        if update and self.state_rms is not None:
            self.state_rms.update(rows)
        return normalize_obs(rows, self.state_rms, self.config.obs_clip)

    def policy(self, member: int = 0) -> PPOPolicy:
        """Member ``member``'s current actor as a deterministic policy (a copy, unaffected by further training)."""
        rms = None
        if self.obs_rms is not None:
            rms = RunningMeanStd((self.env.obs_dim,), self.device)
            rms.load_state_dict(self.obs_rms.member_state(member))
        return PPOPolicy(
            self.names[member],
            self.agent.member_actor(member),
            rms,
            self.config.obs_clip,
            self.env.obs_dim,
            self.config.policy_net,
        )

    # --------------------------------------------------------------------------------- one iteration
    def run_iteration(self) -> list[dict[str, float]]:
        """One PPO iteration of every member: learning rate, rollout (with GAE), update; each member's metrics."""
        lr = self.set_learning_rate()
        t0 = time.perf_counter()
        rollout = self.collect_rollout()
        t1 = time.perf_counter()
        stats = self.update(rollout)
        t2 = time.perf_counter()
        self.iteration += 1
        timing = {
            "rollout_s": t1 - t0,
            "update_s": t2 - t1,
            "steps_per_s": self.num_members * self.config.batch_size / (t2 - t0),
        }
        return [
            {
                "iteration": self.iteration,
                "global_step": self.global_step,
                "learning_rate": lr,
                **rollout.episode_stats[m],
                **stats[m],
                **timing,
            }
            for m in range(self.num_members)
        ]

    def set_learning_rate(self) -> float:
        """Linear decay from ``learning_rate`` (iteration 1) towards 0 (after the last one); the members train in
        step, so each member's rate is that of its own iteration."""
        lr = self.config.learning_rate
        if self.config.anneal_lr:
            lr *= 1.0 - self.iteration / self.config.num_iterations
        self.optimizer.param_groups[0]["lr"] = lr
        return lr

    def member_rewards(self, ctx: RewardContext) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Each member's reward on its own envs: ``(P E,)`` (``(P E, W)`` per UAV) and each component summed over
        the UAVs ``(P E,)`` (0 where a member's reward has no such component).  A member whose reward fails is
        stopped, and gets 0 from then on."""
        e, columns = self.config.num_envs, self.reward_columns
        rewards, parts = [], []
        for m, reward_fn in enumerate(self.reward_fns):
            reward, components = None, {}
            if m not in self.stopped:
                try:
                    reward, components = reward_fn(
                        ctx if self.num_members == 1 else context_rows(ctx, m * e, (m + 1) * e)
                    )
                except LaenetError as exc:
                    self.stopped[m] = str(exc)
            if reward is None:
                reward = torch.zeros((e, columns) if columns > 1 else (e,), dtype=self.env.dtype, device=self.device)
            rewards.append(reward)
            parts.append({name: c if c.ndim == 1 else c.sum(dim=1) for name, c in components.items()})
            self.components[m].update(components)
        names = sorted(set().union(*parts))
        zeros = torch.zeros(e, dtype=self.env.dtype, device=self.device)
        summed = {name: torch.cat([part.get(name, zeros) for part in parts]) for name in names}
        return (rewards[0] if self.num_members == 1 else torch.cat(rewards)), summed

    def collect_rollout(self) -> Rollout:
        """``num_steps`` slots of every env with the stochastic policies, then GAE."""
        cfg, env, k, p, e = self.config, self.env, self.num_uavs, self.num_members, self.config.num_envs
        shape = (cfg.num_steps, p, e)
        value_shape = shape if self.reward_columns == 1 else (*shape, self.reward_columns)
        obs_buf = torch.zeros(*shape, k * env.obs_dim, device=self.device)
        actions = torch.zeros(*shape, k * env.act_dim, device=self.device)
        logprobs = torch.zeros(*shape, k, device=self.device)
        states = torch.zeros(*shape, env.state_dim, device=self.device) if self.centralised else None
        rewards, values = torch.zeros(value_shape, device=self.device), torch.zeros(value_shape, device=self.device)
        dones = torch.zeros(shape, dtype=torch.bool, device=self.device)
        sums = torch.zeros(4, p, dtype=torch.float64, device=self.device)  # episodes, latency, length, unfinished
        finished: dict[str, torch.Tensor] = {}
        hover = self._hover_mask()
        obs = self.observe(self.raw_obs, update=False)
        state = self.observe_state(self.raw_state, update=False)
        for step in range(cfg.num_steps):
            obs_buf[step] = obs.reshape(p, e, -1)
            if states is not None and state is not None:  # a fleet's centralised critic rows
                states[step] = state
            with torch.no_grad():
                action, logprob, _, value = self.agent.get_action_and_value(
                    obs, generators=self.generators, state=state
                )
            moves = action.reshape(p * e, k, env.act_dim)
            out = env.step(moves if hover is None else moves * hover)
            done = out.terminated | out.truncated
            reward, components = self.member_rewards(out.ctx)
            hover = self._hover_mask()
            for name, part in {"return": reward if reward.ndim == 1 else reward.sum(dim=1), **components}.items():
                self.episode_sums[name] = self.episode_sums.get(name, self._zeros()) + part.to(torch.float64)
            member_reward = reward.reshape(p, e, *reward.shape[1:])
            scaled = self.reward_scaler(member_reward, done.view(p, e)) if self.reward_scaler else member_reward
            scaled = scaled.to(torch.float32)
            if bool(out.truncated.any()):  # bootstrap: add gamma V(last observation) to a cut episode's reward
                with torch.no_grad():
                    final_state = self.observe_state(out.final_state, update=False) if self.centralised else None
                    final = self.observe(out.final_obs, update=False) if final_state is None else final_state
                    final_value = self.agent.get_value(final)
                truncated = out.truncated.view(p, e)
                scaled = scaled + cfg.gamma * final_value * (truncated if scaled.ndim == 2 else truncated[..., None])
            if out.episodes is not None:
                results = out.episodes
                owner = torch.div(results.env_index, e, rounding_mode="floor")
                parts = [torch.ones_like(results.latency_s), results.latency_s, results.length, results.unfinished]
                sums.index_add_(1, owner, torch.stack([part.to(torch.float64) for part in parts]))
            for name, total in self.episode_sums.items():
                ended = torch.where(done, total, 0.0).view(p, e).sum(dim=1)
                finished[name] = finished[name] + ended if name in finished else ended
                self.episode_sums[name] = torch.where(done, 0.0, total)
            actions[step] = action.reshape(p, e, -1)
            logprobs[step], values[step] = logprob.reshape(p, e, k), value
            rewards[step], dones[step] = scaled, done.view(p, e)
            self.raw_obs, self.raw_state = out.obs, (out.state if self.centralised else None)
            obs = self.observe(out.obs, update=True)
            state = self.observe_state(self.raw_state, update=True)
        with torch.no_grad():
            next_value = self.agent.get_value(obs if state is None else state)
        flat = (cfg.num_steps, p * e, *value_shape[3:])  # GAE is per env: members side by side
        advantages, returns = compute_gae(
            rewards.reshape(flat),
            values.reshape(flat),
            dones.reshape(flat[:2]),
            next_value.reshape(flat[1:]),
            cfg.gamma,
            cfg.gae_lambda,
        )
        self.global_step += cfg.batch_size
        stats = self._episode_stats(sums, finished)
        return Rollout(
            obs_buf,
            actions,
            logprobs,
            rewards,
            dones,
            values,
            advantages.reshape(value_shape),
            returns.reshape(value_shape),
            stats,
            states,
        )

    def _hover_mask(self) -> torch.Tensor | None:
        """``(P E, 1, 1)``: 0 on the envs of stopped members (their UAVs hover), 1 elsewhere; None if none stopped."""
        if not self.stopped:
            return None
        mask = torch.tensor(self.active, dtype=torch.float32, device=self.device)
        return mask.repeat_interleave(self.config.num_envs)[:, None, None]

    def _episode_stats(self, sums: torch.Tensor, finished: Mapping[str, torch.Tensor]) -> list[dict[str, float]]:
        """Each member's training-episode statistics of one rollout (one read-back for all members)."""
        counts, latency, length, unfinished = sums.tolist()
        totals = {name: value.tolist() for name, value in finished.items()}
        stats = []
        for m, count in enumerate(counts):
            row = {"episodes": count}
            if count:
                row.update(
                    {
                        "episode_latency_s": latency[m] / count,
                        "episode_length": length[m] / count,
                        "episode_unfinished": unfinished[m] / count,
                    }
                )
                row.update(
                    {
                        f"episode_{name}" if name == "return" else f"reward/{name}": total[m] / count
                        for name, total in totals.items()
                        if name == "return" or name in self.components[m]
                    }
                )
            stats.append(row)
        return stats

    def update(self, rollout: Rollout) -> list[dict[str, float]]:
        """``update_epochs`` epochs of Adam on shuffled minibatches of each member's clipped PPO loss (its gradient
        by autograd), each member's gradient clipped to ``max_grad_norm``; a member whose epoch ends above
        ``target_kl`` takes no more steps in this update."""
        cfg, p = self.config, self.num_members
        batch = RolloutBatch(rollout, self.env.obs_dim, self.env.act_dim, self.num_uavs)
        learning = self.active
        sums = torch.zeros(p, len(DIAGNOSTICS), device=self.device)  # one read-back per update, not per minibatch
        steps = torch.zeros(p, 1, device=self.device)
        identity = torch.arange(cfg.batch_size, device=self.device)
        for _ in range(cfg.update_epochs):
            orders = torch.stack(
                [
                    torch.randperm(cfg.batch_size, generator=g, device=self.device) if learning[m] else identity
                    for m, g in enumerate(self.generators)
                ]
            )
            mask = torch.tensor(learning, dtype=torch.float32, device=self.device)[:, None]
            for start in range(0, cfg.batch_size, cfg.minibatch_size):
                minibatch = batch.minibatch(orders[:, start : start + cfg.minibatch_size])
                loss, diagnostics = self.minibatch_loss(self.agent.flat, minibatch)
                (grad,) = torch.autograd.grad(loss, self.agent.flat)
                norms = torch.linalg.vector_norm(grad, dim=1, keepdim=True)  # each member's own clipping
                grad.mul_((cfg.max_grad_norm / (norms + 1e-6)).clamp(max=1.0))
                for m, parameter in enumerate(self.agent.member_parameters):
                    parameter.grad = grad[m] if learning[m] else None
                self.optimizer.step()
                sums += diagnostics * mask
                steps += mask
            if cfg.target_kl is not None:  # CleanRL's early stop, on the epoch's last minibatch, per member
                kl = diagnostics[:, DIAGNOSTICS.index("approx_kl")].tolist()
                learning = [on and value <= cfg.target_kl for on, value in zip(learning, kl, strict=True)]
                if not any(learning):
                    break
        for parameter in self.agent.member_parameters:
            parameter.grad = None
        finite = torch.isfinite(self.agent.flat.detach()).all(dim=1).tolist()
        for m, ok in enumerate(finite):
            if not ok and m not in self.stopped:
                self.stopped[m] = "the PPO update gave non-finite weights (a reward of extreme values?)"
        means = (sums / steps.clamp_min(1)).tolist()
        returns = rollout.returns.transpose(0, 1).reshape(p, -1)
        values = rollout.values.transpose(0, 1).reshape(p, -1)
        var_returns = variance(returns, 1).tolist()
        var_error = variance(returns - values, 1).tolist()
        log_std = self.agent.log_std().tolist()
        stats = []
        for m in range(p):
            row = dict(zip(DIAGNOSTICS, means[m], strict=True))
            row["explained_variance"] = float("nan") if var_returns[m] == 0 else 1.0 - var_error[m] / var_returns[m]
            row["log_std"] = log_std[m]
            stats.append(row)
        return stats

    def _minibatch_loss(self, flat: torch.Tensor, minibatch: Minibatch) -> tuple[torch.Tensor, torch.Tensor]:
        """The sum of the members' PPO losses on a minibatch as a function of the stacked parameters ``flat``
        (what autograd differentiates; compiled by ``torch.compile`` with ``config.compile``), and the
        :data:`~laenet.rl.loss.DIAGNOSTICS` ``(P, 5)``."""
        terms = ppo_loss(self.agent, minibatch, self.config, self.agent.views(flat))
        return terms.loss.sum(), terms.diagnostics()

    def evaluate(self, member: int = 0) -> float:
        """Mean latency of member ``member``'s deterministic policy on the fixed evaluation episodes."""
        return self.evaluate_members([member])[0]

    def evaluate_members(self, members: Sequence[int]) -> list[float]:
        """:meth:`evaluate` of each of ``members``, all on one env (the members' policies side by side on the
        same evaluation episodes): each the number of its :meth:`policy` on the evaluator alone."""
        episodes = self.config.eval_episodes
        policy = _MembersPolicy(self, list(members))
        seed = self.config.eval_seed if len(members) == 1 else [self.config.eval_seed] * len(members)
        result = evaluate_policy(self.scenario, policy, episodes * len(members), seed, str(self.device))
        per_member = result.latency_s.reshape(len(members), -1)  # env-major rows: member m's episodes together
        return [float(row.mean()) for row in per_member]

    # ------------------------------------------------------------------------------------ checkpoints
    def member_states(self) -> list[dict[str, Any]]:
        """Each member's state: everything its run needs to continue bitwise where this iteration ended, the
        checkpoint of that run alone (tensors copied)."""
        p, e = self.num_members, self.config.num_envs
        env = self.env.state_dict()
        optimizer = self.optimizer.state_dict()

        def rows(tensor: torch.Tensor | None, m: int) -> torch.Tensor | None:
            return None if tensor is None else tensor[m * e : (m + 1) * e].clone()

        return [
            {
                "format": CHECKPOINT_FORMAT,
                "config": self.configs[m].to_dict(),
                "iteration": self.iteration,
                "global_step": self.global_step,
                "agent": self.agent.member_state(m),
                "optimizer": member_optimizer_state(optimizer, m) if p > 1 else optimizer,
                "generator": self.generators[m].get_state(),
                "obs_rms": None if self.obs_rms is None else self.obs_rms.member_state(m),
                "state_rms": None if self.state_rms is None else self.state_rms.member_state(m),
                "reward_scaler": None if self.reward_scaler is None else self.reward_scaler.member_state(m),
                "env": env if p == 1 else group_state(env, m, p),
                "raw_obs": rows(self.raw_obs, m),
                "raw_state": rows(self.raw_state, m),
                "episode_sums": {
                    name: rows(value, m)
                    for name, value in self.episode_sums.items()
                    if name == "return" or name in self.components[m]
                },
            }
            for m in range(p)
        ]

    def load_member_states(self, states: Sequence[Mapping[str, Any]]) -> None:
        """Continue from each member's state (:meth:`member_states`, or the checkpoint of a run alone); every
        member must be at the same iteration."""
        if len(states) != self.num_members:
            raise ValueError(f"{len(states)} member states for {self.num_members} members")
        for state, config in zip(states, self.configs, strict=True):
            saved = {**SETTINGS_SINCE, **state["config"]}
            if saved != config.to_dict():
                changed = sorted(k for k, v in config.to_dict().items() if saved.get(k) != v)
                raise LaenetError(f"checkpoint was written with other PPO settings ({', '.join(changed)})")
        if len({int(s["iteration"]) for s in states}) > 1:
            raise ValueError("the members of a population continue from one iteration")
        first = states[0]
        self.iteration, self.global_step = int(first["iteration"]), int(first["global_step"])
        self.agent.load_member_states([s["agent"] for s in states])
        optimizer = [s["optimizer"] for s in states]
        self.optimizer.load_state_dict(optimizer[0] if self.num_members == 1 else stack_optimizer_states(optimizer))
        for generator, state in zip(self.generators, states, strict=True):
            generator.set_state(state["generator"].cpu())
        for name, stats in (
            ("obs_rms", self.obs_rms),
            ("state_rms", self.state_rms),
            ("reward_scaler", self.reward_scaler),
        ):
            if stats is not None:
                stats.load_member_states([s[name] for s in states])
        self.env.load_state_dict(
            first["env"] if self.num_members == 1 else stack_group_states([s["env"] for s in states])
        )
        self.raw_obs = torch.cat([s["raw_obs"] for s in states]).to(self.device)
        self.raw_state = (
            None if first["raw_state"] is None else torch.cat([s["raw_state"] for s in states]).to(self.device)
        )
        names = sorted(set().union(*(s["episode_sums"] for s in states)))
        e = self.config.num_envs
        zeros = torch.zeros(e, dtype=torch.float64)
        self.episode_sums = {
            name: torch.cat([s["episode_sums"].get(name, zeros).cpu() for s in states]).to(self.device)
            for name in names
        }
        self.components = [set(s["episode_sums"]) - {"return"} for s in states]

    def state_dict(self) -> dict[str, Any]:
        """The state of a run alone (a population of one): :meth:`member_states`' only entry."""
        if self.num_members != 1:
            raise ValueError("a population's state is one per member (member_states)")
        return self.member_states()[0]

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.load_member_states([state])


class _MembersPolicy:
    """The deterministic policies of some members of a population acting side by side: the envs of member
    ``members[i]`` are rows ``i E .. (i + 1) E - 1``; what :class:`~laenet.rl.policy_io.PPOPolicy` does with each
    member's actor and statistics."""

    resources: ResourceMode = "arpo"

    def __init__(self, trainer: PPOTrainer, members: list[int]) -> None:
        self.name = "population"
        self.trainer, self.members = trainer, members
        index = torch.tensor(members, device=trainer.device)
        self.params = {name: value.index_select(0, index) for name, value in trainer.agent.parameters(False).items()}
        rms = trainer.obs_rms
        self.rms = None
        if rms is not None:
            self.rms = RunningMeanStd((trainer.env.obs_dim,), trainer.device, len(members))
            self.rms.load_member_states([rms.member_state(m) for m in members])

    def act(self, obs: torch.Tensor, env: BatchedUAVEnv) -> torch.Tensor:
        rows = obs.reshape(len(self.members), -1, obs.shape[-1])
        x = normalize_obs(rows, self.rms, self.trainer.config.obs_clip)
        with torch.no_grad():
            mean = self.trainer.agent.action_mean(x, self.params)
        action = mean.clamp(-1.0, 1.0).reshape(*obs.shape[:-1], -1).to(obs.device)
        return separation_shield(env, action)
