"""Divergence is caught, not checkpointed: a seed whose losses, gradients or weights stop being finite
stops at its last finite state, the other seeds go on, and the run says so (stderr, summary.json, exit 3)."""
from __future__ import annotations

import csv
import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import coop_nav
from experiments.common import DIVERGED_EXIT
from experiments.common import main as train_main
from maac_jax.checkpoint import Checkpointer
from maac_jax.runner import Run, RunOptions
from maac_jax.train import learner_is_finite, make_train
from test_methods import N_BATCHES, N_EPISODES, tiny_config


# The one place these tests build configs and read or replace the learner's fields of a TrainState.
def config_of(method):
    return tiny_config(method)


def learner_of(state):
    return state.learner


def with_learner(state, **fields):
    return state.replace(learner=state.learner.replace(**fields))


def learner_fields(state) -> list[str]:
    return [f.name for f in dataclasses.fields(learner_of(state))]


def finite_tree(tree) -> bool:
    return all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(tree)
               if np.issubdtype(np.asarray(x).dtype, np.floating))


def rows_of(path):
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.mark.extended  # ~20 s; the default suite keeps the one-diverging-seed MAAC test below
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


@pytest.mark.parametrize("method", ["maac",  # one of each kind: SAC, MADDPG, on-policy (the last two: extended)
                                    pytest.param("maddpg", marks=pytest.mark.extended),
                                    pytest.param("coma", marks=pytest.mark.extended)])
def test_one_diverging_seed_stops_while_its_sibling_equals_a_run_without_it(tmp_path, method):
    config = config_of(method)
    opts = dict(n_episodes=N_EPISODES, chunk_batches=1, checkpoint_every=1, progress=False, plot=False)
    run = Run.create(config, RunOptions(n_seeds=2, **opts), tmp_path / "both")
    original = run._chunk_fn
    calls = {"n": 0}

    def chunk_fn(n):
        fn = original(n)

        def poisoned(state, first, start):
            calls["n"] += 1
            if calls["n"] == 3:  # seed 0's weights turn NaN inside the third chunk (the critic's first leaf)
                leaves, tree = jax.tree.flatten(learner_of(state).critic_params)
                leaves[0] = leaves[0].at[0].set(jnp.nan)
                state = with_learner(state, critic_params=jax.tree.unflatten(tree, leaves))
            return fn(state, first, start)

        return poisoned

    run._chunk_fn = chunk_fn
    run.train()
    assert list(run.diverged) == [0] and run.diverged[0]["batch"] == 2 and run.diverged[0]["last_finite_batches"] == 2
    not_finite = [f for f in learner_fields(run.state) if not finite_tree(getattr(learner_of(run.state), f))]
    assert not not_finite, f"seed 0 not frozen at its last finite state: {not_finite} not finite"
    rows = rows_of(tmp_path / "both" / "metrics.csv")
    assert sorted(int(r["batch"]) for r in rows if r["seed"] == "0") == [0, 1]
    # The sibling: the same numbers as a run without the divergence.  MAAC: a run of seed 1 alone (a program
    # of its own).  The others: seed 1 of the same two seeds left unpoisoned, which reuses the compiled
    # program (that a seed under vmap equals the seed alone is test_methods' check, for every method).
    if method == "maac":
        ref = Run.create(config.replace(seed=config.seed + 1), RunOptions(n_seeds=1, **opts), tmp_path / "ref")
        ref_seed, ref_label = 0, str(config.seed + 1)
    else:
        ref = Run.create(config, RunOptions(n_seeds=2, **opts), tmp_path / "ref")
        ref_seed, ref_label = 1, "1"
    ref.train()
    assert not ref.diverged
    sibling = [r for r in rows if r["seed"] == "1"]
    solo = [r for r in rows_of(tmp_path / "ref" / "metrics.csv") if r["seed"] == ref_label]
    assert [int(r["batch"]) for r in sibling] == [int(r["batch"]) for r in solo] == list(range(N_BATCHES))
    for a, b in zip(sibling, solo):
        np.testing.assert_allclose(float(a["mean_episode_return"]), float(b["mean_episode_return"]), rtol=1e-5)
    for a, b in zip(jax.tree.leaves(jax.tree.map(lambda x: x[1], run.state)), jax.tree.leaves(ref.state)):
        np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64)[ref_seed], rtol=1e-5,
                                   atol=1e-5)
    # Resuming from the checkpoint keeps seed 0 stopped.
    resumed = Run.resume(tmp_path / "both", dict(n_episodes=N_EPISODES + config.n_rollouts))
    assert list(resumed.diverged) == [0]
    resumed.train()
    rows = rows_of(tmp_path / "both" / "metrics.csv")
    assert sorted(int(r["batch"]) for r in rows if r["seed"] == "0") == [0, 1]
    assert max(int(r["batch"]) for r in rows if r["seed"] == "1") == N_BATCHES


@pytest.mark.parametrize("method", ["maac", "maddpg", "coma"])
def test_learner_is_finite_reads_every_learner_field(method):
    """One NaN in any floating-point leaf of any learner field (weights, targets, statistics, optimiser
    states) makes the trainer's flag false."""
    trainer = make_train(config_of(method))
    # a TrainState of ones with the trainer's structure (no initialisation compiled)
    state = jax.tree.map(lambda x: jnp.ones(x.shape, x.dtype), jax.eval_shape(trainer.init, jax.random.PRNGKey(0)))
    is_finite = jax.jit(learner_is_finite)
    assert bool(is_finite(state))
    poisoned = []
    for field in learner_fields(state):
        leaves, tree = jax.tree.flatten(getattr(learner_of(state), field))
        for n, leaf in enumerate(leaves):
            if jnp.issubdtype(leaf.dtype, jnp.floating):
                bad = list(leaves)
                bad[n] = leaf.at[(0,) * leaf.ndim].set(jnp.nan)
                flagged = not bool(is_finite(with_learner(state, **{field: jax.tree.unflatten(tree, bad)})))
                assert flagged, f"a NaN in leaf {n} of {field} is not flagged"
                poisoned.append(field)
    assert {"policy_params", "critic_params", "policy_opt", "critic_opt"} <= set(poisoned)
