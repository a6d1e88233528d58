"""Training configuration: the shared run config and the base of every method's own config.

A run's config is a :class:`TrainConfig`: what the shared trainer reads
(environment and its sizes, parallel rollouts, episode length, replay
buffer, update schedule, seed) plus ``method``, the method's own config, a
frozen :class:`MethodConfig` subclass defined in that method's module with
the method's defaults.  Both are validated on construction; a bad value is a
``ValueError`` naming the field.  The run length and the other host options
are not here (:class:`maac_jax.runner.RunOptions`): nothing in this module
changes with the number of episodes, so one compiled program serves a run of
any length.

This module imports no method: the registry (:mod:`maac_jax.methods`) maps
names to config classes and builds configs by name (``default_config``).
"""
from __future__ import annotations

import dataclasses
import json
import typing
from typing import Any, ClassVar

import envs_jax

ENVS = ("ctc", "rover_tower", "coop_nav")
JAXMARL_PREFIX = envs_jax.JAXMARL_PREFIX  # env "jaxmarl:NAME": JaxMARL's environment NAME (envs_jax.jaxmarl)
BUFFER_DTYPES = ("float32", "bfloat16", "float16")  # maac_jax.buffer.OBS_DTYPES

# Per-environment defaults of the paper's experiments.
ENV_DEFAULTS = {
    "ctc": dict(episode_length=100),
    "rover_tower": dict(episode_length=25),
    "coop_nav": dict(episode_length=25),
}


def check_env_name(env) -> None:
    """``ValueError`` unless ``env`` names an environment ``envs_jax.make`` can build."""
    if not isinstance(env, str) or not envs_jax.is_known(env):
        raise ValueError(f"env: unknown environment {env!r}; valid: {', '.join(ENVS)}, "
                         f"{JAXMARL_PREFIX}NAME for a JaxMARL environment, or a name given to envs_jax.register")


def check_types(obj) -> None:
    """Checks every field of the dataclass ``obj`` against its annotation (``int``, ``float``, ``bool``, ``str``).

    Integers given for a float field become floats; anything else of the wrong type is a
    ``ValueError`` naming the field.
    """
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        value, hint = getattr(obj, f.name), hints[f.name]
        if hint is int and (isinstance(value, bool) or not isinstance(value, int)):
            raise ValueError(f"{f.name} must be an integer, got {value!r}")
        if hint is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"{f.name} must be a number, got {value!r}")
            object.__setattr__(obj, f.name, float(value))
        if hint is bool and not isinstance(value, bool):
            raise ValueError(f"{f.name} must be a bool, got {value!r}")
        if hint is str and not isinstance(value, str):
            raise ValueError(f"{f.name} must be a string, got {value!r}")


def require(obj, rule: str, *names: str) -> None:
    """``ValueError`` naming the first of ``names`` whose value breaks ``rule``.

    Rules: ``>=1``, ``>0``, ``>=0``, ``[0,1]`` (closed), ``(0,1]``.
    """
    tests = {">=1": lambda v: v >= 1, ">0": lambda v: v > 0, ">=0": lambda v: v >= 0,
             "[0,1]": lambda v: 0 <= v <= 1, "(0,1]": lambda v: 0 < v <= 1}
    words = {">=1": "must be >= 1", ">0": "must be > 0", ">=0": "must be >= 0",
             "[0,1]": "must be in [0, 1]", "(0,1]": "must be in (0, 1]"}
    for name in names:
        value = getattr(obj, name)
        if not tests[rule](value):
            raise ValueError(f"{name} {words[rule]}, got {value}")


def field_docs(cls) -> dict[str, str]:
    """One-line description of every field, from the ``Attributes:`` section of ``cls``'s docstring."""
    docs: dict[str, str] = {}
    current = None
    for line in (cls.__doc__ or "").split("Attributes:")[-1].splitlines():
        text = line.strip()
        if not text:
            continue
        head, sep, rest = text.partition(": ")
        indent = len(line) - len(line.lstrip())
        if sep and indent <= 6 and all(n.strip().isidentifier() for n in head.split("/")):
            current = [n.strip() for n in head.split("/")]
            for n in current:
                docs[n] = rest
        elif current:
            for n in current:
                docs[n] += " " + text
    return docs


@dataclasses.dataclass(frozen=True)
class MethodConfig:
    """Base of a method's own config (a frozen dataclass in the method's module).

    Class attributes a method sets:
      name: the ``--method`` name.
      ignored_shared: :class:`TrainConfig` fields the method does not read (an
        on-policy method ignores the replay buffer's); they must keep their
        defaults, and the command line does not offer them.
      shared_defaults: the method's own defaults for :class:`TrainConfig`
        fields (MADDPG's 12 update iterations per round).
      auto_critic_hidden: ``critic_hidden_dim = 0`` means "matched to MAAC's
        parameter count" (:mod:`maac_jax.methods.sizing`), resolved before
        building.
      static_fields: float fields the method's ``build`` reads as Python
        numbers (to choose shapes or branches); the others are sweepable
        (:mod:`maac_jax.sweep`): ``build`` must only compute with them, since
        in a sweep they are traced values.
      continuous_actions: the method trains on environments with action
        vectors (``envs_jax.protocol``'s ``continuous_actions``).
      discrete_only: why it cannot, when that is in the method itself (COMA's
        counterfactual baseline enumerates actions); empty: not built yet.
      absent_means: for a field added after runs were saved without it and whose
        default is not what those runs did, the value that they did: a saved
        config (``config.json``, a checkpoint's) lacking the field is read with
        it (``critic_action_norm``: ``batch``, the rule before it existed).
      legacy_values: per field, values of an older type and what they meant
        (``auto_entropy``, once a bool: ``True`` is ``on``), read so from a
        saved config or a caller.
    """

    name: ClassVar[str] = ""
    static_fields: ClassVar[frozenset] = frozenset()
    ignored_shared: ClassVar[frozenset] = frozenset()
    shared_defaults: ClassVar[dict] = {}
    auto_critic_hidden: ClassVar[bool] = False
    continuous_actions: ClassVar[bool] = False
    discrete_only: ClassVar[str] = ""
    absent_means: ClassVar[dict] = {}
    legacy_values: ClassVar[dict] = {}

    def __post_init__(self):
        for name, values in self.legacy_values.items():  # a value of an older type: what it meant
            value = getattr(self, name)
            if any(value is old for old in values):  # ``is``: True / False, not the equal 1 / 0
                object.__setattr__(self, name, values[value])
        check_types(self)
        self.validate()

    def validate(self) -> None:
        """Checks of the method's values (raise ``ValueError`` naming the field)."""

    @classmethod
    def upgraded(cls, saved: dict) -> dict:
        """A saved config's method fields (without ``name``) as today's fields that run what it ran:
        :attr:`absent_means` for the fields it lacks."""
        return {**cls.absent_means, **saved}

    def ignored_fields(self, continuous: bool) -> dict[str, str]:
        """The fields this config does not read on an environment with action vectors (``continuous``) or
        discrete actions, each with why: setting one to other than its default, or sweeping it, is refused
        (:func:`maac_jax.environment.check_ignored_fields`)."""
        return {}

    def replace(self, **changes):
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dict(name=self.name, **dataclasses.asdict(self))

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """What the shared trainer reads, and the method's own config.

    Attributes:
      method: the method's config (a :class:`MethodConfig`; its ``name`` is the method).
      env: environment name (``ctc``, ``rover_tower``, ``coop_nav``, or
        ``jaxmarl:NAME`` for a JaxMARL environment, e.g.
        ``jaxmarl:MPE_simple_spread_v3``).
      env_kwargs: sizes passed to ``envs_jax.make`` as a tuple of
        ``(name, value)`` pairs, e.g. ``(("n_agents", 12),)`` (a JaxMARL
        environment's constructor keywords; SMAX's ``scenario`` a map name).
      n_rollouts: parallel environments (the reference's ``n_rollout_threads``).
      episode_length: steps per episode (the time limit).
      buffer_size: replay capacity in transitions (rounded down to a multiple
        of ``n_rollouts``).
      buffer_dtype: storage dtype of the replay buffer's observations
        (``float32``, ``bfloat16``, ``float16``); 2-byte dtypes about halve
        its memory, sampled observations are cast back to float32.
      steps_per_update: an update round starts each time this many environment
        steps, counted over all rollouts, have passed.
      num_updates: the method's update iterations per round.
      batch_size: transitions per update iteration.
      normalize_rewards: standardise sampled rewards by buffer statistics.
      reward_shift: with ``normalize_rewards``, subtract the buffer's mean
        reward before dividing by its standard deviation (the reference's
        rule); off, the rewards are only divided, so they keep their sign
        and an episode that ends early forfeits what living would have paid.
      seed: base random seed.
    """

    method: MethodConfig
    env: str = "ctc"
    env_kwargs: tuple[tuple[str, Any], ...] = ()
    n_rollouts: int = 12
    episode_length: int = 100
    buffer_size: int = 1_000_000
    buffer_dtype: str = "float32"
    steps_per_update: int = 100
    num_updates: int = 4
    batch_size: int = 1024
    normalize_rewards: bool = True
    reward_shift: bool = True
    seed: int = 0

    def __post_init__(self):
        if not isinstance(self.method, MethodConfig):
            raise ValueError(f"method must be a method's config (a MethodConfig), got {self.method!r}")
        check_env_name(self.env)
        kwargs = self.env_kwargs
        if isinstance(kwargs, dict):
            object.__setattr__(self, "env_kwargs", tuple(sorted(kwargs.items())))
        elif not all(isinstance(p, tuple) and len(p) == 2 for p in kwargs):
            raise ValueError(f"env_kwargs must be (name, value) pairs or a dict, got {kwargs!r}")
        check_types(self)
        require(self, ">=1", "n_rollouts", "episode_length", "buffer_size", "steps_per_update", "num_updates",
                "batch_size")
        method = self.method
        changed = [n for n in sorted(method.ignored_shared) if getattr(self, n) != self.shared_default(n)]
        if changed:
            raise ValueError(
                f"method {method.name} does not use {', '.join(changed)} "
                f"(set to {', '.join(repr(getattr(self, n)) for n in changed)}; "
                f"its value must stay {', '.join(repr(self.shared_default(n)) for n in changed)})")
        if not self.normalize_rewards and not self.reward_shift and "reward_shift" not in method.ignored_shared:
            raise ValueError("reward_shift is ignored without normalize_rewards (the rewards are used as they are)")
        if self.buffer_dtype not in BUFFER_DTYPES:
            raise ValueError(f"buffer_dtype must be one of {', '.join(BUFFER_DTYPES)}, got {self.buffer_dtype!r}")
        if self.buffer_size < 2 * self.n_rollouts:
            raise ValueError(f"buffer_size ({self.buffer_size}) must hold at least two steps of all rollouts")
        if "batch_size" not in method.ignored_shared and self.batch_size > self.capacity:
            raise ValueError(
                f"batch_size ({self.batch_size}) is larger than the replay buffer "
                f"(buffer_size {self.buffer_size} -> capacity {self.capacity} transitions)")

    def shared_default(self, name: str):
        """The default of shared field ``name`` for this config's method."""
        return self.method.shared_defaults.get(name, TrainConfig.__dataclass_fields__[name].default)

    # -- derived sizes ---------------------------------------------------------
    @property
    def capacity(self) -> int:
        """Transitions the buffer holds (a multiple of ``n_rollouts``)."""
        return (self.buffer_size // self.n_rollouts) * self.n_rollouts

    @property
    def env_params(self) -> dict:
        return dict(self.env_kwargs)

    def replace(self, **changes) -> "TrainConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["env_kwargs"] = dict(self.env_kwargs)
        d["method"] = self.method.to_dict()
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict, method_class) -> "TrainConfig":
        """The config of :meth:`to_dict`'s ``d``; ``method_class(name)`` gives a method's config class."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown config fields: {', '.join(sorted(unknown))}")
        d = dict(d)
        if not isinstance(d.get("method"), dict) or "name" not in d["method"]:
            raise ValueError("config has no method section (an object with the method's name and fields)")
        method = dict(d["method"])
        mcls = method_class(method.pop("name"))
        unknown = set(method) - set(mcls.field_names())
        if unknown:
            raise ValueError(f"unknown {mcls.name} config fields: {', '.join(sorted(unknown))}")
        d["method"] = mcls(**mcls.upgraded(method))
        if "env_kwargs" in d:
            d["env_kwargs"] = tuple(sorted(dict(d["env_kwargs"]).items()))
        return cls(**d)


SHARED_FIELDS = tuple(f.name for f in dataclasses.fields(TrainConfig) if f.name != "method")
