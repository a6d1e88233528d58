"""The policies and the attention critic against a loop transcription (``maac_loops``).

Sizes: 3 agents with coop_nav's observation 18 and 5 actions, and 8 agents
with CTC's padded observation 86 (true sizes ``(86,)*6 + (84,)*2``); small
hidden sizes, and once the paper's 128 hidden units / 4 heads.  The weights
are random draws (``maac_loops.random_params``: zero rows for padded inputs,
as the modules initialise them), except in the initialisation test.  The
transcription runs in float64 numpy, the modules in float32; values agree to
``rtol = atol = 1e-5``.
"""
from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import maac_loops as L
from maac_jax.methods.maac import AttentionCritic, attention_entropy, attention_logit_penalty
from maac_jax.networks import AgentBatchNorm, Policies, StackedDense

TOL = dict(rtol=1e-5, atol=1e-5)
U = 5
COOP = (18,) * 3
CTC = (86,) * 6 + (84,) * 2

# (obs dims, hidden, heads)
SIZES = {
    "coop-h16x2": (COOP, 16, 2),
    "ctc-h16x4": (CTC, 16, 4),
    "ctc-h128x4": (CTC, 128, 4),
}


make_obs = L.make_obs


@functools.lru_cache(maxsize=None)
def critic_setup(dims, hidden, heads, uniform=False, width=None):
    """``(module, jitted apply, parameter shapes)``; compiled once per size."""
    critic = AttentionCritic(obs_dims=dims, n_actions=U, hidden_dim=hidden, attend_heads=heads,
                             uniform_attention=uniform)
    width = max(dims) if width is None else width
    shapes = jax.eval_shape(critic.init, jax.random.PRNGKey(0), jnp.zeros((2, len(dims), width)),
                            jnp.zeros((2, len(dims)), jnp.int32))["params"]
    return critic, jax.jit(critic.apply), shapes


def make_critic(dims, hidden, heads, seed=0, uniform=False, width=None):
    critic, apply, shapes = critic_setup(dims, hidden, heads, uniform, width)
    return critic, apply, L.random_params(shapes, dims, np.random.default_rng(seed), width=width)


@functools.lru_cache(maxsize=None)
def policy_setup(dims, hidden, width=None):
    policy = Policies(obs_dims=dims, n_actions=U, hidden_dim=hidden)
    width = max(dims) if width is None else width
    shapes = jax.eval_shape(lambda k, o: policy.init(k, o, train=False), jax.random.PRNGKey(0),
                            jnp.zeros((2, len(dims), width)))
    apply_eval = jax.jit(lambda v, o: policy.apply(v, o, train=False))
    apply_train = jax.jit(lambda v, o: policy.apply(v, o, train=True, mutable=["batch_stats"]))
    return policy, apply_eval, apply_train, shapes


def make_policy(dims, hidden, seed=0, width=None):
    policy, apply_eval, apply_train, shapes = policy_setup(dims, hidden, width)
    return policy, apply_eval, apply_train, L.random_params(shapes["params"], dims, np.random.default_rng(seed),
                                                            width=width)


def random_stats(rng, dims):
    n, width = len(dims), max(dims)
    return {"mean": rng.normal(size=(n, width)).astype(np.float32),
            "var": rng.uniform(0.3, 3.0, size=(n, width)).astype(np.float32)}


def others(n, i):
    return [j for j in range(n) if j != i]


# ----------------------------------------------------------------------------
# Critic forward


@pytest.mark.parametrize("size", list(SIZES))
def test_critic_forward_matches_loops(size):
    dims, hidden, heads = SIZES[size]
    n, n_batch = len(dims), 32
    rng = np.random.default_rng(1)
    _, apply, params = make_critic(dims, hidden, heads, seed=3)
    obs = make_obs(rng, n_batch, dims)
    actions = rng.integers(0, U, size=(n_batch, n)).astype(np.int32)

    q, all_q, att = apply({"params": params}, obs, actions)
    chex.assert_shape(q, (n_batch, n))
    chex.assert_shape(all_q, (n_batch, n, U))
    chex.assert_shape([att["logits"], att["weights"]], (n_batch, heads, n, n))
    q, all_q, att = jax.tree.map(np.asarray, (q, all_q, att))

    rq, rall, rlogits, rweights = L.critic_forward(np, L.to64(params), obs.astype(np.float64), actions, dims, U,
                                                   heads)
    for i in range(n):
        np.testing.assert_allclose(q[:, i], rq[i], **TOL)
        np.testing.assert_allclose(all_q[:, i], rall[i], **TOL)
        np.testing.assert_array_equal(q[:, i], all_q[np.arange(n_batch), i, actions[:, i]])
        for h in range(heads):
            np.testing.assert_allclose(att["logits"][:, h, i, others(n, i)], rlogits[i][h], **TOL)
            np.testing.assert_allclose(att["weights"][:, h, i, others(n, i)], rweights[i][h], **TOL)
            np.testing.assert_array_equal(att["weights"][:, h, i, i], 0.0)
    np.testing.assert_allclose(np.sum(att["weights"], axis=-1), 1.0, rtol=0, atol=1e-6)
    # guards the comparison: the softmax weights are far from uniform, the logits not tiny
    assert np.max(np.abs(att["weights"][:, :, 0, 1:] - 1 / (n - 1))) > 0.02
    assert np.sqrt(np.mean(att["logits"] ** 2)) > 0.1

    # the attention helpers: entropy over j != i, logit penalty sum_h mean_{b, j != i} logits^2
    ent = attention_entropy(att["weights"])
    pen = attention_logit_penalty(att["logits"])
    chex.assert_shape(ent, (heads, n))
    chex.assert_shape(pen, (n,))
    for i in range(n):
        np.testing.assert_allclose(pen[i], sum(np.mean(rlogits[i][h] ** 2) for h in range(heads)), **TOL)
        for h in range(heads):
            w = rweights[i][h]
            np.testing.assert_allclose(ent[h, i], np.mean(-np.sum(w * np.log(w + 1e-8), axis=1)), **TOL)


def test_critic_one_hot_actions_equal_integer_actions():
    dims, hidden, heads = SIZES["coop-h16x2"]
    rng = np.random.default_rng(2)
    _, apply, params = make_critic(dims, hidden, heads, seed=4)
    obs = make_obs(rng, 32, dims)
    actions = rng.integers(0, U, size=(32, 3)).astype(np.int32)
    q, all_q, _ = apply({"params": params}, obs, actions)
    q1, all_q1, _ = apply({"params": params}, obs, np.eye(U, dtype=np.float32)[actions])
    np.testing.assert_allclose(q1, q, rtol=0, atol=1e-6)
    np.testing.assert_allclose(all_q1, all_q, rtol=0, atol=1e-6)


@pytest.mark.parametrize("size", ["coop-h16x2", "ctc-h16x4"])
def test_uniform_attention(size):
    dims, hidden, heads = SIZES[size]
    n, n_batch = len(dims), 16
    rng = np.random.default_rng(5)
    _, apply, params = make_critic(dims, hidden, heads, seed=6, uniform=True)
    obs = make_obs(rng, n_batch, dims)
    actions = rng.integers(0, U, size=(n_batch, n)).astype(np.int32)
    q, all_q, att = apply({"params": params}, obs, actions)
    chex.assert_shape(att["weights"], (n_batch, heads, n, n))
    q, all_q, att = jax.tree.map(np.asarray, (q, all_q, att))
    expected = (1.0 - np.eye(n)) / (n - 1)
    np.testing.assert_allclose(att["weights"], np.broadcast_to(expected, (n_batch, heads, n, n)), rtol=0, atol=1e-7)
    rq, rall, rlogits, _ = L.critic_forward(np, L.to64(params), obs.astype(np.float64), actions, dims, U, heads,
                                            uniform=True)
    for i in range(n):
        np.testing.assert_allclose(q[:, i], rq[i], **TOL)
        np.testing.assert_allclose(all_q[:, i], rall[i], **TOL)
        for h in range(heads):
            np.testing.assert_allclose(att["logits"][:, h, i, others(n, i)], rlogits[i][h], **TOL)


# ----------------------------------------------------------------------------
# Policies


@pytest.mark.parametrize("size", list(SIZES))
def test_policies_train_eval_and_running_stats(size):
    dims, hidden, _ = SIZES[size]
    n, width, n_batch = len(dims), max(dims), 32
    rng = np.random.default_rng(7)
    _, apply_eval, apply_train, params = make_policy(dims, hidden, seed=8)
    stats = random_stats(rng, dims)
    obs = make_obs(rng, n_batch, dims) * 2.0 + 0.5 * (np.arange(width) < np.asarray(dims)[:, None])
    obs = obs.astype(np.float32)
    p64 = L.to64(params)

    # eval mode: running statistics
    logits_eval = apply_eval({"params": params, "batch_stats": {"input_norm": stats}}, obs)
    chex.assert_shape(logits_eval, (n_batch, n, U))
    ref_eval = L.policy_logits(np, p64, obs.astype(np.float64), dims, stats=L.to64(stats))
    for i in range(n):
        np.testing.assert_allclose(logits_eval[:, i], ref_eval[i], **TOL)

    # train mode: batch statistics (biased variance); running stats updated with the unbiased one
    logits_train, upd = apply_train({"params": params, "batch_stats": {"input_norm": stats}}, obs)
    chex.assert_shape(logits_train, (n_batch, n, U))
    ref_train = L.policy_logits(np, p64, obs.astype(np.float64), dims)
    for i in range(n):
        np.testing.assert_allclose(logits_train[:, i], ref_train[i], **TOL)
    new = upd["batch_stats"]["input_norm"]
    chex.assert_shape([new["mean"], new["var"]], (n, width))
    ref_stats = L.running_stats(L.to64(stats), obs)
    np.testing.assert_allclose(new["mean"], ref_stats["mean"], **TOL)
    np.testing.assert_allclose(new["var"], ref_stats["var"], **TOL)
    # guards: train and eval outputs differ (the running stats are not the batch's)
    assert np.max(np.abs(np.asarray(logits_train) - np.asarray(logits_eval))) > 1e-2


def test_policy_running_stats_start_at_zero_mean_unit_variance():
    policy = Policies(obs_dims=COOP, n_actions=U, hidden_dim=16)
    stats = jax.jit(lambda k: policy.init(k, jnp.zeros((2, 3, 18)), train=False)["batch_stats"])(
        jax.random.PRNGKey(0))
    np.testing.assert_array_equal(stats["input_norm"]["mean"], np.zeros((3, 18)))
    np.testing.assert_array_equal(stats["input_norm"]["var"], np.ones((3, 18)))


def test_batch_norm_without_running_stats_needs_train():
    bn = AgentBatchNorm(track_running_stats=False)
    x = np.random.default_rng(0).normal(size=(2, 10, 3)).astype(np.float32)
    y = bn.apply({}, x, True)
    for a in range(2):
        np.testing.assert_allclose(y[a], L.bn_batch(np, x[a].astype(np.float64)), **TOL)
    with pytest.raises(ValueError):
        bn.apply({}, x, False)


# ----------------------------------------------------------------------------
# Padded agents and initialisation


def test_padded_policy_equals_policy_of_true_size():
    d, width, n, hidden, n_batch = 84, 86, 3, 16, 24
    rng = np.random.default_rng(9)
    _, eval_p, train_p, pp = make_policy((d,) * n, hidden, seed=10, width=width)  # on the padded width 86
    assert pp["fc1"]["kernel"].shape == (n, width, hidden)
    _, eval_t, train_t, _ = policy_setup((d,) * n, hidden)  # built on the true width 84
    vp = {"params": pp, "batch_stats": {"input_norm": random_stats(rng, (width,) * n)}}
    vt = {"params": {**pp, "fc1": {"kernel": pp["fc1"]["kernel"][:, :d], "bias": pp["fc1"]["bias"]}},
          "batch_stats": {"input_norm": {k: v[:, :d] for k, v in vp["batch_stats"]["input_norm"].items()}}}
    obs = make_obs(rng, n_batch, (d,) * n, width)
    lp, lt = eval_p(vp, obs), eval_t(vt, obs[:, :, :d])
    chex.assert_shape([lp, lt], (n_batch, n, U))
    np.testing.assert_allclose(lp, lt, rtol=1e-6, atol=1e-6)
    (lp, up), (lt, ut) = train_p(vp, obs), train_t(vt, obs[:, :, :d])
    chex.assert_shape([lp, lt], (n_batch, n, U))
    np.testing.assert_allclose(lp, lt, rtol=1e-6, atol=1e-6)
    for k in ("mean", "var"):
        np.testing.assert_allclose(up["batch_stats"]["input_norm"][k][:, :d], ut["batch_stats"]["input_norm"][k],
                                   rtol=1e-6, atol=1e-7)


def test_padded_critic_equals_critic_of_true_size():
    d, width, n, hidden, heads, n_batch = 84, 86, 3, 16, 2, 24
    rng = np.random.default_rng(11)
    _, apply_p, pp = make_critic((d,) * n, hidden, heads, seed=12, width=width)
    assert pp["sa_encoder"]["kernel"].shape == (n, width + U, hidden)
    _, apply_t, _ = critic_setup((d,) * n, hidden, heads)
    pt = dict(pp)
    k_sa = pp["sa_encoder"]["kernel"]
    pt["sa_encoder"] = {"kernel": np.concatenate([k_sa[:, :d], k_sa[:, width:]], axis=1),
                        "bias": pp["sa_encoder"]["bias"]}
    pt["state_encoder"] = {"kernel": pp["state_encoder"]["kernel"][:, :d], "bias": pp["state_encoder"]["bias"]}
    obs = make_obs(rng, n_batch, (d,) * n, width)
    actions = rng.integers(0, U, size=(n_batch, n)).astype(np.int32)
    qp, ap, attp = apply_p({"params": pp}, obs, actions)
    qt, at, attt = apply_t({"params": pt}, obs[:, :, :d], actions)
    chex.assert_shape([qp, qt], (n_batch, n))
    np.testing.assert_allclose(qp, qt, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(ap, at, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(attp["logits"], attt["logits"], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(attp["weights"], attt["weights"], rtol=1e-6, atol=1e-6)


def _assert_uniform_bound(w, bound, what):
    """``w`` drawn uniformly in ``+-bound``: within it, and reaching close to it (many draws)."""
    w = np.abs(np.asarray(w))
    assert w.max() <= bound * (1 + 1e-6), f"{what}: max {w.max()} above bound {bound}"
    assert w.max() >= bound * (1 - 10.0 / w.size), f"{what}: max {w.max()} far below bound {bound}"


def test_initialisation_is_torch_linear_on_true_sizes():
    # nn.Linear: weights and biases uniform in +-1/sqrt(fan_in), fan_in the agent's true input size;
    # kernel rows of padded inputs are zero
    dims, hidden, heads = CTC, 32, 4
    width = max(dims)
    critic = AttentionCritic(obs_dims=dims, n_actions=U, hidden_dim=hidden, attend_heads=heads)
    policy = Policies(obs_dims=dims, n_actions=U, hidden_dim=hidden)
    cp, pp = jax.jit(lambda k: (
        critic.init(k, jnp.zeros((2, 8, width)), jnp.zeros((2, 8), jnp.int32))["params"],
        policy.init(k, jnp.zeros((2, 8, width)), train=False)["params"]))(jax.random.PRNGKey(13))
    for i, d in enumerate(dims):
        for name, fan_in, rows in (("sa_encoder", d + U, list(range(d)) + list(range(width, width + U))),
                                   ("state_encoder", d, list(range(d)))):
            k = np.asarray(cp[name]["kernel"][i])
            _assert_uniform_bound(k[rows], 1 / np.sqrt(fan_in), f"critic {name} kernel {i}")
            np.testing.assert_array_equal(np.delete(k, rows, axis=0), 0.0)
            assert np.abs(np.asarray(cp[name]["bias"][i])).max() <= 1 / np.sqrt(fan_in)
        k = np.asarray(pp["fc1"]["kernel"][i])
        _assert_uniform_bound(k[:d], 1 / np.sqrt(d), f"policy fc1 kernel {i}")
        np.testing.assert_array_equal(k[d:], 0.0)
        assert np.abs(np.asarray(pp["fc1"]["bias"][i])).max() <= 1 / np.sqrt(d)
        _assert_uniform_bound(cp["head_fc1"]["kernel"][i], 1 / np.sqrt(2 * hidden), "head_fc1")
        _assert_uniform_bound(cp["head_fc2"]["kernel"][i], 1 / np.sqrt(hidden), "head_fc2")
        _assert_uniform_bound(pp["fc2"]["kernel"][i], 1 / np.sqrt(hidden), "fc2")
        _assert_uniform_bound(pp["fc3"]["kernel"][i], 1 / np.sqrt(hidden), "fc3")
    # the 84-wide agents have the larger bound, told apart from 1/sqrt(86)
    assert np.abs(np.asarray(pp["fc1"]["kernel"][7])).max() > 1 / np.sqrt(86)
    for name in ("key", "selector", "value"):
        assert cp[name].shape == (heads, hidden, hidden // heads)
        _assert_uniform_bound(cp[name], 1 / np.sqrt(hidden), name)
    assert cp["value_bias"].shape == (heads, hidden // heads)
    assert np.abs(np.asarray(cp["value_bias"])).max() <= 1 / np.sqrt(hidden)


def test_stacked_dense_is_one_dense_per_agent():
    rng = np.random.default_rng(15)
    x = rng.normal(size=(3, 7, 6)).astype(np.float32)
    layer = StackedDense(4, in_dims=(6, 5, 3))
    v = jax.jit(layer.init)(jax.random.PRNGKey(0), x)
    y = jax.jit(layer.apply)(v, x)
    chex.assert_shape(y, (3, 7, 4))
    k, b = np.asarray(v["params"]["kernel"], np.float64), np.asarray(v["params"]["bias"], np.float64)
    for a, d in enumerate((6, 5, 3)):
        np.testing.assert_array_equal(k[a, d:], 0.0)
        np.testing.assert_allclose(y[a], x[a, :, :d].astype(np.float64) @ k[a, :d] + b[a], **TOL)
