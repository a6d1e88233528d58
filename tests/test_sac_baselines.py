"""MADDPG+SAC and COMA+SAC: critics, losses and gradients against ``baseline_loops``; structure; sizes.

As ``test_losses`` does for MAAC: the transcription's values in float64
numpy, its gradients with ``jax.grad`` in float64, against ``maac_jax`` in
float32; values ``rtol = atol = 1e-5``, gradients ``rtol = 1e-5, atol =
1e-6``.  Sampled actions are drawn with the same key from the
transcription's own logits (as ``test_losses.Setup.sample``).
"""
from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import baseline_loops as BL
import maac_loops as L
from maac_jax import default_config
from maac_jax.buffer import Batch
from maac_jax.config import SHARED_FIELDS
from maac_jax.environment import make_env
from maac_jax.methods import get_method
from maac_jax.methods.critics import (COMA_SHARED_PARAMS, ConcatenatingCritics, SharedCritic, maddpg_sac_critic,
                                      other_agents, true_entries)
from maac_jax.methods.base import ActorCriticState
from maac_jax.methods.maac import MAACConfig, attention_entropy
from maac_jax.methods.sac import SACConfig, loss_config, make_losses
from maac_jax.methods.sizing import _maac_reference, matched_critic_hidden, param_counts
from maac_jax.networks import Policies
from maac_jax.optim import global_norm

U = 5
COOP = (18,) * 3
ROVER = (11, 11, 6, 6)  # rover_tower n_pairs=2: two observation sizes, padded to 11
CTC = (86,) * 6 + (84,) * 2
VALUE_TOL = dict(rtol=1e-5, atol=1e-5)
GRAD_TOL = dict(rtol=1e-5, atol=1e-6)
METHODS = ("maddpg_sac", "coma_sac")
MODULES = {"maddpg_sac": ConcatenatingCritics, "coma_sac": SharedCritic}
SIZES = {"coop-h16": (COOP, 16), "rover-h12": (ROVER, 12)}
CFG = loss_config(MAACConfig())  # MAAC's gamma, reward scale, policy regulariser


def random_critic_params(shapes, rng, scale=1.0):
    """Kernels uniform in ``+-scale/sqrt(rows)``, biases in ``+-0.3 scale`` (float32)."""
    def leaf(path, s):
        name = path[-1].key
        if "kernel" in name:
            return (rng.uniform(-1, 1, s.shape) * scale / np.sqrt(s.shape[-2])).astype(np.float32)
        return (rng.uniform(-0.3, 0.3, s.shape) * scale).astype(np.float32)

    return jax.tree_util.tree_map_with_path(leaf, shapes)


class Setup:
    """One method at one size: modules, losses, jitted value-and-gradients (compiled once)."""

    def __init__(self, method, dims, hidden):
        self.method, self.dims, self.hidden = method, dims, hidden
        self.n, self.width = len(dims), max(dims)
        self.forward = BL.FORWARD[method]
        self.policy = Policies(obs_dims=dims, n_actions=U, hidden_dim=hidden)
        self.critic = MODULES[method](obs_dims=dims, n_actions=U, hidden_dim=hidden)
        self.critic_loss, self.policy_loss = make_losses(self.policy, self.critic, CFG,
                                                         regulariser=lambda aux: 0.0, critic_metrics=lambda aux: {})
        obs = jnp.zeros((2, self.n, self.width))
        self.critic_shapes = jax.eval_shape(self.critic.init, jax.random.PRNGKey(0), obs,
                                            jnp.zeros((2, self.n), jnp.int32))["params"]
        self.policy_shapes = jax.eval_shape(lambda k: self.policy.init(k, obs, train=False),
                                            jax.random.PRNGKey(0))["params"]
        self.apply = jax.jit(lambda p, o, a: self.critic.apply({"params": p}, o, a))
        self.critic_vg = jax.jit(jax.value_and_grad(self.critic_loss, has_aux=True))
        self.policy_vg = jax.jit(jax.value_and_grad(self.policy_loss, has_aux=True))

    def critic_params(self, seed, scale=1.0):
        return random_critic_params(self.critic_shapes, np.random.default_rng(seed), scale)

    def policy_params(self, seed):
        return L.random_params(self.policy_shapes, self.dims, np.random.default_rng(seed))

    def stats(self, seed):
        rng = np.random.default_rng(seed)
        return {"input_norm": {"mean": rng.normal(size=(self.n, self.width)).astype(np.float32) * 0.3,
                               "var": rng.uniform(0.5, 2.0, size=(self.n, self.width)).astype(np.float32)}}

    def batch(self, seed, n_batch=32):
        rng = np.random.default_rng(seed)
        return Batch(obs=L.make_obs(rng, n_batch, self.dims),
                     action=rng.integers(0, U, (n_batch, self.n)).astype(np.int32),
                     reward=rng.normal(size=(n_batch, self.n)).astype(np.float32),
                     next_obs=L.make_obs(rng, n_batch, self.dims))

    def sample(self, key, policy_params, obs):
        logits = L.policy_logits(np, L.to64(policy_params), np.asarray(obs, np.float64), self.dims)
        return np.asarray(jax.random.categorical(key, np.stack(logits, axis=1).astype(np.float32), axis=-1))

    def loop_forward(self, params, obs, actions):
        return self.forward(np, L.to64(params), np.asarray(obs, np.float64), np.asarray(actions), self.dims, U)


@functools.lru_cache(maxsize=None)
def setup(method, size) -> Setup:
    return Setup(method, *SIZES[size])


def assert_trees_close(actual, expected, what, **tol):
    flat_a = dict(jax.tree_util.tree_flatten_with_path(actual)[0])
    flat_e = jax.tree_util.tree_flatten_with_path(expected)[0]
    assert len(flat_a) == len(flat_e)
    for path, e in flat_e:
        np.testing.assert_allclose(np.asarray(flat_a[path], np.float64), np.asarray(e, np.float64),
                                   err_msg=f"{what} {jax.tree_util.keystr(path)}", **tol)


# ----------------------------------------------------------------------------
# Structure and shapes


@pytest.mark.parametrize("env_name, n_agents", [("ctc", 8), ("rover_tower", 8), ("coop_nav", 3)])
@pytest.mark.parametrize("method", METHODS)
def test_critic_shapes_at_default_sizes(method, env_name, n_agents):
    env = make_env(default_config(env_name))
    hidden = matched_critic_hidden(default_config(env_name, method=method))
    dims, s = tuple(env.obs_dims), sum(env.obs_dims)
    critic = MODULES[method](obs_dims=dims, n_actions=U, hidden_dim=hidden)
    obs = jax.ShapeDtypeStruct((1024, n_agents, env.max_obs_dim), jnp.float32)
    actions = jax.ShapeDtypeStruct((1024, n_agents), jnp.int32)
    params = jax.eval_shape(critic.init, jax.random.PRNGKey(0), obs, actions)["params"]
    q, all_q, aux = jax.eval_shape(lambda p, o, a: critic.apply({"params": p}, o, a), params, obs, actions)
    chex.assert_shape(q, (1024, n_agents))
    chex.assert_shape(all_q, (1024, n_agents, U))
    assert aux == {}
    n, h = n_agents, hidden
    if method == "maddpg_sac":  # only true observation entries and the others' actions are inputs
        chex.assert_shape([params["fc1"]["obs_kernel"], params["fc1"]["action_kernel"], params["fc1"]["bias"],
                           params["fc2"]["kernel"], params["fc3"]["kernel"]],
                          [(n, s, h), (n, (n - 1) * U, h), (n, h), (n, h, h), (n, h, U)])
    else:
        chex.assert_shape([params["fc1"]["obs_kernel"], params["fc1"]["action_kernel"], params["fc1"]["id_kernel"],
                           params["fc1"]["bias"], params["fc2"]["kernel"], params["fc3"]["kernel"]],
                          [(s, h), (n, U, h), (n, h), (h,), (h, h), (h, U)])
        assert set(params) == set(COMA_SHARED_PARAMS)


def test_index_helpers():
    idx = true_entries(np.arange(9.0).reshape(1, 3, 3), (3, 1, 2))[0]
    chex.assert_shape(idx, (6,))
    np.testing.assert_array_equal(idx, [0, 1, 2, 3, 6, 7])
    others = other_agents(4)
    chex.assert_shape(others, (4, 3))
    np.testing.assert_array_equal(others, [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])


@pytest.mark.parametrize("method", METHODS)
def test_init_is_pytorch_linear_on_true_fan_in(method):
    # uniform in +-1/sqrt(fan_in), the fan-in counting real inputs only (a padded input would lower the bound)
    dims = ROVER
    n, s = len(dims), sum(dims)
    critic = MODULES[method](obs_dims=dims, n_actions=U, hidden_dim=64)
    params = jax.jit(critic.init)(jax.random.PRNGKey(0), jnp.zeros((2, n, max(dims))),
                                  jnp.zeros((2, n), jnp.int32))["params"]
    fan_in = s + (n - 1) * U if method == "maddpg_sac" else s + n * U + n
    for name, leaf in params["fc1"].items():
        bound = np.max(np.abs(np.asarray(leaf)))
        assert 0.97 / np.sqrt(fan_in) < bound <= 1 / np.sqrt(fan_in), name
    for name in ("fc2", "fc3"):
        bound = np.max(np.abs(np.asarray(params[name]["kernel"])))
        assert 0.97 / np.sqrt(64) < bound <= 1 / np.sqrt(64), name


# ----------------------------------------------------------------------------
# Forward, losses, gradients against the transcription


@pytest.mark.parametrize("size", list(SIZES))
@pytest.mark.parametrize("method", METHODS)
def test_critic_forward(method, size):
    s = setup(method, size)
    params, batch = s.critic_params(1), s.batch(2)
    q, all_q, _ = s.apply(params, batch.obs, batch.action)
    chex.assert_shape(q, (32, s.n))
    chex.assert_shape(all_q, (32, s.n, U))
    ref_q, ref_all_q = s.loop_forward(params, batch.obs, batch.action)
    np.testing.assert_allclose(all_q, np.stack(ref_all_q, axis=1), **VALUE_TOL)
    np.testing.assert_allclose(q, np.stack(ref_q, axis=1), **VALUE_TOL)
    # integer and one-hot actions are the same input
    q1, all_q1, _ = s.apply(params, batch.obs, jax.nn.one_hot(batch.action, U))
    np.testing.assert_allclose(all_q1, all_q, rtol=1e-6, atol=1e-6)
    # padded observation entries are not inputs
    obs = np.array(batch.obs)
    for i, d in enumerate(s.dims):
        obs[:, i, d:] = 7.0
    np.testing.assert_array_equal(s.apply(params, obs, batch.action)[1], all_q)


@pytest.mark.parametrize("size", ["rover-h12"])  # two observation sizes (padding); coop: forward only
@pytest.mark.parametrize("method", METHODS)
def test_critic_loss_value_and_gradient(method, size):
    s = setup(method, size)
    cp, tcp, tpp = s.critic_params(11), s.critic_params(12), s.policy_params(13)
    batch, key = s.batch(14), jax.random.PRNGKey(15)
    (loss, metrics), grads = s.critic_vg(cp, tcp, {"params": tpp, "batch_stats": s.stats(16)}, batch, key)
    chex.assert_shape(loss, ())
    chex.assert_shape(metrics["critic_mse"], (s.n,))
    chex.assert_trees_all_equal_shapes(grads, cp)

    next_actions = s.sample(key, tpp, batch.next_obs)
    ys = BL.critic_targets(np, s.forward, L.to64(tcp), L.to64(tpp), np.asarray(batch.reward, np.float64),
                           np.asarray(batch.next_obs, np.float64), next_actions, s.dims, U, CFG.gamma,
                           CFG.reward_scale)
    obs64 = np.asarray(batch.obs, np.float64)
    ref_loss = BL.critic_loss(np, s.forward, L.to64(cp), obs64, batch.action, ys, s.dims, U)
    np.testing.assert_allclose(loss, ref_loss, **VALUE_TOL)
    ref_q, _ = s.loop_forward(cp, batch.obs, batch.action)
    np.testing.assert_allclose(metrics["critic_mse"], [np.mean((ref_q[i] - ys[i]) ** 2) for i in range(s.n)],
                               **VALUE_TOL)
    with jax.enable_x64(True):
        ref_grad = jax.jit(jax.grad(lambda p, o, a, y: BL.critic_loss(jnp, s.forward, p, o, a, y, s.dims, U)))(
            L.to64(cp), obs64, batch.action, ys)
        ref_grad = jax.tree.map(np.asarray, ref_grad)
    assert_trees_close(grads, ref_grad, "critic grad", **GRAD_TOL)
    assert float(global_norm(grads)) > 1e-2
    # the target depends on the drawn a' and on the target critic
    (other_key, _), _ = s.critic_vg(cp, tcp, {"params": tpp, "batch_stats": s.stats(16)}, batch,
                                    jax.random.PRNGKey(99))
    assert abs(float(other_key) - float(loss)) > 1e-5
    (same_target, _), _ = s.critic_vg(cp, cp, {"params": tpp, "batch_stats": s.stats(16)}, batch, key)
    assert abs(float(same_target) - float(loss)) > 1e-4


@pytest.mark.parametrize("size", ["rover-h12"])
@pytest.mark.parametrize("method", METHODS)
def test_policy_loss_value_and_gradient(method, size):
    s = setup(method, size)
    pp, cp, stats = s.policy_params(21), s.critic_params(22), s.stats(23)
    obs, key = s.batch(24).obs, jax.random.PRNGKey(25)
    (loss, (new_stats, metrics)), grads = s.policy_vg(pp, stats, cp, obs, key)
    chex.assert_shape(loss, ())
    chex.assert_shape([metrics["policy_loss"], metrics["entropy"]], (s.n,))
    chex.assert_trees_all_equal_shapes(grads, pp)
    chex.assert_trees_all_equal_shapes(new_stats, stats)

    actions = s.sample(key, pp, obs)  # all agents' actions from the current policies
    obs64 = np.asarray(obs, np.float64)
    critic_out = s.forward(np, L.to64(cp), obs64, actions, s.dims, U)
    ref = L.policy_losses(np, L.to64(pp), critic_out, obs64, actions, s.dims, CFG.reward_scale, CFG.policy_reg)
    np.testing.assert_allclose(metrics["policy_loss"], ref, **VALUE_TOL)
    np.testing.assert_allclose(loss, sum(ref), **VALUE_TOL)
    with jax.enable_x64(True):
        ref_grad = jax.jit(jax.grad(lambda p, c, o, a: sum(L.policy_losses(
            jnp, p, c, o, a, s.dims, CFG.reward_scale, CFG.policy_reg, stop_gradient=jax.lax.stop_gradient))))(
            L.to64(pp), critic_out, obs64, actions)
        ref_grad = jax.tree.map(np.asarray, ref_grad)
    assert_trees_close(grads, ref_grad, "policy grad", **GRAD_TOL)
    assert float(global_norm(grads)) > 1e-3


# ----------------------------------------------------------------------------
# What each critic reads


@pytest.mark.parametrize("method", METHODS)
def test_all_q_of_agent_i_ignores_its_own_action(method):
    s = setup(method, "rover-h12")
    params, batch = s.critic_params(31), s.batch(32)
    _, all_q, _ = s.apply(params, batch.obs, batch.action)
    for i in range(s.n):
        actions = np.array(batch.action)
        actions[:, i] = (actions[:, i] + 1 + np.arange(32) % (U - 1)) % U  # every sample's a_i changed
        _, changed, _ = s.apply(params, batch.obs, actions)
        np.testing.assert_array_equal(changed[:, i], all_q[:, i], err_msg=f"agent {i}")
        for j in range(s.n):
            if j != i:  # every other agent's critic reads a_i
                assert np.max(np.abs(np.asarray(changed[:, j] - all_q[:, j]))) > 1e-3, (i, j)


def test_coma_agent_id_tells_agents_apart():
    # agents 0 and 1 with equal actions and equal action-slot weights have equal inputs except their id
    s = setup("coma_sac", "rover-h12")
    params = jax.tree.map(np.array, s.critic_params(41))
    params["fc1"]["action_kernel"][1] = params["fc1"]["action_kernel"][0]
    batch = s.batch(42)
    actions = np.array(batch.action)
    actions[:, 1] = actions[:, 0]
    _, all_q, _ = s.apply(params, batch.obs, actions)
    assert np.max(np.abs(np.asarray(all_q[:, 0] - all_q[:, 1]))) > 1e-3
    same = jax.tree.map(np.array, params)
    same["fc1"]["id_kernel"][1] = same["fc1"]["id_kernel"][0]
    _, all_q_same, _ = s.apply(same, batch.obs, actions)
    np.testing.assert_allclose(all_q_same[:, 0], all_q_same[:, 1], rtol=1e-6, atol=1e-6)
    # and a change of agent 2's id weights changes agent 2's values only
    other = jax.tree.map(np.array, params)
    other["fc1"]["id_kernel"][2] += 0.5
    _, all_q_other, _ = s.apply(other, batch.obs, actions)
    assert np.max(np.abs(np.asarray(all_q_other[:, 2] - all_q[:, 2]))) > 1e-3
    np.testing.assert_array_equal(np.delete(np.asarray(all_q_other), 2, axis=1), np.delete(np.asarray(all_q), 2, 1))


# ----------------------------------------------------------------------------
# The learner: registry, shared-gradient scaling, sizes


@pytest.mark.parametrize("method", METHODS)
def test_registry_entry(method):
    spec = get_method(method)
    # exactly the SAC learner's fields (and every shared one)
    assert set(spec.config_class.field_names()) == set(SACConfig.field_names())
    assert spec.uses == frozenset(SHARED_FIELDS) | set(SACConfig.field_names())
    assert spec.auto_critic_hidden and spec.default("critic_hidden_dim") == 0
    with pytest.raises(ValueError, match="attend_heads"):
        default_config("coop_nav", method=method, attend_heads=2)


class FixedData:
    """A :class:`~maac_jax.methods.base.Data` whose ``sample`` returns one fixed batch."""

    def __init__(self, batch):
        self.batch = batch

    def sample(self, key, batch_size):
        return self.batch


def test_maddpg_sac_shares_nothing():
    config = default_config("coop_nav", method="maddpg_sac", critic_hidden_dim=12)
    assert maddpg_sac_critic(config, make_env(config)).shared == ()


@pytest.mark.parametrize("method", ["coma_sac"])
def test_update_iteration_scales_shared_gradients(method):
    # COMA's network is shared by the agents: its summed gradient is divided by N before the clip
    config = default_config("rover_tower", method=method, env_kwargs={"n_pairs": 2, "n_landmarks": 3},
                            n_rollouts=2, episode_length=5, buffer_size=40, batch_size=32,
                            pol_hidden_dim=12, critic_hidden_dim=12)
    env = make_env(config)
    learner = get_method(method).build(config, env)
    s = setup(method, "rover-h12")
    assert tuple(env.obs_dims) == s.dims
    state = learner.init(*jax.random.split(jax.random.PRNGKey(0)))
    assert isinstance(state, ActorCriticState)
    state = state.replace(critic_params=s.critic_params(51), target_critic_params=s.critic_params(52),
                          policy_params=s.policy_params(53), target_policy_params=s.policy_params(54))
    batch, key = s.batch(55), jax.random.PRNGKey(56)
    new, metrics = jax.jit(lambda st, k: learner.update_iteration(st, FixedData(batch), k))(state, key)
    assert set(metrics) == set(learner.metric_names)
    _, k_critic, _ = jax.random.split(key, 3)  # the iteration's critic key
    (_, _), grads = s.critic_vg(state.critic_params, state.target_critic_params,
                                {"params": state.target_policy_params, "batch_stats": state.target_policy_stats},
                                batch, k_critic)
    divisor = s.n if method == "coma_sac" else 1
    np.testing.assert_allclose(metrics["critic_grad_norm"], float(global_norm(grads)) / divisor, rtol=1e-5)
    assert not np.allclose(np.asarray(new.critic_params["fc3"]["bias"]), state.critic_params["fc3"]["bias"])


def _expected_maddpg_count(n, dims, h):
    s = sum(dims)
    return n * ((s + (n - 1) * U) * h + h + h * h + h + h * U + U)


@pytest.mark.parametrize("env_name", ["ctc", "rover_tower", "coop_nav"])
@pytest.mark.parametrize("method", METHODS)
def test_parameter_count_matches_maac(method, env_name):
    config = default_config(env_name, method=method)
    env = make_env(config)
    maac_counts = param_counts(_maac_reference(config), env)
    maac = sum(maac_counts.values())
    hidden = matched_critic_hidden(config)
    counts = param_counts(config.replace(method=config.method.replace(critic_hidden_dim=hidden)), env)
    assert set(counts) == {"policy", "critic"}
    policy, critic = counts["policy"], counts["critic"]
    assert abs(policy + critic - maac) <= 0.15 * maac, (hidden, policy + critic, maac)
    assert policy == maac_counts["policy"]  # MAAC's policies
    n, dims = env.n_agents, env.obs_dims
    if method == "maddpg_sac":
        assert critic == _expected_maddpg_count(n, dims, hidden)
    else:
        s, h = sum(dims), hidden
        assert critic == (s + n * U + n) * h + h + h * h + h + h * U + U


# ----------------------------------------------------------------------------
# MAAC (Uniform) from the registry.  The one place these tests build configs and touch the learner's fields.


def uniform_test_config(method, **kw):
    return default_config("rover_tower", method=method, env_kwargs={"n_pairs": 2, "n_landmarks": 3}, n_rollouts=2,
                          episode_length=5, buffer_size=40, batch_size=16, pol_hidden_dim=8,
                          critic_hidden_dim=8, attend_heads=2, **kw)


def make_learner_state(state):
    return state


def learner_of(state):
    return state


def with_learner(state, **fields):
    return state.replace(**fields)


def test_maac_uniform_from_the_registry_attends_uniformly_in_a_real_update():
    """``maac_uniform`` built through the registry: after one update iteration the attention entropy is
    ``log(N - 1)`` in every head and agent (every weight ``1/(N-1)``; the ``1e-8`` inside the log shifts it
    by ``~(N - 1) 1e-8``).  The same critic with learnt attention gives much lower entropies on that batch,
    so the check is not an accident of flat attention logits."""
    config = uniform_test_config("maac_uniform")
    env = make_env(config)
    n, dims = env.n_agents, tuple(env.obs_dims)
    learner = get_method("maac_uniform").build(config, env)
    state = make_learner_state(jax.jit(learner.init)(*jax.random.split(jax.random.PRNGKey(0))))
    cp = jax.tree.map(np.asarray, learner_of(state).critic_params)
    rng = np.random.default_rng(1)
    for name in ("key", "selector"):  # large attention logits: a learnt softmax would be far from uniform
        cp[name] = (rng.uniform(-1, 1, cp[name].shape) * 3.0).astype(np.float32)
    state = with_learner(state, critic_params=cp)
    rng = np.random.default_rng(2)
    batch = Batch(obs=L.make_obs(rng, 16, dims), action=rng.integers(0, U, (16, n)).astype(np.int32),
                  reward=rng.normal(size=(16, n)).astype(np.float32), next_obs=L.make_obs(rng, 16, dims))
    update = jax.jit(lambda st, k: learner.update_iteration(st, FixedData(batch), k))
    new, metrics = update(state, jax.random.PRNGKey(3))
    assert set(metrics) == set(learner.metric_names) and "attention_entropy" in metrics
    assert not np.allclose(np.asarray(learner_of(new).critic_params["head_fc2"]["bias"]), cp["head_fc2"]["bias"])
    entropy = np.asarray(metrics["attention_entropy"])
    chex.assert_shape(entropy, (2, n))
    np.testing.assert_allclose(entropy, np.full((2, n), np.log(n - 1)), rtol=0, atol=1e-6)
    learnt = learner.networks["critic"].clone(uniform_attention=False)
    weights = jax.jit(lambda p: learnt.apply({"params": p}, batch.obs, batch.action)[2]["weights"])(cp)
    assert np.max(np.log(n - 1) - np.asarray(attention_entropy(weights))) > 0.05
