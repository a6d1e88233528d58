"""The library of the comparison experiments (``experiments.compare``, ``experiments.scalability``).

What a comparison compares (:class:`Entry`: a method and the settings it
changes), each entry's config and length, the comparison folder
(``comparison.json`` and one ordinary run folder per entry), training its
entries in order with resume, the run-time estimate, and the curves, figure
and tables.  The folder layout and the outputs are described in
:mod:`experiments.compare`.
"""
from __future__ import annotations

import argparse
import dataclasses
import csv
import functools
import importlib
import json
import re
import time
from pathlib import Path
from typing import Any

import numpy as np

import envs_jax
from experiments._analysis import Curves, final_stats, final_table_md, plot_curves, tail_length, whole_batches
from experiments.common import add_checkpoint_arguments, add_tensorboard_flag
from maac_jax import presets
from maac_jax.checkpoint import Checkpointer
from maac_jax.cli import all_fields
from maac_jax.config import TrainConfig
from maac_jax.environment import make_env
from maac_jax.methods import METHODS, config_from_dict, default_config, get_method
from maac_jax.methods.base import learner_param_counts
from maac_jax.methods.sizing import resolve_sizes
from maac_jax.runner import Run, RunOptions, read_run_config, read_sweep
from maac_jax.sweep import Sweep, settings_of

KIND = "maac_jax.comparison"

# MAAC on Rover-Tower at the paper's defaults (8 agents, 12 rollouts x 25 steps, batch 1024, 12 update
# iterations per 12-episode batch): about 2 s per episode batch per seed on the project's 2-core CPU machine
# (the measurement, "about 8 minutes per seed per core" for 2,880 episodes).  Other methods and sizes
# are scaled by their update work (iterations x batch size x parameters) and their sequential steps.
REFERENCE_SECONDS_PER_BATCH = 2.0
STEP_SECONDS = 1e-3  # per sequential environment step of a batch (rollout and scan overhead), same machine


# -- what is compared ------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Entry:
    """One curve of a comparison: a method and the config fields it changes.

    Attributes:
      method: a registered method name.
      overrides: ``(field, value)`` pairs applied on top of the comparison's options.
    """

    method: str
    overrides: tuple[tuple[str, Any], ...] = ()

    @property
    def label(self) -> str:
        if not self.overrides:
            return self.method
        return f"{self.method}({','.join(f'{k}={v}' for k, v in self.overrides)})"

    @property
    def slug(self) -> str:
        """The run folder's name: the label with only file-name-safe characters."""
        return re.sub(r"[^A-Za-z0-9._=-]+", "_", self.label).strip("_")


def _parse_value(name: str, text: str, hint):
    try:
        if hint is bool:
            low = text.lower()
            if low not in ("true", "false", "1", "0", "yes", "no"):
                raise ValueError
            return low in ("true", "1", "yes")
        if hint in (int, float, str):
            return hint(text)
    except ValueError:
        raise ValueError(f"bad variant value {name}={text!r}: expected {hint.__name__}") from None
    raise ValueError(f"variant field {name} cannot be set from the command line")


def parse_variant(spec: str) -> Entry:
    """``METHOD:FIELD=VALUE[,FIELD=VALUE...]`` -> :class:`Entry` (field names with ``_`` or ``-``)."""
    method, sep, rest = spec.partition(":")
    if not sep or not rest:
        raise ValueError(f"bad variant spec {spec!r}: expected METHOD:FIELD=VALUE[,FIELD=VALUE...], "
                         f"e.g. maac:tau=0.005")
    m = get_method(method.strip())
    hints = {name: hint for name, (hint, _) in all_fields().items()}
    pairs = []
    for item in rest.split(","):
        name, eq, value = item.partition("=")
        name = name.strip().replace("-", "_")
        if not eq or not name:
            raise ValueError(f"bad variant spec {spec!r}: {item!r} is not FIELD=VALUE")
        if name not in hints:
            raise ValueError(f"bad variant spec {spec!r}: unknown config field {name!r}")
        if name not in m.uses:
            raise ValueError(f"bad variant spec {spec!r}: method {m.name} does not use {name}")
        pairs.append((name, _parse_value(name, value.strip(), hints[name])))
    if len({n for n, _ in pairs}) != len(pairs):
        raise ValueError(f"bad variant spec {spec!r}: a field is given twice")
    return Entry(m.name, tuple(pairs))


def entries_from(methods: list[str], variants: list[str]) -> list[Entry]:
    """``--methods`` (``all``: every registered method) then ``--variant`` entries; labels must be unique."""
    names: list[str] = []
    for name in methods:
        names += list(METHODS) if name == "all" else [get_method(name).name]
    entries = [Entry(n) for n in dict.fromkeys(names)] + [parse_variant(v) for v in variants]
    labels = [e.label for e in entries]
    dup = sorted({lb for lb in labels if labels.count(lb) > 1})
    if dup:
        raise ValueError(f"the comparison lists {', '.join(dup)} twice")
    slugs = [e.slug for e in entries]
    if len(set(slugs)) != len(slugs):  # pragma: no cover - labels differing only in odd characters
        raise ValueError(f"two labels map to the same folder name: {slugs}")
    if not entries:
        raise ValueError("nothing to compare: give --methods and/or --variant")
    return entries


def entry_configs(env: str, entries: list[Entry], explicit: dict, env_kwargs: dict,
                  log=lambda s: None, preset: str | None = None) -> list[TrainConfig]:
    """Each entry's config: its method's defaults under ``preset`` (:mod:`maac_jax.presets`; ``None``: each
    method's default preset there; ``tuned``: the measured settings of the methods that have them, the
    others' own, said by ``log``), the explicit options it uses, then its overrides.

    An explicit option that no entry uses is an error; one that only some use is reported by ``log``.
    """
    configs, unused_by, untuned = [], {}, []
    for e in entries:
        spec = get_method(e.method)
        used = {k: v for k, v in explicit.items() if k in spec.uses}
        for k in explicit.keys() - used.keys():
            unused_by.setdefault(k, []).append(e.label)
        chosen = preset
        if preset == "tuned" and presets.tuned_for(e.method, env, env_kwargs) is None:
            chosen = "paper"
            untuned.append(e.label)
        configs.append(default_config(env, method=e.method, preset=chosen, **{**used, **dict(e.overrides)},
                                      env_kwargs=env_kwargs))
    if untuned:
        log(f"note: --preset tuned: no measured settings of {', '.join(untuned)} on the "
            f"{presets.family_of(env, env_kwargs)} family (kept at their own defaults)")
    nobody = [k for k, labels in unused_by.items() if len(labels) == len(entries)]
    if nobody:
        raise ValueError(f"no compared method uses {', '.join('--' + k.replace('_', '-') for k in sorted(nobody))}")
    for k, labels in sorted(unused_by.items()):
        log(f"note: --{k.replace('_', '-')} does not apply to {', '.join(labels)} (kept at their defaults)")
    return configs


# -- run-time estimate --------------------------------------------------------------------------------
@functools.lru_cache(maxsize=64)
def _work(config: TrainConfig) -> tuple[float, int]:
    """``(update work per episode batch, sequential steps per batch)`` of ``config``."""
    config = resolve_sizes(config)
    learner = get_method(config.method.name).build(config, make_env(config))
    params = sum(learner_param_counts(learner).values())
    steps = config.n_rollouts * config.episode_length
    if learner.on_policy:
        iters, samples = config.num_updates, steps
    else:
        iters, samples = max(1, steps // config.steps_per_update) * config.num_updates, config.batch_size
    return float(iters * samples * params), config.episode_length


def estimate_seconds(config: TrainConfig, n_seeds: int, batches: int) -> float:
    """Estimated time of ``batches`` episode batches on the project's 2-core CPU box
    (see :data:`REFERENCE_SECONDS_PER_BATCH`)."""
    ref_work, ref_steps = _work(default_config("rover_tower"))
    ref_update = REFERENCE_SECONDS_PER_BATCH - STEP_SECONDS * ref_steps
    work, steps = _work(config)
    per_batch = ref_update * work / ref_work + STEP_SECONDS * steps
    return n_seeds * batches * per_batch


def format_duration(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


# -- the comparison folder --------------------------------------------------------------------------------
def new_comparison_dir(out: str, kind: str, env: str) -> Path:
    base = Path(out) / kind / env.replace(":", "-")  # jaxmarl:NAME -> jaxmarl-NAME
    stamp = time.strftime("%Y%m%d-%H%M%S")
    path, i = base / stamp, 1
    while path.exists():
        path, i = base / f"{stamp}-{i}", i + 1
    path.mkdir(parents=True)
    return path


def create_comparison(directory, env: str, entries: list[Entry], configs: list[TrainConfig],
                      options: RunOptions, sweep: Sweep | None = None) -> Path:
    """Writes ``comparison.json`` into a new or empty ``directory``; with ``sweep`` every entry trains that
    sweep's settings (each must be sweepable by every entry's method)."""
    directory = Path(directory)
    for c in configs:
        if options.n_episodes < c.n_rollouts:
            raise ValueError(f"n_episodes ({options.n_episodes}) must be at least n_rollouts ({c.n_rollouts})")
    check_sweep(entries, configs, sweep)
    if directory.exists() and any(directory.iterdir()):
        raise ValueError(f"{directory} is not empty (use --resume to continue a comparison)")
    directory.mkdir(parents=True, exist_ok=True)
    spec = dict(kind=KIND, env=env, n_seeds=options.n_seeds, n_episodes=options.n_episodes,
                options=dict(chunk_batches=options.chunk_batches, checkpoint_every=options.checkpoint_every,
                             save_buffer=options.save_buffer, keep_checkpoints=options.keep_checkpoints,
                             tensorboard=options.tensorboard, donate=options.donate),
                entries=[dict(label=e.label, method=e.method, overrides=dict(e.overrides), run=f"runs/{e.slug}",
                              config=c.to_dict()) for e, c in zip(entries, configs)])
    if sweep is not None:
        spec["sweep"] = sweep.to_dict()
    (directory / "comparison.json").write_text(json.dumps(spec, indent=2))
    return directory


def check_sweep(entries: list[Entry], configs: list[TrainConfig], sweep: Sweep | None) -> None:
    """``ValueError`` naming the entry unless every entry's method can train ``sweep`` (``None``: fine)."""
    for e, c in zip(entries, configs):
        if sweep is not None:
            try:
                sweep.check(c)
            except ValueError as err:
                raise ValueError(f"{e.label}: {err}") from None


def load_folder_spec(directory, filename: str, kind: str, what: str) -> dict:
    """The JSON ``filename`` of an experiment folder; ``ValueError`` unless it exists and is of ``kind``."""
    path = Path(directory) / filename
    if not path.exists():
        raise ValueError(f"{directory} is not a {what} folder (no {filename})")
    spec = json.loads(path.read_text())
    if spec.get("kind") != kind:
        raise ValueError(f"{directory} is not a {what} folder ({filename} of kind {spec.get('kind')!r})")
    return spec


def load_comparison(directory) -> dict:
    return load_folder_spec(directory, "comparison.json", KIND, "comparison")


def entry_config(spec: dict, entry: dict) -> TrainConfig:
    """The config of one entry of a comparison's ``spec``.

    A comparison written before each method had its own config (one flat config per entry, with its
    length inside) is refused with one line: its outputs redraw with ``--plot-only``, but this version
    cannot resume or extend it.
    """
    if "n_episodes" not in spec or not isinstance(entry["config"].get("method"), dict):
        raise ValueError("this comparison was written before each method had its own config; its curves and "
                         "tables redraw with --plot-only, but this version cannot resume or extend it (maac-jax "
                         "at commit be1d120 or earlier can)")
    return config_from_dict(entry["config"])


def entry_batches(spec: dict, entry: dict) -> int:
    """The episode batches of one entry's run."""
    return spec["n_episodes"] // entry_config(spec, entry).n_rollouts


def set_n_episodes(directory, n_episodes: int) -> None:
    """Changes every method's length (extending a comparison on ``--resume``)."""
    spec = load_comparison(directory)
    for e in spec["entries"]:
        config = entry_config(spec, e)
        if n_episodes < config.n_rollouts:
            raise ValueError(f"n_episodes ({n_episodes}) must be at least n_rollouts ({config.n_rollouts})")
    spec["n_episodes"] = n_episodes
    path = Path(directory) / "comparison.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(spec, indent=2))
    tmp.replace(path)


def entry_status(run_dir: Path, n_batches: int) -> str:
    """``done``, ``partial`` (a checkpoint to continue from) or ``new``."""
    if not (run_dir / "config.json").exists():
        return "new"
    latest = Checkpointer(run_dir / "checkpoints").latest_step() if (run_dir / "checkpoints").exists() else None
    if latest is None:
        return "new"
    summary = run_dir / "summary.json"
    if latest >= n_batches and summary.exists() and json.loads(summary.read_text()).get("batches") == n_batches:
        return "done"
    return "partial"


def estimate_comparison(directory) -> list[tuple[str, str, float]]:
    """``(label, status, seconds left)`` per method of the comparison in ``directory``."""
    directory = Path(directory)
    spec = load_comparison(directory)
    out = []
    for e in spec["entries"]:
        config, n_batches = entry_config(spec, e), entry_batches(spec, e)
        run_dir = directory / e["run"]
        status = entry_status(run_dir, n_batches)
        left = n_batches
        if status != "new":
            left = 0 if status == "done" else n_batches - Checkpointer(run_dir / "checkpoints").latest_step()
        members = spec["n_seeds"] * settings_of(spec_sweep(spec))
        out.append((e["label"], status, estimate_seconds(config, members, max(0, left))))
    return out


def train_comparison(directory, progress: bool = True, tensorboard: bool | None = None, log=print) -> None:
    """Trains (or continues) every method of the comparison in ``directory``, in order."""
    directory = Path(directory)
    spec = load_comparison(directory)
    n = len(spec["entries"])
    for i, e in enumerate(spec["entries"]):
        config, n_batches = entry_config(spec, e), entry_batches(spec, e)
        run_dir = directory / e["run"]
        status = entry_status(run_dir, n_batches)
        head = f"[{i + 1}/{n}] {e['label']}"
        if status == "done":
            log(f"{head}: finished already, skipped ({run_dir})")
            continue
        if status == "partial":
            overrides = dict(n_episodes=spec["n_episodes"], progress=progress, plot=True)
            if tensorboard:
                overrides["tensorboard"] = True
            run = Run.resume(run_dir, overrides)
            log(f"{head}: resuming {run_dir} at episode {run.batches_done * config.n_rollouts}")
        else:
            if (run_dir / "metrics.csv").exists():  # rows of a start killed before its first checkpoint
                stale = run_dir / f"metrics.stale-{time.strftime('%Y%m%d-%H%M%S')}.csv"
                (run_dir / "metrics.csv").replace(stale)
                log(f"{head}: no checkpoint in {run_dir}; its old metrics moved to {stale.name}, starting again")
            o = spec["options"]
            options = RunOptions(n_episodes=spec["n_episodes"], n_seeds=spec["n_seeds"], out_dir=str(directory), chunk_batches=o["chunk_batches"],
                                 checkpoint_every=o["checkpoint_every"], save_buffer=o["save_buffer"],
                                 keep_checkpoints=o["keep_checkpoints"], progress=progress, plot=True,
                                 tensorboard=bool(o["tensorboard"] or tensorboard), donate=o.get("donate", True))
            run = Run.create(config, options, run_dir, sweep=spec_sweep(spec))
            log(f"{head}: training {spec['n_seeds']} seed(s) x {n_batches * config.n_rollouts} episodes "
                f"in {run_dir}")
        run.train()


def spec_sweep(spec: dict) -> Sweep | None:
    """The sweep every entry of a comparison trains (``None``: none)."""
    return Sweep.from_dict(spec["sweep"]) if spec.get("sweep") else None


def run_curve_labels(run_dir, label: str):
    """``row -> curve label`` of a run's ``metrics.csv``: ``label``, or for a sweep's run
    ``label[setting]`` by the row's setting (one curve per setting)."""
    sweep = read_sweep(run_dir)
    if sweep is None:
        return lambda r: label
    names = [f"{label}[{sweep.label(i)}]" for i in range(sweep.n_settings)]
    return lambda r: names[int(r["setting"])]


def collect_curves(directory, labels=None):
    """The comparison's curves from its runs' ``metrics.csv`` (batches up to each run's length; a sweep's
    run: one curve per setting); ``labels`` limits them to those methods."""
    directory = Path(directory)
    spec = load_comparison(directory)
    rows = []
    for e in spec["entries"]:
        if labels is not None and e["label"] not in labels:
            continue
        path = directory / e["run"] / "metrics.csv"
        if not path.exists():
            raise ValueError(f"{e['label']} has no metrics yet ({path}); train it first")
        rows += run_curves(directory / e["run"], e["label"], entry_batches(spec, e))
    return Curves.from_rows(rows)


def run_curves(run_dir, label: str, n_batches: int | None = None) -> list[dict]:
    """The reward curve rows (``method, seed, episode, reward``) of one run folder's first ``n_batches``
    batches (all if ``None``), labelled by :func:`run_curve_labels`."""
    label_of = run_curve_labels(run_dir, label)
    with open(Path(run_dir) / "metrics.csv", newline="") as f:
        return [dict(method=label_of(r), seed=int(r["seed"]), episode=int(r["episodes"]),
                     reward=float(r["mean_episode_return"]))
                for r in csv.DictReader(f) if n_batches is None or int(r["batch"]) < n_batches]


def agent_teams(spec: dict) -> dict[str, list[int]]:
    """``{team: agent indices}`` of a JaxMARL task whose agents form several teams by name (tag:
    ``adversary_*`` and ``agent_*``); ``{}`` otherwise (one team, or the paper's tasks)."""
    if not envs_jax.is_jaxmarl(spec["env"]):
        return {}
    built = envs_jax.make(spec["env"], **spec["entries"][0]["config"]["env_kwargs"])
    groups: dict[str, list[int]] = {}
    for i, name in enumerate(built.agents):
        groups.setdefault(name.rsplit("_", 1)[0], []).append(i)
    return groups if len(groups) > 1 else {}


EXTRA = {  # name of an extra curve -> (y label, what it is)
    "win_rate": ("win rate", "win rate: the fraction of the episodes that ended in the batch that were won"),
    "team": ("mean episode return of team {team}",
             "episode return of team {team}: its agents' returns averaged over the batch's rollouts and the team"),
}


def extra_curves(directory, labels=None) -> dict[str, Curves]:
    """Curves besides the reward, from the runs' ``metrics.csv``: ``win_rate`` where the task reports wins
    (SMAX), ``team-<name>`` per team where its agents form teams (MPE tag)."""
    directory = Path(directory)
    spec = load_comparison(directory)
    teams = agent_teams(spec)
    rows: dict[str, list] = {}
    for e in spec["entries"]:
        if labels is not None and e["label"] not in labels:
            continue
        n_batches = entry_batches(spec, e)
        label_of = run_curve_labels(directory / e["run"], e["label"])
        with open(directory / e["run"] / "metrics.csv", newline="") as f:
            for r in csv.DictReader(f):
                if int(r["batch"]) >= n_batches:
                    continue
                base = dict(method=label_of(r), seed=int(r["seed"]), episode=int(r["episodes"]))
                if r.get("win_rate") not in (None, ""):
                    rows.setdefault("win_rate", []).append(dict(base, reward=float(r["win_rate"])))
                for team, idx in teams.items():
                    value = float(np.mean([float(r[f"return_agent{i}"]) for i in idx]))
                    rows.setdefault(f"team-{team}", []).append(dict(base, reward=value))
    return {name: Curves.from_rows(v) for name, v in rows.items()}


def _extra_words(name: str) -> tuple[str, str]:
    if name.startswith("team-"):
        ylabel, what = EXTRA["team"]
        return ylabel.format(team=name[5:]), what.format(team=name[5:])
    return EXTRA[name]


def write_outputs(directory, window: int | None = None, log=print, final_episodes: int | None = None) -> dict:
    """Writes ``curves.csv`` (and ``curves-<extra>.csv``, :func:`extra_curves`) from the runs, then the
    figures and tables (:func:`plot_outputs`)."""
    directory = Path(directory)
    path = collect_curves(directory).write(directory / "curves.csv")
    log(f"curves: {path}")
    for name, curves in extra_curves(directory).items():
        log(f"curves: {curves.write(directory / f'curves-{name}.csv')}")
    return plot_outputs(directory, window, log, final_episodes)


def check_final_episodes(final_episodes: int | None, runs) -> None:
    """``ValueError`` (before anything is written or trained) if ``--final-episodes`` cannot be tabulated
    for every method; ``runs``: ``(label, episodes per batch, episodes)`` of each."""
    if final_episodes is None:
        return
    for label, per_batch, total in runs:
        if not whole_batches(final_episodes, per_batch, total):
            raise ValueError(f"--final-episodes {final_episodes} must be a multiple of {label}'s {per_batch} "
                             f"episodes per batch between {per_batch} and its {total} episodes")


def plot_run(run_dir, window: int | None = None, log=print, final_episodes: int | None = None) -> dict:
    """The comparison outputs of one run folder (``curves.csv``, ``curves.png``, ``final.md``/``.csv``
    written into it, from its ``metrics.csv`` as it is now): a sweep's run has one curve per setting."""
    run_dir = Path(run_dir)
    config, _ = read_run_config(run_dir)
    if not (run_dir / "metrics.csv").exists():
        raise ValueError(f"{run_dir} has no metrics yet")
    curves = Curves.from_rows(run_curves(run_dir, config.method.name))
    curves.write(run_dir / "curves.csv")
    sweep = read_sweep(run_dir)
    sizes = ", ".join(f"{k}={v}" for k, v in sorted(dict(config.env_kwargs).items()))
    last = max(int(curves.matrix(lb)[0][-1]) for lb in curves.labels)
    title = (f"{config.method.name} on {config.env}{f' ({sizes})' if sizes else ''}: "
             f"{f'{sweep.n_settings} settings x ' if sweep else ''}{len(curves.matrix(curves.labels[0])[1])} "
             f"seed(s), {last} episodes")
    return plot_outputs(run_dir, window, log, final_episodes, title=title)


def write_partial_outputs(directory, window: int | None = None, log=print, final_episodes: int | None = None) -> dict:
    """For a comparison still training: the outputs of its finished methods in ``DIR/partial/``
    (``comparison.json`` copied there so the figure has its title); the others are named."""
    directory = Path(directory)
    spec = load_comparison(directory)
    status = {e["label"]: entry_status(directory / e["run"], entry_batches(spec, e)) for e in spec["entries"]}
    done = [label for label, st in status.items() if st == "done"]
    if not done:
        states = ", ".join(f"{k} {v}" for k, v in status.items())
        raise ValueError(f"{directory}: no method has finished yet ({states})")
    out = directory / "partial"
    out.mkdir(exist_ok=True)
    (out / "comparison.json").write_text(json.dumps(dict(spec, entries=[e for e in spec["entries"]
                                                                        if e["label"] in done]), indent=2))
    collect_curves(directory, done).write(out / "curves.csv")
    for name, curves in extra_curves(directory, done).items():
        curves.write(out / f"curves-{name}.csv")
    log(f"partial outputs of {len(done)} finished method(s) in {out}; not finished: "
        + (", ".join(f"{k} ({v})" for k, v in status.items() if v != "done") or "none"))
    return plot_outputs(out, window, log, final_episodes)


def _title(spec: dict | None, n_episodes: int | None) -> str:
    if not spec:
        return "method comparison"
    sizes = ", ".join(f"{k}={v}" for k, v in sorted(spec["entries"][0]["config"]["env_kwargs"].items()))
    return f"{spec['env']}{f' ({sizes})' if sizes else ''}: {spec['n_seeds']} seed(s), {n_episodes} episodes"


def plot_outputs(directory, window: int | None = None, log=print, final_episodes: int | None = None,
                 title: str | None = None) -> dict:
    """``curves.png``, ``final.md`` and ``final.csv`` from ``directory/curves.csv``; returns the final stats.

    With ``final_episodes`` the tables of the last that many episodes are written as well, to
    ``final-last<N>.md`` / ``.csv`` (the last-10 % tables stay as they are).
    """
    directory = Path(directory)
    if not (directory / "curves.csv").exists():
        raise ValueError(f"{directory} is not a comparison folder (no curves.csv)")
    curves = Curves.read(directory / "curves.csv")
    window_stats = None if final_episodes is None else final_stats(curves, last_episodes=final_episodes)
    spec = None
    if (directory / "comparison.json").exists():
        spec = load_comparison(directory)
    rollouts = spec["entries"][0]["config"]["n_rollouts"] if spec else None
    last = max(int(curves.matrix(lb)[0][-1]) for lb in curves.labels)
    heading = title or _title(spec, last)
    fig = plot_curves(curves, directory / "curves.png", heading, window, rollouts)
    import matplotlib.pyplot as plt

    plt.close(fig)
    n_batches = max(len(curves.matrix(lb)[0]) for lb in curves.labels)
    what = f"the last 10 % of its episodes ({tail_length(n_batches)} of {n_batches} episode batches)"
    stats = _write_final(directory, "final", final_stats(curves), heading, what)
    log(f"figure: {directory / 'curves.png'}\ntable: {directory / 'final.md'}")
    if window_stats is not None:
        name = f"final-last{final_episodes}"
        _write_final(directory, name, window_stats, heading, f"its last {final_episodes} episodes")
        log(f"table: {directory / (name + '.md')}")
    for path in sorted(directory.glob("curves-*.csv")):  # win rates, teams' returns
        name = path.stem[len("curves-"):]
        ylabel, metric = _extra_words(name)
        extra = Curves.read(path)
        fig = plot_curves(extra, directory / f"curves-{name}.png", f"{heading}: {ylabel}", window,
                          rollouts, ylabel=ylabel, metric=metric)
        plt.close(fig)
        _write_final(directory, f"final-{name}", final_stats(extra), heading, what, quantity=metric)
        log(f"figure: {directory / f'curves-{name}.png'}\ntable: {directory / f'final-{name}.md'}")
    return stats


def _write_final(directory: Path, name: str, stats: dict, title: str, what: str, quantity: str | None = None) -> dict:
    if quantity is None:
        caption = (f"Final reward of {title}: per method the mean ± standard error over seeds of each seed's "
                   f"mean reward over {what}; reward: per agent the episode return averaged over the "
                   f"batch's rollouts, averaged over agents.")
    else:
        caption = (f"Final value of {title}: per method the mean ± standard error over seeds of each seed's "
                   f"mean over {what}; {quantity}.")
    (directory / f"{name}.md").write_text(final_table_md(stats, caption, "final reward" if quantity is None
                                                         else "final value"))
    with open(directory / f"{name}.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["method", "mean", "se", "n_seeds", "first_episode", "last_episode"])
        for label, s in stats.items():
            w.writerow([label, repr(s["mean"]), repr(s["se"]), s["n_seeds"], s["first_episode"], s["last_episode"]])
    return stats


# -- command line ------------------------------------------------------------------------------------
def env_options_of(env: str):
    """The env-size flags of ``python -m experiments.<env>`` (of ``experiments.jaxmarl`` for ``jaxmarl:NAME``)."""
    if envs_jax.is_jaxmarl(env):
        return importlib.import_module("experiments.jaxmarl")._env_options
    return importlib.import_module(f"experiments.{env}")._env_options


def add_host_arguments(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--seeds", type=int, default=6, help="seeds per method, trained together in one vmapped program")
    p.add_argument("--out", default="runs", help=f"output folder ({what})")
    p.add_argument("--resume", metavar="DIR", help="continue the interrupted experiment in DIR")
    p.add_argument("--plot-only", metavar="DIR", help="only redraw the figures and tables from DIR's CSVs")
    p.add_argument("--smooth", type=int, default=None, metavar="BATCHES",
                   help="moving-average window of the curves in episode batches (default: 1/50 of the run)")
    add_checkpoint_arguments(p)
    p.add_argument("--no-progress", action="store_true", help="no progress line")
    add_tensorboard_flag(p)


def check_resume_args(args, argv_fields: dict) -> None:
    """With ``--resume`` no config option may be given (``--n-episodes`` may: a host option)."""
    fixed = sorted(argv_fields)
    if fixed:
        raise ValueError("the configuration of a resumed experiment is fixed (only --n-episodes may change); "
                         f"remove {', '.join('--' + k.replace('_', '-') for k in fixed)}")
    for name in ("methods", "variant", "sweep", "sweep_zip", "preset"):
        if getattr(args, name, None):
            raise ValueError(f"--{name.replace('_', '-')} cannot change on --resume (the folder lists its methods "
                             "and sweep)")


def print_plan(directory, log=print) -> float:
    """Prints where the comparison writes and the estimated time of what is left; returns the seconds."""
    plan = estimate_comparison(directory)
    log(f"comparison folder: {directory}")
    for label, status, seconds in plan:
        log(f"  {label:<24} {status:<8} estimated {format_duration(seconds)}")
    total = sum(s for _, _, s in plan)
    log(f"estimated run time: {format_duration(total)} (a constant measured on the project's 2-core CPU box "
        f"for MAAC on Rover-Tower, {REFERENCE_SECONDS_PER_BATCH} s per 12-episode batch per seed, scaled by "
        f"each method's update work; the progress line shows the measured rate)")
    return total
