"""COMA (``maac_jax.methods.coma``) against a loop transcription and hand-worked cases.

The transcription (``loop_*`` below) is written from the COMA paper and from
pymarl's ``COMALearner`` / ``COMACritic`` / ``build_td_lambda_targets``,
independently of ``maac_jax``: the critic is applied per agent and per
sample to a 1-D input vector built by slicing each agent's true observation
(the padded columns and their kernel rows are never read); the TD(lambda)
returns use the forward view (a weighted sum of n-step returns), not the
implementation's backward recursion; the policy loss loops over agents and
samples; RMSprop and gradient clipping are written in numpy from PyTorch's
formulas.  The policies' forward pass is ``maac_loops.policy_logits`` (the
transcription of MAAC's policies, which COMA shares).  Values are float64
numpy, gradients ``jax.grad`` of the loops in float64, against the float32
implementation: tolerances ``rtol = 1e-5`` with ``atol`` 1e-5 (values) and
1e-6 (gradients, parameters after updates of size ~``lr``).

The one place that mirrors the implementation: the actions at the final
observation, which the update samples with its key, are drawn by calling
the learner's ``act`` (exploring, at the update's step) with the same key.
"""
from __future__ import annotations

import dataclasses
import functools
import types

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import maac_loops as L
from maac_jax import default_config
from maac_jax.buffer import Batch
from maac_jax.config import TrainConfig
from maac_jax.methods import coma, get_method
from maac_jax.train import make_train

U = 5
DIMS = (6, 6, 4)  # the third agent is padded
A, D = len(DIMS), max(DIMS)
T, R = 3, 2
VALUE_TOL = dict(rtol=1e-5, atol=1e-5)
GRAD_TOL = dict(rtol=1e-5, atol=1e-6)


def fake_env(dims=DIMS):
    return types.SimpleNamespace(n_agents=len(dims), obs_dims=dims, max_obs_dim=max(dims), n_actions=(U,) * len(dims))


def coma_config(**kw) -> TrainConfig:
    """A COMA run's config from flat fields (shared and COMA's own)."""
    base = dict(env="coop_nav", n_rollouts=R, episode_length=T, pol_hidden_dim=8, critic_hidden_dim=8,
                num_updates=1, pi_lr=0.0005, q_lr=0.0005)
    return get_method("coma").make_config(**{**base, **kw})


class FakeData:
    """``Data`` whose last steps are a given episode batch (``step_index`` its last step)."""

    def __init__(self, batch, k):
        self.batch, self.step_index = batch, k

    def last_steps(self, n):
        assert n == self.batch.obs.shape[0]
        return self.batch


def random_batch(rng, t=T, r=R, dims=DIMS):
    obs = rng.normal(size=(t, r, len(dims), max(dims))).astype(np.float32)
    next_obs = rng.normal(size=obs.shape).astype(np.float32)
    for i, d in enumerate(dims):
        obs[..., i, d:] = 0.0
        next_obs[..., i, d:] = 0.0
    return Batch(obs=jnp.asarray(obs), action=jnp.asarray(rng.integers(0, U, size=(t, r, len(dims)))),
                 reward=jnp.asarray(rng.normal(size=(t, r, len(dims))).astype(np.float32)),
                 next_obs=jnp.asarray(next_obs))


def random_critic(shapes, rng, dims=DIMS, scale=1.0):
    """Random critic weights of ``shapes``, the fc1 rows of padded observation entries zero."""
    width = max(dims)
    out = {}
    for name, p in shapes.items():
        k = rng.uniform(-1, 1, size=p["kernel"].shape) * scale / np.sqrt(p["kernel"].shape[0])
        if name == "fc1":
            for j, d in enumerate(dims):
                k[j * width + d:(j + 1) * width] = 0.0
        out[name] = dict(kernel=k.astype(np.float32),
                         bias=(rng.uniform(-0.3, 0.3, size=p["bias"].shape) * scale).astype(np.float32))
    return out


# ----------------------------------------------------------------------------
# The loop transcription


def loop_critic(xp, p, obs, actions, dims=DIMS, n_actions=U):
    """``Q [B][A]`` (lists of ``[U]``): agent ``i``'s values of its own actions, one sample at a time.

    Input of agent ``i``: observation ``j`` (true entries only) for every
    ``j``, one-hot action ``j`` for ``j != i`` (zeros for ``i``), one-hot ``i``.
    """
    n, width = len(dims), max(dims)
    rows = [r for j, d in enumerate(dims) for r in range(j * width, j * width + d)]
    rows += list(range(n * width, n * width + n * n_actions + n))
    w1 = p["fc1"]["kernel"][np.asarray(rows)]
    out = []
    for b in range(obs.shape[0]):
        per_agent = []
        for i in range(n):
            x = [obs[b, j, :d] for j, d in enumerate(dims)]
            for j in range(n):
                x.append(xp.zeros(n_actions) if j == i else (xp.arange(n_actions) == actions[b, j]) * 1.0)
            x.append((xp.arange(n) == i) * 1.0)
            x = xp.concatenate(x)
            h = xp.maximum(x @ w1 + p["fc1"]["bias"], 0.0)
            h = xp.maximum(h @ p["fc2"]["kernel"] + p["fc2"]["bias"], 0.0)
            per_agent.append(h @ p["fc3"]["kernel"] + p["fc3"]["bias"])
        out.append(per_agent)
    return out


def loop_critic_step_loss(xp, p, obs, actions, targets):
    q = loop_critic(xp, p, obs, actions)
    terms = [(xp.sum(q[b][i] * (xp.arange(U) == actions[b, i])) - targets[b, i]) ** 2
             for b in range(obs.shape[0]) for i in range(A)]
    return sum(terms) / len(terms)


def loop_td_lambda(rewards, target_q, gamma, lam):
    """Forward view: ``G_t = (1 - lam) sum_{n < N} lam^(n-1) G_t^(n) + lam^(N-1) G_t^(N)``, ``N = T - t``."""
    t_len = rewards.shape[0]
    out = np.zeros(rewards.shape)
    for t in range(t_len):
        horizon = t_len - t
        for n in range(1, horizon + 1):
            g_n = sum(gamma ** m * rewards[t + m] for m in range(n)) + gamma ** n * target_q[t + n]
            out[t] += ((1 - lam) * lam ** (n - 1) if n < horizon else lam ** (horizon - 1)) * g_n
    return out


def loop_policy_loss(params, obs, actions, q_all, epsilon, dims=DIMS):
    """``-mean_{b,i} A_i log pi_i(a_i)``, epsilon-floored ``pi``, ``q_all [B, A, U]``; float64 numpy."""
    logits = L.policy_logits(np, params, obs, dims)
    total = 0.0
    for i in range(len(dims)):
        for b in range(obs.shape[0]):
            z = np.exp(logits[i][b] - np.max(logits[i][b]))
            pi = (1 - epsilon) * z / np.sum(z) + epsilon / U
            a = int(actions[b, i])
            advantage = q_all[b, i, a] - np.sum(pi * q_all[b, i])
            total -= advantage * np.log(pi[a])
    return total / (len(dims) * obs.shape[0])


@functools.lru_cache(maxsize=None)
def _jitted_grads():
    with jax.enable_x64(True):
        critic = jax.jit(jax.grad(lambda p, o, a, y: loop_critic_step_loss(jnp, p, o, a, y)))
    return critic


def loop_critic_grad(p, obs, actions, targets):
    with jax.enable_x64(True):
        g = _jitted_grads()(L.to64(p), np.asarray(obs, np.float64), np.asarray(actions), np.asarray(targets, np.float64))
        return jax.tree.map(np.asarray, g)


def _loop_policy_objective(params, obs, actions, q_all, epsilon):
    logits = L.policy_logits(jnp, params, obs, DIMS)
    total = 0.0
    for i in range(A):
        for b in range(obs.shape[0]):
            pi = (1 - epsilon) * jax.nn.softmax(logits[i][b]) + epsilon / U
            taken = jnp.arange(U) == actions[b, i]
            advantage = jnp.sum(q_all[b, i] * taken) - jnp.sum(jax.lax.stop_gradient(pi) * q_all[b, i])
            total = total - advantage * jnp.log(jnp.sum(pi * taken))
    return total / (A * obs.shape[0])


_loop_policy_grad = jax.jit(jax.grad(_loop_policy_objective))


def loop_policy_grad(params, obs, actions, q_all, epsilon):
    """Gradient of the transcription's policy loss (the baseline's ``pi`` held constant, as pymarl detaches it)."""
    with jax.enable_x64(True):
        g = _loop_policy_grad(L.to64(params), np.asarray(obs, np.float64), np.asarray(actions),
                              np.asarray(q_all, np.float64), np.float64(epsilon))
        return jax.tree.map(np.asarray, g)


def torch_clip(grads, max_norm):
    norm = np.sqrt(sum(np.sum(np.square(g)) for g in jax.tree.leaves(grads)))
    coef = min(max_norm / (norm + 1e-6), 1.0)
    return jax.tree.map(lambda g: g * coef, grads), norm


def torch_rmsprop(params, grads, square_avg, lr):
    """``torch.optim.RMSprop`` (alpha 0.99, eps 1e-5) on numpy trees."""
    square_avg = jax.tree.map(lambda v, g: 0.99 * v + 0.01 * g * g, square_avg, grads)
    params = jax.tree.map(lambda p, g, v: p - lr * g / (np.sqrt(v) + 1e-5), params, grads, square_avg)
    return params, square_avg


def loop_policy_metrics(params, obs, actions, q_all, epsilon, dims=DIMS):
    """``(entropy [A], advantage_mean)``: the entropy of each agent's unfloored policy (mean over
    samples) and the mean over samples and agents of ``Q_i(a) - sum_u pi_i(u) Q_i(u)`` with the
    epsilon-floored ``pi``; float64 numpy, loops over agents and samples."""
    logits = L.policy_logits(np, params, obs, dims)
    entropy, advantages = np.zeros(len(dims)), []
    for i in range(len(dims)):
        for b in range(obs.shape[0]):
            z = np.exp(logits[i][b] - np.max(logits[i][b]))
            p = z / np.sum(z)
            entropy[i] -= np.sum(p * np.log(p)) / obs.shape[0]
            pi = (1 - epsilon) * p + epsilon / U
            advantages.append(q_all[b, i, int(actions[b, i])] - np.sum(pi * q_all[b, i]))
    return entropy, np.mean(advantages)


def loop_update(config, state, batch, final_actions, k, square_avg=None):
    """One COMA iteration as pymarl's ``COMALearner.train`` runs it, in numpy loops.

    ``square_avg``: the RMSprop square averages ``dict(critic=..., policy=...)`` the optimisers carry
    from earlier iterations (``None``: fresh optimisers, zeros); the new ones are returned under
    ``critic_square_avg`` / ``policy_square_avg``."""
    config = config.method  # COMA's own settings (the TrainConfig's method config)
    eps = max(config.epsilon_finish, config.epsilon_start - (config.epsilon_start - config.epsilon_finish)
              / config.epsilon_anneal_steps * (k // T) * T * R)
    obs, actions = np.asarray(batch.obs, np.float64), np.asarray(batch.action)
    rewards = np.asarray(batch.reward, np.float64)
    final_obs = np.asarray(batch.next_obs[-1], np.float64)
    target_p = L.to64(state.target_critic_params)
    target_q = np.zeros((T + 1, R, A))
    for t in range(T + 1):
        o, a = (obs[t], actions[t]) if t < T else (final_obs, final_actions)
        q = loop_critic(np, target_p, o, a)
        for r in range(R):
            for i in range(A):
                target_q[t, r, i] = q[r][i][a[r, i]]
    targets = loop_td_lambda(rewards, target_q, config.gamma, config.td_lambda)

    cp = L.to64(state.critic_params)
    sq = jax.tree.map(np.zeros_like, cp) if square_avg is None else L.to64(square_avg["critic"])
    q_all = np.zeros((T, R, A, U))
    log = dict(critic_loss=[], critic_grad_norm=[], td_error_abs=[])
    for t in reversed(range(T)):
        q = loop_critic(np, cp, obs[t], actions[t])
        q_all[t] = np.asarray(q)
        taken = np.array([[q[r][i][actions[t, r, i]] for i in range(A)] for r in range(R)])
        log["critic_loss"].append(np.mean((taken - targets[t]) ** 2))
        log["td_error_abs"].append(np.mean(np.abs(taken - targets[t])))
        grads, norm = torch_clip(loop_critic_grad(cp, obs[t], actions[t], targets[t]), config.grad_norm_clip)
        log["critic_grad_norm"].append(norm)
        cp, sq = torch_rmsprop(cp, grads, sq, config.q_lr)

    flat = lambda x: x.reshape((T * R,) + x.shape[2:])  # noqa: E731
    pp = L.to64(state.policy_params)
    policy_loss = loop_policy_loss(pp, flat(obs), flat(actions), flat(q_all), eps)
    pgrads, pnorm = torch_clip(loop_policy_grad(pp, flat(obs), flat(actions), flat(q_all), eps),
                               config.grad_norm_clip)
    entropy, advantage_mean = loop_policy_metrics(pp, flat(obs), flat(actions), flat(q_all), eps)
    psq = jax.tree.map(np.zeros_like, pp) if square_avg is None else L.to64(square_avg["policy"])
    pp, psq = torch_rmsprop(pp, pgrads, psq, config.pi_lr)
    stats = dict(input_norm=L.running_stats(L.to64(state.policy_stats["input_norm"]), flat(obs)))

    updates = int(state.critic_updates) + T
    last = int(state.last_target_update)
    refresh = (updates - last) / config.target_update_interval >= 1.0  # pymarl's test
    target = cp if refresh else target_p
    metrics = {name: np.mean(v) for name, v in log.items()}
    metrics.update(policy_loss=policy_loss, policy_grad_norm=pnorm, epsilon=eps, entropy=entropy,
                   advantage_mean=advantage_mean)
    return dict(critic_params=cp, policy_params=pp, policy_stats=stats, target_critic_params=target,
                critic_updates=updates, last_target_update=updates if refresh else last,
                targets=targets, q_all=q_all, critic_square_avg=sq, policy_square_avg=psq), metrics


# ----------------------------------------------------------------------------
# Fixtures


@functools.lru_cache(maxsize=None)
def learner(**kw):
    config = coma_config(**kw)
    lrn = coma.build_coma(config, fake_env())
    return config, lrn._replace(init=jax.jit(lrn.init))  # eager initialisation is slow on a loaded CPU


def initial_state(lrn, seed, critic_scale=1.0) -> coma.COMAState:
    state = lrn.init(*jax.random.split(jax.random.PRNGKey(seed)))
    shapes = jax.eval_shape(lambda: state.critic_params)
    rng = np.random.default_rng(seed)
    critic = jax.tree.map(jnp.asarray, random_critic(shapes, rng, scale=critic_scale))
    target = jax.tree.map(jnp.asarray, random_critic(shapes, rng, scale=critic_scale))
    stats = state.policy_stats
    stats = dict(input_norm=dict(
        mean=jnp.asarray(rng.normal(size=stats["input_norm"]["mean"].shape) * 0.1, jnp.float32),
        var=jnp.asarray(rng.uniform(0.5, 1.5, size=stats["input_norm"]["var"].shape), jnp.float32)))
    return state.replace(critic_params=critic, target_critic_params=target, policy_stats=stats)


def tree_close(a, b, **tol):
    jax.tree.map(lambda x, y: np.testing.assert_allclose(np.asarray(x), np.asarray(y), **tol), a, b)


# ----------------------------------------------------------------------------
# Shapes


@pytest.mark.parametrize("hidden", [8, 370])  # 370: the matched size of coop_nav
def test_shapes(hidden):
    config = coma_config(critic_hidden_dim=hidden)
    lrn = coma.build_coma(config, fake_env())
    obs = jnp.zeros((7, A, D))
    actions = jnp.zeros((7, A), jnp.int32)
    chex.assert_shape(coma.critic_inputs(obs, actions, U), (7, A, A * D + A * U + A))
    state = jax.eval_shape(lrn.init, jax.random.PRNGKey(0), jax.random.PRNGKey(1))
    assert isinstance(state, coma.COMAState)
    chex.assert_shape(state.critic_params["fc1"]["kernel"], (A * D + A * U + A, hidden))
    chex.assert_shape(state.critic_params["fc3"]["kernel"], (hidden, U))
    # no target policies
    assert not {f.name for f in dataclasses.fields(state)} & {"target_policy_params", "target_policy_stats"}
    critic, policy = lrn.networks["critic"], lrn.networks["policy"]
    q = jax.eval_shape(lambda p: critic.apply({"params": p}, obs, actions), state.critic_params)
    chex.assert_shape(q, (7, A, U))
    chex.assert_shape(coma.floored_probs(jnp.zeros((7, A, U)), 0.1), (7, A, U))
    chex.assert_shape(coma.counterfactual_baseline(jnp.zeros((7, A, U)), jnp.zeros((7, A, U))), (7, A))
    chex.assert_shape(coma.td_lambda_targets(jnp.zeros((T, R, A)), jnp.zeros((T + 1, R, A)), 0.9, 0.8), (T, R, A))
    chex.assert_shape(coma.epsilon_at(config, 3), ())
    for k in (0, 1):
        chex.assert_shape(jax.eval_shape(lambda st: lrn.act(
            st, jnp.zeros((R, A, D)), jax.random.PRNGKey(0), True, k), state), (R, A))
        chex.assert_shape(jax.eval_shape(lambda st: lrn.act(
            st, jnp.zeros((4, R, A, D)), jax.random.PRNGKey(0), not bool(k)), state), (4, R, A))
    closs = coma.make_critic_step_loss(critic)
    loss, (q_all, q) = jax.eval_shape(closs, state.critic_params, obs, actions, jnp.zeros((7, A)))
    chex.assert_shape([loss, q_all, q], [(), (7, A, U), (7, A)])
    ploss = coma.make_policy_loss(policy)
    loss, (stats, aux) = jax.eval_shape(ploss, state.policy_params, state.policy_stats, obs, actions,
                                        jnp.zeros((7, A, U)), 0.1)
    chex.assert_shape([loss, aux["advantage"], aux["entropy"], stats["input_norm"]["mean"]],
                      [(), (7, A), (A,), (A, D)])
    batch = Batch(obs=jnp.zeros((T, R, A, D)), action=jnp.zeros((T, R, A), jnp.int32),
                  reward=jnp.zeros((T, R, A)), next_obs=jnp.zeros((T, R, A, D)))
    new, metrics = jax.eval_shape(lambda s: lrn.update_iteration(s, FakeData(batch, T - 1), jax.random.PRNGKey(0)),
                                  state)
    assert set(metrics) == set(lrn.metric_names)
    for name, m in metrics.items():
        chex.assert_shape(m, (A,) if name == "entropy" else ())
    chex.assert_trees_all_equal_shapes_and_dtypes(new, state)


# ----------------------------------------------------------------------------
# Hand-worked cases


def test_counterfactual_baseline_hand_worked():
    # pi = (0.5, 0.25, 0.25), Q = (1, 2, 4): b = 0.5 + 0.5 + 1 = 2; taking action 2 the advantage is 4 - 2 = 2.
    pi = jnp.array([[0.5, 0.25, 0.25]])
    q_all = jnp.array([[1.0, 2.0, 4.0]])
    np.testing.assert_allclose(coma.counterfactual_baseline(pi, q_all), [2.0])
    # Through the policy loss: epsilon 0.2 over U = 5 on logits (log 4, 0, 0, 0, 0) -> softmax (0.5, 0.125 x 4),
    # floored pi = 0.8 pi + 0.04 = (0.44, 0.14, 0.14, 0.14, 0.14); Q = (1, 2, 3, 4, 5):
    # b = 0.44 + 0.14 (2 + 3 + 4 + 5) = 2.4; action 3: advantage 4 - 2.4 = 1.6, loss -1.6 log 0.14.
    logits = jnp.log(jnp.array([4.0, 1, 1, 1, 1]))
    pi = coma.floored_probs(logits, 0.2)
    np.testing.assert_allclose(pi, [0.44, 0.14, 0.14, 0.14, 0.14], rtol=1e-6)
    np.testing.assert_allclose(coma.counterfactual_baseline(pi, jnp.arange(1.0, 6.0)), 2.4, rtol=1e-6)


def test_td_lambda_hand_worked():
    # T = 3, gamma 0.9, lambda 0.8, r = (1, 2, 3), target Q at t = 0..3: (10, 20, 30, 40) (Q_3 bootstraps).
    # G_2 = 3 + 0.9 * 40 = 39;  G_1 = 2 + 0.9 (0.2 * 30 + 0.8 * 39) = 35.48;
    # G_0 = 1 + 0.9 (0.2 * 20 + 0.8 * 35.48) = 30.1456.
    # Forward view at t = 0: n-step returns 19, 27.1, 34.39; 0.2 * 19 + 0.16 * 27.1 + 0.64 * 34.39 = 30.1456.
    got = coma.td_lambda_targets(jnp.array([1.0, 2.0, 3.0]), jnp.array([10.0, 20.0, 30.0, 40.0]), 0.9, 0.8)
    np.testing.assert_allclose(got, [30.1456, 35.48, 39.0], rtol=1e-6)
    np.testing.assert_allclose(loop_td_lambda(np.array([1.0, 2, 3]), np.array([10.0, 20, 30, 40]), 0.9, 0.8),
                               [30.1456, 35.48, 39.0], rtol=1e-12)
    # Random [T, R, A] against the forward view.
    rng = np.random.default_rng(0)
    r, q = rng.normal(size=(6, 2, 3)), rng.normal(size=(7, 2, 3))
    np.testing.assert_allclose(coma.td_lambda_targets(jnp.asarray(r, jnp.float32), jnp.asarray(q, jnp.float32),
                                                      0.99, 0.8), loop_td_lambda(r, q, 0.99, 0.8), **VALUE_TOL)


def test_epsilon_schedule():
    # Batches of T = 3 steps over R = 2 rollouts: t_env = 6 per batch; 0.5 -> 0.01 over 60 transitions
    # (delta 0.49 / 60 per transition): constant within a batch, linear, then flat at the floor.
    config = coma_config(epsilon_anneal_steps=60)
    got = [float(coma.epsilon_at(config, k)) for k in (0, 1, 2, 3, 5, 6, 27, 30, 33, 300)]
    want = [0.5, 0.5, 0.5, 0.5 - 0.049, 0.5 - 0.049, 0.5 - 0.098, 0.5 - 0.441, 0.01, 0.01, 0.01]
    np.testing.assert_allclose(got, want, rtol=1e-6)


def test_exploration_floor_frequencies():
    # Very peaked policies: the other actions are drawn with probability eps (U - 1) / U, eps = 0.5 at k = 0.
    config, lrn = learner()
    state = lrn.init(*jax.random.split(jax.random.PRNGKey(1)))
    params = jax.tree.map(jnp.array, state.policy_params)
    params["fc3"]["bias"] = params["fc3"]["bias"].at[:, 2].set(100.0)
    state = state.replace(policy_params=params)
    obs = jnp.asarray(np.random.default_rng(0).normal(size=(2000, A, D)), jnp.float32)
    act = jax.jit(lrn.act, static_argnums=3)
    acts = np.asarray(act(state, obs, jax.random.PRNGKey(2), True, 0))  # exploring at step 0
    other = np.mean(acts != 2)
    assert abs(other - 0.5 * 4 / 5) < 0.03, other  # 3.4 standard deviations of 6000 draws
    greedy = np.asarray(act(state, obs, jax.random.PRNGKey(2), False))
    assert np.all(greedy == 2)
    unfloored = np.asarray(act(state, obs, jax.random.PRNGKey(2), True))  # a sample of the policies (no step)
    assert np.mean(unfloored != 2) < 1e-3


# ----------------------------------------------------------------------------
# Against the loop transcription


def test_critic_forward_against_loops():
    config, lrn = learner()
    critic = lrn.networks["critic"]
    rng = np.random.default_rng(3)
    shapes = jax.eval_shape(lrn.init, jax.random.PRNGKey(0), jax.random.PRNGKey(1)).critic_params
    p = random_critic(shapes, rng)
    batch = random_batch(rng)
    obs, actions = batch.obs[0], batch.action[0]
    got = critic.apply({"params": p}, obs, actions)
    want = np.asarray(loop_critic(np, L.to64(p), np.asarray(obs, np.float64), np.asarray(actions)))
    np.testing.assert_allclose(got, want, **VALUE_TOL)
    # Agent i's own action is not an input: changing it leaves Q_i unchanged, changing another's changes it.
    flipped = actions.at[:, 0].set((actions[:, 0] + 1) % U)
    q2 = critic.apply({"params": p}, obs, flipped)
    np.testing.assert_array_equal(q2[:, 0], got[:, 0])
    assert np.all(np.abs(np.asarray(q2[:, 1:] - got[:, 1:])) > 0)
    # A padded observation entry is not read at initialisation.
    init = lrn.init(*jax.random.split(jax.random.PRNGKey(0))).critic_params
    junk = obs.at[:, 2, DIMS[2]:].set(7.0)
    np.testing.assert_array_equal(critic.apply({"params": init}, junk, actions),
                                  critic.apply({"params": init}, obs, actions))


def test_critic_step_loss_and_grad_against_loops():
    config, lrn = learner()
    rng = np.random.default_rng(4)
    shapes = jax.eval_shape(lrn.init, jax.random.PRNGKey(0), jax.random.PRNGKey(1)).critic_params
    p = random_critic(shapes, rng)
    batch = random_batch(rng)
    targets = jnp.asarray(rng.normal(size=(R, A)), jnp.float32)
    obs, actions = batch.obs[1], batch.action[1]
    (loss, _), grads = jax.value_and_grad(coma.make_critic_step_loss(lrn.networks["critic"]), has_aux=True)(
        p, obs, actions, targets)
    want = loop_critic_step_loss(np, L.to64(p), np.asarray(obs, np.float64), np.asarray(actions),
                                 np.asarray(targets, np.float64))
    np.testing.assert_allclose(loss, want, **VALUE_TOL)
    tree_close(grads, loop_critic_grad(p, obs, actions, targets), **GRAD_TOL)


def test_policy_loss_and_grad_against_loops():
    config, lrn = learner()
    rng = np.random.default_rng(5)
    state = initial_state(lrn, 5)
    batch = random_batch(rng)  # [T * R] samples, as in the update test (one compilation of the loops)
    obs = batch.obs.reshape((-1, A, D))
    actions = batch.action.reshape((-1, A))
    q_all = jnp.asarray(rng.normal(size=(obs.shape[0], A, U)) * 3, jnp.float32)
    (loss, (stats, aux)), grads = jax.value_and_grad(coma.make_policy_loss(lrn.networks["policy"]), has_aux=True)(
        state.policy_params, state.policy_stats, obs, actions, q_all, 0.3)
    obs64, q64 = np.asarray(obs, np.float64), np.asarray(q_all, np.float64)
    want = loop_policy_loss(L.to64(state.policy_params), obs64, np.asarray(actions), q64, 0.3)
    np.testing.assert_allclose(loss, want, **VALUE_TOL)
    tree_close(grads, loop_policy_grad(state.policy_params, obs64, np.asarray(actions), q64, 0.3), **GRAD_TOL)
    want_stats = L.running_stats(L.to64(state.policy_stats["input_norm"]), obs64)
    tree_close(stats["input_norm"], want_stats, **VALUE_TOL)


@pytest.mark.parametrize("clip", [10.0, 0.05])  # 0.05: every gradient is clipped
def test_update_iteration_against_loops(clip):
    config, lrn = learner(grad_norm_clip=clip, target_update_interval=3, epsilon_anneal_steps=50)
    rng = np.random.default_rng(6)
    state = initial_state(lrn, 6)
    batch = random_batch(rng)
    k, key = 3 * T + T - 1, jax.random.PRNGKey(7)  # the fourth batch's last step: epsilon 0.5 - 0.49 * 18 / 50
    new, metrics = jax.jit(lambda s, b: lrn.update_iteration(s, FakeData(b, k), key))(state, batch)
    final_actions = np.asarray(lrn.act(state, batch.next_obs[-1], key, True, k))
    want, want_metrics = loop_update(config, state, batch, final_actions, k)
    tree_close(new.critic_params, want["critic_params"], **GRAD_TOL)
    tree_close(new.policy_params, want["policy_params"], **GRAD_TOL)
    tree_close(new.policy_stats, want["policy_stats"], **VALUE_TOL)
    tree_close(new.target_critic_params, want["target_critic_params"], **GRAD_TOL)
    assert int(new.critic_updates) == want["critic_updates"] == T
    assert int(new.last_target_update) == want["last_target_update"] == T  # refreshed: 3 >= 3
    for name, value in want_metrics.items():
        np.testing.assert_allclose(metrics[name], value, **VALUE_TOL, err_msg=name)
    np.testing.assert_allclose(metrics["epsilon"], 0.5 - 0.49 * 18 / 50, rtol=1e-6)


def rms_square_avg(opt):
    """The RMSprop square averages inside an optimiser state."""
    is_rms = lambda x: isinstance(x, optax.ScaleByRmsState)  # noqa: E731
    (rms,) = [x for x in jax.tree.leaves(opt, is_leaf=is_rms) if is_rms(x)]
    return rms.nu


def test_two_iterations_carry_the_optimiser_states_against_loops():
    """Two consecutive iterations (batches 0 and 1: two epsilons; interval 5: the target is refreshed in the
    second only) against the loop chained the same way, the second loop iteration starting from the first's
    RMSprop square averages (critic and policy): parameters, statistics, target, both optimisers' square
    averages and every metric, the entropy and the advantage included."""
    config, lrn = learner(target_update_interval=5, epsilon_anneal_steps=50)
    rng = np.random.default_rng(16)
    state = initial_state(lrn, 16)
    # policies far from uniform, so that pi-weighting the baseline and the epsilon floor both show
    pp = jax.tree.map(np.array, state.policy_params)
    pp["fc3"]["kernel"] *= 6.0
    pp["fc3"]["bias"] = rng.uniform(-1.5, 1.5, pp["fc3"]["bias"].shape).astype(np.float32)
    state = state.replace(policy_params=jax.tree.map(jnp.asarray, pp))
    step = jax.jit(lambda s, b, k, key: lrn.update_iteration(s, FakeData(b, k), key))
    loop_state, square = state, None
    for it, (k, key) in enumerate([(T - 1, jax.random.PRNGKey(17)), (2 * T - 1, jax.random.PRNGKey(18))]):
        batch = random_batch(rng)
        final_actions = np.asarray(lrn.act(state, batch.next_obs[-1], key, True, k))
        state, metrics = step(state, batch, k, key)
        want, want_metrics = loop_update(config, loop_state, batch, final_actions, k, square)
        square = dict(critic=want["critic_square_avg"], policy=want["policy_square_avg"])
        counters = dict(critic_updates=want["critic_updates"], last_target_update=want["last_target_update"])
        loop_state = loop_state.replace(critic_params=want["critic_params"], policy_params=want["policy_params"],
                                        policy_stats=want["policy_stats"],
                                        target_critic_params=want["target_critic_params"], **counters)
        for name, tol in (("critic_params", GRAD_TOL), ("policy_params", GRAD_TOL), ("policy_stats", VALUE_TOL),
                          ("target_critic_params", GRAD_TOL)):
            tree_close(getattr(state, name), want[name], err_msg=f"iteration {it}: {name}", **tol)
        for name in ("critic", "policy"):
            tree_close(rms_square_avg(getattr(state, f"{name}_opt")), square[name], rtol=1e-4, atol=1e-12,
                       err_msg=f"iteration {it}: {name}_opt square averages")
        assert dict(critic_updates=int(state.critic_updates), last_target_update=int(state.last_target_update)) \
            == counters == dict(critic_updates=T * (it + 1), last_target_update=0 if it == 0 else 2 * T)
        assert set(want_metrics) == set(lrn.metric_names) == set(metrics)
        for name, value in want_metrics.items():
            np.testing.assert_allclose(metrics[name], value, **VALUE_TOL, err_msg=f"iteration {it}: {name}")
        chex.assert_shape(metrics["entropy"], (A,))
    np.testing.assert_allclose(metrics["epsilon"], 0.5 - 0.49 * T * R / 50, rtol=1e-6)


def test_target_refresh_interval():
    # T = 3 critic steps per iteration, interval 7: refreshed when 7 steps have passed since the last
    # refresh, checked once per iteration (pymarl): after iterations 3 (9 steps), 6 (18), 9 (27).
    config, lrn = learner(target_update_interval=7)
    state = initial_state(lrn, 8)
    rng = np.random.default_rng(8)
    step = jax.jit(lambda s, b: lrn.update_iteration(s, FakeData(b, T - 1), jax.random.PRNGKey(0))[0])
    refreshed = []
    for _ in range(9):
        before = state.target_critic_params
        state = step(state, random_batch(rng))
        same_as_critic = all(jax.tree.leaves(jax.tree.map(lambda a, b: bool(jnp.all(a == b)),
                                                          state.target_critic_params, state.critic_params)))
        unchanged = all(jax.tree.leaves(jax.tree.map(lambda a, b: bool(jnp.all(a == b)),
                                                     state.target_critic_params, before)))
        assert same_as_critic != unchanged
        refreshed.append(same_as_critic)
    assert refreshed == [False, False, True, False, False, True, False, False, True]
    assert int(state.critic_updates) == 27 and int(state.last_target_update) == 27


# ----------------------------------------------------------------------------
# In the trainer


def test_trainer_update_reads_the_batch_just_collected():
    # The trainer's buffer for COMA holds one episode batch; the Data it hands the update at the batch's
    # last step is that batch: older contents (here NaN) are never read.
    config = default_config("rover_tower", method="coma", env_kwargs={"n_pairs": 2, "n_landmarks": 3},
                            n_rollouts=R, episode_length=T, pol_hidden_dim=8, critic_hidden_dim=8)
    trainer = make_train(config)
    assert trainer.buffer.steps == T  # not the 1e6-transition default
    assert trainer.learner.on_policy and config.num_updates == 1 and config.buffer_size == 1_000_000
    env = trainer.env
    state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    state = state.replace(buffer=jax.tree.map(lambda x: jnp.full_like(x, jnp.nan) if x.dtype == jnp.float32 else x,
                                              state.buffer))
    rng = np.random.default_rng(9)
    batch = random_batch(rng, dims=tuple(env.obs_dims))
    add = jax.jit(trainer.buffer.add)
    buf = state.buffer
    for t in range(T):  # the second episode batch: steps T .. 2T - 1
        buf = add(buf, T + t, batch.obs[t], batch.action[t], batch.reward[t], batch.next_obs[t], 0)
    state = state.replace(buffer=buf)
    key = jax.random.PRNGKey(3)
    got, got_metrics = jax.jit(trainer.update_iteration)(state, 2 * T - 1, key)
    want, want_metrics = jax.jit(lambda s, b: trainer.learner.update_iteration(s, FakeData(b, 2 * T - 1), key))(
        state.learner, batch)
    for name in ("critic_params", "policy_params", "policy_stats", "target_critic_params", "critic_updates",
                 "last_target_update"):
        tree_close(getattr(got.learner, name), getattr(want, name), rtol=1e-6, atol=1e-7)
    for name in trainer.metric_names:
        assert np.all(np.isfinite(np.asarray(got_metrics[name]))), name
        np.testing.assert_allclose(got_metrics[name], want_metrics[name], rtol=1e-6, atol=1e-7)
