"""``experiments.action_baselines``: returns of zero / uniform policies against a plain Python loop."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import envs_jax
import toy_env  # noqa: F401  (registers "toy": availability masks, early ends, unequal action counts)
from experiments import action_baselines as B


def loop_return(env, params, key, length, actions_of, step=None):
    """One episode as ``episode_returns`` runs it: the return up to the first terminal step."""
    k_reset, k_steps = jax.random.split(key)
    _, state = env.reset(k_reset, params)
    ret, alive = 0.0, 1.0
    step = step or env.step  # single steps, one at a time
    for k in jax.random.split(k_steps, length):
        k_act, k_env = jax.random.split(k)
        _, state, reward, done, _ = step(k_env, state, actions_of(state, k_act), params)
        ret += alive * float(jnp.mean(reward))
        alive *= 0.0 if bool(jnp.any(done)) else 1.0
    return ret, alive


def test_continuous_zero_and_uniform_returns_match_the_loop():
    env = envs_jax.make("coop_nav", continuous=True)
    params = env.default_params.replace(max_steps=6)
    key, step = jax.random.PRNGKey(3), jax.jit(env.step)
    for scale in (0.0, 0.5):
        ret, alive = B.episode_returns(env, params, key, 3, 6, scale)
        for e, k in enumerate(jax.random.split(key, 3)):
            def act(state, k_act):
                a = B.uniform_actions(env, k_act, scale)
                assert float(jnp.max(jnp.abs(a))) <= scale
                return a
            want, want_alive = loop_return(env, params, k, 6, act, step)
            np.testing.assert_allclose(float(ret[e]), want, rtol=1e-5, atol=1e-5)
            assert float(alive[e]) == want_alive == 1.0


def test_discrete_draws_only_available_actions_and_stops_at_the_terminal_step():
    env = envs_jax.make("toy")
    params = env.default_params.replace(max_steps=12)
    key = jax.random.PRNGKey(0)
    ret, alive = B.episode_returns(env, params, key, 10, 12, 1.0)
    step = jax.jit(env.step)
    for e, k in enumerate(jax.random.split(key, 10)):
        def act(state, k_act):
            a = jax.random.categorical(k_act, jnp.where(env.avail_actions(state), 0.0, -jnp.inf), axis=-1)
            assert bool(jnp.all(env.avail_actions(state)[jnp.arange(3), a]))
            return a
        want, want_alive = loop_return(env, params, k, 12, act, step)
        np.testing.assert_allclose(float(ret[e]), want, rtol=1e-6)
        assert float(alive[e]) == want_alive
    assert 0 < float(jnp.mean(alive)) < 1  # some episodes ended early, some ran all steps


def test_command_prints_a_row_per_policy(capsys):
    B.main(["--env", "coop_nav", "--continuous", "--episode-length", "3", "--episodes", "2", "--scales", "0.5"])
    out = capsys.readouterr().out
    assert "| zero actions |" in out and "| uniform in +-0.5 |" in out and "uniform in +-1 " not in out
