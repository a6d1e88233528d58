"""The original PyTorch MAAC timed on our shapes, in the same process (opt-in).

Needs PyTorch and a clone of the authors' code, the setup of the reference
test::

    pip install torch==2.13.0
    git clone https://github.com/shariqiqbal2810/MAAC /path/to/MAAC
    MAAC_REFERENCE_DIR=/path/to/MAAC python -m benchmarks.train_throughput

:func:`measure_original` builds the code's ``AttentionSAC`` and
``ReplayBuffer`` with a task's observation sizes, actions and the code's
``main.py`` defaults (hidden 128, 4 heads, batch 1024, 4 iterations per update
round, an update round every 100 steps over 12 rollouts), fills the buffer
with random transitions, and times:

- an update iteration: ``replay_buffer.sample``, ``update_critic``,
  ``update_policies``, ``update_all_targets``, as its ``main.py`` runs them;
- a 12-episode batch: ``main.py``'s inner loop over ``episode_length`` steps
  (observations to tensors, ``model.step(explore=True)``, actions to numpy,
  ``replay_buffer.push``, the update rounds), with its environment's step
  replaced by random arrays of the right shapes.  The environment itself
  (``multiagent-particle-envs`` behind 12 ``SubprocVecEnv`` processes) is not
  included, so the batch time is a lower bound of the original's.

Nothing of the authors' code is in this repository; it is imported from the
clone at run time.
"""
from __future__ import annotations

import os
import sys
import time
from typing import Sequence

import numpy as np

REFERENCE_ENV = "MAAC_REFERENCE_DIR"


def reference_dir() -> str | None:
    """The clone named by ``MAAC_REFERENCE_DIR`` when it and PyTorch are usable, else ``None``."""
    path = os.environ.get(REFERENCE_ENV)
    if not path or not os.path.isfile(os.path.join(path, "algorithms", "attention_sac.py")):
        return None
    try:
        import torch  # noqa: F401
    except ImportError:
        return None
    return path


def why_not() -> str:
    """One line saying what is missing for the side-by-side timing."""
    path = os.environ.get(REFERENCE_ENV)
    if not path:
        return f"{REFERENCE_ENV} is not set"
    if not os.path.isfile(os.path.join(path, "algorithms", "attention_sac.py")):
        return f"{REFERENCE_ENV}={path} has no algorithms/attention_sac.py"
    return "PyTorch is not installed (pip install torch==2.13.0)"


class _NullLogger:
    """Takes the code's ``logger.add_scalar(s)`` calls (its ``main.py`` passes a SummaryWriter)."""

    def add_scalar(self, *args, **kwargs):
        pass

    add_scalars = add_scalar


def _import(path: str):
    sys.path.insert(0, path)
    try:
        from algorithms.attention_sac import AttentionSAC
        from utils.buffer import ReplayBuffer
    finally:
        sys.path.remove(path)
    return AttentionSAC, ReplayBuffer


def measure_original(path: str, obs_dims: Sequence[int], n_actions: int, episode_length: int, iters: int = 5,
                     reps: int = 2, batches: int = 1, n_rollouts: int = 12, batch_size: int = 1024,
                     num_updates: int = 4, steps_per_update: int = 100, seed: int = 0) -> dict:
    """Seconds per update iteration and per 12-episode batch of the original code (see the module
    docstring); ``iter_s`` is the best of ``reps`` means over ``iters`` iterations."""
    import torch

    AttentionSAC, ReplayBuffer = _import(path)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    n = len(obs_dims)
    model = AttentionSAC([{"num_in_pol": d, "num_out_pol": n_actions} for d in obs_dims],
                         [(d, n_actions) for d in obs_dims], gamma=0.99, tau=0.001, pi_lr=0.001, q_lr=0.001,
                         reward_scale=100.0, pol_hidden_dim=128, critic_hidden_dim=128, attend_heads=4)
    buffer = ReplayBuffer(int(1e6), n, list(obs_dims), [n_actions] * n)

    def env_obs():  # what the code's SubprocVecEnv returns: [R, A] object array of per-agent vectors
        obs = np.empty((n_rollouts, n), dtype=object)
        for r in range(n_rollouts):
            for a, d in enumerate(obs_dims):
                obs[r, a] = rng.standard_normal(d).astype(np.float32)
        return obs

    def push_random():
        acts = [np.eye(n_actions, dtype=np.float32)[rng.integers(0, n_actions, n_rollouts)] for _ in range(n)]
        buffer.push(env_obs(), acts, rng.standard_normal((n_rollouts, n)), env_obs(), np.zeros((n_rollouts, n)))

    while len(buffer) < batch_size:
        push_random()

    logger = _NullLogger()

    def iteration():
        sample = buffer.sample(batch_size, to_gpu=False)
        model.update_critic(sample, logger=logger)
        model.update_policies(sample, logger=logger)
        model.update_all_targets()

    model.prep_training(device="cpu")
    iteration()  # warm-up
    per_iter = []
    for _ in range(reps):
        t = time.perf_counter()
        for _ in range(iters):
            iteration()
        per_iter.append((time.perf_counter() - t) / iters)

    def batch():  # main.py's loop body for one batch of n_rollouts episodes (environment stubbed)
        steps = 0
        obs = env_obs()
        model.prep_rollouts(device="cpu")
        for _ in range(episode_length):
            torch_obs = [torch.tensor(np.vstack(obs[:, i]), dtype=torch.float32) for i in range(n)]
            agent_actions = [ac.data.numpy() for ac in model.step(torch_obs, explore=True)]
            next_obs, rewards, dones = env_obs(), rng.standard_normal((n_rollouts, n)), np.zeros((n_rollouts, n))
            buffer.push(obs, agent_actions, rewards, next_obs, dones)
            obs = next_obs
            steps += n_rollouts
            if len(buffer) >= batch_size and steps % steps_per_update < n_rollouts:
                model.prep_training(device="cpu")
                for _ in range(num_updates):
                    iteration()
                model.prep_rollouts(device="cpu")

    per_batch = []
    for _ in range(batches):
        t = time.perf_counter()
        batch()
        per_batch.append(time.perf_counter() - t)
    return dict(iter_s=min(per_iter), batch_s=min(per_batch) if per_batch else float("nan"), torch=torch.__version__,
                threads=torch.get_num_threads())
