"""An eighth method added as one file and one registry line, without editing any shared file.

``tests/eighth/iql.py`` is independent Q-learning: one network and one
optimiser per run, no policies, epsilon-greedy acting, its own config and
state.  Registered here with one ``register`` line (and removed afterwards),
it trains through the shared trainer, the host loop (checkpoints, resume)
and the generated command line like the seven methods of the paper.
"""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from eighth.iql import SPEC, IQLConfig
from experiments import rover_tower
from experiments.common import main as train_main
from maac_jax import default_config, get_method
from maac_jax.methods import METHODS, register
from maac_jax.runner import Run, RunOptions

TINY = dict(env_kwargs={"n_pairs": 2, "n_landmarks": 3}, n_rollouts=3, episode_length=5, buffer_size=120,
            batch_size=16, steps_per_update=6, num_updates=2, hidden_dim=16)


@pytest.fixture(scope="module", autouse=True)
def registered():
    register(SPEC)  # the one registry line
    yield
    METHODS.pop(SPEC.name)


def test_the_eighth_method_trains_checkpoints_and_resumes_through_the_host_loop(tmp_path):
    config = default_config("rover_tower", method="iql", **TINY)
    assert isinstance(config.method, IQLConfig) and config.method.hidden_dim == 16 and config.num_updates == 2
    options = RunOptions(n_episodes=12, n_seeds=2, chunk_batches=1, checkpoint_every=2, progress=False, plot=False)
    run = Run.create(config, options, tmp_path / "run")
    run.train()
    assert run.batches_done == 4 and set(vars(run.state.learner)) >= {"q_params", "target_q_params", "opt"}
    with open(tmp_path / "run" / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 8 and "td_loss" in rows[0]
    updated = [float(r["td_loss"]) for r in rows if int(r["updates_in_batch"]) > 0]
    assert updated and all(np.isfinite(updated))
    assert json.loads((tmp_path / "run" / "config.json").read_text())["config"]["method"]["name"] == "iql"
    resumed = Run.resume(tmp_path / "run", dict(n_episodes=18))
    assert resumed.batches_done == 4
    resumed.train()
    assert resumed.batches_done == 6


def test_the_eighth_method_on_the_command_line(tmp_path, capsys):
    with pytest.raises(SystemExit):
        train_main("rover_tower", rover_tower.__doc__, ["--method", "iql", "--help"])
    out = capsys.readouterr().out
    assert "configuration of method iql" in out and "--epsilon" in out and "--attend-heads" not in out
    with pytest.raises(SystemExit) as e:
        train_main("rover_tower", rover_tower.__doc__, ["--method", "iql", "--attend-heads", "2"],
                   env_options=rover_tower._env_options)
    assert e.value.code == 2 and "method iql does not use --attend-heads" in capsys.readouterr().err
    args = ["--method", "iql", "--n-pairs", "2", "--n-landmarks", "3", "--n-rollouts", "3", "--episode-length", "5",
            "--buffer-size", "120", "--batch-size", "16", "--steps-per-update", "6", "--num-updates", "2",
            "--hidden-dim", "16", "--epsilon", "0.2", "--n-episodes", "6", "--no-progress", "--no-plot",
            "--out", str(tmp_path)]
    assert train_main("rover_tower", rover_tower.__doc__, args, env_options=rover_tower._env_options) == 0
    (run_dir,) = list((tmp_path / "rover_tower").iterdir())
    assert json.loads((run_dir / "config.json").read_text())["config"]["method"]["epsilon"] == 0.2
    assert get_method("iql") is SPEC
