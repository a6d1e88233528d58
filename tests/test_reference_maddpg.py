"""Our MADDPG and DDPG update iterations against the authors' maddpg-pytorch (opt-in).

``test_maddpg.py`` holds the losses against a loop transcription; this test
holds whole update iterations against the code the MAAC paper ran as its
MADDPG baseline, `shariqiqbal2810/maddpg-pytorch`, imported from a checkout
the user provides (nothing of it is in this repository)::

    pip install torch                  # any recent CPU build of PyTorch
    git clone https://github.com/shariqiqbal2810/maddpg-pytorch /path/to/maddpg-pytorch
    MADDPG_REFERENCE_DIR=/path/to/maddpg-pytorch python -m pytest -m reference tests/test_reference_maddpg.py

(``gym``, which that code imports only for ``gym.spaces``, is stubbed when it
is missing.)  Without ``MADDPG_REFERENCE_DIR`` or PyTorch the tests fail with
a message naming what is missing; they never skip.

Setup: Rover-Tower (8 agents: 4 rovers, observations of 13, and 4 towers,
observations of 8 padded to 13), the code's setup (``--hidden-dim 64``, lr
0.01, tau 0.01, gamma 0.95, clips 0.5), our networks initialised as usual,
the buffer filled by 100 steps of 12 rollouts of the initial policies.  The
reference ``MADDPG`` is built directly (its ``init_from_env`` needs a gym
environment) with the same sizes, all agents of type ``MADDPG`` (or
``DDPG``), and given our initial weights.  Its ``main.py`` update is
replayed: per iteration, for each agent its own minibatch (the one our update
sampled, with the standardised rewards our buffer computed; they are checked
against the whole-buffer mean / population std of the code's
``ReplayBuffer.sample(norm_rews=True)``) and ``update(sample, a_i)``, then
``update_all_targets()``; its ``sample_gumbel`` is replaced by a queue of our
Gumbel draws.  Three iterations (the four discrete tests take about 6
minutes on 2 CPU cores, the four continuous ones under 2); compared: every
agent's critic loss, critic and policy gradient norms (before clipping,
recorded by wrapping ``clip_grad_norm``), policy loss, and afterwards every
weight (policies, critics, their targets, batch-norm affine parameters
included) and the running batch-norm statistics of the policies and target
policies.

Continuous mode (the code's default, ``discrete_action=False``): the same
comparison on continuous Cooperative Navigation (3 agents, observations of
18, force vectors of 2; ``maddpg-pytorch`` has no unequal action sizes, and
our MADDPG refuses them), the buffer filled by uniform actions in ``[-1, 1]``
(the initial ``tanh`` policies' outputs are within ``+-0.1``), the reference
built with ``discrete_action=False`` (``tanh`` policies, target actions the
target policies' outputs, the pathwise gradient through the policy's own
output, the regulariser on the action) and fed the stored action vectors; it
draws nothing (its ``sample_gumbel`` is still replaced, by an empty queue, so
a draw would fail).  Measured: float64 metrics <= 1.1e-14 relative, weights
<= 4.1e-13; float32 within the tolerances below (policy losses 2.2e-3
relative, weights <= 1.9e-2 for ddpg, <= 2.9e-4 for maddpg).  A 1.5x
regulariser in either of our two policy-loss paths fails the float64 check
at iteration 0 (8.5e-5 relative).  Exploration (OU noise and its annealing)
is not part of an update: ``test_continuous_policies.py`` holds it against a
transcription of the code's ``OUNoise``.

Two runs of that comparison, and why:

- ``float64`` (the tight check; run in a subprocess with
  ``jax_enable_x64``, so the flag never leaks into other tests; the
  reference's modules ``.double()``): our state, buffer and draws in float64,
  the reference fed the same values.  Both codes then compute the same
  function up to float64 rounding, and after three iterations every metric
  agrees to 1e-9 relative (measured: <= 3.2e-13) and every weight and
  statistic to 1e-9 absolute (measured: <= 1.6e-13).  Any difference of
  algorithm (an update order, which policies give the other agents' actions,
  a constant, a clip, the Adam or batch-norm rule) shows up here at the size
  of a learning-rate step.
- ``float32`` (a smoke check of what the trainer actually runs): float32
  rounding differences are *not* small after Adam.  Adam's first step on a
  weight is ``lr * g / (|g| + eps)``, i.e. ``lr * sign(g)`` for ``|g| >> eps``,
  so a gradient entry whose sign rounding decides becomes a full step of
  either sign.  Measured (maddpg-pytorch itself in float32 against float64,
  iteration 0): one critic weight (agent 1's) ends 2 lr apart; the policy
  gradients are small (median 4e-6 to 8e-6 per entry against the critics'
  1e-3, yet only 0.3 to 8 % of entries below eps 1e-8, so nearly every
  entry gets an lr-sized step) and that critic weight changes agent 1's
  by over 10 % on 23 % of its entries, flipping 1.4 % of its Adam step
  signs and 2.8 % of its greedy actions; through the ``current`` rule those
  greedy actions are inputs of every later agent's policy update, so the
  spread grows along the agent order (sign flips 2.8 to 5.8 %, greedy
  actions 4 to 14 % for agents 2 to 7), which is why the towers (agents 4
  to 7, last in the order) differ most.  DDPG has no such coupling (no
  differences at iteration 0) and diverges less.  The spread is chaotic: a
  rounding-level change of the inputs (feeding the reference our
  standardised rewards instead of its own rule's, ~1e-7 apart) moved
  maddpg's iteration-0 policy losses from 2.6e-5 to 1.7e-2 relative.  So float32 holds only what no
  rounding can move far (measured values for maddpg, ddpg's are smaller):
  critic losses and gradient norms to 1e-4 relative at iteration 0 (their
  inputs are still identical: 1.8e-5) and 1e-2 later (1.3e-3); policy
  losses (values ~0.1) to 2e-2 absolute (7.5e-3); policy gradient norms to
  0.2 relative (6.2e-2); running statistics to 1e-5 absolute (1e-6); every
  weight within the most two Adam runs can part in ``N_IT`` steps,
  ``2 N_IT lr`` (a step's size is at most ``lr * 1.004`` in its first three
  steps for betas 0.9 / 0.999; measured: 5.8 lr).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from maac_jax import default_config, make_train
from reference_fill import filled_by_initial_policies
from maac_jax.methods.maddpg import gumbel_noise

pytestmark = pytest.mark.reference

N_FILL = 100  # environment steps of 12 rollouts: 1,200 transitions >= batch 1024
N_IT = 3
LR = 0.01
U = 5  # Rover-Tower's discrete actions
U_CONTINUOUS = 2  # continuous Cooperative Navigation's force vector
_PACKAGES = ("utils", "algorithms")
QUANTITIES = ("critic_loss", "critic_grad_norm", "policy_loss", "policy_grad_norm")
GROUPS = ("policy", "critic", "target_policy", "target_critic", "policy_stats", "target_policy_stats")
# float64: relative tolerance of the metrics, absolute of the weights and statistics
TOL64 = dict(metric=1e-9, weight=1e-9)
# float32 (see the module docstring): per quantity (rtol at iteration 0, rtol later, atol)
TOL32 = dict(critic_loss=(1e-4, 1e-2, 0.0), critic_grad_norm=(1e-4, 1e-2, 0.0), policy_loss=(0.0, 0.0, 2e-2),
             policy_grad_norm=(0.2, 0.2, 0.0))


def _is_ours(name):
    return name in _PACKAGES or name.startswith(tuple(p + "." for p in _PACKAGES))


def _reference_dir():
    path = os.environ.get("MADDPG_REFERENCE_DIR")
    if not path or not os.path.isfile(os.path.join(path, "algorithms", "maddpg.py")):
        pytest.fail("set MADDPG_REFERENCE_DIR to a checkout of https://github.com/shariqiqbal2810/maddpg-pytorch "
                    f"(got {path!r}: no algorithms/maddpg.py there)")
    try:
        import torch  # noqa: F401
    except ImportError:
        pytest.fail("the reference test needs PyTorch: pip install torch (any CPU build)")
    return path


def _import_reference(path):
    """``(torch, algorithms.maddpg, utils.misc)`` of the checkout at ``path``."""
    import torch

    # Its packages are named utils/algorithms, as MAAC's are: import them apart from any already loaded.
    saved = {k: sys.modules.pop(k) for k in list(sys.modules) if _is_ours(k)}
    stubbed = "gym" not in sys.modules
    if stubbed:
        try:
            import gym  # noqa: F401
            stubbed = False
        except ImportError:
            gym = types.ModuleType("gym")
            gym.spaces = types.ModuleType("gym.spaces")
            gym.spaces.Box = type("Box", (), {})
            gym.spaces.Discrete = type("Discrete", (), {})
            sys.modules["gym"], sys.modules["gym.spaces"] = gym, gym.spaces
    sys.path.insert(0, path)
    try:
        import algorithms.maddpg as alg
        import utils.misc as misc
    finally:
        sys.path.remove(path)
        for k in [k for k in sys.modules if _is_ours(k)]:
            del sys.modules[k]
        sys.modules.update(saved)
        if stubbed:
            del sys.modules["gym"], sys.modules["gym.spaces"]
    return torch, alg, misc


def _to64(tree):
    return jax.tree.map(lambda x: x.astype(jnp.float64) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree)


def _uniform_actions(learner, obs, key, explore):
    """Continuous fill: actions uniform in ``[-1, 1]`` (the initial tanh policies' own outputs are within
    ``+-0.1``, which would leave the critics' action inputs nearly constant)."""
    return jax.random.uniform(key, obs.shape[:-1] + (U_CONTINUOUS,), minval=-1.0, maxval=1.0)


def _ours(method, x64, continuous=False):
    """Our trainer after filling the buffer, and N_IT update iterations with their inputs.

    With ``x64`` (in a process of its own: it turns ``jax_enable_x64`` on) the state is cast to float64 after the fill, so the
    updates run in float64 on the same (float32-valued) buffer contents.  ``continuous``: continuous Cooperative
    Navigation (3 agents, observations of 18, force vectors of 2), the buffer filled with uniform actions, and
    the code's own input batch norm over the critics' actions (``critic_action_norm='batch'``; the default for
    continuous actions leaves them unnormalised)."""
    env_name, kw = ("coop_nav", dict(env_kwargs={"continuous": True}, critic_action_norm="batch")) if continuous \
        else ("rover_tower", {})
    cfg = default_config(env_name, method=method, pol_hidden_dim=64, critic_hidden_dim=64, buffer_size=12_000, **kw)
    tr = make_train(cfg, check_memory=False)
    env = tr.env
    n = env.n_agents
    u = U_CONTINUOUS if continuous else U
    assert (tuple(env.action_dims) == (u,) * n) if continuous else (max(env.n_actions) == u)
    state = filled_by_initial_policies(tr, N_FILL, act=_uniform_actions if continuous else None)
    if x64:  # only in the float64 run's own process (the trainer was built, and the buffer filled, in float32)
        jax.config.update("jax_enable_x64", True)
        state = _to64(state)
    k = N_FILL - 1
    init = jax.device_get(state)
    raw = np.asarray(state.buffer.reward[:N_FILL], np.float64).reshape(-1, n)
    update = jax.jit(lambda s, key: tr.update_iteration(s, k, key))
    its = []
    for it in range(N_IT):
        key = jax.random.PRNGKey(100 + it)
        agents = []
        for agent_key in jax.random.split(key, n):  # update_iteration's split: one key per agent,
            k_sample, k_gumbel = jax.random.split(agent_key)  # then its minibatch and its Gumbel draw
            agents.append(dict(
                batch=jax.device_get(tr.buffer.sample(state.buffer, k_sample, k, cfg.batch_size, True)),
                raw_reward=np.asarray(tr.buffer.sample(state.buffer, k_sample, k, cfg.batch_size, False).reward,
                                      np.float64),
                gumbel=None if continuous else np.asarray(gumbel_noise(k_gumbel, (cfg.batch_size, u)))))
        state, metrics = update(state, key)
        its.append(dict(agents=agents, metrics=jax.device_get(metrics)))
    final = jax.device_get(state)
    want = np.float64 if x64 else np.float32
    fl = final.learner
    for leaf in jax.tree.leaves((fl.policy_params, fl.critic_params, fl.policy_stats, its[-1]["metrics"])):
        assert leaf.dtype == want, leaf.dtype
    return dict(cfg=cfg, dims=list(env.obs_dims), u=u, init=init, final=final, raw=raw, its=its)


def _correspondence(model, dims, centralised, u):
    """Every reference tensor with its place in our flat weights: entries ``(name, agent, rows, tensor)``,
    ``ours[name][agent][rows]`` is ``tensor.T`` for a weight matrix, ``tensor`` otherwise."""
    width = max(dims)
    every = slice(None)
    out = []
    for a, ag in enumerate(model.agents):
        own = slice(dims[a])
        critic_rows = every if centralised else np.r_[0:dims[a], width:width + u]
        for prefix, net, rows in (("policy", ag.policy, own), ("target_policy", ag.target_policy, own),
                                  ("critic", ag.critic, critic_rows), ("target_critic", ag.target_critic, critic_rows)):
            out.append((f"{prefix}/input_norm/scale", a, rows, net.in_fn.weight))
            out.append((f"{prefix}/input_norm/bias", a, rows, net.in_fn.bias))
            for name in ("fc1", "fc2", "fc3"):
                layer = getattr(net, name)
                out.append((f"{prefix}/{name}/kernel", a, rows if name == "fc1" else every, layer.weight))
                out.append((f"{prefix}/{name}/bias", a, every, layer.bias))
        for prefix, net in (("policy_stats", ag.policy), ("target_policy_stats", ag.target_policy)):
            out.append((f"{prefix}/mean", a, own, net.in_fn.running_mean))
            out.append((f"{prefix}/var", a, own, net.in_fn.running_var))
    return out


def _our_weights(st):
    """The learner's weights and statistics of the TrainState ``st``, flat: ``{"critic/fc1/kernel": array, ...}``."""
    st = st.learner
    out = {}
    for prefix, tree in (("policy", st.policy_params), ("target_policy", st.target_policy_params),
                         ("critic", st.critic_params), ("target_critic", st.target_critic_params)):
        for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
            out[prefix + "/" + "/".join(p.key for p in path)] = np.asarray(leaf)
    for prefix, stats in (("policy_stats", st.policy_stats), ("target_policy_stats", st.target_policy_stats)):
        out[prefix + "/mean"] = np.asarray(stats["input_norm"]["mean"])
        out[prefix + "/var"] = np.asarray(stats["input_norm"]["var"])
    return out


def _load(torch, model, st, dims, centralised, u):
    ours = _our_weights(st)
    with torch.no_grad():
        for name, a, rows, tensor in _correspondence(model, dims, centralised, u):
            x = ours[name][a][rows]
            tensor.copy_(torch.from_numpy(np.array(x.T if tensor.ndim == 2 else x)))  # copy_ casts


def _reference_weights(model, dims, centralised, u, like):
    """The reference's weights in our layout; padded entries (no counterpart) are zero, except the
    batch norms' padded scales and statistics, taken from ``like``."""
    keep = ("stats/", "input_norm/scale")
    out = {k: (v.copy() if any(s in k for s in keep) else np.zeros_like(v)) for k, v in like.items()}
    for name, a, rows, tensor in _correspondence(model, dims, centralised, u):
        x = tensor.detach().numpy()
        out[name][a][rows] = x.T if tensor.ndim == 2 else x
    return out


class _Log:
    def __init__(self):
        self.v = {}

    def add_scalars(self, tag, values, step=None):
        for name, value in values.items():
            self.v.setdefault(f"{tag}/{name}", []).append(float(value.detach()))

    def add_scalar(self, tag, value, step=None):  # pragma: no cover - not called by update()
        self.v.setdefault(tag, []).append(float(value))


def _run(method, reference, x64, continuous=False):
    """Both codes' N_IT update iterations on the same inputs: a JSON-able summary.

    ``its``: per iteration and quantity, ``ours`` and ``ref`` (``[A]``, the critic loss summed over
    agents); ``final``: per group of tensors, the largest absolute difference of the final values;
    ``off``: the fraction of trained weights differing by more than 1e-5; ``moved``: the fraction that
    moved by more than 1e-5 from the start; ``reward``: the largest difference between our standardised
    rewards and the code's rule."""
    torch, alg, misc = reference
    dtype = torch.float64 if x64 else torch.float32
    ours = _ours(method, x64, continuous)
    centralised = method == "maddpg"
    dims, u = ours["dims"], ours["u"]
    n = len(dims)
    n_critic = [sum(dims) + n * u if centralised else d + u for d in dims]
    # the code's defaults, written out (a wrong default of ours fails here too)
    model = alg.MADDPG([{"num_in_pol": d, "num_out_pol": u, "num_in_critic": c} for d, c in zip(dims, n_critic)],
                       ["MADDPG" if centralised else "DDPG"] * n, gamma=0.95, tau=0.01, lr=LR, hidden_dim=64,
                       discrete_action=not continuous)
    for ag in model.agents:  # before the optimisers' first step, so they hold the same tensors
        for net in (ag.policy, ag.critic, ag.target_policy, ag.target_critic):
            net.to(dtype)
    _load(torch, model, ours["init"], dims, centralised, u)
    start_ours = _our_weights(ours["init"])
    start_ref = _reference_weights(model, dims, centralised, u, like=start_ours)
    for name in start_ours:
        np.testing.assert_array_equal(start_ref[name], start_ours[name], err_msg=name)

    def t(x):
        return torch.tensor(np.ascontiguousarray(x), dtype=dtype)

    queue, norms = [], []

    def given_gumbel(shape, eps=1e-20, tens_type=None):  # the code's sample_gumbel, fed our draws
        g = queue.pop(0)
        assert tuple(shape) == g.shape
        return t(g)

    clip = torch.nn.utils.clip_grad_norm_

    def recording_clip(parameters, max_norm, *args, **kwargs):
        assert max_norm == 0.5
        norm = clip(parameters, max_norm, *args, **kwargs)
        norms.append(float(norm))
        return norm

    saved = misc.sample_gumbel, getattr(torch.nn.utils, "clip_grad_norm", None)
    misc.sample_gumbel = given_gumbel
    torch.nn.utils.clip_grad_norm = recording_clip  # the (deprecated) name the code calls
    summary = dict(its=[], reward=0.0)
    try:
        log = _Log()
        raw = ours["raw"]
        mean, std = raw.mean(axis=0), raw.std(axis=0)  # ReplayBuffer.sample(norm_rews=True): whole buffer, ddof 0
        model.prep_training(device="cpu")
        eye = np.eye(u)
        for x in ours["its"]:
            norms.clear()
            for a_i, ag in enumerate(x["agents"]):
                b = ag["batch"]
                rule = (ag["raw_reward"] - mean) / std
                summary["reward"] = max(summary["reward"], float(np.max(np.abs(b.reward - rule))))
                sample = ([t(b.obs[:, a, :dims[a]]) for a in range(n)],
                          [t(b.action[:, a] if continuous else eye[b.action[:, a]]) for a in range(n)],
                          [t(b.reward[:, a]) for a in range(n)],
                          [t(b.next_obs[:, a, :dims[a]]) for a in range(n)],
                          [torch.zeros(len(b.reward), dtype=dtype) for _ in range(n)])
                queue[:] = [] if continuous else [ag["gumbel"]]  # the continuous update draws nothing
                model.update(sample, a_i, logger=log)
                assert not queue
            model.update_all_targets()
            m = x["metrics"]
            ref = dict(critic_loss=[sum(log.v[f"agent{a}/losses/vf_loss"][-1] for a in range(n))],
                       critic_grad_norm=norms[0::2], policy_grad_norm=norms[1::2],
                       policy_loss=[log.v[f"agent{a}/losses/pol_loss"][-1] for a in range(n)])
            summary["its"].append({q: dict(ours=np.atleast_1d(np.asarray(m[q], np.float64)).tolist(), ref=ref[q])
                                   for q in QUANTITIES})
    finally:
        misc.sample_gumbel = saved[0]
        if saved[1] is None:
            del torch.nn.utils.clip_grad_norm
        else:
            torch.nn.utils.clip_grad_norm = saved[1]

    final_ours = _our_weights(ours["final"])
    final_ref = _reference_weights(model, dims, centralised, u, like=final_ours)
    summary["final"] = {g: 0.0 for g in GROUPS}
    n_total = n_off = 0
    moved = []
    for name in final_ours:
        diff = np.abs(final_ref[name].astype(np.float64) - final_ours[name])
        group = name.split("/")[0]
        summary["final"][group] = max(summary["final"][group], float(diff.max()))
        if "stats" not in group:
            n_total += diff.size
            n_off += int(np.sum(diff > 1e-5))
        if group in ("policy", "critic"):
            moved.append(np.mean(np.abs(final_ours[name] - start_ours[name]) > 1e-5))
    summary["off"] = n_off / n_total
    summary["moved"] = float(np.mean(moved))
    return summary


def _check_metrics(summary, tol):
    """``tol[q] = (rtol at iteration 0, rtol later, atol)``."""
    for it, row in enumerate(summary["its"]):
        for q in QUANTITIES:
            first, later, atol = tol[q]
            np.testing.assert_allclose(row[q]["ours"], row[q]["ref"], rtol=first if it == 0 else later, atol=atol,
                                       err_msg=f"{q}, iteration {it}")


def _deviations(summary):
    """``{quantity: largest relative deviation over agents and iterations}`` (for messages)."""
    out = {}
    for q in QUANTITIES:
        a = np.array([row[q]["ours"] for row in summary["its"]])
        b = np.array([row[q]["ref"] for row in summary["its"]])
        out[q] = float(np.max(np.abs(a - b) / np.abs(b)))
    return out


CASES = [("maddpg", False), ("ddpg", False), ("maddpg", True), ("ddpg", True)]
CASE_IDS = ["maddpg", "ddpg", "maddpg-continuous", "ddpg-continuous"]


@pytest.mark.parametrize("method,continuous", CASES, ids=CASE_IDS)
def test_float64_update_iterations_match_the_reference(method, continuous):
    """The tight check: both codes in float64 agree to float64 rounding after N_IT iterations."""
    path = _reference_dir()
    env = dict(os.environ, MADDPG_REFERENCE_DIR=path)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
    args = [method] + (["continuous"] if continuous else [])
    proc = subprocess.run([sys.executable, os.path.abspath(__file__), *args], env=env, cwd=root,
                          capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, f"float64 run failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}"
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    print(method, continuous, "float64: metrics, max relative deviation", _deviations(summary),
          "final values, max absolute difference", summary["final"])
    assert summary["reward"] < 1e-5, summary["reward"]
    _check_metrics(summary, {q: (TOL64["metric"], TOL64["metric"], 0.0) for q in QUANTITIES})
    for group, diff in summary["final"].items():
        assert diff <= TOL64["weight"], (group, diff, summary["final"])
    assert summary["off"] == 0.0
    assert summary["moved"] > 0.5  # the iterations did train: the agreement is not vacuous


@pytest.mark.parametrize("method,continuous", CASES, ids=CASE_IDS)
def test_float32_update_iterations_stay_near_the_reference(method, continuous):
    """The smoke check of the float32 trainer (tolerances: the module docstring)."""
    summary = _run(method, _import_reference(_reference_dir()), x64=False, continuous=continuous)
    print(method, continuous, "float32: metrics, max relative deviation", _deviations(summary),
          "final values, max absolute difference", summary["final"], "fraction > 1e-5", summary["off"])
    assert summary["reward"] < 1e-5, summary["reward"]
    _check_metrics(summary, TOL32)
    for group, diff in summary["final"].items():
        if "stats" in group:  # running statistics: no Adam in between, plain float agreement
            assert diff <= 1e-5, (group, diff)
        else:  # each side N_IT Adam steps of at most 1.004 lr (plus float noise), never more
            assert diff <= 2 * N_IT * LR * 1.004 + 1e-5, (group, diff)
    assert summary["moved"] > 0.5


if __name__ == "__main__":  # the float64 run, in a process of its own: test_reference_maddpg.py METHOD [continuous]
    print(json.dumps(_run(sys.argv[1], _import_reference(os.environ["MADDPG_REFERENCE_DIR"]), x64=True,
                          continuous=sys.argv[2:] == ["continuous"])))
