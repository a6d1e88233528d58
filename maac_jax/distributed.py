"""Several processes (one per host, or several on one host), each training its slice of the seeds.

Seeds never communicate, so a multi-process run needs no cross-process
arrays.  JAX's multi-controller runtime (``jax.distributed.initialize``) is
used for what the processes must agree on before they train: that they run
the same command (the same configuration, seed count and process count;
a difference stops every process with one line naming it) and the run
folder's name, chosen by process 0.  Then the runtime is released and each
process trains seeds ``offset .. offset + n_seeds / P - 1`` of the global seed
range on its own local devices (sharded over them as in a one-process run,
:class:`~maac_jax.runner.RunOptions` ``devices``), exactly as the one-process
run of those seeds would.  Releasing it is what lets orbax write each
process's checkpoints: orbax in a multi-process runtime writes process-local
arrays only from process 0 and refuses them elsewhere.

Layout of a run folder of ``P`` processes::

    RUN/process-<i>/            process i's own run folder: config.json (its seed
                                slice: ``seed`` = the run's first seed + offset),
                                metrics.csv, checkpoints/ (orbax, written by that
                                process only), summary.json, processes.json
    RUN/metrics.csv, summary.json, learning_curve.png
                                merged by the last process to finish, when it can
                                see every process folder (a shared file system;
                                otherwise copy them together and run
                                ``python -m maac_jax.distributed merge RUN``)

A resumed run must be started with the same number of processes; each
process resumes its own folder, so it continues exactly as the uninterrupted
run (checkpoints are per process and complete on their own).

Where the processes come from: ``--coordinator HOST:PORT --num-processes P
--process-id I`` on the command line, or the environment variables
``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID``
(flags win).  With one process nothing is initialised.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
from pathlib import Path

import jax
from jax._src import distributed as runtime  # the runtime's state: JAX has no public API for it
from jax._src import xla_bridge

from maac_jax.metrics import write_summary

LAYOUT_FILE = "processes.json"
SHARE_TIMEOUT_S = 600  # how long a process waits for the others to start and publish


@dataclasses.dataclass(frozen=True)
class Processes:
    """Who this process is among the run's processes.

    Attributes:
      coordinator: ``host:port`` of process 0's coordination service (needed
        when ``num_processes > 1``).
      num_processes: processes in the run.
      process_id: this process, ``0 <= process_id < num_processes``.
    """

    coordinator: str | None = None
    num_processes: int = 1
    process_id: int = 0

    def __post_init__(self):
        for name in ("num_processes", "process_id"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int):
                raise ValueError(f"{name} must be an integer, got {v!r}")
        if self.num_processes < 1:
            raise ValueError(f"num_processes must be >= 1, got {self.num_processes}")
        if not 0 <= self.process_id < self.num_processes:
            raise ValueError(f"process_id must be in 0..{self.num_processes - 1} (num_processes "
                             f"{self.num_processes}), got {self.process_id}")
        if self.num_processes > 1:
            host, sep, port = (self.coordinator or "").rpartition(":")
            if not (sep and host and port.isdigit()):
                raise ValueError(f"a run of {self.num_processes} processes needs the coordinator's address as "
                                 f"HOST:PORT (--coordinator or JAX_COORDINATOR_ADDRESS), got {self.coordinator!r}")

    @property
    def multi(self) -> bool:
        return self.num_processes > 1

    @classmethod
    def from_flags(cls, coordinator=None, num_processes=None, process_id=None, environ=None) -> "Processes":
        """Flags where given, else ``JAX_COORDINATOR_ADDRESS`` / ``JAX_NUM_PROCESSES`` / ``JAX_PROCESS_ID``."""
        environ = os.environ if environ is None else environ

        def number(value, var):
            if value is not None:
                return value
            raw = environ.get(var)
            if raw is None or raw == "":
                return None
            try:
                return int(raw)
            except ValueError:
                raise ValueError(f"{var} must be an integer, got {raw!r}") from None

        n = number(num_processes, "JAX_NUM_PROCESSES")
        i = number(process_id, "JAX_PROCESS_ID")
        address = coordinator if coordinator is not None else environ.get("JAX_COORDINATOR_ADDRESS") or None
        if n is None and i not in (None, 0):
            raise ValueError(f"process id {i} given without the number of processes (--num-processes)")
        return cls(coordinator=address, num_processes=1 if n is None else n, process_id=0 if i is None else i)

    def seed_slice(self, n_seeds: int) -> tuple[int, int]:
        """``(offset, count)``: the seeds this process trains; ``ValueError`` unless ``P`` divides them."""
        if n_seeds % self.num_processes:
            raise ValueError(f"seeds ({n_seeds}) must be a multiple of the processes they are split over "
                             f"({self.num_processes})")
        count = n_seeds // self.num_processes
        return self.process_id * count, count


def initialize(processes: Processes, timeout_s: int = 300) -> None:
    """Starts JAX's multi-controller runtime for ``processes`` (nothing for one process).

    Must run before anything touches a JAX device; waits up to ``timeout_s``
    for every process to connect.
    """
    if not processes.multi:
        return

    jax.distributed.initialize(coordinator_address=processes.coordinator, num_processes=processes.num_processes,
                               process_id=processes.process_id, initialization_timeout=timeout_s)


def release() -> None:
    """Leaves the multi-controller runtime (every process calls it at the same point), before any device use.

    JAX's CPU and GPU clients take the process id and count from the
    runtime's state even after ``jax.distributed.shutdown``, so they are reset
    too: the devices this process then creates are its own, as in a
    one-process run.
    """
    if runtime.global_state.client is None:
        return
    if xla_bridge.backends_are_initialized():
        raise RuntimeError("distributed.release() after a JAX device was created: that device belongs to the "
                           "multi-process runtime (a bug in the caller: agree and share before touching devices)")

    jax.distributed.shutdown()
    runtime.global_state.process_id, runtime.global_state.num_processes = 0, 1


def agree(processes: Processes, what: dict, timeout_s: float = SHARE_TIMEOUT_S) -> None:
    """Raises ``ValueError`` on every process unless all processes give the same ``what``.

    Each process publishes ``what`` (JSON) and reads everyone's after a
    barrier, so all of them stop with the same message naming the first
    process and entries that differ from process 0's.
    """
    if not processes.multi:
        return
    client = _client()
    mine = json.dumps(what, sort_keys=True)
    client.key_value_set(f"maac_jax/agree/{processes.process_id}", mine)
    barrier("agree", timeout_s)
    first = json.loads(client.blocking_key_value_get("maac_jax/agree/0", int(timeout_s * 1000)))
    for i in range(1, processes.num_processes):
        other = json.loads(client.blocking_key_value_get(f"maac_jax/agree/{i}", int(timeout_s * 1000)))
        if other != first:
            names = sorted(k for k in set(first) | set(other) if first.get(k) != other.get(k))
            detail = "; ".join(f"{k}: process 0 {first.get(k)!r}, process {i} {other.get(k)!r}" for k in names)
            raise ValueError(f"the processes were started with different commands ({detail[:600]}); "
                             "start every process with the same options")


def _client():
    # The distributed runtime's client (its key-value store and barriers); orbax reaches it the same way.
    return runtime.global_state.client


def barrier(name: str, timeout_s: float = SHARE_TIMEOUT_S) -> None:
    """Waits until every process reached the barrier ``name`` (a no-op without the runtime)."""
    client = _client()
    if client is not None:
        client.wait_at_barrier(f"maac_jax/{name}", timeout_in_ms=int(timeout_s * 1000))


def share(key: str, value: str | None, processes: Processes, timeout_s: float = SHARE_TIMEOUT_S) -> str:
    """Process 0's ``value`` on every process (through the coordinator's key-value store)."""
    if not processes.multi:
        return value
    client = _client()
    if processes.process_id == 0:
        client.key_value_set(f"maac_jax/{key}", value)
        return value
    return client.blocking_key_value_get(f"maac_jax/{key}", int(timeout_s * 1000))


# -- the run folder ------------------------------------------------------------------------------
def process_dir(run_dir, process_id: int) -> Path:
    return Path(run_dir) / f"process-{process_id}"


def write_layout(folder: Path, processes: Processes, n_seeds: int, first_seed: int) -> None:
    """``processes.json`` in a process's folder: the run's process count and this process's seeds."""
    offset, count = processes.seed_slice(n_seeds)
    layout = dict(kind="maac_jax.processes", num_processes=processes.num_processes,
                  process_id=processes.process_id, n_seeds=n_seeds, first_seed=first_seed,
                  seeds=[first_seed + offset + j for j in range(count)])
    tmp = folder / (LAYOUT_FILE + ".tmp")
    tmp.write_text(json.dumps(layout, indent=2))
    os.replace(tmp, folder / LAYOUT_FILE)


def check_layout(run_dir, processes: Processes) -> Path:
    """This process's folder of the multi-process run ``run_dir``; ``ValueError`` naming what does not match."""
    run_dir = Path(run_dir)
    folder = process_dir(run_dir, processes.process_id)
    path = folder / LAYOUT_FILE
    if not path.is_file():
        found = sorted(p.name for p in run_dir.glob("process-*")) if run_dir.is_dir() else []
        if not found and (run_dir / "config.json").is_file():
            raise ValueError(f"{run_dir} is a one-process run; resume it without --num-processes")
        raise ValueError(f"{run_dir} has no {folder.name}/{LAYOUT_FILE} (found {found or 'no process folders'}): "
                         f"not a run of {processes.num_processes} processes on this host's file system")
    try:
        layout = json.loads(path.read_text())
        saved = int(layout["num_processes"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{path} is not a process layout this program wrote ({type(e).__name__}: {e})") from None
    if saved != processes.num_processes:
        raise ValueError(f"{run_dir} was trained by {saved} processes; resume it with --num-processes {saved} "
                         f"(given {processes.num_processes})")
    return folder


def is_process_folder(run_dir) -> bool:
    return (Path(run_dir) / LAYOUT_FILE).is_file()


def read_layout(folder) -> dict:
    """The ``processes.json`` of a process folder (see :func:`write_layout`)."""
    return json.loads((Path(folder) / LAYOUT_FILE).read_text())


def merge(run_dir, num_processes: int) -> list[str]:
    """Writes ``run_dir/metrics.csv`` and ``summary.json`` from the process folders.

    Rows are ordered by seed, then batch (the order of a one-process run's
    file is by chunk; compare by (seed, batch)).  Returns the process folders
    that are missing or unfinished (nothing is written then).
    """
    run_dir = Path(run_dir)
    folders = [process_dir(run_dir, i) for i in range(num_processes)]
    missing = [str(f) for f in folders if not (f / "summary.json").is_file() or not (f / "metrics.csv").is_file()]
    if missing:
        return missing
    rows, columns = [], None
    for f in folders:
        with open(f / "metrics.csv", newline="") as fh:
            reader = csv.DictReader(fh)
            columns = columns or reader.fieldnames
            rows += list(reader)
    rows.sort(key=lambda r: (int(r["seed"]), int(r["batch"])))
    tmp = run_dir / "metrics.csv.tmp"
    with open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=columns)
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, run_dir / "metrics.csv")
    summaries = [json.loads((f / "summary.json").read_text()) for f in folders]
    write_summary(run_dir / "metrics.csv", run_dir / "summary.json", batches=min(s["batches"] for s in summaries),
                  episodes=min(s["episodes"] for s in summaries),
                  diverged=[d for s in summaries for d in s["diverged"]], processes=num_processes,
                  process_folders=[f.name for f in folders])
    return []


def main(argv=None) -> int:
    """``python -m maac_jax.distributed merge RUN_DIR``: merges a multi-process run's folders (see :func:`merge`)."""
    p = argparse.ArgumentParser(prog="python -m maac_jax.distributed",
                                description="merge the process folders of a multi-process run")
    p.add_argument("command", choices=["merge"])
    p.add_argument("run_dir")
    args = p.parse_args(argv)
    found = sorted(Path(args.run_dir).glob("process-*"))
    if not found:
        p.exit(2, f"error: {args.run_dir} has no process-* folders\n")
    n = read_layout(found[0])["num_processes"]
    missing = merge(args.run_dir, n)
    if missing:
        p.exit(2, f"error: not finished or not here: {', '.join(missing)}\n")
    print(f"merged {n} process folders into {args.run_dir}/metrics.csv and summary.json")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
