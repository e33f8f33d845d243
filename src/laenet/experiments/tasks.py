"""The task functions the executor runs: evaluate a policy, train one, time ARPO.

Each is ``task(params, attachments) -> dict`` with JSON parameters and a JSON result, importable at top
level (the process pool spawns fresh interpreters, Ray pickles by reference).  Scenarios travel as their
full ``model_dump`` so that every setting is part of a run's cache key.
"""

from __future__ import annotations

import base64
import itertools
import json
import platform
import shutil
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from laenet.errors import LaenetError
from laenet.experiments.executor import Population, register_population
from laenet.model.scenario import Scenario, parse_scenario

POLICY_FILES = ("policy.pt", "config.json", "metrics.csv")
HISTORY_FIELDS = (
    "iteration",
    "global_step",
    "episodes",
    "episode_latency_s",
    "eval_latency_s",
    "episode_return",
    "wall_s",
)


def scenario_params(scenario: Scenario) -> dict[str, Any]:
    return scenario.model_dump(mode="json")


def _scenario(params: dict[str, Any]) -> Scenario:
    return parse_scenario(params, f"scenario '{params.get('name', '?')}'")


def pack_dir(path: Path, names: tuple[str, ...]) -> dict[str, str]:
    """Files of a run directory as base64 text (what travels back from a worker or a Ray node)."""
    return {name: base64.b64encode((path / name).read_bytes()).decode() for name in names if (path / name).is_file()}


def unpack_dir(files: dict[str, str], path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    for name, data in files.items():
        (path / name).write_bytes(base64.b64decode(data))
    return path


def _reward(params: dict[str, Any], workdir: Path) -> Any:
    from laenet.model.rewards import RewardRef, load_reward, with_parameters

    source = params.get("reward_source")
    if params.get("reward_parameters"):
        return with_parameters(params["reward"], **params["reward_parameters"])
    if source is None:
        return load_reward(params["reward"])
    file = workdir / "reward.py"
    file.write_text(source)
    return RewardRef(file, params["reward_function"]).load(bool(params.get("trust_model_code", False)))


def _evaluation_json(result: Any) -> dict[str, Any]:
    return {
        "policy": result.policy,
        "episodes": result.episodes,
        "seed": result.seed,
        "latency_s": result.latency_s.tolist(),
        "objective": result.objective.tolist(),
        "sum_power_w": result.sum_power_w.tolist(),
        "unfinished": result.unfinished.tolist(),
        "batch_index": result.batch_index.tolist(),
        "trajectory": result.trajectory.tolist(),
        "users": result.users.tolist(),
        "separation_violations": result.separation_violations.tolist(),
        "uav_latency_s": result.uav_latency_s.tolist(),
        "uav_users": result.uav_users.tolist(),
    }


def evaluate_task(params: dict[str, Any], attachments: dict[str, Any]) -> dict[str, Any]:
    """The common evaluator on ``params['episodes']`` episodes from ``params['seed']``.

    ``policy`` is a built-in name (``rp``, ``gh``, ``hover``), ``offline`` (planned here with
    ``offline_iterations`` Adam steps) or ``trained`` (the files in ``attachments['policy_files']``).
    """
    from laenet.env.evaluation import evaluate_policy
    from laenet.rl.methods import make_policy

    scenario = _scenario(params["scenario"])
    extra: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="laenet-eval-") as tmp:
        if params["policy"] == "trained":  # a run directory, with its path resources in path mode
            policy = make_policy(str(unpack_dir(attachments["policy_files"], Path(tmp) / "run")), scenario)
        elif params["policy"] == "offline":
            from laenet.offline import OfflinePolicy, OptimiserSettings

            policy = OfflinePolicy.plan(scenario, OptimiserSettings(iterations=params["offline_iterations"]))
            extra = {"planned_latency_s": policy.planned_latency_s, "planning_s": policy.runtime_s}
        else:
            policy = make_policy(params["policy"], scenario)
        result = evaluate_policy(scenario, policy, episodes=params["episodes"], seed=params["seed"])
    return {**_evaluation_json(result), **extra}


def bound_task(params: dict[str, Any], attachments: dict[str, Any]) -> dict[str, Any]:
    """The per-episode latency lower bound of :mod:`laenet.offline` on the evaluation episodes."""
    from laenet.offline import latency_bound, objective_bound

    scenario = _scenario(params["scenario"])
    return {
        "bound_s": np.asarray(latency_bound(scenario, params["episodes"], params["seed"])).tolist(),
        "objective_bound": np.asarray(objective_bound(scenario, params["episodes"], params["seed"])).tolist(),
    }


def train_task(params: dict[str, Any], attachments: dict[str, Any]) -> dict[str, Any]:
    """Train PPO with a reward; return the metrics history, the policy files and the evaluation of the final
    policy (``params['evaluate']``: episodes and seed) on the training scenario.

    With ``attachments['run_dir']`` (local executors) the run checkpoints there and an interrupted training
    continues from its last checkpoint; the folder is removed once the result is packed.  A training is a
    population of one (:func:`train_population_task`), and its result is the same in a population.
    """
    (result,) = train_population_task([params], [attachments])
    if isinstance(result, Exception):
        raise result
    return result


REWARD_PARAMS = ("reward", "reward_source", "reward_function", "reward_parameters", "trust_model_code")


def train_population_key(params: dict[str, Any]) -> str:
    """Trainings that differ only in their seed and reward (and label) train as one population."""
    shared = {k: v for k, v in params.items() if k not in (*REWARD_PARAMS, "label")}
    shared["ppo"] = {k: v for k, v in params["ppo"].items() if k != "seed"}
    return json.dumps(shared, sort_keys=True)


def train_population_task(
    params: list[dict[str, Any]], attachments: list[dict[str, Any]]
) -> list[dict[str, Any] | Exception]:
    """:func:`train_task` of several trainings with one :func:`train_population_key`, trained at once
    (:func:`laenet.rl.trainer.train_population`, docs/llara.md#a-population-trained-at-once): each gets the
    result of its training alone, or the exception that ended it (a reward that fails stops only its own)."""
    from laenet.rl.config import PPOConfig
    from laenet.rl.reward_check import validate_reward
    from laenet.rl.rollout import Member
    from laenet.rl.rundir import CHECKPOINT_FILE
    from laenet.rl.trainer import MemberStopped, train_population

    scenario = _scenario(params[0]["scenario"])
    out: list[dict[str, Any] | Exception | None] = [None] * len(params)
    with tempfile.TemporaryDirectory(prefix="laenet-train-") as tmp:
        members, runs = [], []
        for i, (run, attached) in enumerate(zip(params, attachments, strict=True)):
            workdir = Path(tmp) / str(i)
            workdir.mkdir()
            try:
                reward = _reward(run, workdir)
                validate_reward(scenario, reward, run["label"])
            except Exception as exc:  # a reward that cannot load or fails its check: this run fails
                out[i] = exc
                continue
            run_dir = Path(attached.get("run_dir", workdir / "run"))
            resume = (run_dir / CHECKPOINT_FILE).is_file()
            if run_dir.exists() and not resume:
                shutil.rmtree(run_dir)  # an attempt that died before its first checkpoint
            members.append(Member(reward, int(run["ppo"]["seed"]), run["label"]))
            runs.append((i, run_dir, resume))
        if members:
            results = train_population(
                scenario,
                members,
                PPOConfig.from_dict(params[runs[0][0]]["ppo"]),
                out_dirs=[run_dir for _, run_dir, _ in runs],
                progress=False,
                resume=[resume for _, _, resume in runs],
                run_info=[{"reward": params[i].get("reward", "reward.py")} for i, _, _ in runs],
            )
            for (i, run_dir, resume), result in zip(runs, results, strict=True):
                if isinstance(result, MemberStopped):
                    out[i] = LaenetError(result.reason)
                    continue
                files = pack_dir(run_dir, POLICY_FILES)
                shutil.rmtree(run_dir)
                out[i] = _trained(params[i], scenario, result, files, resume)
    assert all(result is not None for result in out)
    return [result for result in out if result is not None]


def _trained(
    params: dict[str, Any], scenario: Scenario, result: Any, files: dict[str, str], resume: bool
) -> dict[str, Any]:
    """A training's result: its policy files and history, and the evaluation of the final policy."""
    from laenet.env.evaluation import evaluate_policy

    if scenario.objective.resources == "path":
        from laenet.offline import learned_path_resources

        learned_path_resources(result.policy, scenario)
    evaluation = evaluate_policy(
        scenario, result.policy, episodes=params["evaluate"]["episodes"], seed=params["evaluate"]["seed"]
    )
    return {
        "policy": result.policy.name,
        "wall_s": result.wall_s,
        "resumed": resume,
        "files": files,
        "history": [{k: row[k] for k in HISTORY_FIELDS if k in row} for row in result.history],
        "evaluation": _evaluation_json(evaluation),
    }


def untrained_task(params: dict[str, Any], attachments: dict[str, Any]) -> dict[str, Any]:
    """The untrained actor of ``params['ppo']`` (the set network's remaining-weighted start: the start of a
    training, docs/fleets.md#set-network) on the evaluator's episodes (``params['episodes']`` from
    ``params['seed']``)."""
    from laenet.env.evaluation import evaluate_policy
    from laenet.model.rewards import load_reward
    from laenet.rl.config import PPOConfig
    from laenet.rl.ppo import PPOTrainer

    scenario = _scenario(params["scenario"])
    config = PPOConfig.from_dict({**params["ppo"], "num_envs": 1, "num_steps": 1, "num_minibatches": 1})
    policy = PPOTrainer(scenario, load_reward(params["reward"]), config).policy()
    return _evaluation_json(evaluate_policy(scenario, policy, episodes=params["episodes"], seed=params["seed"]))


def teacher_task(params: dict[str, Any], attachments: dict[str, Any]) -> dict[str, Any]:
    """The set network taught by the offline plan, then fine-tuned with PPO (:func:`laenet.rl.teacher.
    train_with_teacher`) on ``params['scenarios']`` (PPO on the first); the kept policy's files, what the
    teacher recorded, and its evaluation (``params['evaluate']``) on the first scenario.

    With ``attachments['run_dir']`` an interrupted run continues from its last finished stage; with
    ``attachments['plan_cache']`` the sampled episodes' plans are shared with other runs (the same plans).
    """
    from laenet.env.evaluation import evaluate_policy
    from laenet.rl.config import PPOConfig
    from laenet.rl.teacher import STATE_FILE, TEACHER_DIR, TeacherConfig, train_with_teacher

    scenarios = [_scenario(s) for s in params["scenarios"]]
    cache = attachments.get("plan_cache")
    with tempfile.TemporaryDirectory(prefix="laenet-teacher-") as tmp:
        run_dir = Path(attachments.get("run_dir", Path(tmp) / "run"))
        resume = (run_dir / TEACHER_DIR / STATE_FILE).is_file()
        result = train_with_teacher(
            scenarios,
            _reward(params, Path(tmp)),
            PPOConfig.from_dict(params["ppo"]),
            TeacherConfig.from_dict(params["teacher"]),
            out_dir=run_dir,
            progress=False,
            resume=resume,
            overwrite=not resume,
            run_info={"reward": params.get("reward", "reward.py")},
            label=params["label"],
            plan_cache=None if cache is None else Path(cache),
        )
        files = pack_dir(run_dir, POLICY_FILES)
        shutil.rmtree(run_dir)
    evaluation = evaluate_policy(
        scenarios[0], result.policy, episodes=params["evaluate"]["episodes"], seed=params["evaluate"]["seed"]
    )
    return {
        "policy": result.policy.name,
        "kept": result.kept,
        "validation_s": result.validation_s,
        "teacher": result.summary,
        "history": result.history,
        "files": files,
        "evaluation": _evaluation_json(evaluation),
    }


register_population(train_task, Population(train_population_key, train_population_task))


def _median_time(call: Any, repeats: int) -> tuple[float, list[float]]:
    times = []
    for _ in range(repeats):
        began = time.perf_counter()
        call()
        times.append(time.perf_counter() - began)
    return statistics.median(times), times


def timing_task(params: dict[str, Any], attachments: dict[str, Any]) -> dict[str, Any]:
    """Solve time of ARPO for ``users`` users: one instance at a time (:func:`laenet.optim.arpo.arpo`) and a
    batch of instances at once (:func:`laenet.optim.arpo.allocate_power` after the resolution step)."""
    from laenet.optim.arpo import ResourceProblem, allocate_power, arpo, select_resolutions

    n, zeta = params["users"], params["zeta"]
    base = _scenario(params["scenario"]).with_updates(num_users=n)
    problems = [
        ResourceProblem.from_scenario(base, users=base.episode_users(params["seed"] + i))
        for i in range(params["instances"])
    ]
    cycle = itertools.cycle(problems)

    def one() -> None:
        arpo(next(cycle), zeta)

    for _ in range(2):  # warm caches and lazy imports
        one()
    single_s, single_all = _median_time(one, params["repeats"])
    res = [select_resolutions(p) for p in problems]
    stack = {
        "payload": np.stack([p.payload(r) for p, r in zip(problems, res)]),
        "bandwidth": np.stack([p.bandwidth_hz for p in problems]),
        "gain": np.stack([p.gain for p in problems]),
        "gamma": np.stack([p.gamma(r) for p, r in zip(problems, res)]),
        "max_power": np.stack([p.max_power_w for p in problems]),
    }
    reps = max(1, params["batch"] // len(problems))
    batch = {k: np.tile(v, (reps, 1)) for k, v in stack.items()}
    sigma2 = problems[0].sigma2

    def batched() -> None:
        allocate_power(
            batch["payload"], batch["bandwidth"], batch["gain"], sigma2, batch["gamma"], batch["max_power"], zeta
        )

    batched()
    batch_s, _ = _median_time(batched, max(3, params["repeats"] // 4))
    instances = batch["payload"].shape[0]
    return {
        "users": n,
        "arpo_s": single_s,
        "arpo_s_min": min(single_all),
        "batch_instances": instances,
        "batch_s": batch_s,
        "batch_per_instance_s": batch_s / instances,
        "machine": f"{platform.node()} / {platform.processor() or platform.machine()}",
    }
