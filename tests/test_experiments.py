"""The command lines: a tiny training run, its evaluation, and clear errors for bad options."""
from __future__ import annotations

import csv
import json

import pytest

from experiments import ctc, evaluate
from experiments.common import main as train_main

TINY = ["--n-agents", "4", "--n-rollouts", "2", "--n-episodes", "6", "--episode-length", "10",
        "--batch-size", "8", "--buffer-size", "200", "--steps-per-update", "4", "--num-updates", "1",
        "--pol-hidden-dim", "8", "--critic-hidden-dim", "8", "--attend-heads", "2",
        "--chunk", "2", "--checkpoint-every", "2", "--no-progress", "--seeds", "2"]


def test_ctc_command_trains_writes_outputs_and_evaluates(tmp_path, capsys):
    rc = train_main("ctc", ctc.__doc__, TINY + ["--out", str(tmp_path)], env_options=ctc._env_options)
    assert rc == 0
    (run_dir,) = list((tmp_path / "ctc").iterdir())
    saved = json.loads((run_dir / "config.json").read_text())
    assert saved["config"]["env_kwargs"] == {"n_agents": 4} and saved["options"]["n_seeds"] == 2
    with open(run_dir / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 * 3  # 2 seeds x 3 episode batches
    assert {"mean_episode_return", "return_agent3", "attention_entropy_head1_agent3", "critic_loss"} <= set(rows[0])
    assert (run_dir / "learning_curve.png").stat().st_size > 1000
    assert json.loads((run_dir / "summary.json").read_text())["episodes"] == 6
    assert sorted(int(p.name) for p in (run_dir / "checkpoints").iterdir() if p.name.isdigit())[-1] == 3

    assert evaluate.main([str(run_dir), "--episodes", "3"]) == 0
    out = capsys.readouterr().out
    assert "mean episode reward" in out
    result = json.loads((run_dir / "eval" / "eval.json").read_text())
    assert len(result["seeds"]) == 2 and result["checkpoint_batches"] == 3
    assert (run_dir / "eval" / "episode.gif").stat().st_size > 0


@pytest.mark.parametrize("args, message", [
    (["--attend-heads", "3"], "attend_heads (3) must divide critic_hidden_dim"),
    (["--batch-size", "5000", "--buffer-size", "1000"], "larger than the replay buffer"),
    (["--n-rollouts", "0"], "n_rollouts must be >= 1"),
])
def test_bad_options_exit_with_a_clear_message(tmp_path, capsys, args, message):
    with pytest.raises(SystemExit) as e:
        train_main("ctc", ctc.__doc__, ["--out", str(tmp_path), "--no-progress"] + args,
                   env_options=ctc._env_options)
    assert e.value.code == 2
    assert message in capsys.readouterr().err


def test_evaluate_on_a_folder_that_is_no_run(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        evaluate.main([str(tmp_path)])
    assert e.value.code == 2 and "not a run folder" in capsys.readouterr().err


def test_every_option_has_help_from_the_config_docstring(capsys):
    import dataclasses

    from maac_jax.config import MAACConfig, field_docs

    docs = field_docs()
    for f in dataclasses.fields(MAACConfig):
        assert docs.get(f.name), f"MAACConfig.{f.name} is not documented under Attributes:"
    assert docs["tau"].startswith("soft target update rate")
    with pytest.raises(SystemExit):
        train_main("ctc", ctc.__doc__, ["--help"])
    out = capsys.readouterr().out
    assert "soft target update rate" in out and "(default: 0.001)" in out


def test_sigterm_is_handled_like_ctrl_c():
    # The runner saves a checkpoint on KeyboardInterrupt (tests/test_checkpoint.py);
    # experiments turn SIGTERM (kill, timeout, schedulers) into one.
    import os
    import signal

    from experiments.common import sigterm_as_interrupt

    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt):
        with sigterm_as_interrupt():
            os.kill(os.getpid(), signal.SIGTERM)
            import time

            time.sleep(5)  # the handler raises long before this ends
    assert signal.getsignal(signal.SIGTERM) is before
