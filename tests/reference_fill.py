"""Shared by the reference tests: a trainer's state after the initial policies filled its buffer."""
from __future__ import annotations

import jax
import jax.numpy as jnp


def filled_by_initial_policies(trainer, n_steps: int, init_seed: int = 7, fill_seed: int = 11, act=None):
    """``trainer.init(PRNGKey(init_seed))`` after ``n_steps`` steps of all rollouts with the initial policies
    (their running statistics; actions sampled from the policies, ``act(..., explore=True)`` without a step),
    every transition added to the buffer; updates do not run.  ``act(learner, obs, key, explore)``, if given,
    replaces ``trainer.act``."""
    cfg, env = trainer.config, trainer.env
    act = trainer.act if act is None else act
    params = env.default_params.replace(max_steps=cfg.episode_length)

    def fill(state, xs):
        k, key = xs
        ka, ke = jax.random.split(key)
        acts = act(state.learner, state.obs, ka, True)
        obs, es, rew, _, info = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
            jax.random.split(ke, cfg.n_rollouts), state.env_state, acts, params)
        buf = trainer.buffer.add(state.buffer, k, state.obs, acts, rew, info["next_obs"])
        return state.replace(buffer=buf, env_state=es, obs=obs), None

    ks = jnp.arange(n_steps, dtype=jnp.int32)
    keys = jax.random.split(jax.random.PRNGKey(fill_seed), n_steps)
    state = trainer.init(jax.random.PRNGKey(init_seed))
    return jax.jit(lambda s: jax.lax.scan(fill, s, (ks, keys))[0])(state)
