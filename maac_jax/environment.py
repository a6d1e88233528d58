"""The environment a config names, checked against the protocol, with its time limit."""
from __future__ import annotations

import envs_jax
from envs_jax.protocol import check_env, is_continuous


def build_env(name: str, env_kwargs: dict, episode_length: int):
    """The bare environment ``name`` (an ``envs_jax`` scenario or ``jaxmarl:NAME``) with its keyword arguments.

    A JaxMARL environment is built with the run's episode length as its own
    time limit (``max_steps``; ``None``: its own), so its ends and the trainer's agree.
    """
    if envs_jax.is_jaxmarl(name) and episode_length is not None:
        return envs_jax.make(name, max_steps=episode_length, **env_kwargs)
    return envs_jax.make(name, **env_kwargs)


def make_env(config) -> envs_jax.TimeLimit:
    """``config.env`` built with ``config.env_kwargs``, checked against the environment protocol
    (:mod:`envs_jax.protocol`) and wrapped in the time limit (a ``TrainConfig``)."""
    env = build_env(config.env, config.env_params, config.episode_length)
    check_env(env, f"environment {config.env!r}")
    return envs_jax.TimeLimit(env)


def check_action_space(config, env) -> None:
    """A one-line ``ValueError`` when ``config``'s method cannot act in ``env``'s action space.

    Checked before anything is sized or built: a discrete-only method never
    reads an environment's ``action_dims``, nor a continuous one its ``n_actions``.
    """
    method = type(config.method)
    if is_continuous(env) and not method.continuous_actions:
        why = method.discrete_only or "continuous actions are not implemented for it yet"
        raise ValueError(f"method {method.name} cannot train on {config.env} with continuous actions: {why}")


def check_ignored_fields(config, env, swept=()) -> None:
    """A one-line ``ValueError`` when a field ``config``'s method does not read on ``env`` (its
    :meth:`~maac_jax.config.MethodConfig.ignored_fields`) is given a value other than its default, or is
    among the ``swept`` fields: such a setting would be accepted and do nothing."""
    m = config.method
    ignored = m.ignored_fields(is_continuous(env))
    for name in swept:
        if name in ignored:
            raise ValueError(f"--sweep: {name} is ignored by this configuration ({m.name} on {config.env}): "
                             f"{ignored[name]}")
    defaults = type(m)()
    for name, why in ignored.items():  # a saved config's value for a field it lacked is no choice either
        if getattr(m, name) not in (getattr(defaults, name), type(m).absent_means.get(name, getattr(defaults, name))):
            raise ValueError(f"{name}={getattr(m, name)!r} is ignored by this configuration ({m.name} on "
                             f"{config.env}): {why}")
