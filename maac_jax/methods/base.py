"""What a training method supplies to the shared trainer.

The trainer (:mod:`maac_jax.train`) owns the environments, rollouts, replay
buffer, update schedule, host loop and checkpoints.  A method owns what
differs between MAAC and its baselines: its config (a
:class:`~maac_jax.config.MethodConfig` subclass with its defaults), its
networks, losses and optimisers, its state, how it acts and explores, and
which targets it keeps.  It is registered by name in :mod:`maac_jax.methods`
as a :class:`MethodSpec`, whose ``build(config, env)`` returns a
:class:`Learner` of pure functions.

The method's state is one pytree of its own design (the actor-critic
methods share :class:`ActorCriticState`; COMA has its own), held in ``TrainState.learner``;
the trainer carries it without looking inside.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, Mapping, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from maac_jax.config import SHARED_FIELDS, MethodConfig, TrainConfig

# COMA's and COMA+SAC's MethodConfig.discrete_only
COUNTERFACTUAL_NEEDS_DISCRETE = ("its counterfactual baseline sums over each agent's actions, "
                                 "which needs a finite set of them")
EVERYTHING = frozenset({"early_ends", "action_counts", "avail_actions"})  # Learner.handles of a method that does it all


class Data:
    """What an update iteration may read: the replay buffer as of environment step ``step_index``.

    Built inside the jitted program by the trainer; methods call
    :meth:`sample` (off-policy) or :meth:`last_steps` (on-policy).
    """

    def __init__(self, buffer, buffer_state, step_index, start, normalize_rewards: bool, reward_shift: bool = True):
        self.buffer, self.state, self.step_index, self.start = buffer, buffer_state, step_index, start
        self.normalize_rewards, self.reward_shift = normalize_rewards, reward_shift

    def sample(self, key: jax.Array, batch_size: int):
        """A uniform :class:`~maac_jax.buffer.Batch` of ``batch_size`` transitions (rewards standardised
        by the buffer's statistics when the config says so, or only scaled without ``reward_shift``)."""
        return self.buffer.sample(self.state, key, self.step_index, batch_size, self.normalize_rewards, self.start,
                                  shift=self.reward_shift)

    def last_steps(self, n: int):
        """The last ``n`` steps of all rollouts in time order: a Batch with leading axes ``[n, R]``
        (raw rewards)."""
        return self.buffer.last_steps(self.state, self.step_index, n)


@struct.dataclass
class ActorCriticState:
    """The state of an actor-critic method (the SAC family's and MADDPG's; COMA keeps its own).

    Attributes:
      policy_params / policy_stats: stacked policy weights and running
        batch-norm statistics (``[A, D]`` mean and var).
      target_policy_params / target_policy_stats: the target policies.
      critic_params / target_critic_params: the critic(s) and their targets.
      policy_opt / critic_opt: the optimisers' states (MADDPG's: one per
        agent, stacked on the agent axis).
      temperature: the SAC family's learned entropy temperature with continuous
        actions and ``auto_entropy`` (``{"log_alpha": [A], "opt": Adam state}``);
        ``None`` otherwise (no leaf: every other state is as before).
    """

    policy_params: Any
    policy_stats: Any
    target_policy_params: Any
    target_policy_stats: Any
    critic_params: Any
    target_critic_params: Any
    policy_opt: Any
    critic_opt: Any
    temperature: Any = None


class Learner(NamedTuple):
    """A method's pure functions, built for one config and environment.

    Attributes:
      init: ``(key_a, key_b) -> state``, the method's state pytree (two independent keys: the
        trainer's first two streams, from which every method has drawn its initial weights).
      act: ``(state, obs [..., A, D], key, explore, step=None[, avail]) -> actions [..., A]``.  ``explore``
        (a Python bool) False: the greedy actions; True: the method's exploring actions, with
        ``step`` the run's environment step per rollout (what an annealed schedule reads, e.g.
        COMA's epsilon); ``explore`` with ``step=None``: a sample of the policies themselves.  ``avail``
        (bool ``[..., A, U]``, passed only for an environment with available-action masks): the
        actions that may be taken.
      update_iteration: ``(state, data: Data, key) -> (state, metrics)``: one iteration.
      metric_names: the keys of ``metrics`` in the order the CSV lists them; each metric is a scalar,
        ``[A]`` (per agent) or ``[H, A]`` (per head and agent).
      networks: name -> flax module (for inspection, evaluation and analyses).
      optimizers: name -> the ``optax`` chains the learner applies (for tests and inspection; the
        shared code never names them).
      parameters: ``state -> {name: params}``, the trainable parameters (targets, statistics and
        optimiser states excluded), for parameter counts.
      on_policy: updates run on the episode batch just collected (once per batch, at its end), not on
        the replay schedule; the buffer then holds exactly one episode batch.
      noise: an exploration process with a state per rollout (:class:`Exploration`; MADDPG's and DDPG's
        Ornstein-Uhlenbeck noise with continuous actions), or ``None``.  The trainer carries its state in
        ``TrainState.noise``, advances it before every exploring step and passes it as ``act(...,
        noise=)``.
      handles: what the method supports beyond the paper's tasks (:data:`maac_jax.train.NEEDS`):
        ``early_ends`` (terminal flags in every target), ``action_counts`` (agents with fewer actions
        than the largest count, masked), ``avail_actions`` (``act(..., avail=mask [..., A, U])`` and
        the batches' ``avail``/``next_avail`` respected wherever the method samples or sums over
        actions), ``action_sizes`` (continuous actions of different sizes per agent, padding ignored).
        The trainer refuses an environment that needs what a method does not declare.  Whether a
        method takes continuous actions at all is its config's ``continuous_actions``.
    """

    init: Callable
    act: Callable
    update_iteration: Callable
    metric_names: tuple
    networks: Mapping[str, Any]
    optimizers: Mapping[str, Any]
    parameters: Callable
    on_policy: bool = False
    handles: frozenset = frozenset()
    noise: Any = None


class Exploration(NamedTuple):
    """A per-rollout exploration process (``Learner.noise``).

    Attributes:
      init: ``(n_rollouts) -> state``, the state of every rollout (a pytree with a leading ``R`` axis).
      step: ``(state, key, fresh [R] bool) -> state``: the state the coming step acts with; ``fresh``
        marks rollouts at the first step of an episode (their process restarts first).
    """

    init: Callable
    step: Callable


@dataclasses.dataclass(frozen=True)
class MethodSpec:
    """A registered method.

    Attributes:
      description: one line for listings.
      config_class: the method's :class:`~maac_jax.config.MethodConfig` subclass (its ``name`` is
        the ``--method`` name; its defaults are the method's).
      build: ``(config: TrainConfig, env) -> Learner``; ``env`` is the time-limited environment
        (``n_agents``, ``obs_dims``, ``max_obs_dim``, ``n_actions``).
    """

    description: str
    config_class: type
    build: Callable

    @property
    def name(self) -> str:
        return self.config_class.name

    @property
    def auto_critic_hidden(self) -> bool:
        return self.config_class.auto_critic_hidden

    @property
    def uses(self) -> frozenset:
        """The config fields, shared or the method's own, that the method reads."""
        shared = set(SHARED_FIELDS) - set(self.config_class.ignored_shared)
        return frozenset(shared | set(self.config_class.field_names()))

    def default(self, field: str):
        """The method's default of ``field`` (a shared field or one of its config's)."""
        if field in self.config_class.__dataclass_fields__:
            return self.config_class.__dataclass_fields__[field].default
        if field in self.config_class.shared_defaults:
            return self.config_class.shared_defaults[field]
        if field not in SHARED_FIELDS:
            raise ValueError(f"method {self.name} has no field {field!r}")
        return TrainConfig.__dataclass_fields__[field].default

    def make_config(self, **fields) -> TrainConfig:
        """A :class:`TrainConfig` of this method from flat ``fields`` (shared and the method's own).

        A name that is neither is a ``ValueError`` naming it.
        """
        own = set(self.config_class.field_names())
        unknown = sorted(set(fields) - own - set(SHARED_FIELDS))
        if unknown:
            raise ValueError(f"method {self.name} does not use {', '.join(unknown)} "
                             f"(its fields: {', '.join(sorted(own))})")
        method: MethodConfig = self.config_class(**{k: v for k, v in fields.items() if k in own})
        shared = {**self.config_class.shared_defaults, **{k: v for k, v in fields.items() if k not in own}}
        return TrainConfig(method=method, **shared)


def count_params(tree) -> int:
    return int(sum(x.size for x in jax.tree.leaves(tree)))


def learner_param_counts(learner: Learner) -> dict[str, int]:
    """Trainable parameters over all agents per network (targets, statistics excluded)."""
    shapes = jax.eval_shape(learner.init, jax.random.PRNGKey(0), jax.random.PRNGKey(1))
    return {name: count_params(tree) for name, tree in learner.parameters(shapes).items()}


def zeros_like_shapes(shapes):
    return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
