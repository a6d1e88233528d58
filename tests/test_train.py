"""Trainer: configuration checks, the reference schedule, seeds under vmap, chunking."""
from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from maac_jax import MAACConfig, TrainConfig, config_from_dict, default_config, make_train
from maac_jax.runner import RunOptions

TINY = dict(
    env="rover_tower", env_kwargs={"n_pairs": 2, "n_landmarks": 3}, n_rollouts=3, episode_length=5,
    buffer_size=3 * 40, batch_size=16, steps_per_update=6, num_updates=2,
)
TINY_METHOD = dict(pol_hidden_dim=16, critic_hidden_dim=16, attend_heads=2)
N_BATCHES = 9  # episode batches of the tiny run (27 episodes of 3 rollouts)


def tiny_config(**kw) -> TrainConfig:
    """The tiny MAAC run with flat ``kw`` applied (MAAC's own fields to its method config)."""
    own = set(MAACConfig.field_names())
    method = MAACConfig(**{**TINY_METHOD, **{k: v for k, v in kw.items() if k in own}})
    return TrainConfig(method=method, **{**TINY, **{k: v for k, v in kw.items() if k not in own}})


@pytest.fixture(scope="module")
def trainer():
    return make_train(tiny_config())


@pytest.fixture(scope="module")
def run_fn(trainer):
    return jax.jit(trainer.run, static_argnums=2)


def leaves_equal(a, b) -> bool:
    return all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


# -- configuration ---------------------------------------------------------------------------
def test_defaults_are_the_reference_values():
    c = default_config("ctc")
    m = c.method
    assert isinstance(m, MAACConfig) and m.name == "maac"
    assert (c.n_rollouts, c.batch_size, c.buffer_size, c.steps_per_update, c.num_updates) == (12, 1024, 10**6, 100, 4)
    assert (m.pol_hidden_dim, m.critic_hidden_dim, m.attend_heads) == (128, 128, 4)
    assert (m.pi_lr, m.q_lr, m.tau, m.gamma, m.reward_scale) == (1e-3, 1e-3, 1e-3, 0.99, 100.0)
    assert c.episode_length == 100 and default_config("rover_tower").episode_length == 25
    assert RunOptions().n_episodes == 50_000  # the run length is a host option


@pytest.mark.parametrize("change, field", [
    (dict(attend_heads=3), "attend_heads"),
    (dict(batch_size=10_000, buffer_size=1200), "batch_size"),
    (dict(env="nope"), "env"),
    (dict(n_rollouts=0), "n_rollouts"),
    (dict(batch_size=1.5), "batch_size"),
    (dict(tau=0.0), "tau"),
    (dict(gamma=1.5), "gamma"),
    (dict(pi_lr=-1.0), "pi_lr"),
    (dict(uniform_attention="yes"), "uniform_attention"),
])
def test_bad_config_names_the_field(change, field):
    with pytest.raises(ValueError, match=field):
        tiny_config(**change)


def test_buffer_that_does_not_fit_in_memory_is_an_error():
    with pytest.raises(ValueError, match=r"replay buffer .* needs .* GiB"):
        make_train(default_config("ctc", buffer_size=10**9, batch_size=1024))


def test_config_round_trips_through_dict():
    c = tiny_config(tau=0.005, uniform_attention=True)
    assert config_from_dict(c.to_dict()) == c
    with pytest.raises(ValueError, match="unknown config fields"):
        config_from_dict({**c.to_dict(), "taux": 1})
    with pytest.raises(ValueError, match="unknown maac config fields"):  # a method field's misspelling
        config_from_dict({**c.to_dict(), "method": {**c.method.to_dict(), "taux": 1}})


# -- the program -----------------------------------------------------------------------------
def test_run_shapes_and_schedule(trainer, run_fn):
    cfg = trainer.config
    state = trainer.init(jax.random.PRNGKey(0))
    n_agents, width = trainer.env.n_agents, trainer.env.max_obs_dim
    chex.assert_shape(state.obs, (cfg.n_rollouts, n_agents, width))
    chex.assert_shape(state.learner.policy_stats["input_norm"]["mean"], (n_agents, width))
    state, m = run_fn(state, 0, N_BATCHES)
    nb = N_BATCHES
    chex.assert_shape(m["episode_return"], (nb, n_agents))
    chex.assert_shape(m["policy_loss"], (nb, n_agents))
    chex.assert_shape(m["entropy"], (nb, n_agents))
    chex.assert_shape(m["policy_grad_norm"], (nb, n_agents))
    chex.assert_shape(m["attention_entropy"], (nb, cfg.method.attend_heads, n_agents))
    chex.assert_shape(m["critic_loss"], (nb,))
    # The reference's schedule, transcribed: t counts env steps over all rollouts.
    t, expected, per_batch = 0, 0, []
    for b in range(nb):
        n = 0
        for _ in range(cfg.episode_length):
            t += cfg.n_rollouts
            if min(t, cfg.capacity) >= cfg.batch_size and t % cfg.steps_per_update < cfg.n_rollouts:
                n += cfg.num_updates
        per_batch.append(n)
        expected += n
    np.testing.assert_array_equal(np.asarray(m["updates_in_batch"]), per_batch)
    assert int(state.n_updates) == expected > 0
    assert int(state.step) == nb * cfg.episode_length
    # Batches without updates report NaN losses, the others finite values.
    losses = np.asarray(m["critic_loss"])
    assert np.all(np.isnan(losses[np.array(per_batch) == 0]))
    assert np.all(np.isfinite(losses[np.array(per_batch) > 0]))


# Chunking and seeds under vmap are checked for every method in tests/test_methods.py.


def test_rollouts_use_running_batch_norm_statistics(trainer, monkeypatch):
    """Greedy ``act`` is the argmax of the logits under the running statistics,
    and an update iteration moves those statistics (momentum 0.1, unbiased variance)."""
    from maac_jax.buffer import Batch
    from maac_jax.networks import BN_EPS, BN_MOMENTUM

    state = trainer.init(jax.random.PRNGKey(0))
    params, n_agents, width = state.learner.policy_params, trainer.env.n_agents, trainer.env.max_obs_dim
    policy = trainer.learner.networks["policy"]
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(4, 3, n_agents, width)).astype(np.float32)  # [..., A, D]
    stats = {"input_norm": {"mean": rng.normal(size=(n_agents, width)).astype(np.float32),
                            "var": rng.uniform(0.2, 3.0, size=(n_agents, width)).astype(np.float32)}}
    # Expected logits: the observations normalised by hand with the running
    # statistics, then the policy with statistics that normalise nothing.
    identity = {"input_norm": {"mean": np.zeros((n_agents, width), np.float32),
                               "var": np.full((n_agents, width), 1.0 - BN_EPS, np.float32)}}
    greedy = {}
    for name, st in (("init", state.learner.policy_stats), ("random", stats)):
        m, v = (np.asarray(st["input_norm"][k], np.float64) for k in ("mean", "var"))
        normalised = ((obs - m) / np.sqrt(v + BN_EPS)).astype(np.float32).reshape(-1, n_agents, width)
        logits = policy.apply({"params": params, "batch_stats": identity}, normalised, train=False)
        greedy[name] = np.asarray(trainer.act(state.learner.replace(policy_stats=st), obs, jax.random.PRNGKey(1),
                                              explore=False))
        chex.assert_shape(greedy[name], obs.shape[:-1])
        np.testing.assert_array_equal(greedy[name], np.argmax(np.asarray(logits), -1).reshape(obs.shape[:-1]))
    assert not np.array_equal(greedy["init"], greedy["random"])  # the statistics matter

    # One update iteration on a fixed batch: the running statistics move towards its statistics.
    n_batch = trainer.config.batch_size
    batch_obs = (2.0 + 1.5 * rng.normal(size=(n_batch, n_agents, width))).astype(np.float32)
    batch = Batch(obs=batch_obs, action=rng.integers(0, 5, (n_batch, n_agents)).astype(np.int32),
                  reward=rng.normal(size=(n_batch, n_agents)).astype(np.float32),
                  next_obs=rng.normal(size=(n_batch, n_agents, width)).astype(np.float32))
    monkeypatch.setattr(trainer.buffer, "sample", lambda *args, **kwargs: batch)
    state = state.replace(learner=state.learner.replace(policy_stats=jax.tree.map(jnp.asarray, stats)))
    new, _ = jax.jit(trainer.update_iteration)(state, 20, jax.random.PRNGKey(2))
    x = batch_obs.astype(np.float64)
    want_mean = (1 - BN_MOMENTUM) * stats["input_norm"]["mean"] + BN_MOMENTUM * x.mean(axis=0)
    want_var = (1 - BN_MOMENTUM) * stats["input_norm"]["var"] + BN_MOMENTUM * x.var(axis=0, ddof=1)
    np.testing.assert_allclose(new.learner.policy_stats["input_norm"]["mean"], want_mean, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(new.learner.policy_stats["input_norm"]["var"], want_var, rtol=1e-5, atol=1e-5)
    # The targets keep theirs (only the soft update of the weights touches the targets).
    assert leaves_equal(new.learner.target_policy_stats, state.learner.target_policy_stats)
