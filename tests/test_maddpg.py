"""MADDPG and DDPG (``maac_jax.methods.maddpg``): shapes, losses and gradients against a loop
transcription, the Gumbel straight-through estimator, the sequential agent order, the buffer rule.

The transcription below is written from maddpg-pytorch's equations, per
agent on 2-D ``[B, features]`` arrays with the agent's true sizes (padded
columns and kernel rows never read), the critic input built by a loop over
agents and the greedy actions by a loop over samples; values in float64
numpy, gradients by ``jax.grad`` in float64, against ``maac_jax`` in float32.
Tolerances: values ``rtol = atol = 1e-5``, gradients ``rtol = 1e-5, atol = 1e-6``.
"""
from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from maac_jax import default_config
from maac_jax.buffer import Batch
from maac_jax.environment import make_env
from maac_jax.methods import get_method
from maac_jax.methods.maddpg import (DDPGConfig, MADDPGConfig, gumbel_noise, gumbel_straight_through, make_losses,
                                     make_networks, onehot_from_logits, take)
from maac_jax.methods.sizing import param_counts, resolve_sizes
from maac_jax.train import make_train

U, B = 5, 8
DIMS = (6, 6, 4)
EPS, MOMENTUM = 1e-5, 0.1
VALUE_TOL = dict(rtol=1e-5, atol=1e-5)
GRAD_TOL = dict(rtol=1e-5, atol=1e-6)


def config(method="maddpg", **kw):
    """The method's own config (what make_networks / make_losses read)."""
    cls = {"maddpg": MADDPGConfig, "ddpg": DDPGConfig}[method]
    return cls(pol_hidden_dim=8, critic_hidden_dim=8, **kw)


def setup(method, other_actions="current", seed=0):
    cfg = config(method, **({"other_actions": other_actions} if method == "maddpg" else {}))
    nets = make_networks(cfg, DIMS, U, centralised=method == "maddpg")
    losses = make_losses(cfg, nets, other_actions if method == "maddpg" else "buffer")
    rng = np.random.default_rng(seed)
    width = max(DIMS)
    mask = (np.arange(width)[None] < np.array(DIMS)[:, None])[None]
    obs = jnp.asarray(rng.normal(size=(B, len(DIMS), width)) * mask, jnp.float32)
    next_obs = jnp.asarray(rng.normal(size=(B, len(DIMS), width)) * mask, jnp.float32)
    batch = Batch(obs=obs, action=jnp.asarray(rng.integers(0, U, (B, len(DIMS))), jnp.int32),
                  reward=jnp.asarray(rng.normal(size=(B, len(DIMS))), jnp.float32), next_obs=next_obs)
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(seed), 3)
    pvars = nets.policy.init(k1, obs, train=False)
    x = nets.critic_inputs(obs, jax.nn.one_hot(batch.action, U))
    cparams = nets.critic.init(k2, x, train=True)["params"]
    tcparams = nets.critic.init(k3, x, train=True)["params"]

    def perturb(tree, seed):  # BN affine away from 1 / 0 on real inputs (padded ones as the init leaves them)
        r = np.random.default_rng(seed)
        out = jax.tree.map(np.array, tree)
        real = np.any(out["fc1"]["kernel"] != 0, axis=-1)  # padded inputs' kernel rows start at zero
        for name in ("scale", "bias"):
            v = out["input_norm"][name]
            out["input_norm"][name] = (v + 0.3 * r.normal(size=v.shape) * real).astype(np.float32)
        return jax.tree.map(jnp.asarray, out)

    pp = perturb(pvars["params"], seed + 1)
    tpp = perturb(pvars["params"], seed + 2)
    stats = {"input_norm": {"mean": jnp.asarray(rng.normal(size=(3, width)) * 0.1, jnp.float32),
                            "var": jnp.asarray(rng.uniform(0.5, 2, size=(3, width)), jnp.float32)}}
    return dict(cfg=cfg, nets=nets, losses=losses, batch=batch, pp=pp, tpp=tpp, ps=stats,
                cp=perturb(cparams, seed + 3), tcp=perturb(tcparams, seed + 4))


# ----------------------------------------------------------------------------
# The transcription


def to64(tree):
    return jax.tree.map(lambda x: np.asarray(x, np.float64), tree)


def mlp(xp, p, a, x, rows, tanh=False, raw_from=None):
    """maddpg-pytorch's MLPNetwork of agent ``a`` in training mode on ``x [B, w]``; ``rows`` are the
    positions of ``x``'s columns in the (padded) input of the stacked weights.  ``tanh``: the continuous
    policy's output function.  ``raw_from``: the columns from there on (a critic's actions, with
    ``critic_action_norm`` 'none') skip the normalisation and get the affine scale and bias alone."""
    mean = xp.mean(x, axis=0)
    var = xp.mean((x - mean) ** 2, axis=0)
    normed = (x - mean) / xp.sqrt(var + EPS)
    if raw_from is not None:
        normed = xp.concatenate([normed[:, :raw_from], x[:, raw_from:]], axis=1)
    h = normed * p["input_norm"]["scale"][a][rows] + p["input_norm"]["bias"][a][rows]
    h = xp.maximum(h @ p["fc1"]["kernel"][a][rows] + p["fc1"]["bias"][a], 0.0)
    h = xp.maximum(h @ p["fc2"]["kernel"][a] + p["fc2"]["bias"][a], 0.0)
    out = h @ p["fc3"]["kernel"][a] + p["fc3"]["bias"][a]
    return xp.tanh(out) if tanh else out


def greedy(z):
    """One-hot of each row's (first) maximum, a loop over samples."""
    z = np.asarray(z)
    out = np.zeros(z.shape)
    for b in range(z.shape[0]):
        out[b, int(np.argmax(z[b]))] = 1.0
    return out


def critic_in(centralised, i, obs, acts):
    """Critic ``i``'s input (list of per-agent arrays concatenated) and its rows in our layout."""
    width = max(DIMS)
    if centralised:
        parts = [obs[:, j, :DIMS[j]] for j in range(len(DIMS))] + [acts[j] for j in range(len(DIMS))]
        return parts, np.arange(sum(DIMS) + len(DIMS) * U)
    return [obs[:, i, :DIMS[i]], acts[i]], np.r_[0:DIMS[i], width:width + U]


def stored_action(batch, j, continuous):
    """Agent ``j``'s buffer action as the critic reads it: one-hot, or the action vector itself."""
    if continuous:
        return np.asarray(batch.action, np.float64)[:, j]
    return np.eye(U)[np.asarray(batch.action)[:, j]]


def obs_columns(centralised, i):
    """How many of critic ``i``'s input columns are observations (the actions follow)."""
    return sum(DIMS) if centralised else DIMS[i]


def loop_critic_loss(xp, cp, tcp, tpp, batch, i, centralised, gamma, continuous=False, raw_actions=False):
    """Continuous: the target actions are the target policies' tanh outputs (no noise, no clamp).
    ``raw_actions``: the critic's actions skip its input normalisation (``critic_action_norm`` 'none')."""
    raw_from = obs_columns(centralised, i) if raw_actions else None
    n = len(DIMS)
    nobs = np.asarray(batch.next_obs, np.float64)
    tgt = [mlp(np, tpp, j, nobs[:, j, :DIMS[j]], slice(DIMS[j]), tanh=continuous) for j in range(n)]
    tgt = tgt if continuous else [greedy(t) for t in tgt]
    parts, rows = critic_in(centralised, i, nobs, tgt)
    next_q = mlp(np, tcp, i, np.concatenate(parts, axis=1), rows, raw_from=raw_from)[:, 0]
    y = np.asarray(batch.reward, np.float64)[:, i] + gamma * next_q
    obs = np.asarray(batch.obs, np.float64)
    acts = [stored_action(batch, j, continuous) for j in range(n)]
    parts, rows = critic_in(centralised, i, obs, acts)
    q = mlp(xp, cp, i, xp.concatenate(parts, axis=1), rows, raw_from=raw_from)[:, 0]
    total = 0.0
    for b in range(B):
        total = total + (q[b] - y[b]) ** 2
    return total / B


def loop_policy_loss(xp, pp, cp, batch, gumbel, i, centralised, rule, temperature, reg, stop_gradient,
                     continuous=False, raw_actions=False):
    """Continuous: agent ``i``'s action is its policy's tanh output (the pathwise gradient; ``gumbel``
    unused), the others' (``current``) their policies' outputs, the regulariser on the action."""
    n = len(DIMS)
    obs = np.asarray(batch.obs, np.float64)
    logits = mlp(xp, pp, i, obs[:, i, :DIMS[i]], slice(DIMS[i]), tanh=continuous)
    if continuous:
        own = logits
    else:
        z = (logits + gumbel) / temperature
        ez = xp.exp(z - xp.max(z, axis=1, keepdims=True))
        soft = ez / xp.sum(ez, axis=1, keepdims=True)
        own = greedy(stop_gradient(soft)) - stop_gradient(soft) + soft
    acts = []
    for j in range(n):
        if j == i:
            acts.append(own)
        elif rule == "current":
            out = mlp(np, to64(jax.lax.stop_gradient(pp)) if xp is jnp else pp, j, obs[:, j, :DIMS[j]],
                      slice(DIMS[j]), tanh=continuous)
            acts.append(out if continuous else greedy(out))
        else:
            acts.append(stored_action(batch, j, continuous))
    parts, rows = critic_in(centralised, i, obs, acts)
    q = mlp(xp, cp, i, xp.concatenate(parts, axis=1), rows,
            raw_from=obs_columns(centralised, i) if raw_actions else None)[:, 0]
    return -xp.mean(q) + reg * xp.mean(logits ** 2)


def ema(stats, x):
    """PyTorch's running statistics after one training-mode forward on ``x [B, D]`` (float64)."""
    m = x.mean(axis=0)
    v = ((x - m) ** 2).sum(axis=0) / (x.shape[0] - 1)
    return (1 - MOMENTUM) * stats[0] + MOMENTUM * m, (1 - MOMENTUM) * stats[1] + MOMENTUM * v


# ----------------------------------------------------------------------------
# Shapes


@pytest.mark.parametrize("method", ["maddpg", "ddpg"])
def test_network_and_loss_shapes(method):
    s = setup(method)
    nets, batch, n, width = s["nets"], s["batch"], len(DIMS), max(DIMS)
    onehot = jax.nn.one_hot(batch.action, U)
    logits = nets.policy.apply({"params": s["pp"], "batch_stats": s["ps"]}, batch.obs, train=False)
    chex.assert_shape(logits, (B, n, U))
    w = sum(DIMS) + n * U if method == "maddpg" else width + U
    chex.assert_shape(nets.critic_inputs(batch.obs, onehot), (n, B, w))
    chex.assert_shape(nets.critic_input(batch.obs, onehot, 1), (1, B, w))
    chex.assert_shape(nets.q_values(s["cp"], batch.obs, onehot), (B, n))
    chex.assert_shape(s["cp"]["fc1"]["kernel"], (n, w, 8))
    chex.assert_shape(s["cp"]["input_norm"]["scale"], (n, w))
    chex.assert_shape(nets.joint_input(batch.obs, onehot), (B, sum(DIMS) + n * U))
    chex.assert_shape(onehot_from_logits(logits), (B, n, U))
    chex.assert_shape(gumbel_noise(jax.random.PRNGKey(0), (B, U)), (B, U))
    losses = s["losses"]
    tgt, tstats = losses.target_actions(s["tpp"], s["ps"], batch.next_obs, 1)
    chex.assert_shape(tgt, (B, n, U))
    chex.assert_trees_all_equal_shapes(tstats, s["ps"])
    loss, q = losses.critic_loss(take(s["cp"], 1), take(s["tcp"], 1), batch, tgt, 1)
    chex.assert_shape((loss, q), ((), (B,)))
    others, stats = losses.other_actions(s["pp"], s["ps"], batch, 1)
    chex.assert_shape(others, (B, n, U))
    loss, (stats_1, logits_1) = losses.policy_loss(take(s["pp"], 1), take(s["ps"], 1), take(s["cp"], 1), batch.obs,
                                                   others, jnp.zeros((B, U)), 1)
    chex.assert_shape((loss, logits_1, stats_1["input_norm"]["mean"]), ((), (B, U), (1, width)))


@pytest.mark.parametrize("method", ["maddpg", "ddpg"])
def test_learner_shapes_at_default_sizes(method):
    """ctc (8 agents, observations 86/84), the default policy and the matched critic size."""
    cfg = default_config("ctc", method=method)
    env = make_env(cfg)
    cfg = resolve_sizes(cfg)

    learner = get_method(method).build(cfg, env)
    shapes = jax.eval_shape(learner.init, jax.random.PRNGKey(0), jax.random.PRNGKey(1))
    w = sum(env.obs_dims) + 8 * U if method == "maddpg" else 86 + U
    chex.assert_shape(shapes.critic_params["fc1"]["kernel"], (8, w, cfg.method.critic_hidden_dim))
    chex.assert_shape(shapes.policy_params["fc1"]["kernel"], (8, 86, 128))
    chex.assert_shape(shapes.policy_stats["input_norm"]["mean"], (8, 86))
    chex.assert_shape(shapes.critic_opt[1][0].count, (8,))  # one Adam per agent
    obs = jax.ShapeDtypeStruct((4, 8, 86), jnp.float32)
    acts = jax.eval_shape(lambda st, o: learner.act(st, o, jax.random.PRNGKey(0), True), shapes, obs)
    chex.assert_shape(acts, (4, 8))


# ----------------------------------------------------------------------------
# Losses against the loops


@pytest.mark.parametrize("method", ["maddpg", "ddpg"])
@pytest.mark.parametrize("i", [0, 2])
def test_critic_loss_and_gradient_match_loops(method, i):
    s = setup(method, seed=i)
    losses, batch, centralised = s["losses"], s["batch"], method == "maddpg"
    tgt, tstats = losses.target_actions(s["tpp"], s["ps"], batch.next_obs, i)
    (loss, _), grad = jax.value_and_grad(losses.critic_loss, has_aux=True)(
        take(s["cp"], i), take(s["tcp"], i), batch, tgt, i)
    cp, tcp, tpp = to64(s["cp"]), to64(s["tcp"]), to64(s["tpp"])
    want = loop_critic_loss(np, cp, tcp, tpp, batch, i, centralised, s["cfg"].gamma)
    np.testing.assert_allclose(loss, want, **VALUE_TOL)
    with jax.enable_x64(True):
        want_grad = jax.grad(lambda p: loop_critic_loss(jnp, p, tcp, tpp, batch, i, centralised, s["cfg"].gamma))(
            jax.tree.map(jnp.asarray, cp))
    for (path, g), w in zip(jax.tree_util.tree_leaves_with_path(grad), jax.tree.leaves(want_grad)):
        np.testing.assert_allclose(g[0], w[i], **GRAD_TOL, err_msg=jax.tree_util.keystr(path))
    # target statistics: every target policy's (maddpg) or agent i's (ddpg) moved once on o'
    nobs = np.asarray(batch.next_obs, np.float64)
    for j in range(len(DIMS)):
        old = (np.asarray(s["ps"]["input_norm"]["mean"][j], np.float64), np.asarray(s["ps"]["input_norm"]["var"][j]))
        want_mean, want_var = ema(old, nobs[:, j]) if (centralised or j == i) else old
        np.testing.assert_allclose(tstats["input_norm"]["mean"][j], want_mean, **VALUE_TOL)
        np.testing.assert_allclose(tstats["input_norm"]["var"][j], want_var, **VALUE_TOL)


@pytest.mark.parametrize("method,rule", [("maddpg", "current"), ("maddpg", "buffer"), ("ddpg", "buffer")])
@pytest.mark.parametrize("i", [0, 2])
def test_policy_loss_and_gradient_match_loops(method, rule, i):
    s = setup(method, rule, seed=10 + i)
    losses, batch, cfg, centralised = s["losses"], s["batch"], s["cfg"], method == "maddpg"
    gumbel = gumbel_noise(jax.random.PRNGKey(i), (B, U))
    others, stats = losses.other_actions(s["pp"], s["ps"], batch, i)
    if rule == "buffer":  # the batch's actions, no policy evaluated
        np.testing.assert_array_equal(others, jax.nn.one_hot(batch.action, U))
        chex.assert_trees_all_equal(stats, s["ps"])
    (loss, (stats_i, _)), grad = jax.value_and_grad(losses.policy_loss, has_aux=True)(
        take(s["pp"], i), take(s["ps"], i), take(s["cp"], i), batch.obs, others, gumbel, i)
    pp, cp, g64 = to64(s["pp"]), to64(s["cp"]), np.asarray(gumbel, np.float64)
    args = (batch, g64, i, centralised, rule, cfg.gumbel_temperature, cfg.policy_reg)
    np.testing.assert_allclose(loss, loop_policy_loss(np, pp, cp, *args, stop_gradient=lambda x: x), **VALUE_TOL)
    with jax.enable_x64(True):
        want_grad = jax.grad(lambda p: loop_policy_loss(jnp, p, cp, *args, stop_gradient=jax.lax.stop_gradient))(
            jax.tree.map(jnp.asarray, pp))
    for (path, g), w in zip(jax.tree_util.tree_leaves_with_path(grad), jax.tree.leaves(want_grad)):
        np.testing.assert_allclose(g[0], w[i], **GRAD_TOL, err_msg=jax.tree_util.keystr(path))
    assert float(jnp.max(jnp.abs(grad["fc1"]["kernel"]))) > 1e-4  # the critic's gradient reaches the policy
    obs = np.asarray(batch.obs, np.float64)
    old = (np.asarray(s["ps"]["input_norm"]["mean"][i], np.float64), np.asarray(s["ps"]["input_norm"]["var"][i]))
    want_mean, want_var = ema(old, obs[:, i])
    np.testing.assert_allclose(stats_i["input_norm"]["mean"][0], want_mean, **VALUE_TOL)
    np.testing.assert_allclose(stats_i["input_norm"]["var"][0], want_var, **VALUE_TOL)


def test_gumbel_straight_through_hand_worked():
    """logits (0, ln 2, ln 5), no noise: soft sample p = (1, 2, 5) / 8, forward one-hot (0, 0, 1);
    the gradient of w . sample is the soft one's, J^T w / T with J = diag(p) - p p^T."""
    logits = jnp.log(jnp.array([[1.0, 2.0, 5.0]]))
    zero = jnp.zeros((1, 3))
    w = jnp.array([[1.0, -2.0, 0.5]])
    np.testing.assert_array_equal(gumbel_straight_through(logits, zero, 1.0), [[0.0, 0.0, 1.0]])
    p = np.array([1, 2, 5]) / 8
    # w . p = (1 - 4 + 2.5) / 8 = -1/16; grad_k = p_k (w_k - w . p)
    want = p * (np.array([1.0, -2.0, 0.5]) + 1 / 16)
    np.testing.assert_allclose(want, [17 / 128, -31 / 64, 45 / 128])
    grad = jax.grad(lambda z: jnp.sum(w * gumbel_straight_through(z, zero, 1.0)))(logits)
    np.testing.assert_allclose(grad[0], want, rtol=1e-6)
    # temperature 2: p = softmax(logits / 2) ~ (1, sqrt 2, sqrt 5), gradient halved
    q = np.sqrt([1.0, 2.0, 5.0]) / np.sum(np.sqrt([1.0, 2.0, 5.0]))
    grad2 = jax.grad(lambda z: jnp.sum(w * gumbel_straight_through(z, zero, 2.0)))(logits)
    np.testing.assert_allclose(grad2[0], q * (np.array([1.0, -2.0, 0.5]) - q @ [1.0, -2.0, 0.5]) / 2, rtol=1e-6)
    # the Gumbel draw moves the argmax: noise (3, 0, 0) picks action 0
    np.testing.assert_array_equal(gumbel_straight_through(logits, jnp.array([[3.0, 0, 0]]), 1.0), [[1.0, 0, 0]])


# ----------------------------------------------------------------------------
# The update iteration: agents in order


TINY = dict(env="rover_tower", env_kwargs={"n_pairs": 2, "n_landmarks": 3}, n_rollouts=3, episode_length=5,
            buffer_size=3 * 40, batch_size=16, steps_per_update=6, num_updates=2,
            pol_hidden_dim=16, critic_hidden_dim=16)


def filled(method, **kw):
    """A tiny trainer, its state with 10 steps of random transitions in the buffer, and k."""
    tr = make_train(get_method(method).make_config(**{**TINY, **kw}))
    state = tr.init(jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    n, width = tr.env.n_agents, tr.env.max_obs_dim
    buf = state.buffer
    add = jax.jit(tr.buffer.add)
    for k in range(10):
        o = jnp.asarray(rng.normal(size=(3, n, width)), jnp.float32)
        buf = add(buf, k, o, jnp.asarray(rng.integers(0, U, (3, n))), jnp.asarray(rng.normal(size=(3, n))),
                            o + 0.1)
    return tr, state.replace(buffer=buf), 9


@pytest.mark.parametrize("rule", ["current", "buffer"])
def test_agents_update_in_order(rule):
    """Agent 1's policy loss (as logged) is computed with agent 0's policy already updated in the same
    iteration ('current'), or with the batch's actions ('buffer'); every policy's running statistics
    move once per agent step (A times an iteration with 'current')."""
    tr, state, k = filled("maddpg", other_actions=rule, pi_lr=0.5)  # a large step flips agent 0's greedy actions
    n = tr.env.n_agents
    key = jax.random.PRNGKey(3)
    new, metrics = jax.jit(lambda s, key: tr.update_iteration(s, k, key))(state, key)
    agent_keys = [jax.random.split(kk) for kk in jax.random.split(key, n)]
    sample = jax.jit(lambda buf, ks: tr.buffer.sample(buf, ks, k, 16, True))
    batches = [sample(state.buffer, ks) for ks, _ in agent_keys]
    m = tr.config.method
    losses = make_losses(m, make_networks(m, tr.env.obs_dims, U, True), rule)
    old, upd = state.learner, new.learner

    @jax.jit
    def loss_1(pp):  # agent 1's policy loss with the policies pp, its updated critic, its batch and draw
        others, _ = losses.other_actions(pp, old.policy_stats, batches[1], 1)
        g = gumbel_noise(agent_keys[1][1], (16, U))
        return losses.policy_loss(take(old.policy_params, 1), take(old.policy_stats, 1),
                                  take(upd.critic_params, 1), batches[1].obs, others, g, 1)[0]

    sequential = jax.tree.map(lambda o, u: o.at[0].set(u[0]), old.policy_params, upd.policy_params)
    np.testing.assert_allclose(metrics["policy_loss"][1], loss_1(sequential), rtol=1e-5, atol=1e-6)
    if rule == "current":
        # a parallel update (every agent against the iteration's starting policies) logs another value
        assert abs(float(loss_1(old.policy_params)) - float(loss_1(sequential))) > 1e-4
    else:
        np.testing.assert_allclose(loss_1(old.policy_params), loss_1(sequential), rtol=1e-6)
    for j in range(n):
        mean = np.asarray(old.policy_stats["input_norm"]["mean"][j], np.float64)
        var = np.asarray(old.policy_stats["input_norm"]["var"][j], np.float64)
        tmean = np.asarray(old.target_policy_stats["input_norm"]["mean"][j], np.float64)
        tvar = np.asarray(old.target_policy_stats["input_norm"]["var"][j], np.float64)
        for i in range(n):
            if rule == "current" or i == j:
                mean, var = ema((mean, var), np.asarray(batches[i].obs[:, j], np.float64))
            tmean, tvar = ema((tmean, tvar), np.asarray(batches[i].next_obs[:, j], np.float64))
        np.testing.assert_allclose(upd.policy_stats["input_norm"]["mean"][j], mean, **VALUE_TOL)
        np.testing.assert_allclose(upd.policy_stats["input_norm"]["var"][j], var, **VALUE_TOL)
        np.testing.assert_allclose(upd.target_policy_stats["input_norm"]["mean"][j], tmean, **VALUE_TOL)
        np.testing.assert_allclose(upd.target_policy_stats["input_norm"]["var"][j], tvar, **VALUE_TOL)
    # targets: one soft update after all agents
    tau = m.tau
    np.testing.assert_allclose(upd.target_critic_params["fc2"]["kernel"],
                               (1 - tau) * old.target_critic_params["fc2"]["kernel"]
                               + tau * upd.critic_params["fc2"]["kernel"], rtol=1e-6, atol=1e-7)
    chex.assert_shape((metrics["critic_loss"], metrics["critic_grad_norm"], metrics["policy_loss"],
                       metrics["policy_grad_norm"], metrics["entropy"]), ((), (n,), (n,), (n,), (n,)))


# ----------------------------------------------------------------------------
# Configuration and sizes


def test_defaults_and_unused_fields():
    cfg = default_config("rover_tower", method="maddpg")
    m = cfg.method
    assert (m.pi_lr, m.q_lr, m.tau, m.gamma, cfg.num_updates, m.policy_clip, m.critic_clip,
            m.other_actions, m.critic_hidden_dim, m.pol_hidden_dim) == \
        (0.01, 0.01, 0.01, 0.95, 12, 0.5, 0.5, "current", 0, 128)
    with pytest.raises(ValueError, match="does not use other_actions"):
        default_config("rover_tower", method="ddpg", other_actions="buffer")
    with pytest.raises(ValueError, match="does not use reward_scale"):
        default_config("rover_tower", method="maddpg", reward_scale=10.0)


@pytest.mark.parametrize("env", ["ctc", "rover_tower", "coop_nav"])
def test_parameter_counts_match_maac(env):
    """Measured (policies + critics, all agents): rover_tower maddpg 503,472 / ddpg 502,336 against MAAC's
    502,992; ctc 727,536 / 727,640 against 727,248; coop_nav 225,336 / 225,597 against 225,182."""
    maac_cfg = default_config(env)
    maac = sum(param_counts(maac_cfg, make_env(maac_cfg)).values())
    for method in ("maddpg", "ddpg"):
        cfg = default_config(env, method=method)
        total = sum(param_counts(resolve_sizes(cfg), make_env(cfg)).values())
        assert abs(total / maac - 1) < 0.15, (method, total, maac)
