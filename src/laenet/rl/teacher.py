"""Learning from the offline planner (docs/fleets.md#a-teacher-for-the-set-network).

The set actor (:class:`laenet.rl.set_agent.SetActor`) is taught by the offline plan of :mod:`laenet.offline`:

1. **Cloning**: the plans of ``episodes`` sampled training episodes (:func:`laenet.offline.replan.plan_episode`)
   are flown in the environment, and the actor's mean is fitted to the plan's action at every state of the
   flight (behaviour cloning, the squared error of the action of each UAV with two or more users left, whose
   move the actor chooses);
2. **DAgger** (Ross et al., 2011): in each of ``dagger_rounds`` rounds the current actor flies
   ``dagger_episodes`` new training episodes, every state it visits is labelled with the teacher's action
   there, the plan made again from that state (:func:`laenet.offline.replan.replan_moves`: each UAV's own users
   with the data they have left, from where it is), and the actor is fitted again on all the data so far;
3. **PPO fine-tuning** from the cloned actor (:func:`laenet.rl.trainer.train` with ``initial_actor``).

Each stage's policy is kept only where its validation latency (``validation_episodes`` episodes from
:data:`laenet.model.seeds.VALIDATION_SEED`, disjoint from training and from every evaluation) is below the one
of the policy it started from; the untrained actor, the cloned one (the best round) or the fine-tuned one is the
result, and which one is recorded.  The run folder holds ``config.json``, ``metrics.csv`` (one row per stage),
``policy.pt`` (the kept policy), ``teacher/`` (the state after each round, with the plans, and
``teacher/cloned/policy.pt``) and ``ppo/`` (the fine-tuning's own run folder); an interrupted run resumes after
its last finished round, bit for bit.
"""

from __future__ import annotations

import copy
import hashlib
import json
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from laenet.env.core import BatchedUAVEnv
from laenet.env.evaluation import evaluate_policy
from laenet.errors import LaenetError
from laenet.files import atomic_write_bytes
from laenet.model import seeds
from laenet.model.rewards import RewardFn
from laenet.model.scenario import Scenario
from laenet.offline.plan import OptimiserSettings
from laenet.offline.replan import PlanCost, plan_episode, replan_moves
from laenet.rl.config import ROUND_EPISODES, PPOConfig, TeacherConfig
from laenet.rl.policy_io import POLICY_FILE, PPOPolicy
from laenet.rl.reward_check import policy_name, validate_reward
from laenet.rl.rundir import CHECKPOINT_FILE, CONFIG_FILE, METRICS_FILE, atomic_torch_save, metrics_csv
from laenet.rl.set_agent import SetActor, SetAgent, SetLayout
from laenet.rl.trainer import TrainResult, train

KEPT = ("untrained", "cloned", "fine-tuned")
TEACHER_DIR, PPO_DIR = "teacher", "ppo"
STATE_FILE = "state.pt"
STATE_FORMAT = "laenet-teacher-state/1"
# the teacher's episodes: the upper part of the run's training episodes (laenet.model.seeds), which its PPO
# rollouts (at most 2**28 slots, so as many episodes plus one per env) never reach; round r from r * 2**20 on
TEACHER_EPISODE_OFFSET = 2**28 + ROUND_EPISODES


def round_seed(training_seed: int, round_index: int) -> int:
    """First episode of round ``round_index`` (0: the planned episodes) of the run with ``training_seed``."""
    return seeds.training_episode_seed(training_seed) + TEACHER_EPISODE_OFFSET + round_index * ROUND_EPISODES


# ------------------------------------------------------------------------------------------------ data
@dataclass
class Demonstrations:
    """States and the teacher's actions at them: actor rows ``obs`` ``(M, K, obs_dim)``, actions ``(M, K, 3)``,
    and the UAVs whose action is cloned ``active`` ``(M, K)`` (:func:`free_uavs`)."""

    obs: torch.Tensor
    action: torch.Tensor
    active: torch.Tensor

    @classmethod
    def empty(cls, env: BatchedUAVEnv) -> Demonstrations:
        k = env.num_uavs
        return cls(torch.zeros(0, k, env.obs_dim), torch.zeros(0, k, 3), torch.zeros(0, k, dtype=torch.bool))

    def __len__(self) -> int:
        return int(self.obs.shape[0])

    def extended(self, other: Demonstrations) -> Demonstrations:
        return Demonstrations(
            torch.cat([self.obs, other.obs]),
            torch.cat([self.action, other.action]),
            torch.cat([self.active, other.active]),
        )


FREE_USERS = 2  # the set actor chooses a UAV's move while it has this many users with data left (SetActor)


def free_uavs(env: BatchedUAVEnv, rows: torch.Tensor) -> torch.Tensor:
    """``(R, K)``: the UAVs of the episodes ``rows`` whose move is the actor's to choose, those with two or more
    users with data left (with one, the set actor flies straight toward it whatever its weights; with none it
    hovers), the UAVs whose teacher's action is cloned."""
    uavs = torch.arange(env.num_uavs, device=env.device)
    own = env.serving[rows][..., None] == uavs  # (R, N, K)
    return ((own & (env.backlog[rows] > 0)[..., None]).sum(dim=1) >= FREE_USERS).cpu()


Labeller = Callable[[BatchedUAVEnv, torch.Tensor], tuple[torch.Tensor, torch.Tensor, PlanCost]]
Actor = Callable[[torch.Tensor, BatchedUAVEnv], torch.Tensor]


def fly_and_label(env: BatchedUAVEnv, act: Actor, label: Labeller) -> tuple[Demonstrations, PlanCost]:
    """Fly the env's E first episodes with ``act`` and label every state they visit with ``label`` (the
    teacher's actions ``(R, K, 3)`` and the UAVs with users left ``(R, K)`` of the rows still flying), until
    each has ended."""
    obs = env.reset()
    live = torch.ones(env.num_envs, dtype=torch.bool)
    parts, cost = [], PlanCost()
    while bool(live.any()):
        rows = live.nonzero()[:, 0]
        labels, active, spent = label(env, rows.to(env.device))
        cost.add(spent)
        rows_obs = obs.reshape(env.num_envs, env.num_uavs, env.obs_dim)[rows.to(env.device)].cpu()
        parts.append(Demonstrations(rows_obs.float(), labels.float(), active))
        out = env.step(act(obs, env))
        obs = out.obs
        live &= ~(out.terminated | out.truncated).cpu()
    data = Demonstrations.empty(env)
    for part in parts:
        data = data.extended(part)
    return data, cost


def cached_plan(
    scenario: Scenario, seed: int, settings: OptimiserSettings, cache_dir: Path | None
) -> tuple[torch.Tensor, float]:
    """The plan's actions ``(T, K, 3)`` of episode ``seed`` and the seconds it took, from ``cache_dir`` when a run
    made it already (a file per scenario, settings and seed), else made and stored there."""
    key = hashlib.sha256(f"{scenario.model_dump_json()}|{settings!r}|{seed}".encode()).hexdigest()[:24]
    path = None if cache_dir is None else cache_dir / f"{key}.pt"
    if path is not None and path.is_file():
        saved = torch.load(path, map_location="cpu", weights_only=True)
        return saved["actions"], float(saved["seconds"])
    plan, seconds = plan_episode(scenario, seed, settings)
    actions = plan.actions.reshape(scenario.horizon_slots, -1, 3).float()
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_torch_save({"actions": actions, "seconds": seconds}, path)
    return actions, seconds


def plan_demonstrations(
    scenario: Scenario,
    first_seed: int,
    episodes: int,
    settings: OptimiserSettings,
    plans: dict[int, torch.Tensor],
    cache_dir: Path | None = None,
) -> tuple[Demonstrations, PlanCost]:
    """Round 0: the offline plans of episodes ``first_seed, …`` (made once, kept in ``plans``: seed -> actions
    ``(T, K, 3)``, and in ``cache_dir``) flown in the env, each state labelled with its plan's action; the cost
    counts the planning seconds of every plan, made here or by the run that cached it."""
    cost = PlanCost()
    for seed in range(first_seed, first_seed + episodes):
        if seed not in plans:
            plans[seed], seconds = cached_plan(scenario, seed, settings, cache_dir)
            cost.plans, cost.seconds = cost.plans + 1, cost.seconds + seconds
    actions = torch.stack([plans[s] for s in range(first_seed, first_seed + episodes)])  # (E, T, K, 3)
    env = BatchedUAVEnv(scenario, episodes, seed=first_seed)
    index = torch.arange(episodes)

    def planned(env: BatchedUAVEnv) -> torch.Tensor:
        return actions[index, env.t.cpu().clamp(max=scenario.horizon_slots - 1)].to(env.device, env.dtype)

    def label(env: BatchedUAVEnv, rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, PlanCost]:
        return planned(env)[rows].cpu(), free_uavs(env, rows), PlanCost()

    data, _ = fly_and_label(env, lambda obs, env: planned(env), label)
    return data, cost


def dagger_demonstrations(
    scenario: Scenario, learner: Actor, first_seed: int, episodes: int, settings: OptimiserSettings
) -> tuple[Demonstrations, PlanCost]:
    """A DAgger round: ``learner`` flies episodes ``first_seed, …``; every state it visits is labelled with the
    teacher's action there, the plan made again from that state."""
    env = BatchedUAVEnv(scenario, episodes, seed=first_seed)

    def label(env: BatchedUAVEnv, rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, PlanCost]:
        return replan_moves(env, rows, settings, min_users=FREE_USERS)

    return fly_and_label(env, learner, label)


# ------------------------------------------------------------------------------------------------ cloning
def clone(
    actor: SetActor,
    groups: Sequence[tuple[SetLayout, Demonstrations]],
    config: TeacherConfig,
    generator: torch.Generator,
) -> float:
    """Behaviour cloning: ``clone_steps`` steps of Adam on minibatches of states drawn over shuffled passes of
    every group's data (a group per scenario, drawn in proportion to its size), each the mean squared error of
    the actor's mean action against the teacher's over the UAVs with users left; returns the mean loss of the
    last tenth of the steps."""
    if not any(len(data) for _, data in groups):
        return float("nan")
    optimiser = torch.optim.Adam(actor.parameters(), lr=config.learning_rate)
    batches: list[tuple[int, torch.Tensor]] = []
    losses = []
    for _ in range(config.clone_steps):
        if not batches:  # a new pass over every group's states, its minibatches in random order
            passes = [
                (g, order[i : i + config.minibatch])
                for g, (_, data) in enumerate(groups)
                for order in [torch.randperm(len(data), generator=generator)]
                for i in range(0, len(data), config.minibatch)
            ]
            batches = [passes[j] for j in torch.randperm(len(passes), generator=generator).tolist()]
        g, index = batches.pop()
        layout, data = groups[g]
        obs, active, target = data.obs[index], data.active[index], data.action[index]
        mean = actor(obs.reshape(-1, obs.shape[-1]), layout).view_as(target)
        loss = (((mean - target) ** 2).sum(dim=-1) * active).sum() / active.sum().clamp_min(1)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
    return float(np.mean(losses[-max(1, len(losses) // 10) :]))


def as_policy(name: str, actor: SetActor, env: BatchedUAVEnv) -> PPOPolicy:
    """The set actor as a deterministic, shielded policy (a copy)."""
    return PPOPolicy(name, copy.deepcopy(actor), None, PPOConfig.obs_clip, env.obs_dim, "set")


def validation_latency(scenarios: Sequence[Scenario], policy: PPOPolicy, episodes: int) -> np.ndarray:
    """The policy's latency on the validation episodes of every scenario, concatenated."""
    return np.concatenate([evaluate_policy(s, policy, episodes, seeds.VALIDATION_SEED).latency_s for s in scenarios])


# ------------------------------------------------------------------------------------------------ the run
@dataclass
class TeacherResult:
    policy: PPOPolicy  # the kept one
    kept: str  # one of KEPT
    validation_s: dict[str, float]  # mean validation latency of each stage's policy
    history: list[dict[str, Any]]
    fine_tuning: TrainResult | None
    run_dir: Path | None
    summary: dict[str, Any]  # what config.json records as teacher_result: the kept stage, validations, plan costs


def _paired(candidate: np.ndarray, start: np.ndarray) -> dict[str, float]:
    diff = candidate - start
    half = 1.96 * float(diff.std(ddof=1)) / float(np.sqrt(len(diff))) if len(diff) > 1 else float("nan")
    return {"minus_start_s": float(diff.mean()), "minus_start_ci95_s": half}


def train_with_teacher(
    scenarios: Sequence[Scenario],
    reward_fn: RewardFn,
    config: PPOConfig,
    teacher: TeacherConfig,
    out_dir: str | Path | None = None,
    progress: bool = True,
    resume: bool = False,
    overwrite: bool = False,
    run_info: dict[str, Any] | None = None,
    label: str = "",
    plan_cache: Path | None = None,
) -> TeacherResult:
    """Teach the set actor with the offline plan, then fine-tune it with PPO on ``scenarios[0]`` (the module's
    docstring); the teacher's episodes and the validation are drawn from every scenario of ``scenarios`` (one
    policy for several fleets).  With ``out_dir`` every stage is saved there and ``resume`` continues it;
    ``plan_cache``: a folder of the sampled episodes' plans shared by runs (:func:`cached_plan`)."""
    if config.policy_net != "set":
        raise LaenetError("a teacher trains the set network: give --policy-net set")
    scenario = scenarios[0]
    name = policy_name(reward_fn, label)
    validate_reward(scenario, reward_fn, name)
    run_dir = Path(out_dir) if out_dir is not None else None
    state = _open(run_dir, resume, overwrite, config, teacher)
    lines = _Lines(progress)
    envs = [BatchedUAVEnv(s, 1) for s in scenarios]
    layouts = [SetLayout.of(env) for env in envs]
    columns = validate_reward(scenario, reward_fn, name) if envs[0].num_uavs > 1 else 1
    agent = SetAgent(
        layouts[0], envs[0].act_dim, config.hidden, config.init_log_std, config.seed, columns > 1, config.set_residual
    )
    actor: SetActor = agent.actor_mean  # type: ignore[assignment]  # a SetAgent's actor is a SetActor
    untrained = copy.deepcopy(actor.state_dict())
    settings = OptimiserSettings(iterations=teacher.plan_iterations)
    replan = OptimiserSettings(iterations=teacher.replan_iterations)
    generator = torch.Generator().manual_seed(config.seed)
    began = time.perf_counter()
    if state is None:
        start = validation_latency(scenarios, as_policy(name, actor, envs[0]), teacher.validation_episodes)
        state = {
            "format": STATE_FORMAT,
            "ppo": config.to_dict(),
            "teacher": teacher.to_dict(),
            "rounds_done": 0,
            "actors": [],
            "validation": {"untrained": start.tolist()},
            "data": [asdict(Demonstrations.empty(env)) for env in envs],
            "plans": [{} for _ in scenarios],
            "history": [{"stage": "untrained", "validation_latency_s": float(start.mean()), "wall_s": 0.0}],
            "generator": generator.get_state(),
            "wall_s": 0.0,
            "cost": {"episodes_planned": 0, "plan_s": 0.0, "replans": 0, "replan_s": 0.0},
        }
        if run_dir is not None:
            (run_dir / TEACHER_DIR).mkdir(parents=True, exist_ok=True)
            _write_config(run_dir, scenario, name, config, teacher, run_info, None)
        lines.write(f"untrained set actor: validation latency {start.mean():.3f} s")
    else:
        actor.load_state_dict(state["actors"][-1] if state["actors"] else untrained)
        generator.set_state(state["generator"])
    wall_before = float(state["wall_s"])
    data = [Demonstrations(**d) for d in state["data"]]
    for r in range(int(state["rounds_done"]), teacher.dagger_rounds + 1):
        cost = PlanCost()
        for g, (s, env) in enumerate(zip(scenarios, envs)):
            first = round_seed(config.seed, r)
            if r == 0:
                new, spent = plan_demonstrations(s, first, teacher.episodes, settings, state["plans"][g], plan_cache)
            else:
                learner = as_policy(name, actor, env)
                new, spent = dagger_demonstrations(s, learner.act, first, teacher.dagger_episodes, replan)
            data[g] = data[g].extended(new)
            cost.add(spent)
        kind = ("episodes_planned", "plan_s") if r == 0 else ("replans", "replan_s")
        state["cost"][kind[0]] += cost.plans
        state["cost"][kind[1]] += cost.seconds
        loss = clone(actor, list(zip(layouts, data)), teacher, generator)
        latency = validation_latency(scenarios, as_policy(name, actor, envs[0]), teacher.validation_episodes)
        row = {
            "stage": f"round {r}",
            "round": r,
            "states": sum(len(d) for d in data),
            "plans": cost.plans,
            "plan_s": cost.seconds,
            "plan_s_per_plan": cost.per_plan_s,
            "clone_loss": loss,
            "validation_latency_s": float(latency.mean()),
            "wall_s": wall_before + time.perf_counter() - began,
        }
        state["history"].append(row)
        state["validation"][f"round {r}"] = latency.tolist()
        state["actors"].append(copy.deepcopy(actor.state_dict()))
        state["data"] = [asdict(d) for d in data]
        state["rounds_done"], state["generator"], state["wall_s"] = r + 1, generator.get_state(), row["wall_s"]
        if run_dir is not None:
            atomic_torch_save(state, run_dir / TEACHER_DIR / STATE_FILE)
            atomic_write_bytes(run_dir / METRICS_FILE, metrics_csv(state["history"]))
        lines.write(
            f"{row['stage']}: {row['states']} states, {cost.plans} plans ({cost.per_plan_s:.2f} s each), "
            f"cloning loss {loss:.4f}, validation latency {row['validation_latency_s']:.3f} s"
        )
    validation = {key: np.asarray(v) for key, v in state["validation"].items()}
    rounds = [f"round {r}" for r in range(teacher.dagger_rounds + 1)]
    best = min(range(len(rounds)), key=lambda r: float(validation[rounds[r]].mean()))
    cloned_better = float(validation[rounds[best]].mean()) < float(validation["untrained"].mean())
    actor.load_state_dict(state["actors"][best] if cloned_better else untrained)
    start_name = "cloned" if cloned_better else "untrained"
    start_latency = validation[rounds[best]] if cloned_better else validation["untrained"]
    kept_policy = as_policy(name, actor, envs[0])
    if run_dir is not None:
        (run_dir / TEACHER_DIR / "cloned").mkdir(parents=True, exist_ok=True)
        cloned = copy.deepcopy(actor)
        cloned.load_state_dict(state["actors"][best])
        atomic_torch_save(as_policy(name, cloned, envs[0]).state_dict(), run_dir / TEACHER_DIR / "cloned" / POLICY_FILE)
    kept, kept_latency, fine_tuning = start_name, start_latency, None
    history = list(state["history"])
    history.append(
        {
            "stage": "cloned",
            "round": best,
            "validation_latency_s": float(validation[rounds[best]].mean()),
            **_paired(validation[rounds[best]], validation["untrained"]),
        }
    )
    if teacher.fine_tune:
        ppo_dir = None if run_dir is None else run_dir / PPO_DIR
        lines.write(f"fine-tuning the {start_name} actor with PPO ({config.total_steps} steps)")
        fine_tuning = train(
            scenario,
            reward_fn,
            config,
            out_dir=ppo_dir,
            progress=progress,
            resume=ppo_dir is not None and (ppo_dir / CHECKPOINT_FILE).is_file(),
            run_info=run_info,
            label=label,
            initial_actor=actor.state_dict(),
        )
        tuned = validation_latency(scenarios, fine_tuning.policy, teacher.validation_episodes)
        validation["fine-tuned"] = tuned
        history.append(
            {"stage": "fine-tuned", "validation_latency_s": float(tuned.mean()), **_paired(tuned, start_latency)}
        )
        if float(tuned.mean()) < float(start_latency.mean()):
            kept, kept_latency, kept_policy = "fine-tuned", tuned, fine_tuning.policy
    history.append(
        {
            "stage": "kept",
            "kept": kept,
            "validation_latency_s": float(kept_latency.mean()),
            **_paired(kept_latency, validation["untrained"]),
        }
    )
    summary = {
        "kept": kept,
        "cloned_round": best,
        "validation_episodes": teacher.validation_episodes,
        "validation_seed": seeds.VALIDATION_SEED,
        "validation_latency_s": {k: float(v.mean()) for k, v in validation.items()},
        "plans": state["cost"],
    }
    if run_dir is not None:
        atomic_torch_save(kept_policy.state_dict(), run_dir / POLICY_FILE)
        atomic_write_bytes(run_dir / METRICS_FILE, metrics_csv(history))
        _write_config(run_dir, scenario, name, config, teacher, run_info, summary)
    lines.write(f"kept the {kept} policy: validation latency {kept_latency.mean():.3f} s")
    return TeacherResult(kept_policy, kept, summary["validation_latency_s"], history, fine_tuning, run_dir, summary)


def _write_config(
    run_dir: Path,
    scenario: Scenario,
    name: str,
    config: PPOConfig,
    teacher: TeacherConfig,
    run_info: dict[str, Any] | None,
    summary: dict[str, Any] | None,
) -> None:
    info = {
        "scenario": scenario.model_dump(mode="json"),
        "policy_name": name,
        **(run_info or {}),
        "ppo": config.to_dict(),
        "teacher": teacher.to_dict(),
        **({"teacher_result": summary} if summary is not None else {}),
    }
    atomic_write_bytes(run_dir / CONFIG_FILE, (json.dumps(info, indent=2) + "\n").encode())


def _open(
    run_dir: Path | None, resume: bool, overwrite: bool, config: PPOConfig, teacher: TeacherConfig
) -> dict[str, Any] | None:
    """The saved state to continue (``resume``), or None after checking that ``run_dir`` may take a new run
    (``overwrite``: a teacher run there is replaced)."""
    if run_dir is None:
        return None
    path = run_dir / TEACHER_DIR / STATE_FILE
    if resume:
        if not path.is_file():
            raise LaenetError(f"{run_dir}: no teacher state to resume ({TEACHER_DIR}/{STATE_FILE} missing)")
        try:
            state: dict[str, Any] = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # a truncated or foreign file
            raise LaenetError(f"{path}: cannot read the teacher state ({type(exc).__name__}: {exc})") from None
        if state.get("format") != STATE_FORMAT:
            raise LaenetError(f"{path}: not a laenet teacher state of this version")
        if state["ppo"] != config.to_dict() or state["teacher"] != teacher.to_dict():
            raise LaenetError(f"{run_dir}: --resume continues with the saved settings, and these differ from them")
        return state
    if run_dir.exists() and any(run_dir.iterdir()):
        if not (overwrite and (run_dir / TEACHER_DIR).is_dir()):
            raise LaenetError(
                f"{run_dir} already exists and is not empty (use --resume to continue it, --overwrite "
                "to replace a teacher run in it, or choose another --out)"
            )
        shutil.rmtree(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    return None


class _Lines:
    def __init__(self, progress: bool) -> None:
        self.progress = progress

    def write(self, text: str) -> None:
        if self.progress:
            sys.stderr.write(f"[teacher] {text}\n")
            sys.stderr.flush()
