"""Learning check on Rover-Tower: ``python -m experiments.learning_check``.

The reference schedule and defaults (12 rollouts, 25-step episodes, tau
0.001), 2,880 episodes, seeds 0-3 trained in one vmapped program.  Prints the
paper's metric (per agent the episode return averaged over rollouts, then the
mean over agents) averaged over windows of episodes, and checks that the
window 2,401-2,880 averages at least ``--threshold`` (6.0) over the seeds
and that episodes 1-480 average below 0 (a random policy scores about -8 to
-11 there).

Why 6.0 over 4 seeds.  Measured on a 2-core CPU box with the original code
(14 seeds) and this one (17 seeds), the 2,401-2,880 window means are
9.17 +- 2.80 and 8.91 +- 2.17 (sd over seeds; Welch p = 0.78; no window of
the six differs, p 0.28-0.78), so the two are indistinguishable.  Per seed,
the original: 7.59 9.40 11.38 12.29 12.57 9.23 7.73 9.22 9.66 8.61 12.47
10.59 3.96 3.67 (seeds 0-13); this code: 5.52 7.12 11.10 11.03 7.90 12.09
5.66 9.44 8.92 12.38 8.99 8.43 10.82 10.55 7.52 6.08 7.97 (seeds 0-16).  The
bar is the original's mean less 2.33 standard deviations of a 4-seed mean
(2.80 / 2): 9.17 - 3.26 = 5.9, rounded to 6.0, so a trainer as good as the
original passes about 99 % of the time.  The former bar (seeds 0+1 >= 10)
was above what the original reliably reaches: 38 % of its seed pairs do.
``tests/test_reference_update.py`` checks the update itself against the
original code.
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import numpy as np

from maac_jax import default_config, make_train, seed_keys

WINDOWS = ((1, 480), (481, 960), (961, 1440), (1441, 1920), (1921, 2400), (2401, 2880))


def window_means(returns: np.ndarray, n_rollouts: int, windows=WINDOWS) -> dict:
    """``returns [seeds, batches]`` (mean over agents) -> per-window per-seed means.

    Batch ``b`` holds episodes ``b * R + 1 .. (b + 1) * R``.
    """
    out = {}
    for lo, hi in windows:
        b0, b1 = (lo - 1) // n_rollouts, hi // n_rollouts
        if b1 <= returns.shape[1]:
            out[f"{lo}-{hi}"] = returns[:, b0:b1].mean(axis=1).tolist()
    return out


THRESHOLD = 6.0
N_SEEDS = 4


def run(n_episodes: int = 2880, n_seeds: int = N_SEEDS, seed: int = 0, **overrides):
    config = default_config("rover_tower", seed=seed, **overrides)
    trainer = make_train(config, n_seeds=n_seeds)
    t0 = time.time()
    n_batches = n_episodes // config.n_rollouts
    state, metrics = jax.jit(jax.vmap(lambda key: trainer.train(key, n_batches)))(seed_keys(seed, n_seeds))
    returns = np.asarray(metrics["episode_return"]).mean(axis=-1)  # [seeds, batches]
    return returns, time.time() - t0, config


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.learning_check", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=2880)
    p.add_argument("--seeds", type=int, default=N_SEEDS)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threshold", type=float, default=THRESHOLD)
    p.add_argument("--json", help="also write the window means to this file")
    args = p.parse_args(argv)
    returns, seconds, config = run(args.episodes, args.seeds, args.seed)
    windows = window_means(returns, config.n_rollouts)
    print(f"Rover-Tower, {args.seeds} seeds x {args.episodes} episodes in {seconds:.0f} s")
    print(f"{'episodes':>12} " + " ".join(f"{'seed ' + str(args.seed + i):>9}" for i in range(args.seeds)) + "     mean")
    for name, vals in windows.items():
        print(f"{name:>12} " + " ".join(f"{v:9.2f}" for v in vals) + f" {np.mean(vals):8.2f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(windows=windows, seconds=seconds, returns=returns.tolist()), f)
    last = windows.get("2401-2880")
    if last is None:
        print("(the run is shorter than the 2401-2880 window: no verdict)")
        return 0
    first = float(np.mean(windows["1-480"]))
    ok = float(np.mean(last)) >= args.threshold and first < 0
    print(f"window 1-480 mean over seeds: {first:.2f} (must be < 0); window 2401-2880: {np.mean(last):.2f} "
          f"(must be >= {args.threshold}) -> {'PASS' if ok else 'FAIL'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
