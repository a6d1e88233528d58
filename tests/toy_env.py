"""A small protocol environment with everything the paper's tasks lack (tests only).

Three agents walk on a ring of 6 cells; agent ``i`` has ``n_actions[i]``
actions (4, 3, 4: move by 0..n-1 cells), so the counts differ.  Action 0 is
always available; action ``k > 0`` is available when ``(pos + k) % 3 != 0``
(a state-dependent mask).  Each agent is rewarded 1 on cell 3.  The episode
ends early (terminal) when the positions sum to a multiple of 7 after at
least two steps; it is won when agent 0 then stands on cell 0.  Random
starting cells.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

import envs_jax

N_CELLS = 6


@struct.dataclass
class ToyParams:
    max_steps: int = 12


@struct.dataclass
class ToyState:
    pos: jax.Array
    t: jax.Array


class ToyEnv:
    n_agents = 3
    obs_dims = (4, 3, 4)
    max_obs_dim = 4
    n_actions = (4, 3, 4)
    ends_early = True
    has_avail_actions = True
    reports_win = True
    default_params = ToyParams()

    def _obs(self, state):
        pos = state.pos.astype(jnp.float32)
        feats = jnp.stack([pos / N_CELLS, jnp.full(3, state.t / 10.0), (pos == 3).astype(jnp.float32),
                           jnp.arange(3, dtype=jnp.float32)], axis=1)
        return feats * jnp.asarray(np.arange(4)[None, :] < np.asarray(self.obs_dims)[:, None], jnp.float32)

    def reset(self, key, params=None):
        state = ToyState(pos=jax.random.randint(key, (3,), 0, N_CELLS), t=jnp.zeros((), jnp.int32))
        return self._obs(state), state

    def avail_actions(self, state):
        k = jnp.arange(4)
        ok = ((state.pos[:, None] + k[None, :]) % 3 != 0) | (k[None, :] == 0)
        return ok & jnp.asarray(np.arange(4)[None, :] < np.asarray(self.n_actions)[:, None])

    def step(self, key, state, actions, params=None):
        pos = (state.pos + actions) % N_CELLS
        t = state.t + 1
        state = ToyState(pos=pos, t=t)
        reward = (pos == 3).astype(jnp.float32)
        terminal = (jnp.sum(pos) % 7 == 0) & (t >= 2)
        done = jnp.full((3,), terminal)
        return self._obs(state), state, reward, done, dict(won=terminal & (pos[0] == 0))


if not envs_jax.is_known("toy"):
    envs_jax.register("toy", ToyEnv)
