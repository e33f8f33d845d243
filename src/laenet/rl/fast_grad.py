"""The gradient of :func:`laenet.rl.loss.ppo_loss` for the MLP :class:`~laenet.rl.agent.Agent`, written out by
hand (:func:`ppo_gradients`: the trainer's fast path), and the same by autograd (:func:`autograd_gradients`: any
agent, e.g. the set network; the reference of the tests)."""

from __future__ import annotations

import torch
from torch import nn

from laenet.rl.agent import ENTROPY_CONSTANT, LOG_SQRT_2PI, Agent, linear_layers, mlp_forward
from laenet.rl.config import PPOConfig
from laenet.rl.loss import Minibatch, ppo_loss


def mlp_backward(
    net: nn.Sequential, x: torch.Tensor, outputs: list[torch.Tensor], grad_out: torch.Tensor
) -> list[torch.Tensor]:
    """Gradients of an :func:`~laenet.rl.agent.mlp`'s parameters (in ``net.parameters()`` order) given its input
    ``x``, its layers' outputs (:func:`~laenet.rl.agent.mlp_forward`) and ``d loss / d out``."""
    layers = linear_layers(net)
    inputs = [x, *outputs[:-1]]  # the input of each Linear layer
    grads: list[torch.Tensor] = []
    grad = grad_out  # d loss / d (the output of Linear layer i)
    for i in reversed(range(len(layers))):
        grads[:0] = [grad.t() @ inputs[i], grad.sum(0)]
        if i > 0:
            grad = torch.ops.aten.tanh_backward(grad @ layers[i].weight, inputs[i])
    return grads


def ppo_gradients(agent: Agent, mb: Minibatch, config: PPOConfig) -> tuple[list[torch.Tensor], torch.Tensor]:
    """The gradient of :func:`~laenet.rl.loss.ppo_loss` (same arguments) with respect to ``agent.parameters()``
    (in that order), back-propagated by hand through the tanh MLPs, and the loss's diagnostics
    (:data:`~laenet.rl.loss.DIAGNOSTICS`) as one tensor.

    The same numbers as autograd on :func:`~laenet.rl.loss.ppo_loss` up to float rounding (at an exact tie of the
    two clipped terms autograd splits the gradient in half, this takes the unclipped one), in about half the
    operations and without building a graph: the update's cost on a CPU is mostly the number of operations.
    """
    n = mb.obs.shape[0]
    critic_in = mb.obs if mb.states is None else mb.states
    actor_outputs = mlp_forward(agent.actor_mean, mb.obs)
    critic_outputs = mlp_forward(agent.critic, critic_in)
    mean, value = actor_outputs[-1], critic_outputs[-1]
    columns = value.shape[1]
    value = value[:, 0] if columns == 1 else value  # the returns' shape: (B,) for one reward column
    log_std = agent.actor_logstd[0]
    inv_var = torch.exp(-2.0 * log_std)
    diff = mb.actions - mean
    scaled_sq = diff.square() * inv_var  # ((a - mu) / sigma)^2
    logprob = scaled_sq.sum(1).mul_(-0.5) - (log_std.sum() + mean.shape[1] * LOG_SQRT_2PI)
    logratio = logprob - mb.logprobs
    ratio = logratio.exp()
    advantages = mb.advantages
    if config.norm_adv:
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    unclipped = -advantages * ratio
    clipped = -advantages * ratio.clamp(1.0 - config.clip_coef, 1.0 + config.clip_coef)
    # d L / d logprob_i = d max(unclipped, clipped) / d ratio * ratio / n (the clipped term is flat where active)
    grad_logprob = torch.where(unclipped >= clipped, unclipped, 0.0).div_(n)
    grad_mean = (grad_logprob[:, None] * diff) * inv_var
    grad_log_std = (grad_logprob[:, None] * (scaled_sq - 1.0)).sum(0, keepdim=True) - config.ent_coef
    error = value - mb.returns
    if config.clip_vloss:
        delta = value - mb.values
        error_clipped = mb.values + delta.clamp(-config.clip_coef, config.clip_coef) - mb.returns
        sq, sq_clipped = error.square(), error_clipped.square()
        value_sq = torch.maximum(sq, sq_clipped)
        grad_value = torch.where(
            sq >= sq_clipped, error, torch.where(delta.abs() <= config.clip_coef, error_clipped, 0.0)
        )
    else:
        value_sq = error.square()
        grad_value = error
    grad_value = grad_value.mul_(config.vf_coef / value.numel())
    grads = [
        grad_log_std,
        *mlp_backward(agent.critic, critic_in, critic_outputs, grad_value.reshape(-1, columns)),
        *mlp_backward(agent.actor_mean, mb.obs, actor_outputs, grad_mean),
    ]
    entropy = (ENTROPY_CONSTANT + log_std).sum()
    diagnostics = torch.stack(
        [
            torch.maximum(unclipped, clipped).mean(),
            0.5 * value_sq.mean(),
            entropy,
            ((ratio - 1.0) - logratio).mean(),
            ((ratio - 1.0).abs() > config.clip_coef).float().mean(),
        ]
    )
    return grads, diagnostics


def autograd_gradients(agent: Agent, mb: Minibatch, config: PPOConfig) -> tuple[list[torch.Tensor], torch.Tensor]:
    """:func:`ppo_gradients`' result by autograd on :func:`~laenet.rl.loss.ppo_loss`, for any agent (the set
    network's)."""
    terms = ppo_loss(agent, mb, config)
    parameters = list(agent.parameters())
    grads = torch.autograd.grad(terms.loss, parameters, allow_unused=True)  # one UAV: no other-UAV tokens
    return [
        torch.zeros_like(p) if g is None else g for p, g in zip(parameters, grads, strict=True)
    ], terms.diagnostics()
