"""Continuous-action policies: the squashed Gaussian of the soft actor-critic methods, and OU exploration.

Actions are float ``[..., A, U]`` with ``U = max(action_dims)``; agent ``i``
owns its first ``action_dims[i]`` entries and the rest are padding, zero in
every action this module returns and excluded from every log-probability
(:func:`entry_mask`).  Environments take actions in ``[-1, 1]``.

**Squashed (tanh) Gaussian** (:class:`TanhGaussian`): the policy network
emits ``2 U`` numbers per agent, ``loc`` then a raw scale; the pre-tanh
action is ``u = loc + std * eps`` with ``std = softplus(raw) + min_std`` and
``eps ~ N(0, 1)``, the action ``a = tanh(u)``.  Sampling, the per-entry
Gaussian log-density and the tanh log-Jacobian ``2 (log 2 - u -
softplus(-2u))`` (``log(1 - tanh(u)^2)``, stable for large ``|u|``) are brax's
(``brax.training.distribution.NormalTanhDistribution``, its ``create_dist``
and ``TanhBijector``); the one thing done here rather than by brax's own
``log_prob`` is the sum over entries, which brax takes over the whole last
axis and which must skip an agent's padding.  ``log pi(a) = sum_d [log N(u_d;
loc_d, std_d) - log(1 - tanh(u_d)^2)]`` over the agent's own entries.  As in
brax's SAC, log-probabilities are only ever taken of fresh pre-tanh samples
(never ``arctanh`` of a stored action, which is unstable at +-1), and the
sample is reparameterised: its gradient flows to ``loc`` and ``std``.

**Ornstein-Uhlenbeck exploration** (:func:`ou_step`, :func:`noise_scale`),
as ``maddpg-pytorch``'s continuous mode has it (``utils/noise.py``,
``main.py``): per agent a state ``x`` reset to ``mu = 0`` at every episode
start, advanced once per step by ``x += theta (mu - x) + sigma N(0, 1)``
(theta 0.15, sigma 0.2), and the exploring action ``clip(pi(o) + scale * x,
-1, 1)`` with ``scale = final + (init - final) * max(0, n_explore - episode)
/ n_explore`` (0.3 to 0 over 25,000 episodes in the code).  The code keeps
one OU process per agent shared by its parallel environments (it adds a
``(dim,)`` noise to an ``(n_threads, dim)`` action); here every rollout has
its own, the natural choice when rollouts are an array axis, so rollouts
explore independently.
"""
from __future__ import annotations

from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from maac_jax.networks import Policies

MIN_STD = 1e-3  # brax's default floor on the Gaussian's standard deviation
OU_THETA = 0.15
OU_SIGMA = 0.2


def entry_mask(action_dims: Sequence[int]) -> np.ndarray:
    """``[A, U]`` float32, 1 on each agent's own action entries (``U = max(action_dims)``)."""
    dims = np.asarray(action_dims)
    return (np.arange(dims.max())[None, :] < dims[:, None]).astype(np.float32)


class TanhSample(NamedTuple):
    """A draw of the squashed Gaussian: ``action = tanh(pre_tanh) * mask``, ``log_prob [..., A]``."""

    action: jax.Array
    pre_tanh: jax.Array
    log_prob: jax.Array


class TanhGaussian:
    """The squashed Gaussian over agents with per-agent action sizes (see the module docstring).

    ``params [..., A, 2 U]``: ``loc`` (first ``U``) and the raw scale (last ``U``).
    """

    def __init__(self, action_dims: Sequence[int], min_std: float = MIN_STD, max_std=None):
        # brax (and, through it, mujoco) is imported only by a run with continuous actions
        from brax.training.distribution import NormalTanhDistribution, TanhBijector

        self.action_dims = tuple(int(d) for d in action_dims)
        self.size = max(self.action_dims)
        self.mask = entry_mask(self.action_dims)
        self.dist = NormalTanhDistribution(event_size=self.size, min_std=min_std)
        self.bijector = TanhBijector()
        self.min_std, self.max_std = min_std, max_std

    @property
    def param_size(self) -> int:
        return self.dist.param_size

    def bounded(self, params):
        """``params`` with the raw scales clipped so that ``std = softplus(raw) + min_std <= max_std`` (brax's
        ``create_dist`` then makes the scale; no gradient past the bound, as SAC's clamp of ``log std``).
        ``max_std`` may be traced (a sweep) and infinite (no bound)."""
        if self.max_std is None:
            return params
        room = jnp.maximum(jnp.asarray(self.max_std, params.dtype) - self.min_std, 1e-6)
        top = jnp.where(jnp.isinf(room), jnp.inf, room + jnp.log(-jnp.expm1(-room)))  # softplus^-1(room)
        loc, raw = jnp.split(params, 2, axis=-1)
        return jnp.concatenate([loc, jnp.minimum(raw, top)], axis=-1)

    def loc_std(self, params):
        """``(loc, std)``, each ``[..., A, U]``."""
        d = self.dist.create_dist(self.bounded(params))
        return d.loc, d.scale

    def log_prob(self, params, pre_tanh):
        """``log pi(tanh(pre_tanh))`` ``[..., A]``, each agent over its own entries."""
        d = self.dist.create_dist(self.bounded(params))
        per_entry = d.log_prob(pre_tanh) - self.bijector.forward_log_det_jacobian(pre_tanh)
        return jnp.sum(per_entry * jnp.asarray(self.mask, per_entry.dtype), axis=-1)

    def sample(self, params, key) -> TanhSample:
        """A reparameterised draw for every leading index and agent, with its log-probability."""
        u = self.dist.sample_no_postprocessing(self.bounded(params), key)
        mask = jnp.asarray(self.mask, u.dtype)
        u = u * mask  # padding: u = 0, tanh(0) = 0; excluded from log_prob anyway
        return TanhSample(action=self.dist.postprocess(u) * mask, pre_tanh=u, log_prob=self.log_prob(params, u))

    def mode(self, params):
        """The greedy action ``tanh(loc)`` (zero padding)."""
        return self.dist.mode(params) * jnp.asarray(self.mask, params.dtype)

    def entropy_target(self, scale=1.0):
        """``[A]``: ``-scale`` times each agent's action size (the SAC paper's target at 1, brax's SAC's at 0.5)."""
        return -scale * jnp.asarray(self.action_dims, jnp.float32)


def gaussian_policies(obs_dims: Sequence[int], action_dims: Sequence[int], hidden_dim: int = 128) -> Policies:
    """All agents' squashed-Gaussian policies: MAAC's policy network (:class:`~maac_jax.networks.Policies`:
    BN -> hidden -> LReLU -> hidden -> LReLU) with a ``2 U`` head, :class:`TanhGaussian`'s parameters.

    Call with ``obs [B, A, D]`` and ``train``; returns ``[B, A, 2 U]``.
    """
    return Policies(obs_dims=tuple(obs_dims), n_actions=2 * max(action_dims), hidden_dim=hidden_dim)


# ------------------------------------------------------------- OU exploration
def ou_reset(shape, dtype=jnp.float32) -> jax.Array:
    """The OU state at an episode start: ``mu = 0``."""
    return jnp.zeros(shape, dtype)


def ou_step(x, key, theta: float = OU_THETA, sigma: float = OU_SIGMA, mu: float = 0.0,
            shared: bool = False) -> jax.Array:
    """One OU step of every entry of ``x [R, ...]``: ``x + theta (mu - x) + sigma N(0, 1)``; ``shared``: one
    draw ``[...]`` for all ``R`` rows (one process per agent driving every rollout, as ``maddpg-pytorch``'s
    ``main.py`` adds its agent's noise vector to every thread's action)."""
    draw = jax.random.normal(key, x.shape[1:] if shared else x.shape, x.dtype)
    return x + theta * (mu - x) + sigma * draw


def noise_scale(episode, n_explore: int, init: float = 0.3, final: float = 0.0):
    """The annealed noise scale of episode ``episode`` (0-based; jittable), ``maddpg-pytorch``'s ``main.py``."""
    remaining = jnp.maximum(0, n_explore - episode) / n_explore
    return final + (init - final) * remaining


def explore(action, x, scale, mask=None):
    """The exploring action ``clip(action + scale * x, -1, 1)`` (with ``mask [A, U]``: zero padding)."""
    out = jnp.clip(action + scale * x, -1.0, 1.0)
    return out if mask is None else out * jnp.asarray(mask, action.dtype)


# How actions enter a critic (the methods' ``critic_action_norm``).
ACTION_NORMS = ("auto", "batch", "none")


def check_action_norm(config) -> None:
    """``ValueError`` unless ``config.critic_action_norm`` is one of :data:`ACTION_NORMS`."""
    if config.critic_action_norm not in ACTION_NORMS:
        raise ValueError(f"critic_action_norm must be one of {', '.join(ACTION_NORMS)}, "
                         f"got {config.critic_action_norm!r}")


def normalises_actions(config, continuous: bool) -> bool:
    """Whether the critics of ``config`` (a method config with ``critic_action_norm``) normalise the actions with
    the batch's statistics: ``batch``, or ``auto`` with discrete actions.  ``none`` with discrete actions is
    refused: the one-hot actions keep the reference codes' batch norm."""
    norm = config.critic_action_norm
    if norm == "none" and not continuous:
        raise ValueError("critic_action_norm 'none' is for continuous actions (a batch-wide shift of an agent's "
                         "actions must reach its Q); discrete one-hot actions keep the batch norm of the reference "
                         "codes ('auto' or 'batch')")
    return norm == "batch" or (norm == "auto" and not continuous)
