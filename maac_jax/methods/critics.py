"""MADDPG+SAC and COMA+SAC: MAAC's soft actor-critic over a concatenating critic.

Both critics are called like MAAC's, ``critic(obs [B, A, D], actions) ->
(q [B, A], all_q [B, A, U], aux)``, so that
:func:`maac_jax.methods.sac.make_sac_learner` trains them with MAAC's
objective and its multi-agent baseline.  :class:`ConcatenatingCritics`
(MADDPG+SAC) has one network per agent on all observations and the other
agents' actions; :class:`SharedCritic` (COMA+SAC) one network for all,
told apart by an agent id.  Inputs, sizes and initialisation:
``docs/methods.md``.
"""
from __future__ import annotations

import dataclasses
import itertools
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from envs_jax.protocol import action_sizes, is_continuous
from maac_jax.continuous import normalises_actions
from maac_jax.methods.base import COUNTERFACTUAL_NEEDS_DISCRETE
from maac_jax.methods.sac import CriticParts, SACConfig, make_sac_learner
from maac_jax.networks import BN_EPS, StackedDense, leaky_relu


@dataclasses.dataclass(frozen=True)
class MADDPGSACConfig(SACConfig):
    """MADDPG+SAC's settings: MAAC's soft actor-critic ones, the critic matched to MAAC's size by default.

    Attributes:
      critic_hidden_dim: critic hidden size; 0 means "chosen so the method's
        parameter count matches MAAC's at its defaults on this task".
    """

    name = "maddpg_sac"
    continuous_actions = True
    auto_critic_hidden = True
    critic_hidden_dim: int = 0


@dataclasses.dataclass(frozen=True)
class COMASACConfig(SACConfig):
    """COMA+SAC's settings: MAAC's soft actor-critic ones, the critic matched to MAAC's size by default.

    Attributes:
      critic_hidden_dim: critic hidden size; 0 means "chosen so the method's
        parameter count matches MAAC's at its defaults on this task".
    """

    name = "coma_sac"
    auto_critic_hidden = True
    discrete_only = COUNTERFACTUAL_NEEDS_DISCRETE
    critic_hidden_dim: int = 0


def _as_onehot(actions, obs, n_actions: int):
    """``(int_actions [B, A], onehot [B, A, U])`` from integer or one-hot actions."""
    if actions.ndim == obs.ndim - 1:
        return actions, jax.nn.one_hot(actions, n_actions, dtype=obs.dtype)
    return jnp.argmax(actions, axis=-1), actions


def true_entries(obs, obs_dims: Sequence[int]):
    """``[..., A, D] -> [..., sum(obs_dims)]``: every agent's true observation entries, agent-major.

    Static slices of the runs of agents with equal sizes (no gather: a gather of these
    columns, and its transpose, are several times slower on CPU)."""
    lead, n_agents, width = obs.shape[:-2], obs.shape[-2], obs.shape[-1]
    if all(d == width for d in obs_dims):
        return obs.reshape(lead + (n_agents * width,))
    pieces, a = [], 0
    for d, run in itertools.groupby(obs_dims):
        n = len(list(run))
        pieces.append(obs[..., a:a + n, :d].reshape(lead + (n * d,)))
        a += n
    return jnp.concatenate(pieces, axis=-1)


def other_agents(n_agents: int) -> np.ndarray:
    """``[A, A - 1]``: row ``i`` lists the agents ``j != i`` in increasing order."""
    return np.asarray([[j for j in range(n_agents) if j != i] for i in range(n_agents)], np.int32).reshape(
        n_agents, n_agents - 1)


def _normalise(x, axis):
    """Batch norm without affine parameters or running statistics (biased variance, as PyTorch)."""
    mean = jnp.mean(x, axis=axis, keepdims=True)
    var = jnp.var(x, axis=axis, keepdims=True)
    return (x - mean) / jnp.sqrt(var + BN_EPS)


def joint_inputs(obs, onehot, obs_dims: Sequence[int]):
    """The normalised joint inputs: ``(o [B, S], a [A, B, U])``.

    ``o`` concatenates all agents' true observation entries (``S = sum(obs_dims)``)
    and ``a`` holds every agent's one-hot action, each feature normalised by
    the batch's statistics.
    """
    o = true_entries(obs, obs_dims)
    return _normalise(o, axis=0), _normalise(jnp.swapaxes(onehot, 0, 1), axis=1)


def _take_q(all_q, int_actions):
    return jnp.take_along_axis(all_q, int_actions[..., None], axis=-1)[..., 0]


def _torch_uniform(fan_in: int):
    """PyTorch ``nn.Linear``'s initialiser: uniform in ``+-1/sqrt(fan_in)``."""
    bound = 1.0 / np.sqrt(fan_in)

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


class MADDPGInputLayer(nn.Module):
    """The first layer of the per-agent concatenating critics, ``[A, B, features]``.

    ``y_i = W_i^o o + W_i^a a_-i + b_i`` for ``o [B, S]`` (shared by all
    critics) and ``a_others [A, B, F]`` (agent ``i``'s row: the other agents'
    actions); one ``nn.Linear`` per agent on ``[o, a_-i]`` (init bound
    ``1/sqrt(S + F)``).
    """

    features: int

    @nn.compact
    def __call__(self, o, a_others):
        n_agents, n_obs, n_act = a_others.shape[0], o.shape[-1], a_others.shape[-1]
        init = _torch_uniform(n_obs + n_act)
        w_obs = self.param("obs_kernel", init, (n_agents, n_obs, self.features))
        w_act = self.param("action_kernel", init, (n_agents, n_act, self.features))
        b = self.param("bias", init, (n_agents, self.features))
        return jnp.einsum("bs,ash->abh", o, w_obs) + jnp.einsum("abf,afh->abh", a_others, w_act) + b[:, None]


class COMAInputLayer(nn.Module):
    """The first layer of COMA's shared critic, ``[A, B, features]``.

    ``y_i = W^o o + sum_{j != i} W^a_j a_j + W^id e_i + b``: one ``nn.Linear``
    on ``[o, a_1, ..., a_N, e_i]`` with agent ``i``'s own slot zero, for ``o
    [B, S]`` and ``a [A, B, U]`` (init bound ``1/sqrt(S + A U + A)``).
    """

    features: int

    @nn.compact
    def __call__(self, o, a):
        n_agents, n_obs, u = a.shape[0], o.shape[-1], a.shape[-1]
        init = _torch_uniform(n_obs + n_agents * u + n_agents)
        w_obs = self.param("obs_kernel", init, (n_obs, self.features))
        w_act = self.param("action_kernel", init, (n_agents, u, self.features))  # slot, action, unit
        w_id = self.param("id_kernel", init, (n_agents, self.features))
        b = self.param("bias", init, (self.features,))
        slot = jnp.einsum("jbu,juh->jbh", a, w_act)  # slot j's contribution to every row
        # Row i sums the slots j != i through a 0/1 mask (not sum - own slot), so that it does not
        # depend on a_i even in floating point.
        others = jnp.asarray(1.0 - np.eye(n_agents), o.dtype)
        return (o @ w_obs + b)[None] + jnp.einsum("ij,jbh->ibh", others, slot) + w_id[:, None, :]


class ConcatenatingCritics(nn.Module):
    """MADDPG's concatenating critics, one per agent (own weights, stacked on the agent axis).

    Critic ``i``: ``all_q_i = fc3_i LReLU(fc2_i LReLU(fc1_i BN([o, a_-i])))``
    with ``o`` all agents' observations and ``a_-i`` the other agents' one-hot
    actions in increasing agent order (agent ``i``'s own action is not an
    input); ``fan_in = sum(obs_dims) + (A - 1) U``.

    Call with ``obs [B, A, D]`` and actions; returns ``(q [B, A], all_q [B, A,
    U], {})``.  Parameters: ``fc1`` (:class:`MADDPGInputLayer`), ``fc2``,
    ``fc3`` (:class:`~maac_jax.networks.StackedDense`), all with a leading
    agent axis.

    **Continuous actions** (``continuous``; ``action_dims`` each agent's
    size): critic ``i`` reads every agent's action vector, its own included
    (``fan_in = sum(obs_dims) + sum(action_dims)``), and gives one value ``q_i
    = fc3_i(...)``; ``own_samples [K, B, A, U]`` gives ``sample_q [K, B, A]``,
    ``Q_i`` with agent ``i``'s action replaced by sample ``k``.  Returns ``(q,
    sample_q or None, {})``.  ``normalise_actions``: the actions batch-normalised
    like the observations (with each sample's batch, as ``K`` calls on the
    replaced batches would); without it they enter as they are, so that a
    batch-wide shift of an agent's actions changes the ``Q`` that reads them.
    """

    obs_dims: Sequence[int]
    n_actions: int
    hidden_dim: int = 128
    continuous: bool = False
    action_dims: Sequence[int] | None = None
    normalise_actions: bool = True

    @nn.compact
    def __call__(self, obs, actions, own_samples=None):
        n_batch, n_agents = obs.shape[0], obs.shape[-2]
        if self.continuous:
            return self._continuous(obs, actions, own_samples)
        int_actions, onehot = _as_onehot(actions, obs, self.n_actions)
        o, a = joint_inputs(obs, onehot, self.obs_dims)
        a_others = jnp.moveaxis(a[other_agents(n_agents)], 2, 1).reshape(n_agents, n_batch, -1)  # [A, B, (A-1) U]
        h = leaky_relu(MADDPGInputLayer(self.hidden_dim, name="fc1")(o, a_others))
        h = leaky_relu(StackedDense(self.hidden_dim, name="fc2")(h))
        all_q = jnp.swapaxes(StackedDense(self.n_actions, name="fc3")(h), 0, 1)  # [B, A, U]
        return _take_q(all_q, int_actions), all_q, {}

    def _continuous(self, obs, actions, own_samples):
        n_agents = obs.shape[-2]
        a_dims = tuple(self.action_dims) if self.action_dims is not None else (self.n_actions,) * n_agents
        o = _normalise(true_entries(obs, self.obs_dims), axis=0)  # [B, S]
        fc1 = MADDPGInputLayer(self.hidden_dim, name="fc1")
        fc2, fc3 = StackedDense(self.hidden_dim, name="fc2"), StackedDense(1, name="fc3")

        def q_of(o_in, a):  # o_in [B', S], a [A, B', sum(a_dims)] -> [A, B']
            return fc3(leaky_relu(fc2(leaky_relu(fc1(o_in, a)))))[..., 0]

        norm = _normalise if self.normalise_actions else (lambda x, axis: x)
        joint = norm(true_entries(actions, a_dims), axis=0)  # [B, sum(a_dims)], the same for every critic
        q = q_of(o, jnp.broadcast_to(joint[None], (n_agents,) + joint.shape))
        if own_samples is None:
            return jnp.swapaxes(q, 0, 1), None, {}
        k, n_batch = own_samples.shape[0], obs.shape[0]
        own_row = np.eye(n_agents, dtype=bool)[None, :, None, :, None]  # [1, critic i, 1, agent i's slot, 1]
        per_critic = jnp.where(own_row, own_samples[:, None], actions[None, None])  # [K, A, B, A, U]
        a = norm(true_entries(per_critic, a_dims), axis=2)  # each sample's batch statistics
        a = jnp.moveaxis(a, 0, 1).reshape(n_agents, k * n_batch, -1)
        q_k = q_of(jnp.tile(o, (k, 1)), a).reshape(n_agents, k, n_batch)
        return jnp.swapaxes(q, 0, 1), jnp.moveaxis(q_k, 0, 2), {}


class SharedCritic(nn.Module):
    """COMA's critic: one network for all agents, told apart by a one-hot agent id.

    Agent ``i``'s input is ``[o, a_1, ..., a_N, e_i]`` with its own slot
    ``a_i`` set to zero after the batch norm (the batch mean: no information
    about it, so ``all_q_i`` does not depend on ``a_i``) and ``e_i`` the
    one-hot id, not normalised (a constant per agent; its batch norm over
    one agent's rows would be zero).  Every slot is a real input of the
    shared network (agent ``j``'s slot feeds every other agent's row), so
    ``fan_in = sum(obs_dims) + A U + A``.  ``all_q_i = fc3 LReLU(fc2 LReLU(fc1
    x_i))``.

    Call with ``obs [B, A, D]`` and actions; returns ``(q [B, A], all_q [B, A,
    U], {})``.  Parameters (no agent axis): ``fc1``
    (:class:`COMAInputLayer`), ``fc2`` and ``fc3`` (``nn.Dense``).
    """

    obs_dims: Sequence[int]
    n_actions: int
    hidden_dim: int = 128

    @nn.compact
    def __call__(self, obs, actions):
        hid, u = self.hidden_dim, self.n_actions
        int_actions, onehot = _as_onehot(actions, obs, u)
        o, a = joint_inputs(obs, onehot, self.obs_dims)
        h = leaky_relu(COMAInputLayer(hid, name="fc1")(o, a))
        h = leaky_relu(nn.Dense(hid, kernel_init=_torch_uniform(hid), bias_init=_torch_uniform(hid), name="fc2")(h))
        all_q = nn.Dense(u, kernel_init=_torch_uniform(hid), bias_init=_torch_uniform(hid), name="fc3")(h)
        all_q = jnp.swapaxes(all_q, 0, 1)  # [B, A, U]
        return _take_q(all_q, int_actions), all_q, {}


# ----------------------------------------------------------------------------
# The methods: the SAC learner over these critics


def maddpg_sac_critic(config, env):
    """MADDPG+SAC's critic for :func:`~maac_jax.methods.sac.make_sac_learner`.

    Nothing is shared between the agents' critics, so no gradient is divided
    by the number of agents; the clip stays ``critic_clip_per_agent * N`` over
    all critics together, as for MAAC.
    """
    continuous = is_continuous(env)
    return CriticParts(ConcatenatingCritics(obs_dims=tuple(env.obs_dims), n_actions=max(action_sizes(env)),
                                            hidden_dim=config.method.critic_hidden_dim, continuous=continuous,
                                            action_dims=tuple(env.action_dims) if continuous else None,
                                            normalise_actions=normalises_actions(config.method, continuous)))


# COMA's critic parameters: all of them are shared by the agents.
COMA_SHARED_PARAMS = ("fc1", "fc2", "fc3")


def coma_sac_critic(config, env):
    """COMA+SAC's critic for :func:`~maac_jax.methods.sac.make_sac_learner`.

    The critic loss is MAAC's, the sum over agents of each agent's TD error,
    so the shared network's gradient is the sum of the N agents' gradients.
    It is divided by N (:data:`COMA_SHARED_PARAMS` are all the parameters),
    the rule MAAC applies to every part its agents share (the attention
    extractors and state-action encoders): a weight read by all agents gets
    the mean of their gradients, so the L2 decay added to it (Adam-style,
    before the update) weighs against one agent's gradient as it does for
    each of MAAC's critics, shared or per agent.  Clipping then follows MAAC's
    order: the scaled gradient is clipped to ``critic_clip_per_agent * N``, as
    MAAC clips its scaled gradient (both shared and per-agent parts) to that
    same threshold.
    """
    normalises_actions(config.method, is_continuous(env))  # its one-hot actions are always normalised: refuses 'none'
    return CriticParts(SharedCritic(obs_dims=tuple(env.obs_dims), n_actions=max(env.n_actions),
                                    hidden_dim=config.method.critic_hidden_dim), shared=COMA_SHARED_PARAMS)


def build_maddpg_sac(config, env):
    return make_sac_learner(config, env, maddpg_sac_critic(config, env))


def build_coma_sac(config, env):
    return make_sac_learner(config, env, coma_sac_critic(config, env))
