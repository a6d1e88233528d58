"""Checkpoints with orbax: the whole training state, optionally the replay buffer.

Layout under ``RUN_DIR/checkpoints/<batches_done>/``: ``state`` (the
:class:`~maac_jax.train.TrainState` without the buffer), ``buffer`` (when
saved) and ``meta`` (JSON: config, seeds, counters).  Orbax writes each step
into a temporary folder and renames it only once complete, so a run killed
mid-save keeps its previous checkpoints; the unfinished one is ignored, and
:meth:`Checkpointer.remove_unfinished` deletes it (the runner calls it when a
run is resumed and when training ends).
Problems loading a checkpoint are reported as :class:`CheckpointError` with
the path and the reason, never as a deep orbax traceback.
"""
from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path
from typing import Any

import flax.serialization
import jax
import orbax.checkpoint as ocp

FORMAT_VERSION = 1


class CheckpointError(RuntimeError):
    """A checkpoint is missing, corrupt, or does not match the run."""


def _abstract(tree):
    return jax.tree.map(ocp.utils.to_shape_dtype_struct, tree)


class Checkpointer:
    """Saves and restores training states in ``directory``.

    Args:
      directory: the checkpoint folder (created on first save).
      max_to_keep: how many recent checkpoints to keep.
    """

    def __init__(self, directory, max_to_keep: int = 3):
        self.directory = Path(directory).absolute()
        self.max_to_keep = max_to_keep
        self._manager = None

    @property
    def manager(self) -> ocp.CheckpointManager:
        if self._manager is None:
            # Orbax logs every save at INFO; keep the progress display clean.
            logging.getLogger("absl").setLevel(logging.WARNING)
            self._manager = ocp.CheckpointManager(
                self.directory,
                options=ocp.CheckpointManagerOptions(max_to_keep=self.max_to_keep, create=True),
            )
        return self._manager

    def steps(self) -> list[int]:
        if not self.directory.exists():
            return []
        return sorted(self.manager.all_steps())

    def latest_step(self) -> int | None:
        steps = self.steps()
        return steps[-1] if steps else None

    def _resolve(self, step: int | None) -> int:
        steps = self.steps()
        if not steps:
            raise CheckpointError(f"no checkpoint found in {self.directory}")
        if step is None:
            return steps[-1]
        if step not in steps:
            raise CheckpointError(f"no checkpoint at step {step} in {self.directory} (have {steps})")
        return step

    def save(self, step: int, state, meta: dict, save_buffer: bool = True, wait: bool = True) -> None:
        """Writes ``state`` (a TrainState, possibly seed-batched) at ``step``.

        Blocks until done unless ``wait`` is false (then call
        :meth:`wait_until_finished`; the arrays must not be deleted meanwhile).
        """
        items = dict(
            state=ocp.args.StandardSave(state.replace(buffer=None)),
            meta=ocp.args.JsonSave(dict(meta, format_version=FORMAT_VERSION, has_buffer=save_buffer)),
        )
        if save_buffer:
            items["buffer"] = ocp.args.StandardSave(state.buffer)
        self.manager.save(step, args=ocp.args.Composite(**items), force=True)
        if wait:
            self.wait_until_finished()

    def wait_until_finished(self) -> None:
        if self._manager is not None:
            self._manager.wait_until_finished()

    def unfinished(self) -> list[Path]:
        """Temporary folders of saves that never completed (``*.orbax-checkpoint-tmp*``)."""
        if not self.directory.exists():
            return []
        return sorted(p for p in self.directory.iterdir() if ".orbax-checkpoint-tmp" in p.name)

    def remove_unfinished(self) -> list[Path]:
        """Deletes the folders of unfinished saves (none may be in progress); returns them."""
        self.wait_until_finished()
        removed = self.unfinished()
        for path in removed:
            shutil.rmtree(path, ignore_errors=True) if path.is_dir() else path.unlink(missing_ok=True)
        return removed

    def close(self) -> None:
        """Waits for pending saves and stops orbax's threads.

        The checkpointer stays usable: the next call opens a new manager.
        """
        if self._manager is not None:
            manager, self._manager = self._manager, None
            manager.close()

    def read_meta(self, step: int | None = None) -> tuple[int, dict]:
        step = self._resolve(step)
        try:
            meta = self.manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore())).meta
        except Exception as e:  # orbax raises many types
            raise CheckpointError(f"checkpoint {self.directory / str(step)} is corrupt or unreadable "
                                  f"(metadata: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None
        if not isinstance(meta, dict) or meta.get("format_version") != FORMAT_VERSION:
            raise CheckpointError(f"checkpoint {self.directory / str(step)} has no valid metadata "
                                  f"(format version {meta.get('format_version') if isinstance(meta, dict) else None})")
        return step, meta

    def restore(self, like, step: int | None = None, expect_meta: dict | None = None,
                with_buffer: bool = True, fresh_buffer=None) -> tuple[Any, dict]:
        """Restores the state saved at ``step`` (default: the latest).

        Arrays are read straight into new device arrays of ``like``'s shapes:
        pass shape structs (``jax.eval_shape``), so that nothing else of the
        buffer's size is allocated.

        Args:
          like: a TrainState of the expected structure (arrays or shape
            structs).
          expect_meta: entries (e.g. the config) that must equal the saved
            ones; a difference raises :class:`CheckpointError` naming them.
          with_buffer: restore the buffer when the checkpoint has one.
          fresh_buffer: called (no arguments) for the buffer to use when the
            checkpoint has none or ``with_buffer`` is false; without it,
            ``like.buffer`` is used as it is.
        Returns:
          ``(state, meta)``.
        """
        step, meta = self.read_meta(step)
        path = self.directory / str(step)
        for key, value in (expect_meta or {}).items():
            saved = meta.get(key)
            if json.loads(json.dumps(saved)) != json.loads(json.dumps(value)):
                diff = ""
                if isinstance(saved, dict) and isinstance(value, dict):
                    names = sorted(k for k in set(saved) | set(value) if saved.get(k) != value.get(k))
                    diff = ": " + ", ".join(f"{k} saved={saved.get(k)!r} now={value.get(k)!r}" for k in names)
                raise CheckpointError(f"checkpoint {path} does not match this run ({key} differs{diff})")
        items = dict(state=ocp.args.StandardRestore(_abstract(like.replace(buffer=None))))
        load_buffer = with_buffer and meta.get("has_buffer", False)
        if load_buffer:
            items["buffer"] = ocp.args.StandardRestore(_abstract(like.buffer))
        try:
            restored = self.manager.restore(step, args=ocp.args.Composite(**items))
            state = restored.state
            buffer = restored.buffer if load_buffer else None
        except Exception as e:
            first = str(e).splitlines()[0] if str(e) else ""
            error = CheckpointError(f"checkpoint {path} is corrupt or does not match the expected state "
                                    f"({type(e).__name__}: {first[:300]})")
            state = self._restore_older(step, like.replace(buffer=None))  # a state saved before a field was added
            if state is None:
                raise error from None
            buffer = None
            if load_buffer:
                try:
                    buffer = self.manager.restore(step, args=ocp.args.Composite(buffer=items["buffer"])).buffer
                except Exception:  # noqa: BLE001 - the first error says what is wrong
                    raise error from None
        _check_shapes(path, like.replace(buffer=None), state)
        if load_buffer:
            _check_shapes(path, like.buffer, buffer)
        else:
            buffer = fresh_buffer() if fresh_buffer is not None else like.buffer
        return state.replace(buffer=buffer), meta

    def _restore_older(self, step: int, like):
        """``like``'s state from a checkpoint written before some of its fields existed, or ``None``.

        A field added to a state class with a ``None`` default (``TrainState.noise``,
        ``ActorCriticState.temperature``: absent from every run that does not use it) is not in
        older checkpoints, whose tree orbax then refuses to restore into the new class.  The saved
        tree is read as it is and every missing entry that ``like`` holds as ``None`` is filled in;
        any other difference gives ``None`` (the caller's error).
        """
        try:
            raw = self.manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore())).state
            filled = _filled(raw, flax.serialization.to_state_dict(like))
            if filled is _MISMATCH:
                return None
            return flax.serialization.from_state_dict(like, filled)
        except Exception:  # noqa: BLE001 - the caller reports the original error
            return None


_MISMATCH = object()


def _filled(saved, want):
    """``saved`` (nested dicts) with the keys of ``want`` that it lacks and ``want`` holds as ``None``
    added as ``None``; :data:`_MISMATCH` if they differ in any other way (a key, a leaf missing or ``None``)."""
    if not isinstance(want, dict):
        return _MISMATCH if (saved is None) != (want is None) else saved
    if isinstance(saved, (list, tuple)):  # orbax gives back tuples (optax states) as lists, flax as '0', '1', ...
        saved = {str(i): v for i, v in enumerate(saved)}
    if saved is None and not want:  # an empty node (optax's EmptyState) comes back as None
        return {}
    if not isinstance(saved, dict) or set(saved) - set(want):
        return _MISMATCH
    out = {}
    for key, value in want.items():
        if key not in saved:
            if value is not None:
                return _MISMATCH
            out[key] = None
            continue
        sub = _filled(saved[key], value)
        if sub is _MISMATCH:
            return _MISMATCH
        out[key] = sub
    return out


def _check_shapes(path, like, got) -> None:
    want = jax.tree.map(lambda x: (tuple(x.shape), str(x.dtype)), like)
    have = jax.tree.map(lambda x: (tuple(x.shape), str(x.dtype)), got)
    if jax.tree.structure(want) != jax.tree.structure(have) or jax.tree.leaves(want) != jax.tree.leaves(have):
        raise CheckpointError(f"checkpoint {path} holds arrays of other shapes than this run expects")
