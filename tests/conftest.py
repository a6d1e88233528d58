"""Shared fixtures and helpers of the environment tests.

Compiling dominates the run time of these tests, so:

- every jitted function is built once per session and per environment
  configuration (:class:`JitCache`) and shared by all test modules;
- ``params`` (:class:`envs_jax.WorldParams`) is passed to jitted functions
  as an argument, never closed over, so different ``max_steps`` reuse one
  compilation;
- hand-built tests at the default sizes call the *unjitted* functions: their
  per-operation compilations are paid once per session anyway by the
  required plain-Python-loop comparison, and reused afterwards;
- results are turned into numpy before indexing (indexing a jax array
  eagerly compiles a slicing operation for every distinct index).

The suite compiles with the XLA flags of ``tests/xla_flags.py`` (LLVM
optimisation level 0, the older CPU fusion emitters), added to ``XLA_FLAGS``
here, before JAX starts, and so inherited by the pytest-xdist workers and the
tests' subprocesses: these tiny programs spend far more time compiling than
running.  That module says what each flag saves and how to run the suite on
the optimised build.
"""
from __future__ import annotations

import os

from xla_flags import use_suite_flags

use_suite_flags()

import functools
import json
import signal

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_jax
from envs_jax import TimeLimit


def pytest_configure(config):
    """One persistent XLA compilation cache per test session, shared by the pytest-xdist workers.

    The workers (``-n 2`` in ``pyproject.toml``) each compile what their tests need; many tests
    build the same tiny programs (``tests/test_methods.py``'s configurations are reused by the
    experiment tests), so a program compiled by one worker is read from disk by the other.  The
    cache is keyed by the program, JAX version and flags, so it cannot change a result.
    """
    import tempfile

    run_id = getattr(config, "workerinput", {}).get("testrunuid") or f"pid{os.getpid()}"
    path = os.path.join(tempfile.gettempdir(), f"maac-jax-test-xla-cache-{run_id}")
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


# The files that take longest (seconds of one worker, measured with --durations on a 2-core box), first:
# pytest-xdist's ``--dist loadfile`` hands files to the workers in collection order, so starting with the
# long ones keeps both workers busy to the end instead of leaving one to finish a long file alone.
LONGEST_FIRST = ("test_methods.py", "test_sweep.py", "test_signals.py", "test_env_protocol.py",
                 "test_experiments.py", "test_maddpg_update.py", "test_divergence.py", "test_methods_host.py",
                 "test_maddpg.py", "test_paper_experiments.py", "test_sharding.py", "test_pinned_runs.py")


def pytest_terminal_summary(terminalreporter):
    """One line: how the pinned runs were compared on this machine (bit for bit on the recording's, else to
    the tolerance, and why), from ``tests/pinned_runs.py``."""
    from pinned_runs import DATA, comparison

    methods = json.loads((DATA / "machine.json").read_text())
    for line in dict.fromkeys(comparison(m)[1] for m in methods):  # one line unless the records' machines differ
        terminalreporter.write_line(line)


def pytest_collection_modifyitems(session, config, items):
    """Orders the test files as :data:`LONGEST_FIRST`, then the rest in their usual order (only the order
    of the files changes; the tests within a file keep theirs)."""
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items[:] = sorted(items, key=lambda item: rank.get(item.path.name, len(rank)))


def _rollout(tl, params, reset_key, step_keys, actions):
    """One TimeLimit episode stream under ``lax.scan``: ``(obs0, per-step outputs)``."""
    obs0, state = tl.reset(reset_key, params)

    def body(s, x):
        k, a = x
        obs, s, r, d, info = tl.step(k, s, a, params)
        return s, (obs, r, d, info["next_obs"], info["truncated"], info["episode_return"], s)

    _, out = jax.lax.scan(body, state, (step_keys, actions))
    return obs0, out


def _all_entry_points(env, tl, params, k_reset, k_step, actions):
    """reset, step, TimeLimit reset and TimeLimit step in one program."""
    obs, state = env.reset(k_reset, params)
    stepped = env.step(k_step, state, actions, params)
    tobs, tstate = tl.reset(k_reset, params)
    tstepped = tl.step(k_step, tstate, actions, params)
    return (obs, state), stepped, (tobs, tstate), tstepped


class Compiled:
    """One environment configuration and its jitted entry points (compiled lazily on first call)."""

    def __init__(self, env):
        self.env = env
        self.tl = TimeLimit(env)
        self.reset = jax.jit(env.reset)
        self.step = jax.jit(env.step)
        self.tl_reset = jax.jit(self.tl.reset)
        self.tl_step = jax.jit(self.tl.step)
        # rollout(params, reset_keys [B], step_keys [B, T], actions [B, T, A])
        self.rollout = jax.jit(jax.vmap(functools.partial(_rollout, self.tl), in_axes=(None, 0, 0, 0)))
        self.all_entry_points = jax.jit(functools.partial(_all_entry_points, env, self.tl))


class JitCache:
    def __init__(self):
        self._cache: dict = {}

    def __call__(self, name: str, **sizes) -> Compiled:
        # Scenarios compare equal by their sizes, so make("ctc", n_agents=8)
        # shares the compiled functions of make("ctc").
        env = envs_jax.make(name, **sizes)
        if env not in self._cache:
            self._cache[env] = Compiled(env)
        return self._cache[env]


@pytest.fixture
def signals_as_at_a_terminal():
    """Ctrl-C and SIGTERM with their usual handling in this process (and so in the processes it
    starts) for the test's duration.

    A suite started in the background (``nohup pytest &``, ``&`` in a script) inherits SIGINT
    ignored, and :func:`maac_jax.stopping.stop_on_signals` keeps a signal the process was started to
    ignore ignored (tested in test_experiments.py); the tests that send signals are about the other
    case, so they restore it here.
    """
    usual = {signal.SIGINT: signal.default_int_handler, signal.SIGTERM: signal.SIG_DFL}
    ignored = [s for s in usual if signal.getsignal(s) is signal.SIG_IGN]
    for s in ignored:
        signal.signal(s, usual[s])
    try:
        yield
    finally:
        for s in ignored:
            signal.signal(s, signal.SIG_IGN)


@pytest.fixture(scope="session")
def jitted() -> JitCache:
    """``jitted("ctc", **sizes)`` -> :class:`Compiled`, cached for the whole session."""
    return JitCache()


def f32(x) -> jax.Array:
    """A float32 device array (hand-built states must match reset's dtypes)."""
    return jnp.asarray(np.asarray(x, dtype=np.float32))


def i32(x) -> jax.Array:
    return jnp.asarray(np.asarray(x, dtype=np.int32))


def to_numpy(tree):
    return jax.tree.map(np.asarray, tree)


N_ROLLOUTS, N_STEPS = 12, 10


def rollout_inputs(n_agents: int, seed: int):
    """``(reset_keys [12], step_keys [12, 10], actions [12, 10, A])`` as numpy."""
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(seed), 3)
    reset_keys = jax.random.split(k1, N_ROLLOUTS)
    step_keys = jax.random.split(k2, N_ROLLOUTS * N_STEPS).reshape(N_ROLLOUTS, N_STEPS, -1)
    actions = jax.random.randint(k3, (N_ROLLOUTS, N_STEPS, n_agents), 0, 5, jnp.int32)
    return to_numpy((reset_keys, step_keys, actions))
