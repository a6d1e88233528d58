"""``experiments.reference_maddpg_curve`` without the reference: its report on given curves, and its shims.

The training half needs ``maddpg-pytorch`` and the fork (``results/README.md``
shows it run); here ``--report-only`` is run on synthetic curves whose window
means are known, and the ``gym`` shim is checked to dispatch as old gym did.
"""
from __future__ import annotations

import csv
import json
import sys
import types

import numpy as np
import pytest

from experiments import reference_maddpg_curve as R

EPISODES = np.arange(12, 1201, 12)  # 100 batches of 12


def write_reference(out, seeds):
    with open(out / "curve.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["seed", "episode_batch", "episodes", "reward"])
        w.writeheader()
        for s in seeds:
            for b, e in enumerate(EPISODES):
                w.writerow(dict(seed=s, episode_batch=b + 1, episodes=int(e), reward=-70.0 + s + 0.01 * e))
    config = dict(R.SCHEDULE, seed=seeds[0], model_name="seed1", n_training_threads=1)
    meta = dict(config=config, changed_defaults=[], vec_env="test", env={}, shims=[], maddpg_dir="-", mpe_dir="-",
                wall_s={str(s): 100.0 + s for s in seeds}, seeds=list(seeds))
    (out / "run.json").write_text(json.dumps(meta))


def write_ours(path, seeds, offset):
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["method", "seed", "episode", "reward"])
        w.writeheader()
        for s in seeds:
            for e in EPISODES:
                w.writerow(dict(method="maddpg", seed=s, episode=int(e), reward=-70.0 + offset + s + 0.01 * e))


def test_report_only_writes_the_windows_the_curves_imply(tmp_path, capsys):
    write_reference(tmp_path, [1, 2, 3])
    write_ours(tmp_path / "ours.csv", [0, 1, 2], offset=-2.0)
    R.main(["--report-only", "--out", str(tmp_path), "--ours", f"mine={tmp_path / 'ours.csv'}"])
    text = (tmp_path / "final.md").read_text()
    # the reference's final: per seed mean over episodes 1,092-1,200 (batches 91-100) of -70 + s + 0.01 e
    tail = EPISODES[-10:].mean() * 0.01
    final = np.mean([-70.0 + s + tail for s in (1, 2, 3)])
    assert f"| mean ± s.e. | {final:.3f} ± {np.std([1, 2, 3], ddof=1) / np.sqrt(3):.3f} |" in text
    # ours: seeds 0-2 and the offset -2, so ref - ours = 2 + 1 (seed labels differ by one) in every window
    # 601-1080: batches ending at 612..1080, mean episode 846, seeds' mean 2 (reference) and 1 - 2 (ours)
    assert "| 601-1080 | -59.540 ± 0.577 | -62.540 ± 0.577 | +3.000 |" in text
    assert text.count("| +3.000 |") == 5  # the first batch and the four windows (the last is the final's)
    assert (tmp_path / "curves.png").stat().st_size > 0
    rows = list(csv.DictReader(open(tmp_path / "curves.csv")))
    assert {r["method"] for r in rows} == {"maddpg-pytorch", "mine"} and len(rows) == 600


def test_ours_needs_a_label_and_the_grids_must_agree(tmp_path):
    write_reference(tmp_path, [1, 2])
    with pytest.raises(SystemExit, match="LABEL=CURVES_CSV"):
        R.main(["--report-only", "--out", str(tmp_path), "--ours", str(tmp_path / "ours.csv")])
    with open(tmp_path / "short.csv", "w") as f:  # batches of 10 episodes: not the reference's grid
        f.write("method,seed,episode,reward\n" + "".join(f"maddpg,0,{e},-70\n" for e in range(10, 1201, 10)))
    with pytest.raises(SystemExit, match="episode grids differ"):
        R.main(["--report-only", "--out", str(tmp_path), "--ours", f"x={tmp_path / 'short.csv'}"])


def test_gym_shim_dispatches_to_the_old_underscore_methods(monkeypatch):
    for name in ("gym", "gym.spaces", "gym.envs", "gym.envs.registration", "gym.error", "baselines",
                 "baselines.common", "baselines.common.vec_env", "tensorboardX"):
        monkeypatch.delitem(sys.modules, name, raising=False)
    try:
        import gymnasium  # noqa: F401  (the jaxmarl extra brings it; '.[dev]' alone does not)
    except ImportError:  # stand-ins for the modules the shim takes from gymnasium
        for name in ("gymnasium", "gymnasium.spaces", "gymnasium.envs", "gymnasium.envs.registration",
                     "gymnasium.error"):
            monkeypatch.setitem(sys.modules, name, types.ModuleType(name))
        sys.modules["gymnasium"].spaces = sys.modules["gymnasium.spaces"]
        sys.modules["gymnasium"].envs = sys.modules["gymnasium.envs"]
        sys.modules["gymnasium"].error = sys.modules["gymnasium.error"]
        sys.modules["gymnasium.envs"].registration = sys.modules["gymnasium.envs.registration"]
    names = R.install_shims()
    assert "gym" in names and "tensorboardX" in names
    import gym

    class Env(gym.Env):
        def _step(self, action):
            return ("step", action)

        def _reset(self):
            return "reset"

        def _seed(self, seed=None):
            return [seed]

    env = Env()
    assert env.step(3) == ("step", 3) and env.reset() == "reset" and env.seed(5) == [5]
    import tensorboardX

    w = tensorboardX.SummaryWriter("x")
    w.add_scalars("agent0/losses", {"vf_loss": 1.5}, 0)
    assert w.scalars["agent0/losses/vf_loss"][0][1:] == (0, 1.5)
    for name in names:  # leave no shim behind for other tests
        monkeypatch.delitem(sys.modules, name, raising=False)
