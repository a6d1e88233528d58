"""Training as one pure, jittable program, shared by every method.

``make_train(config)`` builds everything static (environment, the method's
learner from :mod:`maac_jax.methods`, buffer layout) and returns a
:class:`Trainer` whose functions are pure:

- ``init(key[, hypers]) -> TrainState`` (``hypers``: a sweep member's values of
  the swept fields, :mod:`maac_jax.sweep`)
- ``run(state, first_batch, n_batches) -> (state, metrics)``: ``n_batches``
  episode batches (one episode in each of the ``n_rollouts`` vmapped
  environments), rollouts and the update schedule inside ``lax.scan``.
  ``first_batch`` is the index of the first batch of the chunk (the schedule
  depends on it); pass it unbatched (``in_axes=None``) when vmapping over
  seeds so the update ``cond`` stays a real branch.
- ``train(key, n_batches) -> (state, metrics)``: a whole run of ``n_batches``
  episode batches, ``init`` then ``run``.

``jax.jit(jax.vmap(functools.partial(trainer.train, n_batches=n)))(keys)``
trains several seeds in one compiled program.  The host drives ``run`` in chunks to show progress, write
metrics and save checkpoints; chunking does not change the result.

The schedule of the off-policy methods is the reference's: after every
environment step (all rollouts together, ``t += n_rollouts``) an update round
runs when the buffer holds a batch and ``t % steps_per_update < n_rollouts``;
a round is ``num_updates`` of the method's update iterations (MAAC: critic
update, policy update, soft target update).  An on-policy method (COMA) runs
its round at the end of every episode batch, on that batch.  Rollouts use the
policies' running batch-norm statistics.
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from envs_jax.protocol import capabilities, is_continuous
from maac_jax.buffer import BufferState, ReplayBuffer, check_buffer_fits
from maac_jax.config import TrainConfig
from maac_jax.environment import check_action_space, check_ignored_fields, make_env
from maac_jax.methods import Data, Learner, get_method
from maac_jax.methods.base import zeros_like_shapes
from maac_jax.methods.sizing import resolve_sizes
from maac_jax.sweep import sweepable_fields, traced_config


@struct.dataclass
class TrainState:
    """Everything a run needs to continue.

    Attributes:
      learner: the method's state, a pytree of its own design (weights,
        targets, optimiser states, counters; e.g.
        :class:`~maac_jax.methods.base.ActorCriticState`).
      buffer: replay buffer contents.
      env_state: ``[R]``-batched environment states (with time limit).
      obs: ``[R, A, D]`` observation each rollout acts on next.
      key: PRNG key.
      step: environment steps done per rollout.
      n_updates: update iterations done.
      hypers: in a sweep (:mod:`maac_jax.sweep`), this member's values of the swept fields (name ->
        float32 scalar), from which the method's learner is built inside the program; ``None`` otherwise.
      noise: the learner's per-rollout exploration state (``Learner.noise``: MADDPG's OU noise with
        continuous actions), as of the last step; ``None`` for a method without one.
    """

    learner: Any
    buffer: BufferState
    env_state: Any
    obs: jax.Array
    key: jax.Array
    step: jax.Array
    n_updates: jax.Array
    hypers: Any = None
    noise: Any = None


class Trainer(NamedTuple):
    """The pure functions of one run (see the module docstring).

    ``metric_names`` / ``metric_shapes``: the per-batch metrics besides
    ``episode_return [A]``, ``n_updates``, ``updates_in_batch`` and
    ``finite`` (the learner's weights and optimiser states, and the batch's
    update metrics, are all finite): first the episode metrics of an
    environment that ends early (:data:`EPISODE_METRICS`: episodes ended in
    the batch, their mean length, and the win rate where the environment
    reports wins), then the method's update metrics (each a mean over the
    batch's update iterations, NaN when it had none).
    """

    config: TrainConfig
    env: Any
    buffer: ReplayBuffer
    init: Callable
    run: Callable
    train: Callable
    act: Callable
    update_iteration: Callable
    learner: Learner
    metric_names: tuple
    metric_shapes: dict


EPISODE_METRICS = ("episodes_ended", "episode_length", "win_rate")
# What a learner must declare in ``Learner.handles`` to run on an environment with ...
NEEDS = dict(early_ends="episodes that end early (terminal steps)",
             action_counts="agents with different numbers of actions",
             avail_actions="available-action masks",
             action_sizes="agents with action vectors of different sizes")


def environment_needs(env) -> dict[str, str]:
    """The :data:`NEEDS` a protocol environment makes of a method."""
    can = capabilities(env)
    needs = {}
    if can.ends_early:
        needs["early_ends"] = NEEDS["early_ends"]
    if is_continuous(env):
        if len(set(env.action_dims)) > 1:
            needs["action_sizes"] = NEEDS["action_sizes"]
    elif len(set(env.n_actions)) > 1:
        needs["action_counts"] = NEEDS["action_counts"]
    if can.avail_actions:
        needs["avail_actions"] = NEEDS["avail_actions"]
    return needs


def make_train(config: TrainConfig, n_seeds: int = 1, check_memory: bool = True,
               sweep_fields: tuple = ()) -> Trainer:
    """Builds the pure training functions for ``config`` (see module docstring).

    An automatic critic size (``critic_hidden_dim = 0``) is resolved first;
    ``trainer.config`` is the resolved config.  ``n_seeds``: the members the
    program is vmapped over (for the memory check).  ``sweep_fields``: method
    fields whose values are not the config's but each state's ``hypers``
    (``init(key, hypers)``; :mod:`maac_jax.sweep`); ``trainer.learner`` and
    ``trainer.act`` are then the config's values' learner.
    """
    env = make_env(config)
    check_action_space(config, env)
    check_ignored_fields(config, env, sweep_fields)
    config = resolve_sizes(config)
    n_agents, obs_dim = env.n_agents, env.max_obs_dim
    if n_agents < 2:
        raise ValueError(f"the multi-agent methods need at least 2 agents, the environment has {n_agents}")
    spec = get_method(config.method.name)
    learner = spec.build(config, env)
    sweep_fields = tuple(sweep_fields)
    refused = sorted(set(sweep_fields) - set(sweepable_fields(type(config.method))))
    if refused:
        raise ValueError(f"sweep_fields: {', '.join(refused)} cannot be swept for method {config.method.name} "
                         f"(sweepable: {', '.join(sweepable_fields(type(config.method)))})")

    def learner_for(hypers) -> Learner:
        """The learner of a setting: in a sweep, built from its (traced) values ``hypers``."""
        if not sweep_fields:
            return learner
        return spec.build(traced_config(config, hypers), env)

    def learner_of(state) -> Learner:
        return learner_for(state.hypers)
    missing = {k: v for k, v in environment_needs(env).items() if k not in learner.handles}
    if missing:
        raise ValueError(f"method {config.method.name} cannot run on {config.env}: it does not handle "
                         + ", ".join(missing.values()))
    early, has_avail, wins = capabilities(env)
    wins = early and wins
    rollouts, length = config.n_rollouts, config.episode_length
    env_params = env.default_params.replace(max_steps=length)
    # An on-policy method keeps exactly the episode batch it learns from.
    steps = length if learner.on_policy else config.capacity // rollouts
    buffer = ReplayBuffer(steps, rollouts, n_agents, obs_dim, length, config.buffer_dtype, ends_early=early,
                          n_avail=max(env.n_actions) if has_avail else 0,
                          action_size=max(env.action_dims) if is_continuous(env) else 0)
    episode_metrics = EPISODE_METRICS[:3 if wins else 2] if early else ()
    if check_memory:
        check_buffer_fits(buffer, n_seeds)

    def init(key: jax.Array, hypers: dict | None = None) -> TrainState:
        if sorted(hypers or ()) != sorted(sweep_fields):
            raise ValueError(f"init: hypers {sorted(hypers or ())} != the swept fields {sorted(sweep_fields)}")
        hypers = {k: jnp.asarray(hypers[k], jnp.float32) for k in sweep_fields} if sweep_fields else None
        k_learner_a, k_learner_b, k_env, k_run = jax.random.split(key, 4)
        obs, env_state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_env, rollouts), env_params)
        # the setting's own learner: an initial state that reads a swept value (the initial temperature) gets it
        return TrainState(learner=learner_for(hypers).init(k_learner_a, k_learner_b), buffer=buffer.init(),
                          env_state=env_state,
                          obs=obs, key=k_run, step=jnp.zeros((), jnp.int32), n_updates=jnp.zeros((), jnp.int32),
                          hypers=hypers, noise=None if learner.noise is None else learner.noise.init(rollouts))

    def update_iteration(state: TrainState, step_index, key, buffer_start=0):
        """One of the method's update iterations on the buffer as of environment step ``step_index``."""
        data = Data(buffer, state.buffer, step_index, buffer_start, config.normalize_rewards, config.reward_shift)
        learner_state, metrics = learner_of(state).update_iteration(state.learner, data, key)
        return state.replace(learner=learner_state, n_updates=state.n_updates + 1), metrics

    def update_round(state: TrainState, step_index, buffer_start=0):
        key, sub = jax.random.split(state.key)
        state = state.replace(key=key)
        state, metrics = jax.lax.scan(
            lambda s, key: update_iteration(s, step_index, key, buffer_start), state,
            jax.random.split(sub, config.num_updates))
        return state, jax.tree.map(lambda m: jnp.sum(m, axis=0), metrics)

    example = {k: getattr(config.method, k) for k in sweep_fields} if sweep_fields else None
    metric_shapes = jax.eval_shape(lambda: update_round(init(jax.random.PRNGKey(0), example), 0)[1])
    if set(metric_shapes) != set(learner.metric_names):  # pragma: no cover - a method's bookkeeping bug
        raise ValueError(f"{config.method.name}: metrics {sorted(metric_shapes)} != metric_names {learner.metric_names}")

    def round_due(step_index, buffer_start):
        if learner.on_policy:
            return (step_index % length) == length - 1
        t = (step_index + 1) * rollouts
        return (buffer.size(step_index, buffer_start) >= config.batch_size) & (t % config.steps_per_update < rollouts)

    def env_step(state: TrainState, step_index, buffer_start):
        key, k_act, k_env = jax.random.split(state.key, 3)
        acting = dict(avail=state.env_state.avail) if has_avail else {}
        if learner.noise is not None:  # (only then is the acting key split: other methods' streams stay)
            k_act, k_noise = jax.random.split(k_act)
            fresh = state.env_state.env_state.t == 0  # [R]: rollouts at an episode's first step
            state = state.replace(noise=learner.noise.step(state.noise, k_noise, fresh))
            acting["noise"] = state.noise
        actions = learner_of(state).act(state.learner, state.obs, k_act, True, step_index, **acting)
        obs, env_state, reward, _, info = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
            jax.random.split(k_env, rollouts), state.env_state, actions, env_params)
        extras = {}
        if early:
            extras.update(terminal=info["terminal"], ended=info["ended"])
        if has_avail:
            extras.update(avail=state.env_state.avail, next_avail=info["next_avail"])
        buf = buffer.add(state.buffer, step_index, state.obs, actions, reward, info["next_obs"], buffer_start,
                         **extras)
        state = state.replace(buffer=buf, env_state=env_state, obs=obs, key=key, step=state.step + 1)
        do_update = round_due(step_index, buffer_start)
        state, sums = jax.lax.cond(
            do_update, lambda s: update_round(s, step_index, buffer_start),
            lambda s: (s, zeros_like_shapes(metric_shapes)), state)
        count = jnp.where(do_update, config.num_updates, 0)
        # the episodes that ended at this step (rollouts reset at any step when episodes end early)
        ended = dict(ended=info["ended"], ret=info["episode_return"], length=info["episode_length"],
                     won=info["won"] if wins else None) if early else None
        return state, (reward, sums, count, ended)

    def episode_stats(ended) -> dict:
        """The batch's ended episodes: mean return per agent, count, mean length (and win rate)."""
        done = ended["ended"].astype(jnp.float32)  # [T, R]
        n = jnp.sum(done)
        mean = lambda x: jnp.where(n > 0, jnp.sum(x, axis=(0, 1)) / jnp.maximum(n, 1), jnp.nan)  # noqa: E731
        out = dict(episode_return=mean(ended["ret"] * done[..., None]), episodes_ended=n,
                   episode_length=mean(ended["length"] * done))
        if wins:
            out["win_rate"] = mean(ended["won"].astype(jnp.float32) * done)
        return out

    def episode_batch(state: TrainState, b, buffer_start):
        steps = b * length + jnp.arange(length, dtype=jnp.int32)
        state, (rewards, sums, counts, ended) = jax.lax.scan(lambda s, t: env_step(s, t, buffer_start), state,
                                                             steps)
        n = jnp.sum(counts)
        means = jax.tree.map(lambda m: jnp.where(n > 0, jnp.sum(m, axis=0) / jnp.maximum(n, 1), jnp.nan), sums)
        # One reduction per batch: the host loop stops a seed whose losses, gradient
        # norms (the summed update metrics) or parameters stopped being finite.
        finite = learner_is_finite(state) & jnp.all(jnp.stack(
            [jnp.all(jnp.isfinite(m)) for m in jax.tree.leaves(sums)] or [jnp.bool_(True)]))
        if early:  # the episodes that ended in the batch
            episodes = episode_stats(ended)
        else:  # every rollout ran exactly one episode, this batch
            episodes = dict(episode_return=jnp.mean(jnp.sum(rewards, axis=0), axis=0))
        metrics = dict(n_updates=state.n_updates, updates_in_batch=n, finite=finite, **episodes, **means)
        return state, metrics

    def run(state: TrainState, first_batch, n_batches: int, buffer_start=0):
        """Runs ``n_batches`` episode batches starting at batch ``first_batch``.

        ``buffer_start`` is the first environment step the buffer holds (0
        unless the run was resumed without its buffer).  Returns the new state
        and per-batch metrics stacked on a leading axis of ``n_batches``.
        """
        bs = jnp.asarray(first_batch, jnp.int32) + jnp.arange(n_batches, dtype=jnp.int32)
        buffer_start = jnp.asarray(buffer_start, jnp.int32)
        return jax.lax.scan(lambda s, b: episode_batch(s, b, buffer_start), state, bs)

    def train(key: jax.Array, n_batches: int, hypers: dict | None = None):
        return run(init(key, hypers), 0, n_batches)

    return Trainer(config=config, env=env, buffer=buffer, init=init, run=run, train=train, act=learner.act,
                   update_iteration=update_iteration, learner=learner,
                   metric_names=episode_metrics + tuple(learner.metric_names),
                   metric_shapes={**{name: () for name in episode_metrics},
                                  **{name: tuple(v.shape) for name, v in metric_shapes.items()}})


def learner_is_finite(state: TrainState) -> jax.Array:
    """Whether every floating-point leaf of the method's state (weights, targets, optimiser states) is finite."""
    leaves = [x for x in jax.tree.leaves(state.learner) if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)]
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))


def seed_keys(seed: int, n_seeds: int) -> jax.Array:
    """One PRNG key per seed: seeds ``seed, seed + 1, ...``."""
    return jnp.stack([jax.random.PRNGKey(seed + i) for i in range(n_seeds)])
