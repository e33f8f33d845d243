"""Scenario files (SPEC §2): a validated description of one LAENet instance.

A scenario is loaded from YAML with :func:`load_scenario`, which raises :class:`ScenarioError` with one line
naming the file, the field and the reason for every mistake a user can make.  Numerical code never reads
the pydantic models directly: :meth:`Scenario.user_batches` and :func:`users_to_arrays` turn them into the
plain arrays of :class:`UserArrays`.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from laenet.errors import LaenetError, ScenarioError
from laenet.vlm import VLMProfile, load_profile


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _interval(value: tuple[float, float], what: str) -> tuple[float, float]:
    if not value[0] < value[1]:
        raise ValueError(f"{what} must be [low, high] with low < high, got {list(value)}")
    return value


class Area(_Model):
    x: tuple[float, float] = (-500.0, 500.0)
    y: tuple[float, float] = (-500.0, 500.0)

    @field_validator("x", "y")
    @classmethod
    def _ordered(cls, v: tuple[float, float]) -> tuple[float, float]:
        return _interval(v, "area bounds")

    @property
    def size(self) -> float:
        """Side of the (square) area, used to normalise observations; the larger side if not square."""
        return max(self.x[1] - self.x[0], self.y[1] - self.y[0])


class UAV(_Model):
    start: tuple[float, float, float] = (-500.0, -500.0, 150.0)
    altitude: tuple[float, float] = (50.0, 300.0)
    max_speed_xy: float = Field(100.0, gt=0)
    max_speed_z: float = Field(20.0, gt=0)

    @field_validator("altitude")
    @classmethod
    def _ordered(cls, v: tuple[float, float]) -> tuple[float, float]:
        if v[0] < 0:
            raise ValueError(f"h_min must be >= 0, got {v[0]}")
        return _interval(v, "altitude (h_min, h_max)")

    @model_validator(mode="after")
    def _start_in_range(self) -> UAV:
        if not self.altitude[0] <= self.start[2] <= self.altitude[1]:
            raise ValueError(
                f"start altitude {self.start[2]} m is outside the altitude range {list(self.altitude)}"
            )
        return self


PRESETS: dict[str, dict[str, float]] = {
    # Al-Hourani et al., 2 GHz: (a, b, eta_LoS dB, eta_NLoS dB); exponents 2/2, beta0 = -50 dB.
    "paper": {"los_a": 4.88, "los_b": 0.43, "eta_los_db": 0.0, "eta_nlos_db": 0.0},
    "suburban": {"los_a": 4.88, "los_b": 0.43, "eta_los_db": 0.1, "eta_nlos_db": 21.0},
    "urban": {"los_a": 9.61, "los_b": 0.16, "eta_los_db": 1.0, "eta_nlos_db": 20.0},
    "dense_urban": {"los_a": 12.08, "los_b": 0.11, "eta_los_db": 1.6, "eta_nlos_db": 23.0},
    "highrise": {"los_a": 27.23, "los_b": 0.08, "eta_los_db": 2.3, "eta_nlos_db": 34.0},
}

FadingName = Literal["rayleigh", "rician", "none"]


class Channel(_Model):
    preset: Literal["paper", "suburban", "urban", "dense_urban", "highrise"] = "paper"
    los_a: float | None = Field(None, gt=0)
    los_b: float | None = Field(None, gt=0)
    pathloss_exp_los: float = Field(2.0, gt=0)
    pathloss_exp_nlos: float = Field(2.0, gt=0)
    eta_los_db: float | None = Field(None, ge=0)
    eta_nlos_db: float | None = Field(None, ge=0)
    beta0_db: float = -50.0
    noise_dbm: float = -100.0
    fading: FadingName = "rayleigh"
    rician_k_db: float = 10.0

    @model_validator(mode="after")
    def _fill_preset(self) -> Channel:
        for key, value in PRESETS[self.preset].items():
            if getattr(self, key) is None:
                object.__setattr__(self, key, value)
        return self


class VLM(_Model):
    profile: str = "llava-hr-paper"
    output_tokens: float = Field(10.0, gt=0)


class Objective(_Model):
    zeta: float = Field(0.0, ge=0)
    # (r, P) fixed at the start pose (the paper) or chosen for the path flown (docs/model.md "Path-aware ARPO")
    resources: Literal["start", "path"] = "start"


class User(_Model):
    position: tuple[float, float, float]
    queries: int = Field(1, ge=1)
    min_accuracy: float = Field(0.60, ge=0, le=1)
    bandwidth_hz: float = Field(1.0e6, gt=0)
    max_power_w: float = Field(0.1, gt=0)
    downlink_s: float = Field(0.1, ge=0)


HIGH_DEMAND = {"queries": 2, "min_accuracy": 0.67}
LOW_DEMAND = {"queries": 1, "min_accuracy": 0.60}


class Scenario(_Model):
    """One LAENet scenario (SPEC §2). Exactly one of ``users``, ``batches`` or ``layout: random``."""

    name: str = "scenario"
    area: Area = Area()
    uav: UAV = UAV()
    slot_s: float = Field(1.0, gt=0)
    horizon_slots: int = Field(50, ge=1)
    channel: Channel = Channel()
    vlm: VLM = VLM()
    objective: Objective = Objective()
    users: tuple[User, ...] | None = None
    batches: tuple[tuple[User, ...], ...] | None = None
    layout: Literal["fixed", "random"] = "fixed"
    num_users: int | None = Field(None, ge=1)
    high_demand_fraction: float = Field(0.5, ge=0, le=1)
    user_defaults: User | None = None

    @model_validator(mode="after")
    def _one_layout(self) -> Scenario:
        given = [self.users is not None, self.batches is not None, self.layout == "random"]
        if sum(given) != 1:
            raise ValueError("give exactly one of 'users', 'batches' or 'layout: random'")
        if self.users is not None and len(self.users) == 0:
            raise ValueError("'users' is empty: a scenario needs at least one user")
        if self.batches is not None:
            if len(self.batches) == 0:
                raise ValueError("'batches' is empty")
            for i, batch in enumerate(self.batches):
                if len(batch) == 0:
                    raise ValueError(f"batch {i} has no users")
        if self.layout == "random" and self.num_users is None:
            raise ValueError("'layout: random' needs 'num_users'")
        ux, uy = self.uav.start[0], self.uav.start[1]
        if not (self.area.x[0] <= ux <= self.area.x[1] and self.area.y[0] <= uy <= self.area.y[1]):
            raise ValueError(f"UAV start {list(self.uav.start[:2])} is outside the area")
        return self

    @property
    def fixed_user_sets(self) -> list[tuple[User, ...]]:
        """The user lists of a fixed layout (one list, or one per batch); empty for random layouts."""
        if self.users is not None:
            return [self.users]
        if self.batches is not None:
            return list(self.batches)
        return []

    @property
    def num_users_per_episode(self) -> int:
        if self.layout == "random":
            assert self.num_users is not None
            return self.num_users
        sizes = {len(s) for s in self.fixed_user_sets}
        if len(sizes) != 1:
            raise ScenarioError(f"{self.name}: batches must all have the same number of users")
        return sizes.pop()

    def profile(self) -> VLMProfile:
        return load_profile(self.vlm.profile)

    def with_updates(self, **changes: object) -> Scenario:
        """A validated copy with top-level fields replaced (e.g. ``objective=Objective(zeta=100)``)."""
        data = self.model_dump()
        for key, value in changes.items():
            data[key] = value.model_dump() if isinstance(value, BaseModel) else value
        return Scenario.model_validate(data)

    def with_users(self, **user_fields: float) -> Scenario:
        """A copy where every user (in every batch) has the given fields replaced, e.g. bandwidth."""
        data = self.model_dump()
        if data["users"] is not None:
            data["users"] = [{**u, **user_fields} for u in data["users"]]
        if data["batches"] is not None:
            data["batches"] = [[{**u, **user_fields} for u in b] for b in data["batches"]]
        if data["layout"] == "random":
            base = data["user_defaults"] or {"position": (0.0, 0.0, 0.0)}
            data["user_defaults"] = {**base, **user_fields}
        return Scenario.model_validate(data)

    def episode_users(self, seed: int = 0) -> tuple[User, ...]:
        """The users of one episode: the first fixed user set, or the random layout of episode ``seed``."""
        if self.layout != "random":
            return self.fixed_user_sets[0]
        import torch

        from laenet.env.core import random_layout

        layout = random_layout(self, torch.tensor([seed]))
        fields = ("queries", "min_accuracy", "bandwidth_hz", "max_power_w", "downlink_s")
        return tuple(
            User(position=tuple(layout["position"][0, n].tolist()), **{f: layout[f][0, n].item() for f in fields})
            for n in range(layout["position"].shape[1]))


@dataclass(frozen=True)
class UserArrays:
    """Per-user parameters as arrays of shape (N,) (positions (N, 3)), SI units."""

    position: np.ndarray
    queries: np.ndarray
    min_accuracy: np.ndarray
    bandwidth_hz: np.ndarray
    max_power_w: np.ndarray
    downlink_s: np.ndarray

    @property
    def n(self) -> int:
        return int(self.queries.shape[0])


def users_to_arrays(users: tuple[User, ...] | list[User]) -> UserArrays:
    return UserArrays(
        position=np.array([u.position for u in users], dtype=np.float64),
        queries=np.array([u.queries for u in users], dtype=np.float64),
        min_accuracy=np.array([u.min_accuracy for u in users], dtype=np.float64),
        bandwidth_hz=np.array([u.bandwidth_hz for u in users], dtype=np.float64),
        max_power_w=np.array([u.max_power_w for u in users], dtype=np.float64),
        downlink_s=np.array([u.downlink_s for u in users], dtype=np.float64),
    )


BUILTIN_DIR = resources.files("laenet") / "scenarios"


def builtin_scenarios() -> list[str]:
    return sorted(p.name.removesuffix(".yaml") for p in BUILTIN_DIR.iterdir() if p.name.endswith(".yaml"))


def resolve_scenario_path(spec: str | Path) -> Path:
    """A path as given, or the built-in scenario of that name (``dist-i``, ``dist-i.yaml``)."""
    path = Path(spec)
    if path.exists():
        return path
    name = path.name.removesuffix(".yaml")
    builtin = BUILTIN_DIR / f"{name}.yaml"
    if builtin.is_file() and (len(path.parts) == 1 or path.parent.name == "scenarios"):
        return Path(str(builtin))
    raise ScenarioError(f"{spec}: file not found (built-in scenarios: {', '.join(builtin_scenarios())})")


def _format_loc(loc: tuple[object, ...]) -> str:
    parts: list[str] = []
    for item in loc:
        if isinstance(item, int):
            parts.append(f"[{item}]")
        else:
            parts.append(("." if parts else "") + str(item))
    return "".join(parts) or "(top level)"


def parse_scenario(data: object, source: str) -> Scenario:
    """Validate a scenario mapping; every problem becomes one ScenarioError line naming ``source``."""
    if not isinstance(data, dict):
        raise ScenarioError(f"{source}: the file must hold a mapping of scenario fields, got {type(data).__name__}")
    try:
        scenario = Scenario.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = tuple(x for x in err["loc"] if not (isinstance(x, str) and x.startswith("function-after")))
        msg = str(err["msg"]).removeprefix("Value error, ")
        more = f" (and {exc.error_count() - 1} more)" if exc.error_count() > 1 else ""
        raise ScenarioError(f"{source}: {_format_loc(loc)}: {msg}{more}") from None
    try:
        profile = scenario.profile()
    except LaenetError as exc:
        raise ScenarioError(f"{source}: vlm.profile: {exc}") from None
    _check_accuracy(scenario, profile, source)
    return scenario


def _check_accuracy(scenario: Scenario, profile: VLMProfile, source: str) -> None:
    best = float(profile.accuracy.max())
    for b, users in enumerate(scenario.fixed_user_sets):
        for i, user in enumerate(users):
            if user.min_accuracy > best + 1e-12:
                where = f"users[{i}]" if scenario.users is not None else f"batches[{b}][{i}]"
                raise ScenarioError(
                    f"{source}: {where}.min_accuracy: {user.min_accuracy} is not reached by any resolution "
                    f"(best accuracy of profile '{scenario.vlm.profile}' is {best:.4f})"
                )
    if scenario.layout == "random" and max(HIGH_DEMAND["min_accuracy"], LOW_DEMAND["min_accuracy"]) > best:
        raise ScenarioError(f"{source}: vlm.profile: random layouts need accuracy 0.67, profile reaches {best:.4f}")


def load_scenario(spec: str | Path) -> Scenario:
    """Load and validate a scenario file (a path or a built-in name such as ``dist-i``)."""
    path = resolve_scenario_path(spec)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ScenarioError(f"{spec}: cannot read file ({exc.strerror})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}" if mark is not None else "file"
        problem = getattr(exc, "problem", None) or "malformed YAML"
        raise ScenarioError(f"{spec}: {where}: malformed YAML ({problem})") from None
    if isinstance(data, dict) and isinstance(data.get("vlm"), dict):
        profile = data["vlm"].get("profile")
        if isinstance(profile, str) and profile.endswith((".yaml", ".yml", ".csv")):
            data["vlm"] = {**data["vlm"], "profile": str((path.parent / profile).resolve())}
    return parse_scenario(data, str(spec))


