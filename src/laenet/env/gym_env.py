"""Gymnasium view of the trajectory MDP (§V-C, docs/mdp.md#trajectory-mdp-and-environment): one episode at a time.

:class:`UAVInferenceEnv` is :class:`laenet.env.core.BatchedUAVEnv` with one env, numpy in and out.  The
core resets an episode as soon as it ends; this wrapper returns the terminal observation of the finished
episode (``StepOutput.final_obs``) and hands out the core's already started next episode on the next
``reset()``.  Episode seeds: ``reset(seed=s)`` plays the episode with seed ``s`` (the episode that env ``i``
of a batched run with seed ``s - i`` plays first), a plain ``reset()`` the next one, ``s + 1``.

``laenet/UAVInference-v0`` is registered by ``import laenet.env`` (:func:`laenet.env.register_envs`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import torch
from gymnasium import spaces

from laenet import ENV_ID
from laenet.env.core import BatchedUAVEnv, ResourceMode, StepOutput
from laenet.env.observation import FEATURES_PER_USER, GAIN_FEATURE_BOUND
from laenet.errors import LaenetError
from laenet.model.rewards import RewardFn, load_reward
from laenet.model.scenario import Scenario, load_scenario

SEED_BOUND = 2**31
EPISODE_KEYS = ("latency_s", "unfinished", "sum_power_w", "objective", "length", "episode_seed")
# bounds of the features of one user in the observation (in the order of :func:`observation_space`)
USER_FEATURES_LOW = [-1.0, -1.0, -1.0, 0.0, 0.0, -GAIN_FEATURE_BOUND, 0.0]
USER_FEATURES_HIGH = [1.0, 1.0, 1.0, 1.0, 1.0, GAIN_FEATURE_BOUND, 1.0]
assert len(USER_FEATURES_LOW) == len(USER_FEATURES_HIGH) == FEATURES_PER_USER


def resolve_scenario(scenario: str | Path | Scenario, fading: str | None = None) -> Scenario:
    """A scenario from a path, a built-in name or a :class:`Scenario`, optionally with another fading model."""
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    if fading is not None:
        sc = sc.with_updates(channel={**sc.channel.model_dump(), "fading": fading})
    return sc


def require_single_uav(scenario: Scenario, adapter: str) -> Scenario:
    """``scenario`` if it has one UAV; a fleet is refused with a pointer to the multi-agent adapter."""
    if scenario.num_uavs > 1:
        raise LaenetError(
            f"{scenario.name}: {adapter} drives one UAV, the scenario has a fleet of "
            f"{scenario.num_uavs}; use the PettingZoo adapter "
            "laenet.env.pettingzoo.parallel_env(scenario=...)"
        )
    return scenario


def resolve_reward(reward: str | RewardFn | None) -> RewardFn | None:
    """A reward function from a built-in name, ``FILE.py:FUNC`` or a callable (docs/llara.md#rewards-v-c-eq-44)."""
    return load_reward(reward) if isinstance(reward, str) else reward


def observation_space(env: BatchedUAVEnv) -> spaces.Box:
    """docs/mdp.md#trajectory-mdp-and-environment observation: per user the UAV-user offset over the area size
    and ``h_max`` (in [-1, 1]: both lie in the area, the users below the UAV), ``r_n / (J - 1)`` and
    ``P_n / P_n^max`` (in [0, 1]), the gain feature (clipped to +-:data:`GAIN_FEATURE_BOUND`), ``d_n / D_n`` (in
    [0, 1]); then ``t / T`` (in [0, 1])."""
    low = np.array(USER_FEATURES_LOW * env.num_users + [0.0], dtype=np.float32)
    high = np.array(USER_FEATURES_HIGH * env.num_users + [1.0], dtype=np.float32)
    return spaces.Box(low, high, dtype=np.float32)


def action_space() -> spaces.Box:
    """docs/mdp.md#trajectory-mdp-and-environment action ``a in [-1, 1]^3`` (values outside are clipped by the
    environment)."""
    return spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)


def step_info(env: BatchedUAVEnv, out: StepOutput) -> dict[str, np.ndarray]:
    """Per-env numpy arrays describing the slot just played (docs/mdp.md#trajectory-mdp-and-environment); ``ended``
    flags the envs whose
    episode ended in it.

    Per user ``(E, N)``: ``finished``, ``backlog_bits`` (``d_n[t+1]``), ``uplink_s`` and ``total_s``: ``T_up``
    and ``T_total = T_up + T_proc + T_down`` of the users done uploading, and for the users still uploading
    the time spent so far (``alpha (t+1)``, so ``total_s`` is a lower bound); in an env whose episode ended
    they are final (docs/model.md#23-uplink-iii-c-uplink-transmission-time's rule for users not done by the horizon
    included).  Per env ``(E,)``: ``slot``,
    the reward components ``reward_<name>`` and the episode keys (0 unless ``ended``): ``latency_s``
    (``max_n T_total_n``), ``unfinished``, ``sum_power_w``, ``objective``, ``length``, ``episode_seed``.
    """
    ctx, e = out.ctx, env.num_envs
    uplink = env.elapsed.clone()
    total = uplink + env.processing + env.downlink
    episode = {
        key: torch.zeros(
            e, dtype=env.dtype if key in ("latency_s", "sum_power_w", "objective") else torch.int64, device=env.device
        )
        for key in EPISODE_KEYS
    }
    if out.episodes is not None:
        ep, rows = out.episodes, out.episodes.env_index
        uplink[rows], total[rows] = ep.uplink_s, ep.total_s
        for key, value in (
            ("latency_s", ep.latency_s),
            ("unfinished", ep.unfinished),
            ("sum_power_w", ep.sum_power_w),
            ("objective", ep.objective),
            ("length", ep.length),
            ("episode_seed", ep.seed),
        ):
            episode[key][rows] = value
    arrays = {
        "slot": ctx.slot,
        "uplink_s": uplink,
        "total_s": total,
        "finished": ctx.finished,
        "backlog_bits": ctx.backlog_after,
        "ended": out.terminated | out.truncated,
        **episode,
        **{f"reward_{name}": value for name, value in out.components.items()},
    }
    return {key: value.detach().cpu().numpy() for key, value in arrays.items()}


def row_info(arrays: dict[str, np.ndarray], row: int) -> dict[str, Any]:
    """The info dict of one env: every array's row, the episode keys only if its episode ended."""
    ended = bool(arrays["ended"][row])
    info: dict[str, Any] = {}
    for key, value in arrays.items():
        if key == "ended" or (key in EPISODE_KEYS and not ended):
            continue
        item = value[row]
        info[key] = item.item() if item.ndim == 0 else item
    return info


class UAVInferenceEnv(gymnasium.Env[np.ndarray, np.ndarray]):
    """The trajectory MDP of one scenario as a Gymnasium environment.

    ``scenario``: a path, a built-in name (``dist-i``, ...) or a :class:`Scenario`; ``reward``: a built-in
    reward name, ``FILE.py:FUNC`` or a callable (default ``bottleneck``); ``fading`` overrides the
    scenario's fading model; ``resources``: ``"arpo"`` or ``"random"`` (RP's ``(r, P)``,
    docs/mdp.md#policies-and-the-evaluator).
    ``render_mode="ansi"`` describes the slot in text, ``"rgb_array"`` draws the trajectory so far.
    """

    metadata = {"render_modes": ["ansi", "rgb_array"], "render_fps": 4}

    def __init__(
        self,
        scenario: str | Path | Scenario = "dist-i",
        reward: str | RewardFn | None = "bottleneck",
        fading: str | None = None,
        render_mode: str | None = None,
        resources: ResourceMode = "arpo",
        device: str = "cpu",
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.scenario = require_single_uav(resolve_scenario(scenario, fading), "the Gymnasium environment")
        self.render_mode = render_mode
        self.core = BatchedUAVEnv(
            self.scenario, 1, resources=resources, reward_fn=resolve_reward(reward), device=device
        )
        self.observation_space = observation_space(self.core)
        self.action_space = action_space()
        self._next_obs: np.ndarray | None = None  # first observation of the episode the core has started
        self._episode_seed: int | None = None
        self._ended = False
        self._path: list[np.ndarray] = []

    @property
    def episode_seed(self) -> int | None:
        """Seed of the episode being played (fading, random layout, RP's resources)."""
        return self._episode_seed

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Episode ``seed``, else the episode after the last one (a random first seed if none was given)."""
        super().reset(seed=seed)
        if seed is not None:
            obs = self._reset_core(seed)
        elif self._episode_seed is None:
            obs = self._reset_core(int(self.np_random.integers(SEED_BOUND)))
        elif self._next_obs is not None:  # the core began the next episode (or batch) when the last one ended
            obs, self._episode_seed = self._next_obs, int(self.core.seed[0])
        else:
            obs = self._reset_core(self._episode_seed + 1)
        self._next_obs, self._ended = None, False
        self._path = [self.core.pos[0].cpu().numpy()]
        return obs, {"episode_seed": self._episode_seed, "batch_index": int(self.core.batch[0])}

    def _reset_core(self, seed: int) -> np.ndarray:
        self._episode_seed = seed
        return self.core.reset(seed=seed)[0].cpu().numpy()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """One slot (docs/mdp.md#trajectory-mdp-and-environment); the info carries :func:`step_info`'s keys, the
        episode keys when it ends."""
        if self._episode_seed is None or self._ended:
            raise gymnasium.error.ResetNeeded("call reset() before step() and after an episode ends")
        out = self.core.step(torch.as_tensor(np.asarray(action, dtype=np.float64).reshape(1, 3)))
        terminated, truncated = bool(out.terminated[0]), bool(out.truncated[0])
        info = row_info(step_info(self.core, out), 0)
        self._path.append(out.ctx.uav_after[0].cpu().numpy())
        if terminated or truncated:
            self._ended, self._next_obs = True, out.obs[0].cpu().numpy()
        return out.final_obs[0].cpu().numpy(), float(out.reward[0]), terminated, truncated, info

    def render(self) -> str | np.ndarray | None:
        if self.render_mode == "ansi":
            x, y, z = self._path[-1] if self._path else self.core.pos[0].tolist()
            backlog = ", ".join(f"{b / 1e6:.2f}" for b in self.core.backlog[0].tolist())
            return f"slot {int(self.core.t[0])}: UAV at ({x:.1f}, {y:.1f}, {z:.1f}) m, backlog [{backlog}] Mbit"
        if self.render_mode == "rgb_array":
            return self._draw()
        return None

    def _draw(self) -> np.ndarray:
        """Top view of the episode so far, drawn like ``laenet evaluate --plot``."""
        import matplotlib

        matplotlib.use("Agg")
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        from laenet.env.drawing import draw_layout, draw_path

        fig = Figure(figsize=(5, 5), dpi=80)
        canvas = FigureCanvasAgg(fig)
        ax = fig.add_subplot()
        assert self._episode_seed is not None
        for users in self.scenario.fixed_user_sets or [self.scenario.episode_users(self._episode_seed)]:
            draw_layout(ax, users, self.scenario.area, self.scenario.uav.start)
        draw_path(ax, np.array(self._path), label="UAV", color="k")
        handles, labels = ax.get_legend_handles_labels()
        unique = dict(zip(labels, handles))
        ax.legend(unique.values(), unique.keys(), fontsize=7, loc="best")
        ax.set_title(f"{self.scenario.name}: slot {len(self._path) - 1}", fontsize=9)
        fig.tight_layout()
        canvas.draw()
        return np.asarray(canvas.buffer_rgba())[..., :3].copy()


__all__ = ["ENV_ID", "UAVInferenceEnv"]
