"""Record the batched env's episodes as hashes, to show that a change of the env or its models changes nothing.

Every step of a few hundred steps of 48 parallel episodes, under fixed pseudo-random actions, is hashed:
observations, final observations and states of ending episodes, global states, rewards and their components,
the reward context (rates, bits, backlogs, distances, positions, serving UAVs, gaps), and every field of the
ended episodes' results; then a ``state_dict`` round trip.  One hash per setting (dtype, layouts, fading,
resources, fleets).  Bitwise: a change that moves one bit of one tensor changes the hash.

    python scripts/record_episodes.py --out before.json      # on the code before a change
    python scripts/record_episodes.py --compare before.json  # on the code after it: exit 1 on a difference

Hashes depend on the torch build and the CPU's kernels, so compare runs on one machine and one venv.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
from collections.abc import Callable

import torch

from laenet.env.core import BatchedUAVEnv, StepOutput
from laenet.model.rewards import risk_aware_reward
from laenet.model.scenario import Scenario, load_scenario

NUM_ENVS = 48


def _channel(name: str, **fields: object) -> Scenario:
    scenario = load_scenario(name)
    return scenario.with_updates(channel={**scenario.channel.model_dump(), **fields})


SETTINGS: dict[str, Callable[[], tuple[Scenario, dict[str, object]]]] = {
    "dist-i-float64": lambda: (load_scenario("dist-i"), {}),
    "dist-i-float32": lambda: (load_scenario("dist-i"), {"dtype": torch.float32}),
    "dist-ii": lambda: (load_scenario("dist-ii"), {}),
    "random": lambda: (load_scenario("random"), {}),
    "multi-batch-trajectory": lambda: (load_scenario("multi-batch"), {"record_trajectory": True}),
    "dist-i-rician": lambda: (_channel("dist-i", fading="rician"), {}),
    "dist-i-no-fading": lambda: (_channel("dist-i", fading="none"), {}),
    "dist-i-rp-resources": lambda: (load_scenario("dist-i"), {"resources": "random"}),
    "fleet-2": lambda: (load_scenario("fleet-2"), {}),
    "fleet-random": lambda: (load_scenario("fleet-random"), {}),
}


class _Digest:
    def __init__(self) -> None:
        self.sha = hashlib.sha256()

    def add(self, name: str, value: object) -> None:
        self.sha.update(name.encode())
        if isinstance(value, torch.Tensor):
            self.sha.update(str((value.dtype, tuple(value.shape))).encode())
            self.sha.update(value.detach().cpu().contiguous().numpy().tobytes())
        elif isinstance(value, list | tuple):
            for i, item in enumerate(value):
                self.add(f"{name}[{i}]", item)
        elif isinstance(value, dict):
            for key in sorted(value):
                self.add(f"{name}.{key}", value[key])
        else:
            self.sha.update(repr(value).encode())

    def add_step(self, out: StepOutput) -> None:
        for name in ("obs", "reward", "terminated", "truncated", "state", "components"):
            self.add(name, getattr(out, name))
        for field in dataclasses.fields(out.ctx):
            self.add(f"ctx.{field.name}", getattr(out.ctx, field.name))
        if out.ended is not None:
            self.add("final_obs", out.final_obs)
            self.add("final_state", out.final_state)
        if out.episodes is not None:
            for field in dataclasses.fields(out.episodes):
                self.add(f"episodes.{field.name}", getattr(out.episodes, field.name))


def record(setting: str, steps: int) -> str:
    """The hash of ``steps`` steps of the named setting."""
    scenario, options = SETTINGS[setting]()
    env = BatchedUAVEnv(scenario, NUM_ENVS, seed=123, reward_fn=risk_aware_reward, **options)  # type: ignore[arg-type]
    digest = _Digest()
    digest.add("reset", env.reset(seed=123))
    actions = torch.Generator().manual_seed(7)
    shape = (NUM_ENVS, 3) if env.num_uavs == 1 else (NUM_ENVS, env.num_uavs, 3)
    for step in range(steps):
        action = 2.4 * torch.rand(shape, generator=actions, dtype=torch.float64) - 1.2
        digest.add_step(env.step(action.to(env.dtype)))
        if step == steps // 2:
            copy = BatchedUAVEnv(scenario, NUM_ENVS, seed=0, reward_fn=risk_aware_reward, **options)  # type: ignore[arg-type]
            copy.load_state_dict(env.state_dict())
            env = copy
    return digest.sha.hexdigest()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--only", nargs="*", choices=sorted(SETTINGS), help="settings to record (default: all)")
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--out", help="write the hashes to this JSON file")
    group.add_argument("--compare", help="compare with the hashes in this JSON file")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    hashes = {name: record(name, args.steps) for name in (args.only or SETTINGS)}
    if args.out:
        with open(args.out, "w") as handle:
            json.dump({"steps": args.steps, "hashes": hashes}, handle, indent=1)
        print(json.dumps(hashes, indent=1))
        return 0
    with open(args.compare) as handle:
        before = json.load(handle)
    if before["steps"] != args.steps:
        print(f"{args.compare} was recorded with --steps {before['steps']}", file=sys.stderr)
        return 2
    differ = [name for name, value in hashes.items() if before["hashes"].get(name) != value]
    print(json.dumps({"equal": [n for n in hashes if n not in differ], "differ": differ}, indent=1))
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
