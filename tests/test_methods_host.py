"""Every registered method through the host loop: interrupt, checkpoint and resume, the command line.

Split from ``tests/test_methods.py`` (same tiny configurations, :func:`tiny_config`) so that the
two halves run on different pytest-xdist workers (``--dist loadfile``).
"""
from __future__ import annotations

import csv
import json

import jax
import numpy as np
import pytest

from experiments import evaluate, rover_tower
from experiments.common import main as train_main
from maac_jax import seed_keys
from maac_jax.methods import get_method
from maac_jax.runner import Run, RunOptions
from test_methods import leaves, tiny_config  # pytest puts tests/ on sys.path


# The host loop (interrupt, checkpoint, resume, CSV) once per kind of learner besides SAC's
# (MAAC's, tested in tests/test_checkpoint.py; maac_uniform, maddpg_sac and coma_sac share its state
# layout): MADDPG (per-agent optimisers; ddpg has the same layout), COMA (on-policy, a counter in
# ``extra``, no target policies).  Both runs use one-batch chunks, so they share one program;
# chunking itself is tests/test_methods.py's test.
@pytest.mark.parametrize("name", ["maddpg", "coma"])
def test_interrupted_and_resumed_run_is_bit_identical(name, tmp_path):
    config = tiny_config(name)
    full = Run.create(config, RunOptions(n_seeds=2, chunk_batches=1, checkpoint_every=0,
                                         progress=False, plot=False), tmp_path / "full")
    full.train()

    part = Run.create(config, RunOptions(n_seeds=2, chunk_batches=1, checkpoint_every=2, progress=False,
                                         plot=False), tmp_path / "part")
    original = part._chunk_fn
    calls = {"n": 0}

    def chunk_fn(n):
        fn = original(n)

        def wrapped(*args):
            if calls["n"] == 3:  # after batches 0-2; the periodic checkpoint is at batch 2
                raise KeyboardInterrupt
            calls["n"] += 1
            return fn(*args)

        return wrapped

    part._chunk_fn = chunk_fn
    with pytest.raises(KeyboardInterrupt):
        part.train()
    resumed = Run.resume(tmp_path / "part")
    assert resumed.batches_done == 3  # the emergency checkpoint of the last finished chunk
    resumed.train()
    for a, b in zip(leaves(full.state), leaves(resumed.state)):
        np.testing.assert_array_equal(a, b)
    with open(tmp_path / "full" / "metrics.csv") as f1, open(tmp_path / "part" / "metrics.csv") as f2:
        r1, r2 = list(csv.DictReader(f1)), list(csv.DictReader(f2))
    assert len(r1) == len(r2) == 2 * config.n_batches
    def by_seed_and_batch(rows):  # chunks of different sizes interleave the seeds differently
        return sorted(({k: v for k, v in r.items() if k != "wall_time"} for r in rows),
                      key=lambda r: (int(r["seed"]), int(r["batch"])))

    assert by_seed_and_batch(r1) == by_seed_and_batch(r2)
    from maac_jax.runner import metric_names_of

    trainer = full.trainer
    columns = [c for name in trainer.metric_names for c in metric_names_of(name, trainer.metric_shapes[name])]
    assert {"mean_episode_return", "critic_loss"} <= set(columns + ["mean_episode_return"]) <= set(r1[0])
    updated = [r for r in r1 if int(r["updates_in_batch"]) > 0]
    assert updated and all(np.isfinite(float(r[c])) for r in updated for c in columns)
    assert json.loads((tmp_path / "part" / "config.json").read_text())["config"]["method"] == name


@pytest.mark.parametrize("name", ["maac_uniform"])
def test_command_line_trains_and_evaluates_a_method(name, tmp_path, capsys):
    args = ["--method", name, "--n-pairs", "2", "--n-landmarks", "3", "--n-rollouts", "2", "--n-episodes", "4",
            "--episode-length", "5", "--hidden-dim", "8", "--chunk", "1", "--checkpoint-every", "2",
            "--no-progress", "--no-plot", "--out", str(tmp_path)]
    spec = get_method(name)
    for flag, value in (("--batch-size", "4"), ("--buffer-size", "40"), ("--steps-per-update", "2"),
                        ("--num-updates", "1"), ("--attend-heads", "2")):
        if flag[2:].replace("-", "_") in spec.uses:
            args += [flag, value]
    assert train_main("rover_tower", rover_tower.__doc__, args, env_options=rover_tower._env_options) == 0
    (run_dir,) = list((tmp_path / "rover_tower").iterdir())
    assert run_dir.name.endswith(name)
    saved = json.loads((run_dir / "config.json").read_text())["config"]
    assert saved["method"] == name and saved["pol_hidden_dim"] == saved["critic_hidden_dim"] == 8
    assert evaluate.main([str(run_dir), "--episodes", "2", "--no-gif"]) == 0
    assert "mean episode reward" in capsys.readouterr().out


def test_a_checkpoint_from_before_the_method_fields_still_resumes(tmp_path):
    """Checkpoints written before ``method``, ``buffer_dtype`` and the baselines' fields existed lack them
    in their metadata; a run with those fields at their defaults (what the old code did) resumes."""
    config = tiny_config("maac")
    run = Run.create(config, RunOptions(n_seeds=2, chunk_batches=2, checkpoint_every=2, progress=False,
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
