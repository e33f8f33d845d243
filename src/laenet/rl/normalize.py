"""Observation normalisation and reward scaling by running statistics (as Gymnasium's ``NormalizeObservation``
and ``NormalizeReward`` wrappers), optionally for each member of a population: ``members=P`` gives every
statistic a leading member axis, and member m's statistics see member m's rows only."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch


def variance(x: torch.Tensor, dim: int, unbiased: bool = True) -> torch.Tensor:
    """The variance along ``dim`` in two passes (the mean, then the mean square deviation).  ``torch.var``'s
    rounding of one row depends on how many rows it reduces at once; a mean's does not, so each member's
    variance is the same whatever the other members (docs/llara.md#a-population-trained-at-once)."""
    deviation = x - x.mean(dim=dim, keepdim=True)
    return deviation.square().sum(dim=dim) / (x.shape[dim] - unbiased)


class RunningMeanStd:
    """Running mean and variance of a stream of batches (parallel Welford, as Gymnasium's wrappers).

    Without ``members`` a batch is ``(B, *shape)``; with ``members=P`` it is ``(P, B, *shape)`` and member m's
    mean, variance and count fold in the rows ``x[m]`` only (the count is then a tensor, one per member).
    """

    def __init__(self, shape: tuple[int, ...], device: torch.device, members: int | None = None) -> None:
        lead = () if members is None else (members,)
        self.mean = torch.zeros(lead + shape, dtype=torch.float64, device=device)
        self.var = torch.ones(lead + shape, dtype=torch.float64, device=device)
        self.members = members
        self.count: float | torch.Tensor = (
            1e-4
            if members is None
            else torch.full((members,) + (1,) * len(shape), 1e-4, dtype=torch.float64, device=device)
        )

    def update(self, x: torch.Tensor) -> None:
        """Fold in a batch ``(B, *shape)`` (``(P, B, *shape)`` with members)."""
        x = x.to(torch.float64)
        dim = 0 if self.members is None else 1
        batch_mean, batch_var, batch_count = x.mean(dim=dim), variance(x, dim, unbiased=False), x.shape[dim]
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
        count = state["count"]
        self.count = (
            float(count)
            if self.members is None
            else torch.as_tensor(count, dtype=torch.float64, device=self.mean.device).clone()
        )

    def member_state(self, member: int) -> dict[str, Any]:
        """Member ``member``'s statistics as the :meth:`state_dict` of an instance without members."""
        assert isinstance(self.count, torch.Tensor)
        return {"mean": self.mean[member].clone(), "var": self.var[member].clone(), "count": float(self.count[member])}

    def load_member_states(self, states: Sequence[Mapping[str, Any]]) -> None:
        """Stack the :meth:`member_state` of every member (the inverse)."""
        assert isinstance(self.count, torch.Tensor)
        self.mean = torch.stack([s["mean"] for s in states]).to(self.mean.device)
        self.var = torch.stack([s["var"] for s in states]).to(self.var.device)
        counts = [float(s["count"]) for s in states]
        self.count = torch.tensor(counts, dtype=torch.float64, device=self.mean.device).view(self.count.shape)


def normalize_obs(obs: torch.Tensor, rms: RunningMeanStd | None, clip: float) -> torch.Tensor:
    """``clip((obs - mean) / sqrt(var + 1e-8))`` in float32; the identity without statistics.  With members, ``obs``
    is ``(P, B, *shape)``."""
    if rms is None:
        return obs
    mean, var = (rms.mean, rms.var) if rms.members is None else (rms.mean[:, None], rms.var[:, None])
    scaled = (obs.to(torch.float64) - mean) / torch.sqrt(var + 1e-8)
    return scaled.clamp(-clip, clip).to(torch.float32)


class RewardScaler:
    """Divide rewards by the running std of the discounted return (Gymnasium's ``NormalizeReward``).

    ``shape`` is the rewards' shape, ``(E,)`` or ``(E, W)`` (W reward columns); with ``members=P`` it is
    ``(P, E)`` or ``(P, E, W)`` and each member has its own scale."""

    def __init__(
        self, shape: int | tuple[int, ...], gamma: float, clip: float, device: torch.device, members: int | None = None
    ) -> None:
        self.gamma = gamma
        self.clip = clip
        self.members = members
        self.returns = torch.zeros(shape, dtype=torch.float64, device=device)
        self.rms = RunningMeanStd((), device, members)  # one scale for every column (of a member)

    def __call__(self, reward: torch.Tensor, done: torch.Tensor) -> torch.Tensor:
        """Scale one step's rewards; the discounted return restarts where an episode ended (``done``: the
        rewards' shape without the columns)."""
        self.returns = self.returns * self.gamma + reward.to(torch.float64)
        self.rms.update(self.returns.reshape(-1) if self.members is None else self.returns.reshape(self.members, -1))
        ended = done if self.returns.ndim == done.ndim else done[..., None]
        self.returns = torch.where(ended, torch.zeros_like(self.returns), self.returns)
        var = self.rms.var if self.members is None else self.rms.var.view(-1, *(1,) * (reward.ndim - 1))
        return (reward.to(torch.float64) / torch.sqrt(var + 1e-8)).clamp(-self.clip, self.clip)

    def state_dict(self) -> dict[str, Any]:
        return {"returns": self.returns.clone(), "rms": self.rms.state_dict()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.returns = state["returns"].to(self.returns.device)
        self.rms.load_state_dict(state["rms"])

    def member_state(self, member: int) -> dict[str, Any]:
        return {"returns": self.returns[member].clone(), "rms": self.rms.member_state(member)}

    def load_member_states(self, states: Sequence[Mapping[str, Any]]) -> None:
        self.returns = torch.stack([s["returns"] for s in states]).to(self.returns.device)
        self.rms.load_member_states([s["rms"] for s in states])
