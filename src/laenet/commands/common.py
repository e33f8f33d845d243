"""Helpers shared by the commands: JSON output, scenario overrides, argument checks."""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from typing import Any

from laenet import __version__
from laenet.errors import LaenetError
from laenet.scenario import Scenario, load_scenario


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


def add_override_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--zeta", type=float, default=None, help="weight of the sum of powers (overrides the file)")
    parser.add_argument("--bandwidth-hz", type=float, default=None, help="bandwidth of every user, Hz")
    parser.add_argument("--max-power-w", type=float, default=None, help="maximum transmit power of every user, W")


def positive_int(value: str) -> int:
    try:
        number = int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got '{value}'") from None
    if number < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {number}")
    return number


def scenario_with_overrides(path: str, zeta: float | None = None, bandwidth_hz: float | None = None,
                            max_power_w: float | None = None, fading: str | None = None) -> Scenario:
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
    return scenario
