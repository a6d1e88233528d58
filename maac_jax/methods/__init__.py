"""The registry of training methods: MAAC and the paper's baselines.

Each entry is a :class:`~maac_jax.methods.base.MethodSpec` naming the
method's config class and its ``build``; adding a method is one module (its
config, state, networks, losses and ``build``) and one :func:`register`
line here.
"""
from __future__ import annotations

import functools

from maac_jax import presets
from maac_jax.config import ENV_DEFAULTS, TrainConfig, check_env_name
from maac_jax.environment import build_env
from maac_jax.methods import coma, critics, maac, maddpg
from maac_jax.methods.base import Data, Learner, MethodSpec

METHODS: dict[str, MethodSpec] = {}


def register(spec: MethodSpec) -> None:
    METHODS[spec.name] = spec


register(MethodSpec("MAAC: attention critic, multi-agent advantage, soft actor-critic",
                    maac.MAACConfig, maac.build_maac))
register(MethodSpec("MAAC (Uniform): every attention weight 1/(N-1)", maac.MAACUniformConfig, maac.build_maac_uniform))
register(MethodSpec("MADDPG (Discrete): concatenating critic per agent, Gumbel-Softmax policies (maddpg-pytorch)",
                    maddpg.MADDPGConfig, maddpg.build_maddpg))
register(MethodSpec("DDPG (Discrete): MADDPG with each critic on its own observation and action",
                    maddpg.DDPGConfig, maddpg.build_ddpg))
register(MethodSpec("MADDPG+SAC: one concatenating critic per agent, MAAC's soft actor-critic",
                    critics.MADDPGSACConfig, critics.build_maddpg_sac))
register(MethodSpec("COMA: shared critic, counterfactual baseline, TD(lambda), on-policy",
                    coma.COMAConfig, coma.build_coma))
register(MethodSpec("COMA+SAC: one critic shared by all agents (agent id input), MAAC's soft actor-critic",
                    critics.COMASACConfig, critics.build_coma_sac))


def get_method(name: str) -> MethodSpec:
    """The registered method ``name``; an unknown name is a ``ValueError`` listing the valid ones."""
    if name not in METHODS:
        raise ValueError(f"method: unknown method {name!r}; valid: {', '.join(METHODS)}")
    return METHODS[name]


def default_config(env: str, method: str = "maac", preset: str | None = None, **overrides) -> TrainConfig:
    """The setup of ``method`` on ``env`` under ``preset`` (:mod:`maac_jax.presets`; ``None``: the one that
    applies there by default: the paper's on its tasks, else the measured one where there is one) with
    flat ``overrides`` applied (shared fields and the method's own, by name; a field the method does not
    have is a ``ValueError`` naming it).  A preset's field that the overrides make ignored (a tuned
    ``reward_scale`` under ``auto_entropy on``) is left at the method's default."""
    env_kwargs = overrides.get("env_kwargs", ())
    spec = get_method(method)
    chosen = presets.preset_fields(preset, method, env, env_kwargs)
    base = {**env_defaults(env, env_kwargs), **overrides}
    if chosen:
        ignored = spec.make_config(env=env, **{**chosen, **base}).method.ignored_fields(
            presets.family_continuous(env, env_kwargs))
        chosen = {k: v for k, v in chosen.items() if k not in ignored}
    return spec.make_config(env=env, **{**chosen, **base})


def env_defaults(env: str, env_kwargs=()) -> dict:
    """The shared-field defaults of ``env``: the paper's for its tasks; for any other environment its
    own time limit as the episode length (the environment is built to read it)."""
    if env in ENV_DEFAULTS:
        return ENV_DEFAULTS[env]
    check_env_name(env)
    return dict(episode_length=_own_time_limit(env, tuple(sorted(dict(env_kwargs).items()))))


@functools.lru_cache(maxsize=32)
def _own_time_limit(env: str, env_kwargs: tuple) -> int:
    """``env``'s own ``max_steps`` (built once per name and keywords: a comparison asks for every method)."""
    return int(build_env(env, dict(env_kwargs), None).default_params.max_steps)


def config_from_dict(d: dict) -> TrainConfig:
    """The :class:`TrainConfig` of ``TrainConfig.to_dict()``'s output (e.g. a run folder's ``config.json``)."""
    return TrainConfig.from_dict(d, lambda name: get_method(name).config_class)


__all__ = ["METHODS", "Data", "Learner", "MethodSpec", "config_from_dict", "default_config", "get_method",
           "register"]
