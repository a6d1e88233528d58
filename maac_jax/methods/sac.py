"""Soft actor-critic with the multi-agent advantage baseline, over a choice of critics.

MAAC is this learner with the attention critic (:mod:`maac_jax.methods.maac`);
the baselines MAAC (Uniform), MADDPG+SAC and COMA+SAC swap only the critic.
One iteration, as the reference's ``AttentionSAC`` runs it: sample a batch,
one critic update (target from the target policies' sampled next actions and
the target critic, entropy term ``-log pi / reward_scale``), one update of
all policies (all agents' actions sampled from the current policies,
advantage against ``b = sum_a pi(a) Q(a, a_-i)``), then a soft update of
every target.  ``docs/semantics.md`` ("MAAC training as the reference runs
it") is the specification of the losses.  Shapes: ``B`` batch, ``A``
agents, ``D`` padded observation size, ``U`` actions.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from envs_jax.protocol import action_sizes, is_continuous
from maac_jax.buffer import Batch
from maac_jax.config import MethodConfig, require
from maac_jax.continuous import TanhGaussian, check_action_norm, gaussian_policies
from maac_jax.methods.base import EVERYTHING, ActorCriticState, Learner
from maac_jax.networks import ActionMasks, Policies, action_masks, logit_square_mean
from maac_jax.optim import (global_norm, per_agent_clip, per_agent_norm, soft_update, torch_adam,
                            torch_clip_by_global_norm)


@dataclasses.dataclass(frozen=True)
class SACConfig(MethodConfig):
    """The settings every soft actor-critic method reads (defaults: the authors' MAAC code).

    Attributes:
      pol_hidden_dim: policy hidden size.
      critic_hidden_dim: critic hidden size; for a baseline's critic 0 means
        "chosen so the method's parameter count matches MAAC's at its defaults
        on this task" (``python -m experiments.methods``).
      pi_lr: policy Adam learning rate.
      q_lr: critic Adam learning rate.
      tau: soft target update rate (MAAC's code's 0.001; the paper says 0.005).
      gamma: discount.
      reward_scale: SAC reward scale (entropy temperature ``1/reward_scale``).
      critic_weight_decay: L2 decay added to the critic's gradient (Adam style).
      policy_reg: weight of the policy-logit regulariser.
      critic_clip_per_agent: the critic gradient is clipped to this times
        the number of agents.
      policy_clip: per-policy gradient norm clip.
      baseline_samples: continuous actions: ``K``, the own actions sampled
        per transition to estimate the baseline ``b_i = E_{a_i' ~ pi_i}
        Q_i(o, (a_i', a_-i))`` (an unbiased estimate for any ``K``; see
        :func:`make_continuous_losses` for the measured choice).
      auto_entropy: learn each agent's temperature ``alpha_i`` (in place of
        the fixed ``1 / reward_scale``): ``on``, ``off``, or ``auto`` (on for
        continuous actions, brax's SAC convention; off for discrete ones, the
        paper's fixed temperature).  ``log alpha_i`` starts at ``log
        init_alpha`` and takes an Adam step (``alpha_lr``) per update iteration
        on brax's alpha loss ``alpha_i sg(H_i - target_i)``, ``H_i`` the
        policy's entropy in the policy update (continuous: ``-mean log pi_i``
        of its draws; discrete: the exact entropy, mean over the batch).
      init_alpha: the temperature the tuning starts at (brax's SAC: 1).
      alpha_lr: that Adam's learning rate (brax's SAC: 3e-4).
      target_entropy_scale: continuous actions: the target entropy is
        ``-target_entropy_scale * action_dims[i]`` (brax's SAC: 0.5; the SAC
        paper's: 1).
      target_entropy_fraction: discrete actions: the target entropy is this
        fraction of ``log`` of the agent's available actions (mean over the
        batch where they change from state to state).
      max_std: continuous actions: the upper bound on the squashed Gaussian's
        pre-tanh standard deviation (``std = min(softplus(raw) + 1e-3,
        max_std)``; a wider Gaussian only piles its mass at the action
        bounds, ``tanh(N(0, 1))`` already spreads over ``(-1, 1)``).
      critic_action_norm: how actions enter the critic: ``batch`` (normalised
        with the batch's statistics, as the observations: the reference code's
        rule), ``none`` (as they are; continuous actions only) or ``auto``
        (``batch`` for discrete actions, ``none`` for continuous ones).
    """

    pol_hidden_dim: int = 128
    critic_hidden_dim: int = 128
    pi_lr: float = 0.001
    q_lr: float = 0.001
    tau: float = 0.001
    gamma: float = 0.99
    reward_scale: float = 100.0
    critic_weight_decay: float = 1e-3
    policy_reg: float = 1e-3
    critic_clip_per_agent: float = 10.0
    policy_clip: float = 0.5
    baseline_samples: int = 8
    auto_entropy: str = "auto"
    init_alpha: float = 1.0
    alpha_lr: float = 3e-4
    target_entropy_scale: float = 0.5
    target_entropy_fraction: float = 0.5
    max_std: float = 1.0
    critic_action_norm: str = "auto"
    # saved before these existed (or while auto_entropy was a bool): what those runs did
    absent_means = dict(critic_action_norm="batch", auto_entropy="off", max_std=float("inf"))
    legacy_values = dict(auto_entropy={True: "on", False: "off"})

    @classmethod
    def upgraded(cls, saved: dict) -> dict:
        """Before ``init_alpha`` existed a learned temperature started at ``1 / reward_scale`` (and the reward
        scale did nothing else): such a config reads with that ``init_alpha`` and the default reward scale,
        which a learned temperature ignores."""
        out = super().upgraded(saved)
        if "init_alpha" not in saved and out.get("auto_entropy") in (True, "on"):
            out["init_alpha"] = 1.0 / float(out.get("reward_scale", cls.reward_scale))
            out["reward_scale"] = cls.reward_scale
        return out

    def tunes_temperature(self, continuous: bool) -> bool:
        """Whether the temperature is learned on an environment with (``continuous``) or without action vectors."""
        return self.auto_entropy == "on" or (self.auto_entropy == "auto" and continuous)

    def ignored_fields(self, continuous: bool) -> dict[str, str]:
        out = {}
        if self.tunes_temperature(continuous):
            out["reward_scale"] = (f"the temperature is learned (auto_entropy {self.auto_entropy}), starting at "
                                   f"init_alpha; auto_entropy off gives the fixed 1 / reward_scale")
        else:
            why = f"auto_entropy is {self.auto_entropy} here (the temperature is the fixed 1 / reward_scale)"
            out.update(dict.fromkeys(("init_alpha", "alpha_lr", "target_entropy_scale", "target_entropy_fraction"),
                                     why))
        if continuous:
            out["target_entropy_fraction"] = "it sets discrete actions' target entropy (continuous: " \
                                             "target_entropy_scale)"
        else:
            why = "discrete actions"
            out["baseline_samples"] = "discrete actions take the exact baseline over each agent's actions"
            out["target_entropy_scale"] = f"it sets continuous actions' target entropy ({why}: " \
                                          f"target_entropy_fraction)"
            out["max_std"] = f"it bounds the squashed Gaussian of continuous actions ({why})"
        return out

    def validate(self) -> None:
        check_action_norm(self)
        if self.auto_entropy not in ("auto", "on", "off"):
            raise ValueError(f"auto_entropy must be auto, on or off, got {self.auto_entropy!r}")
        require(self, ">=1", "pol_hidden_dim", "baseline_samples")
        require(self, ">0", "alpha_lr", "init_alpha", "max_std")
        require(self, ">=0", "target_entropy_scale")
        require(self, "[0,1]", "target_entropy_fraction")
        check_critic_hidden(self)
        require(self, ">0", "pi_lr", "q_lr", "reward_scale", "critic_clip_per_agent", "policy_clip")
        require(self, ">=0", "critic_weight_decay", "policy_reg")
        require(self, "(0,1]", "tau")
        require(self, "[0,1]", "gamma")


def check_critic_hidden(config) -> None:
    """``critic_hidden_dim`` >= 1, or >= 0 where 0 means "matched to MAAC's parameter count"."""
    if config.auto_critic_hidden and config.critic_hidden_dim < 0:
        raise ValueError(f"critic_hidden_dim must be >= 0 (0: match MAAC's parameter count), "
                         f"got {config.critic_hidden_dim}")
    if not config.auto_critic_hidden and config.critic_hidden_dim < 1:
        raise ValueError(f"critic_hidden_dim must be >= 1 for method {config.name}, got {config.critic_hidden_dim}")


@dataclasses.dataclass(frozen=True)
class LossConfig:
    gamma: float = 0.99
    reward_scale: float = 100.0
    policy_reg: float = 1e-3


def sample_actions(key: jax.Array, logits: jax.Array):
    """Samples ``[B, A]`` actions and returns ``(actions, log_pi, log_probs)``."""
    actions = jax.random.categorical(key, logits, axis=-1)
    log_probs = jax.nn.log_softmax(logits, axis=-1)
    log_pi = jnp.take_along_axis(log_probs, actions[..., None], axis=-1)[..., 0]
    return actions, log_pi, log_probs


NO_MASKS = ActionMasks(counts=None, dynamic=False)


def make_losses(policy: Policies, critic, cfg: LossConfig, regulariser=None, critic_metrics=None,
                masks: ActionMasks = NO_MASKS):
    """Returns ``(critic_loss, policy_loss)`` of soft actor-critic with the multi-agent baseline.

    ``critic`` is any module called as ``critic(obs, actions) -> (q [B, A],
    all_q [B, A, U], aux)``; ``regulariser(aux) -> [A]`` is added to the
    critic loss and ``critic_metrics(aux)`` to its metrics (MAAC: the
    attention-logit penalty and the attention entropy; default: nothing).

    ``critic_loss(critic_params, target_critic_params, target_policy_vars, batch, key)``
    returns ``(loss, metrics)``; ``policy_loss(policy_params, policy_stats,
    critic_params, obs, key)`` returns ``(loss, (new_policy_stats, metrics))``.
    Gradients with respect to the first argument are the reference's (before
    the shared-gradient scaling and clipping, which the optimiser applies).

    Beyond the paper's tasks: a batch with ``terminal`` flags does not
    bootstrap past a terminal step (target ``r + (1 - d)(gamma Q' - log pi' /
    reward_scale)``: neither the next value nor the next entropy term); with
    ``masks`` (agents' action counts, available actions: ``policy_loss(...,
    avail=)``, the batch's ``next_avail``) unavailable actions get no
    probability in sampling, the baseline or the entropy, and the logit
    regulariser averages each agent's own actions.
    """
    regulariser = regulariser or (lambda aux: 0.0)
    critic_metrics = critic_metrics or (lambda aux: {})

    def critic_loss(critic_params, target_critic_params, target_policy_vars, batch: Batch, key, temperature=None):
        """``temperature`` ``[A]``: the learned ``alpha`` (``auto_entropy``); ``None``: ``1 / reward_scale``."""
        # Target policies and target critic run in training mode in the
        # reference: their batch norms use the statistics of this batch.
        next_logits, _ = policy.apply(target_policy_vars, batch.next_obs, train=True, mutable=["batch_stats"])
        next_logits = masks.apply(next_logits, batch.next_avail)
        next_actions, next_log_pi, _ = sample_actions(key, next_logits)
        next_q, _, _ = critic.apply({"params": target_critic_params}, batch.next_obs, next_actions)
        if temperature is None:  # the reference's form, divided by the reward scale
            entropy_term = next_log_pi / cfg.reward_scale
        else:
            entropy_term = temperature * next_log_pi
        if batch.terminal is None:
            target = batch.reward + cfg.gamma * next_q - entropy_term
        else:
            live = 1.0 - batch.terminal[:, None]
            target = batch.reward + live * (cfg.gamma * next_q - entropy_term)
        target = jax.lax.stop_gradient(target)
        q, _, aux = critic.apply({"params": critic_params}, batch.obs, batch.action)
        mse = jnp.mean(jnp.square(q - target), axis=0)  # [A]
        loss = jnp.sum(mse) + jnp.sum(regulariser(aux))
        metrics = dict(critic_loss=loss, critic_mse=mse, **critic_metrics(aux))
        return loss, metrics

    def policy_loss(policy_params, policy_stats, critic_params, obs, key, avail=None, temperature=None):
        raw, updates = policy.apply(
            {"params": policy_params, "batch_stats": policy_stats}, obs, train=True, mutable=["batch_stats"]
        )
        logits = masks.apply(raw, avail)
        actions, log_pi, log_probs = sample_actions(key, logits)
        probs = jax.nn.softmax(logits, axis=-1)
        q, all_q, _ = critic.apply({"params": jax.lax.stop_gradient(critic_params)}, obs, actions)
        baseline = jnp.sum(all_q * probs, axis=-1)  # multi-agent advantage baseline b
        advantage = q - baseline
        entropy_term = log_pi / cfg.reward_scale if temperature is None else temperature * log_pi
        signal = jax.lax.stop_gradient(entropy_term - advantage)
        per_agent = jnp.mean(log_pi * signal, axis=0) + cfg.policy_reg * logit_square_mean(raw, masks.counts, (0, 2))
        entropy = -jnp.mean(jnp.sum(log_probs * probs, axis=-1), axis=0)
        metrics = dict(policy_loss=per_agent, entropy=entropy)
        return jnp.sum(per_agent), (updates["batch_stats"], metrics)

    return critic_loss, policy_loss


def make_continuous_losses(policy, dist, critic, cfg: LossConfig, n_samples: int, regulariser=None,
                           critic_metrics=None):
    """:func:`make_losses` for continuous actions: squashed-Gaussian policies (``dist``, a
    :class:`~maac_jax.continuous.TanhGaussian`) and a critic ``critic(obs, actions [B, A, U],
    own_samples=None) -> (q [B, A], sample_q [K, B, A] or None, aux)``.

    Critic target, as the discrete one: ``r + gamma Q'(o', a') - log pi'(a') / reward_scale`` with
    ``a'`` sampled from the target policies (``1 / reward_scale`` is the temperature ``alpha``; both
    losses take a learned ``temperature [A]`` instead, ``auto_entropy``).  Policy loss, MAAC's score-function form with the
    multi-agent baseline: for all agents' actions ``a ~ pi`` (current policies), ``mean[log pi_i(a_i)
    sg(log pi_i(a_i) / reward_scale - (Q_i(o, a) - b_i))]`` where ``b_i`` is the mean of
    ``Q_i(o, (a_i'^k, a_-i))`` over ``K = n_samples`` fresh draws ``a_i'^k ~ pi_i`` (not reusing
    ``a_i``, so the baseline stays independent of it and the gradient unbiased).  The gradient is
    the score function's: ``log pi_i`` is differentiated at the sampled pre-tanh action held fixed.
    The regulariser averages the squares of each agent's own policy outputs (``loc`` and raw scale);
    ``entropy`` is the one-sample estimate ``-mean log pi``.

    Choice of ``K`` (default 8): ``python -m benchmarks.baseline_samples`` (Cooperative Navigation,
    default sizes, batch 1024, after 20 episode batches, 32 draws per ``K``, this 2-core CPU;
    ``results/benchmarks/baseline_samples.txt``): the policy gradient's relative variance
    ``E|g - Eg|^2 / |Eg|^2`` is 0.47 at ``K = 1``, 0.41 at 2, 0.35 at 4, 0.34 at 8, 0.30 at 16 and
    0.33 at 32 (the floor is the draw of the actions themselves), and an update iteration costs
    1.00, 0.89, 1.03, 1.08, 1.23 and 1.97 times ``K = 1``'s: 8 takes most of the reduction for 8 %
    more time.  There is no bias to trade: the estimate is unbiased for every ``K``.
    """
    regulariser = regulariser or (lambda aux: 0.0)
    critic_metrics = critic_metrics or (lambda aux: {})
    out_mask = np.concatenate([dist.mask, dist.mask], axis=1)  # [A, 2U]: loc and scale entries
    counts = None if out_mask.all() else out_mask

    def critic_loss(critic_params, target_critic_params, target_policy_vars, batch: Batch, key, temperature=None):
        """``temperature`` ``[A]``: the learned ``alpha`` (``auto_entropy``); ``None``: ``1 / reward_scale``."""
        alpha = 1.0 / cfg.reward_scale if temperature is None else temperature
        next_params, _ = policy.apply(target_policy_vars, batch.next_obs, train=True, mutable=["batch_stats"])
        nxt = dist.sample(next_params, key)
        next_q, _, _ = critic.apply({"params": target_critic_params}, batch.next_obs, nxt.action)
        if batch.terminal is None:
            target = batch.reward + cfg.gamma * next_q - alpha * nxt.log_prob
        else:
            live = 1.0 - batch.terminal[:, None]
            target = batch.reward + live * (cfg.gamma * next_q - alpha * nxt.log_prob)
        target = jax.lax.stop_gradient(target)
        q, _, aux = critic.apply({"params": critic_params}, batch.obs, batch.action)
        mse = jnp.mean(jnp.square(q - target), axis=0)  # [A]
        loss = jnp.sum(mse) + jnp.sum(regulariser(aux))
        return loss, dict(critic_loss=loss, critic_mse=mse, **critic_metrics(aux))

    def policy_loss(policy_params, policy_stats, critic_params, obs, key, avail=None, temperature=None):
        del avail  # continuous actions have no availability masks
        alpha = 1.0 / cfg.reward_scale if temperature is None else temperature
        raw, updates = policy.apply(
            {"params": policy_params, "batch_stats": policy_stats}, obs, train=True, mutable=["batch_stats"])
        k_act, k_base = jax.random.split(key)
        drawn = jax.lax.stop_gradient(dist.sample(raw, k_act))
        log_pi = dist.log_prob(raw, drawn.pre_tanh)  # the score function: the draw held fixed
        own = jax.lax.stop_gradient(dist.sample(jnp.broadcast_to(raw, (n_samples,) + raw.shape), k_base).action)
        q, sample_q, _ = critic.apply({"params": jax.lax.stop_gradient(critic_params)}, obs, drawn.action,
                                      own_samples=own)
        advantage = q - jnp.mean(sample_q, axis=0)
        signal = jax.lax.stop_gradient(alpha * log_pi - advantage)
        per_agent = jnp.mean(log_pi * signal, axis=0) + cfg.policy_reg * logit_square_mean(raw, counts, (0, 2))
        metrics = dict(policy_loss=per_agent, entropy=-jnp.mean(log_pi, axis=0))
        return jnp.sum(per_agent), (updates["batch_stats"], metrics)

    return critic_loss, policy_loss


class CriticParts(NamedTuple):
    """A critic for the SAC learner.

    Attributes:
      module: flax module, ``(obs [B, A, D], actions) -> (q [B, A], all_q [B, A, U], aux)``.
      shared: top-level parameter names whose gradients are divided by the number of agents.
      regulariser: ``aux -> [A]`` added to the critic loss (``None``: nothing).
      metrics: ``aux -> dict`` of extra critic metrics (``None``: none).
      metric_names: the keys ``metrics`` returns, in CSV order.
    """

    module: Any
    shared: tuple = ()
    regulariser: Callable | None = None
    metrics: Callable | None = None
    metric_names: tuple = ()


def loss_config(config: SACConfig) -> LossConfig:
    return LossConfig(gamma=config.gamma, reward_scale=config.reward_scale, policy_reg=config.policy_reg)


def scale_shared(grads, n_agents: int, shared: tuple):
    """Divides the gradients of the critic's shared parts by the number of agents."""
    return {k: (jax.tree.map(lambda g: g / n_agents, v) if k in shared else v) for k, v in grads.items()}


def critic_optimizer(config, n_agents: int) -> optax.GradientTransformation:
    """Clip to ``critic_clip_per_agent * N``, then Adam-style L2 decay, then Adam."""
    return optax.chain(
        torch_clip_by_global_norm(config.critic_clip_per_agent * n_agents),
        optax.add_decayed_weights(config.critic_weight_decay),
        torch_adam(config.q_lr),
    )


def policy_optimizer(config) -> optax.GradientTransformation:
    """Each policy clipped to ``policy_clip`` on its own, then Adam."""
    return optax.chain(per_agent_clip(config.policy_clip), torch_adam(config.pi_lr))


def make_sac_learner(config, env, critic_parts: CriticParts) -> Learner:
    """The SAC learner (see module docstring) of ``config`` (a ``TrainConfig`` whose method config is
    a :class:`SACConfig`) over ``critic_parts``."""
    m = config.method
    continuous = is_continuous(env)
    n_agents, obs_dim, n_actions = env.n_agents, env.max_obs_dim, max(action_sizes(env))
    critic = critic_parts.module
    if continuous:
        masks = NO_MASKS
        dist = TanhGaussian(env.action_dims, max_std=m.max_std)
        policy = gaussian_policies(obs_dims=tuple(env.obs_dims), action_dims=tuple(env.action_dims),
                                  hidden_dim=m.pol_hidden_dim)
        critic_loss, policy_loss = make_continuous_losses(
            policy, dist, critic, loss_config(m), m.baseline_samples, regulariser=critic_parts.regulariser,
            critic_metrics=critic_parts.metrics)
        dummy_actions = jnp.zeros((2, n_agents, n_actions))
    else:
        masks = action_masks(env)
        policy = Policies(obs_dims=tuple(env.obs_dims), n_actions=n_actions, hidden_dim=m.pol_hidden_dim)
        critic_loss, policy_loss = make_losses(policy, critic, loss_config(m), regulariser=critic_parts.regulariser,
                                               critic_metrics=critic_parts.metrics, masks=masks)
        dummy_actions = jnp.zeros((2, n_agents), jnp.int32)
    critic_tx = critic_optimizer(m, n_agents)
    policy_tx = policy_optimizer(m)
    auto = m.tunes_temperature(continuous)
    alpha_tx = optax.adam(m.alpha_lr) if auto else None

    def target_entropy(avail):
        """``[A]``: continuous, ``-target_entropy_scale * action_dims``; discrete, ``target_entropy_fraction``
        times ``log`` of each agent's available actions (its count, or the batch's mean where they change)."""
        if continuous:
            return dist.entropy_target(m.target_entropy_scale)
        mask = masks.of(avail)
        if mask is None:
            return m.target_entropy_fraction * jnp.log(jnp.full((n_agents,), float(n_actions)))
        counts = jnp.sum(jnp.asarray(mask, jnp.float32), axis=-1)  # [A] (static counts) or [B, A]
        return m.target_entropy_fraction * jnp.log(jnp.maximum(counts, 1.0)).reshape(-1, n_agents).mean(axis=0)

    def init(k_pol, k_crit) -> ActorCriticState:
        dummy_obs = jnp.zeros((2, n_agents, obs_dim))
        pvars = policy.init(k_pol, dummy_obs, train=False)
        cparams = critic.init(k_crit, dummy_obs, dummy_actions)["params"]
        temperature = None
        if auto:  # alpha starts at init_alpha (brax's SAC: 1)
            log_alpha = jnp.full((n_agents,), jnp.log(jnp.asarray(m.init_alpha, jnp.float32)))
            temperature = dict(log_alpha=log_alpha, opt=alpha_tx.init(log_alpha))
        return ActorCriticState(policy_params=pvars["params"], policy_stats=pvars["batch_stats"],
                        target_policy_params=pvars["params"], target_policy_stats=pvars["batch_stats"],
                        critic_params=cparams, target_critic_params=cparams,
                        policy_opt=policy_tx.init(pvars["params"]), critic_opt=critic_tx.init(cparams),
                        temperature=temperature)

    def act(state: ActorCriticState, obs, key, explore: bool, step=None, avail=None):
        """Actions ``[..., A]`` for observations ``[..., A, D]`` (running BN statistics): sampled from
        the policies when exploring, else their argmax (among the available actions).  Continuous:
        ``[..., A, U]``, a squashed-Gaussian draw, else ``tanh(loc)``."""
        del step
        flat = obs.reshape((-1,) + obs.shape[-2:])
        logits = policy.apply({"params": state.policy_params, "batch_stats": state.policy_stats}, flat, train=False)
        if continuous:
            action = dist.sample(logits, key).action if explore else dist.mode(logits)
            return action.reshape(obs.shape[:-1] + (n_actions,))
        logits = masks.apply(logits, avail)
        actions = jax.random.categorical(key, logits, axis=-1) if explore else jnp.argmax(logits, -1)
        return actions.reshape(obs.shape[:-1])

    def update_iteration(state: ActorCriticState, data, key):
        """One critic update, one policy update and a soft target update."""
        k_sample, k_critic, k_policy = jax.random.split(key, 3)
        batch = data.sample(k_sample, config.batch_size)
        target_policy = {"params": state.target_policy_params, "batch_stats": state.target_policy_stats}
        learned = dict(temperature=jnp.exp(state.temperature["log_alpha"])) if auto else {}
        (_, cmet), cgrads = jax.value_and_grad(critic_loss, has_aux=True)(
            state.critic_params, state.target_critic_params, target_policy, batch, k_critic, **learned)
        cgrads = scale_shared(cgrads, n_agents, critic_parts.shared)
        critic_norm = global_norm(cgrads)
        cupd, critic_opt = critic_tx.update(cgrads, state.critic_opt, state.critic_params)
        critic_params = optax.apply_updates(state.critic_params, cupd)

        (_, (policy_stats, pmet)), pgrads = jax.value_and_grad(policy_loss, has_aux=True)(
            state.policy_params, state.policy_stats, critic_params, batch.obs, k_policy, batch.avail, **learned)
        policy_norm = per_agent_norm(pgrads)
        pupd, policy_opt = policy_tx.update(pgrads, state.policy_opt, state.policy_params)
        policy_params = optax.apply_updates(state.policy_params, pupd)

        state = state.replace(
            critic_params=critic_params, critic_opt=critic_opt,
            policy_params=policy_params, policy_stats=policy_stats, policy_opt=policy_opt,
            target_critic_params=soft_update(state.target_critic_params, critic_params, m.tau),
            target_policy_params=soft_update(state.target_policy_params, policy_params, m.tau),
        )
        metrics = dict(critic_loss=cmet["critic_loss"], critic_grad_norm=critic_norm,
                       policy_loss=pmet["policy_loss"], entropy=pmet["entropy"], policy_grad_norm=policy_norm)
        metrics.update({name: cmet[name] for name in critic_parts.metric_names})
        if auto:  # brax's alpha loss alpha * sg(H - target): its gradient in log alpha is alpha (H - target)
            log_alpha, alpha_opt = state.temperature["log_alpha"], state.temperature["opt"]
            grad = jnp.exp(log_alpha) * (pmet["entropy"] - target_entropy(batch.avail))
            upd, alpha_opt = alpha_tx.update(grad, alpha_opt, log_alpha)
            log_alpha = optax.apply_updates(log_alpha, upd)
            state = state.replace(temperature=dict(log_alpha=log_alpha, opt=alpha_opt))
            metrics["temperature"] = jnp.exp(log_alpha)
        return state, metrics

    names = ("critic_loss", "critic_grad_norm", "policy_loss", "entropy", "policy_grad_norm") \
        + critic_parts.metric_names + (("temperature",) if auto else ())
    return Learner(init=init, act=act, update_iteration=update_iteration, metric_names=names,
                   networks=dict(policy=policy, critic=critic), optimizers=dict(critic=critic_tx, policy=policy_tx),
                   parameters=lambda s: dict(policy=s.policy_params, critic=s.critic_params),
                   handles=EVERYTHING | ({"action_sizes"} if continuous else set()))
