"""Host-side driver: runs the compiled trainer in chunks, logs, checkpoints, plots.

The training program itself is pure (:mod:`maac_jax.train`); this module only
calls it chunk by chunk, so progress can be shown, per-episode-batch metrics
appended to ``metrics.csv`` and checkpoints written.  Results do not depend
on the chunk size.

Stopping.  Ctrl-C and SIGTERM only *request* a stop (:func:`stop_on_signals`):
the handler sets a flag and returns, so no exception ever lands inside XLA,
orbax or its threads.  The host loop reads the flag between chunks and after
each save, checkpoints the last completed chunk (waiting for a save in
progress to finish; further signals change nothing) and raises
:class:`RunInterrupted`.  On any other exception the last completed chunk is
checkpointed before the error propagates, so nothing already computed is
lost.  Unfinished orbax folders (``*.orbax-checkpoint-tmp*``) are removed
when a run is resumed and when training ends.
"""
from __future__ import annotations

import contextlib
import csv
import dataclasses
import functools
import json
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from maac_jax.buffer import check_fits
from maac_jax.checkpoint import Checkpointer, CheckpointError
from maac_jax.config import TrainConfig
from maac_jax.methods import config_from_dict
from maac_jax.methods.sizing import resolve_sizes
from maac_jax.train import make_train, seed_keys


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

    def __post_init__(self):
        if self.tensorboard:
            from maac_jax.tensorboard import check_available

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
        self.n_devices()  # validates the seed count against it

    def n_batches(self, config: TrainConfig) -> int:
        """Episode batches (one episode in each rollout) of the whole run."""
        return self.n_episodes // config.n_rollouts

    def n_devices(self) -> int:
        """The local devices the seeds are sharded over; ``ValueError`` if the seeds do not divide."""
        available = len(jax.local_devices())
        n = self.devices or available
        if n > available:
            raise ValueError(f"devices: {n} requested, {available} available ({jax.local_devices()[0].platform})")
        if self.n_seeds % n:
            hint = "--devices N" if self.devices else f"--devices N (the default uses all {available})"
            raise ValueError(f"seeds ({self.n_seeds}) must be a multiple of the devices they are sharded over "
                             f"({n}): give a multiple of {n} seeds or {hint} with N dividing {self.n_seeds}")
        return n


# -- stopping on signals -------------------------------------------------------------------------
class RunInterrupted(KeyboardInterrupt):
    """Training stopped on request (a signal), after checkpointing the last completed chunk."""


class _StopFlag:
    requested = False
    depth = 0  # nesting of stop_on_signals


_STOP = _StopFlag()


def stop_requested() -> bool:
    """True once Ctrl-C or SIGTERM arrived inside :func:`stop_on_signals`."""
    return _STOP.requested


def request_stop(signum=None, frame=None) -> None:
    """The signal handler: records the request and returns (never raises)."""
    del frame
    if not _STOP.requested:
        _STOP.requested = True
        name = signal.Signals(signum).name if signum else "stop"
        # os.write, not sys.stderr: the handler may run in the middle of a
        # buffered write to stderr (the progress line), which must not re-enter.
        os.write(2, f"\n{name} received: stopping after the current chunk (and any save in "
                    "progress), then saving a checkpoint\n".encode())


@contextlib.contextmanager
def stop_on_signals(signals=(signal.SIGINT, signal.SIGTERM)):
    """Within this block Ctrl-C / SIGTERM set the stop flag instead of raising.

    The outermost block clears the flag on entry; if a stop was requested and
    nothing inside raised (the signal came after the last check), it raises
    :class:`RunInterrupted` on exit.  Outside the main thread it does nothing.
    Previous handlers are restored on exit.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    if _STOP.depth == 0:
        _STOP.requested = False
    # A signal the process was started to ignore (``nohup``, ``&`` in scripts) stays ignored.
    previous = {s: signal.signal(s, request_stop) for s in signals if signal.getsignal(s) is not signal.SIG_IGN}
    _STOP.depth += 1
    ok = False
    try:
        yield
        ok = True
    finally:
        _STOP.depth -= 1
        for s, h in previous.items():
            signal.signal(s, h)
    if ok and _STOP.depth == 0 and _STOP.requested:
        raise RunInterrupted("stopped on a signal")


_PAUSE_COUNTS: dict[str, int] = {}


def _pause_point(name: str, wait: bool = True) -> None:
    """Test hook that lets a test signal the process at a known moment.

    With ``MAAC_TEST_PAUSE_AT=name`` (or ``name:k`` for the k-th time the loop
    gets there, default the first), the loop writes ``MAAC_TEST_PAUSE_FILE``
    on reaching ``name`` and, with ``wait``, blocks (up to 300 s: the test may be
    starved on a loaded machine) until a stop
    is requested.  Points: ``compile`` (before the call that compiles a chunk,
    no wait: the compilation is the long part), ``chunk`` (a chunk dispatched
    and computing), ``save`` (an orbax save started and still writing).
    Without the variable this does nothing.
    """
    spec = os.environ.get("MAAC_TEST_PAUSE_AT")
    if not spec:
        return
    point, _, nth = spec.partition(":")
    if point != name:
        return
    _PAUSE_COUNTS[name] = _PAUSE_COUNTS.get(name, 0) + 1
    if _PAUSE_COUNTS[name] != int(nth or 1):
        return
    Path(os.environ["MAAC_TEST_PAUSE_FILE"]).write_text(name)
    deadline = time.time() + 300
    while wait and not stop_requested() and time.time() < deadline:
        time.sleep(0.01)


# Overrides Run.resume accepts: the length and host options that leave the maths unchanged.
RESUMABLE = ("n_episodes", "chunk_batches", "checkpoint_every", "save_buffer", "keep_checkpoints",
             "progress", "plot", "tensorboard", "devices")


def metric_names_of(name: str, shape: tuple) -> list[str]:
    """CSV columns of one update metric: scalar, ``[A]`` per agent or ``[H, A]`` per head and agent."""
    if len(shape) == 0:
        return [name]
    if len(shape) == 1:
        return [f"{name}_agent{i}" for i in range(shape[0])]
    if len(shape) == 2:
        return [f"{name}_head{h}_agent{i}" for h in range(shape[0]) for i in range(shape[1])]
    raise ValueError(f"metric {name} has shape {shape}: only scalars, [A] and [H, A] are logged")


def metric_columns(n_agents: int, metric_shapes: dict, metric_names=None) -> list[str]:
    """The columns of ``metrics.csv``: counters, returns, then the method's update metrics in order."""
    cols = ["seed", "batch", "episodes", "env_steps", "n_updates", "updates_in_batch", "mean_episode_return"]
    cols += [f"return_agent{i}" for i in range(n_agents)]
    for name in (metric_names or sorted(metric_shapes)):
        cols += metric_names_of(name, metric_shapes[name])
    cols += ["wall_time"]
    return cols


def metric_rows(metrics: dict, first_batch: int, config: TrainConfig, seeds: list[int], wall: float,
                metric_names=None) -> list[dict]:
    """Flattens ``[S, n, ...]`` seed-batched chunk metrics into CSV rows."""
    m = jax.tree.map(np.asarray, metrics)
    n_seeds, n = m["episode_return"].shape[:2]
    fixed = {"episode_return", "n_updates", "updates_in_batch", "finite"}
    names = metric_names or sorted(k for k in m if k not in fixed)
    rows = []
    for s in range(n_seeds):
        for j in range(n):
            b = first_batch + j
            ret = m["episode_return"][s, j]
            row = dict(seed=seeds[s], batch=b, episodes=(b + 1) * config.n_rollouts,
                       env_steps=(b + 1) * config.n_rollouts * config.episode_length,
                       n_updates=int(m["n_updates"][s, j]), updates_in_batch=int(m["updates_in_batch"][s, j]),
                       mean_episode_return=float(np.mean(ret)))
            row.update({f"return_agent{i}": float(v) for i, v in enumerate(ret)})
            for name in names:
                value = m[name][s, j]
                row.update(zip(metric_names_of(name, value.shape), map(float, np.ravel(value))))
            row["wall_time"] = wall
            rows.append(row)
    return rows


class Progress:
    """A one-line progress display: episodes, episodes/s, latest mean reward."""

    def __init__(self, total: int, enabled: bool):
        self.total, self.enabled = total, enabled and total > 0
        self.start = time.time()

    def update(self, episodes: int, mean_return: float, done_before: int) -> None:
        if not self.enabled:
            return
        dt = max(time.time() - self.start, 1e-9)
        rate = (episodes - done_before) / dt
        frac = episodes / self.total
        bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
        eta = (self.total - episodes) / rate if rate > 0 else float("inf")
        sys.stderr.write(f"\r[{bar}] {episodes}/{self.total} episodes | {rate:.1f} ep/s | "
                         f"mean episode reward {mean_return:+.3f} | eta {eta:.0f}s ")
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")


def new_run_dir(out_dir: str, env: str, method: str = "maac") -> Path:
    base = Path(out_dir) / env
    stamp = time.strftime("%Y%m%d-%H%M%S") + ("" if method == "maac" else f"-{method}")
    path = base / stamp
    i = 1
    while path.exists():
        path = base / f"{stamp}-{i}"
        i += 1
    path.mkdir(parents=True)
    return path


def _write_rows(path: Path, columns: list[str], rows: list[dict]) -> None:
    new = not path.exists()
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns)
        if new:
            w.writeheader()
        w.writerows(rows)
        f.flush()
        os.fsync(f.fileno())


def _truncate_metrics(path: Path, batches_done: int) -> None:
    """Keeps only rows of batches before ``batches_done`` (the rest is recomputed)."""
    if not path.exists():
        return
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
            columns = rows[0].keys() if rows else None
        if columns is None:
            return
        keep = [r for r in rows if int(r["batch"]) < batches_done]
    except (OSError, csv.Error, KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path} is not a metrics file this program wrote "
                              f"({type(e).__name__}: {e})") from None
    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(columns))
        w.writeheader()
        w.writerows(keep)
    os.replace(tmp, path)


def _compiled(config: TrainConfig, n_seeds: int, n_devices: int = 1):
    """Trainer and jitted entry points, shared by runs of the same maths (see :func:`_build`).

    The cache key is always the three values, so ``_compiled(c, 2)`` and
    ``_compiled(c, 2, 1)`` share one compiled program.
    """
    return _build(config, int(n_seeds), int(n_devices))


@functools.lru_cache(maxsize=8)
def _build(config: TrainConfig, n_seeds: int, n_devices: int):
    """Trainer and jitted entry points, shared by runs of the same maths.

    The chunk functions do not depend on the run length, so resuming or
    extending a run reuses the compiled program.  With
    ``n_devices > 1`` the seed axis is sharded over a ``seeds`` mesh of that
    many local devices and each device runs the vmapped program on its own
    seeds (``shard_map``: no communication between seeds, as without it).
    Returns ``(trainer, init, chunk, place)``; ``place`` puts a seed-batched
    state where the chunk expects it.
    """
    trainer = make_train(config, n_seeds=n_seeds)
    init = jax.vmap(trainer.init)
    run = jax.vmap(trainer.run, in_axes=(0, None, None, None))
    if n_devices == 1:
        device = jax.local_devices()[0]
        chunk = jax.jit(lambda state, first, start, n: run(state, first, n, start), static_argnums=3)
        return trainer, jax.jit(init), chunk, lambda tree: jax.device_put(tree, device)
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    mesh = Mesh(np.asarray(jax.local_devices()[:n_devices]), ("seeds",))
    seeds, replicated = PartitionSpec("seeds"), PartitionSpec()
    sharding = NamedSharding(mesh, seeds)

    def chunk(state, first, start, n):
        # check_vma off: the trainer's conds mix per-seed and replicated values, which the
        # varying-axes check rejects although each device only computes its own seeds.
        body = jax.shard_map(lambda s, f, b: run(s, f, n, b), mesh=mesh, in_specs=(seeds, replicated, replicated),
                             out_specs=seeds, check_vma=False)
        return body(state, jnp.asarray(first, jnp.int32), jnp.asarray(start, jnp.int32))

    sharded_init = jax.shard_map(init, mesh=mesh, in_specs=seeds, out_specs=seeds, check_vma=False)
    return (trainer, jax.jit(sharded_init), jax.jit(chunk, static_argnums=3),
            lambda tree: jax.device_put(tree, sharding))


def validate_run(config: TrainConfig, options: RunOptions) -> None:
    """Builds the trainer (cached) so that configuration problems raise ``ValueError`` before anything is written."""
    if options.n_episodes < config.n_rollouts:
        raise ValueError(f"n_episodes ({options.n_episodes}) must be at least n_rollouts ({config.n_rollouts})")
    _compiled(resolve_sizes(config), options.n_seeds, options.n_devices())


class Run:
    """A training run in a folder: fresh (:meth:`create`) or resumed (:meth:`resume`)."""

    def __init__(self, run_dir: Path, config: TrainConfig, options: RunOptions):
        self.run_dir = Path(run_dir)
        self.config = config = resolve_sizes(config)  # config.json records the critic size trained
        self.options = options
        self.trainer, self._init, self._chunk, self._place = _compiled(config, options.n_seeds, options.n_devices())
        _check_memory(self.trainer.buffer, options.n_seeds)
        self.seeds = [config.seed + i for i in range(options.n_seeds)]
        self.checkpointer = Checkpointer(self.run_dir / "checkpoints", max_to_keep=options.keep_checkpoints)
        self.metrics_path = self.run_dir / "metrics.csv"
        env = self.trainer.env
        self.columns = metric_columns(env.n_agents, self.trainer.metric_shapes, self.trainer.metric_names)
        self.batches_done = 0
        self.buffer_start = 0
        self.state = None
        # seed index -> where it diverged; its state stays at the last finite one (see _train).
        self.diverged: dict[int, dict] = {}

    # -- construction -----------------------------------------------------------
    @classmethod
    def create(cls, config: TrainConfig, options: RunOptions, run_dir: Path | None = None) -> "Run":
        """A new run; builds (and so validates) the trainer before creating the folder.

        Configuration problems raise ``ValueError`` here, before anything is
        written; the initial state is computed by :meth:`train`.
        """
        validate_run(config, options)
        run_dir = Path(run_dir) if run_dir is not None else new_run_dir(options.out_dir, config.env, config.method.name)
        run_dir.mkdir(parents=True, exist_ok=True)
        run = cls(run_dir, config, options)
        run.write_config()
        return run

    def write_config(self) -> None:
        path = self.run_dir / "config.json"
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(dict(config=self.config.to_dict(), options=dataclasses.asdict(self.options)),
                                  indent=2, sort_keys=True))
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
        run = cls(run_dir, config, options)
        run.checkpointer.remove_unfinished()
        if run.checkpointer.latest_step() is None:
            raise CheckpointError(f"no checkpoint found in {run.checkpointer.directory}")
        # Shapes only: nothing of the size of the buffer is allocated before the restore.
        like = jax.eval_shape(jax.vmap(run.trainer.init), seed_keys(config.seed, options.n_seeds))
        state, meta = run.checkpointer.restore(
            like, expect_meta=dict(config=config.to_dict(), n_seeds=options.n_seeds),
            fresh_buffer=lambda: _fresh_buffers(run.trainer.buffer, options.n_seeds))
        run.state = run._place(state)
        run.batches_done = int(meta["batches_done"])
        run.diverged = {int(s): d for s, d in meta.get("diverged", {}).items()}
        run.buffer_start = int(meta["buffer_start"]) if meta.get("has_buffer") else \
            run.batches_done * config.episode_length
        _truncate_metrics(run.metrics_path, run.batches_done)
        run.write_config()
        return run

    # -- running -------------------------------------------------------------------
    def _chunk_fn(self, n: int):
        # No buffer donation: after a failure or Ctrl-C the last good state must
        # still exist so that it can be checkpointed.
        return lambda state, first, start: self._chunk(state, first, start, n)

    def save(self) -> None:
        meta = dict(config=self.config.to_dict(), n_seeds=self.options.n_seeds, seeds=self.seeds,
                    batches_done=self.batches_done, buffer_start=self.buffer_start,
                    diverged={str(s): d for s, d in self.diverged.items()},
                    episodes_done=self.batches_done * self.config.n_rollouts)
        self.checkpointer.save(self.batches_done, self.state, meta, save_buffer=self.options.save_buffer,
                               wait=False)
        _pause_point("save")
        self.checkpointer.wait_until_finished()

    def close(self) -> None:
        """Finishes pending saves, stops orbax's threads, removes unfinished checkpoint folders."""
        self.checkpointer.close()
        self.checkpointer.remove_unfinished()

    def train(self) -> Path:
        """Runs (or continues) training to ``options.n_batches(config)``; returns the run folder.

        Raises :class:`RunInterrupted` after checkpointing if a stop was
        requested (Ctrl-C / SIGTERM, see :func:`stop_on_signals`).
        """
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
                self.state = self._place(self._init(self._place(seed_keys(cfg.seed, opt.n_seeds))))
            while self.batches_done < total and not stop_requested() and len(self.diverged) < opt.n_seeds:
                n = min(opt.chunk_batches, total - self.batches_done)
                if opt.checkpoint_every:
                    to_ckpt = opt.checkpoint_every - self.batches_done % opt.checkpoint_every
                    n = min(n, to_ckpt)
                if n not in compiled_sizes:
                    _pause_point("compile", wait=False)
                    compiled_sizes.add(n)
                state, metrics = self._chunk_fn(n)(self.state, self.batches_done, self.buffer_start)
                _pause_point("chunk")
                metrics = jax.device_get(metrics)
                rows = metric_rows(metrics, self.batches_done, cfg, self.seeds, time.time() - t0,
                                   self.trainer.metric_names)
                state, rows = self._stop_diverged(state, rows, np.asarray(metrics["finite"]))
                _write_rows(self.metrics_path, self.columns, rows)
                if opt.tensorboard:
                    self._tensorboard(start_batches).write(rows, opt.n_seeds)
                # Only now (state and counter together): a failure above leaves the
                # previous, consistent pair for the emergency checkpoint.
                self.state, self.batches_done = state, self.batches_done + n
                latest = float(np.mean(metrics["episode_return"][:, -1]))
                progress.update(self.batches_done * cfg.n_rollouts, latest, start_batches * cfg.n_rollouts)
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
            if self.state is not None and last_saved != self.batches_done and _alive(self.state):
                sys.stderr.write(f"run stopped: saving a checkpoint at batch {self.batches_done}\n")
                self.save()
            raise
        progress.close()
        self._close_tensorboard()
        if last_saved != self.batches_done:
            self.save()
        self.write_summary()
        if opt.plot:
            from maac_jax.plotting import plot_learning_curve

            plot_learning_curve(self.metrics_path, self.run_dir / "learning_curve.png",
                                title=f"{cfg.method.name} on {cfg.env} ({opt.n_seeds} seed(s))")
        return self.run_dir

    def _tensorboard(self, first_batch: int):
        if getattr(self, "_tb", None) is None:
            from maac_jax.tensorboard import TensorBoardLogger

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
            sys.stderr.write(
                f"\nseed {self.seeds[s]} diverged in episode batch {batch} (non-finite losses, gradients or "
                f"parameters); it stops, keeping its state after {self.batches_done} batches, the last finite "
                f"one; the other seeds go on\n")
        if not self.diverged:
            return state, rows
        frozen = np.array([s in self.diverged for s in range(finite.shape[0])])
        state = jax.tree.map(
            lambda new, old: jnp.where(frozen.reshape((-1,) + (1,) * (jnp.ndim(new) - 1)), old, new),
            state, self.state)
        frozen_seeds = {self.seeds[s] for s in self.diverged}
        return state, [r for r in rows if r["seed"] not in frozen_seeds]

    def diverged_report(self) -> list[dict]:
        """The diverged seeds with the checkpoint that holds their last finite state."""
        step = self.checkpointer.latest_step()
        where = str(self.checkpointer.directory / str(step)) if step is not None else None
        return [dict(d, checkpoint=where) for _, d in sorted(self.diverged.items())]

    def write_summary(self) -> None:
        with open(self.metrics_path, newline="") as f:
            rows = list(csv.DictReader(f))
        by_seed = {}
        for r in rows:
            by_seed.setdefault(int(r["seed"]), []).append(float(r["mean_episode_return"]))
        tail = {s: float(np.mean(v[-max(1, len(v) // 10):])) for s, v in by_seed.items()}
        summary = dict(batches=self.batches_done, episodes=self.batches_done * self.config.n_rollouts,
                       final_mean_episode_return_last10pct=tail,
                       final_mean_over_seeds=float(np.mean(list(tail.values()))) if tail else math.nan,
                       diverged=self.diverged_report())
        (self.run_dir / "summary.json").write_text(json.dumps(summary, indent=2))


def _fresh_buffers(buffer, n_seeds: int):
    """Empty ``[n_seeds]``-batched replay buffers, created directly on the device."""
    return _committed(jax.jit(jax.vmap(lambda _: buffer.init()))(jnp.arange(n_seeds)))


def _check_memory(buffer, n_seeds: int) -> None:
    """Raises ``ValueError`` unless two replay buffers per seed fit in memory.

    ``make_train`` checks one buffer, what ``jax.jit(trainer.train)`` needs.
    The host loop keeps a chunk's input state until its output exists (no
    donation, so that a failed chunk leaves a state to checkpoint), so it
    holds two; a resume restores the saved buffer into one allocation (the
    reader's transient host copy of one array stays within the second).
    """
    check_fits(2 * buffer.nbytes() * n_seeds,
               f"replay buffer ({n_seeds} seed(s) x {buffer.capacity} transitions, twice: the host loop "
               "holds a chunk's input and output state)")


def _committed(tree):
    """``tree`` committed to this process's first device (no copy).

    Restored checkpoints are committed arrays and jit compiles separately for
    committed and uncommitted inputs; committing fresh states too lets a run
    resumed in the same process reuse the compiled chunk.
    """
    return jax.device_put(tree, jax.local_devices()[0])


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
