"""MADDPG and DDPG, discrete and continuous, as the MAAC authors' ``maddpg-pytorch`` runs them.

Per-agent MLP policies and critics (input batch norm with affine weights),
straight-through Gumbel-Softmax policy gradients, agents updated in order,
one Adam optimiser per network.  With continuous actions (an environment
with ``continuous_actions``; the code's default mode) the policies are
deterministic ``tanh`` heads (last layer ``uniform(+-3e-3)``), the critics
read the action vectors, the target actions are the target policies'
outputs, the policy gradient is the pathwise one through ``tanh``, the
regulariser is on the action instead of the logits, and exploration is the
code's Ornstein-Uhlenbeck noise, annealed (:mod:`maac_jax.continuous`).  ``maddpg``'s critic reads every agent's
observation and action, ``ddpg``'s its own.  What the code computes, the
sequential order and how it is batched, and the departures from the
reference: ``docs/methods.md``.  Shapes: ``B`` batch, ``A`` agents, ``D``
padded observation size, ``U`` actions.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from envs_jax.protocol import action_sizes, is_continuous
from maac_jax.config import MethodConfig, require
from maac_jax.continuous import explore as explore_action
from maac_jax.continuous import check_action_norm, noise_scale, normalises_actions, ou_reset, ou_step
from maac_jax.methods.base import EVERYTHING, ActorCriticState, Exploration, Learner
from maac_jax.methods.critics import true_entries
from maac_jax.methods.sac import NO_MASKS, check_critic_hidden
from maac_jax.networks import (BN_MOMENTUM, ActionMasks, StackedDense, action_masks, batch_norm, input_mask,
                               logit_square_mean, masked)
from maac_jax.optim import global_norm, per_agent_norm, soft_update, torch_adam, torch_clip_by_global_norm

@dataclasses.dataclass(frozen=True)
class DDPGConfig(MethodConfig):
    """DDPG (Discrete)'s settings; defaults: maddpg-pytorch's (``main.py``, ``MADDPG.__init__``).

    Attributes:
      pol_hidden_dim: policy hidden size (MAAC's 128; the code's 64 with ``--hidden-dim 64``).
      critic_hidden_dim: critic hidden size; 0 means "chosen so the method's
        parameter count matches MAAC's at its defaults on this task".
      pi_lr: policy Adam learning rate.
      q_lr: critic Adam learning rate.
      tau: soft target update rate.
      gamma: discount.
      policy_reg: weight of the policy-logit regulariser.
      policy_clip: per-policy gradient norm clip.
      critic_clip: per-critic gradient norm clip (each agent's critic is
        clipped on its own).
      gumbel_temperature: Gumbel-Softmax temperature of the straight-through
        policy gradient (discrete actions).
      n_exploration_episodes / init_noise_scale / final_noise_scale: continuous
        actions: the OU noise's scale falls linearly from ``init`` to
        ``final`` over this many episodes (counted over all rollouts, the
        code's ``ep_i``), then stays at ``final``.
      shared_noise: continuous actions: one OU process per agent whose draws
        drive every rollout (``maddpg-pytorch``'s ``main.py``: its agent's noise
        vector is added to all its threads' actions) instead of one per rollout.
      critic_action_norm: how actions enter the critics' input batch norm:
        ``batch`` (normalised with the batch's statistics, then the affine
        scale and bias, as the observations: the code's ``BatchNorm1d`` over
        the whole input), ``none`` (the affine scale and bias alone; continuous
        actions only) or ``auto`` (``batch`` for discrete actions, ``none`` for
        continuous ones).
    """

    name = "ddpg"
    shared_defaults = dict(num_updates=12)  # the code's n_rollout_threads iterations per round
    auto_critic_hidden = True
    pol_hidden_dim: int = 128
    critic_hidden_dim: int = 0
    pi_lr: float = 0.01
    q_lr: float = 0.01
    tau: float = 0.01
    gamma: float = 0.95
    policy_reg: float = 1e-3
    policy_clip: float = 0.5
    critic_clip: float = 0.5
    gumbel_temperature: float = 1.0
    n_exploration_episodes: int = 25000
    init_noise_scale: float = 0.3
    final_noise_scale: float = 0.0
    shared_noise: bool = False
    critic_action_norm: str = "auto"
    absent_means = dict(critic_action_norm="batch")  # saved before the field existed
    continuous_actions = True

    def ignored_fields(self, continuous: bool) -> dict[str, str]:
        if continuous:
            return {"gumbel_temperature": "continuous actions take the pathwise gradient through tanh, without "
                                          "Gumbel-Softmax"}
        why = "the Ornstein-Uhlenbeck noise explores continuous actions; discrete ones explore by sampling"
        return {name: why for name in ("n_exploration_episodes", "init_noise_scale", "final_noise_scale",
                                       "shared_noise")}

    def validate(self) -> None:
        check_action_norm(self)
        require(self, ">=1", "pol_hidden_dim", "n_exploration_episodes")
        check_critic_hidden(self)
        require(self, ">0", "pi_lr", "q_lr", "policy_clip", "critic_clip", "gumbel_temperature")
        require(self, ">=0", "policy_reg", "init_noise_scale", "final_noise_scale")
        require(self, "(0,1]", "tau")
        require(self, "[0,1]", "gamma")


@dataclasses.dataclass(frozen=True)
class MADDPGConfig(DDPGConfig):
    """MADDPG (Discrete)'s settings: DDPG's and the rule for the other agents' actions.

    Attributes:
      other_actions: the policy update feeds the critic the other agents'
        actions from ``current`` (their current policies' greedy one-hot
        actions, the authors' code) or ``buffer`` (the sampled transition's,
        the paper and openai/maddpg).
    """

    name = "maddpg"
    other_actions: str = "current"

    def validate(self) -> None:
        super().validate()
        if self.other_actions not in ("current", "buffer"):
            raise ValueError(f"other_actions must be 'current' or 'buffer', got {self.other_actions!r}")


GUMBEL_EPS = 1e-20  # the code's sample_gumbel eps
TANH_HEAD_BOUND = 3e-3  # the code's continuous policies: fc3.weight.data.uniform_(-3e-3, 3e-3)


class AffineBatchNorm(nn.Module):
    """``BatchNorm1d`` per agent and feature with affine ``scale`` (init 1) and ``bias`` (init 0).

    Inputs ``[A, B, W]`` (agent-major).  Training mode normalises with the
    batch's biased statistics and, with ``track_running_stats``, moves the
    running averages (momentum 0.1, unbiased variance: PyTorch's rule);
    eval mode uses the running averages.  Parameters and statistics ``[A, W]``.
    An input in parts (a tuple) is normalised part by part, except the parts
    numbered in ``raw_parts``, which get the affine scale and bias alone.
    """

    track_running_stats: bool = True
    raw_parts: tuple = ()

    @nn.compact
    def __call__(self, x, train: bool):
        if isinstance(x, tuple):  # parts of a concatenated input: normalised per feature, so part by part
            if not train or self.track_running_stats:
                raise ValueError("an input in parts needs train=True and no running statistics")
            widths = [p.shape[-1] for p in x]
            shape = (x[0].shape[0], sum(widths))
            scale = self.param("scale", nn.initializers.ones, shape)
            bias = self.param("bias", nn.initializers.zeros, shape)
            out, lo = [], 0
            for n, (p, w) in enumerate(zip(x, widths)):
                y = p if n in self.raw_parts else \
                    batch_norm(p, jnp.mean(p, axis=1, keepdims=True), jnp.var(p, axis=1, keepdims=True))
                out.append(y * scale[:, None, lo:lo + w] + bias[:, None, lo:lo + w])
                lo += w
            return tuple(out)
        if self.raw_parts and not self.is_initializing():
            raise ValueError("an input with raw parts must come in parts (a tuple)")
        shape = (x.shape[0], x.shape[-1])
        scale = self.param("scale", nn.initializers.ones, shape)
        bias = self.param("bias", nn.initializers.zeros, shape)
        if self.track_running_stats:
            ra_mean = self.variable("batch_stats", "mean", lambda: jnp.zeros(shape, x.dtype))
            ra_var = self.variable("batch_stats", "var", lambda: jnp.ones(shape, x.dtype))
        if not train:
            if not self.track_running_stats:
                raise ValueError("a batch norm without running statistics needs train=True")
            y = batch_norm(x, ra_mean.value[:, None, :], ra_var.value[:, None, :])
        else:
            mean, var = jnp.mean(x, axis=1), jnp.var(x, axis=1)
            if self.track_running_stats and not self.is_initializing():
                n = x.shape[1]
                ra_mean.value = (1 - BN_MOMENTUM) * ra_mean.value + BN_MOMENTUM * mean
                ra_var.value = (1 - BN_MOMENTUM) * ra_var.value + BN_MOMENTUM * var * (n / max(n - 1, 1))
            y = batch_norm(x, mean[:, None, :], var[:, None, :])
        return y * scale[:, None, :] + bias[:, None, :]


class StackedMLP(nn.Module):
    """One ``MLPNetwork`` per agent: ``BN(affine) -> fc1 -> ReLU -> fc2 -> ReLU -> fc3`` (``-> tanh``).

    Call with ``x [A, B, W]`` (``agent_axis=0``) or ``[B, A, W]``
    (``agent_axis=1``) and ``train``; returns ``[A, B, out_dim]`` (or
    ``[B, A, out_dim]``).  ``fan_in`` / ``in_mask`` only shape the init (see
    :class:`~maac_jax.networks.StackedDense`), so a module without them
    applies to any agent's slice of the weights.  ``tanh_out``: the code's
    continuous policy (``constrain_out`` without ``discrete_action``): fc3's
    kernel starts in ``+-3e-3`` and the output is ``tanh``.
    """

    hidden_dim: int
    out_dim: int
    fan_in: Sequence[int] | None = None
    in_mask: np.ndarray | None = None
    track_running_stats: bool = True
    agent_axis: int = 0
    tanh_out: bool = False
    raw_parts: tuple = ()

    @nn.compact
    def __call__(self, x, train: bool = False):
        if self.agent_axis == 1:
            x = jnp.swapaxes(x, 0, 1)
        x = AffineBatchNorm(self.track_running_stats, self.raw_parts, name="input_norm")(x, train)
        x = nn.relu(StackedDense(self.hidden_dim, fan_in=self.fan_in, in_mask=self.in_mask, name="fc1")(x))
        x = nn.relu(StackedDense(self.hidden_dim, name="fc2")(x))
        y = StackedDense(self.out_dim, kernel_bound=TANH_HEAD_BOUND if self.tanh_out else None, name="fc3")(x)
        if self.tanh_out:
            y = jnp.tanh(y)
        return jnp.swapaxes(y, 0, 1) if self.agent_axis == 1 else y


def onehot_from_logits(logits):
    """Greedy one-hot ``[..., U]`` (first maximum on ties; the code marks every maximum)."""
    return jax.nn.one_hot(jnp.argmax(logits, axis=-1), logits.shape[-1], dtype=logits.dtype)


def gumbel_noise(key, shape):
    """The code's ``sample_gumbel``: ``-log(-log(u + eps) + eps)``, ``u ~ U[0, 1)``."""
    u = jax.random.uniform(key, shape)
    return -jnp.log(-jnp.log(u + GUMBEL_EPS) + GUMBEL_EPS)


def gumbel_straight_through(logits, gumbel, temperature: float):
    """Hard Gumbel-Softmax sample with the soft sample's gradient.

    ``y = softmax((logits + gumbel) / temperature)``; the value is the one-hot
    of ``argmax y``, the gradient that of ``y``.  Shapes ``[..., U]``.
    """
    y = jax.nn.softmax((logits + gumbel) / temperature, axis=-1)
    return jax.lax.stop_gradient(onehot_from_logits(y) - y) + y


class Networks(NamedTuple):
    """The modules and the critic's input layout of one method on one environment.

    Attributes:
      policy: all policies, ``apply(vars, obs [B, A, D], train) -> logits [B, A, U]``.
      critic: all critics, ``apply({"params": p}, x [A, B, W], train=True) -> [A, B, 1]``.
      one_policy / one_critic: the same on one agent's weights (leading axis 1), agent-major ``[1, B, .]``.
      centralised: ``maddpg`` (all observations and actions) or ``ddpg`` (own only).
      obs_dims: true observation sizes.

    With continuous actions the policies' outputs are the actions (``tanh``)
    and every ``onehot`` below is an action vector ``[..., A, U]``.
    """

    policy: Any
    critic: Any
    one_policy: Any
    one_critic: Any
    centralised: bool
    obs_dims: tuple

    def joint_input(self, obs, onehot):
        """``maddpg``'s critic input ``[B, sum(dims) + A U]``: ``[o_1 .. o_A, a_1 .. a_A]``.

        ``obs [B, A, D]`` (padded), ``onehot [B, A, U]``.
        """
        return jnp.concatenate(self.joint_parts(obs, onehot), axis=-1)

    def joint_parts(self, obs, onehot):
        """The two parts of :meth:`joint_input`: ``([..., sum(dims)], [..., A U])``."""
        return true_entries(obs, self.obs_dims), onehot.reshape(onehot.shape[:-2] + (-1,))

    def critic_parts(self, obs, onehot):
        """Every critic's input as ``(observation part, action part)``, agent-major ``[A, B, .]``.

        The critics apply to the parts as to their concatenation; a gradient wrt the actions then
        never forms the observation columns' cotangent."""
        n_agents = obs.shape[1]
        if self.centralised:
            return tuple(jnp.broadcast_to(x[None], (n_agents,) + x.shape) for x in self.joint_parts(obs, onehot))
        return jnp.swapaxes(obs, 0, 1), jnp.swapaxes(onehot, 0, 1)

    def critic_inputs(self, obs, onehot):
        """Every critic's input, agent-major ``[A, B, W]``."""
        return jnp.concatenate(self.critic_parts(obs, onehot), axis=-1)

    def critic_part(self, obs, onehot, i):
        """Agent ``i``'s critic input in parts, ``([1, B, .], [1, B, .])`` (``i`` may be traced)."""
        if self.centralised:
            return tuple(x[None] for x in self.joint_parts(obs, onehot))
        own = (jax.lax.dynamic_slice_in_dim(obs, i, 1, axis=1), jax.lax.dynamic_slice_in_dim(onehot, i, 1, axis=1))
        return tuple(jnp.swapaxes(x, 0, 1) for x in own)

    def critic_input(self, obs, onehot, i):
        """Agent ``i``'s critic input ``[1, B, W]`` (``i`` may be traced)."""
        return jnp.concatenate(self.critic_part(obs, onehot, i), axis=-1)

    def q_values(self, critic_params, obs, onehot):
        """``Q_i`` of every agent, ``[B, A]``."""
        q = self.critic.apply({"params": critic_params}, self.critic_parts(obs, onehot), train=True)
        return jnp.swapaxes(q[..., 0], 0, 1)


def make_networks(config, obs_dims: Sequence[int], n_actions: int, centralised: bool,
                  continuous: bool = False) -> Networks:
    """``n_actions``: the action count ``U`` (continuous: the action size).  The critics' input batch norm
    leaves the action part unnormalised where ``config.critic_action_norm`` says so
    (:func:`~maac_jax.continuous.normalises_actions`)."""
    raw = () if normalises_actions(config, continuous) else (1,)  # critic_parts: (observations, actions)
    dims = tuple(int(d) for d in obs_dims)
    n_agents, width = len(dims), max(dims)
    policy = StackedMLP(config.pol_hidden_dim, n_actions, fan_in=dims, in_mask=input_mask(dims, width), agent_axis=1,
                        tanh_out=continuous)
    if centralised:
        fan_in = np.full(n_agents, sum(dims) + n_agents * n_actions)
        mask = None
    else:
        fan_in = np.asarray(dims) + n_actions
        mask = np.concatenate([input_mask(dims, width), np.ones((n_agents, n_actions), np.float32)], axis=1)
    critic = StackedMLP(config.critic_hidden_dim, 1, fan_in=tuple(int(f) for f in fan_in), in_mask=mask,
                        track_running_stats=False, raw_parts=raw)
    return Networks(policy=policy, critic=critic,
                    one_policy=StackedMLP(config.pol_hidden_dim, n_actions, tanh_out=continuous),
                    one_critic=StackedMLP(config.critic_hidden_dim, 1, track_running_stats=False, raw_parts=raw),
                    centralised=centralised, obs_dims=dims)


def take(tree, i):
    """Agent ``i``'s slice (leading axis kept, size 1) of every leaf."""
    return jax.tree.map(lambda x: jax.lax.dynamic_slice_in_dim(x, i, 1, axis=0), tree)


def put(tree, part, i):
    """``tree`` with agent ``i``'s slice replaced by ``part`` (leading axis 1)."""
    return jax.tree.map(lambda x, p: jax.lax.dynamic_update_slice_in_dim(x, p, i, axis=0), tree, part)


class ActionForm(NamedTuple):
    """How the policies' outputs become the actions a critic reads, discrete or continuous.

    - ``greedy(out)``: the deterministic action (discrete: the one-hot of the greedy action;
      continuous: the ``tanh`` output itself);
    - ``pathwise(out, gumbel)``: the action of the policy gradient (discrete: the straight-through
      Gumbel-Softmax sample; continuous: the output, differentiated through ``tanh``);
    - ``stored(action, dtype)``: a buffer's actions as critic input (discrete: one-hot; continuous: as they are).
    """

    greedy: Any
    pathwise: Any
    stored: Any


def action_form(continuous: bool, n_actions: int, temperature) -> ActionForm:
    if continuous:
        return ActionForm(greedy=lambda out: out, pathwise=lambda out, gumbel: out,
                          stored=lambda action, dtype: action.astype(dtype))
    return ActionForm(greedy=onehot_from_logits,
                      pathwise=lambda logits, gumbel: gumbel_straight_through(logits, gumbel, temperature),
                      stored=lambda action, dtype: jax.nn.one_hot(action, n_actions, dtype=dtype))


class Losses(NamedTuple):
    target_actions: Any
    critic_loss: Any
    other_actions: Any
    policy_loss: Any


def agent_slice(mask, i):
    """Agent ``i``'s row of a mask ``[..., A, U]`` (``i`` may be traced): ``[..., U]``; ``None`` stays ``None``."""
    return None if mask is None else jax.lax.dynamic_index_in_dim(mask, i, axis=mask.ndim - 2, keepdims=False)


def make_losses(config, nets: Networks, other_actions: str = "current", masks: ActionMasks = NO_MASKS,
                continuous: bool = False) -> Losses:
    """Agent ``i``'s pieces of an update iteration, as pure functions (``i`` may be traced).

    - ``target_actions(target_policy_params, target_policy_stats, next_obs [B, A, D], i)``
      -> ``(onehot [B, A, U], new target stats)``: the target policies' greedy
      actions in training mode (``ddpg``: agent ``i``'s alone is computed, the
      other rows are zero; only its statistics move).
    - ``critic_loss(critic_i, target_critic_i, batch, target_onehot, i)`` -> ``(loss, q [B])``.
    - ``other_actions(policy_params, policy_stats, batch, i)`` -> ``(onehot [B, A, U], new stats)``:
      the other agents' actions of the policy update (``current``: the current
      policies' greedy actions, every policy's statistics move; ``buffer``:
      the batch's; row ``i`` is replaced by the policy loss).
    - ``policy_loss(policy_i, stats_i, critic_i, obs [B, A, D], others [B, A, U], gumbel [B, U], i,
      avail=None)`` -> ``(loss, (new stats_i, logits_i [B, U]))``.

    With ``masks`` the target, other and Gumbel actions are drawn among the
    available actions (``target_actions(..., next_avail=)``, the batch's
    ``avail``) and the logit regulariser averages agent ``i``'s own actions;
    a batch with ``terminal`` flags does not bootstrap past a terminal step.
    ``continuous``: the outputs are actions (:class:`ActionForm`; ``onehot``
    above is then an action vector and ``gumbel`` unused).
    """
    n_actions = nets.policy.out_dim
    gamma, reg = config.gamma, config.policy_reg
    form = action_form(continuous, n_actions, config.gumbel_temperature)

    def own_obs(obs, i):
        return jnp.swapaxes(jax.lax.dynamic_slice_in_dim(obs, i, 1, axis=1), 0, 1)  # [1, B, D]

    def target_actions(target_params, target_stats, next_obs, i, next_avail=None):
        mask = masks.of(next_avail)
        if nets.centralised:
            logits, upd = nets.policy.apply({"params": target_params, "batch_stats": target_stats}, next_obs,
                                            train=True, mutable=["batch_stats"])
            return form.greedy(masked(logits, mask)), upd["batch_stats"]
        logits, upd = nets.one_policy.apply({"params": take(target_params, i), "batch_stats": take(target_stats, i)},
                                            own_obs(next_obs, i), train=True, mutable=["batch_stats"])
        logits = masked(logits, agent_slice(mask, i))
        onehot = jnp.zeros(next_obs.shape[:2] + (n_actions,), next_obs.dtype)
        onehot = jax.lax.dynamic_update_slice_in_dim(onehot, jnp.swapaxes(form.greedy(logits), 0, 1), i, 1)
        return onehot, put(target_stats, upd["batch_stats"], i)

    def critic_loss(critic_i, target_critic_i, batch, target_onehot, i):
        next_q = nets.one_critic.apply({"params": target_critic_i},
                                       nets.critic_part(batch.next_obs, target_onehot, i), train=True)[0, :, 0]
        reward = jax.lax.dynamic_index_in_dim(batch.reward, i, axis=1, keepdims=False)
        if batch.terminal is None:
            y = jax.lax.stop_gradient(reward + gamma * next_q)
        else:
            y = jax.lax.stop_gradient(reward + gamma * (1.0 - batch.terminal) * next_q)
        onehot = form.stored(batch.action, batch.obs.dtype)
        q = nets.one_critic.apply({"params": critic_i}, nets.critic_part(batch.obs, onehot, i), train=True)[0, :, 0]
        return jnp.mean(jnp.square(q - y)), q

    def other_actions_fn(policy_params, policy_stats, batch, i):
        if nets.centralised and other_actions == "current":
            logits, upd = nets.policy.apply({"params": policy_params, "batch_stats": policy_stats}, batch.obs,
                                            train=True, mutable=["batch_stats"])
            logits = masks.apply(logits, batch.avail)
            return jax.lax.stop_gradient(form.greedy(logits)), upd["batch_stats"]
        return form.stored(batch.action, batch.obs.dtype), policy_stats

    def policy_loss(policy_i, stats_i, critic_i, obs, others, gumbel, i, avail=None):
        raw, upd = nets.one_policy.apply({"params": policy_i, "batch_stats": stats_i}, own_obs(obs, i),
                                         train=True, mutable=["batch_stats"])
        raw = raw[0]
        logits = masked(raw, agent_slice(masks.of(avail), i))
        action = form.pathwise(logits, gumbel)
        actions = jax.lax.dynamic_update_slice_in_dim(others, action[:, None, :], i, axis=1)
        q = nets.one_critic.apply({"params": jax.lax.stop_gradient(critic_i)},
                                  nets.critic_part(obs, actions, i), train=True)[0, :, 0]
        loss = -jnp.mean(q) + reg * logit_square_mean(raw, agent_slice(masks.counts, i), (0, 1))
        return loss, (upd["batch_stats"], logits)

    return Losses(target_actions, critic_loss, other_actions_fn, policy_loss)


def critic_optimizer(config) -> optax.GradientTransformation:
    """One critic's: clip its gradient to ``critic_clip``, then Adam (applied to one agent's slice)."""
    return optax.chain(torch_clip_by_global_norm(config.critic_clip), torch_adam(config.q_lr))


def policy_optimizer(config) -> optax.GradientTransformation:
    """One policy's: clip its gradient to ``policy_clip``, then Adam (applied to one agent's slice)."""
    return optax.chain(torch_clip_by_global_norm(config.policy_clip), torch_adam(config.pi_lr))


def action_rms(actions):
    """Root mean square of continuous actions ``[B, U]`` (1: saturated at +-1) -> ``[]``."""
    return jnp.sqrt(jnp.mean(jnp.square(actions)))


def entropy(logits):
    """Entropy of ``softmax(logits)``, averaged over the leading batch axis: ``[B, U] -> []``."""
    log_p = jax.nn.log_softmax(logits, axis=-1)
    return -jnp.mean(jnp.sum(jnp.exp(log_p) * log_p, axis=-1))


def make_learner(config, env, centralised: bool):
    """The MADDPG (``centralised``) or DDPG learner (see the module docstring)."""
    m = config.method
    continuous = is_continuous(env)
    n_agents, width, n_actions = env.n_agents, env.max_obs_dim, max(action_sizes(env))
    masks = NO_MASKS if continuous else action_masks(env)
    own_counts = None if masks.counts is None else jnp.asarray(masks.counts)[:, None, :]  # agent-major [A, 1, U]
    nets = make_networks(m, env.obs_dims, n_actions, centralised, continuous)
    rule = m.other_actions if centralised else "buffer"
    losses = make_losses(m, nets, rule, masks, continuous)
    form = action_form(continuous, n_actions, m.gumbel_temperature)
    critic_tx, policy_tx = critic_optimizer(m), policy_optimizer(m)

    def init(k_pol, k_crit):
        dummy_obs = jnp.zeros((2, n_agents, width))
        pvars = nets.policy.init(k_pol, dummy_obs, train=False)
        cparams = nets.critic.init(k_crit, nets.critic_inputs(dummy_obs, jnp.zeros((2, n_agents, n_actions))),
                                   train=True)["params"]
        # one optimiser per agent, as the code's: states stacked on the agent axis
        return ActorCriticState(policy_params=pvars["params"], policy_stats=pvars["batch_stats"],
                           target_policy_params=pvars["params"], target_policy_stats=pvars["batch_stats"],
                           critic_params=cparams, target_critic_params=cparams,
                           policy_opt=jax.vmap(policy_tx.init)(pvars["params"]),
                           critic_opt=jax.vmap(critic_tx.init)(cparams))

    def act(state: ActorCriticState, obs, key, explore: bool, step=None, avail=None, noise=None):
        """Actions ``[..., A]`` for ``obs [..., A, D]`` (running statistics): exploring, the hard
        Gumbel-Softmax sample (a categorical sample of the logits); else greedy (among the available
        actions).  Continuous: ``[..., A, U]``, the policies' outputs, plus (exploring, with the OU
        state ``noise [..., A, U]`` and ``step``) the annealed noise, clipped to ``[-1, 1]``."""
        flat = obs.reshape((-1,) + obs.shape[-2:])
        logits = nets.policy.apply({"params": state.policy_params, "batch_stats": state.policy_stats}, flat,
                                   train=False)
        if continuous:
            action = logits.reshape(obs.shape[:-1] + (n_actions,))
            if not explore or noise is None or step is None:
                return action
            episode = (step // config.episode_length) * config.n_rollouts  # the code's ep_i
            scale = noise_scale(episode, m.n_exploration_episodes, m.init_noise_scale, m.final_noise_scale)
            return explore_action(action, noise, scale)
        del step, noise
        logits = masks.apply(logits, avail)
        actions = jax.random.categorical(key, logits, axis=-1) if explore else jnp.argmax(logits, -1)
        return actions.reshape(obs.shape[:-1])

    agents = jnp.arange(n_agents)
    sequential = centralised and rule == "current"  # only then does agent i's policy loss read agents j < i

    def moved_stats(stats, x, own_only: bool):
        """Running statistics after the iteration's ``A`` training-mode forwards of one set of policies.

        Step ``i`` moves every policy's statistics (``own_only``: agent ``i``'s alone) with the
        statistics of minibatch ``i``'s input ``x[i] [B, A, D]``.  The input batch norm is the
        network's first layer, so those statistics depend on the minibatch only, not on the
        weights: the ``A`` moves are a fold over precomputed means and variances, in agent order.
        """
        n = x.shape[1]
        mean, var = jnp.mean(x, axis=1), jnp.var(x, axis=1)  # [A_step, A, D]

        def step(s, xs):
            i, m, v = xs
            new = dict(mean=(1 - BN_MOMENTUM) * s["mean"] + BN_MOMENTUM * m,
                       var=(1 - BN_MOMENTUM) * s["var"] + BN_MOMENTUM * v * (n / max(n - 1, 1)))
            if own_only:
                sel = (agents == i)[:, None]
                new = jax.tree.map(lambda a, b: jnp.where(sel, a, b), new, s)
            return new, None

        moved, _ = jax.lax.scan(step, stats["input_norm"], (agents, mean, var))
        return {"input_norm": moved}

    def update_iteration(state, data, key):
        """Every agent's critic and policy update in agent order, then the soft target updates.

        Agent ``i``'s critic update reads only fixed inputs (its minibatch, the target networks, its
        own critic), so the ``A`` critic updates run as one batched update; so do the policy updates
        unless agent ``i``'s loss reads the other agents' current policies (``maddpg`` with
        ``other_actions='current'``), where a ``lax.scan`` over the agent index gives agent ``i``
        the policies of agents ``j < i`` already updated.  Same numbers as the code's loop.
        """
        keys = jax.vmap(jax.random.split)(jax.random.split(key, n_agents))  # agent i: (sample, gumbel)
        batches = jax.vmap(lambda k: data.sample(k, config.batch_size))(keys[:, 0])  # leaves [A, B, ...]
        if continuous:  # the pathwise gradient needs no draws
            gumbels = jnp.zeros((n_agents, config.batch_size, n_actions))
        else:
            gumbels = jax.vmap(lambda k: gumbel_noise(k, (config.batch_size, n_actions)))(keys[:, 1])
        pp, ps, cp = state.policy_params, state.policy_stats, state.critic_params
        diag = lambda x: x[agents, :, agents]  # noqa: E731  [A_mb, B, A, ...] -> [A, B, ...]: agent i on minibatch i
        buffer_onehot = form.stored(batches.action, batches.obs.dtype)  # [A_mb, B, A, U]

        def own_mask(avail):
            """Agent ``i``'s mask on minibatch ``i``, agent-major ``[A, B, U]`` (or the counts' ``[A, 1, U]``;
            ``None``)."""
            return own_counts if avail is None else diag(masks.of(avail))

        def parts(obs, onehot):
            """Each critic's input on its own minibatch, ``([A, B, .], [A, B, .])``, from ``[A_mb, B, A, .]``."""
            if centralised:
                return nets.joint_parts(obs, onehot)
            return diag(obs), diag(onehot)

        def policy_logits(params, stats, obs):  # training mode (the batch's statistics): [B, A, D] -> [B, A, U]
            return nets.policy.apply({"params": params, "batch_stats": stats}, obs, train=True,
                                     mutable=["batch_stats"])[0]

        def stacked_policy(params, obs):  # the same, agent-major [A, B, U]
            return jnp.swapaxes(policy_logits(params, ps, obs), 0, 1)

        # critics: agent i on minibatch i against the (fixed) target policies' greedy actions
        if centralised:  # every target policy on every minibatch
            target_logits = jax.vmap(functools.partial(
                policy_logits, state.target_policy_params, state.target_policy_stats))(batches.next_obs)
            target_logits = masks.apply(target_logits, batches.next_avail)
            target_onehot = form.greedy(target_logits)
            next_x = parts(batches.next_obs, target_onehot)
        else:  # own only: the diagonal
            own_next = diag(batches.next_obs)  # [A, B, D]
            next_x = own_next, form.greedy(masked(jnp.swapaxes(policy_logits(
                state.target_policy_params, state.target_policy_stats, jnp.swapaxes(own_next, 0, 1)), 0, 1),
                own_mask(batches.next_avail)))
        next_q = nets.critic.apply({"params": state.target_critic_params}, next_x, train=True)[..., 0]
        if batches.terminal is None:
            y = jax.lax.stop_gradient(diag(batches.reward) + m.gamma * next_q)  # [A, B]
        else:  # minibatch i's terminal flags [A, B]
            y = jax.lax.stop_gradient(diag(batches.reward) + m.gamma * (1.0 - batches.terminal) * next_q)
        x = parts(batches.obs, buffer_onehot)

        def critic_loss(params):
            mse = jnp.mean(jnp.square(nets.critic.apply({"params": params}, x, train=True)[..., 0] - y), axis=1)
            return jnp.sum(mse), mse

        (_, mse), cgrad = jax.value_and_grad(critic_loss, has_aux=True)(cp)
        critic_norm = per_agent_norm(cgrad)
        upd, copt = jax.vmap(critic_tx.update)(cgrad, state.critic_opt, cp)  # each agent clipped on its own
        cp = optax.apply_updates(cp, upd)

        if sequential:
            policy_vg = jax.value_and_grad(losses.policy_loss, has_aux=True)

            def policy_step(carry, xs):
                pp, popt = carry
                batch, gumbel, i = xs
                others, _ = losses.other_actions(pp, ps, batch, i)
                policy_i = take(pp, i)
                (ploss, (_, logits)), pgrad = policy_vg(policy_i, take(ps, i), take(cp, i), batch.obs, others,
                                                        gumbel, i, batch.avail)
                popt_i = take(popt, i)
                upd, popt_i = policy_tx.update(pgrad, popt_i, policy_i)
                pp, popt = put(pp, optax.apply_updates(policy_i, upd), i), put(popt, popt_i, i)
                return (pp, popt), (ploss, global_norm(pgrad), spread(logits))

            (pp, popt), (ploss, policy_norm, ent) = jax.lax.scan(
                policy_step, (pp, state.policy_opt), (batches, gumbels, agents))
        else:  # agent i's loss reads only its own policy: all agents at once
            own_obs = jnp.swapaxes(diag(batches.obs), 0, 1)  # [B, A, D]
            eye = (agents[:, None] == agents[None, :])[:, None, :, None]  # [A_mb, 1, A, 1]

            def policy_loss(params):
                raw = stacked_policy(params, own_obs)  # [A, B, U]
                logits = masked(raw, own_mask(batches.avail))
                action = form.pathwise(logits, gumbels)
                onehot = jnp.where(eye, action[:, :, None, :], buffer_onehot)
                q = nets.critic.apply({"params": jax.lax.stop_gradient(cp)}, parts(batches.obs, onehot),
                                      train=True)[..., 0]
                loss = -jnp.mean(q, axis=1) + m.policy_reg * logit_square_mean(raw, own_counts, (1, 2))
                return jnp.sum(loss), (loss, logits)

            (_, (ploss, logits)), pgrad = jax.value_and_grad(policy_loss, has_aux=True)(pp)
            policy_norm, ent = per_agent_norm(pgrad), jax.vmap(spread)(logits)
            upd, popt = jax.vmap(policy_tx.update)(pgrad, state.policy_opt, pp)
            pp = optax.apply_updates(pp, upd)

        state = state.replace(
            policy_params=pp, policy_opt=popt, critic_params=cp, critic_opt=copt,
            policy_stats=moved_stats(ps, batches.obs, own_only=not sequential),
            target_policy_stats=moved_stats(state.target_policy_stats, batches.next_obs, own_only=not centralised),
            target_critic_params=soft_update(state.target_critic_params, cp, m.tau),
            target_policy_params=soft_update(state.target_policy_params, pp, m.tau))
        metrics = {"critic_loss": jnp.sum(mse), "critic_grad_norm": critic_norm, "policy_loss": ploss,
                   "policy_grad_norm": policy_norm, spread_name: ent}
        return state, metrics

    # the policies' spread: discrete, the entropy of softmax(logits); continuous, the actions' RMS
    spread, spread_name = (action_rms, "action_rms") if continuous else (entropy, "entropy")
    names = ("critic_loss", "critic_grad_norm", "policy_loss", spread_name, "policy_grad_norm")
    noise = None
    if continuous:
        noise = Exploration(init=lambda r: ou_reset((r, n_agents, n_actions)),
                            step=lambda x, key, fresh: ou_step(jnp.where(fresh[:, None, None], 0.0, x), key,
                                                               shared=m.shared_noise))
    return Learner(init=init, act=act, update_iteration=update_iteration, metric_names=names,
                   networks=dict(policy=nets.policy, critic=nets.critic),
                   optimizers=dict(critic=critic_tx, policy=policy_tx),
                   parameters=lambda s: dict(policy=s.policy_params, critic=s.critic_params), handles=EVERYTHING,
                   noise=noise)


def build_maddpg(config, env):
    return make_learner(config, env, centralised=True)


def build_ddpg(config, env):
    return make_learner(config, env, centralised=False)
