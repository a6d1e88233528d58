"""Pure-functional JAX particle environments of the MAAC paper, and JaxMARL's.

>>> env = envs_jax.make("ctc")            # 8 agents: 6 collectors, 2 deposits
>>> obs, state = env.reset(key)
>>> obs, state, reward, done, info = env.step(key, state, actions)

``make(name, **sizes)`` builds a scenario; ``TimeLimit(env)`` adds the
episode time limit with auto-reset.  What the trainer needs from an
environment is written down in :mod:`envs_jax.protocol` (and checked by
``envs_jax.protocol.check_env``).  ``make("jaxmarl:NAME", max_steps=...,
**kwargs)`` wraps any JaxMARL environment with discrete actions (or the
continuous multi-agent brax tasks, with mujoco 3) into that protocol (:class:`envs_jax.jaxmarl.JaxMARLEnv`; needs the ``jaxmarl`` extra,
imported only then), e.g. ``make("jaxmarl:MPE_simple_spread_v3",
max_steps=25)`` or ``make("jaxmarl:HeuristicEnemySMAX", scenario="3m")``.
"""
from __future__ import annotations

from envs_jax.base import TimeLimit, TimeLimitState
from envs_jax.coop_nav import CooperativeNavigation, CoopNavState
from envs_jax.core import WorldParams
from envs_jax.ctc import CooperativeTreasureCollection, CTCState, make_ctc
from envs_jax.rover_tower import RoverTower, RoverTowerState

_REGISTRY = {
    "ctc": make_ctc,
    "rover_tower": RoverTower,
    "coop_nav": CooperativeNavigation,
}
# The reference code's scenario names are accepted as aliases.
_ALIASES = {
    "fullobs_collect_treasure": "ctc",
    "multi_speaker_listener": "rover_tower",
    "simple_spread": "coop_nav",
}

ENV_NAMES = tuple(_REGISTRY)
JAXMARL_PREFIX = "jaxmarl:"


def make(name: str, **params):
    """Builds a scenario by name (``ctc``, ``rover_tower``, ``coop_nav``), or ``jaxmarl:NAME``.

    Keyword arguments are the scenario's sizes, e.g. ``make("ctc", n_agents=12)``
    or ``make("rover_tower", n_pairs=2)``; for ``jaxmarl:NAME`` they are
    :class:`envs_jax.jaxmarl.JaxMARLEnv`'s (``max_steps`` and the JaxMARL
    constructor's).  Unknown names and bad sizes raise ``ValueError``.
    """
    if name.startswith(JAXMARL_PREFIX):
        from envs_jax.jaxmarl import JaxMARLEnv  # jaxmarl itself is imported only here

        return JaxMARLEnv(name[len(JAXMARL_PREFIX):], **params)
    key = _ALIASES.get(name, name)
    if key not in _REGISTRY:
        raise ValueError(f"unknown environment {name!r}; valid names: {', '.join(ENV_NAMES)}, "
                         f"or {JAXMARL_PREFIX}NAME for a JaxMARL environment")
    try:
        return _REGISTRY[key](**params)
    except TypeError as e:  # an unknown keyword
        raise ValueError(f"bad parameters for environment {key!r}: {e}") from None


def register(name: str, factory) -> None:
    """Makes ``make(name, **kwargs)`` build ``factory(**kwargs)``: an environment of the protocol
    (:mod:`envs_jax.protocol`) that the trainer and every method can then train on by name."""
    if name in _REGISTRY or name in _ALIASES or name.startswith(JAXMARL_PREFIX):
        raise ValueError(f"environment name {name!r} is taken")
    _REGISTRY[name] = factory


def is_jaxmarl(name: str) -> bool:
    """Whether ``name`` is ``jaxmarl:NAME`` (a JaxMARL environment, :mod:`envs_jax.jaxmarl`)."""
    return name.startswith(JAXMARL_PREFIX) and len(name) > len(JAXMARL_PREFIX)


def is_known(name: str) -> bool:
    """Whether ``make`` knows ``name`` (a scenario, an alias, a registered environment or ``jaxmarl:NAME``)."""
    return name in _REGISTRY or name in _ALIASES or is_jaxmarl(name)


__all__ = [
    "make", "register", "is_known", "is_jaxmarl", "JAXMARL_PREFIX", "ENV_NAMES", "TimeLimit", "TimeLimitState", "WorldParams",
    "CooperativeTreasureCollection", "CTCState", "RoverTower", "RoverTowerState",
    "CooperativeNavigation", "CoopNavState",
]
