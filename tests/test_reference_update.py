"""Our update iteration against the original MAAC code, on identical inputs (opt-in).

The loss tests (``test_losses.py``) hold our losses against a plain
transcription of the equations; this test holds a whole update iteration
(critic update, policy update, soft target update) against the code that
produced the paper's numbers, `shariqiqbal2810/MAAC`, imported from a clone
the user provides (nothing of it is in this repository)::

    pip install torch==2.13.0          # any recent CPU build of PyTorch
    git clone https://github.com/shariqiqbal2810/MAAC /path/to/MAAC
    MAAC_REFERENCE_DIR=/path/to/MAAC python -m pytest -m reference

Setup: Rover-Tower (8 agents, observations of 13 and 8 padded to 13), our
networks initialised as usual, the replay buffer filled by 100 steps of 12
rollouts of the initial policies.  The reference ``AttentionSAC`` is built
with the same sizes and hyper-parameters and given our initial weights; the
stochastic choices are made identical by feeding it the actions our update
samples (its ``categorical_sample`` is replaced by a queue of them).  Then
three update iterations on the same three sampled batches, and we compare
every logged quantity and the final parameters.

After the first Adam step, tiny gradients (|g| near Adam's eps) make a
handful of weights differ by up to the learning rate between any two float32
implementations (the step is ``g / (|g| + eps)``), so the final weights are
checked elementwise to 1e-5 on all but a small fraction.
"""
from __future__ import annotations

import os
import sys

import jax
import numpy as np
import pytest

from maac_jax import default_config, make_train
from reference_fill import filled_by_initial_policies
from maac_jax.methods.sac import sample_actions

pytestmark = pytest.mark.reference

N_FILL = 100  # environment steps of 12 rollouts: 1,200 transitions >= batch 1024
N_IT = 3
LR = 1e-3


@pytest.fixture(scope="module")
def reference():
    path = os.environ.get("MAAC_REFERENCE_DIR")
    if not path or not os.path.isfile(os.path.join(path, "algorithms", "attention_sac.py")):
        pytest.fail("set MAAC_REFERENCE_DIR to a clone of https://github.com/shariqiqbal2810/MAAC "
                    f"(got {path!r}: no algorithms/attention_sac.py there)")
    try:
        import torch
    except ImportError:
        pytest.fail("the reference test needs PyTorch: pip install torch==2.13.0 (or any CPU build)")
    sys.path.insert(0, path)
    try:
        import utils.policies as ref_policies
        from algorithms.attention_sac import AttentionSAC
    finally:
        sys.path.remove(path)
    return torch, ref_policies, AttentionSAC


@pytest.fixture(scope="module")
def ours():
    """Our trainer after filling the buffer, and N_IT update iterations with their inputs."""
    cfg = default_config("rover_tower", buffer_size=12_000)
    tr = make_train(cfg, check_memory=False)
    env, policy = tr.env, tr.learner.networks["policy"]
    state = filled_by_initial_policies(tr, N_FILL)
    k = N_FILL - 1
    init = jax.device_get(state)
    raw = np.asarray(state.buffer.reward[:N_FILL]).reshape(-1, env.n_agents)
    update = jax.jit(lambda s, key: tr.update_iteration(s, k, key))
    its = []
    for it in range(N_IT):
        key = jax.random.PRNGKey(100 + it)
        # update_iteration's own key split: sample, critic (target actions), policy (actions)
        k_sample, k_critic, k_policy = jax.random.split(key, 3)
        batch = tr.buffer.sample(state.buffer, k_sample, k, cfg.batch_size, True)
        raw_batch = tr.buffer.sample(state.buffer, k_sample, k, cfg.batch_size, False)
        ls = state.learner
        tp = {"params": ls.target_policy_params, "batch_stats": ls.target_policy_stats}
        next_logits, _ = policy.apply(tp, batch.next_obs, train=True, mutable=["batch_stats"])
        logits, _ = policy.apply({"params": ls.policy_params, "batch_stats": ls.policy_stats},
                                 batch.obs, train=True, mutable=["batch_stats"])
        state, metrics = update(state, key)
        its.append(dict(
            batch=jax.device_get(batch), raw_reward=np.asarray(raw_batch.reward),
            next_actions=np.asarray(sample_actions(k_critic, next_logits)[0]),
            actions=np.asarray(sample_actions(k_policy, logits)[0]),
            metrics=jax.device_get(metrics)))
    return dict(cfg=cfg, dims=list(env.obs_dims), init=init, final=jax.device_get(state), raw=raw, its=its)


def _t(torch, x):
    return torch.tensor(np.ascontiguousarray(x), dtype=torch.float32)


def _correspondence(model, dims):
    """Every reference tensor with its place in our flat weights (see :func:`_our_weights`).

    Entries ``(name, index, rows, tensor)``: ``ours[name][index][rows]`` is
    ``tensor.T`` for a weight matrix and ``tensor`` itself otherwise; ``rows``
    picks the real (unpadded) input rows.  The one table serves both
    directions, loading our weights into the reference and reading its
    weights back.
    """
    width, n_act = max(dims), 5
    every = slice(None)
    out = []
    for prefix, nets in (("policy", [ag.policy for ag in model.agents]),
                         ("target_policy", [ag.target_policy for ag in model.agents])):
        for a, net in enumerate(nets):
            for name in ("fc1", "fc2", "fc3"):
                layer = getattr(net, name)
                out.append((f"{prefix}/{name}/kernel", a, slice(dims[a]) if name == "fc1" else every, layer.weight))
                out.append((f"{prefix}/{name}/bias", a, every, layer.bias))
    for a, ag in enumerate(model.agents):
        out.append(("policy_stats/mean", a, slice(dims[a]), ag.policy.in_fn.running_mean))
        out.append(("policy_stats/var", a, slice(dims[a]), ag.policy.in_fn.running_var))
    for prefix, net in (("critic", model.critic), ("target_critic", model.target_critic)):
        for a in range(len(dims)):
            obs_and_action = np.r_[0:dims[a], width:width + n_act]
            out.append((f"{prefix}/sa_encoder/kernel", a, obs_and_action, net.critic_encoders[a].enc_fc1.weight))
            out.append((f"{prefix}/sa_encoder/bias", a, every, net.critic_encoders[a].enc_fc1.bias))
            out.append((f"{prefix}/state_encoder/kernel", a, slice(dims[a]), net.state_encoders[a].s_enc_fc1.weight))
            out.append((f"{prefix}/state_encoder/bias", a, every, net.state_encoders[a].s_enc_fc1.bias))
            for ours_name, ref_name in (("head_fc1", "critic_fc1"), ("head_fc2", "critic_fc2")):
                layer = getattr(net.critics[a], ref_name)
                out.append((f"{prefix}/{ours_name}/kernel", a, every, layer.weight))
                out.append((f"{prefix}/{ours_name}/bias", a, every, layer.bias))
        for h in range(len(net.key_extractors)):
            out.append((f"{prefix}/key", h, every, net.key_extractors[h].weight))
            out.append((f"{prefix}/selector", h, every, net.selector_extractors[h].weight))
            out.append((f"{prefix}/value", h, every, net.value_extractors[h][0].weight))
            out.append((f"{prefix}/value_bias", h, every, net.value_extractors[h][0].bias))
    return out


def _matrix(tensor):
    return tensor.ndim == 2


def _load(torch, model, st, dims):
    """Our parameters (agent-stacked, padded) into the reference's per-agent modules."""
    ours = _our_weights(st)
    with torch.no_grad():
        for name, index, rows, tensor in _correspondence(model, dims):
            x = ours[name][index][rows]
            tensor.copy_(_t(torch, x.T if _matrix(tensor) else x))


def _reference_weights(model, dims, like):
    """The reference model's weights in our layout; entries it has no counterpart for
    (padding) are taken from ``like``, zeros for weights, ``like``'s own values for the
    batch-norm statistics of padded inputs."""
    out = {k: (v.copy() if k.startswith("policy_stats") else np.zeros_like(v)) for k, v in like.items()}
    for name, index, rows, tensor in _correspondence(model, dims):
        x = tensor.detach().numpy()
        out[name][index][rows] = x.T if _matrix(tensor) else x
    return out


def _our_weights(st):
    """The learner's weights of the TrainState ``st``, flat: ``{"critic/sa_encoder/kernel": array, ...}``."""
    st = st.learner
    out = {}
    for prefix, tree in (("policy", st.policy_params), ("target_policy", st.target_policy_params),
                         ("critic", st.critic_params), ("target_critic", st.target_critic_params)):
        for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
            out[prefix + "/" + "/".join(p.key for p in path)] = np.asarray(leaf)
    out["policy_stats/mean"] = np.asarray(st.policy_stats["input_norm"]["mean"])
    out["policy_stats/var"] = np.asarray(st.policy_stats["input_norm"]["var"])
    return out


class _Log:
    def __init__(self):
        self.v = {}

    def add_scalar(self, tag, value, step=None):
        self.v.setdefault(tag, []).append(float(value))

    def add_scalars(self, *args, **kwargs):
        pass


def test_update_iterations_match_the_reference(reference, ours):
    torch, ref_policies, AttentionSAC = reference
    dims = ours["dims"]
    n, n_act = len(dims), 5
    # the reference's main.py defaults, written out (so a wrong default of ours fails here too)
    model = AttentionSAC([{"num_in_pol": d, "num_out_pol": n_act} for d in dims], [(d, n_act) for d in dims],
                         gamma=0.99, tau=0.001, pi_lr=0.001, q_lr=0.001, reward_scale=100.0,
                         pol_hidden_dim=128, critic_hidden_dim=128, attend_heads=4)
    _load(torch, model, ours["init"], dims)
    # Same starting point: the reference's view of our initial weights is our initial weights.
    start_ours = _our_weights(ours["init"])
    start_ref = _reference_weights(model, dims, like=start_ours)
    for name in start_ours:
        np.testing.assert_array_equal(start_ref[name], start_ours[name], err_msg=name)

    queue = []

    def given_sample(probs, use_cuda=False):  # the reference's categorical_sample, fed our draws
        idx = torch.tensor(queue.pop(0), dtype=torch.long).view(-1, 1)
        return idx, torch.zeros(probs.shape).scatter_(1, idx, 1)

    saved = ref_policies.categorical_sample
    ref_policies.categorical_sample = given_sample
    try:
        log = _Log()
        raw = ours["raw"]
        mean, std = raw.mean(axis=0), raw.std(axis=0)  # the reference: whole filled buffer, ddof 0
        model.prep_training(device="cpu")
        eye = np.eye(n_act, dtype=np.float32)
        for it, x in enumerate(ours["its"]):
            b = x["batch"]
            rewards = (x["raw_reward"] - mean) / std
            np.testing.assert_allclose(b.reward, rewards, rtol=1e-5, atol=1e-5, err_msg="standardised rewards")
            sample = ([_t(torch, b.obs[:, a, :dims[a]]) for a in range(n)],
                      [_t(torch, eye[b.action[:, a]]) for a in range(n)],
                      [_t(torch, rewards[:, a]) for a in range(n)],
                      [_t(torch, b.next_obs[:, a, :dims[a]]) for a in range(n)],
                      [torch.zeros(len(rewards)) for _ in range(n)])
            queue[:] = [x["next_actions"][:, a] for a in range(n)]
            model.update_critic(sample, logger=log)
            queue[:] = [x["actions"][:, a] for a in range(n)]
            model.update_policies(sample, logger=log)
            model.update_all_targets()
            assert not queue
            m = x["metrics"]
            # the first iteration starts from identical weights; later ones inherit the
            # eps-sized Adam differences described in the module docstring
            loose = 1e-5 if it == 0 else 1e-3
            np.testing.assert_allclose(m["critic_loss"], log.v["losses/q_loss"][-1], rtol=1e-5,
                                       err_msg=f"critic loss, iteration {it}")
            np.testing.assert_allclose(m["critic_grad_norm"], log.v["grad_norms/q"][-1], rtol=loose,
                                       err_msg=f"critic gradient norm, iteration {it}")
            ref_pol = np.array([log.v[f"agent{a}/losses/pol_loss"][-1] for a in range(n)])
            np.testing.assert_allclose(m["policy_loss"], ref_pol, rtol=1e-4, atol=1e-5,
                                       err_msg=f"policy losses, iteration {it}")
            ref_gn = np.array([log.v[f"agent{a}/grad_norms/pi"][-1] for a in range(n)])
            np.testing.assert_allclose(m["policy_grad_norm"], ref_gn, rtol=loose,
                                       err_msg=f"policy gradient norms, iteration {it}")
            ref_ent = np.array([log.v[f"agent{a}/policy_entropy"][-1] for a in range(n)])
            np.testing.assert_allclose(m["entropy"], ref_ent, rtol=1e-5, err_msg=f"policy entropies, iteration {it}")
    finally:
        ref_policies.categorical_sample = saved

    final_ours = _our_weights(ours["final"])
    final_ref = _reference_weights(model, dims, like=final_ours)  # padded statistics: ours on both sides
    n_total = n_off = 0
    for name in final_ours:
        diff = np.abs(final_ref[name] - final_ours[name])
        # a few Adam steps of at most lr each (plus float noise), never more
        assert diff.max() <= N_IT * LR * 1.01 + 1e-5, (name, diff.max())
        n_total += diff.size
        n_off += int(np.sum(diff > 1e-5))
        if name.startswith("policy_stats"):
            np.testing.assert_allclose(final_ours[name], final_ref[name], rtol=1e-5, atol=1e-5, err_msg=name)
    # Measured: 0.05 % of the weights (the eps-sized gradients); a wrong weight decay, tau,
    # learning rate or gradient scaling moves most of them.
    assert n_off / n_total < 5e-3, f"{n_off} of {n_total} weights differ from the reference by more than 1e-5"
    # and the updates are real: the weights moved by far more than the tolerance
    moved = np.mean([np.mean(np.abs(final_ours[k] - start_ours[k]) > 1e-5) for k in final_ours
                     if k.startswith("critic/") or k.startswith("policy/")])
    assert moved > 0.5
