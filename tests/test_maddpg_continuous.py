"""MADDPG and DDPG with continuous actions (``maddpg-pytorch``'s default mode).

- One whole update iteration in float64 against the agent-by-agent loop of
  ``test_maddpg_update`` run in the code's continuous mode (``tanh``
  policies, target actions the target policies' outputs, the pathwise policy
  gradient, the regulariser on the action; ``test_maddpg``'s transcription
  with ``continuous=True``): every weight, target, statistic, Adam moment and
  metric to 1e-8, with the critics' actions as they are (the default) and
  batch-normalised (``critic_action_norm='batch'``, the code's own rule).
- Acting: greedy is the policy's output; exploring adds the OU state times
  the code's annealed scale (``ep_i`` = batch x rollouts) and clips to
  ``[-1, 1]``; the trainer carries the OU state per rollout, restarts it at
  every episode start and stores the exploring action it acted with.
- The policy head: ``tanh`` of a last layer initialised in ``+-3e-3``.
"""
from __future__ import annotations

import types

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from maac_jax.buffer import Batch
from maac_jax.methods import get_method
from maac_jax.train import make_train
from test_maddpg_update import (A, AgentBatches, B, DIMS, U, W, agent_keys, assert_matches_the_loop, learner_of,
                                loop_update, make_config, start_state)


def continuous_env():
    return types.SimpleNamespace(n_agents=A, obs_dims=DIMS, max_obs_dim=W, continuous_actions=True,
                                 action_dims=(U,) * A)


def random_batch(rng):
    mask = (np.arange(W)[None] < np.array(DIMS)[:, None])[None]
    return Batch(obs=jnp.asarray(rng.normal(size=(B, A, W)) * mask),
                 action=jnp.asarray(rng.uniform(-1, 1, (B, A, U))),
                 reward=jnp.asarray(rng.normal(size=(B, A))), next_obs=jnp.asarray(rng.normal(size=(B, A, W)) * mask))


@pytest.mark.parametrize("method,rule,norm", [("maddpg", "current", "auto"), ("maddpg", "current", "batch"),
                                              pytest.param("maddpg", "buffer", "auto", marks=pytest.mark.extended),
                                              pytest.param("ddpg", None, "auto", marks=pytest.mark.extended),
                                              pytest.param("ddpg", None, "batch", marks=pytest.mark.extended)])
def test_whole_continuous_update_iteration_matches_the_loop_in_float64(method, rule, norm):
    """``norm``: the critics' actions as they are (``auto``, the default) or batch-normalised as the code's
    input ``BatchNorm1d`` does (``batch``)."""
    kw = dict(other_actions=rule) if rule else {}
    kw["critic_action_norm"] = norm
    # clips between the agents' gradient norms, measured unclipped: batch-normalised actions, critics 9-11.7
    # maddpg, 3.6-8.1 ddpg, policies 0.72-1.04 maddpg, 0.17-1.09 ddpg; actions as they are, critics 8.0-12.7
    # maddpg, 2.8-9.0 ddpg, policies 0.39-0.68 (current) / 0.33-0.82 (buffer) maddpg, 0.60-0.87 ddpg
    critic_clip, policy_clip = {("maddpg", "batch"): (10.0, 0.9), ("ddpg", "batch"): (5.0, 0.5),
                                ("maddpg", "auto"): (10.0, 0.5), ("ddpg", "auto"): (5.0, 0.7)}[method, norm]
    config = make_config(method, tau=0.3, pi_lr=0.01, q_lr=0.01, critic_clip=critic_clip, policy_clip=policy_clip,
                         **kw)
    cfg = config.method
    with jax.enable_x64(True):
        learner = get_method(method).build(config, continuous_env())
        state = start_state(learner, seed=6)
        key = jax.random.PRNGKey(13)
        keys = agent_keys(key)
        rng = np.random.default_rng(7)
        batches = [random_batch(rng) for _ in range(A)]
        data = AgentBatches([ks for ks, _ in keys], batches)
        new, metrics = jax.jit(lambda s: learner.update_iteration(s, data, key))(state)
        want, want_metrics = loop_update(cfg, method, state, batches, [None] * A, continuous=True)
    assert "action_rms" in metrics and "entropy" not in metrics
    assert_matches_the_loop(learner_of(new), metrics, want, want_metrics, learner, cfg)


def test_tanh_head_init_and_acting():
    config = make_config("maddpg", n_rollouts=12, episode_length=25)
    learner = get_method("maddpg").build(config, continuous_env())
    state = learner.init(*jax.random.split(jax.random.PRNGKey(0)))
    fc3 = np.asarray(state.policy_params["fc3"]["kernel"])
    assert np.abs(fc3).max() <= 3e-3 and np.abs(fc3).max() > 2e-3  # uniform(-3e-3, 3e-3)
    obs = jax.random.normal(jax.random.PRNGKey(1), (12, A, W))
    greedy = learner.act(state, obs, jax.random.PRNGKey(2), False)
    chex.assert_shape(greedy, (12, A, U))
    assert np.all(np.abs(np.asarray(greedy)) < 1)
    noise = 4.0 * jax.random.normal(jax.random.PRNGKey(3), (12, A, U))
    step = 260  # batch 10 of 25-step episodes, 12 rollouts: the code's ep_i = 120
    explored = learner.act(state, obs, jax.random.PRNGKey(2), True, step, noise=noise)
    scale = 0.3 * (25000 - 120) / 25000
    np.testing.assert_allclose(explored, np.clip(np.asarray(greedy) + scale * np.asarray(noise), -1, 1), rtol=1e-6)
    assert np.any(np.abs(np.asarray(explored)) == 1.0)  # some clipped
    # a policy sample without a step (evaluation): the deterministic policy itself
    np.testing.assert_array_equal(learner.act(state, obs, jax.random.PRNGKey(2), True), greedy)
    # the OU state restarts where an episode starts, then takes one step (against the loop below)
    x = jnp.asarray(np.random.default_rng(5).normal(size=(3, A, U)), jnp.float32)
    fresh = jnp.asarray([True, False, True])
    k = jax.random.PRNGKey(4)
    np.testing.assert_allclose(learner.noise.step(x, k, fresh), ou_noise_loop(x, k, fresh, shared=False), rtol=1e-6)
    np.testing.assert_array_equal(learner.noise.init(12), np.zeros((12, A, U)))  # OUNoise.reset: mu = 0
    # shared_noise: the rollouts' states take one draw (two restarted rollouts stay equal)
    shared = get_method("maddpg").build(make_config("maddpg", n_rollouts=12, episode_length=25, shared_noise=True),
                                        continuous_env())
    got = np.asarray(shared.noise.step(x, k, fresh))
    np.testing.assert_allclose(got, ou_noise_loop(x, k, fresh, shared=True), rtol=1e-6)
    np.testing.assert_array_equal(got[0], got[2])


def ou_noise_loop(x, key, fresh, shared: bool):
    """maddpg-pytorch's ``OUNoise`` (``utils/noise.py``) per rollout and agent, as a loop: ``reset()`` sets the
    state to ``mu * ones`` (mu = 0) where an episode starts; ``noise()`` takes ``dx = theta (mu - x) + sigma
    randn(len(x))``, ``x += dx`` (theta 0.15, sigma 0.2).  The standard normals come from ``key``: one
    ``[R, A, U]`` draw, or (``shared``) one ``[A, U]`` draw for every rollout."""
    x, fresh = np.asarray(x, np.float64), np.asarray(fresh)
    n_rollouts, n_agents, n_dims = x.shape
    randn = np.asarray(jax.random.normal(key, (n_agents, n_dims) if shared else x.shape), np.float64)
    out = np.empty_like(x)
    for r in range(n_rollouts):
        for i in range(n_agents):
            state = np.zeros(n_dims) if fresh[r] else x[r, i].copy()  # reset(): mu * ones
            z = randn[i] if shared else randn[r, i]
            for d in range(n_dims):
                dx = 0.15 * (0.0 - state[d]) + 0.2 * z[d]
                state[d] = state[d] + dx
            out[r, i] = state
    return out
    assert np.all(got[0] != got[1])


@pytest.mark.extended  # ~20 s (a trainer compile); acting and the OU step stay in the default suite
def test_the_trainer_carries_the_noise_and_stores_the_actions_it_took():
    """No update in the batch (buffer below the batch size): the stored last action is the initial
    policy's output plus the carried OU state times the scale, clipped."""
    config = get_method("maddpg").make_config(env="coop_nav", env_kwargs={"continuous": True}, n_rollouts=3,
                                              episode_length=5, pol_hidden_dim=16, critic_hidden_dim=16,
                                              batch_size=64, buffer_size=300, n_exploration_episodes=4)
    trainer = make_train(config)
    state = trainer.init(jax.random.PRNGKey(0))
    state, metrics = jax.jit(trainer.run, static_argnums=2)(state, 0, 2)
    assert int(metrics["updates_in_batch"].sum()) == 0
    chex.assert_shape(state.noise, (3, 3, 2))
    last = 2 * 5 - 1
    obs_last, act_last = state.buffer.obs[last], state.buffer.action[last]
    greedy = trainer.act(state.learner, obs_last, jax.random.PRNGKey(9), False)
    scale = 0.3 * max(0, 4 - 3) / 4  # batch 1 of 3 rollouts: ep_i = 3
    np.testing.assert_allclose(act_last, np.clip(np.asarray(greedy) + scale * np.asarray(state.noise), -1, 1),
                               rtol=1e-5, atol=1e-6)
    assert float(jnp.max(jnp.abs(act_last - greedy))) > 1e-3  # the noise is in it
    assert np.all(np.isfinite(np.asarray(metrics["episode_return"])))


@pytest.mark.extended  # ~20 s (a trainer compile)
def test_the_trainer_restarts_every_rollouts_noise_where_its_episode_starts(monkeypatch):
    """The OU step replaced by a counter (``x + 1``): the trainer's exploration state then counts the steps
    since it last restarted.  Two batches of 5-step episodes: 5 for every rollout and agent at the end (10
    without the restart at the second episode's start), and each stored action is the policy's plus the
    scale times its step's count (1 to 5 within each episode)."""
    from maac_jax.methods import maddpg

    monkeypatch.setattr(maddpg, "ou_step", lambda x, key, shared=False: x + 1.0)
    config = get_method("maddpg").make_config(env="coop_nav", env_kwargs={"continuous": True}, n_rollouts=3,
                                              episode_length=5, pol_hidden_dim=16, critic_hidden_dim=16,
                                              batch_size=64, buffer_size=300, n_exploration_episodes=400,
                                              init_noise_scale=0.01)
    trainer = make_train(config)
    state = trainer.init(jax.random.PRNGKey(0))
    state, metrics = jax.jit(trainer.run, static_argnums=2)(state, 0, 2)
    assert int(metrics["updates_in_batch"].sum()) == 0
    np.testing.assert_array_equal(state.noise, np.full((3, 3, 2), 5.0))
    for t in range(10):  # buffer rows: batch 0's steps 0-4, then batch 1's
        greedy = np.asarray(trainer.act(state.learner, state.buffer.obs[t], jax.random.PRNGKey(9), False))
        episode = (t // 5) * 3  # the code's ep_i at the batch's start
        scale = 0.01 * (400 - episode) / 400
        np.testing.assert_allclose(state.buffer.action[t], np.clip(greedy + scale * (t % 5 + 1), -1, 1),
                                   rtol=1e-5, atol=1e-6, err_msg=f"step {t}")
