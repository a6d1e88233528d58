"""Checkpoints: interrupted-and-resumed runs, broken saves, corrupt or mismatched checkpoints."""
from __future__ import annotations

import csv
import gc
import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from maac_jax import default_config
from maac_jax.checkpoint import Checkpointer, CheckpointError
from maac_jax.runner import Run, RunOptions

CFG = default_config(
    "rover_tower", env_kwargs={"n_pairs": 2, "n_landmarks": 3}, n_rollouts=3, episode_length=5,
    buffer_size=3 * 40, batch_size=16, steps_per_update=6, num_updates=2,
    pol_hidden_dim=16, critic_hidden_dim=16, attend_heads=2,
)
N_EPISODES = 3 * 9


def options(**kw):
    return RunOptions(**{**dict(n_episodes=N_EPISODES, n_seeds=2, chunk_batches=3, checkpoint_every=3,
                                progress=False, plot=False), **kw})


def same(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb))


def interrupt_after(run: Run, n_calls: int):
    """Makes the run's compiled chunk raise KeyboardInterrupt on call ``n_calls + 1``."""
    original = run._chunk_fn
    calls = {"n": 0}

    def chunk_fn(n):
        fn = original(n)

        def wrapped(*args):
            if calls["n"] == n_calls:
                raise KeyboardInterrupt
            calls["n"] += 1
            return fn(*args)

        return wrapped

    run._chunk_fn = chunk_fn


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    run = Run.create(CFG, options(), tmp_path_factory.mktemp("full") / "run")
    run.train()
    return run


def test_interrupted_and_resumed_run_is_bit_identical(tmp_path, uninterrupted):
    run = Run.create(CFG, options(checkpoint_every=0), tmp_path / "run")
    interrupt_after(run, 2)
    with pytest.raises(KeyboardInterrupt):
        run.train()
    # The interruption saved the last completed chunk, and its metrics are on disk.
    assert run.checkpointer.latest_step() == 6
    resumed = Run.resume(tmp_path / "run")
    assert resumed.batches_done == 6
    resumed.train()
    assert same(resumed.state, uninterrupted.state)
    with open(tmp_path / "run" / "metrics.csv") as f, open(uninterrupted.metrics_path) as g:
        a = [(r["seed"], r["batch"], r["mean_episode_return"]) for r in csv.DictReader(f)]
        b = [(r["seed"], r["batch"], r["mean_episode_return"]) for r in csv.DictReader(g)]
    assert sorted(a) == sorted(b) and len(a) == 2 * 9


def test_the_chunk_size_does_not_change_the_run(tmp_path, uninterrupted):
    """One-batch chunks (tests/test_methods.py's program: these sizes but the length) against chunks of
    three, bit for bit: chunking is only where the host loop looks in."""
    run = Run.create(CFG, options(chunk_batches=1, checkpoint_every=0), tmp_path / "run")
    run.train()
    assert same(run.state, uninterrupted.state)
    with open(run.metrics_path) as f, open(uninterrupted.metrics_path) as g:
        a = sorted(tuple(v for k, v in r.items() if k != "wall_time") for r in csv.DictReader(f))
        b = sorted(tuple(v for k, v in r.items() if k != "wall_time") for r in csv.DictReader(g))
    assert a == b and len(a) == 2 * 9


def test_resume_extends_a_finished_run(tmp_path, uninterrupted):
    short = Run.create(CFG, options(n_episodes=3 * 6), tmp_path / "run")
    short.train()
    longer = Run.resume(tmp_path / "run", {"n_episodes": 3 * 9})
    longer.train()
    assert same(longer.state, uninterrupted.state)


def test_a_run_killed_mid_save_keeps_its_last_good_checkpoint(tmp_path, uninterrupted):
    run_dir = tmp_path / "run"
    shutil.copytree(uninterrupted.run_dir, run_dir)
    # What an interrupted orbax save leaves behind: an uncommitted temporary folder.
    tmp = run_dir / "checkpoints" / "12.orbax-checkpoint-tmp-1700000000"
    (tmp / "state").mkdir(parents=True)
    (tmp / "state" / "garbage").write_bytes(b"\x00" * 10)
    resumed = Run.resume(run_dir)
    assert resumed.batches_done == 9
    assert same(resumed.state, uninterrupted.state)
    assert not tmp.exists()  # resuming removes what the interrupted save left


def live_bytes() -> int:
    gc.collect()
    return sum(x.nbytes for x in jax.live_arrays())


def test_resume_restores_the_buffer_into_its_only_allocation(tmp_path, uninterrupted, monkeypatch):
    """Peak bytes of live arrays while resuming: the restored state and nothing of the buffer's size besides."""
    run_dir = tmp_path / "run"
    shutil.copytree(uninterrupted.run_dir, run_dir)
    buffer_bytes = sum(x.nbytes for x in jax.tree.leaves(uninterrupted.state.buffer))
    state_bytes = sum(x.nbytes for x in jax.tree.leaves(uninterrupted.state))
    at_restore = []
    real = Checkpointer.restore

    def spy(self, like, *args, **kw):
        at_restore.append(live_bytes())  # what resume allocated before reading the checkpoint
        return real(self, like, *args, **kw)

    monkeypatch.setattr(Checkpointer, "restore", spy)
    base = live_bytes()
    resumed = Run.resume(run_dir)
    after = live_bytes() - base
    assert at_restore[0] - base < 0.05 * buffer_bytes  # no fresh buffer materialised to be overwritten
    assert after == state_bytes  # one restored state, nothing else left over
    assert same(resumed.state, uninterrupted.state)


def test_corrupt_checkpoint_is_a_clear_error(tmp_path, uninterrupted):
    run_dir = tmp_path / "run"
    shutil.copytree(uninterrupted.run_dir, run_dir)
    state_dir = run_dir / "checkpoints" / "9" / "state"
    for f in state_dir.rglob("*"):
        if f.is_file() and f.stat().st_size > 0:
            f.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match=r"checkpoints/9 is corrupt"):
        Run.resume(run_dir)


def test_mismatched_checkpoint_is_a_clear_error(tmp_path, uninterrupted):
    run_dir = tmp_path / "run"
    shutil.copytree(uninterrupted.run_dir, run_dir)
    saved = json.loads((run_dir / "config.json").read_text())
    saved["config"]["method"]["critic_hidden_dim"] = 32
    (run_dir / "config.json").write_text(json.dumps(saved))
    with pytest.raises(CheckpointError, match="critic_hidden_dim"):
        Run.resume(run_dir)


def test_missing_checkpoint_and_missing_run_are_clear_errors(tmp_path):
    with pytest.raises(CheckpointError, match="not a run folder"):
        Run.resume(tmp_path)
    run = Run.create(CFG, options(), tmp_path / "fresh")
    del run
    with pytest.raises(CheckpointError, match="no checkpoint found"):
        Run.resume(tmp_path / "fresh")


def test_resume_without_saved_buffer_refills_it(tmp_path, monkeypatch):
    """Without the saved buffer, updates wait for a batch of new transitions, sampled only from them."""
    run = Run.create(CFG, options(save_buffer=False, checkpoint_every=0), tmp_path / "run")
    interrupt_after(run, 1)
    with pytest.raises(KeyboardInterrupt):
        run.train()
    assert not (tmp_path / "run" / "checkpoints" / "3" / "buffer").exists()
    resumed = Run.resume(tmp_path / "run")
    start = 3 * CFG.episode_length  # the first environment step after the resume point
    assert resumed.buffer_start == start
    assert not np.any(np.asarray(resumed.state.buffer.obs))  # a fresh, empty buffer
    resumed_state = jax.tree.map(jnp.copy, resumed.state)  # train() donates the state's buffer to its chunks
    resumed.train()
    assert resumed.batches_done == 9

    # Updates pause until the refilled buffer holds a batch: the reference's
    # schedule with the buffer counted from the resume point.
    expected = []
    for b in range(3, 9):
        n = 0
        for k in range(b * CFG.episode_length, (b + 1) * CFG.episode_length):
            t = (k + 1) * CFG.n_rollouts
            held = min(k + 1 - start, CFG.capacity // CFG.n_rollouts) * CFG.n_rollouts
            if held >= CFG.batch_size and t % CFG.steps_per_update < CFG.n_rollouts:
                n += CFG.num_updates
        expected.append(n)
    assert expected[0] == 0 < expected[1]  # the first batch after the resume cannot update
    with open(tmp_path / "run" / "metrics.csv") as f:
        rows = [r for r in csv.DictReader(f) if int(r["batch"]) >= 3]
    for seed in resumed.seeds:
        got = [int(r["updates_in_batch"]) for r in sorted(rows, key=lambda r: int(r["batch"])) if int(r["seed"]) == seed]
        assert got == expected

    # Every sampled transition is one the resumed run stored (a step >= start and
    # <= the current step): the trainer's run, its samples recorded by a callback.
    trainer = resumed.trainer
    real_sample, seen = trainer.buffer.sample, []

    def recording_sample(state, key, k, batch_size, normalize=True, start=0, shift=True):
        batch = real_sample(state, key, k, batch_size, normalize, start, shift=shift)
        jax.debug.callback(lambda *a: seen.append([np.asarray(x) for x in a]), k, start, batch.obs)
        return batch

    monkeypatch.setattr(trainer.buffer, "sample", recording_sample)
    seed0 = jax.tree.map(lambda x: x[0], resumed_state)
    final, metrics = jax.jit(trainer.run, static_argnums=2)(seed0, 3, 6, start)
    jax.effects_barrier()
    assert len(seen) == sum(expected) and np.all(np.isfinite(np.asarray(metrics["critic_loss"])[1:]))
    # Step s sits in slot s % slots; in 45 steps nothing from step 15 on is overwritten.
    stored, slots = np.asarray(final.buffer.obs), trainer.buffer.slots
    for k, given_start, obs in seen:
        assert int(given_start) == start and start <= int(k)
        steps = np.arange(start, int(k) + 1)
        candidates = stored[steps % slots].reshape(-1, *obs.shape[1:])  # [steps x rollouts, A, D]
        match = np.all(obs[:, None] == candidates[None], axis=(2, 3))
        assert np.all(match.any(axis=1)), f"a transition sampled at step {int(k)} is not from steps {start}..{int(k)}"


def test_run_length_is_a_host_option_outside_the_compiled_program(uninterrupted):
    # The compiled program does not depend on the run's length: the trainer a Run
    # exposes is the config's, and its length (9 batches) comes from the options.
    trainer = uninterrupted.trainer
    assert trainer.config == CFG
    assert uninterrupted.options.n_batches(CFG) == 9
    _, metrics = jax.eval_shape(lambda key: trainer.train(key, 9), jax.random.PRNGKey(0))
    assert metrics["episode_return"].shape[0] == 9


def test_a_checkpoint_from_before_a_none_field_was_added_still_restores(tmp_path, uninterrupted):
    """``TrainState.noise`` and ``ActorCriticState.temperature`` were added (``None`` unless used) after
    runs had been checkpointed without them, and config fields with them: such a checkpoint (written
    here from look-alike classes without the two fields, its saved config without the new fields, as
    the older code wrote it) restores into today's classes, the missing fields ``None``, every array
    equal, and the run resumes from it; a checkpoint lacking a field that is not ``None`` stays an
    error."""
    from flax import struct

    @struct.dataclass
    class OlderLearner:
        policy_params: object
        policy_stats: object
        target_policy_params: object
        target_policy_stats: object
        critic_params: object
        target_critic_params: object
        policy_opt: object
        critic_opt: object

    @struct.dataclass
    class OlderState:
        learner: object
        buffer: object
        env_state: object
        obs: object
        key: object
        step: object
        n_updates: object
        hypers: object = None

    run_dir = tmp_path / "run"
    shutil.copytree(uninterrupted.run_dir, run_dir)
    state = uninterrupted.state
    older_learner = OlderLearner(**{f: getattr(state.learner, f) for f in OlderLearner.__dataclass_fields__})
    older = OlderState(learner=older_learner, **{f: getattr(state, f) for f in OlderState.__dataclass_fields__
                                                  if f != "learner"})
    checkpoints = Checkpointer(run_dir / "checkpoints")
    _, meta = checkpoints.read_meta()
    shutil.rmtree(run_dir / "checkpoints")
    checkpoints = Checkpointer(run_dir / "checkpoints")
    older_meta = json.loads(json.dumps({k: v for k, v in meta.items() if k not in ("format_version", "has_buffer")}))
    older_fields = ("baseline_samples", "auto_entropy", "alpha_lr")  # config fields added with these classes' fields
    for field in older_fields:
        del older_meta["config"]["method"][field]
    # the older code wrote its config.json without them too (a field absent there reads as what the run did:
    # auto_entropy "off", MethodConfig.absent_means)
    saved = json.loads((run_dir / "config.json").read_text())
    for field in older_fields:
        del saved["config"]["method"][field]
    (run_dir / "config.json").write_text(json.dumps(saved))
    checkpoints.save(9, older, older_meta)
    checkpoints.close()
    saved_tree = json.loads((run_dir / "checkpoints" / "9" / "state" / "_METADATA").read_text())["tree_metadata"]
    assert not any("noise" in k or "temperature" in k for k in saved_tree)  # really the older layout

    restored, _ = Checkpointer(run_dir / "checkpoints").restore(jax.eval_shape(lambda: state))
    assert restored.noise is None and restored.learner.temperature is None
    assert same(restored, state)
    resumed = Run.resume(run_dir)
    assert resumed.batches_done == 9 and same(resumed.state, state)

    lacking = OlderState(learner=older_learner, **{f: getattr(state, f) for f in OlderState.__dataclass_fields__
                                                   if f != "learner"}).replace(n_updates=None)
    other = tmp_path / "lacking"
    Checkpointer(other).save(1, lacking, {}, save_buffer=False)
    with pytest.raises(CheckpointError, match="corrupt or does not match"):
        Checkpointer(other).restore(jax.eval_shape(lambda: state), with_buffer=False)
