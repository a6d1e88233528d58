"""The entropy temperature in sweeps, and settings that a configuration would ignore.

- A sweep member's initial state is built from its own setting: the learned temperature starts at the member's
  ``init_alpha`` (it started at the base config's for every member before, so two settings could end
  bit-identical and a member was not its separate run).  Each member of a two-setting
  sweep with auto-entropy equals the separate run of its setting (rows and every array, to 1e-5).
- A field the configuration does not read on the environment (``alpha_lr`` without auto-entropy,
  ``reward_scale`` with it, ``gumbel_temperature`` with continuous actions, the OU noise's settings, the
  continuous baseline's ``baseline_samples`` and ``max_std`` with discrete ones) is refused in one line naming
  why, swept or given.
"""
from __future__ import annotations

import jax
import numpy as np
import pytest

from maac_jax import make_train
from maac_jax.methods import get_method
from maac_jax.runner import Run, RunOptions
from maac_jax.sweep import Sweep
from pinned_runs import float_differences, read_rows

TINY = dict(env="coop_nav", env_kwargs={"continuous": True}, n_rollouts=2, episode_length=5, batch_size=8,
            buffer_size=200, steps_per_update=5, num_updates=2, pol_hidden_dim=8, critic_hidden_dim=8)


def options(**kw) -> RunOptions:
    return RunOptions(**{**dict(n_episodes=2 * 4, n_seeds=1, chunk_batches=2, checkpoint_every=0, progress=False,
                                plot=False), **kw})


def test_a_sweep_with_auto_entropy_starts_each_member_at_its_own_temperature_and_equals_its_separate_runs(tmp_path):
    """Continuous actions (the temperature learned by default): a sweep of ``init_alpha`` and ``alpha_lr``."""
    config = get_method("maac").make_config(**TINY, attend_heads=2)  # continuous: the temperature is learned
    sweep = Sweep(("init_alpha", "alpha_lr"), ((1.0, 3e-4), (0.01, 3e-3)))
    trainer = make_train(config, n_seeds=2, sweep_fields=sweep.fields)
    hypers = {f: np.float32([s[i] for s in sweep.settings]) for i, f in enumerate(sweep.fields)}
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    start = jax.vmap(trainer.init)(keys, hypers)
    np.testing.assert_allclose(np.asarray(start.learner.temperature["log_alpha"]),
                               np.log([[1.0] * 3, [0.01] * 3]), rtol=1e-6, atol=1e-7)

    whole = Run.create(config, options(), tmp_path / "sweep", sweep=sweep)
    whole.train()
    rows = read_rows(tmp_path / "sweep" / "metrics.csv")
    for i in range(sweep.n_settings):
        alone = Run.create(sweep.config_of(config, i), options(), tmp_path / f"alone{i}")
        alone.train()
        want = read_rows(tmp_path / f"alone{i}" / "metrics.csv")
        mine = [r for r in rows if int(r["setting"]) == i]
        for column in want[0]:
            if column in ("seed", "batch") or "temperature" not in column and "loss" not in column:
                continue
            assert float_differences([float(r[column]) for r in mine], [float(r[column]) for r in want],
                                     column) == [], (i, column)
        member = jax.tree.map(lambda x: np.asarray(x)[i:i + 1], whole.state.learner)
        for a, b in zip(jax.tree.leaves(member), jax.tree.leaves(alone.state.learner)):
            np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), rtol=1e-5, atol=1e-6)
    temps = [float(r["temperature_agent0"]) for r in rows if int(r["batch"]) == 3]
    assert abs(np.log(temps[1] / temps[0])) > 1.0  # the settings' temperatures stayed apart


@pytest.mark.parametrize("method, env_kwargs, field, value, why", [
    ("maac", {}, "alpha_lr", 1e-3, "auto_entropy is auto here"),
    ("maac", {"continuous": True}, "reward_scale", 10.0, "the temperature is learned"),
    ("maac", {"continuous": True}, "target_entropy_fraction", 0.2, "discrete actions' target entropy"),
    ("maac", {}, "max_std", 2.0, "bounds the squashed Gaussian"),
    ("maac", {}, "baseline_samples", 4, "discrete actions take the exact baseline"),
    ("maddpg", {"continuous": True}, "gumbel_temperature", 0.5, "pathwise gradient through tanh"),
    ("maddpg", {}, "init_noise_scale", 0.1, "Ornstein-Uhlenbeck noise explores continuous actions"),
    ("ddpg", {}, "shared_noise", True, "Ornstein-Uhlenbeck noise"),
])
def test_a_setting_the_configuration_ignores_is_refused_in_one_line(method, env_kwargs, field, value, why):
    config = get_method(method).make_config(env="coop_nav", env_kwargs=env_kwargs, n_rollouts=2, episode_length=5,
                                            **{field: value})
    with pytest.raises(ValueError) as e:
        make_train(config)
    msg = str(e.value)
    assert msg.startswith(f"{field}={value!r} is ignored by this configuration ({method} on coop_nav): ")
    assert why in msg and "\n" not in msg
    make_train(config.replace(method=config.method.replace(**{field: type(config.method)().__getattribute__(field)})))


@pytest.mark.parametrize("method, env_kwargs, field", [("maac", {}, "alpha_lr"),
                                                       ("maac", {"continuous": True}, "reward_scale"),
                                                       ("maddpg", {}, "final_noise_scale"),
                                                       ("maddpg", {"continuous": True}, "gumbel_temperature")])
def test_sweeping_a_field_the_configuration_ignores_is_refused_before_anything_is_written(method, env_kwargs, field,
                                                                                         tmp_path):
    config = get_method(method).make_config(env="coop_nav", env_kwargs=env_kwargs, n_rollouts=2, episode_length=5)
    sweep = Sweep((field,), ((0.1,), (0.2,)))
    with pytest.raises(ValueError) as e:
        Run.create(config, options(), tmp_path / "run", sweep=sweep)
    msg = str(e.value)
    assert msg.startswith(f"--sweep: {field} is ignored by this configuration ({method} on coop_nav): ")
    assert "\n" not in msg and not (tmp_path / "run").exists()


def test_configs_saved_before_the_temperature_settings_read_as_what_they_ran():
    """Saved before ``init_alpha``, ``max_std`` and the three-valued ``auto_entropy``: a bool ``auto_entropy``
    reads as on/off, a learned temperature starts where it did (``1 / reward_scale``), the pre-tanh std is not
    capped, and such a config (a discrete one too) still builds: the values it lacked are not choices."""
    from maac_jax.methods import config_from_dict

    for env_kwargs, auto in (({"continuous": True}, True), ({"continuous": True}, False), ({}, False)):
        config = get_method("maac").make_config(env="coop_nav", env_kwargs=env_kwargs, n_rollouts=2,
                                                episode_length=5)
        saved = config.to_dict()
        for field in ("init_alpha", "target_entropy_scale", "target_entropy_fraction", "max_std",
                      "critic_action_norm"):
            del saved["method"][field]
        saved["method"].update(auto_entropy=auto, reward_scale=20.0)
        old = config_from_dict(saved).method
        assert old.auto_entropy == ("on" if auto else "off") and old.max_std == float("inf")
        assert old.critic_action_norm == "batch"
        if auto:
            assert old.init_alpha == 1 / 20.0 and old.reward_scale == 100.0
        else:
            assert old.init_alpha == 1.0 and old.reward_scale == 20.0
        make_train(config_from_dict(saved))
