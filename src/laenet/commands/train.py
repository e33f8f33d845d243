"""``laenet train``: GAE-PPO on a scenario with a built-in or user reward (ARPO-PPO, ARPO-LLaRA)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from laenet.commands.common import (
    add_resources_argument,
    add_scenario_argument,
    check_memory,
    emit_json,
    envs_int,
    positive_int,
    steps_int,
    threads_int,
    training_seed,
    with_resources,
)
from laenet.errors import LaenetError
from laenet.rl.config import POLICY_NETS

ISOLATED_TIMEOUT_S = 7 * 24 * 3600.0  # an isolated training has no time limit of its own in practice
TRAINING_OPTIONS = {
    "steps": "total_steps",
    "envs": "num_envs",
    "seed": "seed",
    "device": "device",
    "eval_every": "eval_every",
    "policy_net": "policy_net",
}


def register(sub: argparse._SubParsersAction) -> None:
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
        "--steps", type=steps_int, default=None, help=f"environment steps in total ({steps_int}, default 200000)"
    )
    p.add_argument("--envs", type=envs_int, default=None, help=f"parallel episodes ({envs_int}, default 256)")
    p.add_argument(
        "--seed",
        type=training_seed,
        default=None,
        help=f"seed of the networks, noise and training episodes ({training_seed}, default 0; training "
        "episodes never coincide with evaluation episodes, docs/mdp.md#seeds)",
    )
    p.add_argument("--device", choices=("cpu", "cuda"), default=None, help="torch device (default cpu)")
    p.add_argument(
        "--eval-every",
        type=positive_int,
        default=None,
        help=f"iterations between deterministic evaluations ({positive_int}, default 10)",
    )
    p.add_argument(
        "--policy-net",
        choices=POLICY_NETS,
        default=None,
        help="mlp: flat MLPs over the observation (default); set: the permutation-invariant set network, "
        "whose one policy serves any number of users and UAVs, trained with its own defaults (hidden width 32, "
        "learning rate 5e-4, initial log-std -1: laenet.rl.config.NET_DEFAULTS; docs/fleets.md#set-network)",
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
    run_dir = Path(args.out)
    given = {
        field: getattr(args, option) for option, field in TRAINING_OPTIONS.items() if getattr(args, option) is not None
    }
    if args.resume and args.overwrite:
        raise LaenetError("--resume continues the run in --out and --overwrite replaces it; give one of them")
    if args.resume:
        saved = saved_run(run_dir)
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
    check_memory(config.num_envs, "--envs", scenario, rollout_slots=config.num_steps)
    if config.device == "cuda" and not torch.cuda.is_available():
        raise LaenetError("--device cuda: no CUDA device is available")
    label = reward_label(reward_spec)
    if isolated:
        run_isolated(args, scenario, reward_spec, config, run_dir, label)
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
        sys.stderr.write(
            f"laenet: interrupted; the last completed iteration is saved in {run_dir}/checkpoint.pt "
            "(continue with --resume)\n"
        )
        sys.exit(130)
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
        sys.stderr.write(
            f"laenet: interrupted; the last completed iteration is saved in {run_dir}/checkpoint.pt "
            "(continue with --resume --isolated)\n"
        )
        sys.exit(130)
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
