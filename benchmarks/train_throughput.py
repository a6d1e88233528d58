"""Training throughput: ``python -m benchmarks.train_throughput``.

Prints, for CTC with 8 agents and the reference hyper-parameters:

- seconds per update iteration (critic update + policy update + soft target
  update) at batch 1024, and its achieved GFLOP/s (XLA's flop count of the
  compiled iteration) next to an f32 matmul peak measured in the same process;
- seconds per 12-episode CTC batch of the full loop (rollouts + the
  reference's update schedule: 12 update rounds of 4 iterations per batch
  once the buffer holds a batch).

Reference numbers of the original PyTorch code on the 2-core CPU machine this
project is developed on: 0.24 s per update iteration, 13.0 s per 12-episode
batch.  Ratios against them are only meaningful on that kind of machine.
"""
from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from maac_jax import default_config, make_train

REFERENCE_ITER_S = 0.24
REFERENCE_BATCH_S = 13.0


def _time(fn, reps: int) -> list[float]:
    out = []
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        out.append(time.perf_counter() - t)
    return out


def matmul_peak(n: int = 2048, reps: int = 5) -> float:
    """GFLOP/s of an ``n x n`` f32 matmul (best of ``reps``)."""
    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
    b = jax.random.normal(jax.random.PRNGKey(1), (n, n), jnp.float32)
    f = jax.jit(lambda a, b: a @ b)
    jax.block_until_ready(f(a, b))
    best = min(_time(lambda: f(a, b), reps))
    return 2 * n ** 3 / best / 1e9


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--iters", type=int, default=10, help="timed update iterations per repetition")
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--batches", type=int, default=2, help="timed 12-episode batches")
    p.add_argument("--n-agents", type=int, default=8, choices=(4, 8, 12))
    p.add_argument("--quick", action="store_true", help="fewer repetitions")
    args = p.parse_args(argv)
    if args.quick:
        args.iters, args.reps, args.batches = 3, 1, 1

    config = default_config("ctc", env_kwargs={"n_agents": args.n_agents}, buffer_size=100_000)
    trainer = make_train(config)
    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}), jax {jax.__version__}")
    print(f"CTC {args.n_agents} agents, batch {config.batch_size}, hidden {config.critic_hidden_dim}, "
          f"{config.attend_heads} heads, {config.n_rollouts} rollouts x {config.episode_length} steps")

    run = jax.jit(trainer.run, static_argnums=2, donate_argnums=0)
    # (init shares arrays between parameters and targets: copy so each leaf can be donated)
    state = jax.tree.map(jnp.copy, trainer.init(jax.random.PRNGKey(0)))
    t = time.perf_counter()
    state, _ = run(state, 0, 1)  # first batch: 1,200 transitions, updates start
    jax.block_until_ready(state)
    compile_run = time.perf_counter() - t

    k = jnp.int32(config.episode_length - 1)
    # The state is donated, as it is inside the training scan: otherwise every
    # call would also copy the replay buffer it carries (about 40 ms here).
    step = jax.jit(trainer.update_iteration, donate_argnums=0)
    compiled = step.lower(state, k, jax.random.PRNGKey(0)).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    flops = float(cost.get("flops", float("nan"))) if cost else float("nan")

    box = [jax.tree.map(jnp.copy, state)]

    def iterations():
        s = box[0]
        for i in range(args.iters):
            s, _ = compiled(s, k, jax.random.PRNGKey(i))
        box[0] = s
        return s

    jax.block_until_ready(iterations())
    per_iter = min(_time(iterations, args.reps)) / args.iters
    peak = matmul_peak()

    state, m = run(state, 1, args.batches)  # compiles for this chunk size
    jax.block_until_ready(state)
    first = [1 + args.batches]

    def batches():
        out, _ = run(box2[0], first[0], args.batches)
        box2[0] = out
        first[0] += args.batches
        return out

    box2 = [state]
    batch_times = _time(batches, max(1, args.reps - 1))
    per_batch = min(batch_times) / args.batches
    updates = int(np.asarray(m["updates_in_batch"]).mean())

    rows = [
        ("update iteration (s)", per_iter, REFERENCE_ITER_S),
        ("12-episode batch, full loop (s)", per_batch, REFERENCE_BATCH_S),
    ]
    print()
    print(f"{'measure':<34} {'maac-jax':>10} {'PyTorch ref':>12} {'speed-up':>9}")
    for name, ours, ref in rows:
        print(f"{name:<34} {ours:>10.4f} {ref:>12.2f} {ref / ours:>8.2f}x")
    print(f"{'update iteration GFLOP':<34} {flops / 1e9:>10.2f}")
    print(f"{'achieved GFLOP/s':<34} {flops / per_iter / 1e9:>10.1f}")
    print(f"{'f32 matmul peak GFLOP/s (2048^2)':<34} {peak:>10.1f}   ({flops / per_iter / 1e9 / peak:.0%} of peak)")
    print(f"{'update iterations per batch':<34} {updates:>10d}")
    print(f"{'first-batch compile+run (s)':<34} {compile_run:>10.1f}")
    print("(PyTorch reference numbers were measured on a 2-core CPU machine; ratios hold only there.)")


if __name__ == "__main__":
    main()
