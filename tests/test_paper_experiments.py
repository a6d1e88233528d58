"""The paper's experiments as commands: compare, scalability, attention; TensorBoard logging.

Compiling dominates: one tiny comparison (MAAC and MAAC (Uniform), 2 seeds,
4 episode batches, with --tensorboard) is trained once per module; the
resume test reuses its compiled programs (same configs), the attention
command reads its MAAC run, and the scalability command's table and plot
arithmetic runs on runs whose metrics are written by hand.
"""
from __future__ import annotations

import csv
import json
import math
import sys

import numpy as np
import pytest

from experiments import _analysis as an
from experiments import attention, compare, comparison as comparisons, scalability
from maac_jax.runner import Run, RunOptions

# The sizes of tests/test_methods.py's TINY (and its runs' 2 seeds and chunks of 2 batches): in the default
# suite the runner's compiled programs of those tests are reused (maac_jax.programs.compiled).
TINY = ["--n-pairs", "2", "--n-landmarks", "3", "--n-rollouts", "3", "--n-episodes", "12", "--episode-length", "5",
        "--buffer-size", "120", "--batch-size", "16", "--steps-per-update", "6", "--num-updates", "2",
        "--hidden-dim", "16", "--attend-heads", "2", "--chunk", "2", "--checkpoint-every", "2", "--seeds", "2",
        "--no-progress"]
METHODS = ["--methods", "maac", "maac_uniform"]
N_BATCHES, N_SEEDS = 4, 2


def only_dir(path):
    (d,) = list(path.iterdir())
    return d


@pytest.fixture(scope="module")
def comparison(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare")
    assert compare.main(["--env", "rover_tower", *METHODS, *TINY, "--out", str(out), "--tensorboard"]) == 0
    return only_dir(out / "compare" / "rover_tower")


# -- compare -------------------------------------------------------------------------------------
def test_compare_writes_curves_figure_and_table(comparison, capsys):
    spec = json.loads((comparison / "comparison.json").read_text())
    assert [e["label"] for e in spec["entries"]] == ["maac", "maac_uniform"]
    for e in spec["entries"]:
        run = comparison / e["run"]
        assert (run / "metrics.csv").exists() and (run / "summary.json").exists() and (run / "checkpoints").is_dir()
    with open(comparison / "curves.csv", newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
    assert tuple(reader.fieldnames) == an.CURVE_COLUMNS
    assert len(rows) == 2 * N_SEEDS * N_BATCHES
    assert sorted({int(r["episode"]) for r in rows}) == [3, 6, 9, 12]
    # curves.csv holds the runs' metrics.csv mean_episode_return.
    with open(comparison / "runs" / "maac" / "metrics.csv", newline="") as f:
        metrics = {(int(r["seed"]), int(r["episodes"])): float(r["mean_episode_return"]) for r in csv.DictReader(f)}
    assert all(float(r["reward"]) == metrics[int(r["seed"]), int(r["episode"])] for r in rows if r["method"] == "maac")

    table = an.parse_md_table((comparison / "final.md").read_text())
    assert [r["method"] for r in table] == ["maac", "maac_uniform"]
    stats = an.final_stats(an.Curves.read(comparison / "curves.csv"))
    for r in table:
        mean, se = r["final reward (mean ± s.e.)"].split(" ± ")
        assert float(mean) == pytest.approx(stats[r["method"]]["mean"], abs=5e-4)
        assert float(se) == pytest.approx(stats[r["method"]]["se"], abs=5e-4)
        assert r["seeds"] == "2" and r["episodes averaged"] == "10-12"
    assert "last 10 %" in (comparison / "final.md").read_text()
    assert (comparison / "curves.png").stat().st_size > 5000

    # The figure: one line and one band per method, the metric and smoothing stated.
    from matplotlib.collections import PolyCollection

    fig = an.plot_curves(an.Curves.read(comparison / "curves.csv"), comparison / "again.png", "t", rollouts=3)
    ax = fig.axes[0]
    assert sum(isinstance(c, PolyCollection) for c in ax.collections) == 2
    assert len(ax.get_lines()) == 2
    text = " ".join(t.get_text() for t in fig.texts)
    assert "Student-t" in text and "moving average over 1 episode batch(es) (3 episodes)" in text and "averaged over agents" in text


def test_tiny_configs_are_those_of_test_methods(comparison):
    from test_methods import tiny_config  # pytest puts tests/ on sys.path

    spec = json.loads((comparison / "comparison.json").read_text())
    assert spec["n_episodes"] == 12
    for e in spec["entries"]:
        assert comparisons.entry_config(spec, e) == tiny_config(e["method"])


def test_plot_only_redraws_from_the_csv(comparison, capsys):
    (comparison / "curves.png").unlink()
    (comparison / "final.md").unlink()
    assert compare.main(["--plot-only", str(comparison)]) == 0
    assert (comparison / "curves.png").exists() and (comparison / "final.md").exists()
    assert not list(comparison.glob("final-last*"))
    # --final-episodes: the same table over a window of the user's choice, beside final.md.
    last10 = (comparison / "final.md").read_text()
    assert compare.main(["--plot-only", str(comparison), "--final-episodes", "6"]) == 0
    assert (comparison / "final.md").read_text() == last10
    text = (comparison / "final-last6.md").read_text()
    assert "over its last 6 episodes" in text
    stats = an.final_stats(an.Curves.read(comparison / "curves.csv"), last_episodes=6)
    for r in an.parse_md_table(text):
        assert r["episodes averaged"] == "7-12"
        assert float(r["final reward (mean ± s.e.)"].split(" ± ")[0]) == pytest.approx(stats[r["method"]]["mean"],
                                                                                       abs=5e-4)
    with open(comparison / "final-last6.csv", newline="") as f:
        assert [row["method"] for row in csv.DictReader(f)] == ["maac", "maac_uniform"]
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        compare.main(["--plot-only", str(comparison), "--final-episodes", "5"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "final episodes: 5 is not a whole number of maac's episode batches" in err
    assert not (comparison / "final-last5.md").exists()


def test_interrupted_comparison_resumed_gives_the_same_curves(comparison, tmp_path, monkeypatch, capsys):
    original = Run._chunk_fn
    calls = {"n": 0}

    def chunk_fn(self, n):
        fn = original(self, n)

        def wrapped(*args):
            calls["n"] += 1
            if calls["n"] == 4:  # maac: chunks 1-2 (finished); maac_uniform: chunk 3 done, chunk 4 interrupted
                raise KeyboardInterrupt
            return fn(*args)

        return wrapped

    monkeypatch.setattr(Run, "_chunk_fn", chunk_fn)
    assert compare.main(["--env", "rover_tower", *METHODS, *TINY, "--out", str(tmp_path), "--tensorboard"]) == 130
    directory = only_dir(tmp_path / "compare" / "rover_tower")
    assert "--resume" in capsys.readouterr().err
    assert not (directory / "curves.csv").exists()
    # --plot-only on the unfinished comparison: the finished method's outputs in partial/, the other named.
    assert compare.main(["--plot-only", str(directory)]) == 0
    assert "not finished: maac_uniform (partial)" in capsys.readouterr().out
    partial = an.Curves.read(directory / "partial" / "curves.csv")
    assert partial.labels == ["maac"]
    whole = an.Curves.read(comparison / "curves.csv")
    np.testing.assert_array_equal(partial.matrix("maac")[2], whole.matrix("maac")[2])
    assert [r["method"] for r in an.parse_md_table((directory / "partial" / "final.md").read_text())] == ["maac"]
    assert (directory / "partial" / "curves.png").exists()
    monkeypatch.setattr(Run, "_chunk_fn", original)
    maac_metrics = (directory / "runs" / "maac" / "metrics.csv").read_text()
    assert compare.main(["--resume", str(directory), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "maac: finished already, skipped" in out and "maac_uniform: resuming" in out
    assert "at episode 6" in out  # after its first chunk of 2 batches
    assert "estimated run time" in out and str(directory) in out
    assert (directory / "runs" / "maac" / "metrics.csv").read_text() == maac_metrics
    assert (directory / "curves.csv").read_text() == (comparison / "curves.csv").read_text()
    # Resuming a finished comparison retrains nothing.
    assert compare.main(["--resume", str(directory), "--no-progress"]) == 0
    assert capsys.readouterr().out.count("finished already, skipped") == 2


@pytest.mark.parametrize("argv, message", [
    (["--env", "rover_tower", "--methods", "nope"], "unknown method 'nope'"),
    (["--env", "rover_tower", "--methods", "maac", "--variant", "maac"], "bad variant spec 'maac'"),
    (["--env", "rover_tower", "--methods", "maac", "--variant", "maac:taux=1"], "unknown config field 'taux'"),
    (["--env", "rover_tower", "--methods", "maac", "--variant", "maac:tau=fast"], "bad variant value tau='fast'"),
    (["--env", "rover_tower", "--methods", "maac_uniform", "--variant", "maac_uniform:uniform_attention=false"],
     "method maac_uniform does not use uniform_attention"),
    (["--env", "rover_tower", "--methods", "maac", "--variant", "maac:tau=0.001", "--variant", "maac:tau=0.001"],
     "lists maac(tau=0.001) twice"),
    (["--env", "rover_tower", "--methods", "maac_uniform", "--uniform-attention"], "no compared method uses"),
    (["--methods", "maac"], "--env is required"),
    (["--env", "rover_tower", "--methods", "maac", "--final-episodes", "30"],
     "--final-episodes 30 must be a multiple of maac's 12 episodes per batch"),
])
def test_compare_errors_are_one_line(argv, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        compare.main(argv + ["--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert e.value.code == 2 and message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "compare").exists() or not any((tmp_path / "compare").rglob("comparison.json"))


def test_not_a_comparison_folder(tmp_path, capsys):
    for argv in (["--resume", str(tmp_path)], ["--plot-only", str(tmp_path)]):
        with pytest.raises(SystemExit):
            compare.main(argv)
        assert "is not a comparison folder" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        compare.main(["--resume", str(tmp_path), "--tau", "0.01"])
    assert "only --n-episodes may change" in capsys.readouterr().err


def test_variants_labels_and_configs(capsys):
    entries = comparisons.entries_from(["all"], ["maac:tau=0.005", "maac:batch-size=512,tau=0.005"])
    labels = [e.label for e in entries]
    assert labels[:2] == ["maac", "maac_uniform"] and labels[-2:] == ["maac(tau=0.005)",
                                                                      "maac(batch_size=512,tau=0.005)"]
    assert entries[-2].slug == "maac_tau=0.005"
    assert [e.label for e in comparisons.entries_from(["maac", "maac"], [])] == ["maac"]  # listed once
    configs = comparisons.entry_configs("rover_tower", entries, {"tau": 0.01, "td_lambda": 0.5},
                                        {"n_pairs": 2, "n_landmarks": 3})
    by = dict(zip(labels, configs))
    assert by["maac"].method.tau == 0.01 and by["maac(tau=0.005)"].method.tau == 0.005
    assert by["maac(batch_size=512,tau=0.005)"].batch_size == 512
    assert by["maac_uniform"].method.name == "maac_uniform" and by["coma"].method.td_lambda == 0.5
    assert all(c.env_params == {"n_pairs": 2, "n_landmarks": 3} for c in configs)


def test_run_time_estimate_scales_with_seeds_and_episodes():
    from maac_jax import default_config

    c = default_config("rover_tower")
    one = comparisons.estimate_seconds(c, 1, 240)  # 2,880 episodes
    assert one == pytest.approx(240 * comparisons.REFERENCE_SECONDS_PER_BATCH)  # the stated constant
    assert comparisons.estimate_seconds(c, 3, 240) == pytest.approx(3 * one)
    assert comparisons.estimate_seconds(c, 1, 480) == pytest.approx(2 * one)
    assert comparisons.estimate_seconds(c.replace(batch_size=2048), 1, 240) > 1.9 * one


# -- statistics against hand-worked examples -------------------------------------------------------
def test_t_interval_hand_worked():
    # Seeds 1, 2, 3: mean 2, sd 1, se 1/sqrt(3); t_{0.975, 2} = 4.302653 -> half-width 2.484138.
    mean, half = an.t_interval(np.array([[1.0, 10.0], [2.0, 10.0], [3.0, 10.0]]))
    np.testing.assert_allclose(mean, [2.0, 10.0])
    np.testing.assert_allclose(half, [4.302653 / math.sqrt(3), 0.0], rtol=1e-6)
    assert an.t_quantile(6) == pytest.approx(2.570582, rel=1e-6)  # 6 seeds: 5 degrees of freedom
    _, one = an.t_interval(np.array([[5.0]]))
    assert one[0] == 0.0


def test_final_stats_hand_worked():
    # 20 batches of 12 episodes; the last 10 % are batches 18 and 19 (episodes 217-240).
    rows = []
    for seed, tail in ((0, (1.0, 3.0)), (1, (5.0, 7.0))):
        for b in range(20):
            r = -100.0 if b < 18 else tail[b - 18]
            rows.append(dict(method="m", seed=seed, episode=12 * (b + 1), reward=r))
    stats = an.final_stats(an.Curves.from_rows(rows))["m"]
    # Seed means 2 and 6: mean 4, se = sd / sqrt(2) = 2.828427 / 1.414214 = 2.
    assert stats["per_seed"] == {0: 2.0, 1: 6.0}
    assert stats["mean"] == 4.0 and stats["se"] == pytest.approx(2.0)
    assert (stats["first_episode"], stats["last_episode"]) == (217, 240)
    # The last 36 episodes instead: batches 17-19, seed means (-100 + 1 + 3) / 3 and (-100 + 5 + 7) / 3.
    window = an.final_stats(an.Curves.from_rows(rows), last_episodes=36)["m"]
    assert window["per_seed"] == pytest.approx({0: -32.0, 1: -88.0 / 3})
    assert (window["first_episode"], window["last_episode"]) == (205, 240)
    for bad in (0, 30, 252):  # not whole batches, or more than the run
        with pytest.raises(ValueError, match=f"final episodes: {bad} is not a whole number"):
            an.final_stats(an.Curves.from_rows(rows), last_episodes=bad)


@pytest.mark.parametrize("n", [2, 12])
def test_a_sweeps_many_curves_each_look_different_and_the_legend_covers_none(n, tmp_path):
    # A sweep's grid plots more curves than matplotlib has colours: each curve gets its own
    # (colour, line style), and with more than LEGEND_INSIDE_MAX the legend sits beside the axes.
    rows = [dict(method=f"m{i}", seed=s, episode=12 * (b + 1), reward=float(i + s + b))
            for i in range(n) for s in (0, 1) for b in range(5)]
    fig = an.plot_curves(an.Curves.from_rows(rows), tmp_path / "c.png", "t", rollouts=12)
    ax = fig.axes[0]
    lines = ax.get_lines()
    assert len(lines) == n
    assert len({(ln.get_color(), ln.get_linestyle()) for ln in lines}) == n
    renderer = fig.canvas.get_renderer()
    legend, axes_box = ax.get_legend().get_window_extent(renderer), ax.get_window_extent(renderer)
    if n > an.LEGEND_INSIDE_MAX:
        assert legend.x0 >= axes_box.x1 and legend.x1 <= fig.bbox.x1  # beside the axes, inside the figure
    else:
        assert axes_box.x0 <= legend.x0 and legend.x1 <= axes_box.x1
    assert [an.curve_style(i) for i in (0, 9, 10, 21)] == [("C0", "-"), ("C9", "-"), ("C0", "--"), ("C1", ":")]
    an._pyplot().close(fig)


def test_range_normalisation_hand_worked():
    # Random -10, best (MAAC) 10, other 0: normalised 1 and 0.5, MAAC 100 % better.
    assert an.range_normalise(10.0, -10.0, 10.0) == 1.0
    assert an.range_normalise(0.0, -10.0, 10.0) == 0.5
    assert an.improvement(1.0, 0.5) == 1.0
    assert math.isnan(an.improvement(1.0, 0.0))
    with pytest.raises(ValueError, match="empty reward range"):
        an.range_normalise(0.0, 1.0, 1.0)
    rows = [dict(n_agents=4, method="maac", mean=10.0, random=-10.0),
            dict(n_agents=4, method="other", mean=0.0, random=-10.0),
            dict(n_agents=8, method="maac", mean=-2.0, random=-20.0),
            dict(n_agents=8, method="other", mean=-5.0, random=-20.0)]
    out, text = scalability.ctc_table(rows)
    # 8 agents: range -20..-2 (MAAC best); other (-5 + 20) / 18 = 0.8333, improvement 1 / 0.8333 - 1 = 20 %.
    assert "| 4 | -10.000 | 10.000 (maac) | 1.000 / 0.500, +100 % |" in text
    assert "| 8 | -20.000 | -2.000 (maac) | 1.000 / 0.833, +20 % |" in text
    assert "random policy" in text.split("\n")[0]
    assert {(r["n_agents"], r["method"]): round(r["normalised"], 4) for r in out} == \
        {(4, "maac"): 1.0, (4, "other"): 0.5, (8, "maac"): 1.0, (8, "other"): 0.8333}


# -- scalability ---------------------------------------------------------------------------------------
def _fake_training(reward_of):
    """A ``train_comparison`` writing hand-made metrics: reward ``reward_of(n_agents, label, seed)``."""
    def train_comparison(directory, progress=True, tensorboard=None, log=print):
        spec = comparisons.load_comparison(directory)
        for e in spec["entries"]:
            config = comparisons.entry_config(spec, e)
            n_agents = scalability.n_agents_of(spec["env"], config.env_params)
            run = directory / e["run"]
            run.mkdir(parents=True, exist_ok=True)
            with open(run / "metrics.csv", "w", newline="") as f:
                w = csv.writer(f)
                w.writerow(["seed", "batch", "episodes", "mean_episode_return"])
                for s in range(spec["n_seeds"]):
                    for b in range(comparisons.entry_batches(spec, e)):
                        w.writerow([s, b, (b + 1) * config.n_rollouts, reward_of(n_agents, e["label"], s)])
    return train_comparison


def test_scalability_ctc_table(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(comparisons, "train_comparison", _fake_training(
        lambda n, label, s: (5.0 if label == "maac" else 1.0) + s))
    argv = ["ctc", "--agents", "4", "8", *METHODS, "--seeds", "2", "--n-rollouts", "2", "--n-episodes", "20",
            "--episode-length", "5", "--random-episodes", "20", "--no-progress", "--out", str(tmp_path)]
    assert scalability.main(argv) == 0
    out = capsys.readouterr().out
    assert "estimated run time" in out and "scalability folder" in out
    d = only_dir(tmp_path / "scalability" / "ctc")
    text = (d / "table.md").read_text()
    rows = an.parse_md_table(text)
    assert [r["agents"] for r in rows] == ["4", "8"]
    for r, size in zip(rows, ("agents4", "agents8")):
        low = json.loads((d / size / "random.json").read_text())["mean"]
        # Final rewards: maac 5.5, maac_uniform 1.5 (seeds 0 and 1); range low..5.5.
        other = (1.5 - low) / (5.5 - low)
        assert r["random policy"] == f"{low:.3f}" and r["best final reward"] == "5.500 (maac)"
        assert r[next(k for k in r if k.startswith("maac vs"))] == f"1.000 / {other:.3f}, {100 * (1 / other - 1):+.0f} %"
    with open(d / "scalability.csv", newline="") as f:
        assert len(list(csv.DictReader(f))) == 4
    for size in ("agents4", "agents8"):
        assert (d / size / "curves.png").exists() and (d / size / "final.md").exists()
    # Resuming (its --methods default must not count as a change) continues the same experiment.
    assert scalability.main(["--resume", str(d), "--no-progress"]) == 0
    assert (d / "table.md").read_text() == text
    with pytest.raises(SystemExit):
        scalability.main(["--resume", str(d), "--methods", "maac"])
    assert "--methods cannot change on --resume" in capsys.readouterr().err


def test_scalability_table_when_no_method_beats_the_random_policy():
    # 4 agents: random -7.5, both methods below it (an early budget); 8 agents: the normal case.
    rows = [dict(n_agents=4, method="maac", mean=-10.0, random=-7.5), dict(n_agents=4, method="b", mean=-10.5, random=-7.5),
            dict(n_agents=8, method="maac", mean=-2.0, random=-6.0), dict(n_agents=8, method="b", mean=-4.0, random=-6.0)]
    out, text = scalability.ctc_table(rows)
    table = an.parse_md_table(text)
    assert table[0]["maac vs b: normalised (maac / b), improvement"] == "n/a (no method above the random policy)"
    assert table[1]["maac vs b: normalised (maac / b), improvement"] == "1.000 / 0.500, +100 %"
    assert all(math.isnan(r["normalised"]) for r in out if r["n_agents"] == 4)


def test_scalability_rover_tower_plot(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(comparisons, "train_comparison", _fake_training(lambda n, label, s: n + (label == "maac") + s))
    argv = ["rover_tower", "--pairs", "2", "3", *METHODS, "--seeds", "2", "--n-rollouts", "2", "--n-episodes", "20",
            "--episode-length", "5", "--no-progress", "--out", str(tmp_path)]
    assert scalability.main(argv) == 0
    d = only_dir(tmp_path / "scalability" / "rover_tower")
    assert json.loads((d / "pairs3" / "comparison.json").read_text())["entries"][0]["config"]["env_kwargs"] == \
        {"n_pairs": 3, "n_landmarks": 5}
    fig = scalability.write_outputs(d)
    ax = fig.axes[0]
    assert len(ax.containers) == 2  # one error-bar line per method
    xs = sorted(ax.containers[0].lines[0].get_xdata())
    assert xs == [4, 6]
    with open(d / "scalability.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    got = {(int(r["n_agents"]), r["method"]): (float(r["mean"]), float(r["ci95"])) for r in rows}
    # Seeds 0 and 1: mean n + [maac] + 0.5, t-interval half-width 12.7062 * 0.7071 / 1.4142 = 6.3531.
    assert got[(6, "maac")][0] == 7.5 and got[(4, "maac_uniform")][0] == 4.5
    assert got[(4, "maac")][1] == pytest.approx(12.706205 * 0.5, rel=1e-6)
    assert scalability.main(["--plot-only", str(d)]) == 0


# -- attention --------------------------------------------------------------------------------------------
def test_rover_attention_matrix_on_hand_built_weights():
    # 2 pairs (agents: rovers 0, 1; towers 2, 3), 3 episodes of 2 steps, 2 heads.
    # tower_rover[e]: the rover of each tower.  Episode 0: tower 0 - rover 0; episodes 1, 2: tower 0 - rover 1.
    tower_rover = np.array([[0, 1], [1, 0], [1, 0]])
    e, t, h, a = 3, 2, 2, 4
    w = np.zeros((e, t, h, a, a))
    for ep in range(e):
        for r in range(2):
            partner = int(np.flatnonzero(tower_rover[ep] == r)[0])
            # head 0 attends the partner tower (0.6) over the other (0.1); head 1 always tower 0 (0.5 / 0.2).
            w[ep, :, 0, r, 2 + partner], w[ep, :, 0, r, 2 + 1 - partner] = 0.6, 0.1
            w[ep, :, 1, r, 2], w[ep, :, 1, r, 3] = 0.5, 0.2
    w[1, 0, 0, 0, 3], w[1, 1, 0, 0, 3] = 0.2, 1.0  # rover 0 on its partner (tower 1) varies: the mean 0.6 counts
    res = attention.rover_attention(w, tower_rover)
    assert res["counts"].tolist() == [[1, 2], [2, 1]]
    np.testing.assert_allclose(res["matrix"][0, 0], [[0.6, 0.1], [0.1, 0.6]])
    np.testing.assert_allclose(res["matrix"][1, 1], [[0.5, 0.2], [0.5, 0.2]])
    np.testing.assert_allclose(res["all_rovers"][0], [[0.6, 0.1], [0.1, 0.6]])
    # head 0: always the partner; head 1: tower 0, the partner in 3 of 6 (rover, episode) pairs.
    np.testing.assert_allclose(res["partner_fraction"], [1.0, 0.5])
    # Heads averaged: partner 0 -> (0.6 + 0.5, 0.1 + 0.2) picks 0; partner 1 -> (0.1 + 0.5, 0.6 + 0.2) picks 1.
    assert res["partner_fraction_mean_heads"] == 1.0

    # 3 pairs, a pairing that is not its own inverse: towers 0, 1, 2 with rovers 1, 2, 0, so rover 0's
    # partner is tower 2.  One head attends the partner (0.5; 0.1 on the other towers).
    w = np.zeros((1, 1, 1, 6, 6))
    for r, partner in ((0, 2), (1, 0), (2, 1)):
        w[0, 0, 0, r, 3:] = 0.1
        w[0, 0, 0, r, 3 + partner] = 0.5
    res = attention.rover_attention(w, np.array([[1, 2, 0]]))
    np.testing.assert_allclose(res["matrix"][0, 0, 2], [0.1, 0.1, 0.5])
    assert np.isnan(res["matrix"][0, 0, 0]).all() and res["counts"][0].tolist() == [0, 0, 1]
    assert res["partner_fraction"].tolist() == [1.0]


def test_attention_command_on_the_maac_run(comparison, monkeypatch, capsys):
    # A hand-built critic: the trained critic with zero selector and key weights, so that every attention
    # logit is 0 and each weight exactly 1/(N-1) = 1/3.  Every tower then ties for the most attended, the
    # first (tower 0) wins, and tower 0 is the partner of exactly one of the 2 rovers in every episode.
    real = attention.critic_weights

    def zero_attention(trainer, params, obs, actions):
        return real(trainer, {**params, "selector": params["selector"] * 0, "key": params["key"] * 0}, obs, actions)

    monkeypatch.setattr(attention, "critic_weights", zero_attention)
    run = comparison / "runs" / "maac"
    assert attention.main([str(run), "--n-episodes", "3"]) == 0
    out = capsys.readouterr().out
    assert "most-attended tower is its partner: head 0: 0.500, head 1: 0.500; heads averaged: 0.500" in out
    assert "log(4-1)" in out and "estimated run time" in out
    d = run / "attention"
    for name in ("entropy.csv", "entropy.png", "rover_attention.csv", "rover_attention.png", "partner.json"):
        assert (d / name).stat().st_size > 0, name
    with open(d / "entropy.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    batches = len({r["episode"] for r in rows})
    assert 1 <= batches <= N_BATCHES and len(rows) == N_SEEDS * batches * 2 * 4  # seeds x batches x heads x agents
    with open(run / "metrics.csv", newline="") as f:
        logged = {(r["seed"], r["episodes"]): r["attention_entropy_head1_agent2"] for r in csv.DictReader(f)}
    assert all(float(r["entropy"]) == float(logged[r["seed"], r["episode"]])
               for r in rows if (r["head"], r["agent"]) == ("1", "2"))
    with open(d / "rover_attention.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == (2 + 1) * 2 * 2 * 2  # (rovers + all) x heads x partner x tower
    seen = [float(r["weight"]) for r in rows if r["episodes"] != "0"]  # NaN: a pairing that never occurred
    assert len(seen) >= 8
    np.testing.assert_allclose(seen, 1 / 3, rtol=1e-6)
    assert sum(int(r["episodes"]) for r in rows if r["rover"] != "all") == 2 * 2 * N_SEEDS * 3 * 2  # heads x towers
    summary = json.loads((d / "partner.json").read_text())
    assert summary["episodes"] == N_SEEDS * 3 and summary["chance"] == 0.5
    assert summary["partner_fraction_per_head"] == [0.5, 0.5] and summary["partner_fraction_mean_over_heads"] == 0.5


def test_attention_errors(tmp_path, capsys):
    with pytest.raises(SystemExit):
        attention.main([str(tmp_path)])
    assert "not a run folder" in capsys.readouterr().err
    (tmp_path / "metrics.csv").write_text("seed,batch,episodes,mean_episode_return,critic_loss\n0,0,12,1.0,2.0\n")
    with pytest.raises(ValueError, match="no attention entropy: not a run of an attention method"):
        attention.read_entropy(tmp_path / "metrics.csv")


# -- TensorBoard ----------------------------------------------------------------------------------------
def test_tensorboard_tags_follow_the_original_code():
    from maac_jax.tensorboard import tensorboard_tag

    assert tensorboard_tag("return_agent3") == "agent3/mean_episode_rewards"
    assert tensorboard_tag("critic_loss") == "losses/q_loss"
    assert tensorboard_tag("critic_grad_norm") == "grad_norms/q"
    assert tensorboard_tag("policy_loss_agent1") == "agent1/losses/pol_loss"
    assert tensorboard_tag("policy_grad_norm_agent0") == "agent0/grad_norms/pi"
    assert tensorboard_tag("entropy_agent2") == "agent2/policy_entropy"
    assert tensorboard_tag("attention_entropy_head1_agent3") == "agent3/attention/head1_entropy"
    assert tensorboard_tag("mean_episode_return") == "maac_jax/mean_episode_return"


def test_tensorboard_event_files_hold_the_metrics(comparison):
    from maac_jax.tensorboard import read_scalars

    run = comparison / "runs" / "maac"
    scalars = read_scalars(run / "tensorboard")
    with open(run / "metrics.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["seed"] == "1"]
    got = scalars["seed1/agent0/mean_episode_rewards"]
    assert got == [(int(r["episodes"]), pytest.approx(float(r["return_agent0"]))) for r in rows]
    for tag in ("losses/q_loss", "agent1/losses/pol_loss", "agent3/attention/head1_entropy",
                "agent0/policy_entropy", "maac_jax/mean_episode_return", "maac_jax/n_updates"):
        assert f"seed0/{tag}" in scalars, tag
    assert not any(t.endswith(("/seed", "/batch", "/episodes", "/wall_time")) for t in scalars)


def test_tensorboard_without_tensorboardx_is_a_one_line_error(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "tensorboardX", None)
    with pytest.raises(ValueError, match="needs tensorboardX"):
        RunOptions(tensorboard=True)
    from experiments import rover_tower
    from experiments.common import main as train_main

    with pytest.raises(SystemExit) as e:
        train_main("rover_tower", rover_tower.__doc__, ["--tensorboard", "--n-episodes", "12", "--out", str(tmp_path)],
                   env_options=rover_tower._env_options)
    err = capsys.readouterr().err
    assert e.value.code == 2 and "pip install 'maac-jax[tensorboard]'" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "rover_tower").exists() or not list((tmp_path / "rover_tower").rglob("metrics.csv"))


# -- folders written by the version before the per-method configs -------------------------------------
RESULTS = __import__("pathlib").Path(__file__).resolve().parents[1] / "results"


@pytest.mark.parametrize("folder, command", [("rover_tower_compare", "compare"), ("coop_nav_compare", "compare"),
                                             ("rover_tower_scalability", "scalability"),
                                             ("ctc_scalability", "scalability")])
def test_committed_results_still_redraw_with_plot_only(folder, command, tmp_path):
    import shutil

    copy = tmp_path / folder
    shutil.copytree(RESULTS / folder, copy)
    for png in copy.rglob("*.png"):
        png.unlink()
    tables = {p.relative_to(copy): p.read_text() for p in copy.rglob("final.md")}
    argv = ["--plot-only", str(copy)] + (["--final-episodes", "480"] if folder == "rover_tower_compare" else [])
    assert (compare if command == "compare" else scalability).main(argv) == 0
    assert list(copy.rglob("*.png"))
    assert {p.relative_to(copy): p.read_text() for p in copy.rglob("final.md")} == tables  # same numbers
    if folder == "rover_tower_compare":
        assert (copy / "final-last480.md").read_text() == (RESULTS / folder / "final-last480.md").read_text()


def test_an_old_comparison_is_refused_on_resume_with_one_line(tmp_path, capsys):
    import shutil

    shutil.copytree(RESULTS / "coop_nav_compare", tmp_path / "old")
    with pytest.raises(SystemExit) as e:
        compare.main(["--resume", str(tmp_path / "old"), "--no-progress"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and len(err.strip().splitlines()) == 1
    assert "written before each method had its own config" in err and "--plot-only" in err
