"""Attention analysis of a trained MAAC run: ``python -m experiments.attention RUN_DIR``.

(a) Attention entropy per head per agent over training, from the run's
    ``metrics.csv`` (``attention_entropy_head{h}_agent{i}``, logged by the
    trainer as the mean over each batch's updates), mean over seeds, with the
    maximum (uniform attention over the ``N - 1`` other agents) ``log(N - 1)``
    marked: the Rover-Tower rovers (the paper's appendix figure) or all CTC
    agents.  Writes ``entropy.csv`` and ``entropy.png``.
(b) Rover-Tower only: each rover's mean attention weight on each tower as a
    function of the tower it is paired with (the paper's rover-attention
    figure).  The latest checkpoint's policies play ``--n-episodes`` greedy
    episodes per seed; the critic is applied to every visited (observations,
    actions) and rover ``r``'s weights on the tower agents are averaged over
    steps and episodes, grouped by ``r``'s partner (the pairing is in the
    environment state).  Weights are over all ``N - 1`` other agents, so a
    row of a matrix (one rover, one partner) sums to the attention on
    towers, not to 1.  Prints, per head and for the weights averaged over
    heads, the fraction of (rover, episode) pairs whose most-attended tower
    over the episode is its partner (chance: ``1 / pairs``).  Writes
    ``rover_attention.csv``, ``rover_attention.png`` and ``partner.json``.

Outputs go to ``RUN_DIR/attention/`` (``--out``).  ``--seeds`` picks seeds of
the run (default: all).  A hyper-parameter sweep's run (``--sweep``) is
analysed one setting at a time: ``--setting K`` (required there) takes that
setting's seeds, and the outputs go to ``RUN_DIR/attention/setting<K>/``.
"""
from __future__ import annotations


import argparse
import csv
import json
import math
import re
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import envs_jax

from maac_jax.checkpoint import CheckpointError
from maac_jax.runner import read_sweep
from maac_jax.sweep import settings_of


# -- (a) entropy over training ------------------------------------------------------------------
def read_entropy(metrics_csv, seeds=None, setting: int | None = None) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """``(episodes [T], entropy [S, T, H, A], seeds)`` from a run's ``metrics.csv``; in a sweep's run,
    the rows of setting ``setting`` only (its ``setting`` column)."""
    with open(metrics_csv, newline="") as f:
        reader = csv.DictReader(f)
        columns = reader.fieldnames or []
        rows = list(reader)
    found = [(int(m[1]), int(m[2]), c) for c in columns
             if (m := re.fullmatch(r"attention_entropy_head(\d+)_agent(\d+)", c))]
    if not found:
        raise ValueError(f"{metrics_csv} has no attention entropy: not a run of an attention method (maac)")
    heads, agents = max(h for h, _, _ in found) + 1, max(a for _, a, _ in found) + 1
    if setting is not None and "setting" not in columns:
        raise ValueError(f"{metrics_csv} has no setting column: not a sweep's run")
    by_seed: dict = {}
    for r in rows:
        s = int(r["seed"])
        if (seeds is not None and s not in seeds) or (setting is not None and int(r["setting"]) != setting):
            continue
        values = np.full((heads, agents), np.nan)
        for h, a, c in found:
            values[h, a] = float(r[c]) if r[c] not in ("", None) else np.nan
        by_seed.setdefault(s, {})[int(r["episodes"])] = values
    if not by_seed:
        raise ValueError(f"{metrics_csv} has no rows for seeds {seeds}" + (f" of setting {setting}" if setting is not None
                                                                          else ""))
    episodes = sorted(set.intersection(*(set(v) for v in by_seed.values())))
    ent = np.stack([np.stack([v[e] for e in episodes]) for _, v in sorted(by_seed.items())])
    return np.array(episodes), ent, sorted(by_seed)


def entropy_analysis(run_dir: Path, out: Path, env: str, n_agents: int, n_pairs: int | None, seeds=None,
                     log=print, setting: int | None = None, label: str = ""):
    """(a); ``setting`` and ``label`` (its ``Sweep.label``, for the title): one setting of a sweep's run."""
    from experiments._analysis import plot_entropy

    episodes, ent, used = read_entropy(run_dir / "metrics.csv", seeds, setting)
    keep = ~np.all(np.isnan(ent), axis=(0, 2, 3))  # batches before the first update have no value
    episodes, ent = episodes[keep], ent[:, keep]
    with open(out / "entropy.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["seed", "episode", "head", "agent", "entropy"])
        for i, s in enumerate(used):
            for t, e in enumerate(episodes):
                for h in range(ent.shape[2]):
                    for a in range(ent.shape[3]):
                        w.writerow([s, int(e), h, a, repr(float(ent[i, t, h, a]))])
    mean = np.nanmean(ent, axis=0) if len(episodes) else np.zeros((0,) + ent.shape[2:])
    if env == "rover_tower":
        agents, names = list(range(n_pairs)), [f"rover {i} (agent {i})" for i in range(n_pairs)]
    else:
        agents, names = list(range(n_agents)), [f"agent {i}" for i in range(n_agents)]
    max_entropy = math.log(n_agents - 1)
    fig = plot_entropy(episodes, mean, agents, names, max_entropy, out / "entropy.png",
                       f"{env}{_titled(label)}: attention entropy per head over training (mean over {len(used)} seed(s)); "
                       f"dashed: uniform log(N-1) = {max_entropy:.3f}")
    log(f"entropy: {out / 'entropy.png'} ({len(episodes)} batches, max entropy log({n_agents}-1) = {max_entropy:.3f})")
    return fig


# -- (b) rover attention over towers -----------------------------------------------------------------
def rover_attention(weights: np.ndarray, tower_rover: np.ndarray) -> dict:
    """The rover-attention matrices and partner fractions.

    Args:
      weights: ``[E, T, H, A, A]`` attention weights of ``E`` episodes of ``T``
        steps (``weights[..., i, j]``: agent ``i``'s weight on agent ``j``),
        agents ordered rovers ``0..P-1`` then towers ``P..2P-1``.
      tower_rover: ``[E, P]``, the rover paired with each tower.

    Returns a dict with ``matrix [P, H, P, P]`` (rover, head, partner tower,
    tower attended; NaN where a rover was never paired with that tower),
    ``all_rovers [H, P, P]`` (every (rover, episode) pair weighted equally),
    ``counts [P, P]`` ((rover, partner) episode counts), ``partner_fraction
    [H]`` and ``partner_fraction_mean_heads``: the fraction of (rover,
    episode) pairs whose tower with the largest episode-mean weight is the
    partner (per head, and for the weights averaged over heads).
    """
    weights = np.asarray(weights, dtype=np.float64)
    tower_rover = np.asarray(tower_rover)
    e, _, h, a, _ = weights.shape
    p = a // 2
    if tower_rover.shape != (e, p):
        raise ValueError(f"tower_rover has shape {tower_rover.shape}, expected {(e, p)}")
    # partner[e, r]: the tower paired with rover r in episode e.
    partner = np.argmax(tower_rover[:, None, :] == np.arange(p)[None, :, None], axis=2)
    on_towers = weights[:, :, :, :p, p:].mean(axis=1)  # [E, H, rover, tower]: episode means
    matrix = np.full((p, h, p, p), np.nan)
    counts = np.zeros((p, p), dtype=int)
    sums = np.zeros((h, p, p))
    for r in range(p):
        for t in range(p):
            sel = partner[:, r] == t
            counts[r, t] = int(sel.sum())
            if sel.any():
                matrix[r, :, t, :] = on_towers[sel, :, r, :].mean(axis=0)
                sums[:, t, :] += on_towers[sel, :, r, :].sum(axis=0)
    per_partner = counts.sum(axis=0)  # [partner tower]
    with np.errstate(invalid="ignore", divide="ignore"):
        all_rovers = sums / per_partner[None, :, None]
    hit = np.argmax(on_towers, axis=-1) == partner[:, None, :]  # [E, H, rover]
    hit_mean = np.argmax(on_towers.mean(axis=1), axis=-1) == partner  # [E, rover]
    return dict(matrix=matrix, all_rovers=all_rovers, counts=counts,
                partner_fraction=hit.mean(axis=(0, 2)), partner_fraction_mean_heads=float(hit_mean.mean()))


def critic_weights(trainer, critic_params, obs, actions):
    """Attention weights ``[B, H, A, A]`` of the critic on a batch (``obs [B, A, D]``, ``actions [B, A]``)."""
    _, _, aux = trainer.learner.networks["critic"].apply({"params": critic_params}, obs, actions)
    return aux["weights"]


def collect_episodes(trainer, learner_state, n_episodes: int, key):
    """Greedy episodes: ``(obs [E, T, A, D], actions [E, T, A], tower_rover [E, P])``."""
    env, length = trainer.env, trainer.config.episode_length
    params = env.default_params.replace(max_steps=length)

    @jax.jit
    def run(learner_state, key):
        k_reset, k_run = jax.random.split(key)
        obs, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, n_episodes), params)
        pairing = state.env_state.tower_rover

        def step(carry, k):
            obs, state = carry
            actions = trainer.act(learner_state, obs, k, False)
            obs2, state2, _, _, _ = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
                jax.random.split(k, n_episodes), state, actions, params)
            return (obs2, state2), (obs, actions)

        _, (o, a) = jax.lax.scan(step, (obs, state), jax.random.split(k_run, length))
        return jnp.swapaxes(o, 0, 1), jnp.swapaxes(a, 0, 1), pairing

    return run(learner_state, key)


def _titled(label: str) -> str:
    return f" [{label}]" if label else ""


def chosen_members(run_seeds: list[int], n_settings: int, seeds=None, setting: int | None = None) -> list[int]:
    """Indices into a run's members (``run_seeds``: each member's seed; a sweep's member ``i * S + j`` is
    setting ``i``, seed ``j``) of the ``seeds`` (all if ``None``) of ``setting`` (a sweep's run: required)."""
    per_setting = len(run_seeds) // n_settings
    if n_settings > 1 and setting is None:
        raise ValueError(f"the run is a sweep of {n_settings} settings: pick one with --setting")
    first = 0 if setting is None else setting * per_setting
    mine = range(first, first + per_setting)
    chosen = [i for i in mine if seeds is None or run_seeds[i] in seeds]
    if not chosen:
        raise ValueError(f"the run has seeds {[run_seeds[i] for i in mine]}, none of {seeds}")
    return chosen


def rover_analysis(run_dir: Path, out: Path, n_episodes: int, seed: int, seeds=None, step=None, log=print,
                   weights_fn=None, setting: int | None = None, label: str = ""):
    """(b) on the run's latest checkpoint; returns the :func:`rover_attention` result and the figure.
    ``setting`` and ``label`` as for :func:`entropy_analysis`."""
    from experiments._analysis import plot_attention_matrices
    from experiments.evaluate import load_policies

    config, n_seeds, trainer, state, meta = load_policies(run_dir, step)
    run_seeds = list(meta.get("seeds", range(n_seeds)))
    chosen = chosen_members(run_seeds, settings_of(read_sweep(run_dir)), seeds, setting)
    weights_all, pairing_all = [], []
    weights_fn = weights_fn or critic_weights  # looked up at call time (tests substitute a hand-built critic)
    apply = jax.jit(lambda cp, o, a: weights_fn(trainer, cp, o, a))
    for i in chosen:
        pick = lambda tree: jax.tree.map(lambda x: x[i], tree)  # noqa: E731
        obs, actions, pairing = collect_episodes(trainer, pick(state.learner), n_episodes,
                                                 jax.random.PRNGKey(seed + run_seeds[i]))
        e, t = obs.shape[:2]
        w = apply(pick(state.learner.critic_params), obs.reshape((e * t,) + obs.shape[2:]), actions.reshape(e * t, -1))
        w = np.asarray(w)
        weights_all.append(w.reshape((e, t) + w.shape[1:]))
        pairing_all.append(np.asarray(pairing))
    result = rover_attention(np.concatenate(weights_all), np.concatenate(pairing_all))
    p = result["counts"].shape[0]
    heads = result["matrix"].shape[1]
    with open(out / "rover_attention.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["rover", "head", "partner_tower", "tower", "weight", "episodes"])
        for r in range(p):
            for h in range(heads):
                for t in range(p):
                    for j in range(p):
                        w.writerow([r, h, t, j, repr(float(result["matrix"][r, h, t, j])), int(result["counts"][r, t])])
        for h in range(heads):
            for t in range(p):
                for j in range(p):
                    w.writerow(["all", h, t, j, repr(float(result["all_rovers"][h, t, j])),
                                int(result["counts"][:, t].sum())])
    episodes = int(result["counts"].sum() // p)
    summary = dict(checkpoint_batches=meta["batches_done"], seeds=[run_seeds[i] for i in chosen],
                   **({} if setting is None else dict(setting=setting, label=label)),
                   episodes=episodes, pairs=p, chance=1.0 / p,
                   partner_fraction_per_head=[float(x) for x in result["partner_fraction"]],
                   partner_fraction_mean_over_heads=result["partner_fraction_mean_heads"])
    (out / "partner.json").write_text(json.dumps(summary, indent=2))
    stacked = np.concatenate([result["matrix"], result["all_rovers"][None]], axis=0)
    fig = plot_attention_matrices(stacked, out / "rover_attention.png",
                                  f"rover attention on towers by paired tower{_titled(label)} ({episodes} greedy episodes, "
                                  f"checkpoint at episode {meta['batches_done'] * config.n_rollouts})",
                                  [f"rover {r}" for r in range(p)] + ["all rovers"])
    fr = ", ".join(f"head {h}: {x:.3f}" for h, x in enumerate(result["partner_fraction"]))
    log(f"fraction of (rover, episode) pairs whose most-attended tower is its partner: {fr}; "
        f"heads averaged: {result['partner_fraction_mean_heads']:.3f} (chance {1 / p:.3f}; {episodes} episodes x "
        f"{p} rovers)")
    log(f"rover attention: {out / 'rover_attention.png'}")
    return result, fig


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.attention", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir", type=Path, help="a run folder of an attention method (maac)")
    p.add_argument("--n-episodes", type=int, default=500, help="greedy evaluation episodes per seed (part b)")
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="seeds of the run to use (default: all)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default: RUN_DIR/attention)")
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default: the latest)")
    p.add_argument("--seed", type=int, default=12345, help="evaluation random seed")
    p.add_argument("--setting", type=int, default=None,
                   help="a sweep's run: the setting to analyse (its index, 0 first; required there)")
    args = p.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    try:
        if args.n_episodes < 1:
            raise ValueError("--n-episodes must be >= 1")
        cfg_path = args.run_dir / "config.json"
        if not cfg_path.exists():
            raise ValueError(f"{args.run_dir} is not a run folder (no config.json)")
        config = json.loads(cfg_path.read_text())["config"]
        env, kw = config["env"], config["env_kwargs"]
        sweep, label = read_sweep(args.run_dir), ""
        if sweep is None and args.setting is not None:
            raise ValueError(f"--setting is for a sweep's run; {args.run_dir} has no sweep")
        if sweep is not None:
            if args.setting is None or not 0 <= args.setting < sweep.n_settings:
                listed = "; ".join(f"{i}: {sweep.label(i)}" for i in range(sweep.n_settings))
                raise ValueError(f"{args.run_dir} is a sweep of {sweep.n_settings} settings: pick one with "
                                 f"--setting K ({listed})" + ("" if args.setting is None else
                                                              f"; got --setting {args.setting}"))
            label = sweep.label(args.setting)

        n_agents = envs_jax.make(env, **kw).n_agents
        out = args.out or args.run_dir / "attention" / ("" if sweep is None else f"setting{args.setting}")
        print(f"writing to {out}; estimated run time: under a minute (compiling the evaluation and critic "
              f"dominates; {args.n_episodes} episodes per seed)" if env == "rover_tower" else
              f"writing to {out}; estimated run time: seconds (reads metrics.csv)")
        out.mkdir(parents=True, exist_ok=True)
        plt.close(entropy_analysis(args.run_dir, out, env, n_agents, kw.get("n_pairs", 4) if env == "rover_tower"
                                   else None, args.seeds, setting=args.setting, label=label))
        if env == "rover_tower":
            _, fig = rover_analysis(args.run_dir, out, args.n_episodes, args.seed, args.seeds, args.step,
                                    setting=args.setting, label=label)
            plt.close(fig)
        else:
            print(f"(the rover-attention matrices are for rover_tower runs; this run is on {env})")
    except (ValueError, CheckpointError) as e:
        p.exit(2, f"error: {e}\n")
    print(f"done: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
