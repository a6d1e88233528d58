"""Replay buffer: store-once layout, wrap-around, sampling window, reward statistics."""
from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from maac_jax.buffer import ReplayBuffer

R, A, D, T = 3, 2, 4, 4


def make_steps(n_steps: int, seed: int = 0):
    """A synthetic stream of ``n_steps`` synchronous steps with episode length T.

    Observations encode (step, rollout, agent) so a sample can be traced back;
    the true next obs at an episode's last step differs from the next step's
    obs (which is a reset).
    """
    rng = np.random.default_rng(seed)
    obs, nxt, act, rew = [], [], [], []
    for k in range(n_steps):
        base = np.zeros((R, A, D), np.float32)
        base[..., 0] = k
        base[..., 1] = np.arange(R)[:, None]
        base[..., 2] = np.arange(A)[None, :]
        obs.append(base)
        n = base.copy()
        n[..., 0] = k + 1
        if k % T == T - 1:
            n[..., 3] = -1.0  # marks a final (pre-reset) observation
        nxt.append(n)
        act.append(rng.integers(0, 5, (R, A)))
        rew.append(rng.normal(3.0, 2.0, (R, A)).astype(np.float32))
    return obs, nxt, act, rew


def fill(buf: ReplayBuffer, n_steps: int, start: int = 0, seed: int = 0):
    state = buf.init()
    obs, nxt, act, rew = make_steps(n_steps, seed)
    add = jax.jit(buf.add)
    for k in range(start, n_steps):
        state = add(state, k, obs[k], act[k], rew[k], nxt[k], start)
    return state, (obs, nxt, act, rew)


@pytest.mark.parametrize("n_steps", [5, 10, 23])
def test_samples_are_true_transitions_of_the_window(n_steps):
    buf = ReplayBuffer(capacity_steps=10, n_rollouts=R, n_agents=A, obs_dim=D, episode_length=T)
    state, (obs, nxt, act, rew) = fill(buf, n_steps)
    batch = jax.jit(buf.sample, static_argnums=(3, 4))(state, jax.random.PRNGKey(0), n_steps - 1, 500, False)
    chex.assert_shape(batch.obs, (500, A, D))
    chex.assert_shape(batch.next_obs, (500, A, D))
    chex.assert_shape(batch.action, (500, A))
    chex.assert_shape(batch.reward, (500, A))
    steps = np.asarray(batch.obs[:, 0, 0]).astype(int)
    rows = np.asarray(batch.obs[:, 0, 1]).astype(int)
    oldest = max(0, n_steps - 10)
    assert steps.min() >= oldest and steps.max() == n_steps - 1
    assert len(set(steps)) == n_steps - oldest  # every held step gets sampled
    for i in range(500):
        k, r = steps[i], rows[i]
        np.testing.assert_array_equal(batch.obs[i], obs[k][r])
        np.testing.assert_array_equal(batch.next_obs[i], nxt[k][r])
        np.testing.assert_array_equal(batch.action[i], act[k][r])
        np.testing.assert_array_equal(batch.reward[i], rew[k][r])


def test_size_and_capacity():
    buf = ReplayBuffer(capacity_steps=10, n_rollouts=R, n_agents=A, obs_dim=D, episode_length=T)
    assert buf.capacity == 30
    assert int(buf.size(0)) == R and int(buf.size(9)) == 30 and int(buf.size(50)) == 30
    assert int(buf.size(12, start=10)) == 3 * R
    # obs stored once: obs + reward + int8 action per slot, plus final obs per episode.
    assert buf.nbytes() == 11 * R * A * (4 * D + 4 + 1) + (10 // T + 2) * R * A * D * 4


@pytest.mark.parametrize("n_steps", [1, 7, 10, 31])
def test_incremental_reward_statistics_match_a_full_pass(n_steps):
    buf = ReplayBuffer(capacity_steps=10, n_rollouts=R, n_agents=A, obs_dim=D, episode_length=T)
    state, (_, _, _, rew) = fill(buf, n_steps, seed=1)
    held = np.concatenate(rew[max(0, n_steps - 10):n_steps])  # [n*R, A]
    mean, std = buf.reward_mean_std(state, n_steps - 1)
    chex.assert_shape(mean, (A,))
    np.testing.assert_allclose(mean, held.mean(0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(std, held.std(0), rtol=1e-4, atol=1e-5)


def test_normalised_rewards():
    buf = ReplayBuffer(capacity_steps=10, n_rollouts=R, n_agents=A, obs_dim=D, episode_length=T)
    state, (obs, _, _, rew) = fill(buf, 14, seed=2)
    held = np.concatenate(rew[4:14])
    batch = buf.sample(state, jax.random.PRNGKey(1), 13, 64, True)
    raw = buf.sample(state, jax.random.PRNGKey(1), 13, 64, False)
    np.testing.assert_allclose(batch.reward, (raw.reward - held.mean(0)) / held.std(0), rtol=1e-4, atol=1e-4)
    scaled = buf.sample(state, jax.random.PRNGKey(1), 13, 64, True, shift=False)  # scaled only: signs kept
    np.testing.assert_allclose(scaled.reward, raw.reward / held.std(0), rtol=1e-5)
    assert np.array_equal(np.sign(scaled.reward), np.sign(raw.reward))


def test_reward_shift_is_refused_where_nothing_reads_it():
    from maac_jax.methods import get_method

    with pytest.raises(ValueError, match="^reward_shift is ignored without normalize_rewards"):
        get_method("maac").make_config(env="rover_tower", normalize_rewards=False, reward_shift=False)
    with pytest.raises(ValueError, match="method coma does not use reward_shift"):
        get_method("coma").make_config(env="rover_tower", reward_shift=False)
    assert get_method("maddpg").make_config(env="rover_tower", reward_shift=False).reward_shift is False


def test_statistics_stay_accurate_over_many_wraps():
    """Running sums with add/subtract must not drift (float32, Kahan-compensated)."""
    buf = ReplayBuffer(capacity_steps=50, n_rollouts=R, n_agents=A, obs_dim=1, episode_length=5)
    state = buf.init()
    rng = np.random.default_rng(0)
    rewards = rng.normal(-40.0, 0.5, (3000, R, A)).astype(np.float32)
    zeros = jnp.zeros((R, A, 1))

    def body(s, kr):
        k, r = kr
        return buf.add(s, k, zeros, jnp.zeros((R, A), jnp.int32), r, zeros), None

    state, _ = jax.lax.scan(body, state, (jnp.arange(3000), jnp.asarray(rewards)))
    held = rewards[-50:].reshape(-1, A).astype(np.float64)
    mean, std = buf.reward_mean_std(state, 2999)
    np.testing.assert_allclose(mean, held.mean(0), rtol=1e-6)
    np.testing.assert_allclose(std, held.std(0), rtol=2e-3)


def test_buffer_started_late_only_samples_what_it_holds():
    """A run resumed without its buffer refills it from the resume step on."""
    buf = ReplayBuffer(capacity_steps=10, n_rollouts=R, n_agents=A, obs_dim=D, episode_length=T)
    state, (_, _, _, rew) = fill(buf, 9, start=6)
    batch = buf.sample(state, jax.random.PRNGKey(0), 8, 200, False, 6)
    steps = np.asarray(batch.obs[:, 0, 0]).astype(int)
    assert set(steps) == {6, 7, 8}
    mean, _ = buf.reward_mean_std(state, 8, start=6)
    np.testing.assert_allclose(mean, np.concatenate(rew[6:9]).mean(0), rtol=1e-5)


def test_continuous_action_vectors_are_stored_and_sampled_as_they_are():
    """``action_size = U``: float32 ``[R, A, U]`` per step, sampled unrounded alongside their transitions."""
    u = 3
    buf = ReplayBuffer(capacity_steps=10, n_rollouts=R, n_agents=A, obs_dim=D, episode_length=T, action_size=u)
    obs, nxt, _, rew = make_steps(13)
    rng = np.random.default_rng(1)
    act = [rng.uniform(-1, 1, (R, A, u)).astype(np.float32) for _ in range(13)]
    state = buf.init()
    chex.assert_shape(state.action, (11, R, A, u))
    assert state.action.dtype == jnp.float32
    add = jax.jit(buf.add)
    for k in range(13):
        state = add(state, k, obs[k], act[k], rew[k], nxt[k])
    batch = jax.jit(buf.sample, static_argnums=(3, 4))(state, jax.random.PRNGKey(0), 12, 200, False)
    chex.assert_shape(batch.action, (200, A, u))
    assert batch.action.dtype == jnp.float32
    steps = np.asarray(batch.obs[:, 0, 0]).astype(int)
    rows = np.asarray(batch.obs[:, 0, 1]).astype(int)
    for i in range(200):
        np.testing.assert_array_equal(batch.action[i], act[steps[i]][rows[i]])
    last = buf.last_steps(state, 12, 4)
    chex.assert_shape(last.action, (4, R, A, u))
    np.testing.assert_array_equal(last.action, np.stack(act[9:13]))
    # memory: 4 bytes per action entry instead of one int8 per agent
    assert buf.nbytes() == 11 * R * A * (4 * D + 4 + 4 * u) + (10 // T + 2) * R * A * D * 4
    assert buf.resized(20).action_size == u
    with pytest.raises(ValueError, match="no available-action masks"):
        ReplayBuffer(10, R, A, D, T, action_size=u, n_avail=5)


def test_the_trainer_samples_with_the_configured_reward_shift():
    """The same tiny run with and without ``reward_shift``: identical until the first update, then the critic
    losses part (the targets' rewards differ by the buffer's mean over its std)."""
    from maac_jax import make_train
    from maac_jax.methods import get_method

    def losses(shift):
        config = get_method("maddpg").make_config(env="rover_tower", env_kwargs={"n_pairs": 2, "n_landmarks": 3},
                                                  n_rollouts=3, episode_length=5, buffer_size=120, batch_size=16,
                                                  steps_per_update=6, num_updates=2, pol_hidden_dim=8,
                                                  critic_hidden_dim=8, reward_shift=shift)
        trainer = make_train(config)
        _, metrics = jax.jit(trainer.run, static_argnums=2)(trainer.init(jax.random.PRNGKey(0)), 0, 3)
        return np.asarray(metrics["critic_loss"]), np.asarray(metrics["episode_return"])

    (loss_shift, ret_shift), (loss_scale, ret_scale) = losses(True), losses(False)
    np.testing.assert_array_equal(ret_shift[:2], ret_scale[:2])  # no update changed the acting yet
    updated = ~np.isnan(loss_shift)
    assert updated.any() and np.all(np.abs(loss_shift[updated] - loss_scale[updated]) > 1e-6)
