"""Training throughput: ``python -m benchmarks.train_throughput [--method all] [--env ctc rover_tower]``.

Prints, per method (``--method all``: every registered one) and task (CTC
with 8 agents, Rover-Tower with 4 pairs), at the method's default sizes and
batch 1024:

- trainable parameters (policies + critics);
- seconds per update iteration (one of the method's iterations: for MAAC a
  critic update, a policy update and a soft target update; for MADDPG/DDPG
  every agent's critic and policy update on its own minibatch, then the
  targets; for COMA the critic steps over the episode batch and one policy
  step), XLA's flop count of it (``cost_analysis``, which counts a scanned
  loop's body once: MADDPG's sequential policy updates are undercounted), the
  achieved GFLOP/s and its fraction of the f32 matmul peak measured at the
  start (a 2048 x 2048 product);
- the method's update iterations per 12-episode batch, and seconds per
  12-episode batch of the full loop (rollouts + the update schedule, once the
  buffer holds a batch);
- the ratio of each to MAAC's, measured in the same process.

``--continuous`` measures instead every method that handles continuous
actions twice, on the task's discrete and continuous modes, side by side
(seconds per update iteration and per 12-episode batch, and their ratios).

``--sweep N`` measures instead an N-setting hyper-parameter sweep trained in
one program (:mod:`maac_jax.sweep`) against N separate runs of the same
settings, in the same process: compile seconds, seconds per episode batch per
setting, and the whole (compile, warm-up, timed batches) per setting
(:func:`measure_sweep`).

Side by side with the original: when PyTorch is installed and
``MAAC_REFERENCE_DIR`` names a clone of ``shariqiqbal2810/MAAC`` (the
reference test's setup), the original code's update iteration and 12-episode
batch are timed in the same process on each task's shapes
(:mod:`benchmarks.original`; its environment's step is not included) and
the table prints the speed-up of our MAAC over them.  Otherwise the stored
numbers of the original (0.24 s per update iteration, 13.0 s per 12-episode
CTC batch, measured on another day's 2-core CPU machine) are printed for
orientation, and no ratio is formed from them.
"""
from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from envs_jax.protocol import action_sizes
from maac_jax import default_config, make_train
from maac_jax.methods import get_method
from maac_jax.methods.sizing import param_counts
from maac_jax.sweep import Sweep, sweepable_fields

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


def memory_stats(compiled) -> dict:
    """Bytes of a compiled program from XLA's ``memory_analysis()``; ``peak`` = arguments + outputs
    - aliased (donated) + temporaries.  Empty where the backend reports nothing."""
    try:
        m = compiled.memory_analysis()
    except Exception:  # pragma: no cover - backend specific
        m = None
    if m is None:
        return {}
    out = {name: int(getattr(m, f"{name}_size_in_bytes", 0)) for name in ("argument", "output", "alias", "temp")}
    out["peak"] = out["argument"] + out["output"] - out["alias"] + out["temp"]
    return out


def measure(method: str, env: str, iters: int, reps: int, batches: int, n_agents: int = 8, config=None,
            continuous: bool = False) -> dict:
    """Times one method on one task (see the module docstring).

    ``config`` (a ``TrainConfig``) replaces the default one built from
    ``method``, ``env`` and ``n_agents`` (``benchmarks.scaling`` passes its
    sizes that way); ``continuous``: the task's continuous mode.
    """
    if config is None:
        spec = get_method(method)
        overrides = dict(buffer_size=100_000) if "buffer_size" in spec.uses else {}
        if env == "ctc":
            overrides["env_kwargs"] = {"n_agents": n_agents}
        if continuous:
            overrides["env_kwargs"] = {**overrides.get("env_kwargs", {}), "continuous": True}
        config = default_config(env, method=method, **overrides)
        assert set(overrides) <= spec.uses
    method, env = config.method.name, config.env
    trainer = make_train(config)
    counts = param_counts(trainer.config, trainer.env)
    policy_n, critic_n = counts["policy"], counts["critic"]

    jit_run = jax.jit(trainer.run, static_argnums=2, donate_argnums=0)
    programs = {}

    def run(state, first, n):  # compiled ahead of time, once per chunk size, to read its memory analysis
        if n not in programs:
            programs[n] = jit_run.lower(state, first, n).compile()
        return programs[n](state, first)

    # (init shares arrays between parameters and targets: copy so each leaf can be donated)
    state = jax.tree.map(jnp.copy, trainer.init(jax.random.PRNGKey(0)))
    # Enough episode batches for the buffer to hold a batch (1,024 transitions), so updates run.
    warm = 1 if trainer.learner.on_policy else -(-config.batch_size // (config.n_rollouts * config.episode_length))
    t = time.perf_counter()
    state, _ = run(state, 0, warm)
    jax.block_until_ready(state)
    compile_run = time.perf_counter() - t

    step_index = jnp.int32(config.episode_length - 1)  # the end of an episode batch: valid for every method
    # The state is donated, as it is inside the training scan: otherwise every
    # call would also copy the replay buffer it carries.
    step = jax.jit(trainer.update_iteration, donate_argnums=0)
    compiled = step.lower(state, step_index, jax.random.PRNGKey(0)).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    flops = float(cost.get("flops", float("nan"))) if cost else float("nan")

    box = [jax.tree.map(jnp.copy, state)]

    def iterations():
        s = box[0]
        for i in range(iters):
            s, _ = compiled(s, step_index, jax.random.PRNGKey(i))
        box[0] = s
        return s

    jax.block_until_ready(iterations())
    per_iter = min(_time(iterations, reps)) / iters

    state, m = run(state, warm, batches)  # compiles for this chunk size
    jax.block_until_ready(state)
    first = [warm + batches]
    box2 = [state]

    def run_batches():
        out, _ = run(box2[0], first[0], batches)
        box2[0] = out
        first[0] += batches
        return out

    per_batch = min(_time(run_batches, max(1, reps - 1))) / batches
    return dict(method=method, env=env, params=policy_n + critic_n, iter_s=per_iter, batch_s=per_batch,
                obs_dims=tuple(int(d) for d in trainer.env.obs_dims), n_actions=int(action_sizes(trainer.env)[0]),
                episode_length=config.episode_length,
                gflop=flops / 1e9, gflops=flops / per_iter / 1e9,
                iters_per_batch=float(np.asarray(m["updates_in_batch"]).mean()), compile_s=compile_run,
                policy_params=policy_n, critic_params=critic_n, buffer_bytes=trainer.buffer.nbytes(),
                update_memory=memory_stats(compiled), program_memory=memory_stats(programs[batches]))


def measure_sweep(method: str, env: str, n_settings: int, batches: int, n_agents: int = 8) -> dict:
    """An ``n_settings``-setting sweep (one program, :mod:`maac_jax.sweep`) against ``n_settings`` separate
    runs of the same settings, one seed each, timed here one after the other.

    The swept field is ``tau`` (``q_lr`` for a method without one), its values spread around the
    default.  Each program is compiled ahead of time (timed: ``compile_s``), then runs the episode
    batches that fill the buffer to a batch (untimed warm-up, so that updates run) and ``batches``
    timed batches (``run_s``); ``total_s`` is compile + warm-up + timed batches.  Per setting: seconds
    per episode batch of the timed part, and the total divided by the settings.
    """
    spec = get_method(method)
    overrides = dict(buffer_size=100_000) if "buffer_size" in spec.uses else {}
    if env == "ctc":
        overrides["env_kwargs"] = {"n_agents": n_agents}
    config = default_config(env, method=method, **overrides)
    field = "tau" if "tau" in sweepable_fields(type(config.method)) else "q_lr"
    base = getattr(config.method, field)
    sweep = Sweep((field,), tuple((base * (0.5 + i / n_settings),) for i in range(n_settings)))
    sweep.check(config)
    warm = 1 if "batch_size" in spec.config_class.ignored_shared else \
        -(-config.batch_size // (config.n_rollouts * config.episode_length))
    warm = -(-warm // batches) * batches  # whole chunks of ``batches``

    def timed(trainer, keys, hypers) -> dict:
        program = jax.jit(jax.vmap(lambda s, first: trainer.run(s, first, batches), in_axes=(0, None)))
        state = jax.jit(jax.vmap(trainer.init))(keys, hypers)
        t = time.perf_counter()
        compiled = program.lower(state, 0).compile()
        compile_s = time.perf_counter() - t
        t = time.perf_counter()
        for first in range(0, warm, batches):
            state, _ = compiled(state, first)
        jax.block_until_ready(state)
        warm_s = time.perf_counter() - t
        t = time.perf_counter()
        state, m = compiled(state, warm)
        jax.block_until_ready(state)
        run_s = time.perf_counter() - t
        assert np.asarray(m["updates_in_batch"]).min() > 0  # the timed batches update
        return dict(compile_s=compile_s, warm_s=warm_s, run_s=run_s, total_s=compile_s + warm_s + run_s)

    key = jax.random.PRNGKey(0)[None]
    values = {k: jnp.asarray(v) for k, v in sweep.member_values(1).items()}
    swept = timed(make_train(config, n_seeds=n_settings, sweep_fields=sweep.fields),
                  jnp.repeat(key, n_settings, axis=0), values)
    alone = [timed(make_train(sweep.config_of(config, i)), key, None) for i in range(n_settings)]
    separate = {k: sum(a[k] for a in alone) for k in swept}
    return dict(method=method, env=env, n_settings=n_settings, field=field, batches=batches, sweep=swept,
                separate=separate)


def print_sweep_rows(rows: list[dict]) -> None:
    print(f"{'task':<12} {'method':<8} {'N':>3} {'program':<10} {'compile s':>9} {'s/batch/setting':>15} "
          f"{'total s/setting':>15} {'x sweep':>8}")
    for r in rows:
        n = r["n_settings"]
        for name in ("sweep", "separate"):
            t = r[name]
            per_batch = t["run_s"] / r["batches"] / n
            base = r["sweep"]["total_s"] / n
            label = "1 program" if name == "sweep" else f"{n} runs"
            print(f"{r['env']:<12} {r['method']:<8} {n:>3} {label:<10} {t['compile_s']:>9.1f} {per_batch:>15.4f} "
                  f"{t['total_s'] / n:>15.2f} {t['total_s'] / n / base:>7.2f}x")
    print(f"(swept: {', '.join(sorted({r['field'] for r in rows}))}; one seed per setting; s/batch/setting: the "
          "timed batches' seconds per episode batch divided by the settings; total: compile + the warm-up "
          "batches that fill the buffer to a batch + the timed batches)")


def print_continuous_rows(pairs) -> None:
    print(f"{'task':<12} {'method':<13} {'params d/c':>17} {'s/iter d':>9} {'s/iter c':>9} {'c/d':>6} "
          f"{'s/batch d':>10} {'s/batch c':>10} {'c/d':>6}")
    for d, c in pairs:
        print(f"{d['env']:<12} {d['method']:<13} {d['params']:>8,}/{c['params']:<8,} {d['iter_s']:>9.4f} "
              f"{c['iter_s']:>9.4f} {c['iter_s'] / d['iter_s']:>5.2f}x {d['batch_s']:>10.3f} {c['batch_s']:>10.3f} "
              f"{c['batch_s'] / d['batch_s']:>5.2f}x")
    print("(default sizes, batch 1024, the same process; continuous: the fork's continuous mode of the task, "
          "MAAC's baseline from K = baseline_samples own actions, MADDPG's OU exploration)")


def main(argv=None) -> None:
    from maac_jax.methods import METHODS

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--method", nargs="+", default=["maac"], help="method names, or 'all'")
    p.add_argument("--env", nargs="+", default=["ctc", "rover_tower"], choices=("ctc", "rover_tower", "coop_nav"))
    p.add_argument("--iters", type=int, default=10, help="timed update iterations per repetition")
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--batches", type=int, default=2, help="timed 12-episode batches")
    p.add_argument("--n-agents", type=int, default=8, choices=(4, 8, 12), help="CTC agents")
    p.add_argument("--quick", action="store_true", help="fewer repetitions")
    p.add_argument("--sweep", type=int, default=0, metavar="N",
                   help="instead: an N-setting sweep in one program against N separate runs (maac_jax.sweep)")
    p.add_argument("--continuous", action="store_true",
                   help="instead: each method discrete and continuous (the task's continuous mode) side by side")
    args = p.parse_args(argv)
    if args.quick:
        args.iters, args.reps, args.batches = 3, 1, 1
    methods = list(METHODS) if args.method == ["all"] else args.method
    if args.continuous:
        print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}), jax {jax.__version__}")
        pairs = []
        for e in args.env:
            for m in methods:
                if not get_method(m).config_class.continuous_actions:
                    continue
                pair = [measure(m, e, args.iters, args.reps, args.batches, args.n_agents, continuous=c)
                        for c in (False, True)]
                pairs.append(pair)
                print(f"measured {e} {m}", flush=True)
        print()
        print_continuous_rows(pairs)
        return
    if args.sweep:
        print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}), jax {jax.__version__}")
        rows = []
        for e in args.env:
            for m in methods:
                rows.append(measure_sweep(m, e, args.sweep, args.batches, args.n_agents))
                print(f"measured {e} {m}", flush=True)
        print()
        print_sweep_rows(rows)
        return
    if "maac" not in methods:
        methods = ["maac"] + methods  # the in-process baseline of the ratios
    peak = matmul_peak()
    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}), jax {jax.__version__}; "
          f"f32 matmul peak {peak:.1f} GFLOP/s (2048^2, this process)")
    from benchmarks.original import measure_original, reference_dir, why_not

    original_dir = reference_dir()
    rows, originals = [], {}
    for e in args.env:
        for m in methods:
            rows.append(measure(m, e, args.iters, args.reps, args.batches, args.n_agents))
            r = rows[-1]  # as it comes, so that a long run shows what it has measured
            print(f"measured {e} {m}: {r['iter_s']:.4f} s/iter, {r['batch_s']:.3f} s/batch", flush=True)
        if original_dir:
            r = rows[-1]
            originals[e] = measure_original(original_dir, r["obs_dims"], r["n_actions"], r["episode_length"],
                                            iters=args.iters, reps=args.reps, batches=args.batches)
            o = originals[e]
            print(f"measured {e} original MAAC (torch {o['torch']}, {o['threads']} threads): "
                  f"{o['iter_s']:.4f} s/iter, {o['batch_s']:.3f} s/batch", flush=True)
    print()
    print(f"{'task':<12} {'method':<13} {'params':>9} {'s/iter':>8} {'x MAAC':>7} {'GFLOP':>7} {'GFLOP/s':>8} "
          f"{'% peak':>6} {'iter/batch':>10} {'s/batch':>8} {'x MAAC':>7}")
    for r in rows:
        base = next(b for b in rows if b["env"] == r["env"] and b["method"] == "maac")
        print(f"{r['env']:<12} {r['method']:<13} {r['params']:>9,} {r['iter_s']:>8.4f} "
              f"{r['iter_s'] / base['iter_s']:>6.2f}x {r['gflop']:>7.2f} {r['gflops']:>8.1f} "
              f"{100 * r['gflops'] / peak:>5.1f}% {r['iters_per_batch']:>10.0f} {r['batch_s']:>8.3f} "
              f"{r['batch_s'] / base['batch_s']:>6.2f}x")
    print()
    if originals:
        print("the original PyTorch MAAC, same process (batch: without its environment's step):")
        print(f"{'task':<12} {'ours s/iter':>11} {'orig s/iter':>11} {'speed-up':>8} "
              f"{'ours s/batch':>12} {'orig s/batch':>12} {'speed-up':>8}")
        for e, o in originals.items():
            r = next(b for b in rows if b["env"] == e and b["method"] == "maac")
            print(f"{e:<12} {r['iter_s']:>11.4f} {o['iter_s']:>11.4f} {o['iter_s'] / r['iter_s']:>7.2f}x "
                  f"{r['batch_s']:>12.3f} {o['batch_s']:>12.3f} {o['batch_s'] / r['batch_s']:>7.2f}x")
    else:
        print(f"no side-by-side timing of the original ({why_not()}); its numbers stored here come from "
              f"another day's 2-core CPU machine, not this one, so no ratio is printed: "
              f"CTC-8 {REFERENCE_ITER_S} s per update iteration, {REFERENCE_BATCH_S} s per 12-episode batch")

if __name__ == "__main__":
    main()
