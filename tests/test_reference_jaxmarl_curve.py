"""experiments/reference_jaxmarl_curve.py without JaxMARL's checkout: its yaml reading, its units, and a stand-in
script run end to end through the shims (the real scripts: the command in results/README.md)."""
from __future__ import annotations

import csv
import json
import sys
import textwrap

import jax
import numpy as np
import pytest

from experiments import reference_jaxmarl_curve as ref

# A stand-in for baselines/IPPO/ippo_ff_mpe.py: the same imports and the same way of logging (wandb.log from an
# io_callback once per update), a "return" that is a function of the key it was given.
FAKE_SCRIPT = textwrap.dedent('''
    import hydra
    import jax
    import jax.numpy as jnp
    import wandb
    from omegaconf import OmegaConf


    def make_train(config):
        config["NUM_ACTORS"] = 3 * config["NUM_ENVS"]
        n = int(config["TOTAL_TIMESTEPS"] // config["NUM_STEPS"] // config["NUM_ENVS"])

        def train(rng):
            def step(carry, i):
                u = jax.random.uniform(jax.random.fold_in(rng, i))
                metric = {"returned_episode_returns": -78.0 * u, "returned_episode_lengths": jnp.float32(26.0)}
                jax.experimental.io_callback(lambda m: wandb.log(m), None, metric)
                return carry, u

            return jax.lax.scan(step, 0, jnp.arange(n))[1]

        return train


    @hydra.main(version_base=None, config_path="config", config_name="ippo_ff_mpe")
    def main(config):
        return OmegaConf.to_container(config)
''')
FAKE_YAML = '"LR": 2.5e-4\n"NUM_ENVS": 4\n"NUM_STEPS": 8\n"TOTAL_TIMESTEPS": 1e7\n"SEED": 30\n"NUM_SEEDS": 10\n'


@pytest.fixture
def shims_removed():
    saved = {m: sys.modules.get(m) for m in ("wandb", "hydra", "omegaconf")}
    yield
    for m, module in saved.items():
        if module is None:
            sys.modules.pop(m, None)
        else:
            sys.modules[m] = module


def test_yaml_floats_are_read_as_hydra_reads_them(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text('"LR": 1e-3\n"EPS": 2.5e-4\n"T": 1e7\n"N": 16\n"A": "tanh"\n"V": "1e-3x"\n"Q": "16"\n"K":\n  "x": 5e-1\n')
    assert ref.read_config(path) == {"LR": 0.001, "EPS": 0.00025, "T": 1e7, "N": 16, "A": "tanh", "V": "1e-3x", "Q": "16",
                                     "K": {"x": 0.5}}


def test_units():
    mpe = ref.our_units(ref.SCRIPTS["ippo_ff_mpe"], {"returned_episode_returns": -78.0,
                                                     "returned_episode_lengths": 26.0}, n_agents=3)
    assert mpe["return"] == pytest.approx(-25.0) and mpe["raw_return"] == -78.0  # -78 / 3 agents / 26 steps x 25
    smax = ref.our_units(ref.SCRIPTS["mappo_rnn_smax"], {"returns": 1.5, "win_rate": 0.25}, n_agents=3)
    assert smax == {"raw_return": 1.5, "return": 1.5, "win_rate": 0.25}


def test_config_changes_only_the_budget_seed_and_map(tmp_path):
    (tmp_path / "baselines/MAPPO/config").mkdir(parents=True)
    (tmp_path / "baselines/MAPPO/config/mappo_homogenous_rnn_smax.yaml").write_text(
        '"LR": 0.002\n"TOTAL_TIMESTEPS": 1e7\n"MAP_NAME": "2s3z"\n"SEED": 0\n')
    config, changes = ref.config_for(tmp_path, ref.SCRIPTS["mappo_rnn_smax"], 4, 300_000, None)
    assert config == {"LR": 0.002, "TOTAL_TIMESTEPS": 300_000.0, "MAP_NAME": "3m", "SEED": 4}
    assert changes == {"TOTAL_TIMESTEPS": 300_000.0, "SEED": 4, "MAP_NAME": "3m"}
    (tmp_path / "baselines/IPPO/config").mkdir(parents=True)
    (tmp_path / "baselines/IPPO/config/ippo_ff_mpe.yaml").write_text('"TOTAL_TIMESTEPS": 1e7\n"SEED": 30\n')
    with pytest.raises(ValueError, match="has no NUM_SEEDS: another JaxMARL version"):
        ref.config_for(tmp_path, ref.SCRIPTS["ippo_ff_mpe"], 0, 1000, None)
    with pytest.raises(ValueError, match="--map-name is for the SMAX scripts"):
        ref.config_for(tmp_path, ref.SCRIPTS["ippo_ff_mpe"], 0, 1000, "3m")


def test_a_stand_in_script_runs_through_the_shims_with_its_mains_keys(tmp_path, monkeypatch, shims_removed, capsys):
    checkout = tmp_path / "JaxMARL"
    (checkout / "baselines/IPPO/config").mkdir(parents=True)
    (checkout / "baselines/IPPO/ippo_ff_mpe.py").write_text(FAKE_SCRIPT)
    (checkout / "baselines/IPPO/config/ippo_ff_mpe.yaml").write_text(FAKE_YAML)
    monkeypatch.setenv("JAXMARL_DIR", str(checkout))
    out = tmp_path / "out"
    assert ref.main(["ippo_ff_mpe", "--seeds", "3", "5", "--total-timesteps", "160", "--out", str(out)]) == 0
    with open(out / "curve.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["seed"], r["update"], r["env_steps"]) for r in rows] == \
        [(s, str(i), str(32 * i)) for s in ("3", "5") for i in range(1, 6)]  # 160 // 8 steps // 4 envs updates
    for seed in (3, 5):  # the key ippo_ff_mpe.py's main gives with SEED = seed and NUM_SEEDS = 1
        key = jax.random.split(jax.random.PRNGKey(seed), 1)[0]
        u = np.array([jax.random.uniform(jax.random.fold_in(key, i)) for i in range(5)])
        got = [r for r in rows if r["seed"] == str(seed)]
        np.testing.assert_allclose([float(r["raw_return"]) for r in got], -78.0 * u, rtol=1e-6)
        np.testing.assert_allclose([float(r["return"]) for r in got], -78.0 * u / 3 / 26 * 25, rtol=1e-6)
        assert all(float(r["wall_s"]) >= 0 for r in got)
    meta = json.loads((out / "run.json").read_text())
    assert meta["changes"] == {"TOTAL_TIMESTEPS": 160.0, "SEED": 5, "NUM_SEEDS": 1}
    assert meta["config"]["LR"] == 0.00025 and set(meta["seeds"]) == {"3", "5"}


def test_a_missing_checkout_is_one_line(tmp_path, monkeypatch, shims_removed, capsys):
    monkeypatch.setenv("JAXMARL_DIR", str(tmp_path / "nowhere"))
    with pytest.raises(SystemExit) as e:
        ref.main(["ippo_ff_mpe", "--total-timesteps", "100", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.count("\n") == 1 and "set JAXMARL_DIR to a checkout of FLAIROx/JaxMARL" in err
    assert not (tmp_path / "out").exists()
