"""Tiny pinned runs of every method: the numbers the redesign of issue 18 must not change.

``python tests/pinned_runs.py`` (from the project root, in the suite's XLA
flags, ``tests/xla_flags.py``) records, for every registered method, a tiny Rover-Tower run
of 2 seeds x 4 episode batches through the host loop (``Run``, one-batch
chunks), into ``tests/data/pinned/<method>.csv`` (``metrics.csv`` without
the wall-clock column), ``tests/data/pinned/<method>.npz`` (every array of the final seed-batched state,
by its pytree path), ``tests/data/pinned/checksums.json`` (a digest of each of those arrays and of all of
them) and ``tests/data/pinned/machine.json`` (per method, what identifies the machine and build that recorded
it: :func:`machine_identity`).  ``tests/test_methods.py`` (its host-loop test, for ``ONE_OF_EACH_KIND``) and
``tests/test_pinned_runs.py`` (the other methods) run the same and call :func:`assert_matches_record`.

Floats differ between processors (XLA's CPU code uses the host's instructions: FMA or not, vector widths),
so a record is compared in one of two ways (:func:`comparison`):

- **bit for bit** where this machine's identity equals the recording's (processor vendor, family, model and
  instruction-set extensions, jaxlib's version, the XLA flags): the CSV's text exactly and the state's
  digest;
- **to a tolerance** elsewhere: every float of the CSV within ``|got - want| <= RTOL * |want| + FLOOR *
  scale``, ``scale`` the largest magnitude of that CSV column in the record (the absolute floor for values
  near zero); every float state array within ``RTOL`` of its norm (``|got - want| <= RTOL |want|`` over the
  array; a compensated sum's compensation term at the size of its sum); integers (seeds, counts, random
  keys, buffer indices) and NaNs exactly.  ``MAAC_PINNED_COMPARISON=tolerance`` asks for this comparison on the
  recording machine too.

The state digest does not depend on how the state's pytree is arranged (it
is the digest of the sorted per-array digests), and neither does the tolerance comparison (an array whose
path is gone is matched with any close one of the same dtype and shape at a new path), so a
redesign that moves arrays between fields but computes the same numbers keeps both.
"""
from __future__ import annotations

import csv
import hashlib
import json
import os
import platform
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


# The tolerance comparison: the project's 1e-5 relative; for a CSV cell an absolute floor of 1e-6 of the largest
# magnitude of its column (a value near zero inherits the rounding of the larger numbers it was computed from).
RTOL = 1e-5
FLOOR = 1e-6
# The /proc/cpuinfo flags that change what XLA's CPU backend emits (vector widths, FMA, conversions).
ISA_PREFIXES = ("sse", "ssse", "avx", "fma", "f16c", "amx", "bmi", "gfni", "vaes", "vpclmulqdq", "xop", "popcnt")


def machine_identity(environ=os.environ) -> dict:
    """What makes XLA's CPU code for the same program round the same way: the processor (vendor, family,
    model, instruction-set extensions), jaxlib's version and the XLA flags."""
    import jaxlib

    cpu = {}
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if not line.strip():
                    break  # the first processor's block
                key, _, value = line.partition(":")
                cpu[key.strip()] = value.strip()
    except OSError:
        pass
    flags = cpu.get("flags", "").split()
    return {
        "machine": platform.machine(),
        "vendor": cpu.get("vendor_id", platform.processor()),
        "cpu_family": cpu.get("cpu family", ""),
        "model": cpu.get("model", ""),
        "model_name": cpu.get("model name", ""),
        "isa": sorted(f for f in flags if f.startswith(ISA_PREFIXES)),
        "jaxlib": jaxlib.__version__,
        "xla_flags": sorted(environ.get("XLA_FLAGS", "").split()),
    }


def describe(identity: dict) -> str:
    return (f"{identity['model_name'] or identity['vendor']} (family {identity['cpu_family']} model "
            f"{identity['model']}, {len(identity['isa'])} ISA flags), jaxlib {identity['jaxlib']}")


def comparison(method: str = "maac", environ=os.environ) -> tuple[str, str]:
    """``("bit for bit" | "tolerance", one line saying why)`` for this machine against the machine that
    recorded ``method``'s pinned run."""
    recorded = json.loads((DATA / "machine.json").read_text())[method]
    here = machine_identity(environ)
    differ = [k for k in recorded if recorded[k] != here.get(k)]
    asked = environ.get("MAAC_PINNED_COMPARISON", "")
    if asked not in ("", "tolerance"):
        raise ValueError(f"MAAC_PINNED_COMPARISON={asked!r}: the only value is 'tolerance'")
    if not differ and not asked:
        return "bit for bit", f"pinned runs compared bit for bit: this machine is the recording's, {describe(here)}"
    why = "MAAC_PINNED_COMPARISON=tolerance" if not differ else \
        f"this machine, {describe(here)}, differs from the recording's, {describe(recorded)}, in {', '.join(differ)}"
    return "tolerance", f"pinned runs compared to rtol {RTOL:g} (metrics per value, floor {FLOOR:g} x the column's " \
                        f"largest; state arrays in norm), not bit for bit: {why}"


def _parse(value: str):
    try:
        return int(value)
    except ValueError:
        return float(value)


# A compensated (Kahan) sum's compensation term (``maac_jax.buffer.RewardStats``: ``s1_c`` beside ``s1``) holds
# the sum's rounding error, so it is compared at the sum's size: it may move by what the sum itself may.
COMPENSATION_SUFFIX = "_c"


def _like(path: str, want: dict[str, np.ndarray]) -> np.ndarray:
    """The array whose size sets ``path``'s tolerance: its own, or its sum's for a compensation term."""
    total = path[:-len(COMPENSATION_SUFFIX)]
    if path.endswith(COMPENSATION_SUFFIX) and total in want and want[total].shape == want[path].shape:
        return want[total]
    return want[path]


def _scale(want: np.ndarray) -> float:
    finite = np.abs(want[np.isfinite(want)])
    return float(finite.max()) if finite.size else 0.0


def row_differences(got: list[dict], want: list[dict]) -> list[str]:
    """Where the metric rows ``got`` differ from the record ``want`` beyond the tolerance (empty: none)."""
    if [list(r) for r in got] != [list(r) for r in want]:
        return [f"columns or rows differ: got {len(got)} rows of {list(got[0]) if got else []}, "
                f"recorded {len(want)} of {list(want[0]) if want else []}"]
    problems = []
    for column in (want[0] if want else {}):
        g, w = [_parse(r[column]) for r in got], [_parse(r[column]) for r in want]
        if all(isinstance(v, int) for v in w):
            bad = [i for i, (a, b) in enumerate(zip(g, w)) if a != b]
            problems += [f"{column}, row {i}: {g[i]} != recorded {w[i]} (an integer)" for i in bad]
            continue
        problems += float_differences(g, w, column)
    return problems


def float_differences(g, w, what: str) -> list[str]:
    """Where the floats ``g`` (a CSV column) differ from the recorded ``w`` beyond the tolerance, value by value
    (empty: nowhere)."""
    g, w = np.asarray(g, np.float64), np.asarray(w, np.float64)
    if g.shape != w.shape:
        return [f"{what}: shape {g.shape} != recorded {w.shape}"]
    if (np.isnan(g) != np.isnan(w)).any():
        return [f"{what}: NaN at other places than recorded"]
    both = ~np.isnan(w)
    err = np.abs(g - w)[both]
    allowed = RTOL * np.abs(w[both]) + FLOOR * _scale(w)
    if not (err <= allowed).all():  # also catches an infinity where the record is finite
        i = int(np.argmax(np.where(np.isfinite(err), err / np.maximum(allowed, 1e-300), np.inf)))
        return [f"{what}: {int((~(err <= allowed)).sum())} of {err.size} values beyond the tolerance, worst "
                f"{float(g[both].ravel()[i])!r} against recorded {float(w[both].ravel()[i])!r}"]
    return []


def state_arrays(state) -> dict[str, np.ndarray]:
    """Every array of ``state`` by its pytree path."""
    return {jax.tree_util.keystr(path): np.asarray(x) for path, x in jax.tree_util.tree_leaves_with_path(state)}


def array_difference(g: np.ndarray, w: np.ndarray, like: np.ndarray) -> str | None:
    """Why the float array ``g`` is not the recorded ``w`` (``None``: it is, to the tolerance): NaNs at other
    places, or ``|g - w| > RTOL |like|`` in the Euclidean norm over the array."""
    g, w, like = (np.asarray(x, np.float64) for x in (g, w, like))
    if (np.isnan(g) != np.isnan(w)).any():
        return "NaN at other places than recorded"
    both = ~np.isnan(w)
    err, size = np.linalg.norm((g - w)[both]), np.linalg.norm(like[both])
    if not err <= RTOL * size:  # also an infinity where the record is finite
        return f"differs by {err / size if size else np.inf:.3g} of the recorded array's norm (tolerance {RTOL:g})"
    return None


def array_differences(got: dict[str, np.ndarray], want: dict[str, np.ndarray]) -> list[str]:
    """Where the state arrays ``got`` differ from the recorded ``want`` beyond the tolerance (empty: none).

    A float array is compared as a whole (:func:`array_difference`): Adam's normalised steps turn the rounding
    of a near-zero gradient into a weight's step, so one element may move by more than its own 1e-5 while the
    array as a whole stays within it.  Integer and boolean arrays must be equal.  A recorded array is compared
    with the array at its path; one whose path is gone is matched with any close array of the same dtype and
    shape at a path the record does not have (the pytree rearranged)."""

    def why(g, w, like):
        if np.issubdtype(w.dtype, np.inexact):
            return array_difference(g, w, like)
        n = int((g != w).sum())
        return f"{n} of {w.size} values differ (a {w.dtype} array, compared exactly)" if n else None

    problems, unused = [], dict(got)
    for path, w in want.items():
        like = _like(path, want)
        if path in unused:
            g = unused.pop(path)
            problem = f"shape {g.shape} {g.dtype} != recorded {w.shape} {w.dtype}" \
                if (g.dtype, g.shape) != (w.dtype, w.shape) else why(g, w, like)
            if problem:
                problems.append(f"{path}: {problem}")
            continue
        # moved elsewhere in the pytree: any close array of the same kind at a path the record does not have
        match = next((p for p, g in unused.items() if p not in want and g.dtype == w.dtype and g.shape == w.shape
                      and why(g, w, like) is None), None)
        if match is None:
            problems.append(f"{path}: no {w.dtype} array of shape {w.shape} close to the recorded one")
        else:
            del unused[match]
    problems += [f"{p}: an array the record does not have" for p in unused]
    return problems


def assert_matches_record(method: str, rows: list[dict], state, how: str | None = None) -> None:
    """``rows`` (:func:`read_rows` of the run's ``metrics.csv``) and the final ``state`` equal the pinned
    record of ``method``: bit for bit or to the tolerance, as :func:`comparison` (or ``how``) says."""
    sums = json.loads((DATA / "checksums.json").read_text())
    if method not in sums or not (DATA / f"{method}.npz").exists():
        raise AssertionError(f"no pinned record for {method}: record it with `python tests/pinned_runs.py {method}`")
    recorded = read_rows(DATA / f"{method}.csv")
    how = how or comparison(method)[0]
    if how == "bit for bit":
        assert [list(r) for r in rows] == [list(r) for r in recorded], "columns differ from the pinned run"
        assert rows == recorded, "the metrics differ from the pinned run's text (bit for bit on the recording's " \
            f"machine); to the tolerance: {row_differences(rows, recorded) or 'within it'}"
        digest, digests = state_digest(state)
        assert digest == sums[method]["state"], \
            f"{len(set(digests) - set(sums[method]['arrays']))} of {len(digests)} arrays differ from the pinned run"
        return
    with np.load(DATA / f"{method}.npz") as f:
        want = {k: f[k] for k in f.files}
    problems = row_differences(rows, recorded) + array_differences(state_arrays(state), want)
    assert not problems, f"{method}: {len(problems)} differences from the pinned run beyond the tolerance:\n" + \
        "\n".join(problems[:20])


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
        np.savez_compressed(DATA / f"{method}.npz", **state_arrays(state))
        print(method, digest, len(rows), "rows", len(digests), "arrays")
    path.write_text(json.dumps(sums, indent=1, sort_keys=True) + "\n")
    machines_path = DATA / "machine.json"
    machines = json.loads(machines_path.read_text()) if machines_path.exists() else {}
    machines.update({method: machine_identity() for method in methods})
    machines_path.write_text(json.dumps(machines, indent=1, sort_keys=True) + "\n")


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from maac_jax.methods import METHODS

    record(sys.argv[1:] or list(METHODS))
