"""COMA: counterfactual multi-agent policy gradients (Foerster et al., 2018), on-policy.

One critic shared by all agents gives agent ``i`` a value for each of its
own actions with the others' fixed; the policies follow the advantage
against the counterfactual baseline ``b_i = sum_u pi_i(u) Q_i(s, (u,
a_-i))``, the critic regresses on TD(lambda) returns of a target critic,
every update learns from the episode batch just collected (raw rewards, as
pymarl's).  One iteration as ``oxwhirl/pymarl``'s ``COMALearner.train`` runs
it, and the departures from pymarl: ``docs/methods.md``.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from envs_jax.protocol import capabilities
from maac_jax.config import MethodConfig, require
from maac_jax.methods.base import COUNTERFACTUAL_NEEDS_DISCRETE, EVERYTHING, Learner
from maac_jax.methods.sac import check_critic_hidden
from maac_jax.networks import Policies, _uniform_init, action_masks, masked
from maac_jax.optim import global_norm, torch_clip_by_global_norm

@dataclasses.dataclass(frozen=True)
class COMAConfig(MethodConfig):
    """COMA's settings; defaults: pymarl's (``default.yaml``, ``coma.yaml``), gamma 0.99 as MAAC's.

    COMA is on-policy: it ignores the replay buffer's settings and learns from
    each episode batch as collected, with raw rewards (pymarl's), where every
    other method here standardises sampled rewards.

    Attributes:
      pol_hidden_dim: policy hidden size (MAAC's policies).
      critic_hidden_dim: critic hidden size; 0 means "chosen so the method's
        parameter count matches MAAC's at its defaults on this task".
      pi_lr: policy RMSprop learning rate.
      q_lr: critic RMSprop learning rate.
      gamma: discount.
      td_lambda: lambda of the TD(lambda) critic targets.
      target_update_interval: the target critic is refreshed every this
        many critic updates.
      grad_norm_clip: gradient norm clip (critic and policies).
      epsilon_start: exploration floor mixed into the policies' action
        probabilities at the start, annealed linearly to ``epsilon_finish``.
      epsilon_finish: the floor at the end of the annealing.
      epsilon_anneal_steps: transitions over all rollouts (pymarl's
        ``t_env``, counted at the start of each episode batch) over which
        epsilon anneals.
    """

    name = "coma"
    ignored_shared = frozenset({"buffer_size", "buffer_dtype", "batch_size", "steps_per_update",
                                "normalize_rewards", "reward_shift"})
    shared_defaults = dict(num_updates=1)
    auto_critic_hidden = True
    discrete_only = COUNTERFACTUAL_NEEDS_DISCRETE
    pol_hidden_dim: int = 128
    critic_hidden_dim: int = 0
    pi_lr: float = 0.0005
    q_lr: float = 0.0005
    gamma: float = 0.99
    td_lambda: float = 0.8
    target_update_interval: int = 200
    grad_norm_clip: float = 10.0
    epsilon_start: float = 0.5
    epsilon_finish: float = 0.01
    epsilon_anneal_steps: int = 100_000

    def validate(self) -> None:
        require(self, ">=1", "pol_hidden_dim", "target_update_interval", "epsilon_anneal_steps")
        check_critic_hidden(self)
        require(self, ">0", "pi_lr", "q_lr", "grad_norm_clip")
        require(self, "[0,1]", "gamma", "td_lambda", "epsilon_start", "epsilon_finish")


@struct.dataclass
class COMAState:
    """COMA's state.

    Attributes:
      policy_params / policy_stats: stacked policy weights and running batch-norm statistics.
      critic_params / target_critic_params: the shared critic and its target.
      policy_opt / critic_opt: the RMSprop states.
      critic_updates: critic gradient steps so far.
      last_target_update: ``critic_updates`` at the last target refresh.
    """

    policy_params: Any
    policy_stats: Any
    critic_params: Any
    target_critic_params: Any
    policy_opt: Any
    critic_opt: Any
    critic_updates: jax.Array
    last_target_update: jax.Array


RMSPROP_ALPHA = 0.99
RMSPROP_EPS = 1e-5


def torch_rmsprop(lr: float) -> optax.GradientTransformation:
    """``torch.optim.RMSprop(lr, alpha=0.99, eps=1e-5)``: ``p -= lr g / (sqrt(v) + eps)``."""
    return optax.rmsprop(lr, decay=RMSPROP_ALPHA, eps=RMSPROP_EPS, eps_in_sqrt=False)


class SharedDense(nn.Module):
    """One dense layer shared by all agents, ``[..., in] -> [..., features]``.

    Attributes:
      features: output size.
      fan_in: the true input size (init bound ``1/sqrt(fan_in)``); ``None``: the width.
      in_mask: ``[in]`` mask of real inputs; kernel rows of padded inputs start at zero.
    """

    features: int
    fan_in: int | None = None
    in_mask: np.ndarray | None = None

    @nn.compact
    def __call__(self, x):
        width = x.shape[-1]
        bound = np.array([1.0 / np.sqrt(width if self.fan_in is None else self.fan_in)])
        kernel = self.param("kernel", _uniform_init(bound, self.in_mask), (width, self.features))
        bias = self.param("bias", _uniform_init(bound, None), (self.features,))
        return x @ kernel + bias


def critic_inputs(obs: jax.Array, actions: jax.Array, n_actions: int) -> jax.Array:
    """Per-agent critic inputs ``[B, A, A*D + A*U + A]`` from ``obs [B, A, D]`` and int ``actions [B, A]``.

    Agent ``i``'s row: all observations concatenated, all one-hot actions with
    agent ``i``'s own block zeroed, agent ``i``'s one-hot id.
    """
    n_batch, n_agents, _ = obs.shape
    all_obs = jnp.broadcast_to(obs.reshape(n_batch, 1, -1), (n_batch, n_agents, obs.shape[1] * obs.shape[2]))
    onehot = jax.nn.one_hot(actions, n_actions, dtype=obs.dtype).reshape(n_batch, 1, n_agents * n_actions)
    others = np.repeat(1.0 - np.eye(n_agents, dtype=np.float32), n_actions, axis=1)  # [A, A*U]
    ids = jnp.broadcast_to(jnp.eye(n_agents, dtype=obs.dtype), (n_batch, n_agents, n_agents))
    return jnp.concatenate([all_obs, onehot * others, ids], axis=-1)


class COMACritic(nn.Module):
    """COMA's critic: ``ReLU(fc1) -> ReLU(fc2) -> fc3``, one network applied to every agent's inputs.

    Call with ``obs [B, A, D]`` (zero-padded) and int ``actions [B, A]``;
    returns ``Q [B, A, U]``: agent ``i``'s value of each of its own actions
    with the others' actions as given (agent ``i``'s own is not an input).
    """

    obs_dims: Sequence[int]
    n_actions: int
    hidden_dim: int = 128

    @nn.compact
    def __call__(self, obs, actions):
        n_agents, width = obs.shape[-2], obs.shape[-1]
        u = self.n_actions
        obs_mask = (np.arange(width)[None, :] < np.asarray(self.obs_dims)[:, None]).reshape(-1)
        mask = np.concatenate([obs_mask, np.ones(n_agents * u + n_agents, bool)]).astype(np.float32)
        fan_in = int(sum(self.obs_dims)) + n_agents * u + n_agents
        x = critic_inputs(obs, actions, u)
        x = jax.nn.relu(SharedDense(self.hidden_dim, fan_in=fan_in, in_mask=mask, name="fc1")(x))
        x = jax.nn.relu(SharedDense(self.hidden_dim, name="fc2")(x))
        return SharedDense(u, name="fc3")(x)


def epsilon_at(config, t) -> jax.Array:
    """The exploration floor at global step ``t`` (per rollout) of ``config`` (a ``TrainConfig``):
    pymarl's linear schedule at ``t_env = (t - t % T) * R`` transitions (see the module docstring)."""
    m = config.method
    t = jnp.asarray(t, jnp.int32)
    t_env = (t - t % config.episode_length) * config.n_rollouts
    delta = (m.epsilon_start - m.epsilon_finish) / m.epsilon_anneal_steps
    return jnp.maximum(m.epsilon_finish, m.epsilon_start - delta * t_env.astype(jnp.float32))


def floored_probs(logits: jax.Array, epsilon, mask=None) -> jax.Array:
    """``(1 - eps) softmax(logits) + eps / U``, ``[..., U]``.

    With ``mask`` (bool, broadcastable) as pymarl's controller does with
    available actions: the softmax over the available actions, the floor
    ``eps / n_available``, and 0 for every unavailable action.
    """
    if mask is None:
        return (1.0 - epsilon) * jax.nn.softmax(logits, axis=-1) + epsilon / logits.shape[-1]
    mask = jnp.broadcast_to(mask, logits.shape)
    n_avail = jnp.sum(mask, axis=-1, keepdims=True).astype(logits.dtype)
    pi = (1.0 - epsilon) * jax.nn.softmax(masked(logits, mask), axis=-1) + epsilon / n_avail
    return jnp.where(mask, pi, 0.0)


def counterfactual_baseline(pi: jax.Array, q_all: jax.Array) -> jax.Array:
    """``b_i = sum_u pi_i(u) Q_i(s, (u, a_-i))``: ``[...]`` from ``pi, q_all [..., U]``."""
    return jnp.sum(pi * q_all, axis=-1)


def td_lambda_targets(rewards: jax.Array, target_q: jax.Array, gamma: float, td_lambda: float) -> jax.Array:
    """TD(lambda) returns ``[T, ...]`` from ``rewards [T, ...]`` and target values ``[T + 1, ...]``.

    ``G_T = Q_T`` (the time limit bootstraps) and
    ``G_t = r_t + gamma ((1 - lambda) Q_{t+1} + lambda G_{t+1})``, pymarl's
    ``build_td_lambda_targets`` with no terminal step and no padding.
    """

    def back(g_next, x):
        r, q_next = x
        g = r + gamma * ((1.0 - td_lambda) * q_next + td_lambda * g_next)
        return g, g

    _, returns = jax.lax.scan(back, target_q[-1], (rewards, target_q[1:]), reverse=True)
    return returns


def td_lambda_targets_with_ends(rewards, next_q, terminal, ended, gamma: float, td_lambda: float) -> jax.Array:
    """TD(lambda) returns ``[T, ...]`` over steps in which episodes end (rollouts reset inside the batch).

    ``next_q [T, ...]``: the target value of each step's next state (its true
    final observation where the episode ended); ``terminal``/``ended [T,
    ...]``: a terminal end, any end (terminal or time limit).  The return does
    not run across an end: ``G_t = r_t + gamma (1 - d_t) ((1 - lambda) Q'_t +
    lambda G_{t+1})`` with ``G_{t+1} = Q'_t`` where the episode ended at ``t``
    or at the batch's last step; pymarl's ``build_td_lambda_targets`` with its
    terminal flags, for episodes that start and end anywhere in the batch.
    """

    def back(g_next, x):
        r, q_next, term, end = x
        follow = jnp.where(end, q_next, g_next)
        g = r + gamma * (1.0 - term) * ((1.0 - td_lambda) * q_next + td_lambda * follow)
        return g, g

    _, returns = jax.lax.scan(back, next_q[-1], (rewards, next_q, terminal, ended), reverse=True)
    return returns


def make_critic_step_loss(critic):
    """``(params, obs [B, A, D], actions [B, A], targets [B, A]) -> (loss, (q_all [B, A, U], q [B, A]))``:
    ``mean_{b,i} (Q_i(s, a) - G)^2``, one step of the "seq" critic training."""

    def loss(params, obs, actions, targets):
        q_all = critic.apply({"params": params}, obs, actions)
        q = jnp.take_along_axis(q_all, actions[..., None], axis=-1)[..., 0]
        return jnp.mean(jnp.square(q - jax.lax.stop_gradient(targets))), (q_all, q)

    return loss


def make_policy_loss(policy):
    """``(params, stats, obs [B, A, D], actions [B, A], q_all [B, A, U], epsilon, mask=None) -> (loss, (stats, aux))``.

    ``-mean_{b,i} A_i log pi_i(a_i)`` with the epsilon-floored probabilities
    ``pi`` of the policies in training mode (batch statistics; ``stats`` are
    the updated running statistics) and ``A_i = Q_i(a) - b_i`` (no gradient).
    ``aux``: ``advantage [B, A]`` and ``entropy [A]`` of the unfloored policies.  ``mask``
    (bool, broadcastable to ``[B, A, U]``): the available actions (see :func:`floored_probs`).
    """

    def loss(params, stats, obs, actions, q_all, epsilon, mask=None):
        logits, new_vars = policy.apply({"params": params, "batch_stats": stats}, obs, train=True,
                                        mutable=["batch_stats"])
        pi = floored_probs(logits, epsilon, mask)
        logits = masked(logits, mask)
        q_all = jax.lax.stop_gradient(q_all)
        q_taken = jnp.take_along_axis(q_all, actions[..., None], axis=-1)[..., 0]
        advantage = jax.lax.stop_gradient(q_taken - counterfactual_baseline(pi, q_all))
        log_pi_taken = jnp.log(jnp.take_along_axis(pi, actions[..., None], axis=-1)[..., 0])
        log_p = jax.nn.log_softmax(logits, axis=-1)
        entropy = -jnp.mean(jnp.sum(jnp.exp(log_p) * log_p, axis=-1), axis=0)
        return -jnp.mean(advantage * log_pi_taken), (new_vars["batch_stats"],
                                                     dict(advantage=advantage, entropy=entropy))

    return loss


METRIC_NAMES = ("critic_loss", "critic_grad_norm", "policy_loss", "entropy", "policy_grad_norm",
                "td_error_abs", "advantage_mean", "epsilon")


def build_coma(config, env):
    """The COMA :class:`~maac_jax.methods.base.Learner` (see the module docstring)."""
    m = config.method
    n_agents, obs_dim, n_actions = env.n_agents, env.max_obs_dim, max(env.n_actions)
    masks = action_masks(env)
    early = capabilities(env).ends_early
    length = config.episode_length
    policy = Policies(obs_dims=tuple(env.obs_dims), n_actions=n_actions, hidden_dim=m.pol_hidden_dim)
    critic = COMACritic(obs_dims=tuple(env.obs_dims), n_actions=n_actions, hidden_dim=m.critic_hidden_dim)
    critic_loss = make_critic_step_loss(critic)
    policy_loss = make_policy_loss(policy)
    critic_tx = optax.chain(torch_clip_by_global_norm(m.grad_norm_clip), torch_rmsprop(m.q_lr))
    policy_tx = optax.chain(torch_clip_by_global_norm(m.grad_norm_clip), torch_rmsprop(m.pi_lr))

    def init(k_pol, k_crit):
        dummy_obs = jnp.zeros((2, n_agents, obs_dim))
        pvars = policy.init(k_pol, dummy_obs, train=False)
        cparams = critic.init(k_crit, dummy_obs, jnp.zeros((2, n_agents), jnp.int32))["params"]
        zero = jnp.zeros((), jnp.int32)
        return COMAState(policy_params=pvars["params"], policy_stats=pvars["batch_stats"],
                         critic_params=cparams, target_critic_params=cparams,
                         policy_opt=policy_tx.init(pvars["params"]), critic_opt=critic_tx.init(cparams),
                         critic_updates=zero, last_target_update=zero)

    def logits_of(policy_params, policy_stats, obs):
        flat = obs.reshape((-1,) + obs.shape[-2:])
        logits = policy.apply({"params": policy_params, "batch_stats": policy_stats}, flat, train=False)
        return logits.reshape(obs.shape[:-1] + (n_actions,))

    def act(state: COMAState, obs, key, explore: bool, step=None, avail=None):
        """Actions ``[..., A]`` for ``obs [..., A, D]`` (running batch-norm statistics): greedy; or,
        exploring at global step ``step``, sampled from the epsilon-floored policies; or, exploring
        with no step, sampled without the floor (pymarl's test mode).  Only available actions."""
        logits = logits_of(state.policy_params, state.policy_stats, obs)
        mask = masks.of(avail)
        logits = masked(logits, mask)
        if not explore:
            return jnp.argmax(logits, -1)
        if step is None:
            return jax.random.categorical(key, logits, axis=-1)
        return jax.random.categorical(key, jnp.log(floored_probs(logits, epsilon_at(config, step), mask)), axis=-1)

    def train_critic(critic_params, critic_opt, batch):
        """Seq-mode critic training, backwards over time; returns the new critic, its optimiser
        state, the Q values ``[T, R, A, U]`` before each step and the per-step metrics ``[T]``."""

        def step(carry, x):
            params, opt = carry
            obs, actions, targets = x
            (loss, (q_all, q)), grads = jax.value_and_grad(critic_loss, has_aux=True)(params, obs, actions, targets)
            updates, opt = critic_tx.update(grads, opt, params)
            params = optax.apply_updates(params, updates)
            return (params, opt), (q_all, loss, global_norm(grads), jnp.mean(jnp.abs(q - targets)))

        (critic_params, critic_opt), (q_all, losses, norms, td_abs) = jax.lax.scan(
            step, (critic_params, critic_opt), batch, reverse=True)
        return critic_params, critic_opt, q_all, dict(critic_loss=losses, critic_grad_norm=norms,
                                                      td_error_abs=td_abs)

    def update_iteration(state, data, key):
        """One COMA iteration on the episode batch just collected (see the module docstring)."""
        batch = data.last_steps(length)  # [T, R, ...]
        epsilon = epsilon_at(config, data.step_index)
        n_rollouts = batch.obs.shape[1]

        def target_values(obs, actions):  # Q_target of the taken actions, [n, R, A] from [n, R, A, D], [n, R, A]
            q_all = critic.apply({"params": state.target_critic_params},
                                 obs.reshape((-1, n_agents, obs_dim)), actions.reshape((-1, n_agents)))
            q = jnp.take_along_axis(q_all, actions.reshape((-1, n_agents, 1)), axis=-1)[..., 0]
            return q.reshape(actions.shape)

        if early:  # episodes end anywhere: every step's next value from its own next observation
            avail = {} if batch.next_avail is None else dict(avail=batch.next_avail)
            sampled = act(state, batch.next_obs, key, True, data.step_index, **avail)  # [T, R, A]
            ended = batch.ended > 0  # [T, R]
            following = jnp.concatenate([batch.action[1:], sampled[-1:]])
            next_actions = jnp.where(ended[..., None], sampled, following)
            next_q = target_values(batch.next_obs, next_actions)
            targets = td_lambda_targets_with_ends(batch.reward, next_q, batch.terminal[..., None],
                                                  ended[..., None], m.gamma, m.td_lambda)
        else:
            avail = {} if batch.next_avail is None else dict(avail=batch.next_avail[-1])
            final_actions = act(state, batch.next_obs[-1], key, True, data.step_index, **avail)
            obs = jnp.concatenate([batch.obs, batch.next_obs[-1:]])  # [T + 1, R, A, D]
            actions = jnp.concatenate([batch.action, final_actions[None]])
            targets = td_lambda_targets(batch.reward, target_values(obs, actions), m.gamma, m.td_lambda)

        critic_params, critic_opt, q_all, cmet = train_critic(
            state.critic_params, state.critic_opt, (batch.obs, batch.action, targets))

        flat = lambda x: x.reshape((length * n_rollouts,) + x.shape[2:])  # noqa: E731
        mask = masks.of(None if batch.avail is None else flat(batch.avail))
        (ploss, (policy_stats, pmet)), pgrads = jax.value_and_grad(policy_loss, has_aux=True)(
            state.policy_params, state.policy_stats, flat(batch.obs), flat(batch.action), flat(q_all), epsilon, mask)
        pupd, policy_opt = policy_tx.update(pgrads, state.policy_opt, state.policy_params)
        policy_params = optax.apply_updates(state.policy_params, pupd)

        critic_updates = state.critic_updates + length
        refresh = (critic_updates - state.last_target_update) >= m.target_update_interval
        target_critic_params = jax.tree.map(lambda t, c: jnp.where(refresh, c, t),
                                            state.target_critic_params, critic_params)
        state = state.replace(critic_params=critic_params, critic_opt=critic_opt,
                              target_critic_params=target_critic_params, policy_params=policy_params,
                              policy_stats=policy_stats, policy_opt=policy_opt, critic_updates=critic_updates,
                              last_target_update=jnp.where(refresh, critic_updates, state.last_target_update))
        metrics = dict(critic_loss=jnp.mean(cmet["critic_loss"]), critic_grad_norm=jnp.mean(cmet["critic_grad_norm"]),
                       td_error_abs=jnp.mean(cmet["td_error_abs"]), policy_loss=ploss, entropy=pmet["entropy"],
                       policy_grad_norm=global_norm(pgrads), advantage_mean=jnp.mean(pmet["advantage"]),
                       epsilon=epsilon)
        return state, metrics

    return Learner(init=init, act=act, update_iteration=update_iteration, metric_names=METRIC_NAMES,
                   networks=dict(policy=policy, critic=critic), optimizers=dict(critic=critic_tx, policy=policy_tx),
                   parameters=lambda s: dict(policy=s.policy_params, critic=s.critic_params), on_policy=True,
                   handles=EVERYTHING)
