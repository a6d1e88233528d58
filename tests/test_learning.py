"""Learning check (slow, not in the default suite): ``python -m pytest -m slow``.

Rover-Tower with the reference schedule and defaults, 2,880 episodes, 2 seeds
in one vmapped program: the mean episode reward over episodes 2,401-2,880
must average at least 10 over the seeds (the original implementation: 10.6
and 12.1; a random policy: about -11).  About 15-25 minutes on 2 CPU cores.
A pass is not guaranteed even for the original code: see the seed statistics
in ``experiments/learning_check.py``.
"""
import numpy as np
import pytest

from experiments.learning_check import run, window_means


@pytest.mark.slow
def test_rover_tower_learns_like_the_reference():
    returns, seconds, config = run(n_episodes=2880, n_seeds=2, seed=0)
    windows = window_means(returns, config.n_rollouts)
    print({k: np.round(v, 2).tolist() for k, v in windows.items()}, f"{seconds:.0f}s")
    assert np.mean(windows["1-480"]) < 0  # it starts out bad...
    assert np.mean(windows["2401-2880"]) >= 10.0  # ...and ends as good as the original
