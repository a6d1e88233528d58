"""An eighth method in one file: independent Q-learning (IQL), value-based, epsilon-greedy.

Written only against the shared seams (``MethodConfig``, ``Learner``,
``Data``, the stacked building blocks), to show that a method that is not
actor-critic — one network, one optimiser, no policies — needs no edit of
any shared file: ``tests/test_eighth_method.py`` registers it with one
``register`` line and trains it through the host loop and the command line.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from maac_jax.config import MethodConfig, require
from maac_jax.methods.base import Learner, MethodSpec
from maac_jax.networks import StackedDense, leaky_relu
from maac_jax.optim import soft_update


@dataclasses.dataclass(frozen=True)
class IQLConfig(MethodConfig):
    """IQL's settings.

    Attributes:
      hidden_dim: Q-network hidden size.
      lr: Adam learning rate.
      gamma: discount.
      tau: soft target update rate.
      epsilon: exploration probability of a uniformly random action.
    """

    name = "iql"
    hidden_dim: int = 64
    lr: float = 1e-3
    gamma: float = 0.95
    tau: float = 0.01
    epsilon: float = 0.1

    def validate(self) -> None:
        require(self, ">=1", "hidden_dim")
        require(self, ">0", "lr")
        require(self, "(0,1]", "tau")
        require(self, "[0,1]", "gamma", "epsilon")


@struct.dataclass
class IQLState:
    q_params: Any
    target_q_params: Any
    opt: Any


def build(config, env) -> Learner:
    m = config.method
    n_agents, width, n_actions = env.n_agents, env.max_obs_dim, env.n_actions[0]

    class Q(nn.Module):
        @nn.compact
        def __call__(self, obs):  # [B, A, D] -> [B, A, U]
            x = jnp.swapaxes(obs, 0, 1)
            x = leaky_relu(StackedDense(m.hidden_dim, in_dims=tuple(env.obs_dims))(x))
            return jnp.swapaxes(StackedDense(n_actions)(x), 0, 1)

    q = Q()
    tx = optax.adam(m.lr)

    def init(key_a, key_b) -> IQLState:
        del key_b
        params = q.init(key_a, jnp.zeros((1, n_agents, width)))["params"]
        return IQLState(q_params=params, target_q_params=params, opt=tx.init(params))

    def act(state, obs, key, explore, step=None):
        flat = obs.reshape((-1,) + obs.shape[-2:])
        greedy = jnp.argmax(q.apply({"params": state.q_params}, flat), -1).reshape(obs.shape[:-1])
        if not explore:
            return greedy
        k_coin, k_action = jax.random.split(key)
        random = jax.random.randint(k_action, greedy.shape, 0, n_actions)
        return jnp.where(jax.random.uniform(k_coin, greedy.shape) < m.epsilon, random, greedy)

    def update_iteration(state, data, key):
        batch = data.sample(key, config.batch_size)
        target = batch.reward + m.gamma * jnp.max(q.apply({"params": state.target_q_params}, batch.next_obs), -1)

        def loss(params):
            values = jnp.take_along_axis(q.apply({"params": params}, batch.obs), batch.action[..., None], -1)[..., 0]
            return jnp.mean(jnp.square(values - jax.lax.stop_gradient(target)))

        value, grads = jax.value_and_grad(loss)(state.q_params)
        updates, opt = tx.update(grads, state.opt, state.q_params)
        params = optax.apply_updates(state.q_params, updates)
        return (IQLState(q_params=params, target_q_params=soft_update(state.target_q_params, params, m.tau), opt=opt),
                dict(td_loss=value))

    return Learner(init=init, act=act, update_iteration=update_iteration, metric_names=("td_loss",),
                   networks=dict(q=q), optimizers=dict(q=tx), parameters=lambda s: dict(q=s.q_params))


SPEC = MethodSpec("IQL: independent Q-learning per agent (the eighth-method sketch of tests/eighth)", IQLConfig, build)
