"""Methods through the command line and old checkpoints.

The host loop's interrupt, checkpoint and resume of every method is
``tests/test_methods.py``'s (it shares the compiled program there); this file
keeps what needs other programs, with the same tiny configurations
(:func:`tiny_config`).
"""
from __future__ import annotations

import json

import jax
import pytest

from experiments import evaluate, rover_tower
from experiments.common import main as train_main
from maac_jax import seed_keys
from maac_jax.methods import get_method
from maac_jax.runner import Run, RunOptions
from test_methods import tiny_config  # pytest puts tests/ on sys.path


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
    assert saved["method"] == name and saved["pol_hidden_dim"] == saved["critic_hidden_dim"] == 16
    assert evaluate.main([str(run_dir), "--episodes", "2", "--no-gif"]) == 0
    assert "mean episode reward" in capsys.readouterr().out


def test_a_checkpoint_from_before_the_method_fields_still_resumes(tmp_path):
    """Checkpoints written before ``method``, ``buffer_dtype`` and the baselines' fields existed lack them
    in their metadata; a run with those fields at their defaults (what the old code did) resumes."""
    config = tiny_config("maac")
    run = Run.create(config, RunOptions(n_seeds=2, chunk_batches=1, checkpoint_every=2, progress=False,
                                        plot=False), tmp_path / "old")
    run.train()
    step, meta = run.checkpointer.read_meta()
    new_fields = ("method", "buffer_dtype", "critic_clip", "gumbel_temperature", "other_actions", "td_lambda",
                  "target_update_interval", "grad_norm_clip", "epsilon_start", "epsilon_finish",
                  "epsilon_anneal_steps")
    old_meta = dict(meta, config={k: v for k, v in meta["config"].items() if k not in new_fields})
    old_meta.pop("format_version"), old_meta.pop("has_buffer")
    run.checkpointer.close()
    import shutil

    from maac_jax.checkpoint import Checkpointer

    shutil.rmtree(run.checkpointer.directory)  # rewritten as the old code wrote it
    old = Checkpointer(run.checkpointer.directory)
    old.save(step, run.state, old_meta)
    old.close()
    resumed = Run.resume(tmp_path / "old", dict(n_episodes=config.n_episodes + config.n_rollouts))
    assert resumed.batches_done == meta["batches_done"]
    resumed.train()
    assert resumed.batches_done == config.n_batches + 1
    # A run whose maths differ from the checkpoint is still refused.
    with pytest.raises(Exception, match="does not match"):
        like = jax.eval_shape(jax.vmap(resumed.trainer.init), seed_keys(0, 2))
        resumed.checkpointer.restore(like, expect_meta=dict(config={**old_meta["config"], "tau": 0.5}))
