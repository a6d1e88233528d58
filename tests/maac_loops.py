"""A plain loop transcription of MAAC's networks and losses, for the tests.

Written from the paper (Iqbal & Sha, 2019) and from how the authors' code
computes each quantity (``docs/semantics.md``, "MAAC training as the reference
runs it"), independently of ``maac_jax``: every network is applied to
one agent's 2-D arrays ``[B, features]`` at a time, with Python loops over
agents, attention heads and the other agents, and an agent's true input size
is used by slicing (its padded observation columns and the matching kernel
rows are never read).  Only the weights are read out of ``maac_jax``'s flax
parameter dicts (per-agent weights stacked on a leading agent axis, the
shared heads' ``key``/``selector``/``value`` ``[H, hidden, head_dim]`` and
``value_bias`` ``[H, head_dim]``).

Each function takes ``xp``: ``numpy`` (forward values, float64) or
``jax.numpy`` (gradients through ``jax.grad``, float64 under
``jax.enable_x64``).  No vmap, no einsum.
"""
from __future__ import annotations

import math

import numpy as np

BN_EPS = 1e-5
BN_MOMENTUM = 0.1
LEAKY_SLOPE = 0.01


def to64(tree):
    """A nested dict of arrays as float64 numpy arrays."""
    if isinstance(tree, dict):
        return {k: to64(v) for k, v in tree.items()}
    return np.asarray(tree, dtype=np.float64)


def lrelu(xp, x):
    return xp.where(x >= 0, x, LEAKY_SLOPE * x)


def bn_batch(xp, x):
    """BatchNorm1d(affine=False) in training mode: batch mean, biased variance."""
    mean = xp.mean(x, axis=0)
    var = xp.mean((x - mean) ** 2, axis=0)
    return (x - mean) / xp.sqrt(var + BN_EPS)


def bn_running(xp, x, mean, var):
    """BatchNorm1d(affine=False) in eval mode: running statistics."""
    return (x - mean) / xp.sqrt(var + BN_EPS)


def one_hot(xp, a, n):
    return (a[:, None] == xp.arange(n)[None, :]) * 1.0


def softmax(xp, z):
    z = z - xp.max(z, axis=1, keepdims=True)
    ez = xp.exp(z)
    return ez / xp.sum(ez, axis=1, keepdims=True)


def log_softmax(xp, z):
    z = z - xp.max(z, axis=1, keepdims=True)
    return z - xp.log(xp.sum(xp.exp(z), axis=1, keepdims=True))


def pick(xp, x, a):
    """``x[b, a[b]]`` for ``x [B, U]`` and integer ``a [B]``."""
    return xp.sum(x * one_hot(xp, a, x.shape[1]), axis=1)


# ----------------------------------------------------------------------------
# Policies


def policy_logits(xp, params, obs, dims, stats=None):
    """Per-agent logits ``[B, U]`` (a list over agents).

    ``obs [B, N, D]``; agent ``i`` reads ``obs[:, i, :dims[i]]``.  ``stats``
    ``None``: training mode (batch statistics); else the running
    ``{"mean", "var"}`` ``[N, D]``.
    """
    out = []
    for i, d in enumerate(dims):
        x = obs[:, i, :d]
        if stats is None:
            x = bn_batch(xp, x)
        else:
            x = bn_running(xp, x, stats["mean"][i, :d], stats["var"][i, :d])
        h = lrelu(xp, x @ params["fc1"]["kernel"][i, :d] + params["fc1"]["bias"][i])
        h = lrelu(xp, h @ params["fc2"]["kernel"][i] + params["fc2"]["bias"][i])
        out.append(h @ params["fc3"]["kernel"][i] + params["fc3"]["bias"][i])
    return out


def running_stats(stats, obs):
    """PyTorch's running-statistics update (momentum 0.1, unbiased variance), numpy.

    Every column of the padded ``obs [B, N, D]`` is a feature of its own.
    """
    obs = np.asarray(obs, np.float64)
    n_batch, n_agents, _ = obs.shape
    mean, var = [], []
    for i in range(n_agents):
        x = obs[:, i, :]
        m = x.mean(axis=0)
        v = ((x - m) ** 2).sum(axis=0) / (n_batch - 1)
        mean.append((1 - BN_MOMENTUM) * stats["mean"][i] + BN_MOMENTUM * m)
        var.append((1 - BN_MOMENTUM) * stats["var"][i] + BN_MOMENTUM * v)
    return {"mean": np.stack(mean), "var": np.stack(var)}


# ----------------------------------------------------------------------------
# Attention critic


def critic_forward(xp, p, obs, actions, dims, n_actions, heads, uniform=False):
    """MAAC's attention critic for every agent.

    ``obs [B, N, D]`` (padded), integer ``actions [B, N]``.  Returns lists over
    agents ``i``: ``q [B]``, ``all_q [B, U]``, and per head ``h`` the unscaled
    logits and the weights ``[B, N - 1]`` over the other agents ``j != i`` in
    increasing ``j`` (``logits[i][h]``, ``weights[i][h]``).
    """
    n = len(dims)
    width = obs.shape[-1]
    hidden = p["key"].shape[1]
    head_dim = hidden // heads
    onehots, sa_enc, s_enc = [], [], []
    for i, d in enumerate(dims):
        o = obs[:, i, :d]
        a = one_hot(xp, actions[:, i], n_actions)
        k_sa = p["sa_encoder"]["kernel"][i]
        w_sa = xp.concatenate([k_sa[:d], k_sa[width:]], axis=0)  # rows of [o_i (true size), a_i]
        sa = bn_batch(xp, xp.concatenate([o, a], axis=1))
        sa_enc.append(lrelu(xp, sa @ w_sa + p["sa_encoder"]["bias"][i]))
        s = bn_batch(xp, o)
        s_enc.append(lrelu(xp, s @ p["state_encoder"]["kernel"][i, :d] + p["state_encoder"]["bias"][i]))
        onehots.append(a)

    # per head h: selectors of every agent, keys and values of every agent (shared extractors)
    selectors = [[s_enc[i] @ p["selector"][h] for i in range(n)] for h in range(heads)]
    keys = [[sa_enc[j] @ p["key"][h] for j in range(n)] for h in range(heads)]
    values = [[lrelu(xp, sa_enc[j] @ p["value"][h] + p["value_bias"][h]) for j in range(n)] for h in range(heads)]

    qs, all_qs, logits, weights = [], [], [], []
    for i in range(n):
        others = [j for j in range(n) if j != i]
        head_values, head_logits, head_weights = [], [], []
        for h in range(heads):
            # as the reference: selector [B, 1, K] times the other agents' stacked keys [B, K, N - 1]
            other_keys = xp.stack([keys[h][j] for j in others], axis=1)  # [B, N - 1, K]
            lg = xp.sum(selectors[h][i][:, None, :] * other_keys, axis=2)  # [B, N - 1]
            if uniform:
                w = xp.ones_like(lg) / (n - 1)
            else:
                w = softmax(xp, lg / math.sqrt(head_dim))
            other_values = xp.stack([values[h][j] for j in others], axis=1)  # [B, N - 1, K]
            head_values.append(xp.sum(w[:, :, None] * other_values, axis=1))  # sum_j w_ij v_j
            head_logits.append(lg)
            head_weights.append(w)
        critic_in = xp.concatenate([s_enc[i]] + head_values, axis=1)  # [s_i, x_i^1, ..., x_i^H]
        hq = lrelu(xp, critic_in @ p["head_fc1"]["kernel"][i] + p["head_fc1"]["bias"][i])
        all_q = hq @ p["head_fc2"]["kernel"][i] + p["head_fc2"]["bias"][i]
        qs.append(xp.sum(all_q * onehots[i], axis=1))
        all_qs.append(all_q)
        logits.append(head_logits)
        weights.append(head_weights)
    return qs, all_qs, logits, weights


# ----------------------------------------------------------------------------
# Losses


def critic_targets(xp, target_critic, target_policy, reward, next_obs, next_actions, dims, n_actions, heads,
                   gamma, reward_scale, uniform=False):
    """``y_i = r_i + gamma Qbar_i(o', a') - log pibar_i(a'_i | o'_i) / reward_scale`` (list over agents)."""
    next_logits = policy_logits(xp, target_policy, next_obs, dims)  # target policies in training mode
    next_q, _, _, _ = critic_forward(xp, target_critic, next_obs, next_actions, dims, n_actions, heads, uniform)
    ys = []
    for i in range(len(dims)):
        log_pi = pick(xp, log_softmax(xp, next_logits[i]), next_actions[:, i])
        ys.append(reward[:, i] + gamma * next_q[i] - log_pi / reward_scale)
    return ys


def critic_loss(xp, critic, obs, actions, ys, dims, n_actions, heads, attend_reg, uniform=False):
    """``sum_i MSE(Q_i, y_i) + attend_reg * sum_i sum_h mean(logits_ih^2)``."""
    q, _, logits, _ = critic_forward(xp, critic, obs, actions, dims, n_actions, heads, uniform)
    total = 0.0
    for i in range(len(dims)):
        total = total + xp.mean((q[i] - ys[i]) ** 2)
        for h in range(heads):
            total = total + attend_reg * xp.mean(logits[i][h] ** 2)
    return total


def policy_losses(xp, policy, critic_out, obs, actions, dims, reward_scale, policy_reg, stop_gradient=lambda x: x):
    """Per-agent policy losses (a list), actions ``[B, N]`` sampled from the same policies.

    ``mean(log pi_i(a_i) * sg(log pi_i(a_i) / reward_scale - (Q_i - b_i))) + policy_reg * mean(logits_i^2)``
    with ``b_i = sum_a pi_i(a | o_i) Q_i(o, (a, a_-i))``.  ``critic_out``:
    ``(q, all_q)`` of :func:`critic_forward` on ``(obs, actions)`` (constants:
    no gradient flows into the critic).
    """
    logits = policy_logits(xp, policy, obs, dims)
    q, all_q = critic_out
    losses = []
    for i in range(len(dims)):
        log_probs = log_softmax(xp, logits[i])
        log_pi = pick(xp, log_probs, actions[:, i])
        baseline = xp.sum(softmax(xp, logits[i]) * all_q[i], axis=1)
        signal = stop_gradient(log_pi / reward_scale - (q[i] - baseline))
        losses.append(xp.mean(log_pi * signal) + policy_reg * xp.mean(logits[i] ** 2))
    return losses


# ----------------------------------------------------------------------------
# Optimiser steps (numpy, on nested dicts)


def tree_leaves(tree, prefix=()):
    if isinstance(tree, dict):
        for k in sorted(tree):
            yield from tree_leaves(tree[k], prefix + (k,))
    else:
        yield prefix, tree


def tree_map(fn, *trees):
    if isinstance(trees[0], dict):
        return {k: tree_map(fn, *(t[k] for t in trees)) for k in trees[0]}
    return fn(*trees)


def torch_clip(grads, max_norm):
    """``torch.nn.utils.clip_grad_norm``: scale by ``max_norm / (norm + 1e-6)`` when that is below 1."""
    norm = math.sqrt(sum(float(np.sum(np.square(g))) for _, g in tree_leaves(grads)))
    coef = max_norm / (norm + 1e-6)
    if coef < 1:
        grads = tree_map(lambda g: g * coef, grads)
    return grads, norm


def torch_clip_per_agent(grads, max_norm):
    """One ``clip_grad_norm`` per agent's policy (slice ``a`` of every stacked leaf)."""
    n_agents = next(iter(tree_leaves(grads)))[1].shape[0]
    norms, coefs = [], []
    for a in range(n_agents):
        norm = math.sqrt(sum(float(np.sum(np.square(g[a]))) for _, g in tree_leaves(grads)))
        coef = max_norm / (norm + 1e-6)
        norms.append(norm)
        coefs.append(coef if coef < 1 else 1.0)
    coefs = np.asarray(coefs)
    return tree_map(lambda g: g * coefs.reshape((-1,) + (1,) * (g.ndim - 1)), grads), np.asarray(norms)


def torch_adam(params, grads, state, lr, weight_decay=0.0, b1=0.9, b2=0.999, eps=1e-8):
    """One ``torch.optim.Adam`` step (current PyTorch; weight decay added to the gradient).

    ``state``: ``None`` or ``(step, exp_avg, exp_avg_sq)``.  Returns
    ``(new_params, new_state)``.
    """
    if state is None:
        zeros = tree_map(np.zeros_like, params)
        state = (0, zeros, zeros)
    step, m, v = state
    step += 1
    g = tree_map(lambda g, p: g + weight_decay * p, grads, params)
    m = tree_map(lambda m, g: b1 * m + (1 - b1) * g, m, g)
    v = tree_map(lambda v, g: b2 * v + (1 - b2) * g * g, v, g)
    bc1, bc2 = 1 - b1 ** step, 1 - b2 ** step
    new = tree_map(lambda p, m, v: p - (lr / bc1) * m / (np.sqrt(v) / math.sqrt(bc2) + eps), params, m, v)
    return new, (step, m, v)


# ----------------------------------------------------------------------------
# Test data


def make_obs(rng, n_batch, dims, width=None):
    """Random observations ``[B, N, width]``, zero beyond each agent's true size (as the envs pad)."""
    width = max(dims) if width is None else width
    obs = rng.normal(size=(n_batch, len(dims), width)).astype(np.float32)
    for i, d in enumerate(dims):
        obs[:, i, d:] = 0.0
    return obs


PADDED_KERNELS = ("sa_encoder", "state_encoder", "fc1")  # kernels that read the padded observation


def random_params(shapes, dims, rng, scale=1.0, width=None):
    """Random float32 parameters shaped like ``shapes`` (``{group: {kernel, bias}}`` or ``{group: array}``).

    Kernels (and the ``[H, hidden, head_dim]`` head weights) uniform in
    ``+-scale/sqrt(rows)``, biases in ``+-0.3 scale``; the kernel rows that
    read padded observation entries are zero, as the modules initialise them.
    """
    width = max(dims) if width is None else width

    def leaf(group, kind, shape):
        if len(shape) == 3:
            w = rng.uniform(-1, 1, size=shape) * scale / np.sqrt(shape[-2])
        else:
            w = rng.uniform(-0.3, 0.3, size=shape) * scale
        if kind == "kernel" and group in PADDED_KERNELS:
            for i, d in enumerate(dims):
                w[i, d:width] = 0.0
        return w.astype(np.float32)

    return {g: ({k: leaf(g, k, x.shape) for k, x in v.items()} if isinstance(v, dict) else leaf(g, None, v.shape))
            for g, v in shapes.items()}


# ----------------------------------------------------------------------------
# Continuous actions (squashed-Gaussian policies, one-Q critics, the K-sample baseline)


def softplus(xp, x):
    return xp.log1p(xp.exp(-xp.abs(x))) + xp.maximum(x, 0.0)


def gaussian_parts(xp, out, d, u_max, min_std=1e-3):
    """``(loc, std)`` ``[B, d]`` of one agent's policy output ``out [B, 2 U]`` (its own ``d`` entries)."""
    return out[:, :d], softplus(xp, out[:, u_max:u_max + d]) + min_std


def tanh_gaussian_log_prob(xp, loc, std, u):
    """``sum_k log N(u_k; loc_k, std_k) - log(1 - tanh(u_k)^2)`` over an agent's entries, ``[B]``.

    ``log(1 - tanh(u)^2) = -2 log cosh(u) = -2 (|u| + log(1 + exp(-2|u|)) - log 2)``, written so that
    saturated draws (``tanh(u) = 1`` in float64) stay finite."""
    log_n = -0.5 * ((u - loc) / std) ** 2 - xp.log(std) - 0.5 * math.log(2 * math.pi)
    log_sech2 = -2.0 * (xp.abs(u) + xp.log1p(xp.exp(-2.0 * xp.abs(u))) - math.log(2.0))
    return xp.sum(log_n - log_sech2, axis=1)


def continuous_critic_forward(xp, p, obs, actions, dims, adims, heads, uniform=False, normalise_actions=False):
    """The continuous attention critic, ``q_i [B]`` per agent: agent ``i``'s head reads ``[e_i, x_i]``
    (its own state-action encoding, where the discrete critic reads ``s_i``); ``actions [B, N, U]``
    (agent ``i``'s first ``adims[i]`` entries are real).  The encoder reads ``[BN(o_i), a_i]`` (the default,
    ``critic_action_norm`` 'none'), or with ``normalise_actions`` ``BN([o_i, a_i])`` (the discrete rule)."""
    n = len(dims)
    width = obs.shape[-1]
    hidden = p["key"].shape[1]
    head_dim = hidden // heads
    sa_enc, s_enc = [], []
    for i, (d, ad) in enumerate(zip(dims, adims)):
        o = obs[:, i, :d]
        k_sa = p["sa_encoder"]["kernel"][i]
        w_sa = xp.concatenate([k_sa[:d], k_sa[width:width + ad]], axis=0)
        if normalise_actions:
            sa = bn_batch(xp, xp.concatenate([o, actions[:, i, :ad]], axis=1))
        else:
            sa = xp.concatenate([bn_batch(xp, o), actions[:, i, :ad]], axis=1)
        sa_enc.append(lrelu(xp, sa @ w_sa + p["sa_encoder"]["bias"][i]))
        s = bn_batch(xp, o)
        s_enc.append(lrelu(xp, s @ p["state_encoder"]["kernel"][i, :d] + p["state_encoder"]["bias"][i]))
    qs = []
    for i in range(n):
        others = [j for j in range(n) if j != i]
        head_values = []
        for h in range(heads):
            sel = s_enc[i] @ p["selector"][h]
            other_keys = xp.stack([sa_enc[j] @ p["key"][h] for j in others], axis=1)
            lg = xp.sum(sel[:, None, :] * other_keys, axis=2)
            w = xp.ones_like(lg) / (n - 1) if uniform else softmax(xp, lg / math.sqrt(head_dim))
            vals = xp.stack([lrelu(xp, sa_enc[j] @ p["value"][h] + p["value_bias"][h]) for j in others], axis=1)
            head_values.append(xp.sum(w[:, :, None] * vals, axis=1))
        hq = lrelu(xp, xp.concatenate([sa_enc[i]] + head_values, axis=1) @ p["head_fc1"]["kernel"][i]
                   + p["head_fc1"]["bias"][i])
        qs.append((hq @ p["head_fc2"]["kernel"][i] + p["head_fc2"]["bias"][i])[:, 0])
    return qs


def replaced(xp, actions, i, a_i):
    """``actions [B, N, U]`` with agent ``i``'s row replaced by ``a_i [B, U]``."""
    return xp.stack([a_i if j == i else actions[:, j] for j in range(actions.shape[1])], axis=1)


def continuous_critic_targets(xp, target_critic, target_policy, reward, next_obs, eps, dims, adims, heads, gamma,
                              reward_scale, normalise_actions=False):
    """``y_i = r_i + gamma Qbar_i(o', a') - log pibar_i(a'_i) / reward_scale``, ``a' = tanh(loc + std eps)``
    from the target policies (training mode); ``eps [B, N, U]`` the standard normal draws."""
    u_max = eps.shape[-1]
    outs = policy_logits(xp, target_policy, next_obs, dims)
    acts, log_pis = [], []
    for i, ad in enumerate(adims):
        loc, std = gaussian_parts(xp, outs[i], ad, u_max)
        u = loc + std * eps[:, i, :ad]
        a = xp.tanh(u)
        acts.append(xp.concatenate([a, xp.zeros((a.shape[0], u_max - ad))], axis=1))
        log_pis.append(tanh_gaussian_log_prob(xp, loc, std, u))
    next_q = continuous_critic_forward(xp, target_critic, next_obs, xp.stack(acts, axis=1), dims, adims, heads,
                                       normalise_actions=normalise_actions)
    return [reward[:, i] + gamma * next_q[i] - log_pis[i] / reward_scale for i in range(len(dims))]


def continuous_policy_losses(xp, policy, policy_values, critic, obs, eps, eps_samples, dims, adims, heads,
                             reward_scale, policy_reg, stop_gradient=lambda x: x, normalise_actions=False):
    """Per-agent policy losses with continuous actions (a list).

    All agents' actions ``a = tanh(loc + std eps)`` from the current policies (training mode); the
    baseline ``b_i = mean_k Q_i(o, (tanh(loc_i + std_i eps_samples[k, :, i]), a_-i))``, each term a
    whole critic evaluation with agent ``i``'s action replaced; ``log pi_i`` at the drawn pre-tanh
    action held fixed (the score function); ``mean(log pi_i sg(log pi_i / reward_scale - (Q_i -
    b_i))) + policy_reg * mean(own outputs^2)`` (``loc`` and raw-scale entries of the agent's own
    sizes).  The critic is a constant (numpy weights), and so is everything computed from the draws
    (``policy_values``: the policy weights as float64 numpy, for the actions and the baseline;
    ``policy``: the same weights in ``xp``, differentiated through ``log pi_i`` and the regulariser).
    """
    u_max = eps.shape[-1]
    outs = policy_logits(xp, policy, obs, dims)
    outs_c = policy_logits(np, policy_values, np.asarray(obs, np.float64), dims)
    pads = lambda a, ad: np.concatenate([a, np.zeros((a.shape[0], u_max - ad))], axis=1)  # noqa: E731
    drawn_u, drawn_a = [], []
    for i, ad in enumerate(adims):
        loc, std = gaussian_parts(np, outs_c[i], ad, u_max)
        u = loc + std * eps[:, i, :ad]
        drawn_u.append(u)
        drawn_a.append(pads(np.tanh(u), ad))
    actions = np.stack(drawn_a, axis=1)
    q = continuous_critic_forward(np, critic, obs, actions, dims, adims, heads, normalise_actions=normalise_actions)
    losses = []
    for i, ad in enumerate(adims):
        loc_c, std_c = gaussian_parts(np, outs_c[i], ad, u_max)
        samples = []
        for k in range(eps_samples.shape[0]):
            a_k = pads(np.tanh(loc_c + std_c * eps_samples[k, :, i, :ad]), ad)
            samples.append(continuous_critic_forward(np, critic, obs, replaced(np, actions, i, a_k), dims, adims,
                                                     heads, normalise_actions=normalise_actions)[i])
        baseline = np.mean(samples, axis=0)
        loc, std = gaussian_parts(xp, outs[i], ad, u_max)
        log_pi = tanh_gaussian_log_prob(xp, loc, std, drawn_u[i])
        signal = stop_gradient(log_pi / reward_scale - (q[i] - baseline))
        own = xp.concatenate([outs[i][:, :ad], outs[i][:, u_max:u_max + ad]], axis=1)
        losses.append(xp.mean(log_pi * signal) + policy_reg * xp.mean(own ** 2))
    return losses
