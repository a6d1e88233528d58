"""Every registered method on the shared trainer: config rules, chunking, seeds under vmap, resume, CLI.

Method-specific maths (networks, losses against loop transcriptions, reference
comparisons) lives in each method's own test file; this file checks the
contract every method must keep with the trainer and the host loop.
"""
from __future__ import annotations

import csv
import json

import chex
import jax
import numpy as np
import pytest

from experiments.common import main as train_main
from maac_jax import TrainConfig, config_from_dict, default_config, make_train, seed_keys
from maac_jax.config import SHARED_FIELDS
from maac_jax.methods import METHODS, get_method
from pinned_runs import ONE_OF_EACH_KIND, assert_matches_record, read_rows

# Tiny sizes; each method keeps only the fields it uses (the others must stay at its defaults).
TINY = dict(
    env_kwargs={"n_pairs": 2, "n_landmarks": 3}, n_rollouts=3, episode_length=5,
    buffer_size=3 * 40, batch_size=16, steps_per_update=6, num_updates=2, pol_hidden_dim=16,
    critic_hidden_dim=16, attend_heads=2,
)
N_EPISODES = 3 * 4  # 4 episode batches
N_BATCHES = 4


def tiny_config(method: str, **kw) -> TrainConfig:
    uses = get_method(method).uses
    return default_config("rover_tower", method=method, **{k: v for k, v in {**TINY, **kw}.items() if k in uses})


def leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(tree)]


@pytest.fixture(scope="module", params=[m if m in ONE_OF_EACH_KIND else pytest.param(m, marks=pytest.mark.extended)
                                         for m in METHODS])
def method(request):
    return request.param


@pytest.fixture(scope="module")
def setup(method):
    trainer = make_train(tiny_config(method))
    return trainer, jax.jit(trainer.run, static_argnums=2)


# -- configuration ---------------------------------------------------------------------------
def test_unknown_method_is_one_line_listing_the_valid_ones(capsys, tmp_path):
    with pytest.raises(ValueError, match="unknown method 'nope'; valid: maac, maac_uniform"):
        default_config("ctc", method="nope")
    with pytest.raises(SystemExit) as e:
        train_main("rover_tower", "", ["--method", "nope", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "unknown method 'nope'" in err and all(m in err for m in METHODS)
    assert len(err.strip().splitlines()) == 1


def test_a_field_the_method_does_not_use_is_an_error_naming_it():
    unused = {name: spec for name, spec in METHODS.items() if "attend_heads" not in spec.uses}
    for name in unused:
        with pytest.raises(ValueError, match=rf"method {name} does not use attend_heads"):
            default_config("rover_tower", method=name, attend_heads=8)
    # A field a method uses may change freely.
    assert default_config("rover_tower", method="maac", attend_heads=8).method.attend_heads == 8


@pytest.mark.parametrize("name", list(METHODS))
def test_explicit_unused_option_on_the_command_line_is_an_error(name, capsys, tmp_path):
    spec = get_method(name)
    field = next(f for f in ("attend_heads", "td_lambda", "reward_scale", "batch_size")
                 if f not in spec.uses)
    flag = "--" + field.replace("_", "-")
    value = str(next(s.default(field) for s in METHODS.values() if field in s.uses))  # even a default value
    with pytest.raises(SystemExit) as e:
        train_main("rover_tower", "", ["--method", name, flag, value, "--out", str(tmp_path), "--no-progress"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and f"method {name} does not use {flag}" in err


def test_method_defaults_are_applied_and_recorded():
    for name, spec in METHODS.items():
        c = default_config("ctc", method=name)
        assert c.method.name == name and type(c.method) is spec.config_class
        for field in spec.config_class.field_names():
            assert getattr(c.method, field) == spec.default(field), (name, field)
        for field, value in spec.config_class.shared_defaults.items():
            assert getattr(c, field) == value, (name, field)
        assert config_from_dict(c.to_dict()) == c
    # the methods' own defaults differ where the papers' codes do
    assert default_config("ctc", method="maddpg").num_updates == 12
    assert default_config("ctc", method="maddpg").method.gamma == 0.95
    assert default_config("ctc", method="coma").num_updates == 1
    assert default_config("ctc", method="maac").num_updates == 4


def test_each_method_config_holds_only_its_own_fields():
    """The shared config holds what the shared loop reads; a method's config holds its own settings."""
    for name, spec in METHODS.items():
        assert not set(spec.config_class.field_names()) & set(SHARED_FIELDS), name
    assert "attend_heads" in METHODS["maac"].config_class.field_names()
    assert "attend_heads" not in METHODS["maddpg"].config_class.field_names()
    assert "td_lambda" in METHODS["coma"].config_class.field_names()
    assert "batch_size" not in METHODS["coma"].uses and "batch_size" in METHODS["maac"].uses
    with pytest.raises(ValueError, match="method coma does not use batch_size"):
        default_config("ctc", method="coma", batch_size=64)
    with pytest.raises(ValueError, match=r"attend_heads \(3\) must divide critic_hidden_dim \(128\)"):
        default_config("ctc", method="maac", attend_heads=3)
    with pytest.raises(ValueError, match="n_episodes"):  # the run length is a host option, not the config's
        default_config("ctc", n_episodes=12)


# -- the program, for every method --------------------------------------------------------------
# Compiling dominates: per method two programs, the unvmapped program of the whole run and the
# runner's vmapped one-batch chunk of two seeds (the host loop's program: shared with
# tests/test_methods_host.py and tests/test_paper_experiments.py through the persistent cache).
# Chunking is checked by the second against the first (one-batch chunks against one scan over the
# run, to float32 rounding since one is vmapped); checkpointing by the host loop, interrupted and
# resumed, against the uninterrupted chunks, bit for bit.
@pytest.fixture(scope="module")
def whole(setup):
    trainer, run_fn = setup
    state0 = trainer.init(jax.random.PRNGKey(3))
    return state0, run_fn(state0, 0, N_BATCHES)


@pytest.fixture(scope="module")
def vmapped(setup):
    """Two seeds (the host loop's keys) in one-batch chunks of the runner's program: (state, metrics [S, B])."""
    from maac_jax.programs import compiled

    trainer, _ = setup
    config = trainer.config
    _, init, chunk, place = compiled(config, 2)
    state, parts = place(init(place(seed_keys(config.seed, 2)))), []  # as Run places them
    for b in range(N_BATCHES):
        state, m = chunk(state, b, 0, 1)
        parts.append(m)
    return state, jax.tree.map(lambda *xs: np.concatenate(xs, axis=1), *parts)


def test_metrics_have_the_declared_shapes_and_training_changes_the_weights(setup, whole):
    trainer, _ = setup
    n = trainer.env.n_agents
    state0, (state, m) = whole
    chex.assert_shape(m["episode_return"], (N_BATCHES, n))
    assert set(trainer.metric_names) == set(trainer.metric_shapes)
    for name in trainer.metric_names:
        chex.assert_shape(m[name], (N_BATCHES,) + trainer.metric_shapes[name])
        assert trainer.metric_shapes[name] in ((), (n,)) or trainer.metric_shapes[name][1:] == (n,)
    updated = np.asarray(m["updates_in_batch"]) > 0
    assert updated.any() and int(state.n_updates) == int(np.sum(m["updates_in_batch"]))
    for name in trainer.metric_names:
        assert np.all(np.isfinite(np.asarray(m[name])[updated])), name
    assert np.asarray(m["finite"]).all()
    params0, params = trainer.learner.parameters(state0.learner), trainer.learner.parameters(state.learner)
    assert set(params) == {"policy", "critic"}
    for name in params:
        assert any(not np.array_equal(a, b) for a, b in zip(leaves(params0[name]), leaves(params[name]))), name


def test_vmapped_chunks_equal_separate_unchunked_runs(setup, vmapped):
    trainer, run_fn = setup
    config = trainer.config
    both, m_both = vmapped
    keys = seed_keys(config.seed, 2)
    for s in range(2):
        alone, m_alone = run_fn(trainer.init(keys[s]), 0, N_BATCHES)
        for a, b in zip(leaves(alone), leaves(jax.tree.map(lambda x: x[s], both))):
            np.testing.assert_allclose(a.astype(np.float64), b.astype(np.float64), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(m_alone["episode_return"], m_both["episode_return"][s], rtol=1e-5, atol=1e-5)
    assert not np.allclose(m_both["episode_return"][0], m_both["episode_return"][1])


def test_interrupted_and_resumed_host_loop_equals_the_uninterrupted_chunks(setup, vmapped, tmp_path):
    """The host loop stopped by Ctrl-C after three batches (periodic checkpoint at 2, emergency one at 3),
    resumed from its orbax checkpoint, ends in the uninterrupted chunks' state and metrics, bit for bit,
    and in the method's pinned record's (every metric's text and a digest of every array)."""
    from maac_jax.metrics import metric_rows
    from maac_jax.programs import compiled
    from maac_jax.runner import Run, RunOptions
    from test_checkpoint import interrupt_after  # pytest puts tests/ on sys.path

    trainer, _ = setup
    config = trainer.config
    both, m_both = vmapped
    run = Run.create(config, RunOptions(n_episodes=N_EPISODES, n_seeds=2, chunk_batches=1, checkpoint_every=2,
                                        progress=False, plot=False), tmp_path / "run")
    assert run._chunk is compiled(config, 2)[2]  # one program, not two
    interrupt_after(run, 3)
    with pytest.raises(KeyboardInterrupt):
        run.train()
    resumed = Run.resume(tmp_path / "run")
    assert resumed.batches_done == 3
    resumed.train()
    assert resumed.batches_done == N_BATCHES
    for a, b in zip(leaves(both), leaves(resumed.state)):
        np.testing.assert_array_equal(a, b)
    with open(tmp_path / "run" / "metrics.csv", newline="") as f:
        rows = sorted(csv.DictReader(f), key=lambda r: (int(r["seed"]), int(r["batch"])))
    expected = metric_rows(m_both, 0, config, run.seeds, 0.0, trainer.metric_names)
    assert len(rows) == len(expected) == 2 * N_BATCHES
    assert set(rows[0]) == set(expected[0])
    columns = [c for c in expected[0] if c != "wall_time"]
    np.testing.assert_array_equal([[float(r[c]) for c in columns] for r in rows],  # nan == nan (no update yet)
                                  [[float(e[c]) for c in columns] for e in expected])
    updated = [r for r in rows if int(r["updates_in_batch"]) > 0]
    assert updated and all(np.isfinite(float(v)) for r in updated for v in r.values())
    saved = json.loads((tmp_path / "run" / "config.json").read_text())["config"]
    assert config_from_dict(saved) == trainer.config  # the resolved critic size included

    # The pinned record (tests/data/pinned, made by `python tests/pinned_runs.py` before the redesign of
    # issue 18): the same config, seeds and one-batch chunks through the host loop, uninterrupted.  Any
    # change to a method's maths, its initialisation streams or the trainer's schedule changes it.
    # Compared bit for bit on the recording's machine, to the tolerance elsewhere (pinned_runs.comparison).
    assert_matches_record(config.method.name, read_rows(tmp_path / "run" / "metrics.csv"), resumed.state)
