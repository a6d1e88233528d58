"""Continuous actions at the trainer's door: who refuses them, in one line, before anything is written.

COMA and COMA+SAC refuse an environment with action vectors for a reason in
the method (their counterfactual baseline enumerates actions); the check
runs before any sizing or building reads the action counts.  ``--continuous``
adds ``continuous=True`` to the saved environment keywords and nothing
otherwise, so a discrete run's ``config.json`` is unchanged, and a discrete
run cannot be resumed as a continuous one.
"""
from __future__ import annotations

import pytest

from experiments import coop_nav, ctc, rover_tower
from maac_jax.methods import default_config, get_method
from maac_jax.train import make_train


@pytest.mark.parametrize("method", ["coma", "coma_sac"])
def test_counterfactual_methods_refuse_continuous_actions(method):
    config = get_method(method).make_config(env="coop_nav", env_kwargs={"continuous": True}, n_rollouts=2,
                                            episode_length=5)
    with pytest.raises(ValueError) as e:
        make_train(config)
    msg = str(e.value)
    assert msg.startswith(f"method {method} cannot train on coop_nav with continuous actions")
    assert "counterfactual baseline" in msg and "\n" not in msg


@pytest.mark.parametrize("command, env", [(coop_nav, "coop_nav"), (ctc, "ctc"), (rover_tower, "rover_tower")])
def test_continuous_flag_with_coma_is_a_one_line_error_and_writes_nothing(command, env, tmp_path, capsys):
    from experiments.common import main

    with pytest.raises(SystemExit) as e:
        main(env, command.__doc__, ["--continuous", "--method", "coma", "--n-episodes", "12",
                                    "--out", str(tmp_path / "runs")], env_options=command._env_options)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: method coma cannot train on") and "counterfactual" in err and "\n" not in err
    assert not (tmp_path / "runs").exists()


def test_continuous_flag_only_adds_the_keyword(tmp_path):
    import argparse

    parser = argparse.ArgumentParser()
    to_kwargs = coop_nav._env_options(parser)
    assert to_kwargs(parser.parse_args([])) == {"n_agents": 3}
    assert to_kwargs(parser.parse_args(["--continuous"])) == {"n_agents": 3, "continuous": True}


def test_a_discrete_run_is_not_resumed_as_continuous(tmp_path, capsys):
    """An untrained discrete run folder (config.json): ``--resume ... --continuous`` is refused in one line."""
    from experiments.common import main
    from maac_jax.runner import Run, RunOptions

    config = default_config("coop_nav", method="coma", n_rollouts=2, episode_length=5)
    Run.create(config, RunOptions(n_episodes=4, progress=False, plot=False), tmp_path / "run")
    with pytest.raises(SystemExit) as e:
        main("coop_nav", coop_nav.__doc__, ["--resume", str(tmp_path / "run"), "--continuous"],
             env_options=coop_nav._env_options)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "cannot change --continuous (saved False, given True)" in err and "\n" not in err


@pytest.mark.extended  # the generic resume is the default suite's (tests/test_checkpoint.py); this adds the noise
def test_a_continuous_maddpg_run_resumes_exactly_with_its_noise(tmp_path):
    """MADDPG with continuous actions carries an OU state per rollout (``TrainState.noise``): a run
    interrupted after 2 of 4 batches and resumed from its checkpoint ends bit for bit where the
    uninterrupted run does, noise included, and its CSV has the continuous metric."""
    import csv

    import jax
    import numpy as np

    from maac_jax.runner import Run, RunOptions
    from test_checkpoint import interrupt_after  # pytest puts tests/ on sys.path

    config = get_method("maddpg").make_config(env="coop_nav", env_kwargs={"continuous": True}, n_rollouts=2,
                                              episode_length=5, pol_hidden_dim=8, critic_hidden_dim=8, batch_size=8,
                                              buffer_size=200, steps_per_update=4, num_updates=1)
    options = RunOptions(n_episodes=8, n_seeds=1, chunk_batches=1, checkpoint_every=1, progress=False, plot=False)
    whole = Run.create(config, options, tmp_path / "whole")
    whole.train()
    run = Run.create(config, options, tmp_path / "run")
    interrupt_after(run, 2)
    with pytest.raises(KeyboardInterrupt):
        run.train()
    resumed = Run.resume(tmp_path / "run")
    assert resumed.batches_done == 2
    resumed.train()
    assert resumed.state.noise is not None and resumed.state.noise.shape == (1, 2, 3, 2)
    for a, b in zip(jax.tree.leaves(whole.state), jax.tree.leaves(resumed.state)):
        np.testing.assert_array_equal(a, b)
    rows = [list(csv.DictReader(open(tmp_path / name / "metrics.csv"))) for name in ("whole", "run")]
    assert "action_rms_agent0" in rows[0][0]
    strip = lambda rs: [{k: v for k, v in r.items() if k != "wall_time"} for r in rs]  # noqa: E731
    assert strip(rows[0]) == strip(rows[1]) and len(rows[0]) == 4
