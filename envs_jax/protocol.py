"""The environment protocol: what the trainer needs from a multi-agent environment.

The paper's three particle scenarios satisfy it (discrete, or continuous with
``continuous=True``), and so does any JaxMARL environment with discrete
actions, and the multi-agent brax tasks, through :mod:`envs_jax.jaxmarl`.  An
environment is an object with

Sizes (static, Python values):
  ``n_agents``: ``A``, at least 2 for the multi-agent methods.
  ``obs_dims``: the true observation size of every agent (``A`` ints).
  ``max_obs_dim``: ``max(obs_dims)``; observations are ``[A, max_obs_dim]``
    float32, each agent's zero-padded beyond its true size.
  ``n_actions``: the number of discrete actions of every agent (``A`` ints,
    may differ).  Actions are integers ``[A]``; an agent with fewer actions
    than ``U = max(n_actions)`` has the top ones masked everywhere.
  Or, for continuous actions (``continuous_actions = True``), ``action_dims``
    instead: the size of every agent's action vector (``A`` ints, may
    differ).  Actions are float32 ``[A, max(action_dims)]`` in ``[-1, 1]``
    (what the policies emit; an environment may accept more); an agent's
    entries beyond its own size are ignored.

Parameters:
  ``default_params``: a ``flax.struct`` pytree with an int field
    ``max_steps`` (the time limit); the trainer calls
    ``default_params.replace(max_steps=episode_length)``.

Pure functions (jittable, vmappable; randomness only from the key):
  ``reset(key, params) -> (obs [A, D], state)``; ``state.t`` (int) counts the
    steps of the running episode (0 after a reset).
  ``step(key, state, actions [A], params) -> (obs, state, reward [A], done
    [A], info)``: one step, never resetting, ``state.t`` one higher.
    ``reward`` float32 per agent.  ``done`` bool, the same for every agent:
    the episode reached a terminal state (its value is not bootstrapped).
    The time limit is not a ``done``: :class:`envs_jax.base.TimeLimit` ends
    the episode at ``t >= max_steps`` as a truncation (bootstrapped from the
    true final observation, as the reference does).

Optional capabilities (class or instance attributes; absent means ``False``):
  ``ends_early``: ``done`` may be true before the time limit.  Without it the
    trainer ignores ``done`` and keeps the fixed-length layout (one episode
    per rollout and episode batch; the paper's tasks keep their numbers).
  ``has_avail_actions`` with ``avail_actions(state) -> bool [A, U]``: the
    actions available on the observation of ``state`` (SMAX's attack
    actions need a living enemy in range).  No method ever takes or gives
    probability to an unavailable action; every agent must always have one.
  ``reports_win``: ``info["won"]`` (bool scalar) says whether the episode
    ending at this step was won; the trainer logs the win rate.

:func:`check_env` checks all of this when a trainer is built and raises a
one-line ``ValueError`` naming what is missing or of the wrong shape.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class Capabilities(NamedTuple):
    """The optional capabilities of an environment (absent attributes mean ``False``)."""

    ends_early: bool
    avail_actions: bool
    reports_win: bool


def capabilities(env) -> Capabilities:
    """``env``'s :class:`Capabilities`: ``ends_early``, ``has_avail_actions``, ``reports_win``."""
    return Capabilities(ends_early=bool(getattr(env, "ends_early", False)),
                        avail_actions=bool(getattr(env, "has_avail_actions", False)),
                        reports_win=bool(getattr(env, "reports_win", False)))


def is_continuous(env) -> bool:
    """Whether ``env`` takes action vectors (``continuous_actions``) rather than integers."""
    return bool(getattr(env, "continuous_actions", False))


def action_sizes(env) -> tuple[int, ...]:
    """Every agent's number of discrete actions, or the size of its action vector when continuous."""
    return tuple(env.action_dims) if is_continuous(env) else tuple(env.n_actions)


def _count(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"environment protocol: {name} must be an int, got {value!r}")
    return int(value)


def check_env(env, label: str = "environment") -> None:
    """Raises a one-line ``ValueError`` where ``env`` breaks the protocol (see the module docstring).

    ``label`` names the environment in the message.  Shapes are checked by
    tracing ``reset`` and ``step`` with :func:`jax.eval_shape` (no compute).
    """
    def fail(what: str):
        raise ValueError(f"{label} does not follow the environment protocol (envs_jax.protocol): {what}")

    continuous = is_continuous(env)
    sizes = "action_dims" if continuous else "n_actions"
    for attr in ("n_agents", "obs_dims", sizes, "default_params", "reset", "step"):
        if not hasattr(env, attr):
            fail(f"it has no {attr!r}")
    n = _count("n_agents", env.n_agents)
    obs_dims, n_actions = tuple(env.obs_dims), action_sizes(env)
    if len(obs_dims) != n:
        fail(f"obs_dims has {len(obs_dims)} entries for {n} agents")
    if len(n_actions) != n:
        fail(f"{sizes} has {len(n_actions)} entries for {n} agents")
    for i, (d, u) in enumerate(zip(obs_dims, n_actions)):
        if _count(f"obs_dims[{i}]", d) < 1:
            fail(f"agent {i} has observation size {d}")
        if _count(f"{sizes}[{i}]", u) < 1:
            fail(f"agent {i} has {u} {'action entries' if continuous else 'actions'}")
    width, u_max = max(obs_dims), max(n_actions)
    if getattr(env, "max_obs_dim", width) != width:
        fail(f"max_obs_dim is {env.max_obs_dim}, max(obs_dims) is {width}")
    if not hasattr(env.default_params, "max_steps") or not hasattr(env.default_params, "replace"):
        fail("default_params has no max_steps field (a flax.struct with max_steps)")
    can = capabilities(env)
    has_avail = can.avail_actions
    if continuous and has_avail:
        fail("continuous actions cannot have available-action masks (has_avail_actions)")
    if has_avail and not callable(getattr(env, "avail_actions", None)):
        fail("has_avail_actions is set but there is no avail_actions(state)")

    key = jax.random.PRNGKey(0)
    params = env.default_params
    try:
        obs, state = jax.eval_shape(env.reset, key, params)
    except Exception as e:  # noqa: BLE001 - reported in one line
        fail(f"reset(key, params) failed: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}")
    if tuple(obs.shape) != (n, width) or not jnp.issubdtype(obs.dtype, jnp.floating):
        fail(f"reset returns observations {obs.dtype}{list(obs.shape)}, expected float [{n}, {width}]")
    if not hasattr(state, "t"):
        fail("its state has no step counter t")
    if continuous:
        actions = jax.ShapeDtypeStruct((n, u_max), jnp.float32)
    else:
        actions = jax.ShapeDtypeStruct((n,), jnp.int32)
    try:
        out = jax.eval_shape(env.step, key, state, actions, params)
    except Exception as e:  # noqa: BLE001
        fail(f"step(key, state, actions {list(actions.shape)}, params) failed: {type(e).__name__}: "
             f"{str(e).splitlines()[0] if str(e) else ''}")
    if not isinstance(out, tuple) or len(out) != 5:
        fail("step must return (obs, state, reward, done, info)")
    obs2, _, reward, done, info = out
    if tuple(obs2.shape) != (n, width):
        fail(f"step returns observations {list(obs2.shape)}, expected [{n}, {width}]")
    if tuple(reward.shape) != (n,):
        fail(f"step returns rewards {list(reward.shape)}, expected per agent [{n}]")
    if tuple(done.shape) != (n,) or done.dtype != jnp.bool_:
        fail(f"step returns done {done.dtype}{list(done.shape)}, expected bool [{n}]")
    if not isinstance(info, dict):
        fail(f"step returns info of type {type(info).__name__}, expected a dict")
    if can.reports_win and "won" not in info:
        fail("reports_win is set but step's info has no 'won'")
    if has_avail:
        avail = jax.eval_shape(env.avail_actions, state)
        if tuple(avail.shape) != (n, u_max) or avail.dtype != jnp.bool_:
            fail(f"avail_actions returns {avail.dtype}{list(avail.shape)}, expected bool [{n}, {u_max}]")


def action_mask(n_actions) -> np.ndarray:
    """``[A, U]`` bool: agent ``i``'s first ``n_actions[i]`` of ``U = max(n_actions)`` actions."""
    n_actions = np.asarray(n_actions)
    return np.arange(n_actions.max())[None, :] < n_actions[:, None]
