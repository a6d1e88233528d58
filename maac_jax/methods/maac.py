"""MAAC: the attention critic, its regulariser, and the method built from it and the SAC learner.

Each agent's critic encodes every agent's (observation, action) pair and
attends over the other agents' encodings with heads whose selector, key and
value extractors all agents share; the soft actor-critic update with the
multi-agent advantage baseline is :mod:`maac_jax.methods.sac`'s.  MAAC
(Uniform) is the same network with every attention weight ``1/(N-1)``.
Shapes: ``B`` batch, ``A`` agents, ``D`` padded observation size, ``U``
actions, ``H`` heads.
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from envs_jax.protocol import action_sizes, is_continuous
from maac_jax.config import require
from maac_jax.continuous import normalises_actions
from maac_jax.methods.sac import CriticParts, SACConfig, make_sac_learner
from maac_jax.networks import AgentBatchNorm, StackedDense, _uniform_init, batch_norm, input_mask, leaky_relu


@dataclasses.dataclass(frozen=True)
class MAACConfig(SACConfig):
    """MAAC's settings: the SAC ones (:class:`~maac_jax.methods.sac.SACConfig`) and the attention's.

    Attributes:
      attend_heads: attention heads (must divide ``critic_hidden_dim``).
      attend_reg: weight of the attention-logit regulariser.
      uniform_attention: the paper's ablation, every weight ``1/(N-1)``.
    """

    name = "maac"
    continuous_actions = True
    attend_heads: int = 4
    attend_reg: float = 1e-3
    uniform_attention: bool = False

    def validate(self) -> None:
        super().validate()
        check_attention(self)


@dataclasses.dataclass(frozen=True)
class MAACUniformConfig(SACConfig):
    """MAAC (Uniform)'s settings: MAAC's without ``uniform_attention`` (always uniform).

    Attributes:
      attend_heads: attention heads (must divide ``critic_hidden_dim``).
      attend_reg: weight of the attention-logit regulariser (its key and
        selector weights still train through it, though the uniform weights
        never read them).
    """

    name = "maac_uniform"
    continuous_actions = True
    attend_heads: int = 4
    attend_reg: float = 1e-3

    def validate(self) -> None:
        super().validate()
        check_attention(self)


def check_attention(config) -> None:
    require(config, ">=1", "attend_heads")
    require(config, ">=0", "attend_reg")
    if config.critic_hidden_dim % config.attend_heads:
        raise ValueError(f"attend_heads ({config.attend_heads}) must divide critic_hidden_dim "
                         f"({config.critic_hidden_dim})")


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

    **Continuous actions** (``continuous``, ``n_actions`` the largest action
    size, ``action_dims`` each agent's): ``actions [B, A, U]`` are action
    vectors, and agent ``i``'s critic reads its own encoding ``e_i`` (of
    ``o_i`` and ``a_i``) where the discrete one reads ``s_i``: ``Q_i = W_2
    LReLU(W_1 [e_i, x_i])``, one value.  The selector stays ``W_q s_i``
    (observation only) and ``x_i`` reads only the other agents' encodings, so
    ``x_i`` does not depend on ``a_i``: ``own_samples [K, B, A, U]`` (each
    agent's own alternative actions) gives ``sample_q [K, B, A]``, ``Q_i`` with
    ``a_i`` replaced by sample ``k`` and everything else as given, at the cost
    of ``K`` own encodings and heads, not ``K`` critics.  Returns ``(q [B, A],
    sample_q or None, attention)``.  ``normalise_actions`` (continuous only):
    with it (the discrete critic's rule) ``[o_i, a_i]`` is normalised with the
    batch's statistics, each sample's with that sample's batch, exactly as
    ``K`` calls of the critic on the replaced batches would; without it only
    ``o_i`` is, and ``a_i`` enters as it is, so that a batch-wide shift or
    rescaling of an agent's actions changes its ``Q`` (``critic_action_norm``,
    ``docs/methods.md``).
    """

    obs_dims: Sequence[int]
    n_actions: int
    hidden_dim: int = 128
    attend_heads: int = 4
    uniform_attention: bool = False
    continuous: bool = False
    action_dims: Sequence[int] | None = None
    normalise_actions: bool = True

    @nn.compact
    def __call__(self, obs, actions, own_samples=None):
        n_agents, width = obs.shape[-2], obs.shape[-1]
        if n_agents < 2:
            raise ValueError("the attention critic needs at least 2 agents")
        if self.hidden_dim % self.attend_heads:
            raise ValueError(f"attend_heads ({self.attend_heads}) must divide hidden_dim ({self.hidden_dim})")
        u = self.n_actions
        if self.continuous:
            onehot, int_actions = actions, None
            a_dims = np.asarray(self.action_dims if self.action_dims is not None else (u,) * n_agents)
        elif actions.ndim == obs.ndim - 1:
            int_actions = actions
            onehot = jax.nn.one_hot(actions, u, dtype=obs.dtype)
            a_dims = np.full(n_agents, u)
        else:
            onehot = actions
            int_actions = jnp.argmax(actions, axis=-1)
            a_dims = np.full(n_agents, u)
        dims = np.asarray(self.obs_dims)
        head_dim = self.hidden_dim // self.attend_heads

        obs_t = jnp.swapaxes(obs, 0, 1)  # agent-major [A, B, D]
        s_in = AgentBatchNorm(track_running_stats=False, name="state_norm")(obs_t, True)
        raw_actions = self.continuous and not self.normalise_actions
        if raw_actions:  # the observations normalised, the actions as they are
            sa_in = jnp.concatenate([s_in, jnp.swapaxes(onehot, 0, 1)], axis=-1)
        else:
            sa_in = jnp.concatenate([obs_t, jnp.swapaxes(onehot, 0, 1)], axis=-1)
            sa_in = AgentBatchNorm(track_running_stats=False, name="sa_norm")(sa_in, True)
        sa_mask = np.concatenate([input_mask(dims, width), input_mask(a_dims, u)], axis=1)
        sa_encoder = StackedDense(self.hidden_dim, fan_in=dims + a_dims, in_mask=sa_mask, name="sa_encoder")
        e = leaky_relu(sa_encoder(sa_in))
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

        attention = dict(logits=logits, weights=weights)
        head_fc1 = StackedDense(self.hidden_dim, name="head_fc1")
        head_fc2 = StackedDense(1 if self.continuous else u, name="head_fc2")
        if self.continuous:
            q = jnp.swapaxes(head_fc2(leaky_relu(head_fc1(jnp.concatenate([e, x], axis=-1))))[..., 0], 0, 1)
            if own_samples is None:
                return q, None, attention
            k = own_samples.shape[0]
            own = jnp.concatenate([jnp.broadcast_to((s_in if raw_actions else obs_t)[:, None],
                                                    (n_agents, k) + obs_t.shape[1:]),
                                   jnp.moveaxis(own_samples, 2, 0)], axis=-1)  # [A, K, B, D + U]
            if not raw_actions:
                own = batch_norm(own, jnp.mean(own, axis=2, keepdims=True), jnp.var(own, axis=2, keepdims=True))
            e_k = leaky_relu(sa_encoder(own.reshape(n_agents, k * n_batch, -1)))
            x_k = jnp.broadcast_to(x[:, None], (n_agents, k) + x.shape[1:]).reshape(n_agents, k * n_batch, hid)
            q_k = head_fc2(leaky_relu(head_fc1(jnp.concatenate([e_k, x_k], axis=-1))))[..., 0]
            return q, jnp.moveaxis(q_k.reshape(n_agents, k, n_batch), 0, 2), attention  # [K, B, A]
        h = leaky_relu(head_fc1(jnp.concatenate([s, x], axis=-1)))
        all_q = jnp.swapaxes(head_fc2(h), 0, 1)  # [B, A, U]
        q = jnp.take_along_axis(all_q, int_actions[..., None], axis=-1)[..., 0]
        return q, all_q, attention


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


def attention_regulariser(attend_reg: float):
    """MAAC's critic regulariser and metrics from the attention outputs of the critic."""

    def regulariser(aux):
        return attend_reg * attention_logit_penalty(aux["logits"])  # [A]

    def metrics(aux):
        return dict(attention_entropy=attention_entropy(aux["weights"]))  # [H, A]

    return regulariser, metrics


def attention_critic(config, env, uniform: bool) -> CriticParts:
    m = config.method
    regulariser, metrics = attention_regulariser(m.attend_reg)
    continuous = is_continuous(env)
    module = AttentionCritic(obs_dims=tuple(env.obs_dims), n_actions=max(action_sizes(env)),
                             hidden_dim=m.critic_hidden_dim, attend_heads=m.attend_heads, uniform_attention=uniform,
                             continuous=continuous, action_dims=tuple(env.action_dims) if continuous else None,
                             normalise_actions=normalises_actions(m, continuous))
    return CriticParts(module, SHARED_CRITIC_PARAMS, regulariser, metrics, ("attention_entropy",))


def build_maac(config, env):
    return make_sac_learner(config, env, attention_critic(config, env, uniform=config.method.uniform_attention))


def build_maac_uniform(config, env):
    return make_sac_learner(config, env, attention_critic(config, env, uniform=True))
