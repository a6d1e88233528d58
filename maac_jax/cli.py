"""Command-line options generated from the configs: the shared :class:`TrainConfig` and each method's own.

``--method X --help`` lists the shared options X reads and X's own, with X's
defaults.  The options of the other methods (and the shared ones X ignores)
are accepted by the parser but hidden, so that giving one is an error that
names it (:func:`from_args`) rather than argparse's "unrecognized argument".
Options default to ``argparse.SUPPRESS``, so the fields given explicitly are
known: a value equal to the default, given for a field the method does not
read, is still an error.
"""
from __future__ import annotations

import argparse
import dataclasses
import typing

from maac_jax.config import SHARED_FIELDS, TrainConfig, field_docs
from maac_jax.methods import METHODS, get_method

_NOT_OPTIONS = ("env", "env_kwargs")
# ``--hidden-dim N``: both hidden sizes of an actor-critic method (unless a method has a field of that name).
SHORTHAND = "hidden_dims_shorthand"


def flat_fields(config: TrainConfig) -> dict:
    """The config as one flat dict: the shared fields and the method's own (without ``method`` itself)."""
    shared = {n: getattr(config, n) for n in SHARED_FIELDS}
    shared["env_kwargs"] = dict(config.env_kwargs)
    return {**shared, **dataclasses.asdict(config.method)}


def with_fields(config: TrainConfig, **changes) -> TrainConfig:
    """``config`` with flat ``changes`` (shared fields or the method's own) applied and validated."""
    return get_method(config.method.name).make_config(**{**flat_fields(config), **changes})


def all_fields() -> dict[str, tuple[type, str]]:
    """Every option's field: name -> (type, one-line help), shared first, then each method's in registry order."""
    out = {}
    hints = typing.get_type_hints(TrainConfig)
    docs = field_docs(TrainConfig)
    for name in SHARED_FIELDS:
        if name not in _NOT_OPTIONS:
            out[name] = (hints[name], docs.get(name, ""))
    for spec in METHODS.values():
        cls = spec.config_class
        hints, docs = typing.get_type_hints(cls), method_docs(cls)
        for name in cls.field_names():
            out.setdefault(name, (hints[name], docs.get(name, "")))
    return out


def method_docs(cls) -> dict[str, str]:
    """The one-line help of each field of a method's config class (a subclass's docstring names only the
    fields it adds or changes; the rest come from its bases)."""
    docs = {}
    for klass in reversed(cls.__mro__):
        if "Attributes:" in (klass.__doc__ or ""):
            docs.update(field_docs(klass))
    return docs


def _add(group, name: str, hint: type, text: str) -> None:
    flag = "--" + name.replace("_", "-")
    if hint is bool:
        group.add_argument(flag, dest=name, default=argparse.SUPPRESS, action=argparse.BooleanOptionalAction,
                           help=text)
    else:
        group.add_argument(flag, dest=name, type=hint, default=argparse.SUPPRESS, metavar=hint.__name__.upper(),
                           help=text)


def add_arguments(parser: argparse.ArgumentParser, defaults: TrainConfig, every_method: bool = False) -> None:
    """One ``--field`` option per config field; the help shows ``defaults``.

    The shared fields ``defaults``' method reads and its own fields are listed;
    the others are hidden (``every_method``: listed too, marked with the
    methods that read them, for commands that run several methods).
    """
    spec = get_method(defaults.method.name)
    flat = flat_fields(defaults)
    fields = all_fields()
    own_docs = method_docs(spec.config_class)
    shared = parser.add_argument_group(f"shared configuration (defaults of method {spec.name} on {defaults.env})")
    own = parser.add_argument_group(f"configuration of method {spec.name}")
    others = parser.add_argument_group("configuration of the other methods") if every_method else None
    for name, (hint, doc) in fields.items():
        if name in spec.uses:
            group = shared if name in SHARED_FIELDS else own
            _add(group, name, hint, f"{own_docs.get(name, doc)} (default: {flat[name]})")
        elif every_method:
            users = [m for m, s in METHODS.items() if name in s.uses]
            _add(others, name, hint, f"{doc} (used by {', '.join(users)})")
        else:
            _add(parser, name, hint, argparse.SUPPRESS)
    if ({"pol_hidden_dim", "critic_hidden_dim"} <= spec.uses or every_method) and "hidden_dim" not in fields:
        parser.add_argument("--hidden-dim", dest=SHORTHAND, type=int, default=argparse.SUPPRESS, metavar="INT",
                            help="shorthand for --pol-hidden-dim N --critic-hidden-dim N (e.g. maddpg-pytorch's 64)")


def explicit_fields(args: argparse.Namespace) -> dict:
    """The config fields given on the command line (see :func:`add_arguments`)."""
    values = {name: getattr(args, name) for name in all_fields() if hasattr(args, name)}
    if hasattr(args, SHORTHAND):
        width = getattr(args, SHORTHAND)
        for name in ("pol_hidden_dim", "critic_hidden_dim"):
            if name in values and values[name] != width:
                raise ValueError(f"--hidden-dim {width} contradicts --{name.replace('_', '-')} {values[name]}")
            values[name] = width
    return values


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def from_args(args: argparse.Namespace, defaults: TrainConfig, **extra) -> TrainConfig:
    """``defaults`` with the options given on the command line (and ``extra`` fields) applied.

    Raises ``ValueError`` naming any given option that ``defaults``' method does not read.
    """
    values = explicit_fields(args)
    spec = get_method(defaults.method.name)
    unused = [n for n in values if n not in spec.uses]
    if unused:
        raise ValueError(f"method {spec.name} does not use " + ", ".join(flag(n) for n in unused)
                         + f" (it uses: {', '.join(flag(n) for n in sorted(spec.uses) if n not in _NOT_OPTIONS)})")
    return with_fields(defaults, **values, **extra)
