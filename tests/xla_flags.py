"""The XLA flags the test suite compiles with, set before JAX starts (``tests/conftest.py`` and
``tests/pinned_runs.py`` call :func:`use_suite_flags`; the pytest-xdist workers and the tests'
subprocesses inherit them through ``XLA_FLAGS``).

The suite's programs are tiny and compile far longer than they run, so it builds them for compile time:

- ``--xla_backend_optimization_level=0``: LLVM's optimisation level 0 (the method tests: 187 s -> 119 s,
  measured when it was introduced);
- ``--xla_cpu_use_fusion_emitters=false``: XLA's CPU backend emits its fusions with the older elemental
  emitters instead of the MLIR fusion emitters (measured 2026-12-18 on the 2-core box: XLA's backend
  compile time in ``tests/test_methods.py`` 46.8 s -> 21.6 s, that file 72 s -> 44 s; the default suite
  on a fresh clone, 495 tests, 5 min 47 s against 11 min 23 s the day before under level 0 alone).

They are for the tests only: training itself is not faster under the second (``benchmarks.train_throughput
--method maac maddpg --env rover_tower --quick``, alternating in one sitting on a loaded box: MAAC 2.73 / 2.83
s per episode batch with it against 2.39 / 2.55 without, MADDPG 8.26 / 8.54 against 7.38 / 7.87), so the
project's commands keep XLA's defaults.

Both change only how the arithmetic is rounded, not what is computed: every test compares programs built
with the same flags, or with a tolerance.  The pinned runs (``tests/data/pinned``) are recorded under
exactly these flags; the flags are part of the identity that decides between their bit-for-bit and their
tolerance comparison (``tests/pinned_runs.py``).  A flag already named in ``XLA_FLAGS`` is left as given
(``XLA_FLAGS="--xla_backend_optimization_level=3 --xla_cpu_use_fusion_emitters=true" python -m pytest``
runs the suite on the optimised build, where the pinned runs are compared to the tolerance).  A jaxlib whose
XLA no longer knows a flag stops at start-up with "Unknown flags in XLA_FLAGS" naming it: remove it here and
re-record the pinned runs.
"""
from __future__ import annotations

import os

SUITE_FLAGS = {"xla_backend_optimization_level": "0", "xla_cpu_use_fusion_emitters": "false"}


def use_suite_flags(environ=os.environ) -> str:
    """Appends each of :data:`SUITE_FLAGS` not already named to ``environ["XLA_FLAGS"]``; returns it."""
    flags = environ.get("XLA_FLAGS", "")
    for name, value in SUITE_FLAGS.items():
        if name not in flags:
            flags = f"{flags} --{name}={value}".strip()
    environ["XLA_FLAGS"] = flags
    return flags
