"""Training configuration: one frozen, validated dataclass with the reference defaults.

Defaults are those of the authors' code (``shariqiqbal2810/MAAC``'s
``main.py``) except ``n_episodes``/``episode_length``, which the experiment
scripts set per environment as the paper does.  Every field can be overridden
from the command line (see :func:`add_arguments` / :func:`from_args`).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import typing
from typing import Any

ENVS = ("ctc", "rover_tower", "coop_nav")


@dataclasses.dataclass(frozen=True)
class MAACConfig:
    """Hyper-parameters of a MAAC run.

    Attributes:
      env: environment name (``ctc``, ``rover_tower``, ``coop_nav``).
      env_kwargs: sizes passed to ``envs_jax.make`` as a tuple of
        ``(name, value)`` pairs, e.g. ``(("n_agents", 12),)``.
      n_rollouts: parallel environments (the reference's ``n_rollout_threads``).
      n_episodes: total episodes over all rollouts (rounded down to a multiple
        of ``n_rollouts``).
      episode_length: steps per episode (the time limit).
      buffer_size: replay capacity in transitions (rounded down to a multiple
        of ``n_rollouts``).
      steps_per_update: an update round starts each time this many environment
        steps, counted over all rollouts, have passed.
      num_updates: iterations per round (critic, policies, targets).
      batch_size: transitions per update iteration.
      pol_hidden_dim / critic_hidden_dim: hidden sizes.
      attend_heads: attention heads (must divide ``critic_hidden_dim``).
      pi_lr / q_lr: Adam learning rates.
      tau: soft target update rate (the code's 0.001; the paper says 0.005).
      gamma: discount.
      reward_scale: SAC reward scale (entropy temperature ``1/reward_scale``).
      critic_weight_decay: L2 decay added to the critic's gradient (Adam style).
      attend_reg: weight of the attention-logit regulariser.
      policy_reg: weight of the policy-logit regulariser.
      critic_clip_per_agent: the critic gradient is clipped to this times
        the number of agents.
      policy_clip: per-policy gradient norm clip.
      uniform_attention: the paper's ablation, every weight ``1/(N-1)``.
      normalize_rewards: standardise sampled rewards by buffer statistics.
      seed: base random seed.
    """

    env: str = "ctc"
    env_kwargs: tuple[tuple[str, Any], ...] = ()
    n_rollouts: int = 12
    n_episodes: int = 50_000
    episode_length: int = 100
    buffer_size: int = 1_000_000
    steps_per_update: int = 100
    num_updates: int = 4
    batch_size: int = 1024
    pol_hidden_dim: int = 128
    critic_hidden_dim: int = 128
    attend_heads: int = 4
    pi_lr: float = 0.001
    q_lr: float = 0.001
    tau: float = 0.001
    gamma: float = 0.99
    reward_scale: float = 100.0
    critic_weight_decay: float = 1e-3
    attend_reg: float = 1e-3
    policy_reg: float = 1e-3
    critic_clip_per_agent: float = 10.0
    policy_clip: float = 0.5
    uniform_attention: bool = False
    normalize_rewards: bool = True
    seed: int = 0

    def __post_init__(self):
        if self.env not in ENVS:
            raise ValueError(f"env: unknown environment {self.env!r}; valid: {', '.join(ENVS)}")
        kwargs = self.env_kwargs
        if isinstance(kwargs, dict):
            object.__setattr__(self, "env_kwargs", tuple(sorted(kwargs.items())))
        elif not all(isinstance(p, tuple) and len(p) == 2 for p in kwargs):
            raise ValueError(f"env_kwargs must be (name, value) pairs or a dict, got {kwargs!r}")
        hints = typing.get_type_hints(type(self))
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            hint = hints[f.name]
            if hint is int and (isinstance(value, bool) or not isinstance(value, int)):
                raise ValueError(f"{f.name} must be an integer, got {value!r}")
            if hint is float:
                if isinstance(value, bool) or not isinstance(value, (int, float)):
                    raise ValueError(f"{f.name} must be a number, got {value!r}")
                object.__setattr__(self, f.name, float(value))
            if hint is bool and not isinstance(value, bool):
                raise ValueError(f"{f.name} must be a bool, got {value!r}")
        for name in ("n_rollouts", "n_episodes", "episode_length", "buffer_size", "steps_per_update",
                     "num_updates", "batch_size", "pol_hidden_dim", "critic_hidden_dim", "attend_heads"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("pi_lr", "q_lr", "reward_scale", "critic_clip_per_agent", "policy_clip"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("critic_weight_decay", "attend_reg", "policy_reg"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0 < self.tau <= 1:
            raise ValueError(f"tau must be in (0, 1], got {self.tau}")
        if not 0 <= self.gamma <= 1:
            raise ValueError(f"gamma must be in [0, 1], got {self.gamma}")
        if self.critic_hidden_dim % self.attend_heads:
            raise ValueError(
                f"attend_heads ({self.attend_heads}) must divide critic_hidden_dim ({self.critic_hidden_dim})"
            )
        if self.n_episodes < self.n_rollouts:
            raise ValueError(f"n_episodes ({self.n_episodes}) must be at least n_rollouts ({self.n_rollouts})")
        if self.buffer_size < 2 * self.n_rollouts:
            raise ValueError(f"buffer_size ({self.buffer_size}) must hold at least two steps of all rollouts")
        if self.batch_size > self.capacity:
            raise ValueError(
                f"batch_size ({self.batch_size}) is larger than the replay buffer "
                f"(buffer_size {self.buffer_size} -> capacity {self.capacity} transitions)"
            )

    # -- derived sizes ---------------------------------------------------------
    @property
    def capacity(self) -> int:
        """Transitions the buffer holds (a multiple of ``n_rollouts``)."""
        return (self.buffer_size // self.n_rollouts) * self.n_rollouts

    @property
    def n_batches(self) -> int:
        """Episode batches (one episode in each rollout) of the whole run."""
        return self.n_episodes // self.n_rollouts

    @property
    def env_params(self) -> dict:
        return dict(self.env_kwargs)

    def replace(self, **changes) -> "MAACConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["env_kwargs"] = dict(self.env_kwargs)
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> "MAACConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown config fields: {', '.join(sorted(unknown))}")
        d = dict(d)
        if "env_kwargs" in d:
            d["env_kwargs"] = tuple(sorted(dict(d["env_kwargs"]).items()))
        return cls(**d)


# Per-environment defaults of the paper's experiments.
ENV_DEFAULTS = {
    "ctc": dict(episode_length=100),
    "rover_tower": dict(episode_length=25),
    "coop_nav": dict(episode_length=25),
}


def default_config(env: str, **overrides) -> MAACConfig:
    """The paper's setup for ``env`` with ``overrides`` applied."""
    if env not in ENV_DEFAULTS:
        raise ValueError(f"env: unknown environment {env!r}; valid: {', '.join(ENVS)}")
    return MAACConfig(env=env, **{**ENV_DEFAULTS[env], **overrides})


def field_docs() -> dict[str, str]:
    """One-line description of every field, from the ``Attributes:`` of :class:`MAACConfig`."""
    docs: dict[str, str] = {}
    lines = (MAACConfig.__doc__ or "").split("Attributes:")[-1].splitlines()
    current = None
    for line in lines:
        text = line.strip()
        if not text:
            continue
        head, sep, rest = text.partition(": ")
        if sep and line.startswith("      ") and not line.startswith("        "):
            current = [n.strip() for n in head.split("/")]
            for n in current:
                docs[n] = rest
        elif current:
            for n in current:
                docs[n] += " " + text
    return docs


def add_arguments(parser: argparse.ArgumentParser, defaults: MAACConfig) -> None:
    """Adds one ``--field`` option per config field, defaulting to ``defaults``."""
    hints = typing.get_type_hints(MAACConfig)
    docs = field_docs()
    group = parser.add_argument_group("MAAC configuration")
    for f in dataclasses.fields(MAACConfig):
        if f.name in ("env", "env_kwargs"):
            continue
        flag = "--" + f.name.replace("_", "-")
        default = getattr(defaults, f.name)
        hint = hints[f.name]
        if hint is bool:
            group.add_argument(flag, dest=f.name, default=default, action=argparse.BooleanOptionalAction,
                               help=docs.get(f.name))
        else:
            group.add_argument(flag, dest=f.name, type=hint, default=default, metavar=hint.__name__.upper(),
                               help=docs.get(f.name))


def from_args(args: argparse.Namespace, defaults: MAACConfig, **extra) -> MAACConfig:
    values = {f.name: getattr(args, f.name) for f in dataclasses.fields(MAACConfig)
              if f.name not in ("env", "env_kwargs")}
    return defaults.replace(**values, **extra)
