"""The building blocks several methods use: stacked dense layers, batch norm, the discrete policies.

Shapes: observations ``[B, A, D]`` (zero-padded to the largest observation
``D``), actions ``[B, A]`` integers or ``[B, A, U]`` one-hot.  Per-agent weights
carry a leading agent axis and are applied with one ``einsum``.

Initialisation follows PyTorch's ``nn.Linear`` (weights and biases uniform in
``+-1/sqrt(fan_in)``), with ``fan_in`` the agent's *true* input size; weights
that read padded inputs are zero, so an agent padded to a common size behaves
exactly as a network built on its own size.
"""
from __future__ import annotations

from typing import Any, NamedTuple, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from envs_jax.protocol import action_mask, capabilities

BN_EPS = 1e-5
BN_MOMENTUM = 0.1
LEAKY_SLOPE = 0.01


def leaky_relu(x):
    return jnp.where(x >= 0, x, LEAKY_SLOPE * x)


def input_mask(dims: Sequence[int], width: int) -> np.ndarray:
    """``[A, width]`` float mask, 1 for an agent's real input entries."""
    return (np.arange(width)[None, :] < np.asarray(dims)[:, None]).astype(np.float32)


def _uniform_init(bound: np.ndarray, mask: np.ndarray | None):
    """Initialiser of an ``[A, ...]`` parameter, uniform in ``+-bound[a]``."""

    def init(key, shape, dtype=jnp.float32):
        u = jax.random.uniform(key, shape, dtype, -1.0, 1.0)
        b = jnp.asarray(bound, dtype).reshape((-1,) + (1,) * (len(shape) - 1))
        w = u * b
        if mask is not None:
            w = w * jnp.asarray(mask, dtype)[..., None]
        return w

    return init


class StackedDense(nn.Module):
    """One dense layer per agent on agent-major inputs: ``y[a] = x[a] @ W[a] + b[a]``.

    Inputs are ``[A, B, in]`` (agent axis first: XLA's batched matmul on CPU
    is several times faster in this layout than with the agent axis in the
    middle), or a tuple of such parts whose concatenation on the last axis
    is the input.

    Attributes:
      features: output size.
      fan_in: per-agent true input size (sets the init bound); ``None`` means
        the full input width for everyone.
      in_dims: per-agent count of real leading inputs; the kernel rows beyond
        it start at zero (padded inputs).  Defaults to all real.
      in_mask: explicit ``[A, in]`` mask of real inputs (overrides ``in_dims``).
      kernel_bound: the kernel's init bound instead of ``1/sqrt(fan_in)`` (a tanh head's small
        last layer, ``maddpg-pytorch``'s ``uniform(-3e-3, 3e-3)``); the bias keeps the fan-in bound.
    """

    features: int
    fan_in: Sequence[int] | None = None
    in_dims: Sequence[int] | None = None
    in_mask: np.ndarray | None = None
    use_bias: bool = True
    kernel_bound: float | None = None

    @nn.compact
    def __call__(self, x):
        parts = x if isinstance(x, tuple) else (x,)  # a tuple: the parts of a concatenated input
        widths = [p.shape[-1] for p in parts]
        n_agents, width = parts[0].shape[0], sum(widths)
        fan_in = np.full(n_agents, width) if self.fan_in is None else np.asarray(self.fan_in)
        bound = 1.0 / np.sqrt(fan_in)
        mask = self.in_mask
        if mask is None and self.in_dims is not None:
            mask = input_mask(self.in_dims, width)
        k_bound = bound if self.kernel_bound is None else np.full(n_agents, self.kernel_bound)
        kernel = self.param("kernel", _uniform_init(k_bound, mask), (n_agents, width, self.features))
        if len(parts) == 1:
            y = jnp.einsum("abi,aio->abo", parts[0], kernel)
        else:  # one product per part: a gradient wrt one part never forms the others' cotangents
            ends = np.cumsum(widths)
            y = sum(jnp.einsum("abi,aio->abo", p, kernel[:, e - w:e]) for p, w, e in zip(parts, widths, ends))
        if self.use_bias:
            bias = self.param("bias", _uniform_init(bound, None), (n_agents, self.features))
            y = y + bias[:, None, :]
        return y


def batch_norm(x, mean, var):
    return (x - mean) / jnp.sqrt(var + BN_EPS)


class AgentBatchNorm(nn.Module):
    """Batch normalisation without affine parameters, per agent and feature.

    In training mode it normalises with the batch's (biased) statistics and,
    with ``track_running_stats``, updates running averages (momentum 0.1, the
    unbiased variance, as PyTorch does); otherwise it uses the running
    averages.  Inputs ``[A, B, D]`` (agent-major), statistics ``[A, D]``.
    """

    track_running_stats: bool = True

    @nn.compact
    def __call__(self, x, train: bool):
        shape = (x.shape[0], x.shape[-1])
        if not self.track_running_stats:
            if not train:
                raise ValueError("a batch norm without running statistics needs train=True")
            return batch_norm(x, jnp.mean(x, axis=1, keepdims=True), jnp.var(x, axis=1, keepdims=True))
        ra_mean = self.variable("batch_stats", "mean", lambda: jnp.zeros(shape, x.dtype))
        ra_var = self.variable("batch_stats", "var", lambda: jnp.ones(shape, x.dtype))
        if not train:
            return batch_norm(x, ra_mean.value[:, None, :], ra_var.value[:, None, :])
        mean = jnp.mean(x, axis=1)
        var = jnp.var(x, axis=1)
        if not self.is_initializing():
            n = x.shape[1]
            unbiased = var * (n / max(n - 1, 1))
            ra_mean.value = (1 - BN_MOMENTUM) * ra_mean.value + BN_MOMENTUM * mean
            ra_var.value = (1 - BN_MOMENTUM) * ra_var.value + BN_MOMENTUM * unbiased
        return batch_norm(x, mean[:, None, :], var[:, None, :])


class Policies(nn.Module):
    """All agents' discrete policies: BN -> 128 -> LReLU -> 128 -> LReLU -> logits.

    Call with ``obs [B, A, D]`` and ``train``; returns logits ``[B, A, U]``.
    """

    obs_dims: Sequence[int]
    n_actions: int
    hidden_dim: int = 128

    @nn.compact
    def __call__(self, obs, train: bool = False):
        x = jnp.swapaxes(obs, 0, 1)  # agent-major [A, B, D]
        x = AgentBatchNorm(name="input_norm")(x, train)
        x = leaky_relu(StackedDense(self.hidden_dim, fan_in=self.obs_dims, in_dims=self.obs_dims, name="fc1")(x))
        x = leaky_relu(StackedDense(self.hidden_dim, name="fc2")(x))
        return jnp.swapaxes(StackedDense(self.n_actions, name="fc3")(x), 0, 1)


# ---------------------------------------------------------------- action masks
MASKED_LOGIT = -1e10  # an unavailable action's logit: softmax gives it exactly 0, log-softmax stays finite


class ActionMasks(NamedTuple):
    """Which actions each agent may take: static counts and the environment's availability.

    Attributes:
      counts: ``[A, U]`` bool, each agent's first ``n_actions[i]`` of ``U = max(n_actions)``
        actions, or ``None`` when every agent has ``U`` (nothing to mask).
      dynamic: the environment reports available actions per state (``avail [..., A, U]``).
    """

    counts: Any
    dynamic: bool

    def of(self, avail=None):
        """The mask ``[..., A, U]`` (or ``[A, U]``) for ``avail`` (``None``: the counts alone); ``None``: no mask."""
        if avail is None:
            if self.dynamic:
                raise ValueError("this environment reports available actions: pass avail")
            return None if self.counts is None else jnp.asarray(self.counts)
        avail = jnp.asarray(avail, bool)
        return avail if self.counts is None else avail & jnp.asarray(self.counts)

    def apply(self, logits, avail=None):
        """``logits [..., A, U]`` with the actions outside :meth:`of` ``(avail)`` masked; unchanged (the very
        array) when there is nothing to mask.  ``avail`` has the leading axes of ``logits`` or others of the
        same size (an acting batch ``[..., A, U]`` whose logits were computed flat)."""
        mask = self.of(avail)
        if mask is not None and avail is not None:
            mask = mask.reshape(logits.shape)
        return masked(logits, mask)


def action_masks(env) -> ActionMasks:
    """The :class:`ActionMasks` of a protocol environment (``n_actions``, ``has_avail_actions``)."""
    n_actions = np.asarray(env.n_actions)
    counts = action_mask(n_actions) if np.any(n_actions != n_actions.max()) else None
    return ActionMasks(counts=counts, dynamic=capabilities(env).avail_actions)


def masked(logits, mask):
    """``logits [..., U]`` with the actions outside ``mask`` (broadcastable bool) at :data:`MASKED_LOGIT`."""
    return logits if mask is None else jnp.where(mask, logits, MASKED_LOGIT)


def logit_square_mean(logits, counts, axis):
    """``mean(logits ** 2)`` over ``axis`` (which includes the action axis, the last), each agent over
    its own actions only when ``counts`` (``[A, U]``, agent axis second to last) is given."""
    if counts is None:
        return jnp.mean(jnp.square(logits), axis=axis)
    c = jnp.asarray(counts, logits.dtype)
    c = jnp.broadcast_to(c, logits.shape)
    return jnp.sum(jnp.square(logits) * c, axis=axis) / jnp.sum(c, axis=axis)
