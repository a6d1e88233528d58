"""Common interface of the particle scenarios and the time-limit wrapper.

Every scenario is a frozen dataclass holding its *static* sizes (they decide
array shapes) and exposes pure functions

    reset(key, params) -> (obs, state)
    step(key, state, actions, params) -> (obs, state, reward, done, info)

over ``flax.struct`` states.  ``params`` holds the dynamic constants
(:class:`envs_jax.core.WorldParams`); ``None`` means the defaults.  ``obs`` is
``[n_agents, max_obs_dim]`` zero-padded, the true sizes being the static
``obs_dims``.  ``actions`` are integers ``[n_agents]`` in ``0..4``.

The plain ``step`` never resets; :class:`TimeLimit` does.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs_jax.core import WorldParams


def check_count(name: str, value: Any, minimum: int = 1) -> int:
    """Validates an integer size parameter, naming the field on failure."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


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

    @property
    def default_params(self) -> WorldParams:
        return WorldParams(max_steps=self.default_max_steps)

    @property
    def max_obs_dim(self) -> int:
        return max(self.obs_dims)

    @property
    def n_actions(self) -> tuple[int, ...]:
        """Number of discrete actions of every agent (5 for all of them)."""
        return (5,) * self.n_agents

    def _params(self, params: WorldParams | None) -> WorldParams:
        return self.default_params if params is None else params

    def _pad_obs(self, rows: list[jax.Array]) -> jax.Array:
        """Stacks per-group observation blocks ``[n, d]`` into ``[A, max_d]``."""
        width = self.max_obs_dim
        padded = [jnp.pad(r, ((0, 0), (0, width - r.shape[-1]))) for r in rows]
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
    """

    env: Any

    def __getattr__(self, item):
        return getattr(self.env, item)

    def reset(self, key: jax.Array, params: WorldParams | None = None):
        obs, state = self.env.reset(key, params)
        return obs, TimeLimitState(env_state=state, episode_return=jnp.zeros(self.env.n_agents, obs.dtype))

    def step(self, key: jax.Array, state: "TimeLimitState", actions: jax.Array, params: WorldParams | None = None):
        params = self.env._params(params)
        key_step, key_reset = jax.random.split(key)
        next_obs, env_state, reward, done, info = self.env.step(key_step, state.env_state, actions, params)
        episode_return = state.episode_return + reward
        truncated = env_state.t >= params.max_steps
        reset_obs, reset_state = self.env.reset(key_reset, params)
        obs = jnp.where(truncated, reset_obs, next_obs)
        env_state = jax.tree.map(lambda r, s: jnp.where(truncated, r, s), reset_state, env_state)
        info = dict(info)
        info.update(next_obs=next_obs, truncated=truncated, episode_return=episode_return)
        new_state = TimeLimitState(
            env_state=env_state, episode_return=jnp.where(truncated, 0.0, episode_return)
        )
        return obs, new_state, reward, done, info


@struct.dataclass
class TimeLimitState:
    """State of :class:`TimeLimit`.

    Attributes:
      env_state: the wrapped scenario's state.
      episode_return: ``[n_agents]`` return accumulated in the running episode.
    """

    env_state: Any
    episode_return: jax.Array
