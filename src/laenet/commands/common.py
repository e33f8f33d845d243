"""Helpers shared by the commands: JSON output, scenario overrides, argument checks."""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import sys
from typing import TYPE_CHECKING, Any

from laenet import __version__
from laenet.errors import LaenetError
from laenet.model import seeds
from laenet.model.scenario import Scenario, User, load_scenario

if TYPE_CHECKING:
    from laenet.optim.arpo import ResourceProblem


def config_default(config: type, name: str) -> Any:
    """The default of the dataclass ``config``'s field ``name``: where every CLI default and its help come from."""
    found = {f.name: f for f in dataclasses.fields(config)}[name]
    if found.default is not dataclasses.MISSING:
        return found.default
    assert found.default_factory is not dataclasses.MISSING, f"{config.__name__}.{name} has no default"
    return found.default_factory()


def add_config_argument(
    group: argparse._ActionsContainer, flag: str, kind: Any, config: type, name: str, what: str, fmt: str = ""
) -> None:
    """``flag`` of type ``kind`` whose default is ``config``'s field ``name`` (:func:`config_default`), its help
    ``what (KIND, default D)`` with the default formatted by ``fmt``."""
    default = config_default(config, name)
    group.add_argument(flag, type=kind, default=default, help=f"{what} ({kind}, default {default:{fmt}})")


def emit_json(payload: dict[str, Any], scenario: Scenario | None = None, seed: int | None = None) -> None:
    """Print one JSON object on stdout (the ``--json`` contract), led by the laenet version and, where the
    command has them, the hash of the scenario it ran and its seed."""
    provenance: dict[str, Any] = {"laenet_version": __version__}
    if scenario is not None:
        provenance["scenario_hash"] = scenario_hash(scenario)
    if seed is not None:
        provenance["seed"] = seed
    sys.stdout.write(json.dumps({**provenance, **payload}, indent=2) + "\n")


def scenario_hash(scenario: Scenario) -> str:
    """The first 16 hex digits of the SHA-256 of the scenario's canonical JSON (after overrides)."""
    text = json.dumps(scenario.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def add_scenario_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", help="scenario YAML file or built-in name (dist-i, dist-ii, multi-batch, random)")


class Bounded:
    """An argparse ``type``: a whole or real number within limits (finite), the limits in :meth:`__str__`."""

    def __init__(self, kind: type, low: float, high: float = math.inf, low_open: bool = False) -> None:
        self.kind, self.low, self.high, self.low_open = kind, low, high, low_open
        self.__name__ = "whole number" if kind is int else "number"

    def __call__(self, text: str) -> Any:
        try:
            value = self.kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a {self.__name__}, got '{text}'") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"must be a finite number, got '{text}'")
        if value < self.low or (self.low_open and value == self.low) or value > self.high:
            raise argparse.ArgumentTypeError(f"must be {self}, got {text}")
        return value

    def __str__(self) -> str:
        low = f"{'>' if self.low_open else '>='} {self.low:g}" if self.kind is float else f"{self.low}"
        if self.high == math.inf:
            return low if self.kind is float else f">= {self.low}"
        return f"{self.low} to {self.high}" if self.kind is int else f"{low} and <= {self.high:g}"


MAX_EPISODES = 100_000
MAX_ENVS = 16_384
MAX_STEPS = 2**28
MAX_COUNT = 1_000_000

positive_int = Bounded(int, 1, MAX_COUNT)
count_int = Bounded(int, 0, MAX_COUNT)
episodes_int = Bounded(int, 1, MAX_EPISODES)
envs_int = Bounded(int, 1, MAX_ENVS)
steps_int = Bounded(int, 1, MAX_STEPS)
retries_int = Bounded(int, 0, 100)
threads_int = Bounded(int, 1, 1024)
workers_int = Bounded(int, 1, 1024)
episode_seed = Bounded(int, seeds.EPISODE_SEED_MIN, seeds.EPISODE_SEED_MAX)
training_seed = Bounded(int, seeds.TRAINING_SEED_MIN, seeds.TRAINING_SEED_MAX)
non_negative_float = Bounded(float, 0.0)
positive_float = Bounded(float, 0.0, low_open=True)
seconds_float = Bounded(float, 0.0, 1e7, low_open=True)
temperature_float = Bounded(float, 0.0, 2.0)


def add_override_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--zeta",
        type=non_negative_float,
        default=None,
        help=f"weight of the sum of powers ({non_negative_float}; overrides the file)",
    )
    parser.add_argument(
        "--bandwidth-hz", type=positive_float, default=None, help=f"bandwidth of every user, Hz ({positive_float})"
    )
    parser.add_argument(
        "--max-power-w",
        type=positive_float,
        default=None,
        help=f"maximum transmit power of every user, W ({positive_float})",
    )


MEMORY_BUDGET_BYTES = 4 * 1024**3


def check_memory(count: int, flag: str, scenario: Scenario, rollout_slots: int = 0) -> None:
    """Refuse ``count`` parallel episodes (``--episodes``/``--envs``) whose state would not fit
    :data:`MEMORY_BUDGET_BYTES`: per episode about 40 float64 per user, the recorded trajectory and, when
    training, ``rollout_slots`` float32 observations (an estimate, meant to stop 8 GB allocations)."""
    users, slots = scenario.num_users_per_episode, scenario.horizon_slots
    per_episode = 8 * (40 * users + 3 * (slots + 1)) + 4 * 3 * rollout_slots * (7 * users + 1)
    need = count * per_episode
    if need > MEMORY_BUDGET_BYTES:
        raise LaenetError(
            f"{flag} {count} needs about {need / 1024**3:.0f} GB for {users} users and {slots} slots "
            f"(budget {MEMORY_BUDGET_BYTES // 1024**3} GB); lower {flag}"
        )


def scenario_with_overrides(
    path: str,
    zeta: float | None = None,
    bandwidth_hz: float | None = None,
    max_power_w: float | None = None,
    fading: str | None = None,
) -> Scenario:
    """Load a scenario and apply the command-line overrides shared by several commands."""
    scenario = load_scenario(path)
    if zeta is not None:
        if zeta < 0:
            raise LaenetError(f"--zeta must be >= 0, got {zeta}")
        scenario = scenario.with_updates(objective={"zeta": zeta})
    user_fields: dict[str, float] = {}
    if bandwidth_hz is not None:
        if bandwidth_hz <= 0:
            raise LaenetError(f"--bandwidth-hz must be > 0, got {bandwidth_hz}")
        user_fields["bandwidth_hz"] = bandwidth_hz
    if max_power_w is not None:
        if max_power_w <= 0:
            raise LaenetError(f"--max-power-w must be > 0, got {max_power_w}")
        user_fields["max_power_w"] = max_power_w
    if user_fields:
        scenario = scenario.with_users(**user_fields)
    if fading is not None:
        scenario = scenario.with_updates(channel={**scenario.channel.model_dump(), "fading": fading})
    warn_if_unservable(scenario, path)
    return scenario


def start_problem(scenario: Scenario, users: tuple[User, ...], seed: int = 0) -> ResourceProblem:
    """ARPO's problem at the start: the UAV start pose, for a fleet each user's serving UAV start in the session
    of episode ``seed`` (torch, which the association draws from, is loaded for fleets only)."""
    from laenet.optim.arpo import ResourceProblem

    pose = None
    if scenario.num_uavs > 1:
        from laenet.optim.association import serving_starts

        pose = serving_starts(scenario, users, seed)
    return ResourceProblem.from_scenario(scenario, users=users, pose=pose)


def unservable_users(scenario: Scenario) -> list[tuple[str, float]]:
    """The fixed users whose latency at full power from the UAV start (ARPO's resolutions, no fading) exceeds
    the horizon ``alpha T``, with that latency: ``("user 2", 61.2)`` or ``("batch 1 user 0", ...)``."""
    from laenet.optim.arpo import arpo

    horizon_s = scenario.slot_s * scenario.horizon_slots
    sets = scenario.fixed_user_sets
    late = []
    for b, users in enumerate(sets):
        latency = arpo(start_problem(scenario, users), 0.0).latency_s
        prefix = f"batch {b} " if len(sets) > 1 else ""
        late += [(f"{prefix}user {n}", float(t)) for n, t in enumerate(latency) if t > horizon_s]
    return late


def warn_if_unservable(scenario: Scenario, source: str) -> None:
    """One warning line on stderr (not an error) when :func:`unservable_users` finds users."""
    late = unservable_users(scenario)
    if late:
        names = ", ".join(f"{name} ({t:.1f} s)" for name, t in late)
        sys.stderr.write(
            f"laenet: warning: {source}: {names} cannot be served within the horizon "
            f"({scenario.horizon_slots} slots x {scenario.slot_s:g} s) at full power from the UAV "
            "start; they finish only if the UAV flies towards them\n"
        )


def add_resources_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--resources",
        choices=("start", "path"),
        default=None,
        help="(r, P) at the start pose (the paper) or path-aware (docs/beyond-the-paper.md); overrides the file",
    )


def add_population_argument(parser: argparse._ActionsContainer, help: str) -> None:
    """``--population on|off`` (default on: the trainings that can go together go as one population,
    docs/llara.md#a-population-trained-at-once); ``help`` says what goes together for the command."""
    parser.add_argument("--population", choices=("on", "off"), default="on", help=help)


def with_resources(scenario: Scenario, resources: str | None) -> Scenario:
    """The scenario with ``objective.resources`` set from ``--resources`` (unchanged without it)."""
    return scenario if resources is None else scenario.with_resources(resources)
