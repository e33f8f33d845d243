"""Observation normalisation and reward scaling by running statistics (as Gymnasium's ``NormalizeObservation``
and ``NormalizeReward`` wrappers)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch


class RunningMeanStd:
    """Running mean and variance of a stream of batches (parallel Welford, as Gymnasium's wrappers)."""

    def __init__(self, shape: tuple[int, ...], device: torch.device) -> None:
        self.mean = torch.zeros(shape, dtype=torch.float64, device=device)
        self.var = torch.ones(shape, dtype=torch.float64, device=device)
        self.count = 1e-4

    def update(self, x: torch.Tensor) -> None:
        """Fold in a batch ``(B, *shape)``."""
        x = x.to(torch.float64)
        batch_mean, batch_var, batch_count = x.mean(dim=0), x.var(dim=0, unbiased=False), x.shape[0]
        delta = batch_mean - self.mean
        total = self.count + batch_count
        self.mean = self.mean + delta * batch_count / total
        m2 = self.var * self.count + batch_var * batch_count + delta.square() * self.count * batch_count / total
        self.var = m2 / total
        self.count = total

    def state_dict(self) -> dict[str, Any]:
        return {"mean": self.mean.clone(), "var": self.var.clone(), "count": self.count}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.mean = state["mean"].to(self.mean.device)
        self.var = state["var"].to(self.var.device)
        self.count = float(state["count"])


def normalize_obs(obs: torch.Tensor, rms: RunningMeanStd | None, clip: float) -> torch.Tensor:
    """``clip((obs - mean) / sqrt(var + 1e-8))`` in float32; the identity without statistics."""
    if rms is None:
        return obs
    scaled = (obs.to(torch.float64) - rms.mean) / torch.sqrt(rms.var + 1e-8)
    return scaled.clamp(-clip, clip).to(torch.float32)


class RewardScaler:
    """Divide rewards by the running std of the discounted return (Gymnasium's ``NormalizeReward``)."""

    def __init__(self, shape: int | tuple[int, ...], gamma: float, clip: float, device: torch.device) -> None:
        self.gamma = gamma
        self.clip = clip
        self.returns = torch.zeros(shape, dtype=torch.float64, device=device)  # (E,) or (E, W) reward columns
        self.rms = RunningMeanStd((), device)  # one scale for every column

    def __call__(self, reward: torch.Tensor, done: torch.Tensor) -> torch.Tensor:
        """Scale one step's rewards; the discounted return restarts where an episode ended (``done`` (E,))."""
        self.returns = self.returns * self.gamma + reward.to(torch.float64)
        self.rms.update(self.returns.reshape(-1))
        ended = done if self.returns.ndim == 1 else done[:, None]
        self.returns = torch.where(ended, torch.zeros_like(self.returns), self.returns)
        return (reward.to(torch.float64) / torch.sqrt(self.rms.var + 1e-8)).clamp(-self.clip, self.clip)

    def state_dict(self) -> dict[str, Any]:
        return {"returns": self.returns.clone(), "rms": self.rms.state_dict()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.returns = state["returns"].to(self.returns.device)
        self.rms.load_state_dict(state["rms"])
