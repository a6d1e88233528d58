"""Cost of each critic as the agents grow: ``python -m benchmarks.scaling [--quick]``.

For MAAC (``maac``), MAAC (Uniform) (``maac_uniform``) and MADDPG+SAC
(``maddpg_sac``) (``--methods``; a name not registered in
``maac_jax.methods`` yet is skipped with a note) on CTC (4 ... 64 agents, 3
collectors per deposit, ``envs_jax.ctc.PRESETS``) and Rover-Tower (4 ... 32
pairs, 6 landmarks), at the methods' default sizes (batch 1024, a baseline's
critic matched to MAAC's parameter count on each task), prints and plots:

- trainable parameters (policies + critics, all agents) and the critic
  hidden width (MAAC's 128; a baseline's, matched to MAAC's parameter count
  at that size, shrinks as its concatenated input grows);
- GFLOP per update iteration: XLA's cost analysis of the compiled
  ``trainer.update_iteration``;
- memory: the replay buffer's bytes per transition and its size at the
  paper's 1e6 transitions (float32 and bfloat16 observations), the
  temporaries of the compiled update iteration, and the peak of the whole
  compiled training chunk (``memory_analysis()``: arguments + outputs -
  donated + temporaries, with the benchmark's buffer of ``--buffer-size``
  transitions);
- seconds per update iteration and per 12-episode batch (rollouts and the
  update schedule), as ``benchmarks.train_throughput.measure`` times them.

Every size runs in its own process with a time limit (``--timeout``): a size
whose buffer does not fit in memory, whose process runs out of memory or
past the limit is reported as such, and the larger sizes of that method are
then not tried ("until a method no longer fits").  The table goes to stdout
(``--markdown`` for Markdown), the numbers to ``OUT/scaling.json`` and the
plot to ``OUT/scaling.png``.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

SIZES = {"ctc": (4, 8, 12, 16, 32, 64), "rover_tower": (4, 8, 16, 32)}  # agents / pairs
QUICK_SIZES = {"ctc": (4, 8, 16), "rover_tower": (4, 8)}
METHODS = ("maac", "maac_uniform", "maddpg_sac")
PAPER_BUFFER = 1_000_000


def env_kwargs(env: str, size: int) -> dict:
    """The environment sizes of one benchmark size: CTC agents, Rover-Tower pairs."""
    if env == "ctc":
        return {"n_agents": size}
    if env == "rover_tower":
        return {"n_pairs": size}
    raise ValueError(f"scaling: unknown task {env!r}; valid: {', '.join(SIZES)}")


def cell_config(method: str, env: str, size: int, buffer_size: int, buffer_dtype: str = "float32"):
    """The config of one (method, task, size) cell: the method's defaults, the benchmark's buffer."""
    from maac_jax import default_config
    from maac_jax.methods import get_method

    uses = get_method(method).uses
    over = {k: v for k, v in dict(buffer_size=buffer_size, buffer_dtype=buffer_dtype).items() if k in uses}
    return default_config(env, method=method, env_kwargs=env_kwargs(env, size), **over)


def critic_hidden(method: str, env: str, size: int) -> int:
    """The critic hidden width of a cell: MAAC's 128, a baseline's matched to MAAC's parameter count there."""
    from maac_jax.methods.sizing import resolve_sizes

    return resolve_sizes(cell_config(method, env, size, buffer_size=12_000)).method.critic_hidden_dim


def buffer_sizes(env: str, size: int, transitions: int = PAPER_BUFFER) -> dict:
    """Bytes per transition and at ``transitions`` of the replay buffer, float32 and bfloat16 observations."""
    import envs_jax
    from maac_jax.buffer import ReplayBuffer
    from maac_jax.config import ENV_DEFAULTS

    e = envs_jax.make(env, **env_kwargs(env, size))
    length, rollouts = ENV_DEFAULTS[env]["episode_length"], 12
    out = dict(n_agents=e.n_agents, obs_dim=e.max_obs_dim)
    for dtype in ("float32", "bfloat16"):
        buf = ReplayBuffer(transitions // rollouts, rollouts, e.n_agents, e.max_obs_dim, length, dtype)
        out[f"bytes_per_transition_{dtype}"] = buf.bytes_per_transition()
        out[f"paper_buffer_bytes_{dtype}"] = buf.nbytes()
    return out


def run_cell(method: str, env: str, size: int, args) -> dict:
    """Measures one cell in this process (``--cell``): the dict of ``train_throughput.measure`` and sizes."""
    from benchmarks.train_throughput import measure

    config = cell_config(method, env, size, args.buffer_size, args.buffer_dtype)
    row = measure(method, env, args.iters, args.reps, args.batches, config=config)
    return row


def spawn_cell(method: str, env: str, size: int, args) -> dict:
    """Runs one cell in a child process under ``args.timeout``; failures become a ``status``."""
    cmd = [sys.executable, "-m", "benchmarks.scaling", "--cell", method, env, str(size),
           "--iters", str(args.iters), "--reps", str(args.reps), "--batches", str(args.batches),
           "--buffer-size", str(args.buffer_size), "--buffer-dtype", args.buffer_dtype]
    t = time.perf_counter()
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=args.timeout, env=os.environ.copy())
    except subprocess.TimeoutExpired:
        return dict(status=f"timeout (> {args.timeout:g} s)")
    wall = time.perf_counter() - t
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if proc.returncode == 0 and lines:
        row = json.loads(lines[-1])
        row.update(status="ok", wall_s=wall)
        return row
    err = proc.stderr.strip().splitlines()
    last = next((ln for ln in reversed(err) if ln.strip()), "") if err else ""
    if proc.returncode in (-9, 137):
        return dict(status="out of memory (process killed)")
    if "needs" in last and "GiB" in last or "RESOURCE_EXHAUSTED" in proc.stderr or "Out of memory" in proc.stderr:
        return dict(status="does not fit: " + last.split(": ", 1)[-1][:160])
    return dict(status=f"failed (exit {proc.returncode}): {last[:160]}")


def measure_all(args) -> list[dict]:
    from maac_jax.methods import METHODS as REGISTERED

    methods = [m for m in args.methods if m in REGISTERED]
    for m in args.methods:
        if m not in REGISTERED:
            print(f"note: method {m!r} is not registered (yet): skipped; registered: {', '.join(REGISTERED)}",
                  flush=True)
    rows = []
    for env in args.env:
        sizes = args.sizes.get(env) or (QUICK_SIZES if args.quick else SIZES)[env]
        for method in methods:
            stopped = None
            for size in sizes:
                base = dict(env=env, method=method, size=size, critic_hidden=critic_hidden(method, env, size),
                            **buffer_sizes(env, size))
                if stopped:
                    rows.append(dict(base, status=f"not tried ({stopped})"))
                    continue
                print(f"measuring {method} on {env} size {size} ...", flush=True)
                r = dict(base, **spawn_cell(method, env, size, args))
                rows.append(r)
                print("  " + (f"{r['iter_s']:.4f} s/iter, {r['batch_s']:.2f} s/batch" if r["status"] == "ok"
                              else r["status"]), flush=True)
                if r["status"] != "ok":
                    stopped = f"size {size} {r['status'].split(':')[0].split(' (')[0]}"
    return rows


def _gib(x) -> str:
    return f"{x / 2**30:.2f}"


def _mib(x) -> str:
    return f"{x / 2**20:.0f}"


COLUMNS = ("task", "method", "size", "agents", "obs", "params", "critic params", "critic hidden", "GFLOP/iter",
           "s/iter",
           "s/batch", "B/trans f32", "B/trans bf16", "1e6 buf GiB f32", "1e6 buf GiB bf16", "update temp MiB",
           "chunk peak MiB", "status")


def table_rows(rows: list[dict]) -> list[list[str]]:
    out = []
    for r in rows:
        ok = r.get("status") == "ok"
        um, pm = r.get("update_memory") or {}, r.get("program_memory") or {}
        out.append([
            r["env"], r["method"], str(r["size"]), str(r["n_agents"]), str(r["obs_dim"]),
            f"{r['params']:,}" if ok else "-", f"{r['critic_params']:,}" if ok else "-", str(r.get("critic_hidden", "-")),
            f"{r['gflop']:.2f}" if ok else "-", f"{r['iter_s']:.4f}" if ok else "-",
            f"{r['batch_s']:.2f}" if ok else "-",
            f"{r['bytes_per_transition_float32']:,.0f}", f"{r['bytes_per_transition_bfloat16']:,.0f}",
            _gib(r["paper_buffer_bytes_float32"]), _gib(r["paper_buffer_bytes_bfloat16"]),
            _mib(um["temp"]) if ok and um else "-", _mib(pm["peak"]) if ok and pm else "-",
            r["status"],
        ])
    return out


def print_table(rows: list[dict], markdown: bool) -> None:
    body = table_rows(rows)
    if markdown:
        print("| " + " | ".join(COLUMNS) + " |")
        print("|" + "---|" * len(COLUMNS))
        for line in body:
            print("| " + " | ".join(line) + " |")
        return
    widths = [max(len(c), *(len(line[i]) for line in body)) if body else len(c) for i, c in enumerate(COLUMNS)]
    print("  ".join(c.rjust(w) for c, w in zip(COLUMNS, widths)))
    for line in body:
        print("  ".join(v.rjust(w) for v, w in zip(line, widths)))


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("params", "parameters"), ("gflop", "GFLOP per update iteration"),
              ("iter_s", "s per update iteration"), ("batch_s", "s per 12-episode batch"),
              ("peak_mib", "chunk peak memory (MiB)")]
    envs = sorted({r["env"] for r in rows})
    fig, axes = plt.subplots(len(envs), len(panels), figsize=(4 * len(panels), 3.2 * len(envs)), squeeze=False)
    for i, env in enumerate(envs):
        for j, (key, title) in enumerate(panels):
            ax = axes[i][j]
            for method in dict.fromkeys(r["method"] for r in rows if r["env"] == env):
                pts = [(r["n_agents"], (r.get("program_memory") or {}).get("peak", 0) / 2**20 if key == "peak_mib"
                        else r[key]) for r in rows if r["env"] == env and r["method"] == method
                       and r["status"] == "ok"]
                if pts:
                    ax.plot(*zip(*pts), marker="o", label=method)
            ax.set_xscale("log", base=2)
            ax.set_yscale("log")
            ax.set_xlabel("agents")
            ax.set_title(f"{env}: {title}", fontsize=9)
            if i == 0 and j == 0 and ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m benchmarks.scaling", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--methods", nargs="+", default=list(METHODS), help="method names (unregistered: skipped)")
    p.add_argument("--env", nargs="+", default=list(SIZES), choices=tuple(SIZES))
    p.add_argument("--ctc-sizes", type=int, nargs="+", help=f"CTC agent counts (default {SIZES['ctc']})")
    p.add_argument("--rover-tower-sizes", type=int, nargs="+",
                   help=f"Rover-Tower pair counts (default {SIZES['rover_tower']})")
    p.add_argument("--iters", type=int, default=5, help="timed update iterations per repetition")
    p.add_argument("--reps", type=int, default=2)
    p.add_argument("--batches", type=int, default=1, help="timed 12-episode batches")
    p.add_argument("--buffer-size", type=int, default=100_000, help="replay buffer of the timed runs (transitions)")
    p.add_argument("--buffer-dtype", default="float32", choices=("float32", "bfloat16", "float16"))
    p.add_argument("--timeout", type=float, default=900.0, help="seconds per size before it counts as too slow")
    p.add_argument("--quick", action="store_true",
                   help=f"sizes {QUICK_SIZES}, 2 iterations x 1 repetition, 12,000-transition buffer")
    p.add_argument("--markdown", action="store_true", help="print the table as Markdown")
    p.add_argument("--out", default="runs/scaling", help="folder of scaling.json and scaling.png")
    p.add_argument("--no-plot", action="store_true")
    p.add_argument("--cell", nargs=3, metavar=("METHOD", "ENV", "SIZE"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.quick:
        args.iters, args.reps, args.batches = 2, 1, 1
        if "--buffer-size" not in (argv if argv is not None else sys.argv):
            args.buffer_size = 12_000
    args.sizes = {"ctc": args.ctc_sizes, "rover_tower": args.rover_tower_sizes}
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.cell:
        method, env, size = args.cell
        row = run_cell(method, env, int(size), args)
        print(json.dumps(row))
        return 0
    import jax

    from benchmarks.train_throughput import matmul_peak

    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}), jax {jax.__version__}, "
          f"{os.cpu_count()} CPU cores, load average {os.getloadavg()[0]:.1f}; "
          f"f32 matmul peak {matmul_peak():.1f} GFLOP/s (2048^2, this process)", flush=True)
    rows = measure_all(args)
    print()
    print_table(rows, args.markdown)
    print(f"(size: CTC agents, Rover-Tower pairs; obs: padded observation width; timed with a "
          f"{args.buffer_size:,}-transition {args.buffer_dtype} buffer; 1e6 buf: the paper's buffer, not allocated)")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "scaling.json").write_text(json.dumps(dict(rows=rows, args={k: v for k, v in vars(args).items()}),
                                                 indent=2, default=str))
    if not args.no_plot:
        plot(rows, out / "scaling.png")
        print(f"plot: {out / 'scaling.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
