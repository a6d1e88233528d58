"""Seeds sharded over local devices (four CPU devices in a subprocess) equal the unsharded run.

``XLA_FLAGS=--xla_force_host_platform_device_count=4`` must be set before JAX
starts, hence the subprocess.  It trains a 4-seed run sharded over four
devices (``RunOptions.devices``) and, for MAAC, the same run once on one
device (MADDPG and COMA are compared with their pinned one-device records
instead), interrupts and resumes the sharded one, for COMA also trains a
two-setting sweep sharded over the four devices (:mod:`maac_jax.sweep`), and
prints what the test asserts.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from maac_jax.runner import RunOptions
from pinned_runs import DATA, read_rows, row_differences

SCRIPT = r"""
import json, sys
import jax, numpy as np
sys.path.insert(0, sys.argv[2])
from test_checkpoint import interrupt_after
from pinned_runs import read_rows
from test_sharding import config_of, learner_of
from test_methods import N_EPISODES
from maac_jax.runner import Run, RunOptions

out = {"devices": len(jax.devices())}
method, reference = sys.argv[3], sys.argv[4]
config = config_of(method)
opts = dict(n_episodes=N_EPISODES, n_seeds=4, chunk_batches=2, checkpoint_every=2, progress=False, plot=False)
runs = {}
for d in ((1, 4) if reference == "one_device" else (4,)):
    run = Run.create(config, RunOptions(devices=d, **opts), f"{sys.argv[1]}/d{d}")
    run.train()
    runs[d] = run
leaf = jax.tree.leaves(learner_of(runs[4].state).critic_params)[0]
out["sharding"] = [str(leaf.sharding.spec), len(leaf.sharding.device_set)]
out["rows"] = read_rows(f"{sys.argv[1]}/d4/metrics.csv")
if reference == "one_device":
    # Every leaf but the buffer's reward sums, which are Kahan pairs (sum s, compensation c, the total s - c):
    # a different rounding moves s and c by about one ulp of s each, so the pair is compared as its total,
    # relative to its size.
    KAHAN = ("s1", "s1_c", "s2", "s2_c")
    def leaves_but_sums(state):
        return jax.tree.leaves(state.replace(buffer=state.buffer.replace(stats=state.buffer.stats.replace(
            **{n: np.zeros(0) for n in KAHAN}))))
    out["max_diff"] = max(float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64)), initial=0.0))
                          for a, b in zip(leaves_but_sums(runs[1].state), leaves_but_sums(runs[4].state)))
    total = lambda st, n: np.asarray(getattr(st, n), np.float64) - np.asarray(getattr(st, n + "_c"), np.float64)
    sa, sb = runs[1].state.buffer.stats, runs[4].state.buffer.stats
    out["sums_rel_diff"] = max(float(np.max(np.abs(total(sa, n) - total(sb, n)) / (1 + np.abs(total(sa, n)))))
                               for n in ("s1", "s2"))
# Interrupted after the first chunk (its checkpoint), resumed: bit-identical to the uninterrupted sharded run.
part = Run.create(config, RunOptions(devices=4, **opts), f"{sys.argv[1]}/part")
interrupt_after(part, 1)
try:
    part.train()
except KeyboardInterrupt:
    pass
resumed = Run.resume(f"{sys.argv[1]}/part")
out["resumed_from"] = resumed.batches_done
resumed.train()
out["resume_equal"] = all(np.array_equal(np.asarray(a), np.asarray(b))
                          for a, b in zip(jax.tree.leaves(runs[4].state), jax.tree.leaves(resumed.state)))
out["csv_equal"] = [l.split(",")[:-1] for l in open(f"{sys.argv[1]}/d4/metrics.csv")] == \
                   [l.split(",")[:-1] for l in open(f"{sys.argv[1]}/part/metrics.csv")]
try:
    RunOptions(n_seeds=6, devices=4).n_devices()
except ValueError as e:
    out["error"] = str(e)
if method == "coma":  # a sweep's settings x seeds sharded like seeds: 2 settings x 2 seeds on 4 devices
    from maac_jax.sweep import Sweep
    sweep = Sweep(("td_lambda", "q_lr"), ((config.method.td_lambda, config.method.q_lr), (0.5, 0.002)))
    swept = Run.create(config, RunOptions(devices=4, **dict(opts, n_seeds=2)), f"{sys.argv[1]}/sweep", sweep=sweep)
    swept.train()
    leaf = jax.tree.leaves(swept.state.learner.critic_params)[0]
    out["sweep_sharding"] = [str(leaf.sharding.spec), len(leaf.sharding.device_set)]
    out["sweep_rows"] = read_rows(f"{sys.argv[1]}/sweep/metrics.csv")
    try:
        RunOptions(n_seeds=1, devices=4).n_devices(3)
    except ValueError as e:
        out["sweep_error"] = str(e)
print("RESULT " + json.dumps(out))
"""


# The one place these tests build configs and read the learner's fields of a TrainState.
def config_of(method):
    from test_methods import tiny_config

    return tiny_config(method)


def learner_of(state):
    return state.learner


# One method of each kind (SAC family, MADDPG family, on-policy).  MAAC: against the same seeds trained on one
# device (two programs).  MADDPG and COMA: seeds 0 and 1 against their pinned one-device records
# (tests/data/pinned: the same config and seeds, trained unsharded), which saves compiling a second program.
# In the default suite COMA's (and its sweep's); MAAC's and MADDPG's under the ``extended`` marker.
@pytest.mark.parametrize("method,reference", [pytest.param("maac", "one_device", marks=pytest.mark.extended),
                                              pytest.param("maddpg", "pinned", marks=pytest.mark.extended),
                                              ("coma", "pinned")])
def test_seeds_sharded_over_four_devices_equal_one_device_and_resume_exactly(tmp_path, method, reference):
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=4".strip()
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
    tests = Path(__file__).parent
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path), str(tests), method, reference], env=env,
                          cwd=tests.parent, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    (line,) = [l for l in proc.stdout.splitlines() if l.startswith("RESULT ")]
    out = json.loads(line[len("RESULT "):])
    assert out["devices"] == 4
    assert out["sharding"] == ["P('seeds',)", 4]
    if reference == "one_device":
        assert out["max_diff"] < 1e-5, out["max_diff"]  # the same numbers as the vmapped program on one device
        assert out["sums_rel_diff"] < 1e-6, out["sums_rel_diff"]
    else:  # every metric of every batch of seeds 0 and 1 (losses, gradient norms, entropies, returns)
        recorded = read_rows(DATA / f"{method}.csv")
        got = [r for r in out["rows"] if r["seed"] in {r["seed"] for r in recorded}]
        assert [(r["seed"], r["batch"]) for r in got] == [(r["seed"], r["batch"]) for r in recorded]
        assert row_differences(got, recorded) == []  # to the pinned records' tolerance
    if method == "coma":  # the sweep's setting 0 (the defaults) is the pinned one-device run of seeds 0 and 1
        assert out["sweep_sharding"] == ["P('seeds',)", 4]
        recorded = read_rows(DATA / "coma.csv")
        got = [{k: v for k, v in r.items() if k not in ("setting", "td_lambda", "q_lr")}
               for r in out["sweep_rows"] if r["setting"] == "0"]
        assert [(r["seed"], r["batch"]) for r in got] == [(r["seed"], r["batch"]) for r in recorded]
        assert row_differences(got, recorded) == []
        assert "settings x seeds (3 x 1 = 3) must be a multiple of the devices" in out["sweep_error"]
    assert out["resumed_from"] == 2 and out["resume_equal"] and out["csv_equal"]
    assert "seeds (6) must be a multiple of the devices they are sharded over (4)" in out["error"]


def test_more_devices_than_there_are_is_a_clear_error():
    with pytest.raises(ValueError, match=r"devices: 5 requested, 1 available"):
        RunOptions(n_seeds=5, devices=5)
    assert RunOptions(n_seeds=3).n_devices() == 1  # the default, all devices: one CPU device here
