"""Peak host memory of a run with and without donating the replay buffer into each chunk.

``python -m benchmarks.donation_memory [--buffer-size N] [--seeds S]`` trains
a short MAAC run on CTC (4 agents) with a large replay buffer twice, each in
its own process (``--donate`` and ``--no-donate``), and prints each
process's peak resident memory (``ru_maxrss``) beside the buffers' size.
Without donation the host loop holds a chunk's input and output state, so
two buffers per seed; with it, one.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile

CHILD = r"""
import json, resource, sys
from maac_jax import default_config
from maac_jax.runner import Run, RunOptions
buffer_size, seeds, donate, out = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3] == "1", sys.argv[4]
config = default_config("ctc", env_kwargs={"n_agents": 4}, buffer_size=buffer_size)
run = Run.create(config, RunOptions(n_episodes=3 * config.n_rollouts, n_seeds=seeds, chunk_batches=1,
                                    checkpoint_every=0, save_buffer=False, progress=False, plot=False,
                                    donate=donate), out)
run.train()
print("RESULT " + json.dumps(dict(peak=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
                                  buffer=run.trainer.buffer.nbytes() * seeds)))
"""


def measure(buffer_size: int, seeds: int, donate: bool) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        proc = subprocess.run([sys.executable, "-c", CHILD, str(buffer_size), str(seeds), "1" if donate else "0",
                               f"{tmp}/run"], capture_output=True, text=True, check=True)
    (line,) = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")]
    return json.loads(line[len("RESULT "):])


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m benchmarks.donation_memory", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--buffer-size", type=int, default=1_000_000, help="replay capacity (the paper's 1e6)")
    p.add_argument("--seeds", type=int, default=2)
    args = p.parse_args(argv)
    gib = 2.0 ** 30
    rows = {d: measure(args.buffer_size, args.seeds, d) for d in (False, True)}
    buffers = rows[True]["buffer"] / gib
    print(f"MAAC on CTC (4 agents), {args.seeds} seed(s) x {args.buffer_size:,} transitions: "
          f"replay buffers {buffers:.2f} GiB in all")
    print(f"{'donate':<8} {'peak RSS (GiB)':>15} {'peak / buffers':>15}")
    for d, r in rows.items():
        print(f"{str(d):<8} {r['peak'] / gib:>15.2f} {r['peak'] / rows[True]['buffer']:>15.2f}")
    print(f"saved by donation: {(rows[False]['peak'] - rows[True]['peak']) / gib:.2f} GiB")


if __name__ == "__main__":
    main()
