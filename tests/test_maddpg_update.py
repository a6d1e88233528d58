"""Whole MADDPG and DDPG update iterations (``learner.update_iteration``) in float64 against a loop.

The loop is maddpg-pytorch's ``for a_i in range(nagents): update(...)`` then
``update_all_targets()``, built from ``test_maddpg``'s loss transcriptions
(``loop_critic_loss``, ``loop_policy_loss``, ``ema``) and ``maac_loops``'s
``torch_clip`` / ``torch_adam`` (``clip_grad_norm_`` and ``torch.optim.Adam``:
bias-corrected, eps added after the square root), applied per agent's
critic and per policy, agent after agent: agent ``i``'s policy loss reads
the critic it has just updated and, with ``other_actions='current'``, the
policies of agents ``j < i`` as already updated in this iteration.

The starting state is far from an initialisation, so that every term shows:
target networks different from the current ones (weights and batch-norm
affine scale/bias), running statistics away from 0 / 1, Adam moments and
step counts different per agent.  Each agent's minibatch is a fixed batch
(``AgentBatches`` returns the batch registered for the key the update samples
with), and the Gumbel draws are reproduced from the update's key as the
code draws them.  Everything in float64 (``jax.enable_x64``), so the
tolerances are tight (``rtol 1e-8``).

Mutations these tests were run against (each made them fail): the critic
target reading another agent's reward; the target policies never soft
updated; the Gumbel action stop-gradiented in the batched policy branch.
"""
from __future__ import annotations

import types

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import maac_loops as L
from maac_jax.buffer import Batch
from maac_jax.methods import get_method
from maac_jax.methods.base import ActorCriticState
from maac_jax.methods.maddpg import gumbel_noise
from test_maddpg import B, DIMS, U, ema, loop_critic_loss, loop_policy_loss, mlp

A, W = len(DIMS), max(DIMS)
TOL = dict(rtol=1e-8, atol=1e-10)


# ----------------------------------------------------------------------------
# The one place that knows the config class and where the learner's fields live


def make_config(method, **kw):
    """The run's config (a ``TrainConfig``; the loop reads the method's own, ``config.method``)."""
    return get_method(method).make_config(pol_hidden_dim=8, critic_hidden_dim=8, batch_size=B, **kw)


def make_state(fields):
    return ActorCriticState(**fields)


def learner_of(state):
    return state


def with_learner(state, **fields):
    return state.replace(**fields)


# ----------------------------------------------------------------------------
# Data and state


class AgentBatches:
    """A ``Data`` whose ``sample(key)`` is the batch registered for ``key`` (NaN observations for an
    unknown key, so that a change in how the update draws its keys cannot pass unnoticed)."""

    def __init__(self, keys, batches):
        self.keys = jnp.stack(keys)
        self.batches = jax.tree.map(lambda *x: jnp.stack(x), *batches)

    def sample(self, key, batch_size):
        assert batch_size == B
        match = jnp.all(self.keys == key, axis=-1)
        pick = lambda x: x[jnp.argmax(match)]  # noqa: E731
        b = jax.tree.map(pick, self.batches)
        bad = ~jnp.any(match)
        return b._replace(obs=jnp.where(bad, jnp.nan, b.obs), next_obs=jnp.where(bad, jnp.nan, b.next_obs))


def agent_keys(key):
    """``(sample key, Gumbel key)`` of each agent, as the update splits its key."""
    return [tuple(jax.random.split(k)) for k in jax.random.split(key, A)]


def random_batch(rng):
    mask = (np.arange(W)[None] < np.array(DIMS)[:, None])[None]
    return Batch(obs=jnp.asarray(rng.normal(size=(B, A, W)) * mask), action=jnp.asarray(rng.integers(0, U, (B, A))),
                 reward=jnp.asarray(rng.normal(size=(B, A))), next_obs=jnp.asarray(rng.normal(size=(B, A, W)) * mask))


def real_mask(params):
    """1 on the entries a network really uses: every entry except the padded input columns of the
    batch norm and the matching ``fc1`` kernel rows (zero at init, and kept so here)."""
    real = np.any(np.asarray(params["fc1"]["kernel"]) != 0, axis=-1).astype(np.float64)  # [A, W_in]
    mask = jax.tree.map(lambda x: np.ones(x.shape), params)
    mask["fc1"]["kernel"] = np.broadcast_to(real[..., None], params["fc1"]["kernel"].shape).copy()
    mask["input_norm"] = {k: real.copy() for k in ("scale", "bias")}
    return mask


def shifted(params, rng, scale):
    """``params`` plus noise on the real entries (padded ones stay as initialised)."""
    mask = real_mask(params)
    return jax.tree.map(lambda p, m: np.asarray(p, np.float64) + scale * rng.normal(size=p.shape) * m, params, mask)


def is_adam(x):
    return isinstance(x, optax.ScaleByAdamState)


def adam_of(opt):
    (adam,) = [x for x in jax.tree.leaves(opt, is_leaf=is_adam) if is_adam(x)]
    return adam


def with_adam(opt, adam):
    return jax.tree.map(lambda x: adam if is_adam(x) else x, opt, is_leaf=is_adam)


def warm_adam(opt, params, rng, counts):
    """Adam moments away from zero on the real entries, a different step count per agent."""
    mask = real_mask(params)
    mu = jax.tree.map(lambda m: 0.05 * rng.normal(size=m.shape) * m, mask)
    nu = jax.tree.map(lambda m: rng.uniform(0.01, 0.1, size=m.shape) * m, mask)
    return with_adam(opt, optax.ScaleByAdamState(count=jnp.asarray(counts, jnp.int32),
                                                 mu=jax.tree.map(jnp.asarray, mu), nu=jax.tree.map(jnp.asarray, nu)))


def start_state(learner, seed):
    rng = np.random.default_rng(seed)
    init = jax.jit(learner.init)  # eager initialisation is slow
    f = init(*jax.random.split(jax.random.PRNGKey(seed)))
    other = init(*jax.random.split(jax.random.PRNGKey(seed + 100)))  # targets: other weights
    stats = lambda: {"input_norm": {"mean": rng.normal(size=(A, W)) * 0.1,  # noqa: E731
                                    "var": rng.uniform(0.5, 2, size=(A, W))}}
    pp, cp = shifted(f.policy_params, rng, 0.3), shifted(f.critic_params, rng, 0.3)
    fields = dict(
        policy_params=pp, policy_stats=stats(), critic_params=cp,
        target_policy_params=shifted(other.policy_params, rng, 0.3), target_policy_stats=stats(),
        target_critic_params=shifted(other.critic_params, rng, 0.3),
        policy_opt=warm_adam(f.policy_opt, pp, rng, [3, 1, 7]),
        critic_opt=warm_adam(f.critic_opt, cp, rng, [2, 5, 1]))
    return make_state(jax.tree.map(lambda x: jnp.asarray(x, jnp.int32 if x.dtype == np.int32 else jnp.float64),
                                   fields))


# ----------------------------------------------------------------------------
# The loop


def numpy_tree(tree):
    return jax.tree.map(lambda x: np.array(x, np.float64), tree)


def agent_slice(tree, i):
    return jax.tree.map(lambda x: np.array(x[i]), tree)


def set_slice(tree, part, i):
    def put(x, p):
        x = np.array(x)
        x[i] = p
        return x

    return jax.tree.map(put, tree, part)


def adam_step(params, grads, opt, i, lr):
    """``torch.optim.Adam`` of agent ``i`` (its own step count and moments) on its slice."""
    count, mu, nu = opt
    new_i, (step, m, v) = L.torch_adam(agent_slice(params, i), grads, (int(count[i]), agent_slice(mu, i),
                                                                       agent_slice(nu, i)), lr)
    count = count.copy()
    count[i] = step
    return set_slice(params, new_i, i), (count, set_slice(mu, m, i), set_slice(nu, v, i))


def loop_update(cfg, method, s, batches, gumbels, continuous=False):
    """maddpg-pytorch's iteration: agent after agent critic then policy, then the soft target updates
    (``continuous``: its continuous mode, ``test_maddpg``'s transcription with ``continuous=True``)."""
    centralised, rule = method == "maddpg", (cfg.other_actions if method == "maddpg" else "buffer")
    raw = continuous and cfg.critic_action_norm != "batch"  # the critics' actions as they are
    f = learner_of(s)
    pp, cp = numpy_tree(f.policy_params), numpy_tree(f.critic_params)
    tpp, tcp = numpy_tree(f.target_policy_params), numpy_tree(f.target_critic_params)
    popt, copt = [(np.array(a.count), numpy_tree(a.mu), numpy_tree(a.nu))
                  for a in (adam_of(f.policy_opt), adam_of(f.critic_opt))]
    stats = {k: numpy_tree(getattr(f, k)["input_norm"]) for k in ("policy_stats", "target_policy_stats")}
    spread = "action_rms" if continuous else "entropy"
    m = {k: [] for k in ("critic_loss", "critic_grad_norm", "policy_loss", "policy_grad_norm", spread)}
    for i in range(A):
        b, g = batches[i], np.asarray(gumbels[i], np.float64)
        # critic i: target from the (fixed) target networks, one clipped Adam step of its own optimiser
        m["critic_loss"].append(loop_critic_loss(np, cp, tcp, tpp, b, i, centralised, cfg.gamma, continuous, raw))
        grad = jax.grad(lambda p: loop_critic_loss(jnp, p, tcp, tpp, b, i, centralised, cfg.gamma, continuous, raw))(
            jax.tree.map(jnp.asarray, cp))
        grad, norm = L.torch_clip(agent_slice(grad, i), cfg.critic_clip)
        m["critic_grad_norm"].append(norm)
        cp, copt = adam_step(cp, grad, copt, i, cfg.q_lr)
        # policy i: through the critic just updated, the others' policies as they are now
        args = (b, g, i, centralised, rule, cfg.gumbel_temperature, cfg.policy_reg)
        m["policy_loss"].append(loop_policy_loss(np, pp, cp, *args, stop_gradient=lambda x: x, continuous=continuous,
                                                 raw_actions=raw))
        out = mlp(np, pp, i, np.asarray(b.obs)[:, i, :DIMS[i]], slice(DIMS[i]), tanh=continuous)
        if continuous:
            m[spread].append(np.sqrt(np.mean(out ** 2)))
        else:
            p = L.softmax(np, out)
            m[spread].append(-np.mean(np.sum(p * np.log(p), axis=1)))
        grad = jax.grad(lambda q: loop_policy_loss(jnp, q, cp, *args, stop_gradient=jax.lax.stop_gradient,
                                                   continuous=continuous, raw_actions=raw))(
            jax.tree.map(jnp.asarray, pp))
        grad, norm = L.torch_clip(agent_slice(grad, i), cfg.policy_clip)
        m["policy_grad_norm"].append(norm)
        pp, popt = adam_step(pp, grad, popt, i, cfg.pi_lr)
        # running statistics of every training-mode forward of agent i's step
        for j in range(A):
            if rule == "current" or j == i:  # current policies: all (current), own (buffer)
                stats["policy_stats"]["mean"][j], stats["policy_stats"]["var"][j] = ema(
                    (stats["policy_stats"]["mean"][j], stats["policy_stats"]["var"][j]), np.asarray(b.obs)[:, j])
            if centralised or j == i:  # target policies: all (maddpg), own (ddpg)
                t = stats["target_policy_stats"]
                t["mean"][j], t["var"][j] = ema((t["mean"][j], t["var"][j]), np.asarray(b.next_obs)[:, j])
    tau = cfg.tau
    soft = lambda t, c: jax.tree.map(lambda x, y: (1 - tau) * x + tau * y, t, c)  # noqa: E731
    want = dict(policy_params=pp, critic_params=cp, target_policy_params=soft(tpp, pp),
                target_critic_params=soft(tcp, cp), policy_stats={"input_norm": stats["policy_stats"]},
                target_policy_stats={"input_norm": stats["target_policy_stats"]}, policy_opt=popt, critic_opt=copt)
    metrics = {k: np.asarray(v) for k, v in m.items()}
    metrics["critic_loss"] = np.sum(metrics["critic_loss"])
    return want, metrics


def assert_tree_close(got, want, what):
    for (path, g), w in zip(jax.tree_util.tree_leaves_with_path(got), jax.tree.leaves(want)):
        np.testing.assert_allclose(np.asarray(g), w, **TOL, err_msg=f"{what}{jax.tree_util.keystr(path)}")


def assert_matches_the_loop(got, metrics, want, want_metrics, learner, cfg):
    """Every new parameter, target, statistic, Adam moment and count, and every metric, against the loop's;
    and not vacuously: in the critics and in the policies some gradients were clipped and some not."""
    for name in ("critic_params", "target_critic_params", "policy_params", "target_policy_params",
                 "policy_stats", "target_policy_stats"):
        assert_tree_close(getattr(got, name), want[name], name)
    for name in ("policy_opt", "critic_opt"):
        adam = adam_of(getattr(got, name))
        np.testing.assert_array_equal(adam.count, want[name][0], err_msg=name)
        assert_tree_close(adam.mu, want[name][1], f"{name}.mu")
        assert_tree_close(adam.nu, want[name][2], f"{name}.nu")
    assert set(metrics) == set(want_metrics) == set(learner.metric_names)
    for name, value in want_metrics.items():
        np.testing.assert_allclose(np.asarray(metrics[name]), value, **TOL, err_msg=name)
    for kind, clip in (("critic", cfg.critic_clip), ("policy", cfg.policy_clip)):
        norms = want_metrics[f"{kind}_grad_norm"]
        assert np.any(norms > clip) and np.any(norms < clip), (kind, norms)


# ----------------------------------------------------------------------------
# The test


@pytest.mark.parametrize("method,rule", [("maddpg", "current"), ("maddpg", "buffer"), ("ddpg", None)])
def test_whole_update_iteration_matches_the_loop_in_float64(method, rule):
    """Every new parameter, target parameter (batch-norm affine included), running statistic, Adam
    moment and count, and every metric of one update iteration, against the agent-by-agent loop."""
    kw = dict(other_actions=rule) if rule else {}
    config = make_config(method, tau=0.3, pi_lr=0.01, q_lr=0.01, critic_clip=2.8, policy_clip=1.0, **kw)
    cfg = config.method
    with jax.enable_x64(True):
        learner = get_method(method).build(config, types.SimpleNamespace(
            n_agents=A, obs_dims=DIMS, max_obs_dim=W, n_actions=(U,) * A))
        state = start_state(learner, seed=4)
        key = jax.random.PRNGKey(11)
        keys = agent_keys(key)
        rng = np.random.default_rng(5)
        batches = [random_batch(rng) for _ in range(A)]
        gumbels = [gumbel_noise(kg, (B, U)) for _, kg in keys]
        data = AgentBatches([ks for ks, _ in keys], batches)
        new, metrics = jax.jit(lambda s: learner.update_iteration(s, data, key))(state)
        assert gumbels[0].dtype == jnp.float64 and learner_of(new).policy_params["fc1"]["kernel"].dtype == jnp.float64
        want, want_metrics = loop_update(cfg, method, state, batches, gumbels)
    got = learner_of(new)
    assert_matches_the_loop(got, metrics, want, want_metrics, learner, cfg)
    assert np.max(np.abs(np.asarray(got.target_policy_params["fc2"]["kernel"])
                         - np.asarray(learner_of(state).target_policy_params["fc2"]["kernel"]))) > 1e-2
