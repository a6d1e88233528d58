"""Cooperative Navigation (``simple_spread`` of the authors' particle-env fork).

``n_agents`` agents must cover ``n_landmarks`` landmarks while avoiding each
other.  Agents have no accel (force ``= 5 * direction``) and no speed cap.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from envs_jax import core
from envs_jax.base import ParticleEnv, check_count, check_flag, check_positive, per_env

DIM_C = 2


@struct.dataclass
class CoopNavState:
    """State of Cooperative Navigation.

    Attributes:
      p_pos: ``[n_agents + n_landmarks, 2]`` positions, agents first.
      p_vel: same shape; landmarks never move.
      t: step within the episode.
    """

    p_pos: jax.Array
    p_vel: jax.Array
    t: jax.Array


@dataclasses.dataclass(frozen=True, eq=False)
class CooperativeNavigation(ParticleEnv):
    n_agents: int = 3
    n_landmarks: int | None = None  # default: one per agent
    agent_size: float = 0.15
    continuous: bool = False  # the fork's discrete_action=False: actions are 2-d forces
    name = "coop_nav"
    default_max_steps = 25

    def __post_init__(self):
        check_count("n_agents", self.n_agents, minimum=1)
        if self.n_landmarks is None:
            object.__setattr__(self, "n_landmarks", self.n_agents)
        check_count("n_landmarks", self.n_landmarks)
        check_positive("agent_size", self.agent_size)
        check_flag("continuous", self.continuous)
        n = self.n_agents
        table = core.make_entities(size=[self.agent_size] * n, mass=[1.0] * n, movable=[True] * n,
                                   collide=[True] * n)
        object.__setattr__(self, "agent_table", table)

    def __hash__(self):
        return hash((type(self), self.n_agents, self.n_landmarks, self.agent_size, self.continuous))

    def __eq__(self, other):
        return type(self) is type(other) and hash(self) == hash(other)

    @property
    def obs_dims(self) -> tuple[int, ...]:
        n = self.n_agents
        return (4 + 2 * self.n_landmarks + 2 * (n - 1) + DIM_C * (n - 1),) * n

    # Arrays carry ``nb`` trailing batch axes (``*b``); see envs_jax.core.
    def _reset_impl(self, key: jax.Array, params: core.WorldParams, nb: int):
        shape = (self.n_agents + self.n_landmarks, 2)
        pos = per_env(lambda k: core.uniform(k, shape, -1.0, 1.0), nb)(key)
        state = CoopNavState(p_pos=pos, p_vel=jnp.zeros_like(pos), t=jnp.zeros(pos.shape[2:], jnp.int32))
        return self._observe(state), state

    def _step_impl(self, key: jax.Array, state: CoopNavState, actions: jax.Array, params: core.WorldParams,
                   nb: int):
        del key  # deterministic
        self._check_actions(actions, nb)
        n = self.n_agents
        pos, vel = core.physics_step(state.p_pos[:n], state.p_vel[:n], actions, self.agent_table, n, params)
        state = state.replace(p_pos=jnp.concatenate([pos, state.p_pos[n:]], axis=0),
                              p_vel=jnp.concatenate([vel, state.p_vel[n:]], axis=0), t=state.t + 1)
        reward = self._reward(state)
        return self._observe(state), state, reward, jnp.zeros(reward.shape, bool), {}

    def _reward(self, state: CoopNavState) -> jax.Array:
        n = self.n_agents
        pa, pl = state.p_pos[:n], state.p_pos[n:]
        d_al = core.norm(pl[None] - pa[:, None], axis=2)  # [A, L]
        cover = -core.sum_axis(core.min_axis(d_al, axis=0), axis=0)
        d_aa = core.norm(pa[:, None] - pa[None], axis=2)
        # Every agent collides with itself (distance 0), as in the reference.
        hits = core.sum_axis((d_aa < 2 * self.agent_size).astype(jnp.int32), axis=1).astype(pa.dtype)
        return cover - hits

    def _observe(self, state: CoopNavState) -> jax.Array:
        n = self.n_agents
        batch = state.p_pos.shape[2:]
        pa, va, pl = state.p_pos[:n], state.p_vel[:n], state.p_pos[n:]
        rel_l = (pl[None] - pa[:, None]).reshape((n, -1) + batch)
        rel_o = core.off_diagonal(pa[None] - pa[:, None]).reshape((n, -1) + batch)  # p_j - p_i, j != i
        comm = jnp.zeros((n, DIM_C * (n - 1)) + batch, pa.dtype)
        return jnp.concatenate([va, pa, rel_l, rel_o, comm], axis=1)
