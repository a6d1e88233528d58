"""Tiny pinned runs of every method: the numbers the redesign of issue 18 must not change.

``python tests/pinned_runs.py`` (from the project root, in the suite's XLA
flags, ``tests/xla_flags.py``) records, for every registered method, a tiny Rover-Tower run
of 2 seeds x 4 episode batches through the host loop (``Run``, one-batch
chunks), into ``tests/data/pinned/<method>.csv`` (``metrics.csv`` without
the wall-clock column) and ``tests/data/pinned/checksums.json`` (a digest of
every array of the final seed-batched state).  ``tests/test_methods.py`` (its host-loop test, for
``ONE_OF_EACH_KIND``) and ``tests/test_pinned_runs.py`` (the other methods)
runs the same and compares bit for bit.

The state digest does not depend on how the state's pytree is arranged (it
is the digest of the sorted per-array digests), so a redesign that moves
arrays between fields but computes the same numbers keeps it.
"""
from __future__ import annotations

import csv
import hashlib
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from xla_flags import use_suite_flags  # noqa: E402

use_suite_flags()

import jax
import numpy as np

DATA = Path(__file__).parent / "data" / "pinned"
# One method of each kind (SAC family, MADDPG family, on-policy): the methods whose whole contract with the
# trainer the default suite checks; the others (MAAC's learner with another critic, MADDPG's with its own
# critic) get their pinned runs there and the rest under the ``extended`` marker.
ONE_OF_EACH_KIND = ("maac", "maddpg", "coma")
N_SEEDS = 2
TINY = dict(
    env_kwargs={"n_pairs": 2, "n_landmarks": 3}, n_rollouts=3, episode_length=5,
    buffer_size=3 * 40, batch_size=16, steps_per_update=6, num_updates=2, pol_hidden_dim=16,
    critic_hidden_dim=16, attend_heads=2,
)
N_EPISODES = 3 * 4


def leaf_digest(x) -> str:
    a = np.ascontiguousarray(np.asarray(x))
    h = hashlib.sha256(f"{a.dtype.str}{a.shape}".encode())
    h.update(a.tobytes())
    return h.hexdigest()


def state_digest(state) -> tuple[str, list[str]]:
    """``(digest of the sorted array digests, the sorted array digests)``."""
    digests = sorted(leaf_digest(x) for x in jax.tree.leaves(state))
    return hashlib.sha256("".join(digests).encode()).hexdigest(), digests


def read_rows(path) -> list[dict]:
    with open(path, newline="") as f:
        rows = [r for r in csv.DictReader(f)]
    for r in rows:
        r.pop("wall_time", None)
    return sorted(rows, key=lambda r: (int(r["seed"]), int(r["batch"])))


def tiny_run(method: str, run_dir: Path):
    """Trains the pinned tiny run of ``method`` in ``run_dir``; returns ``(rows, final state)``."""
    from maac_jax import default_config
    from maac_jax.methods import get_method
    from maac_jax.runner import Run, RunOptions

    uses = get_method(method).uses
    config = default_config("rover_tower", method=method, **{k: v for k, v in TINY.items() if k in uses})
    run = Run.create(config, RunOptions(n_episodes=N_EPISODES, n_seeds=N_SEEDS, chunk_batches=1, checkpoint_every=0,
                                        progress=False, plot=False), run_dir)
    run.train()
    return read_rows(run_dir / "metrics.csv"), run.state


def record(methods) -> None:
    import tempfile

    DATA.mkdir(parents=True, exist_ok=True)
    path = DATA / "checksums.json"
    sums = json.loads(path.read_text()) if path.exists() else {}
    for method in methods:
        with tempfile.TemporaryDirectory() as tmp:
            rows, state = tiny_run(method, Path(tmp) / "run")
        with open(DATA / f"{method}.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
        digest, digests = state_digest(state)
        sums[method] = dict(state=digest, arrays=digests)
        print(method, digest, len(rows), "rows", len(digests), "arrays")
    path.write_text(json.dumps(sums, indent=1, sort_keys=True) + "\n")


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from maac_jax.methods import METHODS

    record(sys.argv[1:] or list(METHODS))
