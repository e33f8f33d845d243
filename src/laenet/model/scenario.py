"""Scenario files (docs/scenario.md): a validated description of one LAENet instance.

A scenario is loaded from YAML with :func:`load_scenario`, which raises :class:`ScenarioError` with one line
per mistake, each naming the file, the field path and the reason: wrong types, NaN or infinite numbers,
values out of range, unknown fields (with the closest valid name), users outside the area, unreachable
accuracies; the file itself is read by :func:`laenet.files.read_text_file` and :func:`laenet.files.parse_yaml`
(size cap, UTF-8, no duplicate keys, no aliases).  Numerical code never reads
the pydantic models directly: :meth:`Scenario.user_batches` and :func:`users_to_arrays` turn them into the
plain arrays of :class:`UserArrays`.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from laenet.errors import LaenetError, ScenarioError, did_you_mean
from laenet.files import parse_yaml, read_text_file
from laenet.model.validation import describe_error
from laenet.model.vlm import VLMProfile, load_profile

if TYPE_CHECKING:
    import torch


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


MAX_USERS = 4096  # users per episode (and batches per scenario): the complexity study goes to 1024
MAX_UAVS = 64  # UAVs of a fleet
ASSOCIATIONS = ("kmeans", "nearest")
MAX_COORDINATE_M = 1.0e7  # |x|, |y| of the area, metres


def _interval(value: tuple[float, float], what: str) -> tuple[float, float]:
    if not value[0] < value[1]:
        raise ValueError(f"{what} must be [low, high] with low < high, got {list(value)}")
    return value


class Area(_Model):
    x: tuple[float, float] = Field(
        (-500.0, 500.0),
        description="[low, high] of the x coordinate of the service area; low < high",
        json_schema_extra={"unit": "m"},
    )
    y: tuple[float, float] = Field(
        (-500.0, 500.0),
        description="[low, high] of the y coordinate of the service area; low < high",
        json_schema_extra={"unit": "m"},
    )

    @field_validator("x", "y")
    @classmethod
    def _ordered(cls, v: tuple[float, float]) -> tuple[float, float]:
        if max(abs(v[0]), abs(v[1])) > MAX_COORDINATE_M:
            raise ValueError(f"area bounds must lie within +-{MAX_COORDINATE_M:g} m, got {list(v)}")
        return _interval(v, "area bounds")

    def contains(self, x: float, y: float) -> bool:
        return self.x[0] <= x <= self.x[1] and self.y[0] <= y <= self.y[1]

    @property
    def size(self) -> float:
        """Side of the (square) area, used to normalise observations; the larger side if not square."""
        return max(self.x[1] - self.x[0], self.y[1] - self.y[0])


class UAV(_Model):
    start: tuple[float, float, float] = Field(
        (-500.0, -500.0, 150.0),
        description="UAV pose (x, y, z) at slot 0; (x, y) inside the area, z inside `altitude`; ARPO is solved here",
        json_schema_extra={"unit": "m"},
    )
    altitude: tuple[float, float] = Field(
        (50.0, 300.0),
        description="[h_min, h_max] of the flight altitude (C2, eq. 1); 0 <= h_min < h_max",
        json_schema_extra={"unit": "m"},
    )
    max_speed_xy: float = Field(
        100.0,
        gt=0,
        le=1e5,
        description="horizontal speed limit V_xy^max (C3, eq. 2a)",
        json_schema_extra={"unit": "m/s"},
    )
    max_speed_z: float = Field(
        20.0, gt=0, le=1e5, description="vertical speed limit V_z^max (C4, eq. 2b)", json_schema_extra={"unit": "m/s"}
    )

    @field_validator("altitude")
    @classmethod
    def _ordered(cls, v: tuple[float, float]) -> tuple[float, float]:
        if v[0] < 0 or v[1] > 1e5:
            raise ValueError(f"need 0 <= h_min and h_max <= 100000 m, got {list(v)}")
        return _interval(v, "altitude (h_min, h_max)")

    @model_validator(mode="after")
    def _start_in_range(self) -> UAV:
        if not self.altitude[0] <= self.start[2] <= self.altitude[1]:
            raise ValueError(f"start altitude {self.start[2]} m is outside the altitude range {list(self.altitude)}")
        return self


class FleetUAV(_Model):
    """One UAV of ``uavs:``: the fields of ``uav:``, each taken from ``uav:`` where it is left out."""

    start: tuple[float, float, float] | None = Field(
        None, description="this UAV's pose (x, y, z) at slot 0; default: `uav.start`", json_schema_extra={"unit": "m"}
    )
    altitude: tuple[float, float] | None = Field(
        None, description="this UAV's [h_min, h_max]; default: `uav.altitude`", json_schema_extra={"unit": "m"}
    )
    max_speed_xy: float | None = Field(
        None,
        gt=0,
        le=1e5,
        description="this UAV's V_xy^max; default: `uav.max_speed_xy`",
        json_schema_extra={"unit": "m/s"},
    )
    max_speed_z: float | None = Field(
        None,
        gt=0,
        le=1e5,
        description="this UAV's V_z^max; default: `uav.max_speed_z`",
        json_schema_extra={"unit": "m/s"},
    )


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
    preset: Literal["paper", "suburban", "urban", "dense_urban", "highrise"] = Field(
        "paper",
        description="environment preset filling `los_a`, `los_b`, `eta_los_db`, `eta_nlos_db` where they are not "
        "given (Al-Hourani et al., 2 GHz)",
    )
    los_a: float | None = Field(
        None,
        gt=0,
        le=1e3,
        description="a of the LoS probability 1/(1 + a exp(-b(theta - a))), theta in degrees (eq. 4a); default: "
        "the preset's",
    )
    los_b: float | None = Field(
        None,
        gt=0,
        le=1e3,
        description="b of the LoS probability (eq. 4a); default: the preset's",
        json_schema_extra={"unit": "1/degree"},
    )
    pathloss_exp_los: float = Field(2.0, gt=0, le=10, description="path-loss exponent gamma_LoS of the LoS link")
    pathloss_exp_nlos: float = Field(2.0, gt=0, le=10, description="path-loss exponent gamma_NLoS of the NLoS link")
    eta_los_db: float | None = Field(
        None,
        ge=0,
        le=300,
        description="excess loss of the LoS link; default: the preset's (0 dB for `paper`)",
        json_schema_extra={"unit": "dB"},
    )
    eta_nlos_db: float | None = Field(
        None,
        ge=0,
        le=300,
        description="excess loss of the NLoS link; default: the preset's (0 dB for `paper`)",
        json_schema_extra={"unit": "dB"},
    )
    beta0_db: float = Field(
        -50.0,
        ge=-300,
        le=300,
        description="channel gain beta0 at the reference distance of 1 m",
        json_schema_extra={"unit": "dB"},
    )
    noise_dbm: float = Field(
        -100.0,
        ge=-300,
        le=300,
        description="noise power sigma^2 of every user's band (eq. 8)",
        json_schema_extra={"unit": "dBm"},
    )
    fading: FadingName = Field(
        "rayleigh",
        description="small-scale fading |h_hat|^2, i.i.d. over users and slots: Exp(1), Rician with "
        "`rician_k_db`, or none",
    )
    rician_k_db: float = Field(
        10.0,
        ge=-100,
        le=100,
        description="Rician K factor (used with `fading: rician` only)",
        json_schema_extra={"unit": "dB"},
    )

    @model_validator(mode="after")
    def _fill_preset(self) -> Channel:
        for key, value in PRESETS[self.preset].items():
            if getattr(self, key) is None:
                object.__setattr__(self, key, value)
        return self


class VLM(_Model):
    profile: str = Field(
        "llava-hr-paper",
        description="VLM lookup table: `llava-hr-paper`, `llava-hr-table1`, or a YAML/CSV file (columns side, "
        "accuracy, tokens_per_s, payload_bytes; relative to the scenario file)",
    )
    output_tokens: float = Field(
        10.0,
        gt=0,
        le=1e9,
        description="expected answer length E[|A_pred|] that sets T_proc = E[|A_pred|] / v(r) (eq. 17)",
        json_schema_extra={"unit": "tokens"},
    )
    compression_ratio: float = Field(
        1.0,
        ge=1,
        le=1e6,
        description="the image is sent compressed, payload_bytes / compression_ratio bytes (1: the raw 24-bit RGB "
        "image; docs/model.md#23-uplink-iii-c-uplink-transmission-time)",
    )


class Objective(_Model):
    zeta: float = Field(
        0.0,
        ge=0,
        description="weight zeta of the sum of transmit powers in the objective max_n T_total_n + zeta sum_n P_n "
        "(eq. 21)",
        json_schema_extra={"unit": "s/W"},
    )
    resources: Literal["start", "path"] = Field(
        "start",
        description="(r, P) fixed at the UAV start pose (the paper, §IV) or chosen for the path flown "
        "(docs/beyond-the-paper.md#path-aware-arpo-the-objective-bound-and-sweeps-beyond-the-paper)",
    )


class User(_Model):
    position: tuple[float, float, float] = Field(
        description="user position (x, y, h), inside the area and below h_min; required for fixed layouts, "
        "ignored in `user_defaults`",
        json_schema_extra={"unit": "m"},
    )
    queries: int = Field(
        1,
        ge=1,
        le=1_000_000,
        description="M_n, images (queries) the user uploads; M_n > 1 marks a high-demand user in plots",
    )
    min_accuracy: float = Field(
        0.60,
        ge=0,
        le=1,
        description="A_n^min, the least VLM accuracy the user accepts (C1); must be reached by some resolution of"
        " the profile",
    )
    bandwidth_hz: float = Field(
        1.0e6, gt=0, le=1e15, description="B_n, the user's own uplink band (eq. 9)", json_schema_extra={"unit": "Hz"}
    )
    max_power_w: float = Field(
        0.1, gt=0, le=1e6, description="P_n^max, the user's transmit power cap (C5)", json_schema_extra={"unit": "W"}
    )
    downlink_s: float = Field(
        0.1,
        ge=0,
        le=1e6,
        description="T_down, the constant time to send the answer back (eq. 18)",
        json_schema_extra={"unit": "s"},
    )


HIGH_DEMAND = {"queries": 2, "min_accuracy": 0.67}
LOW_DEMAND = {"queries": 1, "min_accuracy": 0.60}


class Scenario(_Model):
    """One LAENet scenario (docs/scenario.md). Exactly one of ``users``, ``batches`` or ``layout: random``."""

    name: str = Field("scenario", description="label used in tables, plots and reports")
    area: Area = Field(Area(), description="service area, see `area`")
    uav: UAV = Field(UAV(), description="UAV start pose and flight limits, see `uav`")
    uavs: tuple[FleetUAV, ...] | None = Field(
        None,
        max_length=MAX_UAVS,
        description="a fleet of K UAVs (see `uavs[k]`), each field defaulting to `uav`'s; without it the fleet is "
        "the single `uav` (docs/fleets.md#fleet-k-uavs-beyond-the-paper)",
    )
    min_separation_m: float = Field(
        10.0,
        ge=0,
        le=1e5,
        description="least 3-D distance between two UAVs; every pair closer after a slot's move counts one "
        "separation violation",
        json_schema_extra={"unit": "m"},
    )
    separation_penalty: float = Field(
        1.0,
        ge=0,
        le=1e9,
        description="what the built-in rewards subtract per separation violation (the reward context carries it)",
        json_schema_extra={"unit": "reward / violation"},
    )
    association: Literal["kmeans", "nearest"] | tuple[int, ...] = Field(
        "kmeans",
        description="which UAV serves each user for the whole session: `kmeans` (demand-weighted k-means, clusters "
        "matched to the nearest starts), `nearest` (the UAV nearest at the start) or a list of UAV "
        "indices, one per user (fixed layouts)",
    )
    slot_s: float = Field(
        1.0, gt=0, le=1e4, description="slot length alpha (eqs. 2, 10-11)", json_schema_extra={"unit": "s"}
    )
    horizon_slots: int = Field(
        50,
        ge=1,
        le=100_000,
        description="T, slots per episode; data left after T is charged at the ergodic rate of the final position",
        json_schema_extra={"unit": "slots"},
    )
    channel: Channel = Field(Channel(), description="air-to-ground channel, see `channel`")
    vlm: VLM = Field(VLM(), description="onboard VLM, see `vlm`")
    objective: Objective = Field(Objective(), description="objective weights, see `objective`")
    users: tuple[User, ...] | None = Field(
        None,
        max_length=MAX_USERS,
        description="fixed layout: the list of users (see `users[i]`); one of `users`, `batches`, `layout: random`",
    )
    batches: tuple[tuple[User, ...], ...] | None = Field(
        None,
        max_length=MAX_USERS,
        description="multi-round layout: a list of user lists of equal size, served in turn, each from the last "
        "position",
    )
    layout: Literal["fixed", "random"] = Field(
        "fixed", description="`random`: new users drawn uniformly in the area for every episode (needs `num_users`)"
    )
    num_users: int | None = Field(None, ge=1, le=MAX_USERS, description="users per episode of `layout: random`")
    high_demand_fraction: float = Field(
        0.5,
        ge=0,
        le=1,
        description="`layout: random`: the first round(fraction * num_users) users are high-demand (2 queries, "
        "accuracy 0.67), the others low-demand (1 query, 0.60)",
    )
    user_defaults: User | None = Field(
        None,
        description="`layout: random`: bandwidth_hz, max_power_w and downlink_s of every drawn user (a full "
        "`users[i]` entry; `position` is ignored, give [0, 0, 0])",
    )

    @field_validator("association", mode="before")
    @classmethod
    def _association_kind(cls, v: object) -> object:
        if isinstance(v, str) and v not in ASSOCIATIONS:
            raise ValueError(
                f"must be {' or '.join(ASSOCIATIONS)} or a list of UAV indices, got {v!r}"
                f"{did_you_mean(v, ASSOCIATIONS)}"
            )
        if isinstance(v, (list, tuple)) and not all(isinstance(k, int) and not isinstance(k, bool) for k in v):
            raise ValueError(f"a list of UAV indices must hold integers only, got {list(v)}")
        if not isinstance(v, (str, list, tuple)):
            raise ValueError(f"must be {' or '.join(ASSOCIATIONS)} or a list of UAV indices, got {v!r}")
        return v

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
                if len(batch) > MAX_USERS:
                    raise ValueError(f"batch {i} has {len(batch)} users, at most {MAX_USERS} are supported")
            sizes = sorted({len(batch) for batch in self.batches})
            if len(sizes) > 1:
                raise ValueError(f"every batch needs the same number of users, got sizes {sizes}")
        if self.layout == "random" and self.num_users is None:
            raise ValueError("'layout: random' needs 'num_users'")
        if self.uavs is None and not self.area.contains(self.uav.start[0], self.uav.start[1]):
            raise ValueError(f"UAV start {list(self.uav.start[:2])} is outside the area")
        fleet_problems = _fleet_problems(self)
        if fleet_problems:
            raise ValueError("\n".join(fleet_problems))
        outside = _users_outside(self)
        if outside:
            raise ValueError("\n".join(outside))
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
    def fleet(self) -> tuple[UAV, ...]:
        """The K UAVs: ``uavs:`` with every omitted field taken from ``uav:``, or the single ``uav:``."""
        if self.uavs is None:
            return (self.uav,)
        base = self.uav.model_dump()
        return tuple(UAV.model_validate({**base, **entry.model_dump(exclude_none=True)}) for entry in self.uavs)

    @property
    def num_uavs(self) -> int:
        return 1 if self.uavs is None else len(self.uavs)

    @property
    def num_users_per_episode(self) -> int:
        if self.layout == "random":
            assert self.num_users is not None
            return self.num_users
        return len(self.fixed_user_sets[0])  # every batch has as many users (checked on validation)

    def profile(self) -> VLMProfile:
        return load_profile(self.vlm.profile).compressed(self.vlm.compression_ratio)

    def with_updates(self, **changes: object) -> Scenario:
        """A validated copy with top-level fields replaced (e.g. ``objective=Objective(zeta=100)``)."""
        data = self.model_dump()
        for key, value in changes.items():
            data[key] = value.model_dump() if isinstance(value, BaseModel) else value
        return Scenario.model_validate(data)

    def with_resources(self, resources: str) -> Scenario:
        """A copy with ``objective.resources`` set (``self`` when it already has it, so cache keys stay)."""
        if self.objective.resources == resources:
            return self
        return self.with_updates(objective={**self.objective.model_dump(), "resources": resources})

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

        layout = random_layout(self, torch.tensor([seed]))
        fields = ("queries", "min_accuracy", "bandwidth_hz", "max_power_w", "downlink_s")
        return tuple(
            User(position=tuple(layout["position"][0, n].tolist()), **{f: layout[f][0, n].item() for f in fields})
            for n in range(layout["position"].shape[1])
        )


def random_layout(scenario: Scenario, seeds: torch.Tensor) -> dict[str, np.ndarray]:
    """Users of ``layout: random`` episodes (docs/scenario.md): uniform in the area, the first
    ``round(high_demand_fraction * N)`` high-demand; fields ``(k, N)``, positions ``(k, N, 3)``."""
    import torch  # here, not above: laenet solve and scenario checks run without torch

    from laenet.model import streams

    assert scenario.num_users is not None
    n = scenario.num_users
    index = torch.arange(n)[None, :]
    seeds = seeds.cpu()[:, None]
    ux = streams.uniform(seeds, streams.LAYOUT, 2 * index).numpy()
    uy = streams.uniform(seeds, streams.LAYOUT, 2 * index + 1).numpy()
    (x0, x1), (y0, y1) = scenario.area.x, scenario.area.y
    position = np.stack([x0 + (x1 - x0) * ux, y0 + (y1 - y0) * uy, np.zeros_like(ux)], axis=-1)
    defaults = scenario.user_defaults or User(position=(0.0, 0.0, 0.0))
    n_high = int(round(scenario.high_demand_fraction * n))
    high = np.arange(n) < n_high
    k = position.shape[0]
    full = {
        name: np.full((k, n), float(getattr(defaults, name))) for name in ("bandwidth_hz", "max_power_w", "downlink_s")
    }
    full["queries"] = np.broadcast_to(np.where(high, HIGH_DEMAND["queries"], LOW_DEMAND["queries"]), (k, n)) * 1.0
    full["min_accuracy"] = (
        np.broadcast_to(np.where(high, HIGH_DEMAND["min_accuracy"], LOW_DEMAND["min_accuracy"]), (k, n)) * 1.0
    )
    full["position"] = position
    return full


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
    hint = did_you_mean(name, builtin_scenarios()) if len(path.parts) == 1 else ""
    raise ScenarioError(f"{spec}: file not found{hint} (built-in scenarios: {', '.join(builtin_scenarios())})")


def parse_scenario(data: object, source: str) -> Scenario:
    """Validate a scenario mapping; every problem becomes one line of a ScenarioError naming ``source``."""
    if not isinstance(data, dict):
        raise ScenarioError(f"{source}: the file must hold a mapping of scenario fields, got {type(data).__name__}")
    try:
        scenario = Scenario.model_validate(data)
    except ValidationError as exc:
        lines = [line for err in exc.errors() for line in describe_error(err, Scenario).splitlines()]
        raise ScenarioError("\n".join(f"{source}: {line}" for line in lines)) from None
    try:
        profile = scenario.profile()
    except LaenetError as exc:
        raise ScenarioError("\n".join(f"{source}: vlm.profile: {line}" for line in str(exc).splitlines())) from None
    problems = _unreachable_accuracy(scenario, profile)
    if problems:
        raise ScenarioError("\n".join(f"{source}: {problem}" for problem in problems))
    return scenario


def _user_paths(scenario: Scenario) -> list[tuple[str, User]]:
    """Every fixed user with its field path (``users[i]`` or ``batches[b][i]``)."""
    if scenario.users is not None:
        return [(f"users[{i}]", user) for i, user in enumerate(scenario.users)]
    return [
        (f"batches[{b}][{i}]", user) for b, users in enumerate(scenario.batches or ()) for i, user in enumerate(users)
    ]


def _fleet_problems(scenario: Scenario) -> list[str]:
    """``uavs[k]`` that are not valid UAVs or start outside the area, and association lists that do not fit."""
    if scenario.uavs is None:
        fleet_size = 1
    else:
        fleet_size = len(scenario.uavs)
        if fleet_size == 0:
            return ["'uavs' is empty: a fleet needs at least one UAV"]
    problems = []
    base = scenario.uav.model_dump()
    for k, entry in enumerate(scenario.uavs or ()):
        try:
            uav = UAV.model_validate({**base, **entry.model_dump(exclude_none=True)})
        except ValidationError as exc:
            problems += [f"uavs[{k}]: {str(err['msg']).removeprefix('Value error, ')}" for err in exc.errors()]
            continue
        if not scenario.area.contains(uav.start[0], uav.start[1]):
            problems.append(
                f"uavs[{k}].start: ({uav.start[0]:g}, {uav.start[1]:g}) is outside the area "
                f"x {list(scenario.area.x)}, y {list(scenario.area.y)}"
            )
    if isinstance(scenario.association, tuple):
        if scenario.layout == "random":
            problems.append(
                "association: a list of UAV indices needs a fixed layout ('users' or 'batches'), not 'layout: random'"
            )
        elif len(scenario.association) != len(scenario.fixed_user_sets[0]):
            problems.append(
                f"association: {len(scenario.association)} UAV indices for "
                f"{len(scenario.fixed_user_sets[0])} users per episode (one index per user)"
            )
        bad = [k for k in scenario.association if not 0 <= k < fleet_size]
        if bad:
            problems.append(
                f"association: UAV index {bad[0]} is out of range for a fleet of {fleet_size} "
                f"(indices 0 to {fleet_size - 1})"
            )
    return problems


def _users_outside(scenario: Scenario) -> list[str]:
    """Users outside the area, or not between the ground and the fleet's lowest altitude."""
    h_min = min(uav.altitude[0] for uav in scenario.fleet)
    problems = []
    for where, user in _user_paths(scenario):
        x, y, z = user.position
        if not scenario.area.contains(x, y):
            problems.append(
                f"{where}.position: ({x:g}, {y:g}) is outside the area x {list(scenario.area.x)}, "
                f"y {list(scenario.area.y)}"
            )
        if not 0 <= z < h_min:
            problems.append(
                f"{where}.position: height {z:g} m must be >= 0 and below the UAV's lowest altitude {h_min:g} m"
            )
    return problems


def _unreachable_accuracy(scenario: Scenario, profile: VLMProfile) -> list[str]:
    best = float(profile.accuracy.max())
    problems = [
        f"{where}.min_accuracy: {user.min_accuracy} is not reached by any resolution (best accuracy of "
        f"profile '{scenario.vlm.profile}' is {best:.4f})"
        for where, user in _user_paths(scenario)
        if user.min_accuracy > best + 1e-12
    ]
    if scenario.layout == "random" and max(HIGH_DEMAND["min_accuracy"], LOW_DEMAND["min_accuracy"]) > best:
        problems.append(f"vlm.profile: random layouts need accuracy 0.67, profile reaches {best:.4f}")
    return problems


def load_scenario(spec: str | Path) -> Scenario:
    """Load and validate a scenario file (a path or a built-in name such as ``dist-i``)."""
    path = resolve_scenario_path(spec)
    try:
        data = parse_yaml(read_text_file(path, str(spec)), str(spec))
    except ScenarioError:
        raise
    except LaenetError as exc:
        raise ScenarioError(str(exc)) from None
    if isinstance(data, dict) and isinstance(data.get("vlm"), dict):
        profile = data["vlm"].get("profile")
        if isinstance(profile, str) and profile.endswith((".yaml", ".yml", ".csv")):
            data["vlm"] = {**data["vlm"], "profile": str((path.parent / profile).resolve())}
    return parse_scenario(data, str(spec))
