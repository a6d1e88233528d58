"""Presets (maac_jax.presets): which family an environment is in, what each preset sets, and the command lines."""
from __future__ import annotations

import dataclasses
import json

import pytest

from experiments import coop_nav, ctc, rover_tower
from experiments.common import main as train_main
from experiments.comparison import Entry, entry_configs
from maac_jax import presets
from maac_jax.methods import default_config
from maac_jax.methods.maac import MAACConfig
from maac_jax.methods.maddpg import MADDPGConfig

# The Rover-Tower ablation's best MAAC setting (results/README.md, "Rover-Tower ablation"), written out here.
ABLATION_BEST = dict(tau=0.01, pi_lr=0.01, q_lr=0.01, gamma=0.95, num_updates=12)


@pytest.mark.parametrize("env, kwargs, family", [
    ("ctc", {}, "paper"), ("rover_tower", {}, "paper"), ("coop_nav", {}, "paper"),
    ("coop_nav", {"continuous": True}, "paper-continuous"), ("rover_tower", {"continuous": False}, "paper"),
    ("jaxmarl:MPE_simple_spread_v3", {}, "jaxmarl-mpe"), ("jaxmarl:MPE_simple_tag_v3", {}, "jaxmarl-mpe"),
    ("jaxmarl:HeuristicEnemySMAX", {"scenario": "2s3z"}, "smax"), ("jaxmarl:SMAX", {}, "smax"),
    ("jaxmarl:ant_4x2", {}, "mabrax"), ("jaxmarl:humanoid_9|8", {}, "mabrax"),
    ("jaxmarl:hanabi", {}, "other"),
])
def test_family_of(env, kwargs, family):
    assert presets.family_of(env, kwargs) == family
    assert family in presets.FAMILIES


def test_paper_tasks_default_to_the_methods_own_settings():
    for env in ("ctc", "rover_tower", "coop_nav"):
        config = default_config(env)
        assert presets.default_preset("maac", env) == "paper"
        assert config.method == MAACConfig() and config.num_updates == 4
        assert default_config(env, preset="paper") == config
        assert default_config(env, method="maddpg").method == MADDPGConfig()


def test_tuned_preset_on_the_paper_tasks_is_the_ablations_best_and_options_win():
    config = default_config("rover_tower", preset="tuned")
    got = {k: (config.num_updates if k == "num_updates" else getattr(config.method, k)) for k in ABLATION_BEST}
    assert got == ABLATION_BEST
    # The fields the preset does not name keep the method's defaults.
    same = {f.name for f in dataclasses.fields(MAACConfig)} - set(ABLATION_BEST)
    assert all(getattr(config.method, f) == getattr(MAACConfig(), f) for f in same)
    over = default_config("rover_tower", preset="tuned", tau=0.005, num_updates=2)
    assert over.method.tau == 0.005 and over.num_updates == 2 and over.method.gamma == 0.95


@pytest.mark.parametrize("method, env, kwargs, fragments", [
    ("maddpg", "rover_tower", {}, ["no settings of maddpg", "paper family", "tuned there: maac", "--preset paper"]),
    ("maac", "coop_nav", {"continuous": True}, ["paper-continuous family", "none of its methods is tuned yet"]),
])
def test_tuned_where_nothing_was_measured_is_refused(method, env, kwargs, fragments):
    with pytest.raises(ValueError) as e:
        default_config(env, method=method, preset="tuned", env_kwargs=kwargs)
    assert "\n" not in str(e.value)
    for f in fragments:
        assert f in str(e.value), str(e.value)
    assert presets.default_preset(method, env, kwargs) == "paper"


def test_unknown_preset_is_refused():
    with pytest.raises(ValueError, match="unknown preset 'best'; valid: paper, tuned"):
        default_config("ctc", preset="best")


def test_a_tuned_family_is_the_default_off_the_paper_tasks(monkeypatch):
    tuned = presets.Tuned(dict(tau=0.02, reward_scale=10.0), "a test's entry")
    monkeypatch.setitem(presets.TUNED, "other", {"maac": tuned})
    env = "jaxmarl:hanabi"  # never built: the family is read from the name
    assert presets.default_preset("maac", env) == "tuned" and presets.default_preset("maddpg", env) == "paper"
    fields = presets.preset_fields(None, "maac", env)
    assert fields == {"tau": 0.02, "reward_scale": 10.0} and fields is not tuned.fields
    assert presets.preset_fields("paper", "maac", env) == {}


def test_an_ignored_preset_field_is_left_at_its_default(monkeypatch):
    monkeypatch.setitem(presets.TUNED, "paper", {"maac": presets.Tuned(dict(tau=0.02, reward_scale=10.0), "test")})
    on = default_config("coop_nav", preset="tuned", auto_entropy="on")
    assert on.method.tau == 0.02 and on.method.reward_scale == MAACConfig().reward_scale
    off = default_config("coop_nav", preset="tuned")
    assert off.method.reward_scale == 10.0


def test_help_says_which_preset_applies(capsys):
    with pytest.raises(SystemExit) as e:
        train_main("rover_tower", rover_tower.__doc__, ["--method", "maac", "--help"])
    out = " ".join(capsys.readouterr().out.split())  # argparse wraps the help
    assert e.value.code == 0
    assert "Here: preset paper (the default here; family paper): the method's own defaults; --preset tuned sets " \
           "tau 0.01, pi_lr 0.01, q_lr 0.01, gamma 0.95, num_updates 12" in out
    assert "(default: 0.001)" in out.rsplit("--tau FLOAT", 1)[1][:200]
    with pytest.raises(SystemExit) as e:
        train_main("rover_tower", rover_tower.__doc__, ["--method", "maac", "--preset", "tuned", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "Here: preset tuned (named; family paper)" in out
    assert "(default: 0.01)" in out.rsplit("--tau FLOAT", 1)[1][:200]
    assert "(default: 12)" in out.rsplit("--num-updates INT", 1)[1][:200]


@pytest.mark.parametrize("argv, fragments", [
    (["--method", "maddpg", "--preset", "tuned"], ["no settings of maddpg", "paper family"]),
    (["--preset", "tuned", "--continuous"], ["paper-continuous family"]),
    (["--preset", "best"], ["unknown preset 'best'"]),
])
def test_command_line_refusals_are_one_line(tmp_path, capsys, argv, fragments):
    with pytest.raises(SystemExit) as e:
        train_main("coop_nav", coop_nav.__doc__, argv + ["--out", str(tmp_path), "--no-progress"],
                   env_options=coop_nav._env_options)
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.startswith("error: ") and err.count("\n") == 1, err
    for f in fragments:
        assert f in err, err
    assert not list(tmp_path.iterdir())  # nothing was started


def test_comparison_tuned_applies_where_measured_and_says_where_not():
    lines = []
    entries = [Entry("maac"), Entry("maddpg")]
    maac, maddpg = entry_configs("rover_tower", entries, {}, {}, log=lines.append, preset="tuned")
    assert maac == default_config("rover_tower", preset="tuned")
    assert maddpg == default_config("rover_tower", method="maddpg")
    assert lines == ["note: --preset tuned: no measured settings of maddpg on the paper family (kept at their own "
                     "defaults)"]
    paper = entry_configs("rover_tower", entries, {}, {}, preset=None)
    assert paper == [default_config("rover_tower"), default_config("rover_tower", method="maddpg")]


def test_a_run_says_its_settings(tmp_path, capsys):
    argv = ["--n-agents", "4", "--n-rollouts", "2", "--n-episodes", "2", "--episode-length", "5", "--batch-size", "4",
            "--buffer-size", "100", "--pol-hidden-dim", "8", "--critic-hidden-dim", "8", "--attend-heads", "2",
            "--no-progress", "--no-plot", "--out", str(tmp_path), "--preset", "tuned"]
    assert train_main("ctc", ctc.__doc__, argv, env_options=ctc._env_options) == 0
    err = capsys.readouterr().err
    assert "settings: preset tuned (named; family paper): tau 0.01" in err
    (run,) = (tmp_path / "ctc").iterdir()
    saved = json.loads((run / "config.json").read_text())["config"]
    assert saved["method"]["tau"] == 0.01 and saved["num_updates"] == 12 and saved["method"]["gamma"] == 0.95


# The jaxmarl-mpe sweep's best (docs/presets.md, results/jaxmarl_mpe_presets), written out here.
MPE_SWEEP_BEST = dict(tau=0.01, pi_lr=0.01, q_lr=0.01, gamma=0.95, num_updates=12)


def test_jaxmarl_mpe_defaults_to_its_measured_settings():
    env = "jaxmarl:MPE_simple_spread_v3"
    config = default_config(env)
    got = {k: (config.num_updates if k == "num_updates" else getattr(config.method, k)) for k in MPE_SWEEP_BEST}
    assert got == MPE_SWEEP_BEST and config.method.reward_scale == 100.0 and config.episode_length == 25
    paper = default_config(env, preset="paper")
    assert paper.method == MAACConfig() and paper.num_updates == 4 and paper.episode_length == 25
    assert default_config(env, method="maddpg").method == MADDPGConfig()
    assert presets.default_preset("maac", "jaxmarl:MPE_simple_tag_v3") == "tuned"
    for method in ("maac_uniform", "maddpg_sac"):  # MAAC's choice measured against their own settings
        tuned = default_config(env, method=method)
        assert tuned.method.tau == 0.01 and tuned.method.gamma == 0.95 and tuned.num_updates == 12
    assert presets.default_preset("coma_sac", env) == "paper" and presets.default_preset("coma", env) == "paper"


def test_every_tuned_entry_names_runs_in_the_repository_and_has_its_row_in_the_docs():
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    for family, methods in presets.TUNED.items():
        assert family in presets.FAMILIES
        for method, tuned in methods.items():
            folders = [f.rstrip(".") for f in re.findall(r"results/[\w/.]+", tuned.source)]
            assert folders, (family, method)
            for folder in folders:
                assert (root / folder).exists(), (family, method, folder)
            rows = [line for line in (root / "docs" / "presets.md").read_text().splitlines()
                    if line.startswith(f"| `{family}` |") and f"`{method}`" in line]
            assert len(rows) == 1, (family, method)  # its row in the table
