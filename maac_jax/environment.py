"""The environment a config names, with its time limit."""
from __future__ import annotations

import envs_jax


def make_env(config) -> envs_jax.TimeLimit:
    """``config.env`` built with ``config.env_kwargs``, wrapped in the time limit (a ``TrainConfig``)."""
    env = envs_jax.make(config.env, **config.env_params)
    if len(set(env.n_actions)) != 1:  # pragma: no cover - all our envs have 5 actions
        raise ValueError("all agents must have the same number of actions")
    return envs_jax.TimeLimit(env)
