"""The continuous-action pieces (``maac_jax.continuous``) against closed forms and loop transcriptions.

The squashed Gaussian's log-density is transcribed entry by entry in float64
numpy (``log N(u; loc, std) - log(1 - tanh(u)^2)``, ``std = softplus(raw) +
1e-3``) and must also integrate to one over ``(-1, 1)``; sampling is checked
by moments within 5 standard errors; the OU process against a loop
transcription of ``maddpg-pytorch``'s ``OUNoise`` fed the same normal draws.
"""
from __future__ import annotations

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from maac_jax import continuous as C

DIMS = (2, 2, 5)  # Rover-Tower-like: two movers, one speaker


def loop_log_prob(params, pre_tanh, dims, max_std=math.inf):
    """float64 transcription: for every index and agent, the sum over its own entries (``std`` capped at
    ``max_std``)."""
    params, pre_tanh = np.asarray(params, np.float64), np.asarray(pre_tanh, np.float64)
    u_max = max(dims)
    out = np.zeros(params.shape[:-1])
    for idx in np.ndindex(params.shape[:-2]):
        for a, d in enumerate(dims):
            total = 0.0
            for k in range(d):
                loc, raw = params[idx + (a, k)], params[idx + (a, u_max + k)]
                std = min(math.log1p(math.exp(raw)) + 1e-3, max_std)
                u = pre_tanh[idx + (a, k)]
                log_n = -0.5 * ((u - loc) / std) ** 2 - math.log(std) - 0.5 * math.log(2 * math.pi)
                total += log_n - math.log(1.0 - math.tanh(u) ** 2)
            out[idx + (a,)] = total
    return out


def test_entry_mask_and_entropy_target():
    np.testing.assert_array_equal(C.entry_mask(DIMS), [[1, 1, 0, 0, 0], [1, 1, 0, 0, 0], [1, 1, 1, 1, 1]])
    np.testing.assert_array_equal(C.TanhGaussian(DIMS).entropy_target(), [-2.0, -2.0, -5.0])
    assert C.TanhGaussian(DIMS).param_size == 10


def test_sample_shapes_padding_and_log_prob_against_the_transcription():
    dist = C.TanhGaussian(DIMS)
    params = 1.5 * jax.random.normal(jax.random.PRNGKey(0), (4, 3, 10))
    s = dist.sample(params, jax.random.PRNGKey(1))
    chex.assert_shape([s.action, s.pre_tanh], (4, 3, 5))
    chex.assert_shape(s.log_prob, (4, 3))
    np.testing.assert_array_equal(np.asarray(s.action)[:, :2, 2:], 0.0)
    np.testing.assert_allclose(s.action, np.tanh(np.asarray(s.pre_tanh)), rtol=1e-6)
    np.testing.assert_allclose(s.log_prob, loop_log_prob(params, s.pre_tanh, DIMS), rtol=1e-5, atol=1e-5)
    # log_prob of given pre-tanh values, large |u| included (the stable log-Jacobian)
    u = jnp.asarray(np.linspace(-4.0, 4.0, 4 * 3 * 5).reshape(4, 3, 5), jnp.float32)
    np.testing.assert_allclose(dist.log_prob(params, u), loop_log_prob(params, u, DIMS), rtol=1e-5, atol=1e-5)
    # padded entries never matter
    noisy = jnp.where(jnp.asarray(C.entry_mask(DIMS)) > 0, u, 99.0)
    np.testing.assert_allclose(dist.log_prob(params, noisy), dist.log_prob(params, u), rtol=0, atol=0)


def test_the_standard_deviation_is_capped_at_max_std():
    """``std = min(softplus(raw) + 1e-3, max_std)``: the draws' spread, the log-density (the transcription with
    the cap) and no gradient to a raw scale past the cap; below it, nothing changes."""
    dist, free = C.TanhGaussian(DIMS, max_std=0.8), C.TanhGaussian(DIMS)
    params = 1.5 * jax.random.normal(jax.random.PRNGKey(0), (4, 3, 10))
    _, std = dist.loc_std(params)
    _, std_free = free.loc_std(params)
    np.testing.assert_allclose(std, np.minimum(np.asarray(std_free), 0.8), rtol=1e-5)
    assert np.any(np.asarray(std_free) > 0.8) and np.any(np.asarray(std_free) < 0.8)
    s = dist.sample(params, jax.random.PRNGKey(1))
    np.testing.assert_allclose(s.log_prob, loop_log_prob(params, s.pre_tanh, DIMS, max_std=0.8), rtol=1e-5,
                               atol=1e-5)
    grad = np.asarray(jax.grad(lambda p: jnp.sum(dist.sample(p, jax.random.PRNGKey(1)).log_prob))(params))
    capped = np.asarray(std_free) > 0.8  # [4, 3, 5]: the raw-scale entries are the last 5
    assert np.all(grad[..., 5:][capped] == 0) and np.any(grad[..., 5:][~capped] != 0)
    np.testing.assert_array_equal(C.TanhGaussian(DIMS, max_std=np.inf).loc_std(params)[1], std_free)


@pytest.mark.parametrize("loc,raw", [(0.0, 0.0), (1.2, -1.0), (-0.7, 0.8)])
def test_the_squashed_density_integrates_to_one(loc, raw):
    """``pi(a) = exp(log_prob(arctanh a))`` over ``a in (-1, 1)``: a wrong Jacobian sign or factor fails."""
    dist = C.TanhGaussian((1, 1))
    a = np.linspace(-1 + 1e-6, 1 - 1e-6, 400001)
    u = np.arctanh(a)
    with jax.enable_x64(True):
        params = jnp.broadcast_to(jnp.asarray([loc, raw], jnp.float64), (a.size, 2, 2))
        dens = np.exp(np.asarray(dist.log_prob(params, jnp.asarray(np.stack([u, u], -1)[..., None]))))[:, 0]
    assert abs(np.trapezoid(dens, a) - 1.0) < 2e-3


def test_samples_have_the_gaussian_moments_before_tanh():
    dist = C.TanhGaussian((2, 2))
    params = jnp.asarray([[0.5, -1.0, 0.3, 1.0], [0.0, 2.0, -2.0, 0.0]], jnp.float32)
    n = 200_000
    s = dist.sample(jnp.broadcast_to(params, (n, 2, 4)), jax.random.PRNGKey(3))
    loc, std = (np.asarray(x) for x in dist.loc_std(params))
    u = np.asarray(s.pre_tanh)
    se = std / np.sqrt(n)
    assert np.all(np.abs(u.mean(0) - loc) < 5 * se)
    assert np.all(np.abs(u.std(0) / std - 1) < 5 / np.sqrt(2 * n))
    np.testing.assert_allclose(std, np.log1p(np.exp([[0.3, 1.0], [-2.0, 0.0]])) + 1e-3, rtol=1e-6)
    np.testing.assert_allclose(dist.mode(params), np.tanh([[0.5, -1.0], [0.0, 2.0]]), rtol=1e-6)


def test_the_sample_is_reparameterised():
    """``d a / d loc = 1 - tanh(u)^2`` and ``d a / d raw = (1 - tanh(u)^2) eps sigmoid(raw)`` for a fixed key."""
    dist = C.TanhGaussian((1, 1))
    params = jnp.asarray([[[0.2, 0.4]], [[-0.3, -0.5]]], jnp.float32).reshape(1, 2, 2)
    key = jax.random.PRNGKey(7)
    grad = jax.grad(lambda p: jnp.sum(dist.sample(p, key).action))(params)
    u = np.asarray(dist.sample(params, key).pre_tanh)[0, :, 0]
    loc, std = (np.asarray(x)[0, :, 0] for x in dist.loc_std(params))
    eps = (u - loc) / std
    sech2 = 1 - np.tanh(u) ** 2
    raw = np.asarray(params)[0, :, 1]
    np.testing.assert_allclose(grad[0, :, 0], sech2, rtol=1e-5)
    np.testing.assert_allclose(grad[0, :, 1], sech2 * eps / (1 + np.exp(-raw)), rtol=1e-4)


def test_gaussian_policies_shapes_and_padded_inputs():
    obs_dims = (3, 5)
    net = C.gaussian_policies(obs_dims=obs_dims, action_dims=(2, 4), hidden_dim=8)
    obs = jax.random.normal(jax.random.PRNGKey(0), (6, 2, 5))
    variables = net.init(jax.random.PRNGKey(1), obs, train=False)
    out = net.apply(variables, obs, train=False)
    chex.assert_shape(out, (6, 2, 8))
    # agent 0 ignores its padded observation entries 3..4
    changed = obs.at[:, 0, 3:].set(123.0)
    np.testing.assert_allclose(net.apply(variables, changed, train=False)[:, 0], out[:, 0], rtol=1e-6)
    chex.assert_shape(variables["params"]["fc3"]["kernel"], (2, 8, 8))


def loop_ou(n_steps, dim, normals, theta=0.15, sigma=0.2, mu=0.0):
    """``maddpg-pytorch``'s ``OUNoise`` (``utils/noise.py``) with the normal draws given, scale 1."""
    state = np.ones(dim) * mu  # reset()
    out = []
    for t in range(n_steps):
        dx = theta * (mu - state) + sigma * normals[t]
        state = state + dx
        out.append(state.copy())
    return np.asarray(out)


def test_ou_steps_match_the_reference_transcription():
    keys = jax.random.split(jax.random.PRNGKey(0), 50)
    x = C.ou_reset((3,))
    ours, normals = [], []
    for k in keys:
        normals.append(np.asarray(jax.random.normal(k, (3,))))
        x = C.ou_step(x, k)
        ours.append(np.asarray(x))
    np.testing.assert_allclose(np.asarray(ours), loop_ou(50, 3, np.asarray(normals)), rtol=1e-5, atol=1e-6)


def test_shared_ou_draws_drive_every_rollout_alike():
    """``shared``: one draw per agent entry for all rollouts (maddpg-pytorch's one process per agent);
    rows started equal stay equal, and each row follows the transcription of the code's ``OUNoise``."""
    keys = jax.random.split(jax.random.PRNGKey(2), 30)
    x = C.ou_reset((4, 3, 2))
    normals = []
    for k in keys:
        normals.append(np.asarray(jax.random.normal(k, (3, 2))))
        x = C.ou_step(x, k, shared=True)
    x = np.asarray(x)
    np.testing.assert_array_equal(x, np.broadcast_to(x[0], x.shape))
    want = loop_ou(30, 6, np.asarray(normals).reshape(30, 6))[-1].reshape(3, 2)
    np.testing.assert_allclose(x[0], want, rtol=1e-5, atol=1e-6)
    # per rollout (the default): the rows part
    y = np.asarray(C.ou_step(C.ou_reset((4, 3, 2)), keys[0]))
    assert np.all(np.abs(y[0] - y[1]) > 0)


def test_ou_stationary_variance():
    """``Var x = sigma^2 / (1 - (1 - theta)^2)`` once the process has forgotten its start."""
    def run(x, key):
        x = C.ou_step(x, key)
        return x, x

    _, xs = jax.lax.scan(run, C.ou_reset((20_000,)), jax.random.split(jax.random.PRNGKey(1), 100))
    sample = np.asarray(xs[-1])
    var = 0.2 ** 2 / (1 - 0.85 ** 2)
    assert abs(sample.var() / var - 1) < 5 * np.sqrt(2 / sample.size)
    assert abs(sample.mean()) < 5 * np.sqrt(var / sample.size)


def test_noise_scale_anneals_from_init_to_final_and_explore_clips():
    scale = [float(C.noise_scale(e, 25_000)) for e in (0, 12_500, 25_000, 40_000)]
    np.testing.assert_allclose(scale, [0.3, 0.15, 0.0, 0.0], atol=1e-7)
    np.testing.assert_allclose(float(C.noise_scale(10, 100, init=1.0, final=0.2)), 0.2 + 0.8 * 0.9, rtol=1e-6)
    mask = C.entry_mask((2, 3))
    a = jnp.asarray([[0.9, -0.5, 0.0], [0.1, 0.2, -0.95]])
    x = jnp.asarray([[1.0, 1.0, 5.0], [0.0, -1.0, -1.0]])
    np.testing.assert_allclose(C.explore(a, x, 0.3, mask), [[1.0, -0.2, 0.0], [0.1, -0.1, -1.0]], atol=1e-6)
