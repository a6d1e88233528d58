"""The run lifecycle: a run folder, the compiled trainer driven chunk by chunk, checkpoints, resume.

The training program itself is pure (:mod:`maac_jax.train`); :class:`Run`
calls it chunk by chunk (:mod:`maac_jax.programs`), so progress can be shown,
per-episode-batch metrics appended to ``metrics.csv``
(:mod:`maac_jax.metrics`) and checkpoints written.  Results do not depend on
the chunk size.

Stopping.  Ctrl-C and SIGTERM only request a stop (:mod:`maac_jax.stopping`);
the host loop reads the flag between chunks and after each save,
checkpoints the last completed chunk (waiting for a save in progress to
finish) and raises :class:`~maac_jax.stopping.RunInterrupted`.

Memory and failures.  Each chunk takes the replay buffer's memory for its
output (donation, ``RunOptions.donate``), so the host holds one buffer per
seed, not two.  A chunk that fails has then consumed the buffer of the last
completed chunk: there is no emergency checkpoint, and a resume starts from
the last periodic checkpoint, recomputing at most ``checkpoint_every``
episode batches (the message says how many).  Without donation the last
completed chunk is checkpointed before the error propagates.  Unfinished
orbax folders (``*.orbax-checkpoint-tmp*``) are removed when a run is
resumed and when training ends.
"""
from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from maac_jax.buffer import check_fits, copies
from maac_jax.checkpoint import Checkpointer, CheckpointError
from maac_jax.config import TrainConfig
from maac_jax.methods import config_from_dict
from maac_jax.methods.sizing import resolve_sizes
from maac_jax.metrics import Progress, metric_columns, metric_rows, truncate_metrics, write_rows, write_summary
from maac_jax.plotting import plot_learning_curve
from maac_jax.programs import compiled, fresh_buffers
from maac_jax.stopping import RunInterrupted, stop_on_signals, stop_requested
from maac_jax.sweep import Sweep, settings_of
from maac_jax.tensorboard import TensorBoardLogger, check_available
from maac_jax.train import seed_keys


@dataclasses.dataclass(frozen=True)
class RunOptions:
    """Host-side options of a run (not part of the training maths, nor of the compiled program).

    Attributes:
      n_episodes: total episodes over all rollouts (rounded down to a
        multiple of the config's ``n_rollouts``).
      n_seeds: seeds trained in one vmapped program.
      out_dir: runs are written under ``out_dir/<env>/<time>/``.
      chunk_batches: episode batches per compiled call (progress granularity).
      checkpoint_every: checkpoint every this many episode batches (0: only
        at the end).
      save_buffer: include the replay buffer in checkpoints.
      keep_checkpoints: how many checkpoints to keep.
      progress: show a progress line on stderr.
      plot: write the learning-curve PNG at the end.
      tensorboard: also write the metrics to TensorBoard event files in
        ``run_dir/tensorboard`` (needs tensorboardX; :mod:`maac_jax.tensorboard`).
      devices: local devices the seeds are sharded over (0: all of them);
        the seed count must be a multiple of it.  Each device trains its
        seeds with no communication (``shard_map`` over a ``seeds`` mesh axis).
      donate: each chunk takes the replay buffer's memory for its output
        (one buffer per seed in memory instead of two); a failed chunk then
        leaves no emergency checkpoint (see the module docstring).
    """

    n_episodes: int = 50_000
    n_seeds: int = 1
    out_dir: str = "runs"
    chunk_batches: int = 10
    checkpoint_every: int = 100
    save_buffer: bool = True
    keep_checkpoints: int = 2
    progress: bool = True
    plot: bool = True
    tensorboard: bool = False
    devices: int = 0
    donate: bool = True

    def __post_init__(self):
        if self.tensorboard:
            check_available()
        for name in ("n_episodes", "n_seeds", "chunk_batches", "keep_checkpoints"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if isinstance(self.checkpoint_every, bool) or not isinstance(self.checkpoint_every, int) \
                or self.checkpoint_every < 0:
            raise ValueError(f"checkpoint_every must be a non-negative integer, got {self.checkpoint_every!r}")
        if isinstance(self.devices, bool) or not isinstance(self.devices, int) or self.devices < 0:
            raise ValueError(f"devices must be a non-negative integer (0: all), got {self.devices!r}")
        self.n_devices(divide=False)  # the devices asked for exist (the seeds divide them: checked by the Run,
        # which knows whether a sweep multiplies them)

    def n_batches(self, config: TrainConfig) -> int:
        """Episode batches (one episode in each rollout) of the whole run."""
        return self.n_episodes // config.n_rollouts

    def n_devices(self, n_settings: int = 1, divide: bool = True) -> int:
        """The local devices the seeds (a sweep's ``n_settings x n_seeds`` members) are sharded over;
        ``ValueError`` if they do not divide (with ``divide``) or more devices are asked for than exist."""
        available = len(jax.local_devices())
        n = self.devices or available
        if n > available:
            raise ValueError(f"devices: {n} requested, {available} available ({jax.local_devices()[0].platform})")
        members = self.n_seeds * n_settings
        if divide and members % n:
            hint = "--devices N" if self.devices else f"--devices N (the default uses all {available})"
            what = f"seeds ({self.n_seeds})" if n_settings == 1 else \
                f"settings x seeds ({n_settings} x {self.n_seeds} = {members})"
            raise ValueError(f"{what} must be a multiple of the devices they are sharded over "
                             f"({n}): give a multiple of {n} seeds or {hint} with N dividing {members}")
        return n


# Overrides Run.resume accepts: the length and host options that leave the maths unchanged.
RESUMABLE = ("n_episodes", "chunk_batches", "checkpoint_every", "save_buffer", "keep_checkpoints",
             "progress", "plot", "tensorboard", "devices", "donate")

# What the host loop reports to an ``on_event`` callback (brax's progress_fn, for tests and tools):
# "compile" before the call that compiles a chunk size, "chunk" when a chunk has been dispatched,
# "save" when an orbax save has started and is still writing.
EVENTS = ("compile", "chunk", "save")


def new_run_dir(out_dir: str, env: str, method: str = "maac") -> Path:
    base = Path(out_dir) / env.replace(":", "-")  # jaxmarl:NAME -> jaxmarl-NAME
    stamp = time.strftime("%Y%m%d-%H%M%S") + ("" if method == "maac" else f"-{method}")
    path = base / stamp
    i = 1
    while path.exists():
        path = base / f"{stamp}-{i}"
        i += 1
    path.mkdir(parents=True)
    return path


def _saved_if_same(checkpointer, config: TrainConfig) -> dict:
    """The checkpoint's saved config dict when it reads as ``config`` (a checkpoint written before a
    config field existed lacks it, and its default is what the run had), else ``config.to_dict()``, so
    that the checkpoint's comparison names the real differences."""
    try:
        saved = checkpointer.read_meta()[1].get("config")
        if isinstance(saved, dict) and config_from_dict(saved) == config:
            return saved
    except Exception:  # noqa: BLE001 - the checkpoint's own check reports what is wrong
        pass
    return config.to_dict()


def validate_run(config: TrainConfig, options: RunOptions, sweep: Sweep | None = None) -> None:
    """Builds the trainer (cached) so that configuration problems raise ``ValueError`` before anything is written."""
    if options.n_episodes < config.n_rollouts:
        raise ValueError(f"n_episodes ({options.n_episodes}) must be at least n_rollouts ({config.n_rollouts})")
    if sweep is not None:
        sweep.check(config)
    _program(resolve_sizes(config), options, sweep)


def _program(config: TrainConfig, options: RunOptions, sweep: Sweep | None):
    """The run's compiled program: vmapped over its seeds, or a sweep's settings x seeds."""
    n_settings = settings_of(sweep)
    return compiled(config, options.n_seeds * n_settings, options.n_devices(n_settings), options.donate,
                    sweep.fields if sweep else ())


class Run:
    """A training run in a folder: fresh (:meth:`create`) or resumed (:meth:`resume`).

    With a :class:`~maac_jax.sweep.Sweep` the program trains ``n_settings x
    n_seeds`` members (member ``i * n_seeds + j``: setting ``i``, seed
    ``config.seed + j``); ``metrics.csv`` gets a ``setting`` column and one
    column per swept field, ``summary.json`` a section per setting.
    """

    def __init__(self, run_dir: Path, config: TrainConfig, options: RunOptions, sweep: Sweep | None = None):
        self.run_dir = Path(run_dir)
        self.config = config = resolve_sizes(config)  # config.json records the critic size trained
        self.options = options
        self.sweep = sweep
        n_settings = settings_of(sweep)
        self.n_members = options.n_seeds * n_settings
        self.trainer, self._init, self._chunk, self._place = _program(config, options, sweep)
        self.on_event: Callable[[str], None] = lambda event: None
        _check_memory(self.trainer.buffer, self.n_members, options.donate)
        self.seeds = [config.seed + j for _ in range(n_settings) for j in range(options.n_seeds)]
        # per member: the setting's index and values (the CSV's sweep columns); {} without a sweep
        self.member_columns = [dict(setting=i, **sweep.setting(i)) if sweep else {}
                               for i in range(n_settings) for _ in range(options.n_seeds)]
        self.checkpointer = Checkpointer(self.run_dir / "checkpoints", max_to_keep=options.keep_checkpoints)
        self.metrics_path = self.run_dir / "metrics.csv"
        env = self.trainer.env
        self.columns = metric_columns(env.n_agents, self.trainer.metric_shapes, self.trainer.metric_names,
                                      sweep.fields if sweep else None)
        self.batches_done = 0
        self.buffer_start = 0
        self.state = None
        # seed index -> where it diverged; its state stays at the last finite one (see _train).
        self.diverged: dict[int, dict] = {}

    # -- construction -----------------------------------------------------------
    @classmethod
    def create(cls, config: TrainConfig, options: RunOptions, run_dir: Path | None = None,
               sweep: Sweep | None = None) -> "Run":
        """A new run (a sweep's with ``sweep``); builds (and so validates) the trainer before creating the folder.

        Configuration problems raise ``ValueError`` here, before anything is
        written; the initial state is computed by :meth:`train`.
        """
        validate_run(config, options, sweep)
        run_dir = Path(run_dir) if run_dir is not None else new_run_dir(options.out_dir, config.env, config.method.name)
        run_dir.mkdir(parents=True, exist_ok=True)
        run = cls(run_dir, config, options, sweep)
        run.write_config()
        return run

    def write_config(self) -> None:
        path = self.run_dir / "config.json"
        tmp = path.with_suffix(".json.tmp")
        saved = dict(config=self.config.to_dict(), options=dataclasses.asdict(self.options))
        if self.sweep is not None:
            saved["sweep"] = self.sweep.to_dict()
        tmp.write_text(json.dumps(saved, indent=2, sort_keys=True))
        os.replace(tmp, path)

    @classmethod
    def resume(cls, run_dir, overrides: dict | None = None) -> "Run":
        """Continues the run in ``run_dir`` from its latest checkpoint.

        ``overrides`` may change the total ``n_episodes`` and the host options
        in :data:`RESUMABLE` (progress, plotting, chunk, checkpoints); they are
        written back to ``config.json``.  Anything else raises ``ValueError``.
        Problems with the folder raise :class:`CheckpointError` naming the path.

        The saved replay buffer is restored straight into its one allocation;
        a fresh buffer is allocated only when the checkpoint has none.
        """
        run_dir = Path(run_dir)
        config, options = read_run_config(run_dir)
        overrides = dict(overrides or {})
        refused = sorted(set(overrides) - set(RESUMABLE))
        if refused:
            raise ValueError(f"cannot change {', '.join(refused)} when resuming (allowed: {', '.join(RESUMABLE)})")
        options = dataclasses.replace(options, **overrides)
        run = cls(run_dir, config, options, read_sweep(run_dir))
        run.checkpointer.remove_unfinished()
        if run.checkpointer.latest_step() is None:
            raise CheckpointError(f"no checkpoint found in {run.checkpointer.directory}")
        # Shapes only: nothing of the size of the buffer is allocated before the restore.
        like = jax.eval_shape(jax.vmap(run.trainer.init), *run.member_inputs())
        expect = dict(config=_saved_if_same(run.checkpointer, config), n_seeds=options.n_seeds)
        if run.sweep is not None:
            expect["sweep"] = run.sweep.to_dict()
        state, meta = run.checkpointer.restore(
            like, expect_meta=expect, fresh_buffer=lambda: fresh_buffers(run.trainer.buffer, run.n_members))
        if run.sweep is not None:
            _check_hypers(run.checkpointer.directory, state.hypers, run.member_inputs()[1])
        run.state = run._place(state)
        run.batches_done = int(meta["batches_done"])
        run.diverged = {int(s): d for s, d in meta.get("diverged", {}).items()}
        run.buffer_start = int(meta["buffer_start"]) if meta.get("has_buffer") else \
            run.batches_done * config.episode_length
        truncate_metrics(run.metrics_path, run.batches_done)
        run.write_config()
        return run

    def member_inputs(self):
        """``(keys, hypers)`` of the program's members (:func:`member_inputs`)."""
        return member_inputs(self.config.seed, self.options.n_seeds, self.sweep)

    # -- running -------------------------------------------------------------------
    def _chunk_fn(self, n: int):
        return lambda state, first, start: self._chunk(state, first, start, n)

    def save(self) -> None:
        sweep = dict(sweep=self.sweep.to_dict()) if self.sweep is not None else {}
        meta = dict(config=self.config.to_dict(), n_seeds=self.options.n_seeds, seeds=self.seeds, **sweep,
                    batches_done=self.batches_done, buffer_start=self.buffer_start,
                    diverged={str(s): d for s, d in self.diverged.items()},
                    episodes_done=self.batches_done * self.config.n_rollouts)
        self.checkpointer.save(self.batches_done, self.state, meta, save_buffer=self.options.save_buffer,
                               wait=False)
        self.on_event("save")
        self.checkpointer.wait_until_finished()

    def close(self) -> None:
        """Finishes pending saves, stops orbax's threads, removes unfinished checkpoint folders."""
        self.checkpointer.close()
        self.checkpointer.remove_unfinished()

    def train(self, on_event: Callable[[str], None] | None = None) -> Path:
        """Runs (or continues) training to ``options.n_batches(config)``; returns the run folder.

        ``on_event(name)`` is called at the moments named in :data:`EVENTS`.
        Raises :class:`RunInterrupted` after checkpointing if a stop was
        requested (Ctrl-C / SIGTERM, see :func:`stop_on_signals`).
        """
        if on_event is not None:
            self.on_event = on_event
        with stop_on_signals():
            try:
                return self._train()
            finally:
                self.close()

    def _train(self) -> Path:
        cfg, opt = self.config, self.options
        total = opt.n_batches(cfg)
        progress = Progress(total * cfg.n_rollouts, opt.progress)
        start_batches = self.batches_done
        last_saved = self.batches_done if self.checkpointer.latest_step() == self.batches_done else None
        compiled_sizes = set()
        t0 = time.time()
        try:
            if self.state is None:
                keys, hypers = self.member_inputs()
                self.state = self._place(self._init(self._place(keys), self._place(hypers)))
            while self.batches_done < total and not stop_requested() and len(self.diverged) < self.n_members:
                n = min(opt.chunk_batches, total - self.batches_done)
                if opt.checkpoint_every:
                    to_ckpt = opt.checkpoint_every - self.batches_done % opt.checkpoint_every
                    n = min(n, to_ckpt)
                if n not in compiled_sizes:
                    self.on_event("compile")
                    compiled_sizes.add(n)
                state, metrics = self._chunk_fn(n)(self.state, self.batches_done, self.buffer_start)
                self.on_event("chunk")
                metrics = jax.device_get(metrics)
                rows = metric_rows(metrics, self.batches_done, cfg, self.seeds, time.time() - t0,
                                   self.trainer.metric_names, self.member_columns)
                state, rows = self._stop_diverged(state, rows, np.asarray(metrics["finite"]))
                write_rows(self.metrics_path, self.columns, rows)
                if opt.tensorboard:
                    self._tensorboard(start_batches).write(rows, self.n_members)
                # Only now (state and counter together): a failure above leaves the
                # previous, consistent pair for the emergency checkpoint.
                self.state, self.batches_done = state, self.batches_done + n
                returns = np.mean(np.asarray(metrics["episode_return"]), axis=(0, 2))  # [n]: over seeds, agents
                progress.update(self.batches_done * cfg.n_rollouts, returns, start_batches * cfg.n_rollouts)
                if opt.checkpoint_every and self.batches_done % opt.checkpoint_every == 0:
                    self.save()
                    last_saved = self.batches_done
            if stop_requested():
                progress.close()
                if last_saved != self.batches_done:
                    sys.stderr.write(f"run stopped: saving a checkpoint at batch {self.batches_done}\n")
                    self.save()
                raise RunInterrupted(f"stopped at batch {self.batches_done}")
        except RunInterrupted:
            self._close_tensorboard()
            raise
        except BaseException:
            progress.close()
            self._close_tensorboard()
            if self.state is not None and last_saved != self.batches_done:
                if _alive(self.state):
                    sys.stderr.write(f"run stopped: saving a checkpoint at batch {self.batches_done}\n")
                    self.save()
                else:
                    latest = self.checkpointer.latest_step()
                    where = ("no checkpoint was written yet: the run starts again" if latest is None else
                             f"a resume starts from the last checkpoint, batch {latest}, and recomputes "
                             f"{self.batches_done - latest} episode batch(es)")
                    sys.stderr.write(
                        f"run stopped: no checkpoint of batch {self.batches_done} (the chunk after it took its "
                        f"replay buffer: donated, RunOptions.donate); {where} (at most checkpoint_every = "
                        f"{opt.checkpoint_every or 'the whole run'})\n")
            raise
        progress.close()
        self._close_tensorboard()
        if last_saved != self.batches_done:
            self.save()
        self.write_summary()
        if opt.plot:
            plot_learning_curve(self.metrics_path, self.run_dir / "learning_curve.png",
                                title=f"{cfg.method.name} on {cfg.env} ("
                                      + (f"{self.sweep.n_settings} settings x " if self.sweep else "")
                                      + f"{opt.n_seeds} seed(s))")
        return self.run_dir

    def _tensorboard(self, first_batch: int):
        if getattr(self, "_tb", None) is None:
            self._tb = TensorBoardLogger(self.run_dir, self.config.n_rollouts, first_batch)
        return self._tb

    def _close_tensorboard(self) -> None:
        if getattr(self, "_tb", None) is not None:
            self._tb.close()
            self._tb = None

    def _stop_diverged(self, state, rows: list[dict], finite: np.ndarray):
        """Keeps every seed that stopped being finite at its last finite state.

        ``finite [S, n]`` is the trainer's per-batch flag of this chunk.  A
        seed with a non-finite batch keeps the state it had before the chunk
        (so no checkpoint ever holds its non-finite state), its rows of the
        chunk and of later chunks are dropped (metrics.csv stays what its
        state has seen), and it is reported; the other seeds go on unchanged.
        """
        for s in range(finite.shape[0]):
            if s in self.diverged or finite[s].all():
                continue
            batch = self.batches_done + int(np.argmin(finite[s]))
            self.diverged[s] = dict(seed=self.seeds[s], batch=batch, episode=(batch + 1) * self.config.n_rollouts,
                                    last_finite_batches=self.batches_done)
            where = ""
            if self.sweep is not None:
                self.diverged[s]["setting"] = self.sweep.label(self.member_columns[s]["setting"])
                where = f" of setting {self.diverged[s]['setting']}"
            sys.stderr.write(
                f"\nseed {self.seeds[s]}{where} diverged in episode batch {batch} (non-finite losses, gradients or "
                f"parameters); it stops, keeping its state after {self.batches_done} batches, the last finite "
                f"one; the other seeds go on\n")
        if not self.diverged:
            return state, rows
        frozen = np.array([s in self.diverged for s in range(finite.shape[0])])
        # The buffer was donated to the chunk (RunOptions.donate): a stopped seed's buffer keeps the
        # chunk's transitions (it never trains again); everything else goes back to before the chunk.
        kept = jax.tree.map(
            lambda new, old: jnp.where(frozen.reshape((-1,) + (1,) * (jnp.ndim(new) - 1)), old, new),
            state.replace(buffer=None), self.state.replace(buffer=None))
        state = kept.replace(buffer=state.buffer)
        frozen_members = {(self.member_columns[s].get("setting"), self.seeds[s]) for s in self.diverged}
        return state, [r for r in rows if (r.get("setting"), r["seed"]) not in frozen_members]

    def diverged_report(self) -> list[dict]:
        """The diverged seeds with the checkpoint that holds their last finite state."""
        step = self.checkpointer.latest_step()
        where = str(self.checkpointer.directory / str(step)) if step is not None else None
        return [dict(d, checkpoint=where) for _, d in sorted(self.diverged.items())]

    def write_summary(self) -> None:
        write_summary(self.metrics_path, self.run_dir / "summary.json", self.batches_done,
                      self.batches_done * self.config.n_rollouts, self.diverged_report(), sweep=self.sweep)


def _check_memory(buffer, n_seeds: int, donate: bool) -> None:
    """Raises ``ValueError`` unless the host loop's replay buffers fit in memory.

    ``make_train`` checks one buffer, what ``jax.jit(trainer.train)`` needs.
    With donation the host loop holds one buffer per seed too; without it, it
    keeps a chunk's input state until its output exists, so it holds two.  A
    resume restores the saved buffer into one allocation (the reader's
    transient host copy of one array is much smaller than a buffer).
    """
    if not donate:
        check_fits(2 * buffer.nbytes() * n_seeds,
                   f"replay buffer ({copies(n_seeds)} x {buffer.capacity:,} transitions, twice: without donation "
                   "the host loop holds a chunk's input and output state)")


def member_inputs(seed: int, n_seeds: int, sweep: Sweep | None):
    """``(keys, hypers)`` of a run's members: each seed's key (repeated per setting of ``sweep``) and, in a
    sweep, each swept field's ``[members]`` values (else ``None``)."""
    keys = jnp.tile(seed_keys(seed, n_seeds), (settings_of(sweep), 1))
    hypers = None if sweep is None else {k: jnp.asarray(v) for k, v in sweep.member_values(n_seeds).items()}
    return keys, hypers


def _check_hypers(directory, restored: dict, expected: dict) -> None:
    """``CheckpointError`` unless a sweep checkpoint's per-member values are the sweep's (config.json)."""
    for name, want in expected.items():
        if name not in restored or not np.array_equal(np.asarray(restored[name]), np.asarray(want)):
            raise CheckpointError(f"{directory}: the checkpoint's values of {name} are not the sweep's in "
                                  "config.json")


def read_sweep(run_dir) -> Sweep | None:
    """The sweep of the run in ``run_dir`` (``config.json``'s ``sweep``), ``None`` for a run without one."""
    path = Path(run_dir) / "config.json"
    if not path.exists():  # not a run folder of this program (e.g. copied metrics only): no sweep
        return None
    try:
        saved = json.loads(path.read_text()).get("sweep")
        return None if saved is None else Sweep.from_dict(saved)
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise CheckpointError(f"{path} holds an invalid sweep ({e})") from None


def read_run_config(run_dir) -> tuple[TrainConfig, RunOptions]:
    """The config and host options saved in ``run_dir/config.json``.

    Raises :class:`CheckpointError` with one line naming the path and what is
    wrong (missing folder, not a run folder, not JSON, invalid values).
    """
    run_dir = Path(run_dir)
    if not run_dir.exists():
        raise CheckpointError(f"{run_dir} does not exist")
    if not run_dir.is_dir():
        raise CheckpointError(f"{run_dir} is not a directory")
    path = run_dir / "config.json"
    if not path.is_file():
        raise CheckpointError(f"{run_dir} is not a run folder (no config.json)")
    try:
        saved = json.loads(path.read_text())
    except OSError as e:
        raise CheckpointError(f"{path} cannot be read ({e.strerror or e})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        where = f"line {e.lineno} column {e.colno}: {e.msg}" if isinstance(e, json.JSONDecodeError) else str(e)
        raise CheckpointError(f"{path} is not valid JSON ({where})") from None
    if not (isinstance(saved, dict) and isinstance(saved.get("config"), dict)
            and isinstance(saved.get("options"), dict)):
        raise CheckpointError(f"{path} is not a run configuration (expected an object with 'config' and 'options')")
    if isinstance(saved["config"].get("method"), str):
        raise CheckpointError(
            f"{path} was written before each method had its own config (one flat config with "
            f"method {saved['config'].get('method')!r}); this version cannot resume it: continue it with "
            "maac-jax at commit be1d120 or earlier (its metrics.csv and plots stay readable)")
    try:
        return config_from_dict(saved["config"]), RunOptions(**saved["options"])
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{path} holds an invalid configuration ({e})") from None


def _alive(state) -> bool:
    """False if the state's buffers were donated (deleted) by a failed call."""
    try:
        return not any(getattr(x, "is_deleted", lambda: False)() for x in jax.tree.leaves(state))
    except Exception:  # pragma: no cover
        return False
