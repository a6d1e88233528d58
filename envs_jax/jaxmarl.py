"""Any JaxMARL environment with discrete actions, or MA-brax's continuous ones, as an environment of the protocol.

>>> env = envs_jax.make("jaxmarl:MPE_simple_spread_v3", max_steps=25)
>>> env = envs_jax.make("jaxmarl:HeuristicEnemySMAX", scenario="3m", max_steps=100)
>>> obs, state = env.reset(key)                        # obs [A, max_obs_dim]
>>> obs, state, reward, done, info = env.step(key, state, actions)

:class:`JaxMARLEnv` calls the JaxMARL environment (nothing of it is copied
here): ``reset(key)`` is JaxMARL's ``reset(key)`` and ``step(key, ...)`` its
non-resetting ``step_env(key, ...)``, with the same keys, so that
``TimeLimit(JaxMARLEnv(name)).step(key, ...)`` is JaxMARL's auto-resetting
``env.step(key, ...)`` key for key (:meth:`envs_jax.base.TimeLimit._generic_step`
splits the key as JaxMARL's ``step`` does).  What the protocol
(:mod:`envs_jax.protocol`) wants differently:

- observations, rewards and available actions are arrays over the agent axis
  (the environment's own agent order ``env.agents``), observations flattened
  and zero-padded to ``max_obs_dim``; SMAX's ``world_state`` entry is not an
  agent and is left out;
- ``done`` is the *terminal* flag, the same for every agent.  JaxMARL's
  ``dones["__all__"]`` counts the time limit as done too, the protocol keeps
  it apart (a truncation, bootstrapped).  MPE episodes only end at the time
  limit (``done`` is always False, ``ends_early`` False); SMAX's terminal is
  computed from the state (all allies dead or all enemies dead, SMAX's
  ``is_terminal`` without its time limit); any other environment's terminal
  is ``dones["__all__"] & (t < max_steps)``: a done at or after the
  time-limit step counts as a truncation there;
- the time limit is ``params.max_steps``, applied by
  :class:`envs_jax.base.TimeLimit`.

The time limit.  ``max_steps`` (when given, else the environment's own
``max_steps`` attribute, else 25) is ``default_params.max_steps`` and is
passed to the JaxMARL constructor where it takes a ``max_steps`` keyword, so
that JaxMARL's own time limit is the trainer's.  JaxMARL's MPE and SMAX
decide ``done`` from the step counter *before* its increment (``done =
state.step >= max_steps``), so their episodes last ``max_steps + 1`` steps:
for these two families the constructor gets ``max_steps - 1``
(``jaxmarl_env.max_steps`` is one less than ``default_params.max_steps``) and
their episodes last exactly ``max_steps`` steps, as ours do.  For any other
environment the value is passed as it is.  Only for MPE and SMAX does the
trainer's ``default_params.replace(max_steps=...)`` fully take the place of
the constructor's value (their time limit enters nothing but ``done``); for
other environments give the same value to the constructor.

Worth knowing about JaxMARL: MPE's ``step_env`` draws its noise from the key,
but the noise scales are 0 by default, so its steps do not depend on the key
(resets do).  A dead SMAX unit has one available action, "stop" (index 4).
The agents of ``MPE_simple_speaker_listener_v4`` have 3 and 5 actions, of
``MPE_simple_reference_v3`` 50 (5 moves x 10 words).

Multi-agent brax (``ant_4x2``, ``halfcheetah_6x1``, ``walker2d_2x3``,
``hopper_3x1``, ``humanoid_9|8``; JaxMARL's ``mabrax``, on brax): continuous
actions (``continuous_actions``, ``action_dims`` from the ``Box(-1, 1)``
spaces; actions float32 ``[A, max(action_dims)]``, agent ``i`` given its
first ``action_dims[i]``), the team reward for every agent, ``done`` the
task's termination (the ant and walker fall; halfcheetah never ends, so
``ends_early`` is False for it).  It is built with ``auto_reset=False`` (with
brax's auto-reset, ``step_env`` would return the stored first observation at
an episode's end instead of the true last one) and ``episode_length=None``
(no brax time limit: :class:`~envs_jax.base.TimeLimit` applies ``max_steps``,
default 1,000, brax's), so neither may be given.  brax 0.14.2 needs mujoco
3.x (it reads ``MjModel.geom_solmix``, which mujoco 4 removed): with mujoco 4
installed these names are refused in one line naming the pin (``pip install
-e '.[mabrax]'``: mujoco and mujoco-mjx 3.17.0).  JaxMARL's observation
mapping of ``halfcheetah_6x1`` reads one slot late past index 0 (its indices
fit an observation with the x position, which brax drops); it is used as
JaxMARL has it.

Errors are one-line ``ValueError``: jaxmarl not installed, an unknown name,
bad keyword arguments (also unknown ones, which JaxMARL's MPE constructors
would silently ignore), an unknown SMAX map, action spaces that are neither
all Discrete nor all ``Box(-1, 1)``, MA-brax on mujoco 4.
"""
from __future__ import annotations

import inspect
import math
import re
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs_jax.base import check_count

SMAX_FAMILY = ("SMAX", "HeuristicEnemySMAX", "LearnedPolicyEnemySMAX")
MABRAX_FAMILY = ("ant_4x2", "halfcheetah_6x1", "hopper_3x1", "humanoid_9|8", "walker2d_2x3")
MABRAX_NEVER_ENDS = ("halfcheetah_6x1",)  # no termination in brax's task
MABRAX_MAX_STEPS = 1000  # brax's episode length, the default time limit of the MA-brax tasks
MABRAX_PIN = "pip install -e '.[mabrax]' (mujoco and mujoco-mjx 3.17.0)"
DEFAULT_MAX_STEPS = 25  # used when the environment has no max_steps of its own


@struct.dataclass
class JaxMARLParams:
    """Dynamic parameters: ``max_steps``, the time limit (applied by :class:`envs_jax.base.TimeLimit`)."""

    max_steps: int = DEFAULT_MAX_STEPS


@struct.dataclass
class JaxMARLState:
    """``inner``: the JaxMARL environment's state; ``t``: int32 steps of the running episode."""

    inner: Any
    t: jax.Array


def _line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


def _space(space) -> str:
    """``Box(low=0.0, high=1.0, shape=(5,))``: a space in words (JaxMARL's spaces have no repr)."""
    parts = []
    for field in ("low", "high"):
        value = getattr(space, field, None)
        if value is not None and np.ndim(value) == 0:
            parts.append(f"{field}={float(value)}")
    shape = getattr(space, "shape", None)
    if shape is not None:
        parts.append(f"shape={tuple(int(n) for n in np.atleast_1d(shape))}")
    return f"{type(space).__name__}({', '.join(parts)})" if parts else type(space).__name__


def _init_keywords(cls) -> set[str]:
    """The named keyword parameters of every ``__init__`` along ``cls``'s MRO."""
    names: set[str] = set()
    for c in cls.__mro__:
        init = c.__dict__.get("__init__")
        if init is None:
            continue
        try:
            params = inspect.signature(init).parameters.values()
        except (TypeError, ValueError):
            continue
        names.update(p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)
                     and p.name != "self")
    return names


def _mpe_unknown_keywords(env, kwargs) -> list[str]:
    """The keywords a JaxMARL MPE constructor would silently drop.

    MPE constructors pass ``**kwargs`` down to ``SimpleMPE.__init__``, which
    reads a fixed set of them (``"rad" in kwargs``, ...) and ignores the rest;
    that set is read from its source so that it follows JaxMARL's version.
    """
    from jaxmarl.environments.mpe.simple import SimpleMPE

    try:
        extra = set(re.findall(r"""["'](\w+)["']\s+in\s+kwargs""", inspect.getsource(SimpleMPE.__init__)))
    except (OSError, TypeError):  # no source: nothing to check against
        return []
    known = _init_keywords(type(env)) | extra
    return sorted(k for k in kwargs if k not in known)


class JaxMARLEnv:
    """A JaxMARL multi-agent environment with discrete actions, as a protocol environment.

    Args:
      name: a JaxMARL registered name (``jaxmarl.registration.registered_envs``).
      max_steps: the time limit (see the module docstring); ``None`` takes the
        environment's own ``max_steps``, or 25 where it has none.
      **kwargs: the JaxMARL constructor's keyword arguments.  For the SMAX
        family a string ``scenario="3m"`` names a map
        (``jaxmarl.environments.smax.map_name_to_scenario``).

    Attributes: ``name``, ``kwargs`` (as given), ``jaxmarl_env`` (the JaxMARL
    environment), ``agents`` (its agent order: the agent axis), ``n_agents``,
    ``obs_dims``, ``max_obs_dim``, ``n_actions``, ``default_params``,
    ``ends_early`` (False for MPE), ``has_avail_actions`` (the environment
    has ``get_avail_actions``, e.g. SMAX; only then is there an
    ``avail_actions(state)``), ``reports_win`` (SMAX: ``info["won"]``).
    """

    def __init__(self, name: str, max_steps: int | None = None, **kwargs):
        try:
            import jaxmarl
            from jaxmarl.environments.multi_agent_env import MultiAgentEnv
            from jaxmarl.environments.spaces import Box, Discrete
            from jaxmarl.registration import registered_envs
        except ImportError as e:
            raise ValueError(f"JaxMARL environments need jaxmarl, which is not importable ({_line(e)}); "
                             f"install it with pip install -e '.[jaxmarl]'") from None
        if name not in registered_envs:
            raise ValueError(f"unknown JaxMARL environment {name!r}; registered names: {', '.join(registered_envs)}")
        if max_steps is not None:
            try:
                max_steps = check_count("max_steps", max_steps)
            except ValueError as e:
                raise ValueError(f"JaxMARL environment {name}: {e}") from None
        self.name = name
        self.kwargs = dict(kwargs)
        kwargs = dict(kwargs)
        if name in MABRAX_FAMILY:
            kwargs = self._mabrax_kwargs(name, kwargs)
            if max_steps is None:
                max_steps = MABRAX_MAX_STEPS
        if name in SMAX_FAMILY and isinstance(kwargs.get("scenario"), str):
            from jaxmarl.environments.smax import map_name_to_scenario
            from jaxmarl.environments.smax.smax_env import MAP_NAME_TO_SCENARIO

            try:
                kwargs["scenario"] = map_name_to_scenario(kwargs["scenario"])
            except KeyError:
                raise ValueError(f"unknown SMAX map {kwargs['scenario']!r} for {name}; known maps: "
                                 f"{', '.join(MAP_NAME_TO_SCENARIO)}") from None

        env = self._build(jaxmarl, name, kwargs)
        from jaxmarl.environments.mpe.simple import SimpleMPE
        from jaxmarl.environments.smax.heuristic_enemy_smax_env import EnemySMAX
        from jaxmarl.environments.smax.smax_env import SMAX

        self._family = ("mpe" if isinstance(env, SimpleMPE) else "smax" if isinstance(env, (SMAX, EnemySMAX))
                        else "mabrax" if name in MABRAX_FAMILY else "")
        if self._family == "mpe":
            unknown = _mpe_unknown_keywords(env, kwargs)
            if unknown:
                raise ValueError(f"bad keyword arguments for JaxMARL environment {name}: unexpected keyword "
                                 f"argument(s) {', '.join(map(repr, unknown))} (JaxMARL's MPE would ignore them)")
        self.continuous_actions = self._check_actions(env, Discrete, Box)

        own = getattr(env, "max_steps", None)
        if max_steps is None:
            usable = isinstance(own, (int, np.integer)) and not isinstance(own, bool) and own >= 1
            max_steps = int(own) if usable else DEFAULT_MAX_STEPS
        # MPE and SMAX end at step max_steps + 1 (done from the counter before its increment).
        inner_max = max_steps - 1 if self._family else max_steps
        if own is not None and own != inner_max:
            rebuilt = self._build(jaxmarl, name, {**kwargs, "max_steps": inner_max}, max_steps_optional=True)
            if rebuilt is not None and getattr(rebuilt, "max_steps", None) == inner_max:
                env = rebuilt  # else the constructor has no max_steps keyword: its own time limit stays
        self.jaxmarl_env = env

        self.agents = tuple(env.agents)
        self.n_agents = len(self.agents)
        self.obs_dims = tuple(self._obs_dim(env, a) for a in self.agents)
        self.max_obs_dim = max(self.obs_dims)
        if self.continuous_actions:
            self.action_dims = tuple(int(np.atleast_1d(env.action_space(a).shape)[0]) for a in self.agents)
        else:
            self.n_actions = tuple(int(env.action_space(a).n) for a in self.agents)
        self.default_params = JaxMARLParams(max_steps=int(max_steps))
        self.ends_early = self._family != "mpe" and name not in MABRAX_NEVER_ENDS
        self.has_avail_actions = getattr(type(env), "get_avail_actions", None) is not MultiAgentEnv.get_avail_actions
        self.reports_win = self._family == "smax"
        if self.has_avail_actions:  # otherwise absent, as the protocol's optional capability
            self.avail_actions = self._avail_actions

    def __repr__(self) -> str:
        args = "".join(f", {k}={v!r}" for k, v in self.kwargs.items())
        return f"JaxMARLEnv({self.name!r}, max_steps={self.default_params.max_steps}{args})"

    # ------------------------------------------------------------- building
    @staticmethod
    def _build(jaxmarl, name: str, kwargs: dict, max_steps_optional: bool = False):
        """``jaxmarl.make(name, **kwargs)``, its errors in one line.

        With ``max_steps_optional``, ``None`` where the constructor rejects
        the ``max_steps`` keyword.
        """
        try:
            return jaxmarl.make(name, **kwargs)
        except TypeError as e:  # an unknown keyword, a missing argument
            if max_steps_optional and "max_steps" in str(e):
                return None
            raise ValueError(f"bad keyword arguments for JaxMARL environment {name}: {_line(e)}") from None
        except (ValueError, AssertionError) as e:  # a bad value, or something JaxMARL lacks
            raise ValueError(f"JaxMARL environment {name} could not be built with keyword arguments "
                             f"{sorted(kwargs)}: {_line(e)}") from None
        except ImportError as e:
            raise ValueError(f"JaxMARL environment {name} needs a package that is not installed: {_line(e)}") from None
        except Exception as e:  # noqa: BLE001 - reported in one line
            raise ValueError(f"JaxMARL environment {name} could not be built: {type(e).__name__}: {_line(e)}") from None

    @staticmethod
    def _mabrax_kwargs(name: str, kwargs: dict) -> dict:
        """An MA-brax task's constructor keywords: no brax auto-reset, no brax time limit; mujoco 3 checked."""
        for key, why in (("auto_reset", "the trainer resets episodes itself (brax's auto-reset would hide the "
                                        "true last observation)"),
                         ("episode_length", "give the time limit as max_steps (the trainer's time limit)")):
            if key in kwargs:
                raise ValueError(f"JaxMARL environment {name}: {key} cannot be given: {why}")
        try:
            import mujoco
        except ImportError as e:
            raise ValueError(f"JaxMARL environment {name} needs brax and mujoco ({_line(e)}): {MABRAX_PIN}") from None
        if int(str(mujoco.__version__).split(".")[0]) >= 4:
            raise ValueError(f"JaxMARL environment {name} needs mujoco 3.x, found {mujoco.__version__} (brax 0.14.2 "
                             f"reads MjModel.geom_solmix, which mujoco 4 removed): {MABRAX_PIN}")
        return {**kwargs, "auto_reset": False, "episode_length": None}

    def _check_actions(self, env, Discrete, Box) -> bool:
        """Whether the actions are continuous: all ``Discrete`` (False) or all ``Box(-1, 1)`` vectors (True);
        anything else is a one-line error."""
        spaces = [(a, env.action_space(a)) for a in env.agents]
        if all(isinstance(space, Discrete) for _, space in spaces):
            return False
        for a, space in spaces:
            if not isinstance(space, Box):
                kind = "mixed discrete and continuous" if isinstance(space, Discrete) else "non-Discrete"
                if any(isinstance(s, Box) for _, s in spaces) and isinstance(space, Discrete):
                    raise ValueError(f"{self.name} has {kind} actions (agent {a}: {_space(space)}); the methods "
                                     f"here need all agents' actions discrete, or all continuous in [-1, 1]")
                raise ValueError(f"{self.name} has {kind} actions (agent {a}: {_space(space)}); "
                                 f"the methods here need discrete actions, or continuous ones in [-1, 1]")
            low, high = np.asarray(space.low, np.float64), np.asarray(space.high, np.float64)
            if len(np.atleast_1d(space.shape)) != 1 or not (np.all(low == -1.0) and np.all(high == 1.0)):
                raise ValueError(f"{self.name} has continuous actions outside [-1, 1] (agent {a}: {_space(space)}); "
                                 f"the methods here emit action vectors in [-1, 1]")
        return True

    def _obs_dim(self, env, agent) -> int:
        shape = getattr(env.observation_space(agent), "shape", None)
        if shape is None:
            raise ValueError(f"{self.name}: agent {agent}'s observation space "
                             f"{_space(env.observation_space(agent))} has no shape")
        return int(math.prod(int(n) for n in np.atleast_1d(shape)))  # some spaces give a bare int

    # ------------------------------------------------------------ the protocol
    def _params(self, params):
        return self.default_params if params is None else params

    def _stack_obs(self, obs: dict) -> jax.Array:
        width = self.max_obs_dim
        rows = [jnp.asarray(obs[a], jnp.float32).reshape(-1) for a in self.agents]
        return jnp.stack([jnp.pad(r, (0, width - r.shape[0])) if r.shape[0] < width else r for r in rows])

    def _stack(self, values: dict, dtype) -> jax.Array:
        return jnp.stack([jnp.asarray(values[a], dtype) for a in self.agents])

    def reset(self, key: jax.Array, params: JaxMARLParams | None = None):
        """``(obs [A, max_obs_dim] float32, state)``: JaxMARL's ``reset(key)``, same key."""
        obs, inner = self.jaxmarl_env.reset(key)
        return self._stack_obs(obs), JaxMARLState(inner=inner, t=jnp.zeros((), jnp.int32))

    def step(self, key: jax.Array, state: JaxMARLState, actions: jax.Array, params: JaxMARLParams | None = None):
        """``(obs, state, reward [A], done [A], info)``: JaxMARL's ``step_env(key, ...)``, never resetting."""
        params = self._params(params)
        if self.continuous_actions:  # [A, max(action_dims)]: agent i's own entries
            width = max(self.action_dims)
            if not jnp.issubdtype(jnp.asarray(actions).dtype, jnp.floating) or jnp.shape(actions) != (self.n_agents,
                                                                                                      width):
                raise ValueError(f"{self.name} takes float action vectors [{self.n_agents}, {width}], got "
                                 f"{jnp.asarray(actions).dtype}{list(jnp.shape(actions))}")
            actions = jnp.asarray(actions, jnp.float32)
            per_agent = {a: actions[i, :d] for i, (a, d) in enumerate(zip(self.agents, self.action_dims))}
        else:
            actions = jnp.asarray(actions, jnp.int32)
            per_agent = {a: actions[i] for i, a in enumerate(self.agents)}
        obs, inner, rewards, dones, jm_info = self.jaxmarl_env.step_env(key, state.inner, per_agent)
        t = state.t + 1
        info = self._info(jm_info)
        if self._family == "mpe":
            terminal = jnp.zeros((), bool)
        elif self._family == "smax":
            allies_dead, enemies_dead = self._smax_dead(inner)
            terminal = allies_dead | enemies_dead
            info["won"] = enemies_dead & ~allies_dead
        else:
            terminal = jnp.asarray(dones["__all__"], bool) & (t < params.max_steps)
        done = jnp.broadcast_to(terminal, (self.n_agents,))
        reward = self._stack(rewards, jnp.float32)
        return self._stack_obs(obs), JaxMARLState(inner=inner, t=t), reward, done, info

    def _smax_dead(self, inner):
        """(all allies dead, all enemies dead) of a SMAX (or enemy-policy SMAX) state."""
        smax_state = inner.state if hasattr(inner, "enemy_policy_state") else inner
        n = self.jaxmarl_env.num_allies
        alive = smax_state.unit_alive
        return ~jnp.any(alive[:n]), ~jnp.any(alive[n:])

    def _info(self, jm_info: dict) -> dict:
        """JaxMARL's info with static shapes: per-agent dicts become ``[A, ...]`` arrays, other dicts are dropped."""
        info = {}
        for k, v in dict(jm_info).items():
            if isinstance(v, dict):
                if set(self.agents) <= set(v):
                    rows = [jnp.asarray(v[a]) for a in self.agents]
                    if len({(r.shape, r.dtype) for r in rows}) == 1:
                        info[k] = jnp.stack(rows)
                continue
            try:
                info[k] = jnp.asarray(v)
            except TypeError:
                continue  # not an array: no place in a jitted step's outputs
        return info

    def _avail_actions(self, state: JaxMARLState) -> jax.Array:
        """``avail_actions(state)`` where ``has_avail_actions``: ``bool [A, max(n_actions)]``, JaxMARL's
        ``get_avail_actions``, False beyond each agent's count."""
        avail = self.jaxmarl_env.get_avail_actions(state.inner)
        width = max(self.n_actions)
        rows = []
        for a, n in zip(self.agents, self.n_actions):
            row = jnp.asarray(avail[a]).astype(bool).reshape(-1)[:n]
            rows.append(jnp.pad(row, (0, width - n), constant_values=False) if n < width else row)
        return jnp.stack(rows)
