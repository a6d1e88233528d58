"""Parameter counts, and the baselines' critic sizes that match MAAC's.

The paper keeps every method's parameter count approximately equal to
MAAC's.  Every method's policies have ``pol_hidden_dim`` hidden units (MAAC's
128 by default; MADDPG/DDPG's policies are maddpg-pytorch's MLPs, which add
the input batch norm's affine parameters), so a baseline whose
``critic_hidden_dim`` is 0 gets the critic hidden size ``h`` whose total
count (policies + critic, all agents, trainable parameters only) is closest
to MAAC's with the same ``pol_hidden_dim`` and MAAC's default critic (hidden
128, 4 heads) on the same task.  Each critic's count is a polynomial of degree two
in ``h`` (dense layers ``h x h`` plus terms linear in ``h``), so three
evaluations give it exactly; the nearest integer solution is then checked
against its neighbours.
"""
from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from envs_jax.protocol import is_continuous
from maac_jax.buffer import Batch
from maac_jax.environment import check_action_space, make_env
from maac_jax.methods import get_method
from maac_jax.methods.base import learner_param_counts
from maac_jax.methods.maac import MAACConfig

MAAC_CRITIC_HIDDEN = 128
MAAC_ATTEND_HEADS = 4


def param_counts(config, env) -> dict[str, int]:
    """Trainable parameter counts per network (policy, critic) of ``config``'s method on ``env``."""
    return learner_param_counts(get_method(config.method.name).build(config, env))


def _maac_reference(config):
    return config.replace(method=MAACConfig(pol_hidden_dim=config.method.pol_hidden_dim,
                                            critic_hidden_dim=MAAC_CRITIC_HIDDEN, attend_heads=MAAC_ATTEND_HEADS))


@functools.lru_cache(maxsize=64)
def _matched(config) -> int:
    env = make_env(config)
    if is_continuous(env) and not MAACConfig.continuous_actions:
        raise ValueError(f"critic_hidden_dim 0 matches {config.method.name}'s critic to MAAC's parameter count, "
                         f"but MAAC has no continuous version to count on {config.env} yet: give critic_hidden_dim "
                         "(--critic-hidden-dim; maddpg-pytorch's is 64)")
    target = sum(param_counts(_maac_reference(config), env).values())

    def total(h):
        return sum(param_counts(config.replace(method=config.method.replace(critic_hidden_dim=h)), env).values())

    h1, h2, h3 = 16, 32, 64
    c1, c2, c3 = total(h1), total(h2), total(h3)
    # c(h) = a h^2 + b h + c, from three points.
    a = ((c3 - c2) / (h3 - h2) - (c2 - c1) / (h2 - h1)) / (h3 - h1)
    b = (c2 - c1) / (h2 - h1) - a * (h1 + h2)
    c = c1 - a * h1 * h1 - b * h1
    c -= target
    if a > 0:
        h = (-b + math.sqrt(max(b * b - 4 * a * c, 0.0))) / (2 * a)
    else:
        h = -c / b
    best = max(1, round(h))
    candidates = {max(1, best + d) for d in (-1, 0, 1)}
    return min(candidates, key=lambda x: (abs(total(x) - target), x))


def matched_critic_hidden(config) -> int:
    """The critic hidden size of ``config``'s method that matches MAAC's parameter count on its task."""
    return _matched(config.replace(method=config.method.replace(critic_hidden_dim=0)))


def resolve_sizes(config):
    """``config`` with an automatic (0) ``critic_hidden_dim`` replaced by the matched size (else itself)."""
    m = config.method
    if m.auto_critic_hidden and m.critic_hidden_dim == 0:
        check_action_space(config, make_env(config))  # before any sizing reads the action counts
        return config.replace(method=m.replace(critic_hidden_dim=matched_critic_hidden(config)))
    return config


class _RandomData:
    """A stand-in for :class:`~maac_jax.methods.base.Data`: random transitions, padded entries zero."""

    def __init__(self, env, n_rollouts: int, key):
        self.env, self.n_rollouts, self.key = env, n_rollouts, key
        self.step_index = 0  # an on-policy method's schedule reads it; which weights move does not depend on it

    def _batch(self, lead: tuple) -> Batch:
        env = self.env
        k_obs, k_next, k_act, k_rew = jax.random.split(self.key, 4)
        mask = jnp.asarray(np.arange(env.max_obs_dim)[None, :] < np.asarray(env.obs_dims)[:, None], jnp.float32)
        shape = lead + (env.n_agents, env.max_obs_dim)
        return Batch(obs=jax.random.normal(k_obs, shape) * mask, next_obs=jax.random.normal(k_next, shape) * mask,
                     action=jax.random.randint(k_act, lead + (env.n_agents,), 0, min(env.n_actions), jnp.int32),
                     reward=jax.random.normal(k_rew, lead + (env.n_agents,)))

    def sample(self, key, batch_size: int) -> Batch:
        return self._batch((batch_size,))

    def last_steps(self, n: int) -> Batch:
        return self._batch((n, self.n_rollouts))


def effective_param_counts(config, env) -> dict[str, int]:
    """Trainable parameters per network without those that never train: the weights that start at zero
    and that an update iteration on random transitions leaves at zero (the ones reading padded
    observation entries, whose inputs and so gradients are always zero; see ``docs/methods.md``)."""
    if "batch_size" not in config.method.ignored_shared:  # which weights move does not depend on it
        config = config.replace(batch_size=min(config.batch_size, 64))
    learner = get_method(config.method.name).build(config, env)
    state = learner.init(jax.random.PRNGKey(0), jax.random.PRNGKey(1))
    data = _RandomData(env, config.n_rollouts, jax.random.PRNGKey(2))
    new, _ = jax.jit(lambda s: learner.update_iteration(s, data, jax.random.PRNGKey(3)))(state)
    before, after = learner.parameters(state), learner.parameters(new)

    def stuck(a, b):
        a, b = np.asarray(a), np.asarray(b)
        return int(np.sum((a == 0) & (b == 0)))

    return {name: int(sum(np.size(x) for x in jax.tree.leaves(before[name])))
            - sum(stuck(a, b) for a, b in zip(jax.tree.leaves(before[name]), jax.tree.leaves(after[name])))
            for name in before}
