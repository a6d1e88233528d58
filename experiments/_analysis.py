"""Statistics, tables and figures of the paper's experiments (compare, scalability, attention).

Everything here works on plain numpy arrays and CSV rows, so the arithmetic
can be checked against hand-worked examples and figures redrawn from CSVs.

- :func:`t_interval`: mean over seeds and the half-width of the 95 %
  Student-t interval, ``t_{0.975, S-1} * sd / sqrt(S)`` (``sd`` with
  ``ddof=1``; zero width for a single seed).
- :func:`final_stats`: per method the mean +- standard error over seeds of
  each seed's mean reward over the last 10 % of its episode batches.
- :func:`range_normalise` / :func:`improvement`: the scalability table's
  range-normalised reward ``(r - r_random) / (r_best - r_random)`` and
  MAAC's relative improvement ``(n_maac - n_other) / n_other``.
"""
from __future__ import annotations

import csv
import math
import textwrap
from pathlib import Path

import numpy as np

CURVE_COLUMNS = ("method", "seed", "episode", "reward")
FINAL_FRACTION = 0.1
METRIC = ("mean episode reward: per agent the episode return averaged over the episode batch's rollouts, "
          "then averaged over agents")


# -- statistics -------------------------------------------------------------------------------
def t_quantile(n: int, level: float = 0.95) -> float:
    """The two-sided Student-t quantile for ``n`` samples (``n - 1`` degrees of freedom)."""
    from scipy import stats

    return float(stats.t.ppf(0.5 + level / 2, n - 1))


def t_interval(values, level: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """Mean over axis 0 (seeds) and the half-width of the Student-t interval (0 for one seed)."""
    values = np.asarray(values, dtype=np.float64)
    n = values.shape[0]
    mean = values.mean(axis=0)
    if n < 2:
        return mean, np.zeros_like(mean)
    return mean, t_quantile(n, level) * values.std(axis=0, ddof=1) / math.sqrt(n)


def mean_and_se(values) -> tuple[float, float]:
    """Mean and standard error ``sd / sqrt(n)`` (``ddof=1``; NaN for one value)."""
    values = np.asarray(values, dtype=np.float64)
    se = float(values.std(ddof=1) / math.sqrt(len(values))) if len(values) > 1 else math.nan
    return float(values.mean()), se


def tail_length(n_batches: int, fraction: float = FINAL_FRACTION) -> int:
    """Episode batches in the last ``fraction`` of a run (at least one), as ``summary.json`` counts them."""
    return max(1, int(n_batches * fraction))


def smooth(x: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average over ``window`` points (shorter at the start)."""
    x = np.asarray(x, dtype=np.float64)
    if window <= 1 or len(x) == 0:
        return x
    c = np.cumsum(np.concatenate([[0.0], x]))
    idx = np.arange(1, len(x) + 1)
    lo = np.maximum(0, idx - window)
    return (c[idx] - c[lo]) / (idx - lo)


def default_window(n_batches: int) -> int:
    return max(1, n_batches // 50)


def range_normalise(value, low: float, high: float):
    """``(value - low) / (high - low)``: 0 at the random policy, 1 at the best method."""
    if not high > low:
        raise ValueError(f"empty reward range: best {high} is not above the random policy's {low}")
    return (np.asarray(value, dtype=np.float64) - low) / (high - low)


def improvement(norm_maac: float, norm_other: float) -> float:
    """MAAC's relative improvement ``(n_maac - n_other) / n_other`` (NaN when ``n_other <= 0``)."""
    if not norm_other > 0:
        return math.nan
    return (norm_maac - norm_other) / norm_other


# -- curves -------------------------------------------------------------------------------------
class Curves:
    """Per method the reward of every seed over episodes: ``{label: (episodes [T], {seed: reward [T]})}``."""

    def __init__(self, data: dict):
        self.data = data

    @property
    def labels(self) -> list[str]:
        return list(self.data)

    def matrix(self, label: str) -> tuple[np.ndarray, list[int], np.ndarray]:
        """``(episodes [T], seeds, rewards [S, T])`` on the episodes every seed has."""
        episodes, by_seed = self.data[label]
        seeds = sorted(by_seed)
        return episodes, seeds, np.stack([by_seed[s] for s in seeds])

    def rows(self) -> list[dict]:
        out = []
        for label in self.labels:
            episodes, seeds, rewards = self.matrix(label)
            for i, s in enumerate(seeds):
                out += [dict(method=label, seed=s, episode=int(e), reward=float(r))
                        for e, r in zip(episodes, rewards[i])]
        return out

    @classmethod
    def from_rows(cls, rows) -> "Curves":
        data: dict = {}
        for r in rows:
            data.setdefault(r["method"], {}).setdefault(int(r["seed"]), {})[int(r["episode"])] = float(r["reward"])
        out = {}
        for label, by_seed in data.items():
            common = sorted(set.intersection(*(set(v) for v in by_seed.values())))
            out[label] = (np.array(common), {s: np.array([v[e] for e in common]) for s, v in sorted(by_seed.items())})
        return cls(out)

    def write(self, path) -> Path:
        path = Path(path)
        tmp = path.with_suffix(".csv.tmp")
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=CURVE_COLUMNS)
            w.writeheader()
            for row in self.rows():
                w.writerow({**row, "reward": repr(row["reward"])})
        tmp.replace(path)
        return path

    @classmethod
    def read(cls, path) -> "Curves":
        path = Path(path)
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            if tuple(reader.fieldnames or ()) != CURVE_COLUMNS:
                raise ValueError(f"{path}: expected the columns {', '.join(CURVE_COLUMNS)}, got {reader.fieldnames}")
            rows = list(reader)
        if not rows:
            raise ValueError(f"{path} holds no curves")
        return cls.from_rows(rows)


def final_stats(curves: Curves, fraction: float = FINAL_FRACTION, last_episodes: int | None = None) -> dict[str, dict]:
    """Per method: each seed's mean reward over its last ``fraction`` of episode batches (or over the
    batches of its last ``last_episodes`` episodes, a multiple of the episodes per batch), and their
    mean and standard error over seeds."""
    out = {}
    for label in curves.labels:
        episodes, seeds, rewards = curves.matrix(label)
        if last_episodes is None:
            n = tail_length(len(episodes), fraction)
        else:
            n = tail_batches(label, episodes, last_episodes)
        per_seed = rewards[:, -n:].mean(axis=1)
        mean, se = mean_and_se(per_seed)
        batch = int(episodes[0]) if len(episodes) else 0  # episodes per batch (the first batch's count)
        out[label] = dict(mean=mean, se=se, n_seeds=len(seeds), per_seed=dict(zip(seeds, map(float, per_seed))),
                          first_episode=int(episodes[-n]) - batch + 1, last_episode=int(episodes[-1]))
    return out


def whole_batches(last_episodes: int, per_batch: int, total: int) -> bool:
    """Whether the last ``last_episodes`` of a run of ``total`` episodes are whole batches of ``per_batch``."""
    return per_batch > 0 and 1 <= last_episodes <= total and last_episodes % per_batch == 0


def tail_batches(label: str, episodes, last_episodes: int) -> int:
    """Episode batches of a curve's last ``last_episodes`` episodes; ``ValueError`` unless whole batches fit."""
    per_batch = int(episodes[0]) if len(episodes) else 0
    total = int(episodes[-1]) if len(episodes) else 0
    if not whole_batches(last_episodes, per_batch, total):
        raise ValueError(f"final episodes: {last_episodes} is not a whole number of {label}'s episode batches "
                         f"({per_batch} episodes each) between {per_batch} and its {total} episodes")
    return last_episodes // per_batch


def final_table_md(stats: dict[str, dict], caption: str, heading: str = "final reward") -> str:
    """``final.md``: a caption line and a Markdown table, one row per method."""
    lines = [caption, "", f"| method | {heading} (mean ± s.e.) | seeds | episodes averaged |",
             "|---|---|---|---|"]
    for label, s in stats.items():
        se = "n/a" if math.isnan(s["se"]) else f"{s['se']:.3f}"
        lines.append(f"| {label} | {s['mean']:.3f} ± {se} | {s['n_seeds']} | "
                     f"{s['first_episode']}-{s['last_episode']} |")
    return "\n".join(lines) + "\n"


def parse_md_table(text: str) -> list[dict]:
    """The rows of the first Markdown table in ``text`` as dicts keyed by its header."""
    lines = [ln.strip() for ln in text.splitlines() if ln.strip().startswith("|")]
    if len(lines) < 2:
        raise ValueError("no Markdown table found")
    cells = [[c.strip() for c in ln.strip("|").split("|")] for ln in lines]
    header, body = cells[0], cells[2:]
    if not all(set(c) <= set("-: ") for c in cells[1]):
        raise ValueError("the table has no separator line")
    if any(len(r) != len(header) for r in body):
        raise ValueError("a table row has the wrong number of cells")
    return [dict(zip(header, r)) for r in body]


# -- figures ------------------------------------------------------------------------------------
def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def curves_caption(n_seeds: int, window: int, rollouts: int | None, metric: str = METRIC) -> str:
    per = f" ({window * rollouts} episodes)" if rollouts else ""
    return (f"{metric}; trailing moving average over {window} episode batch(es){per}; "
            f"line: mean over {n_seeds} seed(s), band: 95 % Student-t interval over seeds")


LEGEND_INSIDE_MAX = 6  # more curves than this: the legend goes beside the axes
_LINESTYLES = ("-", "--", ":", "-.")


def curve_style(i: int) -> tuple[str, str]:
    """``(colour, line style)`` of the ``i``-th curve: matplotlib's ten colours, then the same
    colours dashed, dotted, dash-dotted, so up to 40 curves (a sweep's grid) look different."""
    return f"C{i % 10}", _LINESTYLES[(i // 10) % len(_LINESTYLES)]


def plot_curves(curves: Curves, out_png, title: str, window: int | None = None, rollouts: int | None = None,
                ylabel: str = "mean episode reward", metric: str = METRIC):
    """``curves.png``: one line (mean over seeds) and one band (95 % t-interval) per method
    (``ylabel``/``metric``: what the curves are, for another quantity than the reward).

    Returns the matplotlib figure (saved, not closed: the caller closes it).
    """
    plt = _pyplot()
    many = len(curves.labels) > LEGEND_INSIDE_MAX
    fig, ax = plt.subplots(figsize=(10.5 if many else 7.5, 5), dpi=100)
    n_seeds = set()
    for i, label in enumerate(curves.labels):
        episodes, seeds, rewards = curves.matrix(label)
        w = window or default_window(len(episodes))
        mean, half = t_interval(np.stack([smooth(r, w) for r in rewards]))
        color, linestyle = curve_style(i)
        ax.plot(episodes, mean, color=color, linestyle=linestyle, label=f"{label} ({len(seeds)} seeds)")
        ax.fill_between(episodes, mean - half, mean + half, color=color, alpha=0.2, linewidth=0)
        n_seeds.add(len(seeds))
    w = window or default_window(max(len(curves.matrix(lb)[0]) for lb in curves.labels))
    ax.set_xlabel("episodes")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    if many:  # beside the axes, where it covers no curve
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, borderaxespad=0.0)
    else:
        ax.legend(loc="best", fontsize=8)
    caption = curves_caption(max(n_seeds), w, rollouts, metric)

    fig.text(0.01, 0.01, "\n".join(textwrap.wrap(caption, 120)), fontsize=7, va="bottom")
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    fig.savefig(out_png)
    return fig


def plot_scalability(points: dict[str, list[tuple[int, float, float]]], out_png, title: str, ylabel: str,
                     caption: str):
    """Per method a line of ``(n_agents, mean, half-width)`` points with error bars; returns the figure."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4.5), dpi=100)
    for i, (label, pts) in enumerate(points.items()):
        pts = sorted(pts)
        x, y, h = (np.array(v, dtype=float) for v in zip(*pts))
        ax.errorbar(x, y, yerr=h, color=f"C{i % 10}", marker="o", capsize=3, label=label)
    ax.set_xlabel("number of agents")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)

    fig.text(0.01, 0.01, "\n".join(textwrap.wrap(caption, 110)), fontsize=7, va="bottom")
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    fig.savefig(out_png)
    return fig


def plot_entropy(episodes: np.ndarray, entropy: np.ndarray, agents: list[int], agent_names: list[str],
                 max_entropy: float, out_png, title: str):
    """Attention entropy ``[T, H, A]`` (mean over seeds) per head over training, one panel per agent,
    with the uniform attention's entropy ``log(N - 1)`` marked; returns the figure."""
    plt = _pyplot()
    n = len(agents)
    cols = min(4, n)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.6 * rows + 0.6), dpi=100, squeeze=False,
                             sharey=True)
    for k, (a, name) in enumerate(zip(agents, agent_names)):
        ax = axes[k // cols][k % cols]
        for h in range(entropy.shape[1]):
            ax.plot(episodes, entropy[:, h, a], color=f"C{h % 10}", label=f"head {h}")
        ax.axhline(max_entropy, color="k", linestyle="--", linewidth=1, label="uniform: log(N-1)")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("episodes", fontsize=8)
        ax.grid(alpha=0.3)
    for k in range(n, rows * cols):
        axes[k // cols][k % cols].axis("off")
    axes[0][0].set_ylabel("attention entropy (nats)")
    axes[0][0].legend(fontsize=7)

    fig.suptitle("\n".join(textwrap.wrap(title, 40 * cols)), fontsize=10)
    fig.tight_layout()
    fig.savefig(out_png)
    return fig


def plot_attention_matrices(matrix: np.ndarray, out_png, title: str, row_names: list[str]):
    """``matrix [R, H, P, P]``: for each row (a rover, or all rovers) and head, the mean attention weight
    on each tower (columns) given the tower the rover is paired with (rows); returns the figure."""
    plt = _pyplot()
    n_rows, heads, p, _ = matrix.shape
    fig, axes = plt.subplots(n_rows, heads, figsize=(2.3 * heads + 1, 2.2 * n_rows + 0.6), dpi=100,
                             squeeze=False)
    vmax = float(np.nanmax(matrix)) if np.isfinite(matrix).any() else 1.0
    im = None
    for r in range(n_rows):
        for h in range(heads):
            ax = axes[r][h]
            im = ax.imshow(matrix[r, h], vmin=0.0, vmax=vmax, cmap="viridis")
            ax.set_xticks(range(p))
            ax.set_yticks(range(p))
            ax.tick_params(labelsize=7)
            if r == n_rows - 1:
                ax.set_xlabel("tower attended", fontsize=8)
            if h == 0:
                ax.set_ylabel(f"{row_names[r]}\npaired tower", fontsize=8)
            if r == 0:
                ax.set_title(f"head {h}", fontsize=9)
    fig.colorbar(im, ax=axes, shrink=0.6, label="mean attention weight")

    fig.suptitle("\n".join(textwrap.wrap(title, 25 * heads + 10)), fontsize=9)
    fig.savefig(out_png)
    return fig
