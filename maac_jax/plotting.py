"""Learning-curve plot: mean episode reward over episodes, mean and 95 % interval over seeds."""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np


def load_curves(metrics_csv) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """Returns ``(episodes, {seed: mean_episode_return per batch})`` from a metrics CSV."""
    with open(metrics_csv, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{metrics_csv} holds no metrics")
    by_seed: dict[int, dict[int, float]] = {}
    episodes: dict[int, int] = {}
    for r in rows:
        b = int(r["batch"])
        by_seed.setdefault(int(r["seed"]), {})[b] = float(r["mean_episode_return"])
        episodes[b] = int(r["episodes"])
    batches = sorted(set.intersection(*(set(v) for v in by_seed.values())))
    return (np.array([episodes[b] for b in batches]),
            {s: np.array([v[b] for b in batches]) for s, v in sorted(by_seed.items())})


def mean_and_interval(curves: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean over seeds (axis 0) and the half-width of a 95 % normal interval."""
    mean = curves.mean(axis=0)
    if curves.shape[0] < 2:
        return mean, np.zeros_like(mean)
    sem = curves.std(axis=0, ddof=1) / np.sqrt(curves.shape[0])
    return mean, 1.96 * sem


def smooth(x: np.ndarray, window: int) -> np.ndarray:
    if window <= 1 or len(x) < window:
        return x
    kernel = np.ones(window) / window
    head = np.cumsum(x[: window - 1]) / np.arange(1, window)
    return np.concatenate([head, np.convolve(x, kernel, mode="valid")])


def plot_learning_curve(metrics_csv, out_png, title: str = "", smooth_window: int | None = None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    episodes, by_seed = load_curves(metrics_csv)
    window = smooth_window or max(1, len(episodes) // 50)
    curves = np.stack([smooth(c, window) for c in by_seed.values()])
    mean, half = mean_and_interval(curves)
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    ax.plot(episodes, mean, color="C0", label=f"MAAC (mean of {len(by_seed)} seed(s))")
    ax.fill_between(episodes, mean - half, mean + half, color="C0", alpha=0.25, label="95% interval")
    ax.set_xlabel("episodes")
    ax.set_ylabel("mean episode reward")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    out_png = Path(out_png)
    fig.savefig(out_png)
    plt.close(fig)
    return out_png
