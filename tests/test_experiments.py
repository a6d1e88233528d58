"""The command lines: a tiny training run, its evaluation, and clear errors for bad options."""
from __future__ import annotations

import csv
import json
import shutil

import pytest

from experiments import ctc, evaluate
from experiments.common import main as train_main

TINY = ["--n-agents", "4", "--n-rollouts", "2", "--n-episodes", "6", "--episode-length", "10",
        "--batch-size", "8", "--buffer-size", "200", "--steps-per-update", "4", "--num-updates", "1",
        "--pol-hidden-dim", "8", "--critic-hidden-dim", "8", "--attend-heads", "2",
        "--chunk", "2", "--checkpoint-every", "2", "--no-progress", "--seeds", "2"]


def rows_of(run_dir):
    with open(run_dir / "metrics.csv") as f:
        return list(csv.DictReader(f))


def values(rows):
    return sorted((r["seed"], r["batch"], r["mean_episode_return"], r["critic_loss"]) for r in rows)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A finished tiny CTC run (3 episode batches, checkpoints at 2 and 3)."""
    out = tmp_path_factory.mktemp("runs")
    assert train_main("ctc", ctc.__doc__, TINY + ["--out", str(out)], env_options=ctc._env_options) == 0
    (run_dir,) = list((out / "ctc").iterdir())
    return run_dir


def test_ctc_command_trains_writes_outputs_and_evaluates(trained, capsys):
    run_dir = trained
    saved = json.loads((run_dir / "config.json").read_text())
    assert saved["config"]["env_kwargs"] == {"n_agents": 4} and saved["options"]["n_seeds"] == 2
    rows = rows_of(run_dir)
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


def one_line_error(capsys, code, *fragments):
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    for f in fragments:
        assert f in err, err


def bad_run_folders(tmp_path):
    """(folder, what the error must say) for folders resume and evaluate must refuse."""
    (tmp_path / "notjson").mkdir()
    (tmp_path / "notjson" / "config.json").write_text("{config: 1}")
    (tmp_path / "badcfg").mkdir()
    (tmp_path / "badcfg" / "config.json").write_text(json.dumps({"config": {"method": {"name": "maac", "tau": 7.0}}, "options": {}}))
    (tmp_path / "afile").write_text("x")
    return [
        (tmp_path / "nonexistent", [str(tmp_path / "nonexistent"), "does not exist"]),
        (tmp_path / "afile", [str(tmp_path / "afile"), "not a directory"]),
        (tmp_path, [str(tmp_path), "not a run folder (no config.json)"]),
        (tmp_path / "notjson", [str(tmp_path / "notjson" / "config.json"), "not valid JSON", "line 1 column 2"]),
        (tmp_path / "badcfg", [str(tmp_path / "badcfg" / "config.json"), "invalid configuration", "tau"]),
    ]


def test_resume_and_evaluate_errors_are_one_line_naming_the_path(tmp_path, capsys):
    for folder, fragments in bad_run_folders(tmp_path):
        with pytest.raises(SystemExit) as e:
            train_main("ctc", ctc.__doc__, ["--resume", str(folder)], env_options=ctc._env_options)
        one_line_error(capsys, e.value.code, *fragments)
        with pytest.raises(SystemExit) as e:
            evaluate.main([str(folder)])
        one_line_error(capsys, e.value.code, *fragments)


def test_resume_refuses_options_it_cannot_honour(trained, capsys):
    for argv, named in [
        (["--batch-size=16"], ["--batch-size (saved 8, given 16)"]),
        (["--seeds", "3", "--tau", "0.5"], ["--seeds (saved 2, given 3)", "--tau (saved 0.001, given 0.5)"]),
        (["--n-agents=8", "--no-normalize-rewards"], ["--n-agents (saved 4, given 8)", "--normalize-rewards"]),
        (["--out", "elsewhere"], ["--out (saved"]),
    ]:
        with pytest.raises(SystemExit) as e:
            train_main("ctc", ctc.__doc__, ["--resume", str(trained)] + argv, env_options=ctc._env_options)
        one_line_error(capsys, e.value.code, "cannot change", *named)
    with pytest.raises(SystemExit) as e:
        train_main("coop_nav", "", ["--resume", str(trained)])
    one_line_error(capsys, e.value.code, "is a ctc run")
    for preset in ("paper", "tuned"):  # even the preset the run was made with: the saved settings are its own
        with pytest.raises(SystemExit) as e:
            train_main("ctc", ctc.__doc__, ["--resume", str(trained), "--preset", preset], env_options=ctc._env_options)
        one_line_error(capsys, e.value.code, "--preset chooses a new run's settings", str(trained))


def test_resume_honours_length_cadence_and_chunk_in_any_spelling(trained, tmp_path, capsys):
    run_dir = tmp_path / "run"
    shutil.copytree(trained, run_dir)
    (run_dir / "learning_curve.png").unlink()
    # Given with the values of the saved run, the other options are accepted (no-ops).
    argv = [f"--resume={run_dir}", "--n-episodes=14", "--checkpoint-every=4", "--chunk", "1", "--no-plot",
            "--no-save-buffer", "--batch-size", "8", "--n-agents=4", "--seeds=2"]
    assert train_main("ctc", ctc.__doc__, argv, env_options=ctc._env_options) == 0
    assert "resuming" in capsys.readouterr().err
    assert len(rows_of(run_dir)) == 2 * 7
    steps = sorted(int(p.name) for p in (run_dir / "checkpoints").iterdir() if p.name.isdigit())
    assert steps == [4, 7]  # the new cadence (and keep_checkpoints=2)
    assert not (run_dir / "checkpoints" / "7" / "buffer").exists()
    assert not (run_dir / "learning_curve.png").exists()
    saved = json.loads((run_dir / "config.json").read_text())
    assert saved["options"]["n_episodes"] == 14
    assert (saved["options"]["checkpoint_every"], saved["options"]["chunk_batches"]) == (4, 1)
    assert (saved["options"]["plot"], saved["options"]["save_buffer"]) == (False, False)


@pytest.mark.parametrize("donate", [False, True])
def test_errors_during_training_keep_their_traceback_after_a_checkpoint(donate, trained, tmp_path, monkeypatch,
                                                                        capsys):
    # A ValueError from inside training is a bug to show, not a configuration error to summarise.
    # Without donation the emergency checkpoint holds the last completed chunk; with it (the default)
    # that chunk's buffer went into the failing one, so the last periodic checkpoint is what is left.
    from maac_jax import runner

    real, calls = runner.metric_rows, []

    def failing(*args, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise ValueError("a bug in the host loop")
        return real(*args, **kw)

    monkeypatch.setattr(runner, "metric_rows", failing)
    with pytest.raises(ValueError, match="a bug in the host loop"):
        train_main("ctc", ctc.__doc__, TINY + ["--out", str(tmp_path / "once"), "--checkpoint-every", "0",
                                               "--donate" if donate else "--no-donate"],
                   env_options=ctc._env_options)
    (run_dir,) = list((tmp_path / "once" / "ctc").iterdir())
    if donate:  # nothing saved, and it says so
        assert not (run_dir / "checkpoints").exists() or not any((run_dir / "checkpoints").iterdir())
        assert "no checkpoint of batch 2 (the chunk after it took its replay buffer" in capsys.readouterr().err
        calls.clear()
        with pytest.raises(ValueError, match="a bug in the host loop"):  # with a periodic checkpoint at 2
            train_main("ctc", ctc.__doc__, TINY + ["--out", str(tmp_path)], env_options=ctc._env_options)
        (run_dir,) = list((tmp_path / "ctc").iterdir())
    monkeypatch.setattr(runner, "metric_rows", real)
    steps = sorted(int(p.name) for p in (run_dir / "checkpoints").iterdir() if p.name.isdigit())
    assert steps == [2]
    assert train_main("ctc", ctc.__doc__, ["--resume", str(run_dir)], env_options=ctc._env_options) == 0
    assert values(rows_of(run_dir)) == values(rows_of(trained))


def test_configuration_errors_come_before_the_run_folder(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        train_main("ctc", ctc.__doc__, TINY + ["--out", str(tmp_path), "--buffer-size", str(10**12)],
                   env_options=ctc._env_options)
    one_line_error(capsys, e.value.code, "replay buffer", "GiB")
    assert not (tmp_path / "ctc").exists()


def test_every_option_has_help_from_the_config_docstrings(capsys):
    from maac_jax.cli import all_fields, method_docs
    from maac_jax.config import SHARED_FIELDS, TrainConfig, field_docs
    from maac_jax.methods import METHODS

    shared = field_docs(TrainConfig)
    for name in SHARED_FIELDS:
        assert shared.get(name), f"TrainConfig.{name} is not documented under Attributes:"
    for method, spec in METHODS.items():
        docs = method_docs(spec.config_class)
        for name in spec.config_class.field_names():
            assert docs.get(name), f"{spec.config_class.__name__}.{name} ({method}) is not documented"
    assert all(doc for _, doc in all_fields().values())
    assert method_docs(METHODS["maac"].config_class)["tau"].startswith("soft target update rate")
    with pytest.raises(SystemExit):
        train_main("ctc", ctc.__doc__, ["--help"])
    out = capsys.readouterr().out
    assert "soft target update rate" in out and "(default: 0.001)" in out
    assert "configuration of method maac" in out and "--attend-heads" in out and "--td-lambda" not in out
    with pytest.raises(SystemExit):
        train_main("ctc", ctc.__doc__, ["--method", "coma", "--help"])
    out = capsys.readouterr().out
    assert "configuration of method coma" in out and "--td-lambda" in out
    assert "--attend-heads" not in out and "--batch-size" not in out  # MAAC's option; a shared one COMA ignores


def test_sigterm_and_ctrl_c_only_request_a_stop(signals_as_at_a_terminal):
    # The handler never raises inside the block (so never inside XLA or orbax);
    # the runner polls the flag (tests/test_signals.py sends real signals to a
    # training process). A stop nobody acted on raises when the block ends.
    import os
    import signal
    import time

    from maac_jax.stopping import RunInterrupted, stop_on_signals, stop_requested

    before = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    for sig in (signal.SIGTERM, signal.SIGINT):
        with pytest.raises(RunInterrupted):
            with stop_on_signals():
                assert not stop_requested()
                os.kill(os.getpid(), sig)
                os.kill(os.getpid(), sig)
                # The Python-level handler runs between bytecodes of the main thread once the C-level
                # one has run, which (XLA's threads may take the signal) can lag on a loaded machine.
                deadline = time.time() + 30
                while not stop_requested() and time.time() < deadline:
                    time.sleep(0.001)
                assert stop_requested()
        assert {s: signal.getsignal(s) for s in before} == before


def test_a_signal_the_process_was_started_to_ignore_stays_ignored(signals_as_at_a_terminal):
    # `python -m experiments.ctc &` in a script starts with SIGINT ignored: a Ctrl-C meant for the
    # shell must not stop the run, so the block leaves that disposition alone and no stop is requested.
    import os
    import signal
    import time

    from maac_jax.stopping import request_stop, stop_on_signals, stop_requested

    before = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with stop_on_signals():
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
            assert signal.getsignal(signal.SIGTERM) is request_stop  # the other one is handled
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.2)
            assert not stop_requested()
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, before)
