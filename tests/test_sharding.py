"""Seeds sharded over local devices (four CPU devices in a subprocess) equal the unsharded run.

``XLA_FLAGS=--xla_force_host_platform_device_count=4`` must be set before JAX
starts, hence the subprocess.  It trains the same 4-seed run once on one
device and once sharded over four (``RunOptions.devices``), interrupts and
resumes the sharded one, and prints what the test asserts.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from maac_jax.runner import RunOptions

SCRIPT = r"""
import json, sys
import jax, numpy as np
sys.path.insert(0, sys.argv[2])
from test_checkpoint import interrupt_after
from test_methods import N_EPISODES, tiny_config
from maac_jax.runner import Run, RunOptions

out = {"devices": len(jax.devices())}
config = tiny_config("maac")
opts = dict(n_episodes=N_EPISODES, n_seeds=4, chunk_batches=2, checkpoint_every=2, progress=False, plot=False)
runs = {}
for d in (1, 4):
    run = Run.create(config, RunOptions(devices=d, **opts), f"{sys.argv[1]}/d{d}")
    run.train()
    runs[d] = run
leaf = jax.tree.leaves(runs[4].state.learner.critic_params)[0]
out["sharding"] = [str(leaf.sharding.spec), len(leaf.sharding.device_set)]
out["max_diff"] = max(float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))
                      for a, b in zip(jax.tree.leaves(runs[1].state), jax.tree.leaves(runs[4].state)))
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
    RunOptions(n_seeds=6, devices=4)
except ValueError as e:
    out["error"] = str(e)
print("RESULT " + json.dumps(out))
"""


def test_seeds_sharded_over_four_devices_equal_one_device_and_resume_exactly(tmp_path):
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=4".strip()
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
    tests = Path(__file__).parent
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path), str(tests)], env=env,
                          cwd=tests.parent, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    (line,) = [l for l in proc.stdout.splitlines() if l.startswith("RESULT ")]
    out = json.loads(line[len("RESULT "):])
    assert out["devices"] == 4
    assert out["sharding"] == ["P('seeds',)", 4]
    assert out["max_diff"] < 1e-5  # the same numbers as the vmapped program on one device
    assert out["resumed_from"] == 2 and out["resume_equal"] and out["csv_equal"]
    assert "seeds (6) must be a multiple of the devices they are sharded over (4)" in out["error"]


def test_more_devices_than_there_are_is_a_clear_error():
    with pytest.raises(ValueError, match=r"devices: 5 requested, 1 available"):
        RunOptions(n_seeds=5, devices=5)
    assert RunOptions(n_seeds=3).n_devices() == 1  # the default, all devices: one CPU device here
