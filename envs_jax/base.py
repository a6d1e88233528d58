"""Common interface of the particle scenarios and the time-limit wrapper.

Every scenario is a frozen dataclass holding its *static* sizes (they decide
array shapes) and exposes pure functions

    reset(key, params) -> (obs, state)
    step(key, state, actions, params) -> (obs, state, reward, done, info)

over ``flax.struct`` states.  ``params`` holds the dynamic constants
(:class:`envs_jax.core.WorldParams`); ``None`` means the defaults.  ``obs`` is
``[n_agents, max_obs_dim]`` zero-padded, the true sizes being the static
``obs_dims``.  ``actions`` are integers ``[n_agents]`` in ``0..4``, or, for a
scenario built with ``continuous=True`` (the fork's ``discrete_action=False``
mode), floats ``[n_agents, max(action_dims)]``: a mover's first two entries
are its force ``u`` (scaled by the sensitivity, not clipped), a speaking
tower's five its message.

The plain ``step`` never resets; :class:`TimeLimit` does.

Vectorisation: a scenario writes its dynamics once, as ``_reset_impl(key,
params, nb)`` / ``_step_impl(key, state, actions, params, nb)`` over arrays
whose leading axes are the documented ones and which carry ``nb`` trailing
batch axes (see :mod:`envs_jax.core`).  :func:`vectorised` turns such an
implementation into the public single-environment function (``nb = 0``)
with a ``vmap`` rule: ``jax.vmap(env.step)`` moves the rollout axis to the
back, runs the implementation once with ``nb = 1`` and moves it to the front
again.  The numbers are those of a loop over single environments (tests
check it); only the memory layout, hence the speed on CPU, changes.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs_jax.core import WorldParams
from envs_jax.protocol import capabilities


def per_env(fn, nb: int):
    """``fn`` of one key, applied to keys with ``nb`` (0 or 1) trailing batch axes.

    Random draws are made per environment from its own key, exactly as a
    single environment makes them, and returned with the batch axis trailing.
    """
    if nb == 0:
        return fn
    if nb != 1:
        raise ValueError(f"per_env supports 0 or 1 trailing batch axes, got {nb}")
    return jax.vmap(fn, in_axes=-1, out_axes=-1)


def _as_arrays(tree):
    return jax.tree.map(jnp.asarray, tree)


def to_front(tree):
    """Moves the trailing batch axis of every leaf to the front.

    Done as a 2-D transpose of the leaf viewed as ``[rest, B]``, which XLA's
    CPU backend runs about 1.6x faster than the equivalent N-D ``moveaxis``.
    XLA may fuse the transpose into the fusion that computes the leaf (or
    into its consumer); see ``ParticleEnv.materialise_outputs``.
    """
    def move(x):
        if x.ndim <= 1:
            return x
        b = x.shape[-1]
        return x.reshape(-1, b).T.reshape((b,) + x.shape[:-1])

    return jax.tree.map(move, tree)


def to_back(tree, batched, axis_size: int):
    """Inverse of :func:`to_front` for the arguments of a ``vmap`` rule.

    Unbatched leaves are broadcast first (scalars too: a state's ``t`` must
    come out of the step with the batch axis like every other leaf).  They
    may be literals rather than arrays (values closed over by a scanned body
    under ``vmap`` arrive that way), hence ``jnp.shape``.
    """
    def move(x, is_batched):
        if not is_batched:
            x = jnp.broadcast_to(x, (axis_size,) + jnp.shape(x))
        if x.ndim <= 1:
            return x
        b = x.shape[0]
        return x.reshape(b, -1).T.reshape(x.shape[1:] + (b,))

    return jax.tree.map(move, tree, batched)


def vectorised(impl, batched_impl=None):
    """``impl(key, *args, nb)`` as a function of one environment with a batch-last ``vmap`` rule.

    Under ``jax.vmap`` the rule broadcasts unbatched arguments, moves
    the mapped axis of every argument to the end and calls
    ``batched_impl(key, *args)`` on them; by default that is ``impl(...,
    nb=1)`` followed by :func:`to_front` of every output.  Every output of
    ``impl`` must therefore carry the batch axes of its inputs.
    """
    if batched_impl is None:
        def batched_impl(key, *args):
            return to_front(impl(key, *args, nb=1))

    @jax.custom_batching.custom_vmap
    def fn(key, *args):
        return impl(key, *args, nb=0)

    @fn.def_vmap
    def rule(axis_size, in_batched, key, *args):
        key = to_back(key, in_batched[0], axis_size)
        args = to_back(list(args), list(in_batched[1:]), axis_size)
        out = batched_impl(key, *args)
        return out, jax.tree.map(lambda _: True, out)

    def call(key, *args):
        return fn(key, *_as_arrays(args))

    return call


def check_count(name: str, value: Any, minimum: int = 1) -> int:
    """Validates an integer size parameter, naming the field on failure."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


def check_flag(name: str, value: Any) -> bool:
    """Validates a bool parameter, naming the field on failure."""
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be True or False, got {value!r}")
    return bool(value)


def check_positive(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ValueError(f"{name} must be a number, got {value!r}")
    if not value > 0:
        raise ValueError(f"{name} must be > 0, got {value}")
    return float(value)


class ParticleEnv:
    """Mixin with the pieces shared by the scenarios."""

    name: str = ""
    default_max_steps: int = 25
    # Performance knob of TimeLimit's batched (vmap) path, no effect on
    # values: when True the batch-last observation goes through an
    # optimization_barrier before the reset selection and the move to the
    # batch-major layout.  That pays for expensive observations (CTC: 1.2x at
    # batch 8192), whose computation XLA would otherwise fuse into its
    # consumers; cheap ones (CN: 1.6x slower with it, RT) are faster fused.
    materialise_outputs: bool = False

    @property
    def default_params(self) -> WorldParams:
        return WorldParams(max_steps=self.default_max_steps)

    @property
    def max_obs_dim(self) -> int:
        return max(self.obs_dims)

    @property
    def continuous_actions(self) -> bool:
        """Whether actions are force (and message) vectors, the fork's continuous mode (``continuous=True``)."""
        return bool(getattr(self, "continuous", False))

    @property
    def n_actions(self) -> tuple[int, ...]:
        """Number of discrete actions of every agent (5 for all of them); discrete mode only."""
        if self.continuous_actions:
            raise AttributeError(f"{self.name} built with continuous=True has action_dims, not n_actions")
        return (5,) * self.n_agents

    @property
    def action_dims(self) -> tuple[int, ...]:
        """Size of every agent's action vector in continuous mode: 2, the force; continuous mode only."""
        if not self.continuous_actions:
            raise AttributeError(f"{self.name} has discrete actions (n_actions); build it with continuous=True "
                                 "for action vectors")
        return self._action_dims()

    def _action_dims(self) -> tuple[int, ...]:
        return (2,) * self.n_agents

    def _params(self, params: WorldParams | None) -> WorldParams:
        return self.default_params if params is None else params

    def reset(self, key: jax.Array, params: WorldParams | None = None):
        """``(obs [A, max_obs_dim], state)`` of a fresh episode."""
        return vectorised(self._reset_impl)(key, self._params(params))

    def step(self, key: jax.Array, state, actions: jax.Array, params: WorldParams | None = None):
        """``(obs, state, reward [A], done [A], info)`` after one step (never resets)."""
        return vectorised(self._step_impl)(key, state, actions, self._params(params))

    def _check_actions(self, actions: jax.Array, nb: int) -> None:
        """A ``ValueError`` naming the mismatch when ``actions`` (``[A, *b]`` / ``[A, U, *b]``, batch-last)
        are not this mode's: integers in discrete mode, float vectors of ``max(action_dims)`` in
        continuous mode.  Checked while tracing (shapes and dtypes are static)."""
        a = self.n_agents
        if self.continuous_actions:
            width = max(self.action_dims)
            if not jnp.issubdtype(actions.dtype, jnp.floating) or actions.ndim != 2 + nb \
                    or actions.shape[:2] != (a, width):
                raise ValueError(f"{self.name} (continuous=True) takes float action vectors [{a}, {width}], "
                                 f"got {actions.dtype}{list(actions.shape[:actions.ndim - nb])}")
        elif not jnp.issubdtype(actions.dtype, jnp.integer) or actions.ndim != 1 + nb or actions.shape[0] != a:
            raise ValueError(f"{self.name} takes integer actions [{a}] (build it with continuous=True for "
                             f"action vectors), got {actions.dtype}{list(actions.shape[:actions.ndim - nb])}")

    def _pad_obs(self, rows: list[jax.Array]) -> jax.Array:
        """Stacks per-group observation blocks ``[n, d, *b]`` into ``[A, max_d, *b]``."""
        width = self.max_obs_dim
        padded = [jnp.pad(r, ((0, 0), (0, width - r.shape[1])) + ((0, 0),) * (r.ndim - 2)) for r in rows]
        return jnp.concatenate(padded, axis=0)


@dataclasses.dataclass(frozen=True)
class TimeLimit:
    """Auto-resetting wrapper: the episode ends after ``params.max_steps`` steps.

    ``step`` returns the observation the policy acts on next (the first of a
    new episode when one ended) and, in ``info``:

    - ``next_obs``: the true next observation of this transition (what a
      replay buffer must store),
    - ``truncated``: whether the episode ended at this step by time limit,
    - ``episode_return``: per agent, the return of the episode that just
      ended (valid where ``truncated``).

    ``done`` is all ``False`` as in the reference: the time limit is a
    truncation, not a terminal state.

    Any other environment of the protocol (:mod:`envs_jax.protocol`; no
    batch-last ``_step_impl``) goes through :meth:`_generic_step`, which
    also ends an episode at a terminal ``done`` (``ends_early``) and adds
    ``terminal``, ``ended``, ``episode_length`` and, with available-action
    masks, ``next_avail`` to ``info`` (the state's ``avail`` is the mask of
    the observation acted on next).
    """

    env: Any

    def __getattr__(self, item):
        return getattr(self.env, item)

    def reset(self, key: jax.Array, params: WorldParams | None = None):
        obs, state = self.env.reset(key, params)
        avail = self.env.avail_actions(state) if capabilities(self.env).avail_actions else None
        return obs, TimeLimitState(env_state=state, episode_return=jnp.zeros(self.env.n_agents, obs.dtype),
                                   avail=avail)

    def step(self, key: jax.Array, state: "TimeLimitState", actions: jax.Array, params: WorldParams | None = None):
        if not hasattr(self.env, "_step_impl"):  # any environment of the protocol (envs_jax/protocol.py)
            return self._generic_step(key, state, actions, self.default_params if params is None else params)
        return vectorised(self._step_impl, self._step_batched)(key, state, actions, self.env._params(params))

    def _generic_step(self, key, state, actions, params):
        """One step of an environment without the particle scenarios' batch-last implementation.

        The episode ends at a terminal step (``done``, when the environment
        declares ``ends_early``) or at the time limit; either way the
        environment is reset from the second half of the key, as JaxMARL's
        auto-resetting ``step`` does (so the two agree key for key).  Under
        ``vmap`` the reset is computed for every environment and selected,
        as JaxMARL does too.
        """
        env, can = self.env, capabilities(self.env)
        key_step, key_reset = jax.random.split(key)
        next_obs, env_state, reward, done, info = env.step(key_step, state.env_state, actions, params)
        episode_return = state.episode_return + reward
        time_up = env_state.t >= params.max_steps
        terminal = jnp.any(done) if can.ends_early else jnp.zeros((), bool)
        ended = time_up | terminal
        reset_obs, reset_state = env.reset(key_reset, params)

        def pick(r, s):
            return jnp.where(ended, r, s)

        obs = pick(reset_obs, next_obs)
        new_env_state = jax.tree.map(pick, reset_state, env_state)
        info = dict(info)
        info.update(next_obs=next_obs, truncated=time_up & ~terminal, terminal=terminal, ended=ended,
                    episode_return=episode_return, episode_length=env_state.t)
        avail = None
        if can.avail_actions:
            next_avail = env.avail_actions(env_state)
            info["next_avail"] = next_avail
            avail = pick(env.avail_actions(reset_state), next_avail)
        new_state = TimeLimitState(env_state=new_env_state,
                                   episode_return=jnp.where(ended, 0.0, episode_return).astype(reward.dtype),
                                   avail=avail)
        return obs, new_state, reward, done, info

    def _step_impl(self, key, state, actions, params, nb):
        """One environment (``nb = 0``); see :meth:`_step_batched` for the vmap rule."""
        key_step, key_reset = jax.random.split(key)
        next_obs, env_state, reward, done, info = self.env._step_impl(
            key_step, state.env_state, actions, params, nb=nb)
        episode_return = state.episode_return + reward
        truncated = env_state.t >= params.max_steps

        obs, env_state = jax.lax.cond(truncated, lambda _: self.env._reset_impl(key_reset, params, nb=nb),
                                      lambda _: (next_obs, env_state), None)
        return self._finish(obs, env_state, reward, done, info, next_obs, truncated, episode_return, truncated)

    def _step_batched(self, key, state, actions, params):
        """The vmap rule: one batch-last step, the reset only when some episode ended.

        Everything, the reset and its selection included, runs in the
        batch-last layout; only the final outputs are moved to the
        batch-major one, so XLA materialises that layout only for consumers
        that need it (a full reduction, for instance, reads the batch-last
        array directly).  With synchronised rollouts the reset runs once per
        episode, not every step.
        """
        keys = per_env(jax.random.split, 1)(key)
        key_step, key_reset = keys[0], keys[1]
        next_obs, env_state, reward, done, info = self.env._step_impl(
            key_step, state.env_state, actions, params, nb=1)
        episode_return = state.episode_return + reward
        truncated = env_state.t >= params.max_steps  # [B]; broadcasts against any [..., B]
        if getattr(self.env, "materialise_outputs", False):
            next_obs = jax.lax.optimization_barrier(next_obs)

        def restart(_):
            reset_obs, reset_state = self.env._reset_impl(key_reset, params, nb=1)

            def pick(r, s):
                return jnp.where(truncated, r, s)

            return pick(reset_obs, next_obs), jax.tree.map(pick, reset_state, env_state)

        obs, env_state = jax.lax.cond(jnp.any(truncated), restart, lambda _: (next_obs, env_state), None)
        return to_front(self._finish(obs, env_state, reward, done, info, next_obs, truncated, episode_return,
                                     reset_mask=truncated))

    @staticmethod
    def _finish(obs, env_state, reward, done, info, next_obs, truncated, episode_return, reset_mask):
        info = dict(info)
        info.update(next_obs=next_obs, truncated=truncated, episode_return=episode_return)
        new_state = TimeLimitState(
            env_state=env_state, episode_return=jnp.where(reset_mask, 0.0, episode_return).astype(reward.dtype)
        )
        return obs, new_state, reward, done, info


@struct.dataclass
class TimeLimitState:
    """State of :class:`TimeLimit`.

    Attributes:
      env_state: the wrapped scenario's state.
      episode_return: ``[n_agents]`` return accumulated in the running episode.
      avail: ``[n_agents, max(n_actions)]`` bool, the actions available on the
        observation the policies act on next, for an environment with
        ``has_avail_actions``; ``None`` otherwise (no leaf).
    """

    env_state: Any
    episode_return: jax.Array
    avail: Any = None
