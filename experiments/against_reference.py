"""Our runs against a reference curve of :mod:`experiments.reference_jaxmarl_curve`, at equal environment steps.

::

    python -m experiments.against_reference --reference runs/reference_jaxmarl/ippo_ff_mpe:IPPO \\
        --ours runs/jaxmarl-MPE_simple_spread_v3/<time>:MAAC --metric return --out results/<name>

The reference logs once per update (``NUM_ENVS x NUM_STEPS`` environment
steps).  Each of our seeds is averaged over the episode batches whose
environment steps fall in the same window as each reference update
(``((k - 1) U, k U]``, the steps that update's log covers), so both curves
have one point per window, each a mean over seeds with its standard error.
A run folder of a sweep is refused (pass one setting's run).  ``--metric``:
``return`` (our ``mean_episode_return``; the reference's ``return``, already
in our units) or ``win_rate`` (SMAX; our batches where no episode ended are
left out of their window).

Written into ``--out``: ``curves.png`` (left: against environment steps;
right: against wall time per seed, each curve's compile time included: ours
the run's own ``wall_time`` over its seeds trained together, divided by the
seeds; the reference's compile plus run seconds of each seed, one seed at a
time), ``points.csv`` (every window: steps, each curve's mean and standard
error, wall seconds) and ``table.md`` (the windows at 10, 25, 50 and 100 %
of the common budget, and for each of our curves at how many windows its
mean is at or above the reference's, with the smallest margin).
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

from experiments._analysis import _pyplot, mean_and_se

OUR_COLUMN = {"return": "mean_episode_return", "win_rate": "win_rate"}


def _labelled(spec: str) -> tuple[Path, str]:
    path, sep, label = spec.rpartition(":")
    if not sep:
        path, label = spec, ""
    return Path(path), label or Path(path).name


def read_reference(folder: Path, metric: str) -> dict:
    """``{"steps": [K], "values": [seeds, K], "wall": [seeds, K]}`` of a reference folder."""
    with open(folder / "curve.csv") as f:
        rows = list(csv.DictReader(f))
    if rows and metric not in rows[0]:
        raise ValueError(f"{folder}/curve.csv has no {metric} column")
    meta = json.loads((folder / "run.json").read_text())
    seeds = sorted({r["seed"] for r in rows}, key=int)
    k = min(sum(r["seed"] == s for r in rows) for s in seeds)
    values = np.array([[float(r[metric]) for r in rows if r["seed"] == s][:k] for s in seeds])
    wall = np.array([[float(r["wall_s"]) + meta["seeds"][s]["compile_s"] for r in rows if r["seed"] == s][:k]
                     for s in seeds])
    steps = np.array([int(r["env_steps"]) for r in rows if r["seed"] == seeds[0]][:k])
    return dict(steps=steps, values=values, wall=wall, seeds=seeds)


def read_ours(folder: Path, metric: str, steps: np.ndarray) -> dict:
    """Our run's seeds averaged over each reference window (``steps``: the windows' right ends)."""
    config = json.loads((folder / "config.json").read_text())
    if config.get("sweep"):
        raise ValueError(f"{folder} is a sweep: compare one setting's separate run")
    with open(folder / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    column = OUR_COLUMN[metric]
    if rows and column not in rows[0]:
        raise ValueError(f"{folder}/metrics.csv has no {column} column (metric {metric})")
    seeds = sorted({r["seed"] for r in rows}, key=int)
    width = steps[0]
    out_v, out_w = [], []
    for s in seeds:
        mine = [r for r in rows if r["seed"] == s]
        st = np.array([int(r["env_steps"]) for r in mine])
        v = np.array([float(r[column]) if r[column] not in ("", "nan") else np.nan for r in mine])
        w = np.array([float(r["wall_time"]) for r in mine]) / len(seeds)
        vs, ws = [], []
        for right in steps:
            inside = (st > right - width) & (st <= right)
            vs.append(np.nanmean(v[inside]) if inside.any() and np.isfinite(v[inside]).any() else np.nan)
            ws.append(w[inside].max() if inside.any() else np.nan)
        out_v.append(vs)
        out_w.append(ws)
    return dict(values=np.array(out_v), wall=np.array(out_w), seeds=seeds, method=config["config"]["method"]["name"])


def summarise(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    stats = [mean_and_se(values[:, j][np.isfinite(values[:, j])]) for j in range(values.shape[1])]
    return np.array([m for m, _ in stats]), np.array([s for _, s in stats])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.against_reference", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--reference", required=True, metavar="DIR[:LABEL]")
    p.add_argument("--ours", required=True, action="append", metavar="RUN_DIR[:LABEL]")
    p.add_argument("--metric", choices=sorted(OUR_COLUMN), default="return")
    p.add_argument("--title", default="")
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    try:
        ref_dir, ref_label = _labelled(args.reference)
        ref = read_reference(ref_dir, args.metric)
        ours = [(label, read_ours(d, args.metric, ref["steps"])) for d, label in map(_labelled, args.ours)]
    except (OSError, ValueError, KeyError) as e:
        p.exit(2, f"error: {e}\n")
    # The common budget: the windows every curve covers.
    k = min([ref["values"].shape[1]] + [int(np.isfinite(o["values"]).any(0).nonzero()[0].max()) + 1 for _, o in ours])
    steps = ref["steps"][:k]
    curves = [(ref_label, ref["values"][:, :k], ref["wall"][:, :k])] + \
             [(label, o["values"][:, :k], o["wall"][:, :k]) for label, o in ours]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stats = [(label, *summarise(v), np.nanmean(w, 0)) for label, v, w in curves]
    with open(out / "points.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["env_steps"] + [f"{label} {c}" for label, *_ in stats for c in ("mean", "se", "wall_s")])
        for j, s in enumerate(steps):
            w.writerow([int(s)] + [f"{x[j]:.6g}" for _, m, se, wall in stats for x in (m, se, wall)])
    _plot(out / "curves.png", steps, stats, args.metric, args.title, [len(v) for _, v, _ in curves])
    (out / "table.md").write_text(_table(steps, stats, args.metric, [len(v) for _, v, _ in curves]))
    print((out / "table.md").read_text())
    return 0


def _table(steps, stats, metric, n_seeds) -> str:
    picks = sorted({max(0, int(round(f * len(steps))) - 1) for f in (0.1, 0.25, 0.5, 1.0)})
    head = "| environment steps | " + " | ".join(f"{label} ({n} seeds)" for (label, *_), n in zip(stats, n_seeds)) + " |"
    lines = [f"{metric}, mean ± standard error over seeds, per window of {int(steps[0]):,} steps", "", head,
             "|" + "---|" * (len(stats) + 1)]
    for j in picks:
        lines.append(f"| {int(steps[j]):,} | " + " | ".join(f"{m[j]:.3f} ± {se[j]:.3f}" for _, m, se, _ in stats) + " |")
    ref_m = stats[0][1]
    lines.append("")
    for label, m, _, _ in stats[1:]:
        ok = np.isfinite(m) & np.isfinite(ref_m)
        margin = m[ok] - ref_m[ok]
        worst = int(np.argmin(margin))
        lines.append(f"- {label} at or above {stats[0][0]} at {int((margin >= 0).sum())} of {int(ok.sum())} windows; "
                     f"smallest margin {margin[worst]:+.3f} at {int(steps[ok][worst]):,} steps")
    return "\n".join(lines) + "\n"


def _plot(path, steps, stats, metric, title, n_seeds) -> None:
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for (label, m, se, wall), n in zip(stats, n_seeds):
        for ax, x in zip(axes, (steps, wall)):
            line, = ax.plot(x, m, label=f"{label} ({n} seeds)")
            ax.fill_between(x, m - 1.96 * se, m + 1.96 * se, color=line.get_color(), alpha=0.2)
    axes[0].set_xlabel("environment steps per seed")
    axes[1].set_xlabel("wall seconds per seed (compilation included)")
    for ax in axes:
        ax.set_ylabel(metric)
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.suptitle(title or f"{metric} against the reference (95 % bands)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
