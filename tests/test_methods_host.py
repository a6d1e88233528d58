"""Methods through the command line, and run folders of older versions.

The host loop's interrupt, checkpoint and resume of every method is
``tests/test_methods.py``'s (it shares the compiled program there); this file
keeps what needs other programs, with the same tiny sizes.
"""
from __future__ import annotations

import json

import pytest

from experiments import evaluate, rover_tower
from experiments.common import main as train_main
from maac_jax.checkpoint import CheckpointError
from maac_jax.methods import get_method
from maac_jax.runner import Run


@pytest.mark.parametrize("name", ["maac_uniform"])
def test_command_line_trains_and_evaluates_a_method(name, tmp_path, capsys):
    # tiny_config's sizes, two seeds and one-batch chunks: the program of tests/test_methods.py.
    args = ["--method", name, "--n-pairs", "2", "--n-landmarks", "3", "--n-rollouts", "3", "--n-episodes", "12",
            "--episode-length", "5", "--hidden-dim", "16", "--seeds", "2", "--chunk", "1", "--checkpoint-every", "2",
            "--no-progress", "--no-plot", "--out", str(tmp_path)]
    spec = get_method(name)
    for flag, value in (("--batch-size", "16"), ("--buffer-size", "120"), ("--steps-per-update", "6"),
                        ("--num-updates", "2"), ("--attend-heads", "2")):
        if flag[2:].replace("-", "_") in spec.uses:
            args += [flag, value]
    assert train_main("rover_tower", rover_tower.__doc__, args, env_options=rover_tower._env_options) == 0
    (run_dir,) = list((tmp_path / "rover_tower").iterdir())
    assert run_dir.name.endswith(name)
    saved = json.loads((run_dir / "config.json").read_text())["config"]
    assert saved["method"]["name"] == name and saved["method"]["pol_hidden_dim"] == 16
    assert saved["method"]["critic_hidden_dim"] == 16
    assert evaluate.main([str(run_dir), "--episodes", "2", "--no-gif"]) == 0
    assert "mean episode reward" in capsys.readouterr().out


def test_a_run_folder_from_before_the_per_method_configs_is_refused_with_one_line(tmp_path, capsys):
    """A run folder written before each method had its own config (one flat config.json) cannot be resumed
    (its checkpoint's state has the old layout): refused with one line that says why, nothing written."""
    run_dir = tmp_path / "old"
    run_dir.mkdir()
    flat = dict(env="rover_tower", method="maac", env_kwargs={"n_pairs": 2, "n_landmarks": 3}, n_rollouts=3,
                n_episodes=12, episode_length=5, buffer_size=120, tau=0.001, seed=0)
    (run_dir / "config.json").write_text(json.dumps(dict(config=flat, options=dict(n_seeds=1))))
    before = sorted(p.name for p in run_dir.iterdir())
    with pytest.raises(CheckpointError, match="written before each method had its own config"):
        Run.resume(run_dir)
    with pytest.raises(SystemExit) as e:
        train_main("rover_tower", rover_tower.__doc__, ["--resume", str(run_dir)], env_options=rover_tower._env_options)
    err = capsys.readouterr().err
    assert e.value.code == 2 and len(err.strip().splitlines()) == 1 and "commit be1d120" in err
    assert sorted(p.name for p in run_dir.iterdir()) == before


def test_effective_parameter_counts_leave_out_the_weights_of_padded_observations():
    """Rover-Tower with 2 pairs: rovers see 11 entries, towers 6, padded to 11.  The padded 5 entries of the
    2 towers feed the policies' ``fc1`` and MAAC's critic's two encoders (``hidden`` units each): those
    weights start at zero and never train; everything else does (MAAC (Uniform)'s unused key and
    selector weights too: the attention regulariser moves them).  COMA (on-policy, its batch size fixed)
    through the same function."""
    from maac_jax import default_config
    from maac_jax.environment import make_env
    from maac_jax.methods.sizing import effective_param_counts, param_counts

    hidden = 16
    # COMA's shared critic reads every agent's padded observation once: 2 x 5 padded rows of its fc1.
    for method, padded_critic_rows in (("maac", 2 * 2 * 5), ("maac_uniform", 2 * 2 * 5), ("coma", 2 * 5)):
        sizes = dict(pol_hidden_dim=hidden, critic_hidden_dim=hidden)
        sizes.update(dict(attend_heads=2, batch_size=64) if method != "coma" else {})
        config = default_config("rover_tower", method=method, env_kwargs={"n_pairs": 2, "n_landmarks": 3}, **sizes)
        env = make_env(config)
        assert tuple(env.obs_dims) == (11, 11, 6, 6)
        total, effective = param_counts(config, env), effective_param_counts(config, env)
        assert total["policy"] - effective["policy"] == 2 * 5 * hidden, method
        assert total["critic"] - effective["critic"] == padded_critic_rows * hidden, method
