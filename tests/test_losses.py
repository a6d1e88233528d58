"""MAAC's critic and policy losses, their gradients and the optimiser steps, against ``maac_loops``.

The transcription loops over agents and heads on single-agent 2-D arrays
(``maac_loops``); its values are computed in float64 numpy and its gradients
with ``jax.grad`` in float64 (``jax.enable_x64``), against ``maac_jax`` in
float32.  Tolerances: loss values ``rtol = atol = 1e-5``; gradients
``rtol = 1e-5, atol = 1e-6`` (the float32 accumulation errors seen are below
1e-7 for gradients of norm ~1-2); the numpy Adam/clip transcription
``rtol = 1e-5, atol = 1e-7`` on updates of size ~``lr`` (float32 rounding of
the parameters).

The sampled actions (``a'`` of the target policies in the critic loss, ``a``
of the current policies in the policy loss) depend on a PRNG key; the
transcription obtains them by calling ``jax.random.categorical`` with the
same key on its own logits ``[B, A, U]``, as ``methods.sac.sample_actions`` does
(the one place that mirrors the implementation).  The update-iteration test
instead replaces ``jax.random.categorical`` by a fixed Gumbel-argmax.
"""
from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import maac_loops as L
from maac_jax.buffer import Batch
from maac_jax.config import TrainConfig
from maac_jax.methods.maac import SHARED_CRITIC_PARAMS, AttentionCritic, MAACConfig, attention_regulariser
from maac_jax.methods.sac import LossConfig, make_losses, sample_actions, scale_shared
from maac_jax.networks import Policies
from maac_jax.optim import per_agent_clip, per_agent_norm, torch_clip_by_global_norm
from maac_jax.train import TrainState, make_train

U = 5
COOP = (18,) * 3
CTC = (86,) * 6 + (84,) * 2
VALUE_TOL = dict(rtol=1e-5, atol=1e-5)
GRAD_TOL = dict(rtol=1e-5, atol=1e-6)
CFG = LossConfig()  # gamma 0.99, reward scale 100, policy regulariser 1e-3
ATTEND_REG = 1e-3  # MAAC's attention regulariser, passed to make_losses explicitly

SIZES = {
    "coop-h16x2": (COOP, 16, 2),
    "ctc-h16x2": (CTC, 16, 2),
    "coop-h128x4": (COOP, 128, 4),
}


class Setup:
    """Modules, losses and their jitted value-and-gradients for one size (compiled once)."""

    def __init__(self, dims, hidden, heads, uniform=False):
        self.dims, self.hidden, self.heads, self.uniform = dims, hidden, heads, uniform
        self.n, self.width = len(dims), max(dims)
        self.policy = Policies(obs_dims=dims, n_actions=U, hidden_dim=hidden)
        self.critic = AttentionCritic(obs_dims=dims, n_actions=U, hidden_dim=hidden, attend_heads=heads,
                                      uniform_attention=uniform)
        self.critic_loss, self.policy_loss = make_losses(self.policy, self.critic, CFG,
                                                         *attention_regulariser(ATTEND_REG))
        obs = jnp.zeros((2, self.n, self.width))
        self.critic_shapes = jax.eval_shape(self.critic.init, jax.random.PRNGKey(0), obs,
                                            jnp.zeros((2, self.n), jnp.int32))["params"]
        self.policy_shapes = jax.eval_shape(lambda k: self.policy.init(k, obs, train=False),
                                            jax.random.PRNGKey(0))["params"]
        self.critic_vg = jax.jit(jax.value_and_grad(self.critic_loss, has_aux=True))
        self.policy_vg = jax.jit(jax.value_and_grad(self.policy_loss, has_aux=True))
        self.policy_grad_wrt_critic = jax.jit(jax.grad(lambda *a: self.policy_loss(*a)[0], argnums=2))

    def sample(self, key, policy_params, obs):
        """Actions drawn as ``sac.sample_actions`` draws them, from the transcription's logits.

        Training-mode logits ``[B, A, U]`` (float64, rounded to float32) and
        ``jax.random.categorical(key, logits, axis=-1)``.
        """
        logits = L.policy_logits(np, L.to64(policy_params), np.asarray(obs, np.float64), self.dims)
        return np.asarray(jax.random.categorical(key, np.stack(logits, axis=1).astype(np.float32), axis=-1))

    def critic_params(self, seed, scale=1.0):
        return L.random_params(self.critic_shapes, self.dims, np.random.default_rng(seed), scale)

    def policy_params(self, seed):
        return L.random_params(self.policy_shapes, self.dims, np.random.default_rng(seed))

    def stats(self, seed):
        rng = np.random.default_rng(seed)
        return {"input_norm": {"mean": rng.normal(size=(self.n, self.width)).astype(np.float32) * 0.3,
                               "var": rng.uniform(0.5, 2.0, size=(self.n, self.width)).astype(np.float32)}}

    def batch(self, seed, n_batch=32, reward_scale=1.0):
        rng = np.random.default_rng(seed)
        return Batch(obs=L.make_obs(rng, n_batch, self.dims), action=rng.integers(0, U, (n_batch, self.n)).astype(
            np.int32), reward=(reward_scale * rng.normal(size=(n_batch, self.n))).astype(np.float32),
            next_obs=L.make_obs(rng, n_batch, self.dims))


@functools.lru_cache(maxsize=None)
def setup(dims, hidden, heads, uniform=False) -> Setup:
    return Setup(dims, hidden, heads, uniform)


def global_norm(tree):
    return np.sqrt(sum(np.sum(np.square(x)) for _, x in L.tree_leaves(L.to64(tree))))


def assert_trees_close(actual, expected, what, **tol):
    for path, e in L.tree_leaves(L.to64(expected)):
        a = actual
        for k in path:
            a = a[k]
        np.testing.assert_allclose(np.asarray(a, np.float64), e, err_msg=f"{what} {'/'.join(path)}", **tol)
    assert len(list(L.tree_leaves(L.to64(actual)))) == len(list(L.tree_leaves(L.to64(expected))))


def loop_critic_loss_and_grad(s: Setup, cp, tcp, tpp, batch: Batch, next_actions, with_grad=True):
    """The transcription's critic loss (float64 numpy), MSE per agent, and its gradient (float64 jax)."""
    ys = L.critic_targets(np, L.to64(tcp), L.to64(tpp), np.asarray(batch.reward, np.float64),
                          np.asarray(batch.next_obs, np.float64), next_actions, s.dims, U, s.heads, CFG.gamma,
                          CFG.reward_scale, s.uniform)
    obs = np.asarray(batch.obs, np.float64)
    loss = L.critic_loss(np, L.to64(cp), obs, batch.action, ys, s.dims, U, s.heads, ATTEND_REG, s.uniform)
    q, _, _, _ = L.critic_forward(np, L.to64(cp), obs, batch.action, s.dims, U, s.heads, s.uniform)
    mse = [np.mean((q[i] - ys[i]) ** 2) for i in range(s.n)]
    if not with_grad:
        return loss, mse, None
    with jax.enable_x64(True):  # data as arguments: as closure constants XLA would fold the encoders slowly
        grad = jax.jit(jax.grad(lambda p, o, a, y: L.critic_loss(jnp, p, o, a, y, s.dims, U, s.heads,
                                                                 ATTEND_REG, s.uniform)))(
            L.to64(cp), obs, batch.action, ys)
        grad = jax.tree.map(np.asarray, grad)
    return loss, mse, grad


def loop_policy_loss_and_grad(s: Setup, pp, cp, obs, actions):
    """The transcription's per-agent policy losses (float64 numpy) and the gradient of their sum."""
    obs64 = np.asarray(obs, np.float64)
    q, all_q, _, _ = L.critic_forward(np, L.to64(cp), obs64, actions, s.dims, U, s.heads)
    losses = L.policy_losses(np, L.to64(pp), (q, all_q), obs64, actions, s.dims, CFG.reward_scale, CFG.policy_reg)
    with jax.enable_x64(True):
        grad = jax.jit(jax.grad(lambda p, c, o, a: sum(L.policy_losses(
            jnp, p, c, o, a, s.dims, CFG.reward_scale, CFG.policy_reg, stop_gradient=jax.lax.stop_gradient))))(
            L.to64(pp), (q, all_q), obs64, actions)
        grad = jax.tree.map(np.asarray, grad)
    return losses, grad


# ----------------------------------------------------------------------------
# Critic loss


@pytest.mark.parametrize("size", list(SIZES))
def test_critic_loss_value_and_gradient(size):
    s = setup(*SIZES[size])
    cp, tcp, tpp = s.critic_params(1), s.critic_params(2), s.policy_params(3)
    target_policy = {"params": tpp, "batch_stats": s.stats(4)}
    batch = s.batch(5)
    key = jax.random.PRNGKey(6)

    (loss, metrics), grads = s.critic_vg(cp, tcp, target_policy, batch, key)
    chex.assert_shape(loss, ())
    chex.assert_shape(metrics["critic_mse"], (s.n,))
    chex.assert_shape(metrics["attention_entropy"], (s.heads, s.n))
    chex.assert_trees_all_equal_shapes(grads, cp)

    next_actions = s.sample(key, tpp, batch.next_obs)
    ref_loss, ref_mse, ref_grad = loop_critic_loss_and_grad(s, cp, tcp, tpp, batch, next_actions)
    np.testing.assert_allclose(loss, ref_loss, **VALUE_TOL)
    np.testing.assert_allclose(metrics["critic_mse"], ref_mse, **VALUE_TOL)
    assert_trees_close(grads, ref_grad, "critic grad", **GRAD_TOL)

    # guards: the attention penalty is part of the loss, the gradient is not ~0, and the loss depends on
    # the sampling key (a' is drawn) and on the target networks
    assert ref_loss - sum(ref_mse) > 1e-4
    assert global_norm(grads) > 1e-2
    (loss_other_key, _), _ = s.critic_vg(cp, tcp, target_policy, batch, jax.random.PRNGKey(7))
    assert abs(float(loss_other_key) - float(loss)) > 1e-5
    (loss_same_target, _), _ = s.critic_vg(cp, cp, target_policy, batch, key)
    assert abs(float(loss_same_target) - float(loss)) > 1e-4

    # padded observation entries: no gradient into the kernel rows that read them
    for i, d in enumerate(s.dims):
        np.testing.assert_array_equal(grads["sa_encoder"]["kernel"][i, d:s.width], 0.0)
        np.testing.assert_array_equal(grads["state_encoder"]["kernel"][i, d:], 0.0)


def test_critic_loss_target_uses_target_policy_batch_statistics():
    # the target policies run in training mode: their running statistics do not matter
    s = setup(*SIZES["coop-h16x2"])
    cp, tcp, tpp = s.critic_params(11), s.critic_params(12), s.policy_params(13)
    batch, key = s.batch(14), jax.random.PRNGKey(15)
    (a, _), _ = s.critic_vg(cp, tcp, {"params": tpp, "batch_stats": s.stats(16)}, batch, key)
    (b, _), _ = s.critic_vg(cp, tcp, {"params": tpp, "batch_stats": s.stats(17)}, batch, key)
    assert float(a) == float(b)


def test_critic_loss_uniform_attention():
    s = setup(*SIZES["coop-h16x2"], uniform=True)
    cp, tcp, tpp = s.critic_params(21), s.critic_params(22), s.policy_params(23)
    batch, key = s.batch(24), jax.random.PRNGKey(25)
    (loss, metrics), grads = s.critic_vg(cp, tcp, {"params": tpp, "batch_stats": s.stats(26)}, batch, key)
    next_actions = s.sample(key, tpp, batch.next_obs)
    ref_loss, ref_mse, _ = loop_critic_loss_and_grad(s, cp, tcp, tpp, batch, next_actions, with_grad=False)
    np.testing.assert_allclose(loss, ref_loss, **VALUE_TOL)
    np.testing.assert_allclose(metrics["critic_mse"], ref_mse, **VALUE_TOL)
    # the logits only enter through their penalty: its gradient is 2e-3 logits dlogits
    assert global_norm({k: grads[k] for k in ("key", "selector")}) > 0
    np.testing.assert_allclose(metrics["attention_entropy"], np.log(s.n - 1), rtol=1e-6)


# ----------------------------------------------------------------------------
# Policy loss


@pytest.mark.parametrize("size", ["coop-h16x2", "ctc-h16x2"])
def test_policy_loss_value_gradient_and_stats(size):
    s = setup(*SIZES[size])
    pp, cp, stats = s.policy_params(31), s.critic_params(32), s.stats(33)
    obs = s.batch(34).obs
    key = jax.random.PRNGKey(35)

    (loss, (new_stats, metrics)), grads = s.policy_vg(pp, stats, cp, obs, key)
    chex.assert_shape(loss, ())
    chex.assert_shape([metrics["policy_loss"], metrics["entropy"]], (s.n,))
    chex.assert_trees_all_equal_shapes(grads, pp)
    chex.assert_trees_all_equal_shapes(new_stats, stats)

    actions = s.sample(key, pp, obs)
    ref_losses, ref_grad = loop_policy_loss_and_grad(s, pp, cp, obs, actions)
    np.testing.assert_allclose(metrics["policy_loss"], ref_losses, **VALUE_TOL)
    np.testing.assert_allclose(loss, sum(ref_losses), **VALUE_TOL)
    assert_trees_close(grads, ref_grad, "policy grad", **GRAD_TOL)

    logits = L.policy_logits(np, L.to64(pp), np.asarray(obs, np.float64), s.dims)
    ref_entropy = [np.mean(-np.sum(L.softmax(np, z) * L.log_softmax(np, z), axis=1)) for z in logits]
    np.testing.assert_allclose(metrics["entropy"], ref_entropy, **VALUE_TOL)
    ref_stats = L.running_stats(L.to64(stats["input_norm"]), obs)
    np.testing.assert_allclose(new_stats["input_norm"]["mean"], ref_stats["mean"], **VALUE_TOL)
    np.testing.assert_allclose(new_stats["input_norm"]["var"], ref_stats["var"], **VALUE_TOL)

    # no gradient flows into the critic, although the loss depends on it
    critic_grads = s.policy_grad_wrt_critic(pp, stats, cp, obs, key)
    for path, g in L.tree_leaves(L.to64(critic_grads)):
        np.testing.assert_array_equal(g, 0.0, err_msg="/".join(path))
    (other, _), _ = s.policy_vg(pp, stats, s.critic_params(36), obs, key)
    assert abs(float(other) - float(loss)) > 1e-5
    assert global_norm(grads) > 1e-3
    # padded observation entries: no gradient into the kernel rows that read them
    for i, d in enumerate(s.dims):
        np.testing.assert_array_equal(grads["fc1"]["kernel"][i, d:], 0.0)


def test_sample_actions():
    logits = np.random.default_rng(0).normal(size=(32, 3, U)).astype(np.float32) * 2
    key = jax.random.PRNGKey(1)
    actions, log_pi, log_probs = jax.jit(sample_actions)(key, logits)
    chex.assert_shape([actions, log_pi], (32, 3))
    chex.assert_shape(log_probs, (32, 3, U))
    lp = np.asarray(logits, np.float64)
    lp = lp - np.log(np.sum(np.exp(lp), axis=-1, keepdims=True))
    np.testing.assert_allclose(log_probs, lp, **VALUE_TOL)
    np.testing.assert_allclose(log_pi, np.take_along_axis(lp, np.asarray(actions)[..., None], -1)[..., 0],
                               **VALUE_TOL)


def test_sampled_action_frequencies_are_the_softmax():
    # 40,000 draws of 8 distributions [4, 2, U]: every frequency within 5 binomial
    # standard deviations of softmax(logits) (a wrong temperature, axis or offset is
    # tens of deviations off).
    n = 40_000
    logits = (np.random.default_rng(4).normal(size=(4, 2, U)) * 1.5).astype(np.float32)
    keys = jax.random.split(jax.random.PRNGKey(2), n)
    actions = np.asarray(jax.jit(jax.vmap(lambda k: sample_actions(k, logits)[0]))(keys))  # [n, 4, 2]
    freq = np.stack([(actions == u).mean(axis=0) for u in range(U)], axis=-1)
    p = np.exp(logits.astype(np.float64))
    p /= p.sum(axis=-1, keepdims=True)
    sd = np.sqrt(p * (1 - p) / n)
    assert np.all(np.abs(freq - p) <= 5 * sd + 1e-12), np.max(np.abs(freq - p) / sd)


# ----------------------------------------------------------------------------
# Gradient processing and the optimisers


def _random_tree(shapes, rng, scale=1.0):
    return {g: ({k: (scale * rng.normal(size=x.shape)).astype(np.float32) for k, x in v.items()}
                if isinstance(v, dict) else (scale * rng.normal(size=v.shape)).astype(np.float32))
            for g, v in shapes.items()}


def test_scale_shared_divides_exactly_the_shared_groups():
    s = setup(*SIZES["ctc-h16x2"])
    # the reference's shared modules: key/selector/value extractors and the state-action encoders
    assert set(SHARED_CRITIC_PARAMS) == {"sa_encoder", "key", "selector", "value", "value_bias"}
    assert set(s.critic_shapes) == set(SHARED_CRITIC_PARAMS) | {"state_encoder", "head_fc1", "head_fc2"}
    g = _random_tree(s.critic_shapes, np.random.default_rng(0))
    out = scale_shared(g, s.n, SHARED_CRITIC_PARAMS)
    for path, x in L.tree_leaves(g):
        y = out
        for k in path:
            y = y[k]
        expected = x / np.float32(s.n) if path[0] in SHARED_CRITIC_PARAMS else x
        np.testing.assert_array_equal(np.asarray(y), expected, err_msg="/".join(path))


def test_torch_clip_by_global_norm():
    s = setup(*SIZES["coop-h16x2"])
    tx = torch_clip_by_global_norm(30.0)
    state = tx.init(None)
    for scale, clipped in ((1.0, True), (0.01, False)):
        g = _random_tree(s.critic_shapes, np.random.default_rng(1), scale)
        norm = np.sqrt(sum(np.sum(np.square(x.astype(np.float64))) for _, x in L.tree_leaves(g)))
        assert (norm > 30.0) == clipped
        out, _ = tx.update(g, state)
        ref, ref_norm = L.torch_clip(L.to64(g), 30.0)
        np.testing.assert_allclose(ref_norm, norm, rtol=1e-12)
        assert_trees_close(out, ref, "clipped", rtol=1e-6, atol=0)
        if clipped:
            np.testing.assert_allclose(global_norm(out), 30.0 * norm / (norm + 1e-6), rtol=1e-6)
        else:
            assert_trees_close(out, g, "unclipped", rtol=0, atol=0)


def test_per_agent_clip_and_norm():
    s = setup(*SIZES["coop-h16x2"])
    rng = np.random.default_rng(2)
    g = _random_tree(s.policy_shapes, rng, 1.0)
    for path, x in L.tree_leaves(g):  # agent 0 large, agent 1 small, agent 2 just above 0.5
        x[1] *= 1e-3
    n2 = np.sqrt(sum(np.sum(np.square(x[2].astype(np.float64))) for _, x in L.tree_leaves(g)))
    for _, x in L.tree_leaves(g):
        x[2] *= np.float32(0.51 / n2)
    ref, ref_norms = L.torch_clip_per_agent(L.to64(g), 0.5)
    assert ref_norms[0] > 0.5 and ref_norms[1] < 0.5 and 0.5 < ref_norms[2] < 0.52
    np.testing.assert_allclose(per_agent_norm(g), ref_norms, rtol=1e-5)
    out, _ = per_agent_clip(0.5).update(g, optax.EmptyState())
    assert_trees_close(out, ref, "per-agent clipped", rtol=1e-6, atol=0)
    np.testing.assert_allclose(per_agent_norm(out), [0.5, ref_norms[1], 0.5], rtol=1e-5)


def test_critic_and_policy_optimisers_are_torch_adam():
    # three steps of the chains make_train builds (the Trainer's, with settings
    # other than the defaults) against torch.optim.Adam written out by hand
    clip_per_agent, policy_clip, q_lr, pi_lr, wd_critic = 7.0, 0.3, 2e-3, 5e-4, 2e-3
    config = TrainConfig(method=MAACConfig(pol_hidden_dim=16, critic_hidden_dim=16, attend_heads=2,
                                           critic_clip_per_agent=clip_per_agent, policy_clip=policy_clip, q_lr=q_lr,
                                           pi_lr=pi_lr, critic_weight_decay=wd_critic),
                         env="coop_nav", n_rollouts=2, episode_length=25, buffer_size=100, batch_size=32)
    trainer = make_train(config, check_memory=False)
    s = setup(tuple(trainer.env.obs_dims), 16, 2)
    rng = np.random.default_rng(3)
    n = s.n
    assert n == trainer.env.n_agents == 3
    optimizers = trainer.learner.optimizers
    for tx, params, clip, wd, lr in ((optimizers["critic"], s.critic_params(4), "global", wd_critic, q_lr),
                                     (optimizers["policy"], s.policy_params(5), "agent", 0.0, pi_lr)):
        shapes = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), params)
        opt = tx.init(params)
        update = jax.jit(tx.update)
        ref_state = None
        for step, scale in enumerate((100.0, 0.01, 3.0)):  # clipped, not clipped, clipped
            g = _random_tree(shapes, rng, scale)
            upd, opt = update(g, opt, params)
            new = jax.tree.map(lambda p, u: np.asarray(p + u), params, upd)
            if clip == "global":
                g_ref, norm = L.torch_clip(L.to64(g), clip_per_agent * n)
                assert (norm > clip_per_agent * n) == (scale != 0.01)
            else:
                g_ref, norms = L.torch_clip_per_agent(L.to64(g), policy_clip)
                assert np.all(norms > policy_clip) == (scale != 0.01) and (scale != 0.01 or np.all(norms < policy_clip))
            new_ref, ref_state = L.torch_adam(L.to64(params), g_ref, ref_state, lr=lr, weight_decay=wd)
            delta = jax.tree.map(lambda a, b: np.asarray(a, np.float64) - np.asarray(b, np.float64), new, params)
            delta_ref = L.tree_map(lambda a, b: a - b, new_ref, L.to64(params))
            # float32 parameters: the update is exact to their rounding (~1e-7 at |p| ~ 1)
            assert_trees_close(delta, delta_ref, f"step {step + 1} update", rtol=1e-5, atol=1e-7)
            params = new


# ----------------------------------------------------------------------------
# One update iteration of make_train, end to end


def test_update_iteration_matches_hand_written_steps(monkeypatch):
    """Two iterations of ``update_iteration`` against the loss gradients processed by hand.

    The batch is fixed (``buffer.sample`` replaced) and ``jax.random.categorical``
    is a fixed Gumbel-argmax, so the expected values do not depend on how the
    iteration splits its keys.  The gradients are the implementation's own
    loss gradients (checked against the transcription above); what is
    checked here is the rest: scaling, clipping, weight decay, Adam, the
    policy update on the *updated* critic, the running statistics and the
    soft target updates.
    """
    n_batch, tau = 32, 0.1
    config = TrainConfig(method=MAACConfig(pol_hidden_dim=16, critic_hidden_dim=16, attend_heads=2, tau=tau),
                         env="coop_nav", n_rollouts=2, episode_length=25, buffer_size=100, batch_size=n_batch)
    m = config.method
    trainer = make_train(config, check_memory=False)
    n = trainer.env.n_agents
    s = setup(tuple(trainer.env.obs_dims), 16, 2)
    batch = s.batch(41, n_batch, reward_scale=100.0)  # large rewards: the critic gradient gets clipped
    noise = np.asarray(jax.random.gumbel(jax.random.PRNGKey(42), (n_batch, n, U)))

    def fake_categorical(key, logits, axis=-1, **kwargs):
        assert logits.shape == noise.shape and axis in (-1, 2)
        return jnp.argmax(logits + noise, axis=-1)

    monkeypatch.setattr(jax.random, "categorical", fake_categorical)
    monkeypatch.setattr(trainer.buffer, "sample", lambda *args, **kwargs: batch)

    shapes = jax.eval_shape(trainer.init, jax.random.PRNGKey(0))
    state = jax.tree.map(lambda x: np.zeros(x.shape, x.dtype), shapes)  # zero optimiser moments and counts
    state = state.replace(learner=state.learner.replace(
        critic_params=s.critic_params(43, 2.5), target_critic_params=s.critic_params(44, 2.5),
        policy_params=s.policy_params(45), target_policy_params=s.policy_params(46),
        policy_stats=s.stats(47), target_policy_stats=s.stats(48)))
    assert isinstance(state, TrainState)
    iteration = jax.jit(trainer.update_iteration)
    critic_loss, policy_loss = make_losses(
        trainer.learner.networks["policy"], trainer.learner.networks["critic"],
        LossConfig(gamma=m.gamma, reward_scale=m.reward_scale, policy_reg=m.policy_reg),
        *attention_regulariser(m.attend_reg))
    critic_grad = jax.jit(jax.grad(lambda *a: critic_loss(*a)[0]))
    policy_grad = jax.jit(jax.grad(lambda *a: policy_loss(*a)[0]))

    critic_adam = policy_adam = None
    clipped = []
    for it in range(2):
        new_state, metrics = iteration(state, 0, jax.random.PRNGKey(100 + it))
        old, new = state.learner, new_state.learner
        key = jax.random.PRNGKey(0)  # unused by the fake sampler
        # critic: loss gradient -> shared parts / N -> torch clip to 10 N -> + 1e-3 p -> Adam
        g = critic_grad(old.critic_params, old.target_critic_params,
                        {"params": old.target_policy_params, "batch_stats": old.target_policy_stats}, batch, key)
        g = L.to64(g)
        g = {k: (L.tree_map(lambda x: x / n, v) if k in ("sa_encoder", "key", "selector", "value", "value_bias")
                 else v) for k, v in g.items()}
        g, norm = L.torch_clip(g, 10.0 * n)
        clipped.append(norm > 10.0 * n)
        np.testing.assert_allclose(metrics["critic_grad_norm"], norm, rtol=1e-5)
        ref_critic, critic_adam = L.torch_adam(L.to64(old.critic_params), g, critic_adam, lr=m.q_lr,
                                               weight_decay=1e-3)
        assert_trees_close(new.critic_params, ref_critic, f"iteration {it + 1} critic", rtol=1e-6, atol=1e-7)
        # policies: on the updated critic; per-policy clip 0.5 -> Adam
        gp = L.to64(policy_grad(old.policy_params, old.policy_stats, new.critic_params, batch.obs, key))
        gp, norms = L.torch_clip_per_agent(gp, 0.5)
        assert np.any(norms > 0.5) and np.any(norms < 0.5)  # both sides of the per-policy clip
        np.testing.assert_allclose(metrics["policy_grad_norm"], norms, rtol=1e-5)
        ref_policy, policy_adam = L.torch_adam(L.to64(old.policy_params), gp, policy_adam, lr=m.pi_lr)
        assert_trees_close(new.policy_params, ref_policy, f"iteration {it + 1} policy", rtol=1e-6, atol=1e-7)
        ref_stats = L.running_stats(L.to64(old.policy_stats["input_norm"]), batch.obs)
        assert_trees_close(new.policy_stats["input_norm"], ref_stats, "running stats", **VALUE_TOL)
        # soft target updates towards the new networks
        for name, src in (("target_critic_params", "critic_params"), ("target_policy_params", "policy_params")):
            ref = L.tree_map(lambda t, p: (1 - tau) * t + tau * p, L.to64(getattr(old, name)),
                             L.to64(getattr(new, src)))
            assert_trees_close(getattr(new, name), ref, name, rtol=1e-6, atol=1e-7)
        assert int(new_state.n_updates) == it + 1
        state = new_state
    assert all(clipped)

    # rollouts act on the running statistics (eval-mode batch norm)
    greedy = jax.jit(trainer.act, static_argnames="explore")(state.learner, batch.obs, jax.random.PRNGKey(0),
                                                             explore=False)
    chex.assert_shape(greedy, (n_batch, n))
    logits = L.policy_logits(np, L.to64(state.learner.policy_params), np.asarray(batch.obs, np.float64), s.dims,
                             stats=L.to64(state.learner.policy_stats["input_norm"]))
    np.testing.assert_array_equal(greedy, np.argmax(np.stack(logits, axis=1), axis=-1))
