"""Rover-Tower (``multi_speaker_listener`` of the reference).

Rovers (agents ``0..P-1``) move but cannot see their goal; towers (agents
``P..2P-1``) are fixed, see their rover and its goal landmark, and speak one
of 5 symbols.  Tower ``i`` is paired with rover ``tower_rover[i]`` and guides
it to landmark ``tower_goal[i]``; both members of a pair share its reward.

Scaling: the many-agent sizes (8, 16, 32 pairs) keep the paper's 6
landmarks, whatever the number of pairs (``n_landmarks`` defaults to 6):
each pair's task (a tower guiding its rover, with 5 symbols, to one of 6
landmarks) stays the paper's, only the number of pairs, hence of agents to
attend over, grows.  Goals are drawn independently per tower, so pairs may
share a goal.  Observations grow linearly in the pairs (the one-hot of the
paired rover or tower): a rover's is ``n_pairs + 9`` wide, a tower's
``n_pairs + 4``; a transition (all ``2 n_pairs`` agents) grows
quadratically.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs_jax import core
from envs_jax.base import ParticleEnv, check_count, check_flag, check_positive, per_env

DIM_C = 5  # communication symbols


@struct.dataclass
class RoverTowerState:
    """State of Rover-Tower.

    Attributes:
      p_pos: ``[2 * n_pairs + n_landmarks, 2]`` positions: rovers, towers,
        landmarks.
      p_vel: same shape; only rovers ever move.
      t: step within the episode.
      c: ``[2 * n_pairs, 5]`` communication state: zeros for rovers, the
        one-hot of the symbol each tower sent this step (in continuous mode
        the 5-vector it sent, as the fork copies it).
      tower_rover: ``[n_pairs]`` int, the rover paired with each tower.
      tower_goal: ``[n_pairs]`` int, each tower's goal landmark.
    """

    p_pos: jax.Array
    p_vel: jax.Array
    t: jax.Array
    c: jax.Array
    tower_rover: jax.Array
    tower_goal: jax.Array


@dataclasses.dataclass(frozen=True, eq=False)
class RoverTower(ParticleEnv):
    n_pairs: int = 4
    n_landmarks: int = 6
    agent_size: float = 0.075
    landmark_size: float = 0.04
    continuous: bool = False  # the fork's discrete_action=False: rovers push a 2-d force, towers send a 5-vector
    name = "rover_tower"
    default_max_steps = 25

    def __post_init__(self):
        check_count("n_pairs", self.n_pairs)
        check_count("n_landmarks", self.n_landmarks)
        check_positive("agent_size", self.agent_size)
        check_positive("landmark_size", self.landmark_size)
        check_flag("continuous", self.continuous)
        p = self.n_pairs
        table = core.make_entities(
            size=[self.agent_size] * p,
            mass=[1.0] * p,
            movable=[True] * p,
            collide=[False] * p,
            accel=[1.5] * p,
            max_speed=[1.0] * p,
        )
        object.__setattr__(self, "rover_table", table)

    def __hash__(self):
        return hash((type(self), self.n_pairs, self.n_landmarks, self.agent_size, self.landmark_size,
                     self.continuous))

    def __eq__(self, other):
        return type(self) is type(other) and hash(self) == hash(other)

    @property
    def n_agents(self) -> int:
        return 2 * self.n_pairs

    @property
    def obs_dims(self) -> tuple[int, ...]:
        p = self.n_pairs
        return (p + DIM_C + 4,) * p + (p + 4,) * p

    def _action_dims(self) -> tuple[int, ...]:
        """Continuous mode: a rover's 2-d force, a tower's 5-d message (copied into its communication state)."""
        return (2,) * self.n_pairs + (DIM_C,) * self.n_pairs

    @property
    def goal_threshold(self) -> float:
        """Bound on the *squared* rover-goal distance for the +10 bonus."""
        return 1.5 * (self.agent_size + self.landmark_size)

    # Arrays carry ``nb`` trailing batch axes (``*b``); see envs_jax.core.
    def _reset_draws(self, key: jax.Array):
        k_perm, k_goal, k_pos = jax.random.split(key, 3)
        p = self.n_pairs
        pos = core.uniform(k_pos, (self.n_agents + self.n_landmarks, 2), -1.0, 1.0)
        tower_rover = jax.random.permutation(k_perm, p).astype(jnp.int32)
        tower_goal = jax.random.randint(k_goal, (p,), 0, self.n_landmarks, jnp.int32)
        return pos, tower_rover, tower_goal

    def _reset_impl(self, key: jax.Array, params: core.WorldParams, nb: int):
        pos, tower_rover, tower_goal = per_env(self._reset_draws, nb)(key)
        batch = pos.shape[2:]
        state = RoverTowerState(
            p_pos=pos,
            p_vel=jnp.zeros_like(pos),
            t=jnp.zeros(batch, jnp.int32),
            c=jnp.zeros((self.n_agents, DIM_C) + batch, pos.dtype),
            tower_rover=tower_rover,
            tower_goal=tower_goal,
        )
        return self._observe(state), state

    def _step_impl(self, key: jax.Array, state: RoverTowerState, actions: jax.Array, params: core.WorldParams,
                   nb: int):
        del key  # deterministic
        self._check_actions(actions, nb)
        p = self.n_pairs
        dtype = state.p_pos.dtype
        # Rovers have no contacts: action force and integration only.
        force = core.action_force(actions[:p], self.rover_table, p, dtype)
        pos, vel = core.integrate(state.p_pos[:p], state.p_vel[:p], force, self.rover_table, params)
        if jnp.issubdtype(actions.dtype, jnp.floating):  # continuous mode: the message as sent
            speech = actions[p:, :DIM_C].astype(dtype)
        else:
            speech = core.one_hot(actions[p:], DIM_C, dtype)
        state = state.replace(
            p_pos=jnp.concatenate([pos, state.p_pos[p:]], axis=0),
            p_vel=jnp.concatenate([vel, state.p_vel[p:]], axis=0),
            c=jnp.concatenate([state.c[:p], speech], axis=0),
            t=state.t + 1,
        )
        obs = self._observe(state)
        reward = self._reward(state)
        return obs, state, reward, jnp.zeros(reward.shape, bool), {}

    def _rover_tower(self, state: RoverTowerState) -> jax.Array:
        """``[n_pairs]`` tower index of every rover (inverse pairing)."""
        p = self.n_pairs
        nb = state.tower_rover.ndim - 1
        match = state.tower_rover[None, :] == core.trail(np.arange(p)[:, None], nb)  # [rover, tower]
        return core.sum_axis(jnp.where(match, core.trail(np.arange(p, dtype=np.int32)[None, :], nb), 0), axis=1)

    def _pair_reward(self, state: RoverTowerState) -> jax.Array:
        rover_pos = core.take_rows(state.p_pos[: self.n_pairs], state.tower_rover)
        goal_pos = core.take_rows(state.p_pos[self.n_agents:], state.tower_goal)
        delta = rover_pos - goal_pos
        dist2 = jnp.square(delta[:, 0]) + jnp.square(delta[:, 1])
        return -dist2 + jnp.where(dist2 < self.goal_threshold, 10.0, 0.0).astype(dist2.dtype)

    def _reward(self, state: RoverTowerState) -> jax.Array:
        pair = self._pair_reward(state)
        return jnp.concatenate([core.take_rows(pair, self._rover_tower(state)), pair])

    def _observe(self, state: RoverTowerState) -> jax.Array:
        p = self.n_pairs
        dtype = state.p_pos.dtype
        rover_tower = self._rover_tower(state)
        rover_obs = jnp.concatenate([
            core.one_hot(rover_tower, p, dtype),
            core.take_rows(state.c[p:], rover_tower),
            state.p_pos[:p],
            state.p_vel[:p],
        ], axis=1)
        tower_obs = jnp.concatenate([
            core.one_hot(state.tower_rover, p, dtype),
            core.take_rows(state.p_pos[:p], state.tower_rover),
            core.take_rows(state.p_pos[self.n_agents:], state.tower_goal),
        ], axis=1)
        return self._pad_obs([rover_obs, tower_obs])
