"""Hyper-parameter sweeps (``maac_jax.sweep``): settings x seeds in one program, each member its separate run.

For one method of each kind (SAC family, MADDPG family, COMA) a two-setting,
two-seed sweep of the tiny Rover-Tower config is trained through the host
loop, interrupted and resumed; its rows and states are held against the
separate runs of the same settings (setting 0 is the method's defaults: its
pinned record, ``tests/data/pinned``; setting 1 a separate run trained here)
to 1e-5, and the resumed sweep against the uninterrupted one bit for bit.
"""
from __future__ import annotations

import csv
import json

import jax
import numpy as np
import pytest

from experiments import attention, compare, evaluate, rover_tower
from experiments.common import main as train_main
from maac_jax import make_train
from maac_jax.methods import METHODS, get_method
from maac_jax.runner import Run, RunOptions
from maac_jax.sweep import Sweep, from_axes, parse_axis, sweepable_fields
from pinned_runs import DATA as PINNED, float_differences, read_rows, row_differences
from test_checkpoint import interrupt_after
from test_methods import N_EPISODES, tiny_config

# Per method: fields that reach acting, targets, optimisers and target updates, and a second setting.
SECOND = {
    "maac": dict(tau=0.01, q_lr=0.003, reward_scale=10.0),
    "maddpg": dict(gamma=0.99, pi_lr=0.001, gumbel_temperature=0.5),
    "coma": dict(td_lambda=0.5, epsilon_finish=0.2, q_lr=0.002),
}


def options(**kw) -> RunOptions:
    return RunOptions(**{**dict(n_episodes=N_EPISODES, n_seeds=2, chunk_batches=1, checkpoint_every=2,
                                progress=False, plot=False), **kw})


def sweep_of(method: str) -> Sweep:
    config = tiny_config(method)
    fields = tuple(SECOND[method])
    return Sweep(fields, (tuple(getattr(config.method, f) for f in fields), tuple(SECOND[method].values())))


def csv_rows(path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def assert_rows_close(got: list[dict], want: list[dict], what: str):
    assert [(r["seed"], r["batch"]) for r in got] == [(r["seed"], r["batch"]) for r in want], what
    for g, w in zip(got, want):
        assert list(g) == list(w), what
        np.testing.assert_allclose([float(v) for v in g.values()], [float(v) for v in w.values()], rtol=1e-5,
                                   atol=1e-6, err_msg=f"{what}: seed {g['seed']} batch {g['batch']}")


def members(state, first: int, n: int):
    return jax.tree.map(lambda x: np.asarray(x)[first:first + n], state.replace(hypers=None))


@pytest.mark.parametrize("method", list(SECOND))
def test_each_setting_and_seed_equals_its_separate_run_and_the_sweep_resumes_exactly(method, tmp_path):
    config, sweep = tiny_config(method), sweep_of(method)
    whole = Run.create(config, options(), tmp_path / "whole", sweep=sweep)
    whole.train()
    part = Run.create(config, options(), tmp_path / "part", sweep=sweep)
    assert part._chunk is whole._chunk  # one compiled program
    interrupt_after(part, 3)
    with pytest.raises(KeyboardInterrupt):
        part.train()
    resumed = Run.resume(tmp_path / "part")
    assert resumed.sweep == sweep and resumed.batches_done == 3
    resumed.train()
    for a, b in zip(jax.tree.leaves(whole.state), jax.tree.leaves(resumed.state)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))  # exact resume
    strip = lambda rows: [{k: v for k, v in r.items() if k != "wall_time"} for r in rows]  # noqa: E731
    assert strip(csv_rows(tmp_path / "whole" / "metrics.csv")) == strip(csv_rows(tmp_path / "part" / "metrics.csv"))

    rows = csv_rows(tmp_path / "part" / "metrics.csv")
    assert list(rows[0])[:2 + len(sweep.fields)] == ["seed", "setting", *sweep.fields]
    for name in sweep.fields:  # each member's state carries its setting's values
        np.testing.assert_array_equal(np.asarray(resumed.state.hypers[name]),
                                      np.repeat(np.float32([s[sweep.fields.index(name)] for s in sweep.settings]), 2))

    def of_setting(i):
        mine = [r for r in rows if int(r["setting"]) == i]
        for r in mine:
            assert [float(r[f]) for f in sweep.fields] == list(sweep.settings[i])
        drop = {"setting", *sweep.fields, "wall_time"}
        return sorted(({k: v for k, v in r.items() if k not in drop} for r in mine),
                      key=lambda r: (int(r["seed"]), int(r["batch"])))

    # setting 0, the defaults: the pinned separate run of seeds 0 and 1
    assert row_differences(of_setting(0), read_rows(PINNED / f"{method}.csv")) == [], f"{method} setting 0 vs pinned"
    # setting 1: its own separate run, rows and every array of both seeds' states
    alone = Run.create(sweep.config_of(config, 1), options(checkpoint_every=0), tmp_path / "alone")
    alone.train()
    assert_rows_close(of_setting(1), read_rows(tmp_path / "alone" / "metrics.csv"), f"{method} setting 1")
    for a, b in zip(jax.tree.leaves(members(resumed.state, 2, 2)), jax.tree.leaves(alone.state)):
        np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), rtol=1e-5, atol=1e-5)
    # and the settings did train differently
    learner = lambda i: jax.tree.leaves(members(resumed.state, i, 1).learner)  # noqa: E731
    assert any(not np.array_equal(a, b) for a, b in zip(learner(0), learner(2)))

    summary = json.loads((tmp_path / "part" / "summary.json").read_text())
    assert [s["label"] for s in summary["settings"]] == [sweep.label(0), sweep.label(1)]
    assert all(set(s["final_mean_episode_return_last10pct"]) == {"0", "1"} for s in summary["settings"])
    assert summary["best_setting"] in (sweep.label(0), sweep.label(1))

    if method == "maac":  # the comparison outputs of a sweep's run: one curve per setting
        assert compare.main(["--plot-only", str(tmp_path / "part")]) == 0
        curves = csv_rows(tmp_path / "part" / "curves.csv")
        assert sorted({r["method"] for r in curves}) == sorted(f"maac[{sweep.label(i)}]" for i in range(2))
        assert len(curves) == 2 * 2 * 4  # settings x seeds x batches
        final = (tmp_path / "part" / "final.md").read_text()
        assert all(f"maac[{sweep.label(i)}]" in final for i in range(2))
        assert (tmp_path / "part" / "curves.png").exists()
        # greedy evaluation of every member, named by its setting and seed
        assert evaluate.main([str(tmp_path / "part"), "--episodes", "2", "--no-gif"]) == 0
        report = json.loads((tmp_path / "part" / "eval" / "eval.json").read_text())["seeds"]
        assert list(report) == [f"{sweep.label(i)} seed {j}" for i in range(2) for j in range(2)]
        # the attention analysis of one setting: its rows of metrics.csv, its members' policies
        assert attention.main([str(tmp_path / "part"), "--setting", "1", "--n-episodes", "2"]) == 0
        d = tmp_path / "part" / "attention" / "setting1"
        with open(d / "entropy.csv", newline="") as f:
            got = {(r["seed"], r["episode"]): float(r["entropy"]) for r in csv.DictReader(f)
                   if (r["head"], r["agent"]) == ("1", "0")}
        logged = {(r["seed"], r["episodes"]): float(r["attention_entropy_head1_agent0"]) for r in rows
                  if r["setting"] == "1" and np.isfinite(float(r["attention_entropy_head1_agent0"]))}  # nan: no update yet
        assert got == logged and len({k[0] for k in got}) == 2
        partner = json.loads((d / "partner.json").read_text())
        assert partner["setting"] == 1 and partner["label"] == sweep.label(1) and partner["seeds"] == [0, 1]
        assert partner["episodes"] == 2 * 2  # seeds x episodes


def rover_tower_command(argv):
    return train_main("rover_tower", rover_tower.__doc__, argv, env_options=rover_tower._env_options)


def test_grid_and_zip_axes_and_labels():
    sweep = from_axes([("tau", (0.001, 0.01)), ("gamma", (0.95, 0.99))],
                      [("pi_lr", (1e-3, 1e-2)), ("q_lr", (2e-3, 2e-2))])
    assert sweep.fields == ("tau", "gamma", "pi_lr", "q_lr")
    assert sweep.n_settings == 8 and sweep.settings[0] == (0.001, 0.95, 1e-3, 2e-3)
    assert sweep.settings[1] == (0.001, 0.95, 1e-2, 2e-2)  # the last axis (the zipped pair) varies fastest
    assert sweep.settings[2] == (0.001, 0.99, 1e-3, 2e-3) and sweep.settings[7] == (0.01, 0.99, 1e-2, 2e-2)
    assert sweep.label(1) == "tau=0.001,gamma=0.95,pi_lr=0.01,q_lr=0.02"
    np.testing.assert_array_equal(sweep.member_values(3)["tau"], np.float32([0.001] * 12 + [0.01] * 12))
    assert Sweep.from_dict(json.loads(json.dumps(sweep.to_dict()))) == sweep
    assert parse_axis("q-lr=1e-3, 0.01") == ("q_lr", (1e-3, 0.01))
    # every method sweeps its float fields and none of its integer ones
    for name, spec in METHODS.items():
        floats = sweepable_fields(spec.config_class)
        assert "gamma" in floats and "pol_hidden_dim" not in floats, name
    assert {"tau", "pi_lr", "q_lr", "reward_scale", "attend_reg", "policy_clip"} <= set(sweepable_fields(
        get_method("maac").config_class))
    assert {"gumbel_temperature", "critic_clip", "policy_reg"} <= set(sweepable_fields(
        get_method("maddpg").config_class))
    assert {"td_lambda", "epsilon_start", "epsilon_finish", "grad_norm_clip"} <= set(sweepable_fields(
        get_method("coma").config_class))
    with pytest.raises(ValueError, match="sweep_fields: attend_heads cannot be swept for method maac"):
        make_train(tiny_config("maac"), sweep_fields=("attend_heads",))  # the Python API checks them too


TINY_FLAGS = ["--n-pairs", "2", "--n-landmarks", "3", "--n-rollouts", "3", "--episode-length", "5",
              "--buffer-size", "120", "--batch-size", "16", "--steps-per-update", "6", "--num-updates", "2",
              "--pol-hidden-dim", "16", "--critic-hidden-dim", "16", "--attend-heads", "2", "--n-episodes", "12",
              "--no-progress", "--no-plot"]


@pytest.mark.parametrize("flags, words", [
    (["--sweep", "attend_heads=1,2"], "--sweep: attend_heads fixes shapes or counts and cannot be swept; the "
                                      "sweepable fields of maac are pi_lr, q_lr, tau, gamma, reward_scale"),
    (["--sweep", "buffer_size=100,200"], "buffer_size fixes shapes or counts"),
    (["--sweep", "normalize_rewards=0,1"], "normalize_rewards is not a float hyper-parameter"),
    (["--sweep", "td_lambda=0.5,0.8"], "td_lambda is not a field of method maac; the sweepable fields of maac"),
    (["--sweep", "tau=0.01,2"], "--sweep: setting tau=2: tau must be in (0, 1], got 2.0"),
    (["--sweep", "tau=0.01,x"], "'x' is not a number"),
    (["--sweep", "tau"], "expected NAME=V1,V2"),
    (["--sweep-zip", "pi_lr=0.1,0.2", "--sweep-zip", "q_lr=0.1"], "paired lists must have equal lengths"),
    (["--sweep", "tau=0.01,0.1", "--sweep-zip", "tau=0.2,0.3"], "tau given more than once"),
    (["--sweep", "tau=0.01,0.01"], "a setting appears twice"),
    (["--tau", "0.1", "--sweep", "tau=0.01,0.1"], "tau given both as an option and in the sweep"),
])
def test_bad_sweep_arguments_are_one_line_errors(flags, words, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        rover_tower_command(TINY_FLAGS + ["--out", str(tmp_path)] + flags)
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and words in err and err.startswith("error:") and "\n" not in err, err
    assert not (tmp_path / "rover_tower").exists()  # nothing written


def test_resume_keeps_the_saved_sweep_and_the_memory_check_counts_every_setting(tmp_path, capsys, monkeypatch):
    config, sweep = tiny_config("coma"), sweep_of("coma")
    run = Run.create(config, options(), tmp_path / "run", sweep=sweep)  # config.json only, nothing trained
    assert json.loads((tmp_path / "run" / "config.json").read_text())["sweep"] == sweep.to_dict()
    with pytest.raises(SystemExit) as e:
        rover_tower_command(["--resume", str(tmp_path / "run"), "--sweep", "td_lambda=0.1,0.2"])
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and "its sweep is td_lambda=0.8,epsilon_finish=0.01,q_lr=0.0005; td_lambda=0.5" in err
    # a buffer per member: 2 settings x 2 seeds of COMA's one-batch buffer fit where 8 settings do not
    import maac_jax.buffer as buffer

    one = run.trainer.buffer.nbytes()
    monkeypatch.setattr(buffer, "available_memory_bytes", lambda: int(6 * one / buffer.FIT_FRACTION))
    Run.create(config, options(), tmp_path / "fits", sweep=Sweep(("q_lr",), ((1e-4,), (2e-4,), (3e-4,))))
    many = Sweep(("q_lr",), tuple((v,) for v in (1e-4, 2e-4, 3e-4, 4e-4)))
    with pytest.raises(ValueError, match=r"replay buffer \(8 buffers \(one per seed, or per setting and seed in a sweep\) x"):
        Run.create(config, options(), tmp_path / "many", sweep=many)


def test_attention_takes_one_setting_of_a_sweep_and_refuses_a_missing_or_unknown_one(tmp_path, capsys):
    assert attention.chosen_members([0, 1, 0, 1, 0, 1], 3, setting=1) == [2, 3]
    assert attention.chosen_members([5, 6, 5, 6], 2, seeds=[6], setting=1) == [3]
    assert attention.chosen_members([5, 6], 1, seeds=[5]) == [0]
    with pytest.raises(ValueError, match="a sweep of 2 settings: pick one with --setting"):
        attention.chosen_members([5, 6, 5, 6], 2)
    with pytest.raises(ValueError, match=r"the run has seeds \[5, 6\], none of \[7\]"):
        attention.chosen_members([5, 6, 5, 6], 2, seeds=[7], setting=0)
    # the command's one-line errors, on run folders with nothing trained (config.json only)
    config, sweep = tiny_config("maac"), sweep_of("maac")
    Run.create(config, options(), tmp_path / "swept", sweep=sweep)
    Run.create(config, options(), tmp_path / "plain")
    for argv, words in [([str(tmp_path / "swept")], f"is a sweep of 2 settings: pick one with --setting K (0: "
                                                    f"{sweep.label(0)}; 1: {sweep.label(1)})"),
                        ([str(tmp_path / "swept"), "--setting", "2"], "; got --setting 2"),
                        ([str(tmp_path / "plain"), "--setting", "0"], "--setting is for a sweep's run")]:
        with pytest.raises(SystemExit) as e:
            attention.main(argv)
        err = capsys.readouterr().err.strip()
        assert e.value.code == 2 and words in err and len(err.splitlines()) == 1, err
    # entropy rows of one setting only (two settings sharing seeds 0 and 1, told apart by their values)
    header = "seed,setting,tau,batch,episodes,attention_entropy_head0_agent0\n"
    body = "".join(f"{j},{i},{0.1 * (i + 1)},0,3,{10 * i + j}\n" for i in range(2) for j in range(2))
    (tmp_path / "metrics.csv").write_text(header + body)
    episodes, ent, used = attention.read_entropy(tmp_path / "metrics.csv", setting=1)
    assert list(episodes) == [3] and used == [0, 1] and ent[:, 0, 0, 0].tolist() == [10.0, 11.0]
    with pytest.raises(ValueError, match="no rows for seeds \\[4\\] of setting 0"):
        attention.read_entropy(tmp_path / "metrics.csv", seeds=[4], setting=0)


def test_compare_trains_every_method_as_the_sweep_and_draws_a_curve_per_setting(tmp_path, capsys):
    flags = ["--n-pairs", "2", "--n-landmarks", "3", "--n-rollouts", "3", "--episode-length", "5",
             "--num-updates", "2", "--pol-hidden-dim", "16", "--critic-hidden-dim", "16", "--chunk", "1",
             "--seeds", "2", "--n-episodes", str(N_EPISODES), "--no-progress", "--out", str(tmp_path)]
    sweep = sweep_of("coma")  # COMA's tiny sweep of the test above: the same program
    zipped = [a for f in sweep.fields for a in
              ("--sweep-zip", f"{f}={','.join(str(s[sweep.fields.index(f)]) for s in sweep.settings)}")]
    assert compare.main(["--env", "rover_tower", "--methods", "coma"] + flags + zipped) == 0
    (folder,) = (tmp_path / "compare" / "rover_tower").iterdir()
    assert json.loads((folder / "comparison.json").read_text())["sweep"] == sweep.to_dict()
    curves = csv_rows(folder / "curves.csv")
    assert sorted({r["method"] for r in curves}) == sorted(f"coma[{sweep.label(i)}]" for i in range(2))
    # the sweep's setting 0 is COMA's defaults: its curve is the pinned run's rewards
    pinned = read_rows(PINNED / "coma.csv")
    mine = sorted((r for r in curves if r["method"] == f"coma[{sweep.label(0)}]"),
                  key=lambda r: (int(r["seed"]), int(r["episode"])))
    assert float_differences([float(r["reward"]) for r in mine], [float(r["mean_episode_return"]) for r in pinned],
                             "rewards") == []
    with pytest.raises(SystemExit) as e:
        compare.main(["--resume", str(folder), "--sweep", "q_lr=0.1,0.2"])
    assert e.value.code == 2 and "--sweep cannot change on --resume" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:  # a field one of the methods cannot sweep: before anything trains
        compare.main(["--env", "rover_tower", "--methods", "maac", "coma", "--sweep", "tau=0.01,0.02"] + flags)
    err = capsys.readouterr().err
    assert e.value.code == 2 and "coma: --sweep: tau is not a field of method coma" in err
    assert list((tmp_path / "compare" / "rover_tower").iterdir()) == [folder]  # the refused one wrote nothing
