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

Sweeps: ``--sweep FIELD=V1,V2`` / ``--sweep-zip FIELD=V1,V2`` (as on the
training commands, :mod:`maac_jax.sweep`) make every method's run a sweep: its
settings x seeds in one program, one curve per setting labelled
``METHOD[FIELD=V,...]`` (each swept field must be a float field of every
method compared).  ``--plot-only RUN_DIR`` also takes one run folder (a
sweep's, from ``python -m experiments.<env> --sweep ...``): its curves and
tables, one curve per setting, are written into it.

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
import sys
from pathlib import Path

import envs_jax

from experiments.comparison import (add_host_arguments, check_final_episodes, check_resume_args, check_sweep,
                                    create_comparison,
                                    entries_from, entry_config, entry_configs, env_options_of, load_comparison,
                                    new_comparison_dir, plot_outputs, plot_run, print_plan, set_n_episodes,
                                    train_comparison,
                                    write_outputs, write_partial_outputs)
from experiments.common import add_sweep_arguments, sweep_of
from maac_jax.sweep import settings_of
from maac_jax.cli import add_arguments, explicit_fields
from maac_jax.config import ENVS
from maac_jax.methods import METHODS, default_config
from maac_jax.presets import PRESETS
from maac_jax.runner import RunOptions
from maac_jax.stopping import stop_on_signals


def _pre_env(argv) -> str | None:
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--env")
    known, _ = pre.parse_known_args(argv)
    return known.env


def _env_name(value: str) -> str:
    if value in ENVS or envs_jax.is_jaxmarl(value):
        return value
    raise argparse.ArgumentTypeError(f"unknown task {value!r}; one of {', '.join(ENVS)} or jaxmarl:NAME")


def _defaults_for_help(env: str, argv) -> "object":
    """The defaults the options show: the task's (a JaxMARL task's time limit needs its keywords)."""
    if env in ENVS:
        return default_config(env)
    from experiments.jaxmarl import env_flags, env_kwargs_of, with_defaults

    known = env_flags(argv)
    try:
        return default_config(env, env_kwargs=with_defaults(env, env_kwargs_of(known.env_kwargs_json, known.smax_map)))
    except ValueError:
        return default_config("rover_tower")  # the error is reported when the comparison's configs are made


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    env = _pre_env(argv)
    p = argparse.ArgumentParser(prog="python -m experiments.compare", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", metavar="ENV", type=_env_name,
                   help=f"the task: {', '.join(ENVS)} or jaxmarl:NAME (a JaxMARL environment, with --env-kwargs / "
                        "--smax-map); required unless --resume or --plot-only")
    p.add_argument("--methods", nargs="+", default=None, metavar="NAME",
                   help=f"methods to compare, or 'all' (default: all = {' '.join(METHODS)})")
    p.add_argument("--preset", choices=PRESETS, default=None,
                   help="every method's settings: paper (their own defaults) or tuned (measured per environment "
                        "family where measured, docs/presets.md); default: paper on the paper's tasks, tuned "
                        "elsewhere for the methods measured there")
    p.add_argument("--variant", action="append", default=[], metavar="METHOD:FIELD=VALUE[,...]",
                   help="an extra curve: METHOD with changed settings, e.g. maac:tau=0.005 (repeatable)")
    add_host_arguments(p, "the comparison goes to OUT/compare/<env>/<time>/")
    add_sweep_arguments(p)
    p.add_argument("--final-episodes", type=int, default=None, metavar="N",
                   help="also tabulate each method's mean reward over its last N episodes (final-last<N>.md/.csv "
                        "beside final.md's last 10 %%), e.g. 480 for episodes 2,401-2,880 of a 2,880-episode run; "
                        "a multiple of the episodes per batch")
    p.add_argument("--n-episodes", type=int, default=None,
                   help=f"episodes of every method (default: {RunOptions.n_episodes}; on --resume: extends them)")
    known_env = env in ENVS or envs_jax.is_jaxmarl(env or "")
    to_kwargs = env_options_of(env)(p) if known_env else (lambda a: {})
    add_arguments(p, _defaults_for_help(env, argv) if known_env else default_config("rover_tower"),
                  every_method=True)
    args = p.parse_args(argv)

    directory = None
    try:
        if args.plot_only:
            folder = Path(args.plot_only)
            if (folder / "config.json").exists() and not (folder / "comparison.json").exists():
                plot_run(folder, args.smooth, final_episodes=args.final_episodes)  # one run (a sweep's)
            elif not (folder / "curves.csv").exists() and (folder / "comparison.json").exists():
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
            n_episodes = spec.get("n_episodes") if args.n_episodes is None else args.n_episodes
            check_final_episodes(args.final_episodes, [(e["label"], entry_config(spec, e).n_rollouts, n_episodes)
                                                       for e in spec["entries"]])
            if args.n_episodes is not None:
                set_n_episodes(directory, args.n_episodes)
        else:
            if not args.env:
                raise ValueError("--env is required (one of: " + ", ".join(ENVS) + ")")
            entries = entries_from(args.methods or ["all"], args.variant)
            configs = entry_configs(args.env, entries, explicit, to_kwargs(args), log=print, preset=args.preset)
            n_episodes = RunOptions.n_episodes if args.n_episodes is None else args.n_episodes
            check_final_episodes(args.final_episodes, [(e.label, c.n_rollouts, n_episodes)
                                                       for e, c in zip(entries, configs)])
            options = RunOptions(n_episodes=n_episodes, n_seeds=args.seeds, chunk_batches=args.chunk, checkpoint_every=args.checkpoint_every,
                                 save_buffer=args.save_buffer, tensorboard=bool(args.tensorboard), donate=args.donate)
            sweep = sweep_of(args)
            options.n_devices(settings_of(sweep))  # the seeds (x settings) divide the devices
            check_sweep(entries, configs, sweep)
            both = sorted(set(sweep.fields) & set(explicit)) if sweep else []
            if both:
                raise ValueError(f"{', '.join(both)} given both as an option and in the sweep")
            directory = create_comparison(new_comparison_dir(args.out, "compare", args.env), args.env, entries,
                                          configs, options, sweep)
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


if __name__ == "__main__":
    sys.exit(main())
