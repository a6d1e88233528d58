"""Method comparison: ``python -m experiments.compare --env rover_tower --methods all --seeds 6``.

Trains each method (one after another, its seeds vmapped in one program) in
its own run folder, then writes into the comparison folder

- ``curves.csv``: ``method, seed, episode, reward`` for every 12-episode
  batch (reward: the paper's metric, per agent the episode return averaged
  over the batch's rollouts, averaged over agents; ``episode``: episodes
  completed at the end of the batch);
- ``curves.png``: per method the mean over seeds with a 95 % Student-t
  confidence band (``t_{0.975,S-1} sd / sqrt(S)``) of the curves smoothed by
  a trailing moving average (``--smooth`` batches; metric and smoothing are
  printed in the figure);
- ``final.md`` / ``final.csv``: per method the mean +- standard error over
  seeds of each seed's mean reward over the last 10 % of its episodes (the
  form of the paper's Cooperative Navigation table).

Folder layout: ``OUT/compare/<env>/<time>/`` holding ``comparison.json`` (the
methods, their full configurations, seeds and host options: the source of
truth of a resume) and ``runs/<label>/``, one ordinary run folder per method
(``config.json``, ``metrics.csv``, checkpoints; ``python -m
experiments.evaluate`` works on it).

Resuming: a comparison is never detected implicitly (every invocation without
``--resume`` makes a new folder).  ``--resume DIR`` continues the comparison
in ``DIR``: a finished method (its last checkpoint at the full length and
its ``summary.json`` written) is skipped, an interrupted one continues from
its latest checkpoint (bit-identical to an uninterrupted run), one not
started yet starts.  With ``--resume`` only ``--n-episodes`` (to extend every
method) and host options may be given.  Ctrl-C or SIGTERM checkpoints the
running method before exiting.

Methods: ``--methods all`` is every registered method; ``--variant
METHOD:FIELD=VALUE[,FIELD=VALUE...]`` adds a method with changed settings,
labelled ``METHOD(FIELD=VALUE,...)``, e.g. ``--variant maac:tau=0.005`` beside
the default ``maac``.  Config options given on the command line (``--tau``,
``--batch-size``, ...) apply to every method that uses them; a method that
does not use one keeps its default (a line says so), and an option no
selected method uses is an error.

``--final-episodes N`` adds ``final-last<N>.md``/``.csv``: the same table over
each method's last N episodes (a window of the user's choice, e.g. one that
matches a reference run's).  ``--plot-only DIR`` redraws ``curves.png`` and
``final.md`` from ``DIR/curves.csv``; on a comparison still training (no ``curves.csv`` yet) it
writes the same outputs for the methods that have finished into
``DIR/partial/`` and names the others.  The run-time estimate printed before training is a
stated constant (:data:`REFERENCE_SECONDS_PER_BATCH`) scaled by each
method's update work; the progress line then shows the measured rate.
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import re
import sys
import time
import typing
from pathlib import Path
from typing import Any

from maac_jax.config import COMMON_FIELDS, ENVS, MAACConfig, add_arguments, default_config, explicit_fields
from maac_jax.methods import METHODS, get_method
from maac_jax.runner import Run, RunOptions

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
    hints = typing.get_type_hints(MAACConfig)
    pairs = []
    for item in rest.split(","):
        name, eq, value = item.partition("=")
        name = name.strip().replace("-", "_")
        if not eq or not name:
            raise ValueError(f"bad variant spec {spec!r}: {item!r} is not FIELD=VALUE")
        if name not in hints or name in ("env", "env_kwargs", "method"):
            raise ValueError(f"bad variant spec {spec!r}: unknown config field {name!r}")
        if name not in m.uses and name not in COMMON_FIELDS:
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
                  log=lambda s: None) -> list[MAACConfig]:
    """Each entry's config: its method's defaults, the explicit options it uses, then its overrides.

    An explicit option that no entry uses is an error; one that only some use is reported by ``log``.
    """
    configs, unused_by = [], {}
    for e in entries:
        spec = get_method(e.method)
        used = {k: v for k, v in explicit.items() if k in spec.uses or k in COMMON_FIELDS}
        for k in explicit.keys() - used.keys():
            unused_by.setdefault(k, []).append(e.label)
        configs.append(default_config(env, method=e.method, **{**used, **dict(e.overrides)},
                                      env_kwargs=env_kwargs))
    nobody = [k for k, labels in unused_by.items() if len(labels) == len(entries)]
    if nobody:
        raise ValueError(f"no compared method uses {', '.join('--' + k.replace('_', '-') for k in sorted(nobody))}")
    for k, labels in sorted(unused_by.items()):
        log(f"note: --{k.replace('_', '-')} does not apply to {', '.join(labels)} (kept at their defaults)")
    return configs


# -- run-time estimate --------------------------------------------------------------------------------
@functools.lru_cache(maxsize=64)
def _work(config: MAACConfig) -> tuple[float, int]:
    """``(update work per episode batch, sequential steps per batch)`` of ``config``."""
    from maac_jax.methods.base import learner_param_counts
    from maac_jax.methods.sizing import resolve_sizes
    from maac_jax.train import make_env

    env = make_env(config)
    learner = get_method(config.method).build(resolve_sizes(config, env), env)
    policy, critic = learner_param_counts(learner)
    steps = config.n_rollouts * config.episode_length
    if learner.on_policy:
        iters, samples = config.num_updates, steps
    else:
        iters, samples = max(1, steps // config.steps_per_update) * config.num_updates, config.batch_size
    return float(iters * samples * (policy + critic)), config.episode_length


def estimate_seconds(config: MAACConfig, n_seeds: int, batches: int | None = None) -> float:
    """Estimated training time on the project's 2-core CPU box (see :data:`REFERENCE_SECONDS_PER_BATCH`)."""
    ref_work, ref_steps = _work(default_config("rover_tower"))
    ref_update = REFERENCE_SECONDS_PER_BATCH - STEP_SECONDS * ref_steps
    work, steps = _work(config.replace(n_episodes=config.n_rollouts))
    per_batch = ref_update * work / ref_work + STEP_SECONDS * steps
    return n_seeds * (config.n_batches if batches is None else batches) * per_batch


def format_duration(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


# -- the comparison folder --------------------------------------------------------------------------------
def new_comparison_dir(out: str, kind: str, env: str) -> Path:
    base = Path(out) / kind / env
    stamp = time.strftime("%Y%m%d-%H%M%S")
    path, i = base / stamp, 1
    while path.exists():
        path, i = base / f"{stamp}-{i}", i + 1
    path.mkdir(parents=True)
    return path


def create_comparison(directory, env: str, entries: list[Entry], configs: list[MAACConfig],
                      options: RunOptions) -> Path:
    """Writes ``comparison.json`` into a new or empty ``directory``."""
    directory = Path(directory)
    if directory.exists() and any(directory.iterdir()):
        raise ValueError(f"{directory} is not empty (use --resume to continue a comparison)")
    directory.mkdir(parents=True, exist_ok=True)
    spec = dict(kind=KIND, env=env, n_seeds=options.n_seeds,
                options=dict(chunk_batches=options.chunk_batches, checkpoint_every=options.checkpoint_every,
                             save_buffer=options.save_buffer, keep_checkpoints=options.keep_checkpoints,
                             tensorboard=options.tensorboard),
                entries=[dict(label=e.label, method=e.method, overrides=dict(e.overrides), run=f"runs/{e.slug}",
                              config=c.to_dict()) for e, c in zip(entries, configs)])
    (directory / "comparison.json").write_text(json.dumps(spec, indent=2))
    return directory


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


def set_n_episodes(directory, n_episodes: int) -> None:
    """Changes every method's length (extending a comparison on ``--resume``)."""
    spec = load_comparison(directory)
    for e in spec["entries"]:
        MAACConfig.from_dict({**e["config"], "n_episodes": n_episodes})  # validates
        e["config"]["n_episodes"] = n_episodes
    path = Path(directory) / "comparison.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(spec, indent=2))
    tmp.replace(path)


def entry_status(run_dir: Path, config: MAACConfig) -> str:
    """``done``, ``partial`` (a checkpoint to continue from) or ``new``."""
    from maac_jax.checkpoint import Checkpointer

    if not (run_dir / "config.json").exists():
        return "new"
    latest = Checkpointer(run_dir / "checkpoints").latest_step() if (run_dir / "checkpoints").exists() else None
    if latest is None:
        return "new"
    summary = run_dir / "summary.json"
    if latest >= config.n_batches and summary.exists() \
            and json.loads(summary.read_text()).get("batches") == config.n_batches:
        return "done"
    return "partial"


def estimate_comparison(directory) -> list[tuple[str, str, float]]:
    """``(label, status, seconds left)`` per method of the comparison in ``directory``."""
    directory = Path(directory)
    spec = load_comparison(directory)
    out = []
    for e in spec["entries"]:
        config = MAACConfig.from_dict(e["config"])
        run_dir = directory / e["run"]
        status = entry_status(run_dir, config)
        left = config.n_batches
        if status != "new":
            from maac_jax.checkpoint import Checkpointer

            left = 0 if status == "done" else config.n_batches - Checkpointer(run_dir / "checkpoints").latest_step()
        out.append((e["label"], status, estimate_seconds(config, spec["n_seeds"], max(0, left))))
    return out


def train_comparison(directory, progress: bool = True, tensorboard: bool | None = None, log=print) -> None:
    """Trains (or continues) every method of the comparison in ``directory``, in order."""
    directory = Path(directory)
    spec = load_comparison(directory)
    n = len(spec["entries"])
    for i, e in enumerate(spec["entries"]):
        config = MAACConfig.from_dict(e["config"])
        run_dir = directory / e["run"]
        status = entry_status(run_dir, config)
        head = f"[{i + 1}/{n}] {e['label']}"
        if status == "done":
            log(f"{head}: finished already, skipped ({run_dir})")
            continue
        if status == "partial":
            overrides = dict(n_episodes=config.n_episodes, progress=progress, plot=True)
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
            options = RunOptions(n_seeds=spec["n_seeds"], out_dir=str(directory), chunk_batches=o["chunk_batches"],
                                 checkpoint_every=o["checkpoint_every"], save_buffer=o["save_buffer"],
                                 keep_checkpoints=o["keep_checkpoints"], progress=progress, plot=True,
                                 tensorboard=bool(o["tensorboard"] or tensorboard))
            run = Run.create(config, options, run_dir)
            log(f"{head}: training {spec['n_seeds']} seed(s) x {config.n_batches * config.n_rollouts} episodes "
                f"in {run_dir}")
        run.train()


def collect_curves(directory, labels=None):
    """The comparison's curves from its runs' ``metrics.csv`` (batches up to each run's length);
    ``labels`` limits them to those methods."""
    import csv

    from experiments._analysis import Curves

    directory = Path(directory)
    spec = load_comparison(directory)
    rows = []
    for e in spec["entries"]:
        if labels is not None and e["label"] not in labels:
            continue
        config = MAACConfig.from_dict(e["config"])
        path = directory / e["run"] / "metrics.csv"
        if not path.exists():
            raise ValueError(f"{e['label']} has no metrics yet ({path}); train it first")
        with open(path, newline="") as f:
            for r in csv.DictReader(f):
                if int(r["batch"]) < config.n_batches:
                    rows.append(dict(method=e["label"], seed=int(r["seed"]), episode=int(r["episodes"]),
                                     reward=float(r["mean_episode_return"])))
    return Curves.from_rows(rows)


def write_outputs(directory, window: int | None = None, log=print, final_episodes: int | None = None) -> dict:
    """Writes ``curves.csv`` from the runs, then the figure and tables (:func:`plot_outputs`)."""
    directory = Path(directory)
    path = collect_curves(directory).write(directory / "curves.csv")
    log(f"curves: {path}")
    return plot_outputs(directory, window, log, final_episodes)


def check_final_episodes(final_episodes: int | None, runs) -> None:
    """``ValueError`` (before anything is written or trained) if ``--final-episodes`` cannot be tabulated
    for every method; ``runs``: ``(label, episodes per batch, episodes)`` of each."""
    from experiments._analysis import whole_batches

    if final_episodes is None:
        return
    for label, per_batch, total in runs:
        if not whole_batches(final_episodes, per_batch, total):
            raise ValueError(f"--final-episodes {final_episodes} must be a multiple of {label}'s {per_batch} "
                             f"episodes per batch between {per_batch} and its {total} episodes")


def write_partial_outputs(directory, window: int | None = None, log=print, final_episodes: int | None = None) -> dict:
    """For a comparison still training: the outputs of its finished methods in ``DIR/partial/``
    (``comparison.json`` copied there so the figure has its title); the others are named."""
    directory = Path(directory)
    spec = load_comparison(directory)
    status = {e["label"]: entry_status(directory / e["run"], MAACConfig.from_dict(e["config"]))
              for e in spec["entries"]}
    done = [label for label, st in status.items() if st == "done"]
    if not done:
        states = ", ".join(f"{k} {v}" for k, v in status.items())
        raise ValueError(f"{directory}: no method has finished yet ({states})")
    out = directory / "partial"
    out.mkdir(exist_ok=True)
    (out / "comparison.json").write_text(json.dumps(dict(spec, entries=[e for e in spec["entries"]
                                                                        if e["label"] in done]), indent=2))
    collect_curves(directory, done).write(out / "curves.csv")
    log(f"partial outputs of {len(done)} finished method(s) in {out}; not finished: "
        + (", ".join(f"{k} ({v})" for k, v in status.items() if v != "done") or "none"))
    return plot_outputs(out, window, log, final_episodes)


def _title(spec: dict | None, n_episodes: int | None) -> str:
    if not spec:
        return "method comparison"
    sizes = ", ".join(f"{k}={v}" for k, v in sorted(spec["entries"][0]["config"]["env_kwargs"].items()))
    return f"{spec['env']}{f' ({sizes})' if sizes else ''}: {spec['n_seeds']} seed(s), {n_episodes} episodes"


def plot_outputs(directory, window: int | None = None, log=print, final_episodes: int | None = None) -> dict:
    """``curves.png``, ``final.md`` and ``final.csv`` from ``directory/curves.csv``; returns the final stats.

    With ``final_episodes`` the tables of the last that many episodes are written as well, to
    ``final-last<N>.md`` / ``.csv`` (the last-10 % tables stay as they are).
    """
    from experiments._analysis import Curves, final_stats, plot_curves, tail_length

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
    fig = plot_curves(curves, directory / "curves.png", _title(spec, last), window, rollouts)
    import matplotlib.pyplot as plt

    plt.close(fig)
    n_batches = max(len(curves.matrix(lb)[0]) for lb in curves.labels)
    what = f"the last 10 % of its episodes ({tail_length(n_batches)} of {n_batches} episode batches)"
    stats = _write_final(directory, "final", final_stats(curves), _title(spec, last), what)
    log(f"figure: {directory / 'curves.png'}\ntable: {directory / 'final.md'}")
    if window_stats is not None:
        name = f"final-last{final_episodes}"
        _write_final(directory, name, window_stats, _title(spec, last), f"its last {final_episodes} episodes")
        log(f"table: {directory / (name + '.md')}")
    return stats


def _write_final(directory: Path, name: str, stats: dict, title: str, what: str) -> dict:
    import csv

    from experiments._analysis import final_table_md

    caption = (f"Final reward of {title}: per method the mean ± standard error over seeds of each seed's "
               f"mean reward over {what}; reward: per agent the episode return averaged over the "
               f"batch's rollouts, averaged over agents.")
    (directory / f"{name}.md").write_text(final_table_md(stats, caption))
    with open(directory / f"{name}.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["method", "mean", "se", "n_seeds", "first_episode", "last_episode"])
        for label, s in stats.items():
            w.writerow([label, repr(s["mean"]), repr(s["se"]), s["n_seeds"], s["first_episode"], s["last_episode"]])
    return stats


# -- command line ------------------------------------------------------------------------------------
def env_options_of(env: str):
    """The env-size flags of ``python -m experiments.<env>``."""
    import importlib

    return importlib.import_module(f"experiments.{env}")._env_options


def add_host_arguments(p: argparse.ArgumentParser, what: str) -> None:
    from experiments.common import add_checkpoint_arguments, add_tensorboard_flag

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
    """With ``--resume`` only ``--n-episodes`` of the config options may be given."""
    fixed = sorted(k for k in argv_fields if k != "n_episodes")
    if fixed:
        raise ValueError("the configuration of a resumed experiment is fixed (only --n-episodes may change); "
                         f"remove {', '.join('--' + k.replace('_', '-') for k in fixed)}")
    for name in ("methods", "variant"):
        if getattr(args, name, None):
            raise ValueError(f"--{name} cannot change on --resume (the folder lists its methods)")


def _pre_env(argv) -> str | None:
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--env")
    known, _ = pre.parse_known_args(argv)
    return known.env


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    env = _pre_env(argv)
    p = argparse.ArgumentParser(prog="python -m experiments.compare", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", choices=ENVS, help="the task (required unless --resume or --plot-only)")
    p.add_argument("--methods", nargs="+", default=None, metavar="NAME",
                   help=f"methods to compare, or 'all' (default: all = {' '.join(METHODS)})")
    p.add_argument("--variant", action="append", default=[], metavar="METHOD:FIELD=VALUE[,...]",
                   help="an extra curve: METHOD with changed settings, e.g. maac:tau=0.005 (repeatable)")
    add_host_arguments(p, "the comparison goes to OUT/compare/<env>/<time>/")
    p.add_argument("--final-episodes", type=int, default=None, metavar="N",
                   help="also tabulate each method's mean reward over its last N episodes (final-last<N>.md/.csv "
                        "beside final.md's last 10 %%), e.g. 480 for episodes 2,401-2,880 of a 2,880-episode run; "
                        "a multiple of the episodes per batch")
    to_kwargs = env_options_of(env)(p) if env in ENVS else (lambda a: {})
    add_arguments(p, default_config(env if env in ENVS else "rover_tower"))
    args = p.parse_args(argv)
    from maac_jax.runner import stop_on_signals

    directory = None
    try:
        if args.plot_only:
            folder = Path(args.plot_only)
            if not (folder / "curves.csv").exists() and (folder / "comparison.json").exists():
                write_partial_outputs(folder, args.smooth, final_episodes=args.final_episodes)  # still training
            else:
                plot_outputs(folder, args.smooth, final_episodes=args.final_episodes)
            return 0
        explicit = explicit_fields(args)
        if args.resume:
            check_resume_args(args, explicit)
            directory = Path(args.resume)
            spec = load_comparison(directory)
            if args.env and args.env != spec["env"]:
                raise ValueError(f"{directory} compares on {spec['env']}, not {args.env}")
            check_final_episodes(args.final_episodes, [
                (e["label"], e["config"]["n_rollouts"], explicit.get("n_episodes", e["config"]["n_episodes"]))
                for e in spec["entries"]])
            if "n_episodes" in explicit:
                set_n_episodes(directory, explicit["n_episodes"])
        else:
            if not args.env:
                raise ValueError("--env is required (one of: " + ", ".join(ENVS) + ")")
            entries = entries_from(args.methods or ["all"], args.variant)
            configs = entry_configs(args.env, entries, explicit, to_kwargs(args), log=print)
            check_final_episodes(args.final_episodes, [(e.label, c.n_rollouts, c.n_episodes)
                                                       for e, c in zip(entries, configs)])
            options = RunOptions(n_seeds=args.seeds, chunk_batches=args.chunk, checkpoint_every=args.checkpoint_every,
                                 save_buffer=args.save_buffer, tensorboard=bool(args.tensorboard))
            directory = create_comparison(new_comparison_dir(args.out, "compare", args.env), args.env, entries,
                                          configs, options)
        print_plan(directory)
        with stop_on_signals():
            train_comparison(directory, progress=not args.no_progress, tensorboard=args.tensorboard)
        write_outputs(directory, args.smooth, final_episodes=args.final_episodes)
    except ValueError as e:
        p.exit(2, f"error: {e}\n")
    except KeyboardInterrupt:
        print(f"interrupted; continue with: python -m experiments.compare --resume {directory}", file=sys.stderr)
        return 130
    print(f"done: {directory}")
    return 0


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


if __name__ == "__main__":
    sys.exit(main())
