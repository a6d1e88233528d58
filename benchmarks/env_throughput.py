"""Environment throughput: env-steps per second of the pure-JAX particle envs.

One *env-step* is one ``step`` of one environment instance.  For every env
and batch size the benchmark jit-compiles

    vmap(reset) once, then  lax.scan(step, length=episode_length)

where each scan iteration draws random actions inside the jit, steps the
``TimeLimit``-wrapped env (auto-reset included) and consumes the result so
that XLA cannot drop any of it, in one of two ways (``--consume``):

- ``sum`` (default): the sums of the observations, the ``next_obs`` and the
  rewards are added into the carry every step.  Every element is computed,
  but a full sum does not care about layout: XLA sums the envs' batch-last
  arrays directly and never builds the batch-major ``[B, A, D]`` copy;
- ``carry``: the observation and ``next_obs`` are kept in the scan carry (as
  a rollout keeps them for the policy and the buffer) and summed once per
  call; rewards are summed every step.  This forces every step's
  observations to be materialised in the batch-major ``[B, A, D]`` layout
  (a transpose of the whole observation on CPU).  A call covers one full
episode; the state is carried from call to call (so each timed call really
crosses an episode boundary and exercises the auto-reset).  Compile time is
measured separately (lower + compile) and excluded from the rates.

With the optional ``jaxmarl`` (or ``bench``) extra installed, JaxMARL's
``MPE_simple_spread_v3`` runs the same way in the same process and the
ratio ours(coop_nav)/JaxMARL is printed.

``--jaxmarl`` times the adapter instead (:mod:`envs_jax.jaxmarl`): for
JaxMARL's simple_spread, simple_tag, simple_reference and SMAX 3m (with the
heuristic enemies), ``TimeLimit(JaxMARLEnv(...))``'s step beside the raw
JaxMARL environment's auto-resetting ``env.step``, both vmapped over the
same batch (1,024 by default), jitted, in a ``lax.scan`` of one episode
length, with the same random actions (the same keys; for SMAX uniform among
the available actions in both, ours from the wrapper's state, JaxMARL's from
its ``get_avail_actions``), both consuming the observations and rewards.
The two are timed in alternation and the ratio wrapped/raw is printed.

    python -m benchmarks.env_throughput                  # full table
    python -m benchmarks.env_throughput --quick          # small & fast
    python -m benchmarks.env_throughput --envs ctc --batch-sizes 8192 --reps 5
    python -m benchmarks.env_throughput --jaxmarl --reps 3
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp

import envs_jax

DEFAULT_ENVS = ("ctc", "rover_tower", "coop_nav")
DEFAULT_BATCH_SIZES = (12, 1024, 8192)
JAXMARL_ENV = "MPE_simple_spread_v3"
JAXMARL_LABEL = "jaxmarl:simple_spread_v3"


@dataclass
class Result:
    env: str
    batch: int
    episode_len: int
    compile_s: float
    times: list  # seconds per timed call (one episode of `batch` envs)

    @property
    def steps(self) -> int:
        return self.batch * self.episode_len

    @property
    def best(self) -> float:
        return self.steps / min(self.times)

    @property
    def median(self) -> float:
        return self.steps / statistics.median(self.times)


def _time_rollout(run, carry, reps: int, warmup: int):
    """Compiles ``run`` (jit), then times ``reps`` calls; returns (compile_s, times)."""
    jitted = jax.jit(run, donate_argnums=0)
    t0 = time.perf_counter()
    compiled = jitted.lower(carry).compile()
    compile_s = time.perf_counter() - t0
    for _ in range(warmup):
        carry = compiled(carry)
        jax.block_until_ready(carry)
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        carry = compiled(carry)
        jax.block_until_ready(carry)
        times.append(time.perf_counter() - t0)
    return compile_s, times, carry


# --------------------------------------------------------------------- ours
def ours_rollout(name: str, batch: int, seed: int = 0, consume: str = "sum"):
    """(run, carry, episode_len) for one of our envs, TimeLimit-wrapped."""
    env = envs_jax.TimeLimit(envs_jax.make(name))
    params = env.default_params
    n_steps = int(params.max_steps)
    n_agents = env.n_agents

    key = jax.random.PRNGKey(seed)
    key, k_reset = jax.random.split(key)
    obs, state = jax.jit(jax.vmap(lambda k: env.reset(k, params)))(jax.random.split(k_reset, batch))
    acc = jnp.zeros((), obs.dtype)

    step = jax.vmap(lambda k, s, a: env.step(k, s, a, params))

    def run(carry):
        def body(c, _):
            key, state, obs, next_obs, acc = c
            key, k_act, k_step = jax.random.split(key, 3)
            actions = jax.random.randint(k_act, (batch, n_agents), 0, 5, dtype=jnp.int32)
            obs, state, reward, done, info = step(jax.random.split(k_step, batch), state, actions)
            acc = acc + jnp.sum(reward)
            if consume == "sum":
                return (key, state, c[2], c[3], acc + jnp.sum(obs) + jnp.sum(info["next_obs"])), None
            return (key, state, obs, info["next_obs"], acc), None

        carry, _ = jax.lax.scan(body, carry, None, length=n_steps)
        key, state, obs, next_obs, acc = carry
        return key, state, obs, next_obs, acc + jnp.sum(obs) + jnp.sum(next_obs)

    return run, (key, state, obs, jnp.copy(obs), acc), n_steps


# ------------------------------------------------------------------ jaxmarl
def jaxmarl_rollout(batch: int, seed: int = 0, consume: str = "sum"):
    """(run, carry, episode_len) for JaxMARL's MPE simple_spread, same protocol."""
    import jaxmarl

    env = jaxmarl.make(JAXMARL_ENV)
    agents = list(env.agents)
    n_agents = len(agents)
    n_actions = [env.action_space(a).n for a in agents]
    assert len(set(n_actions)) == 1, n_actions
    n_act = n_actions[0]
    n_steps = int(env.max_steps)

    key = jax.random.PRNGKey(seed)
    key, k_reset = jax.random.split(key)
    obs, state = jax.jit(jax.vmap(env.reset))(jax.random.split(k_reset, batch))
    acc = jnp.zeros((), obs[agents[0]].dtype)
    step = jax.vmap(env.step)

    def run(carry):
        # JaxMARL auto-resets inside step and returns one observation per agent.
        def body(c, _):
            key, state, obs, acc = c
            key, k_act, k_step = jax.random.split(key, 3)
            a = jax.random.randint(k_act, (batch, n_agents), 0, n_act, dtype=jnp.int32)
            actions = {ag: a[:, i] for i, ag in enumerate(agents)}
            obs, state, reward, done, info = step(jax.random.split(k_step, batch), state, actions)
            acc = acc + sum(jnp.sum(reward[ag]) for ag in agents)
            if consume == "sum":
                return (key, state, c[2], acc + sum(jnp.sum(obs[ag]) for ag in agents)), None
            return (key, state, obs, acc), None

        carry, _ = jax.lax.scan(body, carry, None, length=n_steps)
        key, state, obs, acc = carry
        return key, state, obs, acc + sum(jnp.sum(obs[ag]) for ag in agents)

    return run, (key, state, obs, acc), n_steps


# ------------------------------------------------- the adapter against raw JaxMARL
ADAPTER_ENVS = {  # label: (JaxMARL name, JaxMARLEnv keyword arguments)
    "spread": ("MPE_simple_spread_v3", {}),
    "tag": ("MPE_simple_tag_v3", {}),
    "reference": ("MPE_simple_reference_v3", {}),
    "smax_3m": ("HeuristicEnemySMAX", {"scenario": "3m"}),
}


def _sample(key, avail):
    """Uniform among the available actions, ``avail [B, A, U]`` bool; the same draw in both rollouts."""
    return jax.random.categorical(key, jnp.where(avail, 0.0, -jnp.inf), axis=-1).astype(jnp.int32)


def adapter_rollouts(label: str, batch: int, seed: int = 0):
    """``(wrapped, raw, n_steps)``: ``(run, carry)`` of ``TimeLimit(JaxMARLEnv)`` and of the raw JaxMARL env."""
    from envs_jax.jaxmarl import JaxMARLEnv
    from envs_jax.protocol import action_mask

    name, kwargs = ADAPTER_ENVS[label]
    adapter = JaxMARLEnv(name, **kwargs)
    env, raw = envs_jax.TimeLimit(adapter), adapter.jaxmarl_env
    agents, params = list(adapter.agents), adapter.default_params
    n_steps = int(params.max_steps)
    has_avail = adapter.has_avail_actions
    all_actions = jnp.broadcast_to(jnp.asarray(action_mask(adapter.n_actions)),
                                   (batch, adapter.n_agents, max(adapter.n_actions)))

    key = jax.random.PRNGKey(seed)
    key, k_reset = jax.random.split(key)
    reset_keys = jax.random.split(k_reset, batch)
    _, state = jax.jit(jax.vmap(lambda k: env.reset(k, params)))(reset_keys)
    _, state_r = jax.jit(jax.vmap(raw.reset))(reset_keys)
    step = jax.vmap(lambda k, s, a: env.step(k, s, a, params))
    step_r = jax.vmap(raw.step)

    def raw_avail(st):
        avail = jax.vmap(raw.get_avail_actions)(st)
        u = max(adapter.n_actions)
        return jnp.stack([jnp.pad(avail[a] > 0, ((0, 0), (0, u - avail[a].shape[-1]))) for a in agents], axis=1)

    def wrapped(carry):
        def body(c, _):
            key, state, acc = c
            key, k_act, k_step = jax.random.split(key, 3)
            actions = _sample(k_act, state.avail if has_avail else all_actions)
            obs, state, reward, done, info = step(jax.random.split(k_step, batch), state, actions)
            return (key, state, acc + jnp.sum(obs) + jnp.sum(reward)), None

        return jax.lax.scan(body, carry, None, length=n_steps)[0]

    def unwrapped(carry):
        def body(c, _):
            key, state, acc = c
            key, k_act, k_step = jax.random.split(key, 3)
            actions = _sample(k_act, raw_avail(state) if has_avail else all_actions)
            act = {a: actions[:, i] for i, a in enumerate(agents)}
            obs, state, reward, done, info = step_r(jax.random.split(k_step, batch), state, act)
            acc = acc + sum(jnp.sum(obs[a]) for a in agents) + sum(jnp.sum(reward[a]) for a in agents)
            return (key, state, acc), None

        return jax.lax.scan(body, carry, None, length=n_steps)[0]

    # Separate buffers: each carry is donated to its own rollout.
    return ((wrapped, (key, state, jnp.zeros((), jnp.float32))),
            (unwrapped, (jnp.copy(key), state_r, jnp.zeros((), jnp.float32))), n_steps)


def bench_adapter(label: str, batch: int, reps: int, warmup: int) -> tuple[Result, Result]:
    """Times the wrapped and the raw rollout in alternation (the same load on both); (wrapped, raw)."""
    (run_w, carry_w), (run_r, carry_r), n_steps = adapter_rollouts(label, batch)
    compiled, carries, compile_s = [], [carry_w, carry_r], []
    for run, carry in ((run_w, carry_w), (run_r, carry_r)):
        t0 = time.perf_counter()
        compiled.append(jax.jit(run, donate_argnums=0).lower(carry).compile())
        compile_s.append(time.perf_counter() - t0)
    times = [[], []]
    for i in range(warmup + reps):
        for j in (0, 1):
            t0 = time.perf_counter()
            carries[j] = compiled[j](carries[j])
            jax.block_until_ready(carries[j])
            if i >= warmup:
                times[j].append(time.perf_counter() - t0)
    for j, tag in enumerate(("wrapped", "raw")):
        acc = float(carries[j][-1])
        if not jnp.isfinite(acc):
            raise RuntimeError(f"{label} {tag} batch {batch}: non-finite accumulator {acc}")
    return (Result(f"jaxmarl:{label} wrapped", batch, n_steps, compile_s[0], times[0]),
            Result(f"jaxmarl:{label} raw", batch, n_steps, compile_s[1], times[1]))


def bench(label: str, make, batch: int, reps: int, warmup: int) -> Result:
    run, carry, n_steps = make(batch)
    compile_s, times, carry = _time_rollout(run, carry, reps, warmup)
    acc = float(carry[-1])
    if not jnp.isfinite(acc):
        raise RuntimeError(f"{label} batch {batch}: non-finite accumulator {acc}")
    return Result(label, batch, n_steps, compile_s, times)


def _fmt_rate(x: float) -> str:
    return f"{x / 1e6:9.3f}"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", default=",".join(DEFAULT_ENVS),
                   help=f"comma-separated env names (default: {','.join(DEFAULT_ENVS)})")
    p.add_argument("--batch-sizes", default=",".join(map(str, DEFAULT_BATCH_SIZES)),
                   help="comma-separated batch sizes (default: 12,1024,8192)")
    p.add_argument("--reps", type=int, default=5, help="timed calls (episodes) per cell (default 5)")
    p.add_argument("--warmup", type=int, default=1, help="untimed calls after compiling (default 1)")
    p.add_argument("--quick", action="store_true",
                   help="quick smoke run: batch sizes 12,1024, 2 reps")
    p.add_argument("--no-jaxmarl", action="store_true", help="skip the JaxMARL comparison")
    p.add_argument("--consume", choices=("sum", "carry"), default="sum",
                   help="how each step's observations are consumed (see the module docstring)")
    p.add_argument("--jaxmarl", action="store_true",
                   help="time the JaxMARL adapter (TimeLimit(JaxMARLEnv)) beside the raw JaxMARL envs instead "
                        "(batch 1024 unless --batch-sizes is given)")
    p.add_argument("--jaxmarl-envs", default=",".join(ADAPTER_ENVS),
                   help=f"with --jaxmarl: comma-separated, of {','.join(ADAPTER_ENVS)}")
    args = p.parse_args(argv)
    if args.jaxmarl:
        return main_adapter(p, args, argv)

    envs = [e.strip() for e in args.envs.split(",") if e.strip()]
    for e in envs:
        if e not in envs_jax.ENV_NAMES:
            p.error(f"unknown env {e!r}; valid: {', '.join(envs_jax.ENV_NAMES)}")
    batch_sizes = [int(b) for b in args.batch_sizes.split(",") if b.strip()]
    reps = args.reps
    if args.quick:
        if "--batch-sizes" not in " ".join(sys.argv if argv is None else argv):
            batch_sizes = [12, 1024]
        reps = min(reps, 2)
    if reps < 1 or any(b < 1 for b in batch_sizes):
        p.error("--reps and batch sizes must be >= 1")

    print(f"jax {jax.__version__}, backend {jax.default_backend()}, devices {jax.devices()}")
    print(f"consume={args.consume}; batch sizes {batch_sizes}, {reps} timed episode(s) per cell after {args.warmup} warm-up; "
          f"rates in M env-steps/s (best = fastest call, median = median call)")

    results: list[Result] = []

    def report(r: Result):
        results.append(r)
        print(f"  {r.env:<26s} batch {r.batch:>6d}  T={r.episode_len:<4d} "
              f"best {_fmt_rate(r.best)}  median {_fmt_rate(r.median)}  compile {r.compile_s:6.2f} s",
              flush=True)

    for name in envs:
        for b in batch_sizes:
            report(bench(name, lambda bb, n=name: ours_rollout(n, bb, consume=args.consume), b, reps, args.warmup))

    have_jaxmarl = False
    if not args.no_jaxmarl:
        try:
            import jaxmarl  # noqa: F401
            have_jaxmarl = True
        except Exception as e:  # ImportError or a broken install
            print(f"jaxmarl not importable ({type(e).__name__}: {e}); skipping the JaxMARL comparison "
                  f"(install the 'jaxmarl' extra to enable it)")
    if have_jaxmarl:
        for b in batch_sizes:
            report(bench(JAXMARL_LABEL, lambda bb: jaxmarl_rollout(bb, consume=args.consume), b, reps, args.warmup))

    # ---- summary table
    print()
    print(f"{'env':<26s} {'batch':>6s} {'T':>4s} {'best M/s':>10s} {'median M/s':>11s} {'compile s':>10s}")
    for r in results:
        print(f"{r.env:<26s} {r.batch:>6d} {r.episode_len:>4d} {r.best / 1e6:>10.3f} "
              f"{r.median / 1e6:>11.3f} {r.compile_s:>10.2f}")
    if have_jaxmarl and "coop_nav" in envs:
        print()
        print("ratio ours(coop_nav) / JaxMARL(simple_spread_v3), same process, same protocol:")
        by = {(r.env, r.batch): r for r in results}
        for b in batch_sizes:
            o, j = by[("coop_nav", b)], by[(JAXMARL_LABEL, b)]
            print(f"  batch {b:>6d}: best {o.best / j.best:6.2f}x   median {o.median / j.median:6.2f}x")
    return 0


def main_adapter(p, args, argv) -> int:
    """``--jaxmarl``: the adapter's cost per step against the raw JaxMARL environments."""
    labels = [e.strip() for e in args.jaxmarl_envs.split(",") if e.strip()]
    for e in labels:
        if e not in ADAPTER_ENVS:
            p.error(f"unknown --jaxmarl-envs entry {e!r}; valid: {', '.join(ADAPTER_ENVS)}")
    given = "--batch-sizes" in " ".join(sys.argv if argv is None else argv)
    batch_sizes = [int(b) for b in args.batch_sizes.split(",") if b.strip()] if given else [1024]
    reps = min(args.reps, 2) if args.quick else args.reps
    if reps < 1 or any(b < 1 for b in batch_sizes):
        p.error("--reps and batch sizes must be >= 1")
    try:
        import jaxmarl  # noqa: F401
    except ImportError as e:
        p.error(f"--jaxmarl needs jaxmarl ({e}); pip install -e '.[jaxmarl]'")

    print(f"jax {jax.__version__}, backend {jax.default_backend()}, devices {jax.devices()}")
    print(f"adapter vs raw JaxMARL; batch sizes {batch_sizes}, {reps} timed episode(s) each after {args.warmup} "
          f"warm-up, wrapped and raw alternating; rates in M env-steps/s")
    pairs = []
    for label in labels:
        for b in batch_sizes:
            w, r = bench_adapter(label, b, reps, args.warmup)
            pairs.append((label, b, w, r))
            for x in (w, r):
                print(f"  {x.env:<28s} batch {x.batch:>6d}  T={x.episode_len:<4d} best {_fmt_rate(x.best)}  "
                      f"median {_fmt_rate(x.median)}  compile {x.compile_s:6.2f} s", flush=True)
    print()
    print(f"{'env':<12s} {'batch':>6s} {'T':>4s} {'wrapped M/s':>12s} {'raw M/s':>9s} "
          f"{'wrapped/raw time: best':>23s} {'median':>7s}")
    for label, b, w, r in pairs:
        print(f"{label:<12s} {b:>6d} {w.episode_len:>4d} {w.best / 1e6:>12.3f} {r.best / 1e6:>9.3f} "
              f"{r.best / w.best:>22.2f}x {r.median / w.median:>6.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
