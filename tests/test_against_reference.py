"""experiments/against_reference.py on hand-made folders: windows, margins, refusals."""
from __future__ import annotations

import csv
import json

import pytest

from experiments import against_reference as ar


def write_reference(folder, per_seed):
    folder.mkdir()
    with open(folder / "curve.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["seed", "update", "env_steps", "wall_s", "raw_return", "return"])
        for seed, values in per_seed.items():
            for i, v in enumerate(values):
                w.writerow([seed, i + 1, 100 * (i + 1), 0.5 * (i + 1), v * 3, v])
    (folder / "run.json").write_text(json.dumps({"seeds": {str(s): {"compile_s": 2.0} for s in per_seed}}))


def write_ours(folder, rows, sweep=None):
    folder.mkdir()
    (folder / "config.json").write_text(json.dumps({"config": {"method": {"name": "maac"}}, "sweep": sweep}))
    with open(folder / "metrics.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["seed", "batch", "episodes", "env_steps", "mean_episode_return", "wall_time"])
        w.writerows(rows)


def test_windows_means_and_margins(tmp_path, capsys):
    write_reference(tmp_path / "ref", {0: [-10.0, -8.0, -6.0, -4.0], 1: [-12.0, -8.0, -6.0, -2.0]})
    # Our batches every 50 steps: windows (0, 100], (100, 200], (200, 300]; two seeds trained together.
    rows = []
    for seed, vals in ((0, [-9, -7, -8, -6, -5, -5]), (1, [-11, -9, -6, -6, -7, -3])):
        for b, v in enumerate(vals):
            rows.append([seed, b, 0, 50 * (b + 1), v, 10.0 * (b + 1)])
    write_ours(tmp_path / "ours", rows)
    assert ar.main(["--reference", f"{tmp_path / 'ref'}:REF", "--ours", f"{tmp_path / 'ours'}:US",
                    "--out", str(tmp_path / "out")]) == 0
    with open(tmp_path / "out" / "points.csv") as f:
        points = list(csv.DictReader(f))
    # The common budget: 3 windows (ours ends at 300 steps).
    assert [p["env_steps"] for p in points] == ["100", "200", "300"]
    # Seed 0: windows -8, -7, -5; seed 1: -10, -6, -5 -> means -9, -6.5, -5. Reference: -11, -8, -6.
    assert [float(p["US mean"]) for p in points] == [-9.0, -6.5, -5.0]
    assert [float(p["REF mean"]) for p in points] == [-11.0, -8.0, -6.0]
    # Wall per seed: our window's last wall_time over 2 seeds; the reference's run time plus its compile.
    assert [float(p["US wall_s"]) for p in points] == [10.0, 20.0, 30.0]
    assert [float(p["REF wall_s"]) for p in points] == [2.5, 3.0, 3.5]
    table = (tmp_path / "out" / "table.md").read_text()
    assert "- US at or above REF at 3 of 3 windows; smallest margin +1.000 at 300 steps" in table
    assert (tmp_path / "out" / "curves.png").stat().st_size > 1000


def test_a_sweep_and_a_missing_column_are_refused(tmp_path, capsys):
    write_reference(tmp_path / "ref", {0: [-1.0]})
    write_ours(tmp_path / "sweep", [[0, 0, 0, 100, -1.0, 1.0]], sweep={"fields": ["tau"]})
    with pytest.raises(SystemExit) as e:
        ar.main(["--reference", str(tmp_path / "ref"), "--ours", str(tmp_path / "sweep"), "--out", str(tmp_path / "o")])
    assert e.value.code == 2 and "is a sweep" in capsys.readouterr().err
    write_ours(tmp_path / "plain", [[0, 0, 0, 100, -1.0, 1.0]])
    with pytest.raises(SystemExit) as e:
        ar.main(["--reference", str(tmp_path / "ref"), "--ours", str(tmp_path / "plain"), "--metric", "win_rate",
                 "--out", str(tmp_path / "o")])
    assert e.value.code == 2 and "curve.csv has no win_rate column" in capsys.readouterr().err
