"""Every registered method on the shared trainer: config rules, chunking, seeds under vmap, resume, CLI.

Method-specific maths (networks, losses against loop transcriptions, reference
comparisons) lives in each method's own test file; this file checks the
contract every method must keep with the trainer and the host loop.
"""
from __future__ import annotations

import chex
import jax
import numpy as np
import pytest

from experiments.common import main as train_main
from maac_jax import MAACConfig, default_config, make_train, seed_keys
from maac_jax.config import COMMON_FIELDS
from maac_jax.methods import METHODS, get_method

# Tiny sizes; each method keeps only the fields it uses (the others must stay at its defaults).
TINY = dict(
    env_kwargs={"n_pairs": 2, "n_landmarks": 3}, n_rollouts=3, episode_length=5, n_episodes=3 * 4,
    buffer_size=3 * 40, batch_size=16, steps_per_update=6, num_updates=2, pol_hidden_dim=16,
    critic_hidden_dim=16, attend_heads=2,
)


def tiny_config(method: str, **kw) -> MAACConfig:
    uses = get_method(method).uses | set(COMMON_FIELDS)
    return default_config("rover_tower", method=method, **{k: v for k, v in {**TINY, **kw}.items() if k in uses})


def leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(tree)]


@pytest.fixture(scope="module", params=list(METHODS))
def method(request):
    return request.param


@pytest.fixture(scope="module")
def setup(method):
    trainer = make_train(tiny_config(method))
    return trainer, jax.jit(trainer.run, static_argnums=2)


# -- configuration ---------------------------------------------------------------------------
def test_unknown_method_is_one_line_listing_the_valid_ones(capsys, tmp_path):
    with pytest.raises(ValueError, match="unknown method 'nope'; valid: maac, maac_uniform"):
        MAACConfig(method="nope")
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
    assert default_config("rover_tower", method="maac", attend_heads=8).attend_heads == 8


@pytest.mark.parametrize("name", list(METHODS))
def test_explicit_unused_option_on_the_command_line_is_an_error(name, capsys, tmp_path):
    spec = get_method(name)
    field = next(f for f in ("attend_heads", "td_lambda", "reward_scale", "batch_size")
                 if f not in spec.uses)
    flag = "--" + field.replace("_", "-")
    value = str(spec.default(field))  # even the default value, when given explicitly
    with pytest.raises(SystemExit) as e:
        train_main("rover_tower", "", ["--method", name, flag, value, "--out", str(tmp_path), "--no-progress"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and f"method {name} does not use {flag}" in err


def test_method_defaults_are_applied_and_recorded():
    for name, spec in METHODS.items():
        c = default_config("ctc", method=name)
        assert c.method == name
        for field, value in spec.defaults.items():
            assert getattr(c, field) == value, (name, field)
        assert MAACConfig.from_dict(c.to_dict()) == c


# -- the program, for every method --------------------------------------------------------------
# Compiling dominates: per method one unvmapped program of the whole run, one of half of it
# (chunks, checkpoint round trip) and the runner's vmapped chunk of the whole run (shared with
# the host-loop tests below and tests/test_paper_experiments.py through the runner's cache).
@pytest.fixture(scope="module")
def whole(setup):
    trainer, run_fn = setup
    state0 = trainer.init(jax.random.PRNGKey(3))
    return state0, run_fn(state0, 0, trainer.config.n_batches)


def test_metrics_have_the_declared_shapes_and_training_changes_the_weights(setup, whole):
    trainer, _ = setup
    cfg, n = trainer.config, trainer.env.n_agents
    state0, (state, m) = whole
    chex.assert_shape(m["episode_return"], (cfg.n_batches, n))
    assert set(trainer.metric_names) == set(trainer.metric_shapes)
    for name in trainer.metric_names:
        chex.assert_shape(m[name], (cfg.n_batches,) + trainer.metric_shapes[name])
        assert trainer.metric_shapes[name] in ((), (n,)) or trainer.metric_shapes[name][1:] == (n,)
    updated = np.asarray(m["updates_in_batch"]) > 0
    assert updated.any() and int(state.n_updates) == int(np.sum(m["updates_in_batch"]))
    for name in trainer.metric_names:
        assert np.all(np.isfinite(np.asarray(m[name])[updated])), name
    assert np.asarray(m["finite"]).all()
    for field in ("policy_params", "critic_params"):
        assert any(not np.array_equal(a, b) for a, b in zip(leaves(getattr(state0, field)),
                                                              leaves(getattr(state, field)))), field


def test_chunked_and_checkpointed_run_equals_one_unchunked_run(setup, whole, tmp_path):
    """Two chunks, with an orbax save and restore of the whole state between them, are bit-identical
    to one call over the whole run."""
    from maac_jax.checkpoint import Checkpointer

    trainer, run_fn = setup
    nb = trainer.config.n_batches
    state0, (one, m_one) = whole
    half, m_a = run_fn(state0, 0, nb // 2)
    ckpt = Checkpointer(tmp_path / "ckpt")
    ckpt.save(nb // 2, half, dict(batches_done=nb // 2))
    like = jax.eval_shape(trainer.init, jax.random.PRNGKey(0))
    restored, meta = ckpt.restore(like)
    assert meta["batches_done"] == nb // 2
    for a, b in zip(leaves(half), leaves(restored)):
        np.testing.assert_array_equal(a, b)
    two, m_b = run_fn(restored, nb // 2, nb // 2)
    for a, b in zip(leaves(one), leaves(two)):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(np.asarray(m_one["episode_return"]),
                                  np.concatenate([m_a["episode_return"], m_b["episode_return"]]))


def test_vmapped_seeds_equal_separate_runs(setup):
    from maac_jax.runner import _compiled

    trainer, run_fn = setup
    config = trainer.config
    _, init, chunk, _ = _compiled(config.replace(n_episodes=config.n_rollouts), 2)
    keys = seed_keys(11, 2)
    # One-batch chunks, as the host-loop tests (tests/test_methods_host.py) run: the same program.
    both, parts = init(keys), []
    for b in range(config.n_batches):
        both, m = chunk(both, b, 0, 1)
        parts.append(m)
    m_both = jax.tree.map(lambda *xs: np.concatenate(xs, axis=1), *parts)
    for s in range(2):
        alone, m_alone = run_fn(trainer.init(keys[s]), 0, config.n_batches)
        for a, b in zip(leaves(alone), leaves(jax.tree.map(lambda x: x[s], both))):
            np.testing.assert_allclose(a.astype(np.float64), b.astype(np.float64), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(m_alone["episode_return"], m_both["episode_return"][s], rtol=1e-5, atol=1e-5)
    assert not np.allclose(m_both["episode_return"][0], m_both["episode_return"][1])
