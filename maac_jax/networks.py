"""Policies and the attention critic as flax modules with agent-stacked weights.

Shapes: observations ``[B, A, D]`` (zero-padded to the largest observation
``D``), actions ``[B, A]`` integers or ``[B, A, U]`` one-hot.  Per-agent weights
carry a leading agent axis and are applied with one ``einsum``; the attention
heads' selector/key/value extractors are shared by all agents.

Initialisation follows PyTorch's ``nn.Linear`` (weights and biases uniform in
``+-1/sqrt(fan_in)``), with ``fan_in`` the agent's *true* input size; weights
that read padded inputs are zero, so an agent padded to a common size behaves
exactly as a network built on its own size.
"""
from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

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
    """

    features: int
    fan_in: Sequence[int] | None = None
    in_dims: Sequence[int] | None = None
    in_mask: np.ndarray | None = None
    use_bias: bool = True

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
        kernel = self.param("kernel", _uniform_init(bound, mask), (n_agents, width, self.features))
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


class AttentionCritic(nn.Module):
    """The centralised attention critic of MAAC (one Q-function per agent).

    For agent ``i``: ``e_i = LReLU(W_sa BN([o_i, a_i]))``,
    ``s_i = LReLU(W_s BN(o_i))``; per head (shared by all agents) selector
    ``W_q s_i``, key ``W_k e_j``, value ``LReLU(V e_j + b)``; softmax over
    ``j != i`` of ``selector . key / sqrt(d_head)``; ``x_i`` concatenates the
    heads' weighted values; ``all_q_i = W_2 LReLU(W_1 [s_i, x_i])`` gives a
    value for each of agent ``i``'s actions.

    Call with ``obs [B, A, D]`` and ``actions [B, A]`` (int) or one-hot
    ``[B, A, U]``.  Returns ``(q [B, A], all_q [B, A, U], attention)`` where
    ``attention`` holds ``logits`` (unscaled, ``[B, H, A, A]``) and ``weights``
    (``[B, H, A, A]``, zero on the diagonal).
    """

    obs_dims: Sequence[int]
    n_actions: int
    hidden_dim: int = 128
    attend_heads: int = 4
    uniform_attention: bool = False

    @nn.compact
    def __call__(self, obs, actions):
        n_agents, width = obs.shape[-2], obs.shape[-1]
        if n_agents < 2:
            raise ValueError("the attention critic needs at least 2 agents")
        if self.hidden_dim % self.attend_heads:
            raise ValueError(f"attend_heads ({self.attend_heads}) must divide hidden_dim ({self.hidden_dim})")
        u = self.n_actions
        if actions.ndim == obs.ndim - 1:
            int_actions = actions
            onehot = jax.nn.one_hot(actions, u, dtype=obs.dtype)
        else:
            onehot = actions
            int_actions = jnp.argmax(actions, axis=-1)
        dims = np.asarray(self.obs_dims)
        head_dim = self.hidden_dim // self.attend_heads

        obs_t = jnp.swapaxes(obs, 0, 1)  # agent-major [A, B, D]
        sa_in = jnp.concatenate([obs_t, jnp.swapaxes(onehot, 0, 1)], axis=-1)
        sa_in = AgentBatchNorm(track_running_stats=False, name="sa_norm")(sa_in, True)
        sa_mask = np.concatenate([input_mask(dims, width), np.ones((n_agents, u), np.float32)], axis=1)
        e = leaky_relu(StackedDense(self.hidden_dim, fan_in=dims + u, in_mask=sa_mask, name="sa_encoder")(sa_in))
        s_in = AgentBatchNorm(track_running_stats=False, name="state_norm")(obs_t, True)
        s = leaky_relu(StackedDense(self.hidden_dim, fan_in=dims, in_dims=dims, name="state_encoder")(s_in))

        bound = np.full(self.attend_heads, 1.0 / np.sqrt(self.hidden_dim))
        shape = (self.attend_heads, self.hidden_dim, head_dim)
        w_key = self.param("key", _uniform_init(bound, None), shape)
        w_sel = self.param("selector", _uniform_init(bound, None), shape)
        w_val = self.param("value", _uniform_init(bound, None), shape)
        b_val = self.param("value_bias", _uniform_init(bound, None), (self.attend_heads, head_dim))

        # Shared extractors as flat matmuls over all agents and samples (one
        # for keys and values together), then a [B, H, A, K] layout for the
        # per-sample attention products.
        n_batch = obs.shape[0]
        heads, hid = self.attend_heads, self.hidden_dim
        w_kv = jnp.concatenate([w_key, w_val]).transpose(1, 0, 2).reshape(hid, 2 * heads * head_dim)
        kv = (e.reshape(-1, hid) @ w_kv).reshape(n_agents, n_batch, 2, heads, head_dim)
        keys = kv[:, :, 0].transpose(1, 2, 0, 3)
        values = leaky_relu(kv[:, :, 1] + b_val).transpose(1, 2, 0, 3)
        w_s = w_sel.transpose(1, 0, 2).reshape(hid, heads * head_dim)
        selectors = (s.reshape(-1, hid) @ w_s).reshape(n_agents, n_batch, heads, head_dim).transpose(1, 2, 0, 3)
        logits = jnp.einsum("bnik,bnjk->bnij", selectors, keys)  # [B, H, A, A]
        others = ~np.eye(n_agents, dtype=bool)
        if self.uniform_attention:
            weights = jnp.broadcast_to(jnp.asarray(others / (n_agents - 1), obs.dtype), logits.shape)
        else:
            scaled = jnp.where(others, logits / np.sqrt(head_dim), -jnp.inf)
            weights = jax.nn.softmax(scaled, axis=-1)
        attended = jnp.einsum("bnij,bnjk->bnik", weights, values)  # [B, H, A, K]
        x = attended.transpose(2, 0, 1, 3).reshape(n_agents, n_batch, hid)  # heads concatenated

        h = leaky_relu(StackedDense(self.hidden_dim, name="head_fc1")(jnp.concatenate([s, x], axis=-1)))
        all_q = jnp.swapaxes(StackedDense(u, name="head_fc2")(h), 0, 1)  # [B, A, U]
        q = jnp.take_along_axis(all_q, int_actions[..., None], axis=-1)[..., 0]
        return q, all_q, dict(logits=logits, weights=weights)


# Parameter groups whose gradients the reference divides by the number of
# agents: the attention extractors and the state-action encoders.
SHARED_CRITIC_PARAMS = ("sa_encoder", "key", "selector", "value", "value_bias")


def attention_entropy(weights: jax.Array) -> jax.Array:
    """Per head per agent entropy of the attention weights, ``[H, A]``."""
    ent = -jnp.sum(weights * jnp.log(weights + 1e-8), axis=-1)  # [B, H, A]
    return jnp.mean(ent, axis=0)


def attention_logit_penalty(logits: jax.Array) -> jax.Array:
    """Per agent ``sum_h mean_{b, j != i} logits^2`` (unscaled logits), ``[A]``."""
    n_agents = logits.shape[-1]
    others = ~np.eye(n_agents, dtype=bool)
    sq = jnp.where(others, jnp.square(logits), 0.0)
    return jnp.sum(jnp.sum(sq, axis=-1).mean(axis=0), axis=0) / (n_agents - 1)
