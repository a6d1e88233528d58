"""Any method on a JaxMARL environment: ``python -m experiments.jaxmarl ENV_NAME --method NAME ...``.

ENV_NAME is a JaxMARL environment with discrete actions, e.g.
``MPE_simple_spread_v3``, ``MPE_simple_tag_v3``, ``MPE_simple_reference_v3``
or ``HeuristicEnemySMAX`` (with ``--smax-map 3m``); ``--env-kwargs JSON``
passes its constructor's keywords.  Needs the ``jaxmarl`` extra (``pip
install -e '.[jaxmarl]'``).  The episode length defaults to the
environment's own time limit (MPE 25 steps, SMAX 100).  Every option of the
paper's commands works here too (seeds, devices, resume, TensorBoard, the
method's settings).  On an environment whose episodes end early (SMAX),
``--n-episodes`` counts episode *batches* of ``episode_length`` steps per
rollout, and ``metrics.csv`` adds the episodes that ended in each batch,
their mean length and the win rate; the returns are those of the episodes
that ended.
"""
from __future__ import annotations

import argparse
import json
import sys

if __name__ == "__main__":  # before the slow imports: a signal meanwhile requests a stop
    from experiments._early_signals import install

    install()

import envs_jax  # noqa: E402
from experiments.common import main as train_main  # noqa: E402
from envs_jax.jaxmarl import SMAX_FAMILY  # noqa: E402
from maac_jax.config import JAXMARL_PREFIX  # noqa: E402


def env_kwargs_of(env_kwargs_json: str | None, smax_map: str | None) -> dict:
    """The environment's keywords from ``--env-kwargs`` (a JSON object) and ``--smax-map``; ``ValueError`` if bad."""
    kwargs = {}
    if env_kwargs_json:
        try:
            kwargs = json.loads(env_kwargs_json)
        except json.JSONDecodeError as e:
            raise ValueError(f"--env-kwargs is not JSON ({e.msg} at character {e.pos}): {env_kwargs_json!r}") from None
        if not isinstance(kwargs, dict):
            raise ValueError(f"--env-kwargs must be a JSON object of keyword arguments, got {env_kwargs_json!r}")
        for k, v in kwargs.items():
            if isinstance(v, (list, dict)):
                raise ValueError(f"--env-kwargs {k}: only numbers, strings and booleans are supported, got {v!r}")
    if smax_map:
        if "scenario" in kwargs and kwargs["scenario"] != smax_map:
            raise ValueError(f"--smax-map {smax_map} and --env-kwargs scenario {kwargs['scenario']!r} disagree")
        kwargs["scenario"] = smax_map
    return kwargs


def _env_options(parser):
    """``--env-kwargs`` and ``--smax-map`` (also what ``experiments.compare --env jaxmarl:NAME`` offers)."""
    g = parser.add_argument_group("the JaxMARL environment")
    g.add_argument("--env-kwargs", dest="env_kwargs_json", default=None, metavar="JSON",
                   help="keyword arguments of the JaxMARL environment, a JSON object, e.g. '{\"num_agents\": 4}'")
    g.add_argument("--smax-map", default=None, metavar="NAME",
                   help="SMAX map (scenario), e.g. 3m, 2s3z, 5m_vs_6m (for the SMAX environments)")
    return lambda args: with_defaults(getattr(args, "env", None), env_kwargs_of(args.env_kwargs_json, args.smax_map))


def env_flags(argv: list[str]) -> argparse.Namespace:
    """``--env-kwargs``, ``--smax-map`` and ``--resume`` as given in ``argv`` (every other argument ignored)."""
    pre = argparse.ArgumentParser(add_help=False)
    _env_options(pre)
    pre.add_argument("--resume")
    return pre.parse_known_args(argv)[0]


def with_defaults(env: str | None, kwargs: dict) -> dict:
    """``kwargs`` with the SMAX map defaulting to ``3m`` for ``env`` (``NAME`` or ``jaxmarl:NAME``) of the SMAX family."""
    name = env[len(JAXMARL_PREFIX):] if envs_jax.is_jaxmarl(env or "") else env
    if name in SMAX_FAMILY and "scenario" not in kwargs:
        return {**kwargs, "scenario": "3m"}
    return kwargs


def split_argv(argv: list[str]) -> tuple[str | None, list[str]]:
    """ENV_NAME (the first argument, when it is not an option) and the other arguments."""
    if argv and not argv[0].startswith("-"):
        return argv[0], argv[1:]
    return None, argv


def strip_env_flags(argv: list[str]) -> list[str]:
    """``argv`` without ``--env-kwargs``/``--smax-map`` and their values (checked against the run on resume)."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
            continue
        if a in ("--env-kwargs", "--smax-map"):
            skip = True
            continue
        if a.startswith(("--env-kwargs=", "--smax-map=")):
            continue
        out.append(a)
    return out


def main(argv=None, on_event=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    name, rest = split_argv(argv)
    if name is None or name.startswith("-"):
        if any(a in ("-h", "--help") for a in argv):
            print(__doc__)
            return 0
        print("error: give the JaxMARL environment's name, e.g. python -m experiments.jaxmarl MPE_simple_spread_v3 "
              "(see --help)", file=sys.stderr)
        return 2
    known = env_flags(rest)
    try:
        kwargs = env_kwargs_of(known.env_kwargs_json, known.smax_map)
        if known.resume:  # the environment is the saved run's: flags given again must agree with it
            kwargs = _resumed_kwargs(known.resume, name, kwargs, known.env_kwargs_json or known.smax_map)
            rest = strip_env_flags(rest)
        else:
            kwargs = with_defaults(name, kwargs)
        _check_env(name, kwargs)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return train_main(JAXMARL_PREFIX + name, __doc__, rest, env_options=lambda p: (_env_options(p), lambda a: kwargs)[1],
                      on_event=on_event, env_kwargs=kwargs)


def _resumed_kwargs(run_dir: str, name: str, given: dict, any_given) -> dict:
    """The saved run's environment keywords; ``ValueError`` if the run is of another environment or
    the flags given name other keywords."""
    from maac_jax.checkpoint import CheckpointError
    from maac_jax.runner import read_run_config

    try:
        config, _ = read_run_config(run_dir)
    except CheckpointError:
        return given  # the training command reports it
    if config.env != JAXMARL_PREFIX + name:
        raise ValueError(f"{run_dir} is a {config.env} run, not {JAXMARL_PREFIX}{name}")
    saved = dict(config.env_kwargs)
    if any_given and given != saved:
        raise ValueError(f"--resume continues {run_dir} as saved; its environment keywords are {saved}, given {given}")
    return saved


def _check_env(name: str, kwargs: dict) -> None:
    """Builds the environment once: an unknown name, bad keywords or continuous actions fail here, in one line."""
    envs_jax.make(JAXMARL_PREFIX + name, **kwargs)


if __name__ == "__main__":
    sys.exit(main())
