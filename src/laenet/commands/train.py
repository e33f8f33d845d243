"""``laenet train``: GAE-PPO on a scenario with a built-in or user reward (ARPO-PPO, ARPO-LLaRA)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from laenet.commands.common import (
    add_population_argument,
    add_resources_argument,
    add_scenario_argument,
    check_memory,
    config_default,
    count_int,
    emit_json,
    envs_int,
    positive_int,
    steps_int,
    threads_int,
    training_seed,
    with_resources,
)
from laenet.errors import Interrupted, LaenetError
from laenet.rl.config import NET_DEFAULTS, POLICY_NETS, TEACHERS, PPOConfig, TeacherConfig

TEACHER_DEFAULTS = TeacherConfig()
TEACHER_OPTIONS = {
    "teacher_episodes": "episodes",
    "dagger_rounds": "dagger_rounds",
    "dagger_episodes": "dagger_episodes",
}

ISOLATED_TIMEOUT_S = 7 * 24 * 3600.0  # an isolated training has no time limit of its own in practice
MAX_SEEDS = 1024  # runs of one --seeds


def seed_list(text: str) -> list[int]:
    """``--seeds``: ``0-7`` or ``0,3,5`` (or both, ``0-3,9``): distinct training seeds."""
    out: list[int] = []
    for part in text.split(","):
        low, sep, high = part.strip().partition("-")
        if sep and low:  # a range; "-3" alone is one negative seed
            first, last = training_seed(low), training_seed(high)
            if last < first or last - first >= MAX_SEEDS:
                raise argparse.ArgumentTypeError(
                    f"expected a range FIRST-LAST of at most {MAX_SEEDS} seeds, got '{part}'"
                )
            out.extend(range(first, last + 1))
        else:
            out.append(training_seed(part.strip()))
    if len(set(out)) != len(out) or len(out) > MAX_SEEDS:
        raise argparse.ArgumentTypeError(f"expected at most {MAX_SEEDS} distinct seeds, got '{text}'")
    return out


def seed_folder(seed: int) -> str:
    """The run folder of one seed of ``--seeds`` under ``--out``."""
    return f"seed-{seed}"


TRAINING_OPTIONS = {
    "steps": "total_steps",
    "envs": "num_envs",
    "seed": "seed",
    "device": "device",
    "eval_every": "eval_every",
    "policy_net": "policy_net",
    "compile": "compile",
}


def _default(option: str) -> Any:
    """The PPO default behind ``--option`` (:data:`TRAINING_OPTIONS`)."""
    return config_default(PPOConfig, TRAINING_OPTIONS[option])


def register(sub: argparse._SubParsersAction) -> None:
    set_defaults = ", ".join(f"{name} {value:g}" for name, value in NET_DEFAULTS["set"].items())
    p = sub.add_parser(
        "train",
        help="train a PPO trajectory policy with a reward (ARPO-PPO / ARPO-LLaRA)",
        description="GAE-PPO for the UAV trajectory with ARPO's (r, P). The run directory gets "
        "config.json, metrics.csv, checkpoint.pt and policy.pt "
        "(use it as 'laenet evaluate SCENARIO --policy RUN_DIR').",
    )
    add_scenario_argument(p)
    p.add_argument(
        "--reward",
        default=None,
        help="bottleneck (ARPO-PPO), risk_aware (eq. 44, ARPO-LLaRA), uav_bottleneck (a fleet's bottleneck reward "
        "per UAV) or FILE.py:FUNC (required, except with "
        "--resume); a file of your own runs in this process, unless --isolated; a file a language model wrote "
        "(design-reward's code answers say so in their first line) always trains isolated, unless "
        "--trust-model-code",
    )
    p.add_argument(
        "--isolated",
        action="store_true",
        help="train in a bubblewrap-isolated child, as design-reward does, and score the policy in a fresh "
        "process that never imports the reward; final_eval_latency_s is that process's number (the default for "
        "a model-written reward file)",
    )
    p.add_argument(
        "--allow-no-cgroup",
        action="store_true",
        help="with an isolated training: run where no cgroup can cap the memory of the children's process trees "
        "(each process then bounded on its own); without it such a machine is refused",
    )
    p.add_argument(
        "--trust-model-code",  # laenet.model.rewards.TRUST_OPTION, named here without importing torch
        dest="trust_model_code",
        action="store_true",
        help="run a model-written reward file in this process, with your permissions and outside any sandbox "
        "(only for code you have read and trust)",
    )
    p.add_argument(
        "--steps",
        type=steps_int,
        default=None,
        help=f"environment steps in total ({steps_int}, default {_default('steps')})",
    )
    p.add_argument(
        "--envs", type=envs_int, default=None, help=f"parallel episodes ({envs_int}, default {_default('envs')})"
    )
    p.add_argument(
        "--seed",
        type=training_seed,
        default=None,
        help=f"seed of the networks, noise and training episodes ({training_seed}, default {_default('seed')}; "
        "training episodes never coincide with evaluation episodes, docs/mdp.md#seeds)",
    )
    p.add_argument(
        "--device", choices=("cpu", "cuda"), default=None, help=f"torch device (default {_default('device')})"
    )
    p.add_argument(
        "--seeds",
        type=seed_list,
        default=None,
        help="train several seeds, e.g. 0-7 or 0,3,5: one run folder per seed, OUT/seed-N (instead of --seed)",
    )
    add_population_argument(
        p,
        "with --seeds: on trains the seeds at once, as one population in one batched update "
        "(docs/llara.md#a-population-trained-at-once); off one after the other (default on)",
    )
    p.add_argument(
        "--eval-every",
        type=positive_int,
        default=None,
        help=f"iterations between deterministic evaluations ({positive_int}, default {_default('eval_every')})",
    )
    p.add_argument(
        "--policy-net",
        choices=POLICY_NETS,
        default=None,
        help="mlp: flat MLPs over the observation; set: the permutation-invariant "
        "set network, whose one policy serves any number of users and UAVs, trained with its own defaults "
        f"({set_defaults}: laenet.rl.config.NET_DEFAULTS; docs/fleets.md#set-network) (default "
        f"{_default('policy_net')})",
    )
    p.add_argument(
        "--compile",
        action="store_const",
        const=True,
        default=None,
        help="torch.compile the PPO loss and its gradient: the first update waits for the compilation (on 2 "
        "cores 10-20 s for the MLP, 40-120 s for the set network), the later ones are faster (1.6x for the "
        "MLP, 2.0-2.3x for the set network in docs/llara.md#compiling-the-update); needs a C++ compiler",
    )
    p.add_argument(
        "--teacher",
        choices=TEACHERS,
        default=None,
        help="offline: teach the set network with the offline plan before PPO (behaviour cloning on the plans "
        "of sampled episodes, DAgger rounds relabelling the states the learner visits with the plan made again "
        "from each, then PPO from the cloned actor); the policy kept is the one whose validation is best "
        "(docs/fleets.md#a-teacher-for-the-set-network); needs --policy-net set",
    )
    p.add_argument(
        "--teacher-episodes",
        type=positive_int,
        default=None,
        help=f"training episodes planned and cloned ({positive_int}, default {TEACHER_DEFAULTS.episodes})",
    )
    p.add_argument(
        "--dagger-rounds",
        type=count_int,
        default=None,
        help=f"rounds relabelling the learner's own states ({count_int}, default {TEACHER_DEFAULTS.dagger_rounds})",
    )
    p.add_argument(
        "--dagger-episodes",
        type=positive_int,
        default=None,
        help=f"episodes the learner flies per round ({positive_int}, default {TEACHER_DEFAULTS.dagger_episodes})",
    )
    add_resources_argument(p)
    p.add_argument("--threads", type=threads_int, default=1, help=f"torch CPU threads ({threads_int}, default 1)")
    p.add_argument("--out", required=True, help="run directory (created; must be new or empty)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the run in --out (a run stopped before its first checkpoint is replaced anyway)",
    )
    p.add_argument(
        "--tensorboard",
        action="store_true",
        help="also write TensorBoard event files to RUN_DIR/tensorboard (pip install 'laenet[tensorboard]')",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--json", dest="as_json", action="store_true", help="print one JSON object at the end")
    p.set_defaults(func=run)
    # --reward is required except with --resume, which argparse cannot say: show it as required in the usage
    p.usage = p.format_usage().removeprefix("usage: ").rstrip().replace("[--reward REWARD]", "--reward REWARD")


def absolute_reward_spec(spec: str) -> str:
    """A user reward ``FILE.py:FUNC`` with an absolute file path, so ``--resume`` works from anywhere."""
    from laenet.model.rewards import RewardRef

    return str(RewardRef.parse(spec).absolute()) if RewardRef.is_ref(spec) else spec


def isolate(args: argparse.Namespace, reward: str) -> bool:
    """Whether the training runs isolated: asked with ``--isolated``, or a reward file whose provenance is
    untrusted (docs/trust-boundary.md#trust-boundary) without ``--trust-model-code``."""
    from laenet.model.rewards import TRUST_OPTION, RewardRef

    if args.isolated and args.trust_model_code:
        raise LaenetError(f"--isolated runs the reward isolated and {TRUST_OPTION} in this process; give one of them")
    if args.isolated or args.trust_model_code or not RewardRef.is_ref(reward):
        return bool(args.isolated)
    ref = RewardRef.parse(reward)
    provenance = ref.provenance()
    if provenance is None or not provenance.untrusted:
        return False
    if not args.quiet:
        sys.stderr.write(
            f"laenet: {ref.file.name}: {provenance.describe()}; training it isolated "
            f"({TRUST_OPTION} runs it in this process)\n"
        )
    return True


def saved_run(run_dir: Path) -> dict[str, Any]:
    path = run_dir / "config.json"
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise LaenetError(f"{run_dir}: cannot resume, {path.name} is missing or unreadable ({exc})") from None


def run(args: argparse.Namespace) -> None:
    import torch

    from laenet.commands.common import scenario_with_overrides
    from laenet.model.rewards import load_reward, reward_label
    from laenet.model.scenario import parse_scenario
    from laenet.rl.config import PPOConfig
    from laenet.rl.trainer import train

    torch.set_num_threads(args.threads)
    seeds = args.seeds
    if seeds is not None and args.seed is not None:
        raise LaenetError("--seed trains one seed and --seeds several; give one of them")
    run_dir = Path(args.out) if seeds is None else Path(args.out) / seed_folder(seeds[0])
    if seeds is not None:
        args.seed = seeds[0]
    given = {
        field: getattr(args, option) for option, field in TRAINING_OPTIONS.items() if getattr(args, option) is not None
    }
    if args.resume and args.overwrite:
        raise LaenetError("--resume continues the run in --out and --overwrite replaces it; give one of them")
    if args.resume:
        saved: dict[str, Any] = saved_run(run_dir)
        config = PPOConfig.from_dict(saved["ppo"])
        changed = [
            f"--{option.replace('_', '-')}"
            for option, field in TRAINING_OPTIONS.items()
            if field in given and given[field] != getattr(config, field)
        ]
        if changed:
            raise LaenetError(
                f"--resume continues {run_dir} with its saved settings; {', '.join(changed)} differ from them"
            )
        if args.reward is not None and absolute_reward_spec(args.reward) != saved["reward"]:
            raise LaenetError(f"--resume continues {run_dir} with reward {saved['reward']}, not {args.reward}")
        reward_spec = saved["reward"]
        isolated = isolate(args, reward_spec)
        reward_fn = None if isolated else load_reward(reward_spec, args.trust_model_code)
        scenario = parse_scenario(saved["scenario"], str(run_dir / "config.json"))
    else:
        if args.reward is None:
            raise LaenetError("--reward is required (bottleneck, risk_aware or FILE.py:FUNC)")
        isolated = isolate(args, args.reward)
        reward_fn = None if isolated else load_reward(args.reward, args.trust_model_code)
        reward_spec = absolute_reward_spec(args.reward)
        config = PPOConfig.for_net(**given)
        scenario = with_resources(scenario_with_overrides(args.scenario), args.resources)
        if scenario.objective.resources == "path" and scenario.layout == "random":
            raise LaenetError(
                "--resources path: training needs a fixed layout (path-aware ARPO would run for every "
                "new random episode)"
            )
    teacher = teacher_config(args, saved if args.resume else None)
    if teacher is not None and config.policy_net != "set":
        raise LaenetError("--teacher trains the set network: add --policy-net set")
    if teacher is not None and seeds is not None:
        raise LaenetError("--teacher trains one seed: give --seed, not --seeds")
    together = 1 if seeds is None or args.population == "off" else len(seeds)
    check_memory(together * config.num_envs, "--envs", scenario, rollout_slots=config.num_steps)
    if config.device == "cuda" and not torch.cuda.is_available():
        raise LaenetError("--device cuda: no CUDA device is available")
    label = reward_label(reward_spec)
    if seeds is not None:
        if isolated:
            raise LaenetError("--seeds trains in this process; train an isolated reward one --seed at a time")
        assert reward_fn is not None
        run_seeds(args, scenario, reward_fn, reward_spec, config, seeds, label)
        return
    if isolated:
        if teacher is not None:
            raise LaenetError("--teacher trains in this process; it is not available with --isolated")
        run_isolated(args, scenario, reward_spec, config, run_dir, label)
        return
    if teacher is not None:
        assert reward_fn is not None
        run_taught(args, scenario, reward_fn, reward_spec, config, teacher, run_dir, label)
        return
    try:
        assert reward_fn is not None
        result = train(
            scenario,
            reward_fn,
            config,
            out_dir=run_dir,
            progress=not args.quiet,
            resume=args.resume,
            overwrite=args.overwrite,
            tensorboard=args.tensorboard,
            run_info={"reward": reward_spec, "scenario_spec": args.scenario},
            label=label,
        )
    except KeyboardInterrupt:
        raise Interrupted(
            f"the last completed iteration is saved in {run_dir}/checkpoint.pt (continue with --resume)"
        ) from None
    summary = {
        "run_dir": str(run_dir),
        "policy": result.policy.name,
        "reward": label,
        "iterations": result.iterations,
        "steps": result.global_step,
        "wall_s": result.wall_s,
        "initial_eval_latency_s": result.initial_eval_latency_s,
        "final_eval_latency_s": result.final_eval_latency_s,
    }
    if result.global_step != config.total_steps:
        sys.stderr.write(
            f"laenet: note: --steps {config.total_steps} is rounded to {config.num_iterations} "
            f"iteration(s) of {config.num_envs} envs x {config.num_steps} slots = "
            f"{result.global_step} steps\n"
        )
    if args.as_json:
        emit_json(summary, scenario=scenario, seed=config.seed)
    else:
        sys.stdout.write(
            f"trained {result.policy.name} on {scenario.name}: evaluation latency "
            f"{result.initial_eval_latency_s:.3f} s -> {result.final_eval_latency_s:.3f} s after "
            f"{result.global_step} steps ({result.wall_s:.0f} s); policy in {run_dir}/policy.pt\n"
        )


def teacher_config(args: argparse.Namespace, saved: dict[str, Any] | None) -> Any:
    """The teacher's settings: the saved run's with ``--resume`` (the options must not differ from them), else
    those of ``--teacher`` and its options; None without a teacher."""
    given = {
        field: getattr(args, option) for option, field in TEACHER_OPTIONS.items() if getattr(args, option) is not None
    }
    if saved is not None and "teacher" in saved:
        teacher = TeacherConfig.from_dict(saved["teacher"])
        changed = [
            f"--{o.replace('_', '-')}"
            for o, f in TEACHER_OPTIONS.items()
            if f in given and given[f] != getattr(teacher, f)
        ]
        if changed:
            raise LaenetError(
                f"--resume continues {args.out} with its saved teacher; {', '.join(changed)} differ from it"
            )
        return teacher
    if args.teacher is None:
        if given:
            raise LaenetError(f"--{next(iter(given)).replace('_', '-')} needs --teacher offline")
        return None
    if saved is not None:
        raise LaenetError(f"--resume: {args.out} was trained without a teacher; leave --teacher out")
    return TeacherConfig(teacher=args.teacher, **given)


def run_taught(
    args: argparse.Namespace,
    scenario: Any,
    reward_fn: Any,
    reward_spec: str,
    config: Any,
    teacher: Any,
    run_dir: Path,
    label: str,
) -> None:
    """``--teacher``: the set network taught by the offline plan, then PPO (laenet.rl.teacher)."""
    from laenet.rl.teacher import train_with_teacher

    if args.tensorboard:
        raise LaenetError("--tensorboard is not available with --teacher (its stages are in RUN_DIR/metrics.csv)")
    try:
        result = train_with_teacher(
            [scenario],
            reward_fn,
            config,
            teacher,
            out_dir=run_dir,
            progress=not args.quiet,
            resume=args.resume,
            overwrite=args.overwrite,
            run_info={"reward": reward_spec, "scenario_spec": args.scenario},
            label=label,
        )
    except KeyboardInterrupt:
        raise Interrupted(f"the last finished stage is saved in {run_dir} (continue with --resume)") from None
    validation = result.validation_s
    summary = {
        "run_dir": str(run_dir),
        "policy": result.policy.name,
        "reward": label,
        "teacher": teacher.teacher,
        "kept": result.kept,
        "validation_latency_s": validation,
        "validation_episodes": teacher.validation_episodes,
        "plans": result.summary["plans"],
    }
    if args.as_json:
        emit_json(summary, scenario=scenario, seed=config.seed)
        return
    stages = ", ".join(f"{stage} {latency:.3f} s" for stage, latency in validation.items())
    sys.stdout.write(
        f"taught {result.policy.name} on {scenario.name} with the offline plan: kept the {result.kept} policy "
        f"(validation latency on {teacher.validation_episodes} episodes: {stages}); policy in {run_dir}/policy.pt\n"
    )


def run_seeds(
    args: argparse.Namespace, scenario: Any, reward_fn: Any, reward_spec: str, config: Any, seeds: list[int], label: str
) -> None:
    """``--seeds``: one run per seed in ``OUT/seed-N``, as one population or (``--population off``) one after the
    other; a seed that stops (its reward fails) is reported after the others' results, with exit status 2."""
    from laenet.rl.rollout import Member
    from laenet.rl.trainer import MemberStopped, TrainResult, train, train_population

    out = Path(args.out)
    dirs = [out / seed_folder(seed) for seed in seeds]
    info = {"reward": reward_spec, "scenario_spec": args.scenario}
    configs = [type(config).from_dict({**config.to_dict(), "seed": seed}) for seed in seeds]
    if args.resume:
        for seed, run_dir, own in zip(seeds, dirs, configs, strict=True):
            saved = saved_run(run_dir)
            if saved["ppo"] != own.to_dict() or saved["reward"] != reward_spec:
                raise LaenetError(f"--resume: {run_dir} holds another run than seed {seed} of {out}")
    results: list[TrainResult | MemberStopped] = []
    try:
        if args.population == "on":
            results = train_population(
                scenario,
                [Member(reward_fn, seed, label) for seed in seeds],
                config,
                out_dirs=dirs,
                progress=not args.quiet,
                resume=args.resume,
                run_info=[info] * len(seeds),
                overwrite=args.overwrite,
                tensorboard=args.tensorboard,
            )
        else:
            for run_dir, own in zip(dirs, configs, strict=True):
                try:
                    result: TrainResult | MemberStopped = train(
                        scenario,
                        reward_fn,
                        own,
                        out_dir=run_dir,
                        progress=not args.quiet,
                        resume=args.resume,
                        overwrite=args.overwrite,
                        tensorboard=args.tensorboard,
                        run_info=info,
                        label=label,
                    )
                except LaenetError as exc:  # a reward that fails during training: this seed stops, the next starts
                    if not (run_dir / "stopped.txt").is_file():
                        raise
                    result = MemberStopped(str(exc), 0, [], own, run_dir)
                results.append(result)
    except KeyboardInterrupt:
        raise Interrupted(
            f"the last completed iteration of every seed is saved in {out}/seed-*/checkpoint.pt "
            "(continue with --resume)"
        ) from None
    runs = [
        {
            "seed": seed,
            "run_dir": str(run_dir),
            "policy": result.policy.name,
            "iterations": result.iterations,
            "steps": result.global_step,
            "wall_s": result.wall_s,
            "initial_eval_latency_s": result.initial_eval_latency_s,
            "final_eval_latency_s": result.final_eval_latency_s,
        }
        if isinstance(result, TrainResult)
        else {"seed": seed, "run_dir": str(run_dir), "stopped": result.reason}
        for seed, run_dir, result in zip(seeds, dirs, results, strict=True)
    ]
    finished = [run for run in runs if "stopped" not in run]
    if args.as_json:
        emit_json(
            {"out": str(out), "reward": label, "population": args.population == "on", "runs": runs}, scenario=scenario
        )
    else:
        for run in finished:
            sys.stdout.write(
                f"seed {run['seed']}: evaluation latency {run['initial_eval_latency_s']:.3f} s -> "
                f"{run['final_eval_latency_s']:.3f} s after {run['steps']} steps; "
                f"policy in {run['run_dir']}/policy.pt\n"
            )
    stopped = [run for run in runs if "stopped" in run]
    if stopped:
        names = ", ".join(str(run["seed"]) for run in stopped)
        raise LaenetError(
            f"seed(s) {names} stopped ({stopped[0]['stopped']}); {len(finished)} of {len(runs)} finished, "
            f"the stopped ones keep their last checkpoint in {out}"
        )


def run_isolated(
    args: argparse.Namespace, scenario: Any, reward_spec: str, config: Any, run_dir: Path, label: str
) -> None:
    """``--isolated``: training and scoring in isolated children (laenet.design.evaluation.train_isolated)."""
    from laenet.design.evaluation import train_isolated
    from laenet.design.sandbox.isolation import Isolation
    from laenet.rl.rundir import open_run_dir

    if config.device != "cpu":
        raise LaenetError("--isolated trains on the CPU (--device cpu)")
    if args.tensorboard:
        raise LaenetError(
            "--tensorboard is not available with --isolated (the policy is scored in a fresh process; "
            "plot metrics.csv with laenet plot)"
        )
    open_run_dir(run_dir, args.resume, args.overwrite)
    try:
        done = train_isolated(
            scenario,
            reward_spec,
            None,
            config,
            run_dir.resolve(),
            Isolation.require(allow_no_cgroup=args.allow_no_cgroup),
            config.eval_episodes,
            config.eval_seed,
            ISOLATED_TIMEOUT_S,
            label,
            {"reward": reward_spec, "scenario_spec": args.scenario, "isolated": True},
            resume=args.resume,
        )
    except KeyboardInterrupt:
        raise Interrupted(
            f"the last completed iteration is saved in {run_dir}/checkpoint.pt (continue with --resume --isolated)"
        ) from None
    if done.latency_s is None:
        raise LaenetError(f"isolated training of {label}: {done.error}")
    summary = {
        "run_dir": str(run_dir),
        "reward": label,
        "isolated": True,
        "steps": config.total_steps,
        "final_eval_latency_s": done.latency_s,
    }
    if args.as_json:
        emit_json(summary, scenario=scenario, seed=config.seed)
    else:
        sys.stdout.write(
            f"trained {label} on {scenario.name} in isolation: evaluation latency {done.latency_s:.3f} s "
            f"(scored in a fresh process); policy in {run_dir}/policy.pt\n"
        )
