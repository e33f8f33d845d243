"""The actor-critic networks: tanh MLPs with CleanRL's orthogonal init (:func:`mlp`) and :class:`Agent`, a
Gaussian actor with a state-independent log-std and a separate critic."""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import nn
from torch.distributions import Normal

LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))  # the constants of torch.distributions.Normal
ENTROPY_CONSTANT = 0.5 + 0.5 * math.log(2 * math.pi)


def layer_init(layer: nn.Linear, std: float, generator: torch.Generator) -> nn.Linear:
    """Orthogonal weights with gain ``std`` and zero bias (CleanRL's ``layer_init``)."""
    nn.init.orthogonal_(layer.weight, std, generator=generator)
    nn.init.zeros_(layer.bias)
    return layer


def mlp(
    in_dim: int, hidden: int, out_dim: int, out_std: float, generator: torch.Generator, hidden_layers: int = 2
) -> nn.Sequential:
    """``in -> hidden -> ... -> hidden -> out`` with ``hidden_layers`` tanh layers, orthogonal init (sqrt(2)
    hidden, ``out_std`` output), the layers initialised in order from ``generator``."""
    gain = math.sqrt(2.0)
    layers: list[nn.Module] = []
    for width in [in_dim] + [hidden] * (hidden_layers - 1):
        layers += [layer_init(nn.Linear(width, hidden), gain, generator), nn.Tanh()]
    return nn.Sequential(*layers, layer_init(nn.Linear(hidden, out_dim), out_std, generator))


def mlp_layers(net: nn.Sequential) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """The ``(weight, bias)`` of every :class:`~torch.nn.Linear` layer of an :func:`mlp`, input first."""
    return [(layer.weight, layer.bias) for layer in net if isinstance(layer, nn.Linear)]


def linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """``x W^T + b``: rows ``(B, in)`` with ``weight`` ``(out, in)``, or, with a member axis, rows ``(P, B, in)``
    with ``weight`` ``(P, out, in)`` (one batched matrix product for P networks).  Each member's rows come out
    bit for bit the same whatever the other members where every member's block of ``x`` starts 16-byte aligned
    (``B * in`` a multiple of 4 floats, as at the trainer's sizes; ``tests/test_population.py``): MKL's products
    round by the alignment of their operands (on the development VM, ``addmm`` of the same ``(42, 9)`` rows gives
    other last bits at an offset of 1-3 floats, the same at 4)."""
    if weight.ndim == 2:
        return torch.addmm(bias, x, weight.t())
    if weight.shape[1] == 1:  # one output: a product and a sum per row (a batched matrix-vector product's
        return (x * weight).sum(dim=2, keepdim=True) + bias[:, None]  # rounding would depend on P)
    return torch.baddbmm(bias.unsqueeze(1), x, weight.transpose(1, 2))


class Tanh(torch.autograd.Function):
    """``tanh(x) = 2 sigmoid(2x) - 1`` (within 2e-7 of ``torch.tanh`` in float32), its gradient
    ``1 - tanh(x)^2`` from the output as ``torch.tanh``'s.  On the development VM ``torch.tanh`` of a
    ``(8, 256, 64)`` float32 tensor takes about 1 ms and ``torch.sigmoid`` 0.12 ms: the hidden layers' tanh was
    the update's largest elementwise cost.  Paired, in one process (``benchmarks/bench_tanh.py 20``, one thread,
    load 1.4-4.2, ``benchmarks/results/population_tanh_paired.json``), torch.tanh's iteration time over this
    one's: 1.20x [1.08, 1.33] at 8 members of the default layout, 1.09x [0.98, 1.21] at 8 of the design
    round's, 1.05x [1.02, 1.09] at one of the default, 0.94x [0.84, 1.06] at one of the design round's (an
    earlier 8-pair run: 0.90x [0.83, 0.98]; the Function's Python overhead on small tensors, a hypothesis)."""

    @staticmethod
    def forward(x: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(2.0 * x).mul_(2.0).sub_(1.0)

    @staticmethod
    def setup_context(ctx: Any, inputs: Any, output: torch.Tensor) -> None:
        ctx.save_for_backward(output)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> torch.Tensor:
        (output,) = ctx.saved_tensors
        return torch.ops.aten.tanh_backward(grad, output)


def tanh(x: torch.Tensor) -> torch.Tensor:
    """:class:`Tanh` (without a graph, its forward alone)."""
    return Tanh.apply(x) if x.requires_grad else Tanh.forward(x)


def mlp_apply(layers: list[tuple[torch.Tensor, torch.Tensor]], x: torch.Tensor) -> torch.Tensor:
    """The output of an :func:`mlp` given its layers' ``(weight, bias)``, input first (with a member axis: see
    :func:`linear`); the hidden activations by :func:`tanh`."""
    *hidden, (weight, bias) = layers
    for w, b in hidden:
        x = tanh(linear(x, w, b))
    return linear(x, weight, bias)


def gaussian(
    mean: torch.Tensor, log_std: torch.Tensor, action: torch.Tensor | None, noise: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(action, log_prob, entropy)`` of the diagonal Gaussian ``N(mean, exp(log_std)^2)`` over the last axis;
    without ``action``, the sample ``mean + std * noise``.  The log-density and entropy are written out as
    :class:`torch.distributions.Normal` computes them (the same operations, so the same numbers) without building
    the distribution and checking its arguments on every minibatch (the standard deviation of the one
    ``log_std`` row broadcast over the rows: the same values)."""
    std = log_std.exp()
    if action is None:
        assert noise is not None
        action = mean + std * noise
    log_prob = -((action - mean) ** 2) / (2 * std**2) - std.log() - LOG_SQRT_2PI
    entropy = (ENTROPY_CONSTANT + std.log()).expand_as(mean)
    return action, log_prob.sum(dim=-1), entropy.sum(dim=-1)


class Agent(nn.Module):
    """Separate actor (Gaussian mean, state-independent log-std) and critic.

    For a fleet (MAPPO) the actor is shared by the UAVs and acts on each UAV's observation, the critic is
    centralised: it sees the global state (``state_dim``) and gives one value per reward column
    (``value_dim``: 1 for a team reward, K for rewards per UAV).  By default both see the observation and
    the critic gives one value, the single-UAV agent.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden: int = 64,
        init_log_std: float = 0.0,
        seed: int = 0,
        state_dim: int | None = None,
        value_dim: int = 1,
        hidden_layers: int = 2,
    ) -> None:
        super().__init__()
        generator = torch.Generator().manual_seed(seed)
        critic_in = obs_dim if state_dim is None else state_dim
        self.critic = mlp(critic_in, hidden, value_dim, 1.0, generator, hidden_layers)
        self.actor_mean = mlp(obs_dim, hidden, act_dim, 0.01, generator, hidden_layers)
        self.actor_logstd = nn.Parameter(torch.full((1, act_dim), float(init_log_std)))

    def get_value(self, state: torch.Tensor) -> torch.Tensor:
        """``(B,)`` values with one reward column, ``(B, value_dim)`` with several."""
        value = mlp_apply(mlp_layers(self.critic), state)
        return value[..., 0] if value.shape[-1] == 1 else value

    def action_mean(self, obs: torch.Tensor) -> torch.Tensor:
        """The Gaussian's mean ``(B, act_dim)`` for actor rows ``(B, obs_dim)``."""
        return mlp_apply(mlp_layers(self.actor_mean), obs)

    def distribution(self, obs: torch.Tensor) -> Normal:
        """The policy's Gaussian at actor rows ``obs`` (the reference that :meth:`get_action_and_value` writes out)."""
        mean = self.action_mean(obs)
        return Normal(mean, self.actor_logstd.expand_as(mean).exp())

    def get_action_and_value(
        self,
        obs: torch.Tensor,
        action: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        state: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Sample (or score) actions: ``(action, log_prob, entropy, value)``; noise from ``generator``; the
        value of ``state`` (default: of ``obs``)."""
        mean = self.action_mean(obs)
        noise = None
        if action is None:
            noise = torch.randn(mean.shape, generator=generator, device=obs.device, dtype=obs.dtype)
        action, log_prob, entropy = gaussian(mean, self.actor_logstd, action, noise)
        return action, log_prob, entropy, self.get_value(obs if state is None else state)
