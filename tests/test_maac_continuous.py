"""MAAC with continuous actions: the one-Q attention critic, its K-sample baseline, and the losses.

- The critic's ``sample_q`` (``K`` own actions at the cost of ``K`` own
  encodings and heads) equals ``K`` whole critic calls with agent ``i``'s
  action replaced, for every agent and sample.
- Critic and policy losses and their gradients, in float64, against the loop
  transcription ``maac_loops.continuous_*`` (per agent, per head, the
  baseline as ``K`` separate critic evaluations), agents with different
  action sizes (2, 2, 3) so the padding is exercised; the draws are the same
  standard normals (reproduced from the keys as the losses split them).
- The policy loss's K-sample baseline is unbiased: on a critic quadratic in
  the own action, the loss with it against the loss with the exact baseline
  (the expectation under the squashed Gaussian, Gauss-Hermite quadrature,
  exact to ~1e-12) differs by zero on average within 5 standard errors, for
  K = 1 and K = 8, and the difference's spread falls as 1/sqrt(K).
"""
from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import maac_loops as L
from maac_jax.buffer import Batch
from maac_jax.continuous import TanhGaussian, gaussian_policies
from maac_jax.methods.maac import AttentionCritic, attention_regulariser
from maac_jax.methods.sac import LossConfig, make_continuous_losses

DIMS, ADIMS = (6, 6, 4), (2, 2, 3)
A, W, U, B, K, HEADS, HIDDEN = 3, 6, 3, 8, 4, 2, 8
CFG = LossConfig(gamma=0.95, reward_scale=10.0, policy_reg=1e-3)


# Both rules for the actions' entry into the critics (``critic_action_norm``): as they are (False, the default
# for continuous actions) and batch-normalised with the observations (True, the discrete rule).
NORMS = pytest.mark.parametrize("normalise", [False, True], ids=["actions-raw", "actions-batch-norm"])


def nets(normalise=False):
    critic = AttentionCritic(obs_dims=DIMS, n_actions=U, hidden_dim=HIDDEN, attend_heads=HEADS, continuous=True,
                             action_dims=ADIMS, normalise_actions=normalise)
    policy = gaussian_policies(obs_dims=DIMS, action_dims=ADIMS, hidden_dim=HIDDEN)
    return critic, policy


def data(rng):
    mask = (np.arange(W)[None] < np.array(DIMS)[:, None])[None]
    amask = (np.arange(U)[None] < np.array(ADIMS)[:, None])[None]
    return Batch(obs=jnp.asarray(rng.normal(size=(B, A, W)) * mask),
                 action=jnp.asarray(rng.uniform(-1, 1, (B, A, U)) * amask),
                 reward=jnp.asarray(rng.normal(size=(B, A))),
                 next_obs=jnp.asarray(rng.normal(size=(B, A, W)) * mask))


def params(seed, normalise=False):
    critic, policy = nets(normalise)
    rng = np.random.default_rng(seed)
    batch = data(rng)
    k = jax.random.split(jax.random.PRNGKey(seed), 4)
    cp = critic.init(k[0], batch.obs, batch.action)["params"]
    tcp = critic.init(k[1], batch.obs, batch.action)["params"]
    pv = policy.init(k[2], batch.obs, train=False)
    tpv = policy.init(k[3], batch.obs, train=False)
    # policies away from their init (wider outputs, so tanh and the scale floor both matter)
    pv = {**pv, "params": jax.tree.map(lambda x: 3.0 * x, pv["params"])}
    tpv = {**tpv, "params": jax.tree.map(lambda x: 3.0 * x, tpv["params"])}
    as64 = lambda tree: jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), tree)  # noqa: E731 (init is float32)
    return critic, policy, batch, as64(cp), as64(tcp), as64(pv), as64(tpv)


@NORMS
def test_sample_q_equals_whole_critic_calls_with_the_own_action_replaced(normalise):
    with jax.enable_x64(True):
        critic, _, batch, cp, _, _, _ = params(0, normalise)
        own = jnp.asarray(np.random.default_rng(1).uniform(-1, 1, (K, B, A, U)))
        q, sample_q, aux = critic.apply({"params": cp}, batch.obs, batch.action, own_samples=own)
        chex.assert_shape(q, (B, A))
        chex.assert_shape(sample_q, (K, B, A))
        q_alone, none, _ = critic.apply({"params": cp}, batch.obs, batch.action)
        assert none is None
        np.testing.assert_allclose(q_alone, q, rtol=1e-12)
        apply = jax.jit(lambda a: critic.apply({"params": cp}, batch.obs, a)[0])  # one compile, 12 calls
        for k in range(K):
            for i in range(A):
                whole = apply(batch.action.at[:, i].set(own[k, :, i]))
                np.testing.assert_allclose(sample_q[k, :, i], whole[:, i], rtol=1e-10, atol=1e-12)
        # and the transcription's critic agrees with the module
        want = L.continuous_critic_forward(np, L.to64(cp), np.asarray(batch.obs), np.asarray(batch.action), DIMS,
                                           ADIMS, HEADS, normalise_actions=normalise)
        np.testing.assert_allclose(q, np.stack(want, axis=1), rtol=1e-10, atol=1e-12)
        # padded action entries are never read
        junk = batch.action + 7.0 * (np.arange(U)[None, None] >= np.array(ADIMS)[None, :, None])
        np.testing.assert_allclose(critic.apply({"params": cp}, batch.obs, junk)[0], q, rtol=1e-12)


@NORMS
def test_critic_loss_and_gradient_match_the_loop_in_float64(normalise):
    with jax.enable_x64(True):
        critic, policy, batch, cp, tcp, pv, tpv = params(2, normalise)
        regulariser, metrics = attention_regulariser(1e-3)
        dist = TanhGaussian(ADIMS)
        critic_loss, _ = make_continuous_losses(policy, dist, critic, CFG, K, regulariser, metrics)
        key = jax.random.PRNGKey(5)
        (loss, met), grad = jax.value_and_grad(critic_loss, has_aux=True)(cp, tcp, tpv, batch, key)
        eps = np.asarray(jax.random.normal(key, (B, A, U)))  # the target actions' draws
        ys = L.continuous_critic_targets(np, L.to64(tcp), L.to64(tpv["params"]), np.asarray(batch.reward),
                                         np.asarray(batch.next_obs), eps, DIMS, ADIMS, HEADS, CFG.gamma,
                                         CFG.reward_scale, normalise_actions=normalise)
        ys = [np.asarray(y) for y in ys]

        def loop_loss(xp, p):
            qs = L.continuous_critic_forward(xp, p, np.asarray(batch.obs), np.asarray(batch.action), DIMS, ADIMS,
                                             HEADS, normalise_actions=normalise)
            mse = sum(xp.mean((qs[i] - ys[i]) ** 2) for i in range(A))
            return mse + jnp.sum(regulariser(critic.apply({"params": p}, batch.obs, batch.action)[2])) \
                if xp is jnp else mse

        mse_want = loop_loss(np, L.to64(cp))
        np.testing.assert_allclose(float(jnp.sum(met["critic_mse"])), mse_want, rtol=1e-10)
        want_grad = jax.jit(jax.grad(lambda p: loop_loss(jnp, p)))(jax.tree.map(jnp.asarray, L.to64(cp)))
        for (path, g), w in zip(jax.tree_util.tree_leaves_with_path(grad), jax.tree.leaves(want_grad)):
            np.testing.assert_allclose(g, w, rtol=1e-8, atol=1e-12, err_msg=jax.tree_util.keystr(path))
        assert float(loss) > float(jnp.sum(met["critic_mse"]))  # the attention penalty is in the loss


@NORMS
def test_policy_loss_and_gradient_match_the_loop_in_float64(normalise):
    with jax.enable_x64(True):
        critic, policy, batch, cp, _, pv, _ = params(3, normalise)
        dist = TanhGaussian(ADIMS)
        _, policy_loss = make_continuous_losses(policy, dist, critic, CFG, K)
        key = jax.random.PRNGKey(7)
        (total, (stats, met)), grad = jax.value_and_grad(policy_loss, has_aux=True)(
            pv["params"], pv["batch_stats"], cp, batch.obs, key)
        k_act, k_base = jax.random.split(key)
        eps = np.asarray(jax.random.normal(k_act, (B, A, U)))
        eps_k = np.asarray(jax.random.normal(k_base, (K, B, A, U)))
        args = (np.asarray(batch.obs), eps, eps_k, DIMS, ADIMS, HEADS, CFG.reward_scale, CFG.policy_reg)
        p64 = L.to64(pv["params"])
        want = L.continuous_policy_losses(np, p64, p64, L.to64(cp), *args, normalise_actions=normalise)
        np.testing.assert_allclose(met["policy_loss"], np.asarray(want), rtol=1e-9, atol=1e-12)
        want_grad = jax.jit(jax.grad(lambda p: sum(L.continuous_policy_losses(
            jnp, p, p64, L.to64(cp), *args, stop_gradient=jax.lax.stop_gradient, normalise_actions=normalise))))(
            jax.tree.map(jnp.asarray, p64))
        for (path, g), w in zip(jax.tree_util.tree_leaves_with_path(grad), jax.tree.leaves(want_grad)):
            np.testing.assert_allclose(g, w, rtol=1e-7, atol=1e-12, err_msg=jax.tree_util.keystr(path))
        assert float(jnp.max(jnp.abs(grad["fc1"]["kernel"]))) > 1e-6  # the advantage reaches the policy
        chex.assert_shape(met["entropy"], (A,))


# ------------------------------------------------------------------ unbiasedness
def squashed_moments(loc, std, n=80):
    """``E[tanh(u)]`` and ``E[tanh(u)^2]`` for ``u ~ N(loc, std^2)`` by Gauss-Hermite quadrature."""
    x, w = np.polynomial.hermite_e.hermegauss(n)
    t = np.tanh(loc + std * x)
    w = w / w.sum()
    return float(np.sum(w * t)), float(np.sum(w * t * t))


class _FixedPolicies:
    """Every row's policy outputs are ``raw [A, 2U]`` (loc and raw scale per agent), whatever the observation."""

    def __init__(self, raw):
        self.raw = raw

    def apply(self, variables, obs, train, mutable):
        return jnp.broadcast_to(self.raw, obs.shape[:1] + self.raw.shape), {"batch_stats": {}}


class _QuadraticCritic:
    """``Q_i(a) = c0 + c1 a_i1 + c2 a_i2 + c3 a_i1^2 + c4 a_i2^2`` of agent ``i``'s own action; ``sample_q`` of the
    own samples, or the constant ``baseline [A]`` broadcast over them where given."""

    def __init__(self, c, baseline=None):
        self.c, self.baseline = c, baseline

    def q(self, a):
        c = self.c
        return c[0] + c[1] * a[..., 0] + c[2] * a[..., 1] + c[3] * a[..., 0] ** 2 + c[4] * a[..., 1] ** 2

    def apply(self, variables, obs, actions, own_samples=None):
        sample_q = self.q(own_samples) if self.baseline is None else \
            jnp.broadcast_to(jnp.asarray(self.baseline), own_samples.shape[:-1])
        return self.q(actions), sample_q, {}


@pytest.mark.parametrize("k", [1, 8])
def test_the_k_sample_baseline_of_the_policy_loss_is_unbiased_on_a_quadratic_critic(k):
    """``make_continuous_losses``'s policy loss itself, on a critic quadratic in the own action (``Q_i(a) = c0 +
    c1 a1 + c2 a2 + c3 a1^2 + c4 a2^2``) and fixed policy outputs, with no entropy term (temperature ~0) and no
    regulariser: its per-agent value is ``mean_b log pi_i(a_b) (b_b - Q_i(a_b))``.  Against the same loss with
    the exact baseline (the closed form ``c0 + sum_d c_d E[a_d] + c_{d+2} E[a_d^2]`` under the squashed Gaussian,
    by quadrature) on the same key, so the same drawn actions: the difference is ``mean_b log pi_b (b_b -
    exact)``, whose mean over keys is ``E[log pi] x`` the baseline's bias (the baseline's draws are independent
    of the action's).  That bias is zero within 5 standard errors; the loss reads the baseline at all (a baseline
    shifted by 1 moves the loss by exactly ``mean log pi = -entropy``); and the spread of the difference falls
    as ``1 / sqrt(K)``."""
    dist = TanhGaussian((2, 2))
    # agents' (loc, raw scale): entropies far from zero, so that E[log pi] weighs a bias of the baseline
    raw = jnp.asarray([[0.4, -1.1, -1.5, -2.0], [1.5, 0.2, -1.0, 0.5]])
    c = np.asarray([0.7, 2.0, -1.5, 3.0, 1.2])
    loc, std = (np.asarray(x) for x in dist.loc_std(raw))
    exact = []
    for i in range(2):
        m1, s1 = squashed_moments(loc[i, 0], std[i, 0])
        m2, s2 = squashed_moments(loc[i, 1], std[i, 1])
        exact.append(c[0] + c[1] * m1 + c[2] * m2 + c[3] * s1 + c[4] * s2)
    exact = np.asarray(exact)
    cfg = LossConfig(gamma=0.95, reward_scale=1e30, policy_reg=0.0)
    obs = jnp.zeros((64, 2, 3))
    n_keys = 1000

    def losses(kk, baseline, seed):
        _, policy_loss = make_continuous_losses(_FixedPolicies(raw), dist, _QuadraticCritic(c, baseline), cfg, kk)

        def one(key):
            _, (_, metrics) = policy_loss({}, {}, {}, obs, key)
            return metrics["policy_loss"], metrics["entropy"]  # [A] each

        return jax.jit(jax.vmap(one))(jax.random.split(jax.random.PRNGKey(seed), n_keys))

    sampled, entropy = (np.asarray(x, np.float64) for x in losses(k, None, k))
    at_exact, entropy_again = (np.asarray(x, np.float64) for x in losses(k, exact, k))
    shifted, _ = (np.asarray(x, np.float64) for x in losses(k, exact + 1.0, k))
    np.testing.assert_array_equal(entropy, entropy_again)  # the same draws of the actions
    np.testing.assert_allclose(shifted - at_exact, -entropy, rtol=1e-4, atol=1e-5)  # the loss reads the baseline
    diff = sampled - at_exact  # [keys, A]: mean_b log pi_b (b_b - exact)
    mean_log_pi = -entropy.mean(axis=0)
    assert np.all(np.abs(mean_log_pi) > 0.5), mean_log_pi  # so a bias would show in the difference
    for i in range(2):
        se = diff[:, i].std() / np.sqrt(n_keys)
        bias = diff[:, i].mean() / mean_log_pi[i]
        assert abs(diff[:, i].mean()) < 5 * se, (i, bias, se)
    if k == 8:  # the spread falls as 1 / sqrt(K) (independent draws of the baseline's actions)
        one_sample, _ = (np.asarray(x, np.float64) for x in losses(1, None, 99))
        at_exact_1, _ = (np.asarray(x, np.float64) for x in losses(1, exact, 99))
        ratio = diff.std(axis=0) / (one_sample - at_exact_1).std(axis=0)
        np.testing.assert_allclose(ratio, 1 / np.sqrt(8), rtol=0.1)


@NORMS
def test_maddpg_sac_continuous_critic_reads_all_actions_and_its_samples_are_whole_calls(normalise):
    """MADDPG+SAC's concatenating critics with action vectors: ``Q_i = fc3 LReLU(fc2 LReLU(fc1 [BN(o), a]))``
    (``BN(a)`` with ``normalise``) over every agent's true entries (a loop over agents here), and ``sample_q``
    equal to whole calls with agent ``i``'s action replaced."""
    from maac_jax.methods.critics import ConcatenatingCritics

    with jax.enable_x64(True):
        critic = ConcatenatingCritics(obs_dims=DIMS, n_actions=U, hidden_dim=HIDDEN, continuous=True,
                                      action_dims=ADIMS, normalise_actions=normalise)
        batch = data(np.random.default_rng(4))
        cp = critic.init(jax.random.PRNGKey(4), batch.obs, batch.action)["params"]
        cp = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), cp)
        own = jnp.asarray(np.random.default_rng(5).uniform(-1, 1, (K, B, A, U)))
        q, sample_q, _ = critic.apply({"params": cp}, batch.obs, batch.action, own_samples=own)
        obs, act, p = np.asarray(batch.obs), np.asarray(batch.action), L.to64(cp)
        o = L.bn_batch(np, np.concatenate([obs[:, j, :d] for j, d in enumerate(DIMS)], axis=1))
        a = np.concatenate([act[:, j, :d] for j, d in enumerate(ADIMS)], axis=1)
        a = L.bn_batch(np, a) if normalise else a
        for i in range(A):
            h = L.lrelu(np, o @ p["fc1"]["obs_kernel"][i] + a @ p["fc1"]["action_kernel"][i] + p["fc1"]["bias"][i])
            h = L.lrelu(np, h @ p["fc2"]["kernel"][i] + p["fc2"]["bias"][i])
            np.testing.assert_allclose(q[:, i], (h @ p["fc3"]["kernel"][i] + p["fc3"]["bias"][i])[:, 0], rtol=1e-10)
            for k in range(K):
                whole, _, _ = critic.apply({"params": cp}, batch.obs, batch.action.at[:, i].set(own[k, :, i]))
                np.testing.assert_allclose(sample_q[k, :, i], whole[:, i], rtol=1e-10, atol=1e-12)
        assert p["fc1"]["action_kernel"].shape == (A, sum(ADIMS), HIDDEN)  # own action included


def test_a_temperature_of_one_over_the_reward_scale_is_the_fixed_one():
    """Both losses read ``alpha`` where the fixed form reads ``1 / reward_scale``: passing
    ``temperature = 1 / reward_scale`` (per agent) gives the same losses and gradients, another value
    does not."""
    with jax.enable_x64(True):
        critic, policy, batch, cp, tcp, pv, tpv = params(6)
        dist = TanhGaussian(ADIMS)
        critic_loss, policy_loss = make_continuous_losses(policy, dist, critic, CFG, K)
        key = jax.random.PRNGKey(3)
        fixed = jnp.full((A,), 1.0 / CFG.reward_scale)
        for loss, args in ((critic_loss, (cp, tcp, tpv, batch, key)),
                           (policy_loss, (pv["params"], pv["batch_stats"], cp, batch.obs, key, None))):
            a = jax.value_and_grad(lambda p: loss(p, *args[1:])[0])(args[0])
            b = jax.value_and_grad(lambda p: loss(p, *args[1:], temperature=fixed)[0])(args[0])
            c = jax.value_and_grad(lambda p: loss(p, *args[1:], temperature=3 * fixed)[0])(args[0])
            chex.assert_trees_all_close(a, b, rtol=1e-10)
            assert not np.allclose(float(a[0]), float(c[0]))


@pytest.mark.parametrize("env_kwargs, settings, target", [
    ({"continuous": True}, {}, -0.5 * 2),  # the default for continuous actions: brax's SAC conventions
    ({"continuous": True}, dict(auto_entropy="on", init_alpha=0.02, target_entropy_scale=1.0), -1.0 * 2),
    ({}, dict(auto_entropy="on", init_alpha=0.05, target_entropy_fraction=0.9), 0.9 * np.log(5)),  # discrete
])
def test_auto_entropy_moves_log_alpha_by_adams_first_step_towards_the_target(env_kwargs, settings, target):
    """The learned temperature starts at ``init_alpha`` (brax's SAC: 1) and the first update iteration moves
    ``log alpha_i`` by Adam's first step, ``-alpha_lr * sign(H_i - target_i)``; the target is ``-scale x
    action_dims[i]`` (continuous: brax's 0.5 by default, the SAC paper's 1) or ``fraction x log`` of the
    agent's actions (discrete, Cooperative Navigation's 5)."""
    from maac_jax.methods import get_method
    from maac_jax.train import make_train

    config = get_method("maac").make_config(
        env="coop_nav", env_kwargs=env_kwargs, n_rollouts=2, episode_length=5, pol_hidden_dim=8,
        critic_hidden_dim=8, attend_heads=2, batch_size=8, buffer_size=100, steps_per_update=10, num_updates=1,
        alpha_lr=0.01, **settings)
    trainer = make_train(config)
    state0 = trainer.init(jax.random.PRNGKey(0))
    init_alpha = settings.get("init_alpha", 1.0)
    np.testing.assert_allclose(np.exp(state0.learner.temperature["log_alpha"]), init_alpha, rtol=1e-6)
    _, m = jax.jit(trainer.run, static_argnums=2)(state0, 0, 1)  # 10 steps x 2 rollouts: one iteration, at t=10
    assert int(m["updates_in_batch"][0]) == 1 and "temperature" in trainer.metric_names
    direction = np.sign(np.asarray(m["entropy"][0]) - target)
    assert np.all(direction != 0)
    np.testing.assert_allclose(np.log(np.asarray(m["temperature"][0])), np.log(init_alpha) - 0.01 * direction,
                               rtol=1e-5)


def test_discrete_actions_keep_the_fixed_temperature_by_default():
    from maac_jax.methods import get_method
    from maac_jax.train import make_train

    trainer = make_train(get_method("maac").make_config(env="coop_nav", n_rollouts=2, episode_length=5))
    assert trainer.init(jax.random.PRNGKey(0)).learner.temperature is None
    assert "temperature" not in trainer.metric_names
