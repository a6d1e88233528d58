"""Divergence is caught, not checkpointed: a seed whose losses, gradients or weights stop being finite
stops at its last finite state, the other seeds go on, and the run says so (stderr, summary.json, exit 3)."""
from __future__ import annotations

import csv
import json

import jax
import jax.numpy as jnp
import numpy as np

from experiments import coop_nav
from experiments.common import DIVERGED_EXIT
from experiments.common import main as train_main
from maac_jax.checkpoint import Checkpointer
from maac_jax.runner import Run, RunOptions
from test_methods import N_BATCHES, N_EPISODES, tiny_config


def finite_tree(tree) -> bool:
    return all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(tree)
               if np.issubdtype(np.asarray(x).dtype, np.floating))


def rows_of(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_a_huge_learning_rate_stops_every_seed_at_its_last_finite_state(tmp_path, capsys):
    # The command, shrunk: every loss was NaN from the first update on and the
    # checkpointed weights were NaN.
    args = ["--n-rollouts", "2", "--n-episodes", "12", "--episode-length", "5", "--hidden-dim", "8",
            "--attend-heads", "2", "--batch-size", "8", "--buffer-size", "100", "--steps-per-update", "2",
            "--num-updates", "1", "--q-lr", "1e4", "--pi-lr", "1e4", "--seeds", "2", "--chunk", "1",
            "--checkpoint-every", "1", "--no-progress", "--no-plot", "--out", str(tmp_path)]
    assert train_main("coop_nav", coop_nav.__doc__, args) == DIVERGED_EXIT
    err = capsys.readouterr().err
    assert "seed 0 diverged in episode batch" in err and "seed 1 diverged in episode batch" in err
    (run_dir,) = list((tmp_path / "coop_nav").iterdir())
    summary = json.loads((run_dir / "summary.json").read_text())
    assert [d["seed"] for d in summary["diverged"]] == [0, 1]
    ckpt = Checkpointer(run_dir / "checkpoints")
    assert summary["diverged"][0]["checkpoint"] == str(ckpt.directory / str(ckpt.latest_step()))
    # Nothing non-finite was ever checkpointed, nor logged as a finished batch.
    run = Run.resume(run_dir)
    assert run.diverged.keys() == {0, 1}
    for step in ckpt.steps():
        state, _ = ckpt.restore(jax.eval_shape(jax.vmap(run.trainer.init), jnp.stack([jax.random.PRNGKey(0)] * 2)),
                                step=step)
        for field in ("policy_params", "critic_params", "policy_opt", "critic_opt"):
            assert finite_tree(getattr(state.learner, field)), (step, field)
    for r in rows_of(run_dir / "metrics.csv"):
        if int(r["updates_in_batch"]) > 0:
            assert np.isfinite(float(r["critic_loss"]))
    # Resuming keeps both seeds stopped and ends at once, still reporting them.
    run.train()
    assert [d["seed"] for d in json.loads((run_dir / "summary.json").read_text())["diverged"]] == [0, 1]


def test_one_diverging_seed_stops_while_its_sibling_equals_a_run_without_it(tmp_path):
    config = tiny_config("maac")
    opts = dict(n_episodes=N_EPISODES, chunk_batches=1, checkpoint_every=1, progress=False, plot=False)
    run = Run.create(config, RunOptions(n_seeds=2, **opts), tmp_path / "both")
    original = run._chunk_fn
    calls = {"n": 0}

    def chunk_fn(n):
        fn = original(n)

        def poisoned(state, first, start):
            calls["n"] += 1
            if calls["n"] == 3:  # seed 0's weights turn NaN inside the third chunk
                critic = state.learner.critic_params
                leaf = critic["head_fc2"]["bias"]
                state = state.replace(learner=state.learner.replace(critic_params={**critic, "head_fc2": {
                    **critic["head_fc2"], "bias": leaf.at[0].set(jnp.nan)}}))
            return fn(state, first, start)

        return poisoned

    run._chunk_fn = chunk_fn
    run.train()
    assert list(run.diverged) == [0] and run.diverged[0]["batch"] == 2 and run.diverged[0]["last_finite_batches"] == 2
    assert finite_tree(run.state.learner.critic_params) and finite_tree(run.state.learner.policy_params)
    rows = rows_of(tmp_path / "both" / "metrics.csv")
    assert sorted(int(r["batch"]) for r in rows if r["seed"] == "0") == [0, 1]
    # The sibling: the same numbers as a run of seed 1 alone.
    alone = Run.create(config.replace(seed=config.seed + 1), RunOptions(n_seeds=1, **opts), tmp_path / "alone")
    alone.train()
    sibling = [r for r in rows if r["seed"] == "1"]
    solo = rows_of(tmp_path / "alone" / "metrics.csv")
    assert [int(r["batch"]) for r in sibling] == [int(r["batch"]) for r in solo] == list(range(N_BATCHES))
    for a, b in zip(sibling, solo):
        np.testing.assert_allclose(float(a["mean_episode_return"]), float(b["mean_episode_return"]), rtol=1e-5)
    for a, b in zip(jax.tree.leaves(jax.tree.map(lambda x: x[1], run.state)), jax.tree.leaves(alone.state)):
        np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64)[0], rtol=1e-5, atol=1e-5)
    # Resuming from the checkpoint keeps seed 0 stopped.
    resumed = Run.resume(tmp_path / "both", dict(n_episodes=N_EPISODES + config.n_rollouts))
    assert list(resumed.diverged) == [0]
    resumed.train()
    rows = rows_of(tmp_path / "both" / "metrics.csv")
    assert sorted(int(r["batch"]) for r in rows if r["seed"] == "0") == [0, 1]
    assert max(int(r["batch"]) for r in rows if r["seed"] == "1") == N_BATCHES
