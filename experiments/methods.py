"""The methods and their sizes: ``python -m experiments.methods``.

For every registered method and each task at its default size (CTC with 8
agents, Rover-Tower with 4 pairs, Cooperative Navigation with 3 agents),
prints the trainable parameters over all agents (policies + critics; target
networks and batch-norm statistics excluded), the critic hidden size, and
the ratio to MAAC's total.  A baseline's default ``critic_hidden_dim`` is 0,
which picks the size whose total is closest to MAAC's (see
``maac_jax.methods.sizing``); the paper keeps the counts approximately equal,
and this project requires each within 15 % of MAAC's.

``--markdown`` prints the table as Markdown (the README's table is this
output).
"""
from __future__ import annotations

import argparse
import sys

from maac_jax import default_config
from maac_jax.methods import METHODS
from maac_jax.environment import make_env
from maac_jax.methods.sizing import effective_param_counts, param_counts, resolve_sizes

TASKS = ("ctc", "rover_tower", "coop_nav")
TOLERANCE = 0.15


def table(tasks=TASKS) -> list[dict]:
    """One row per (task, method): counts, critic hidden size, ratio to MAAC."""
    rows = []
    for task in tasks:
        reference = None
        for name in METHODS:
            config = default_config(task, method=name)
            resolved = resolve_sizes(config)
            env = make_env(resolved)
            counts = param_counts(resolved, env)
            policy, critic = counts["policy"], counts["critic"]
            total = policy + critic
            effective = sum(effective_param_counts(resolved, env).values())
            if name == "maac":
                reference = total
            rows.append(dict(task=task, method=name, policy=policy, critic=critic, total=total, effective=effective,
                             critic_hidden_dim=resolved.method.critic_hidden_dim,
                             auto=config.method.critic_hidden_dim == 0, ratio=total / reference if reference else 1.0))
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.methods", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--markdown", action="store_true", help="print a Markdown table")
    args = p.parse_args(argv)
    rows = table()
    if args.markdown:
        print("| task | method | policies | critic(s) | total | effective | critic hidden | vs MAAC |")
        print("|---|---|---:|---:|---:|---:|---:|---:|")
        for r in rows:
            hidden = f"{r['critic_hidden_dim']}{' (matched)' if r['auto'] else ''}"
            print(f"| {r['task']} | {r['method']} | {r['policy']:,} | {r['critic']:,} | {r['total']:,} | "
                  f"{r['effective']:,} | "
                  f"{hidden} | {r['ratio']:.3f} |")
    else:
        print(f"{'task':<12} {'method':<13} {'policies':>10} {'critic(s)':>10} {'total':>10} {'effective':>10} "
              f"{'hidden':>8} {'vs MAAC':>8}")
        for r in rows:
            print(f"{r['task']:<12} {r['method']:<13} {r['policy']:>10,} {r['critic']:>10,} {r['total']:>10,} "
                  f"{r['effective']:>10,} "
                  f"{r['critic_hidden_dim']:>7}{'*' if r['auto'] else ' '} {r['ratio']:>8.3f}")
        print("* matched to MAAC's total (critic_hidden_dim 0); effective: without the weights that read padded "
              "observation entries (zero, never trained; docs/methods.md)")
    bad = [r for r in rows if abs(r["ratio"] - 1) > TOLERANCE]
    for r in bad:
        print(f"warning: {r['method']} on {r['task']} is {r['ratio']:.2f}x MAAC's parameter count", file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
