"""Shared command line of the training experiments.

Every field of the shared config and of the chosen method's config is an
option (``--tau``, ``--batch-size``, ...; :mod:`maac_jax.cli`) defaulting to
the paper's setup for the environment and method; host options choose the
run length, seeds, output folder, chunking and checkpoints, and
``--resume RUN_DIR`` continues an interrupted run (only the length, chunk,
checkpoint, buffer-saving, progress and plot options may change then).
``--sweep FIELD=V1,V2`` / ``--sweep-zip FIELD=V1,V2`` train a grid (or paired
lists) of a method's float settings times ``--seeds`` in one program
(:mod:`maac_jax.sweep`).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import envs_jax
from maac_jax import distributed, presets
from maac_jax.checkpoint import CheckpointError
from maac_jax.cli import add_arguments, explicit_fields, flat_fields, from_args
from experiments import _early_signals
from maac_jax.methods import METHODS, default_config, get_method
from maac_jax.plotting import plot_learning_curve
from maac_jax.runner import Run, RunOptions, new_run_dir, read_run_config, read_sweep
from maac_jax.sweep import GRID_FLAG, ZIP_FLAG, Sweep, from_axes, parse_axis
from maac_jax.stopping import RunInterrupted, request_stop, stop_on_signals


def build_parser(env: str, description: str, preset_line: str = "") -> argparse.ArgumentParser:
    """The training command's parser; ``preset_line`` says which preset applies (shown by ``--preset``'s help)."""
    p = argparse.ArgumentParser(prog=command_of(env), description=description,
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--method", default="maac", metavar="NAME",
                   help=f"training method, one of: {', '.join(METHODS)} (the options below show its defaults; "
                        "--method NAME --help lists NAME's)")
    add_preset_argument(p, preset_line)
    p.add_argument("--n-episodes", type=int, default=RunOptions.n_episodes,
                   help="total episodes over all rollouts (rounded down to a multiple of --n-rollouts)")
    p.add_argument("--seeds", type=int, default=1, help="seeds trained together in one vmapped program")
    p.add_argument("--devices", type=int, default=0,
                   help="local devices (GPUs, or CPU devices with XLA_FLAGS=--xla_force_host_platform_device_count=N) "
                        "the seeds are sharded over; 0: all. The seed count must be a multiple of it")
    p.add_argument("--out", default="runs", help="output folder (the run goes to OUT/<env>/<time>/)")
    add_checkpoint_arguments(p)
    p.add_argument("--resume", metavar="RUN_DIR", help="continue the run in RUN_DIR from its latest checkpoint")
    p.add_argument("--no-progress", action="store_true", help="no progress line")
    p.add_argument("--no-plot", action="store_true", help="no learning-curve PNG at the end")
    add_tensorboard_flag(p)
    add_sweep_arguments(p)
    add_process_arguments(p)
    return p


def add_preset_argument(p: argparse.ArgumentParser, preset_line: str = "") -> None:
    """``--preset paper|tuned`` (:mod:`maac_jax.presets`)."""
    p.add_argument("--preset", choices=presets.PRESETS, default=None,
                   help="the settings the options below start from: paper (each method's own defaults, the "
                        "paper's and its authors' codes') or tuned (measured per environment family, "
                        "docs/presets.md); default: paper on the paper's tasks, tuned elsewhere where measured"
                        + (f". Here: {preset_line}" if preset_line else ""))


def add_sweep_arguments(p: argparse.ArgumentParser) -> None:
    """``--sweep FIELD=V1,V2`` (a grid axis) and ``--sweep-zip FIELD=V1,V2`` (paired lists), repeatable."""
    g = p.add_argument_group("hyper-parameter sweeps (maac_jax.sweep: every setting x --seeds in one vmapped "
                             "program, one run folder)")
    g.add_argument("--sweep", action="append", default=[], metavar="FIELD=V1,V2,...",
                   help="a float field of the method and its values: one axis of a grid (repeatable: every "
                        "combination), e.g. --sweep tau=0.001,0.005 --sweep q_lr=1e-3,1e-2")
    g.add_argument("--sweep-zip", action="append", default=[], metavar="FIELD=V1,V2,...",
                   help="fields whose lists are paired by position (equal lengths; repeatable), e.g. "
                        "--sweep-zip pi_lr=1e-3,1e-2 --sweep-zip q_lr=1e-3,1e-2: two settings; with --sweep, "
                        "one more axis of the grid")


def sweep_of(args) -> Sweep | None:
    """The sweep of ``--sweep`` / ``--sweep-zip`` (``None`` if neither was given); ``ValueError`` if malformed."""
    if not args.sweep and not args.sweep_zip:
        return None
    return from_axes([parse_axis(a, GRID_FLAG) for a in args.sweep],
                     [parse_axis(a, ZIP_FLAG) for a in args.sweep_zip])


def add_continuous_option(p: argparse.ArgumentParser):
    """``--continuous``: the fork's continuous mode (``discrete_action=False``); returns ``args -> env_kwargs``
    (empty without it, so a discrete run's saved config is what it always was)."""
    p.add_argument("--continuous", action="store_true",
                   help="continuous actions, the particle-env fork's discrete_action=False mode: a 2-d force "
                        "per mover (and a 5-d message per Rover-Tower tower); COMA and COMA+SAC refuse it")
    return lambda args: {"continuous": True} if args.continuous else {}


def add_process_arguments(p: argparse.ArgumentParser) -> None:
    """``--coordinator``, ``--num-processes``, ``--process-id``: a run split over processes (hosts)."""
    g = p.add_argument_group("several processes / hosts (maac_jax.distributed; each trains its slice of the seeds)")
    g.add_argument("--coordinator", metavar="HOST:PORT", default=None,
                   help="address of process 0's coordination service (default: $JAX_COORDINATOR_ADDRESS)")
    g.add_argument("--num-processes", type=int, default=None, metavar="P",
                   help="processes in the run; --seeds must be a multiple of it (default: $JAX_NUM_PROCESSES or 1)")
    g.add_argument("--process-id", type=int, default=None, metavar="I",
                   help="this process, 0..P-1 (default: $JAX_PROCESS_ID or 0)")


def add_checkpoint_arguments(p: argparse.ArgumentParser) -> None:
    """``--chunk``, ``--checkpoint-every`` and ``--[no-]save-buffer`` (training and experiment commands)."""
    p.add_argument("--chunk", type=int, default=10, help="episode batches per compiled call (progress granularity)")
    p.add_argument("--checkpoint-every", type=int, default=100,
                   help="checkpoint every N episode batches (0: only at the end)")
    p.add_argument("--save-buffer", default=True, action=argparse.BooleanOptionalAction,
                   help="include the replay buffer in checkpoints (needed for bit-identical resumes)")
    p.add_argument("--donate", default=True, action=argparse.BooleanOptionalAction,
                   help="each chunk takes the replay buffer's memory for its output (one buffer per seed in memory, "
                        "not two); a chunk that fails then leaves no emergency checkpoint: the run resumes from the "
                        "last periodic one")


def add_tensorboard_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--tensorboard", action="store_true", default=None,
                   help="also write the per-batch metrics to TensorBoard event files in RUN_DIR/tensorboard "
                        "(needs the tensorboard extra: pip install 'maac-jax[tensorboard]'); on --resume, "
                        "turns it on for the rest of the run")


def main(env: str, description: str, argv=None, env_options=None, on_event=None, env_kwargs=None) -> int:
    """Parses ``argv`` and trains; ``env_options(parser)`` may add env-size flags
    and returns a function mapping parsed args to ``env_kwargs``; ``on_event``
    is handed to :meth:`maac_jax.runner.Run.train`; ``env_kwargs`` are the
    environment's keywords where its defaults depend on them (a JaxMARL
    environment's time limit).

    Exit codes: 0 done, 2 bad options or an unusable run folder (one line,
    no traceback), 3 done but some seed diverged (stopped at its last finite
    state; see summary.json), 130 stopped by Ctrl-C / SIGTERM after
    checkpointing.
    Errors during training show their traceback (after the runner's
    emergency checkpoint).
    """
    started = []
    try:
        with stop_on_signals():  # on exit, raises RunInterrupted if a stop came after the last check
            if _early_signals.pending:  # received while the script was importing
                request_stop(_early_signals.pending[0])
                raise RunInterrupted("stopped before the run started")
            method, preset = _method_from(argv, env, description)
            defaults, preset_line = _preset_defaults(env, method, preset, env_kwargs, build_parser(env, description))
            parser = build_parser(env, description, preset_line)
            to_kwargs = env_options(parser) if env_options else (lambda a: {})
            add_arguments(parser, defaults)
            args = parser.parse_args(argv)
            if not args.resume and to_kwargs(args) != (env_kwargs or {}):  # the family can depend on --continuous
                defaults, preset_line = _preset_defaults(env, method, preset, to_kwargs(args), parser)
            processes = _processes(args, parser)
            started.append(_prepare(env, args, argv, defaults, to_kwargs, parser, processes))
            if not args.resume:
                print(f"settings: {preset_line}", file=sys.stderr)
            run_dir = started[0].train(on_event)
    except KeyboardInterrupt:
        print(f"interrupted; {_interrupted_where(started[0] if started else None)}", file=sys.stderr)
        return 130
    if processes.multi:
        run_dir = _gather(run_dir, processes, started[0].options.plot)
    diverged = started[0].diverged_report()
    if diverged:
        for d in diverged:
            print(f"error: seed {d['seed']} diverged in episode batch {d['batch']} (episode {d['episode']}); "
                  f"its last finite state (after {d['last_finite_batches']} batches) is in {d['checkpoint']}",
                  file=sys.stderr)
        print(f"done with diverged seeds: {run_dir} (see summary.json)")
        return DIVERGED_EXIT
    print(f"done: {run_dir}")
    return 0


DIVERGED_EXIT = 3  # the exit code of a run in which some seed stopped being finite


def command_of(env: str) -> str:
    """The command that trains on ``env``."""
    if envs_jax.is_jaxmarl(env):
        return f"python -m experiments.jaxmarl {env[len(envs_jax.JAXMARL_PREFIX):]}"
    return f"python -m experiments.{env}"


def _method_from(argv, env, description) -> tuple[str, str | None]:
    """The ``--method`` and ``--preset`` given (the other options' defaults depend on them); an unknown
    method: exit 2 (an unknown preset: :func:`_preset_defaults`)."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--method", default="maac")
    pre.add_argument("--preset", default=None)
    known, _ = pre.parse_known_args(argv)
    try:
        get_method(known.method)
    except ValueError as e:
        build_parser(env, description).exit(2, f"error: {e}\n")
    return known.method, known.preset


def _preset_defaults(env, method, preset, env_kwargs, parser):
    """``(defaults, the line saying which preset applies)`` of ``method`` on ``env``; a preset that cannot
    apply (unknown, or ``tuned`` where nothing was measured): exit 2 with its one line."""
    try:
        defaults = default_config(env, method=method, preset=preset, **({"env_kwargs": env_kwargs} if env_kwargs else {}))
    except ValueError as e:
        parser.exit(2, f"error: {e}\n")
    return defaults, presets.describe(preset, method, env, env_kwargs or ())


def _interrupted_where(run) -> str:
    if run is None:
        return "no run was started"
    step = run.checkpointer.latest_step()
    run.checkpointer.close()  # reading the steps opened orbax's manager again
    if step is None:
        return f"no checkpoint was written in {run.run_dir}"
    return (f"the last checkpoint (batch {step}, episode {step * run.config.n_rollouts}) is in "
            f"{run.checkpointer.directory}; continue with --resume {run.run_dir}")


def _processes(args, parser) -> distributed.Processes:
    """This process's place in the run (flags, else the JAX_* variables); starts JAX's runtime if several."""
    try:
        processes = distributed.Processes.from_flags(args.coordinator, args.num_processes, args.process_id)
        if processes.multi and not args.resume:
            processes.seed_slice(args.seeds)  # refused here, before any process waits for another
    except ValueError as e:
        parser.exit(2, f"error: {e}\n")
    distributed.initialize(processes)
    return processes


def _prepare(env, args, argv, defaults, to_kwargs, parser, processes=distributed.Processes()) -> Run:
    """The run to train: validated config and options, or the resumed run.

    Configuration and run-folder problems exit with one line (code 2) here,
    before training starts; nothing below this catches errors.  In a run of
    several processes each one trains its slice of the seeds in
    ``RUN/process-<i>/`` (:mod:`maac_jax.distributed`).
    """
    try:
        if args.resume:
            folder = Path(args.resume)
            if processes.multi:
                folder = distributed.check_layout(args.resume, processes)
                given = sorted(explicit_options(parser, argv) - {"process_id", "coordinator"})
                distributed.agree(processes, {d: str(getattr(args, d)) for d in given})
                distributed.release()
            elif distributed.is_process_folder(folder / "process-0"):
                n = distributed.read_layout(folder / "process-0")["num_processes"]
                raise ValueError(f"{folder} is a run of {n} processes; resume it with --num-processes {n} "
                                 "(one command per process)")
            overrides = resume_overrides(parser, argv, args, env, folder, processes.num_processes)
            run = Run.resume(folder, overrides)
            print(f"resuming {run.run_dir} at episode {run.batches_done * run.config.n_rollouts}", file=sys.stderr)
        else:
            config = from_args(args, defaults, env=env, env_kwargs=to_kwargs(args))
            sweep = sweep_of(args)
            if sweep is not None:
                sweep.check(config)
                both = [f for f in sweep.fields if f in explicit_fields(args)]
                if both:
                    raise ValueError(f"{', '.join(both)} given both as an option and in the sweep")
                if processes.multi:
                    raise ValueError("a sweep runs in one process (its settings x seeds sharded over --devices); "
                                     "--num-processes > 1 splits seeds only")
            offset, count = processes.seed_slice(args.seeds)
            if processes.multi:  # agree on the command and the folder before any device exists (see release)
                distributed.agree(processes, dict(config=config.to_dict(), seeds=args.seeds, out=args.out,
                                                  devices=args.devices, n_episodes=args.n_episodes))
                top = distributed.share(
                    "run_dir", str(new_run_dir(args.out, env, config.method.name)) if processes.process_id == 0 else None,
                    processes)
                distributed.release()
            options = RunOptions(n_episodes=args.n_episodes, n_seeds=count, out_dir=args.out, chunk_batches=args.chunk,
                                 checkpoint_every=args.checkpoint_every, save_buffer=args.save_buffer,
                                 progress=not args.no_progress, plot=not args.no_plot,
                                 tensorboard=bool(args.tensorboard), devices=args.devices, donate=args.donate)
            if not processes.multi:
                run = Run.create(config, options, sweep=sweep)
                print(f"run folder: {run.run_dir}", file=sys.stderr)
                return run
            folder = distributed.process_dir(top, processes.process_id)
            run = Run.create(config.replace(seed=config.seed + offset), options, folder)
            distributed.write_layout(folder, processes, args.seeds, config.seed)
            print(f"run folder: {top} (process {processes.process_id} of {processes.num_processes}: seeds "
                  f"{run.seeds[0]}..{run.seeds[-1]} in {folder})", file=sys.stderr)
    except (ValueError, CheckpointError) as e:
        parser.exit(2, f"error: {e}\n")
    return run


def _gather(folder: Path, processes: distributed.Processes, plot: bool) -> Path:
    """The last process to finish merges the process folders into the run folder (when it sees them all)."""
    top = Path(folder).parent
    if distributed.merge(top, processes.num_processes):
        print(f"note: process {processes.process_id} finished; the run's metrics are merged into {top} when the "
              f"last process finishes (or run python -m maac_jax.distributed merge {top} once every "
              "process folder is there)", file=sys.stderr)
        return folder
    if plot:
        config, _ = read_run_config(folder)
        plot_learning_curve(top / "metrics.csv", top / "learning_curve.png",
                            title=f"{config.method.name} on {config.env} ({processes.num_processes} processes)")
    return top


# -- options on --resume --------------------------------------------------------------------
# Command-line dest -> (RunOptions / resume override name, value transform).
RESUME_OPTIONS = {
    "n_episodes": ("n_episodes", lambda v: v),
    "chunk": ("chunk_batches", lambda v: v),
    "checkpoint_every": ("checkpoint_every", lambda v: v),
    "save_buffer": ("save_buffer", lambda v: v),
    "no_progress": ("progress", lambda v: not v),
    "no_plot": ("plot", lambda v: not v),
    "tensorboard": ("tensorboard", bool),
    "devices": ("devices", lambda v: v),
    "donate": ("donate", lambda v: v),
}


def explicit_options(parser: argparse.ArgumentParser, argv) -> set[str]:
    """The dests of the options given on the command line, in any spelling argparse accepts.

    Parses ``argv`` a second time with every default replaced by
    ``argparse.SUPPRESS``, so only options that were actually given appear.
    """
    saved = {a: a.default for a in parser._actions}
    try:
        for a in parser._actions:
            a.default = argparse.SUPPRESS
        given = parser.parse_args(argv)
    finally:
        for a, d in saved.items():
            a.default = d
    return set(vars(given))


def resume_overrides(parser, argv, args, env: str, run_dir=None, num_processes: int = 1) -> dict:
    """``Run.resume`` overrides for ``--resume``; exits (code 2) on options it cannot honour.

    The length, chunk, checkpoint cadence, buffer saving, progress and plot
    options are honoured.  Any other option given must equal the saved run's
    value (a no-op); a different value is refused with a message naming it.
    """
    given = explicit_options(parser, argv) - {"resume", "coordinator", "num_processes", "process_id"}
    config, options = read_run_config(run_dir or args.resume)  # CheckpointError: handled by the caller
    if args.preset is not None:  # the preset chose the settings saved in the run's config.json
        parser.exit(2, f"error: --resume continues {args.resume} with the settings saved in its config.json; "
                       "--preset chooses a new run's settings\n")
    if given & {"sweep", "sweep_zip"}:  # the saved sweep again is a no-op; another is refused
        saved, asked = read_sweep(run_dir or args.resume), sweep_of(args)
        if saved != asked:
            parser.exit(2, f"error: --resume continues {args.resume} as saved; its sweep is "
                           f"{_sweep_words(saved)}, not {_sweep_words(asked)}\n")
        given -= {"sweep", "sweep_zip"}
    if config.env != env:
        parser.exit(2, f"error: {args.resume} is a {config.env} run; resume it with {command_of(config.env)}\n")
    saved_config = dict(flat_fields(config), method=config.method.name)
    saved_options = dict(seeds=options.n_seeds * num_processes, out=options.out_dir)
    if "n_episodes" in given and args.n_episodes == options.n_episodes:
        given.discard("n_episodes")  # the saved length: nothing to change
    if num_processes > 1:  # each process folder holds its slice: seed = the run's first seed + offset
        saved_config["seed"] = distributed.read_layout(run_dir)["first_seed"]
    overrides, refused = {}, []
    flags = {a.dest: a.option_strings[0] for a in parser._actions if a.option_strings}
    for dest in sorted(given):
        value = getattr(args, dest)
        if dest in RESUME_OPTIONS:
            name, transform = RESUME_OPTIONS[dest]
            overrides[name] = transform(value)
            continue
        if dest in saved_options:
            old = saved_options[dest]
        elif dest in saved_config:
            old = saved_config[dest]
        else:  # an environment-size option: its value in the saved env_kwargs, if named alike
            old = saved_config["env_kwargs"].get(dest, False if dest == "continuous" else _MISSING)
        if not _same(old, value):
            refused.append(f"{flags.get(dest, dest)} (saved {'?' if old is _MISSING else old!r}, given {value!r})")
    if refused:
        allowed = ", ".join("/".join(a.option_strings) for d in RESUME_OPTIONS for a in parser._actions
                            if a.dest == d)
        parser.exit(2, f"error: --resume continues {args.resume} as saved; cannot change {'; '.join(refused)} "
                       f"(only {allowed} can change on resume)\n")
    return overrides


_MISSING = object()


def _sweep_words(sweep: Sweep | None) -> str:
    if sweep is None:
        return "none"
    return "; ".join(sweep.label(i) for i in range(sweep.n_settings))


def _same(a, b) -> bool:
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return float(a) == float(b)
    return a == b
