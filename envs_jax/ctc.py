"""Cooperative Treasure Collection (``fullobs_collect_treasure`` of the reference).

Collectors pick up treasures and bring them to the deposit of the treasure's
colour.  Agents ``0..C-1`` are collectors, ``C..C+D-1`` deposits (deposit
``d`` has colour ``d``); there is one treasure per collector and one colour
per deposit.  See ``shared/SPEC.md`` for the rules this file implements.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs_jax import core
from envs_jax.base import ParticleEnv, check_count, check_positive

PARKED = -999.0  # where a picked-up treasure waits for one step
TREASURE_BOUND = 0.95

PRESETS = {4: (3, 1), 8: (6, 2), 12: (9, 3)}  # n_agents -> (n_collectors, n_deposits)


@struct.dataclass
class CTCState:
    """State of Cooperative Treasure Collection.

    Attributes:
      p_pos: ``[n_agents + n_treasures, 2]`` positions: collectors, deposits,
        then treasures (dead treasures sit at ``(-999, -999)``).
      p_vel: ``[n_agents + n_treasures, 2]`` velocities (treasures: zero).
      t: step within the episode (0 after reset).
      holding: ``[n_agents]`` int, colour held by each collector, ``-1`` for
        none; always ``-1`` for deposits.
      treasure_colour: ``[n_treasures]`` int colour of every treasure.
      treasure_alive: ``[n_treasures]`` bool; a treasure picked up is dead
        until the next step's post-step hook respawns it.
    """

    p_pos: jax.Array
    p_vel: jax.Array
    t: jax.Array
    holding: jax.Array
    treasure_colour: jax.Array
    treasure_alive: jax.Array


@dataclasses.dataclass(frozen=True, eq=False)
class CooperativeTreasureCollection(ParticleEnv):
    """Cooperative Treasure Collection with ``n_collectors`` + ``n_deposits`` agents.

    ``n_visible`` other agents and treasures are observed, nearest first; a
    value larger than what exists shows everything there is.  The deposits'
    shaping (no collector holding their colour) averages the offsets to the
    ``n_visible`` nearest collectors; the reference fixes both at 7.
    """

    n_collectors: int = 6
    n_deposits: int = 2
    n_visible: int = 7
    collector_size: float = 0.05
    deposit_size: float = 0.075
    treasure_size: float = 0.025
    name = "ctc"
    default_max_steps = 100

    def __post_init__(self):
        check_count("n_collectors", self.n_collectors)
        check_count("n_deposits", self.n_deposits)
        check_count("n_visible", self.n_visible)
        for f in ("collector_size", "deposit_size", "treasure_size"):
            check_positive(f, getattr(self, f))
        c, d = self.n_collectors, self.n_deposits
        table = core.make_entities(
            size=[self.collector_size] * c + [self.deposit_size] * d,
            mass=[1.0] * c + [2.25] * d,
            movable=[True] * (c + d),
            collide=[True] * (c + d),
            accel=[1.5] * (c + d),
            max_speed=[1.0] * (c + d),
        )
        object.__setattr__(self, "agent_table", table)

    def __hash__(self):
        return hash((type(self), self.n_collectors, self.n_deposits, self.n_visible,
                     self.collector_size, self.deposit_size, self.treasure_size))

    def __eq__(self, other):
        return type(self) is type(other) and hash(self) == hash(other)

    # -- sizes ---------------------------------------------------------------
    @property
    def n_agents(self) -> int:
        return self.n_collectors + self.n_deposits

    @property
    def n_treasures(self) -> int:
        return self.n_collectors

    @property
    def n_colours(self) -> int:
        return self.n_deposits

    @property
    def n_visible_agents(self) -> int:
        return min(self.n_visible, self.n_agents - 1)

    @property
    def n_visible_treasures(self) -> int:
        return min(self.n_visible, self.n_treasures)

    @property
    def obs_dims(self) -> tuple[int, ...]:
        other = self.n_visible_agents * (4 + 2 * self.n_colours)
        treasure = self.n_visible_treasures * (2 + self.n_colours)
        collector = 4 + self.n_colours + other + treasure
        deposit = 4 + other + treasure
        return (collector,) * self.n_collectors + (deposit,) * self.n_deposits

    # -- dynamics ------------------------------------------------------------
    def reset(self, key: jax.Array, params: core.WorldParams | None = None):
        k_agent, k_treasure, k_colour = jax.random.split(key, 3)
        a, t = self.n_agents, self.n_treasures
        agent_pos = core.uniform(k_agent, (a, 2), -1.0, 1.0)
        treasure_pos = core.uniform(k_treasure, (t, 2), -TREASURE_BOUND, TREASURE_BOUND, agent_pos.dtype)
        state = CTCState(
            p_pos=jnp.concatenate([agent_pos, treasure_pos], axis=0),
            p_vel=jnp.zeros((a + t, 2), agent_pos.dtype),
            t=jnp.zeros((), jnp.int32),
            holding=jnp.full((a,), -1, jnp.int32),
            treasure_colour=jax.random.randint(k_colour, (t,), 0, self.n_colours, jnp.int32),
            treasure_alive=jnp.ones((t,), bool),
        )
        return self._observe(state, self._geometry(state)), state

    def step(self, key: jax.Array, state: CTCState, actions: jax.Array, params: core.WorldParams | None = None):
        params = self._params(params)
        a = self.n_agents
        pos, vel = core.physics_step(
            state.p_pos[:a], state.p_vel[:a], actions, self.agent_table, a, params
        )
        state = state.replace(
            p_pos=state.p_pos.at[:a].set(pos), p_vel=state.p_vel.at[:a].set(vel), t=state.t + 1
        )
        geo = self._geometry(state)
        obs = self._observe(state, geo)
        reward = self._reward(state, geo)
        state = self._post_step(key, state, geo)
        done = jnp.zeros((a,), bool)
        return obs, state, reward, done, {}

    def _geometry(self, state: CTCState) -> dict:
        """Distance tables of the current positions (the reference's cache)."""
        a = self.n_agents
        pa, pt = state.p_pos[:a], state.p_pos[a:]
        rel_agents = pa[None, :, :] - pa[:, None, :]  # [i, j] = p_j - p_i
        dist_agents = jnp.sqrt(jnp.sum(rel_agents * rel_agents, -1))
        rel_treasures = pt[None, :, :] - pa[:, None, :]  # [i, t] = p_t - p_i
        dist_treasures = jnp.sqrt(jnp.sum(rel_treasures * rel_treasures, -1))
        return dict(rel_agents=rel_agents, dist_agents=dist_agents,
                    rel_treasures=rel_treasures, dist_treasures=dist_treasures)

    def _observe(self, state: CTCState, geo: dict) -> jax.Array:
        c, d, nc = self.n_collectors, self.n_deposits, self.n_colours
        a = self.n_agents
        dtype = state.p_pos.dtype
        pa, va = state.p_pos[:a], state.p_vel[:a]
        held = jax.nn.one_hot(state.holding[:c], nc, dtype=dtype)  # -1 -> zeros
        # 4-vector shown to others: collector [0, held], deposit [own colour, 0].
        encoding = jnp.concatenate([
            jnp.concatenate([jnp.zeros((c, nc), dtype), held], axis=1),
            jnp.concatenate([jnp.eye(nc, dtype=dtype)[np.arange(d) % nc], jnp.zeros((d, nc), dtype)], axis=1),
        ], axis=0)
        # Features of every other agent j as seen by i, [A, A-1, F] (j != i, index order).
        per_j = jnp.concatenate([va, encoding], axis=-1)
        per_pair = jnp.concatenate(
            [geo["rel_agents"], jnp.broadcast_to(per_j[None], (a,) + per_j.shape)], axis=-1)
        feats_o = core.off_diagonal(per_pair)
        order = core.rank_by_distance(core.off_diagonal(geo["dist_agents"]))[:, : self.n_visible_agents]
        seen_o = jnp.sum(order[..., None] * feats_o[:, None, :, :], axis=2).reshape(a, -1)

        colour = jax.nn.one_hot(state.treasure_colour, nc, dtype=dtype)
        feats_t = jnp.concatenate(
            [geo["rel_treasures"], jnp.broadcast_to(colour, (a,) + colour.shape)], axis=-1
        )
        order_t = core.rank_by_distance(geo["dist_treasures"])[:, : self.n_visible_treasures]
        seen_t = jnp.sum(order_t[..., None] * feats_t[:, None, :, :], axis=2).reshape(a, -1)

        collector_obs = jnp.concatenate([pa[:c], va[:c], held, seen_o[:c], seen_t[:c]], axis=1)
        deposit_obs = jnp.concatenate([pa[c:], va[c:], seen_o[c:], seen_t[c:]], axis=1)
        return self._pad_obs([collector_obs, deposit_obs])

    def _collisions(self, geo: dict):
        c = self.n_collectors
        size = self.agent_table.size
        min_aa = size[:, None] + size[None, :]
        hit_aa = geo["dist_agents"] < jnp.asarray(min_aa, geo["dist_agents"].dtype)
        hit_ct = geo["dist_treasures"][:c] < (self.collector_size + self.treasure_size)
        return hit_aa, hit_ct

    def _reward(self, state: CTCState, geo: dict) -> jax.Array:
        c, d = self.n_collectors, self.n_deposits
        dtype = state.p_pos.dtype
        hit_aa, hit_ct = self._collisions(geo)
        holding = state.holding[:c]
        empty = holding < 0
        holds = holding[:, None] == np.arange(d)[None, :]  # [C, D]
        hit_cd = hit_aa[:c, c:]  # collector-deposit
        global_rew = 5.0 * jnp.sum(hit_ct & empty[:, None]) + 5.0 * jnp.sum(hit_cd & holds)
        global_rew = global_rew.astype(dtype)

        hit_cc = hit_aa[:c, :c] & ~np.eye(c, dtype=bool)
        dist_ct = geo["dist_treasures"][:c]
        dist_cd = geo["dist_agents"][:c, c:]
        to_treasure = jnp.min(dist_ct, axis=1)
        to_deposit = jnp.take_along_axis(dist_cd, jnp.maximum(holding, 0)[:, None], axis=1)[:, 0]
        shaping = jnp.where(empty, to_treasure, to_deposit)
        collector_rew = global_rew - 5.0 * jnp.sum(hit_cc, axis=1).astype(dtype) - 0.1 * shaping

        dist_dc = dist_cd.T  # [D, C]
        holder = holds.T  # [D, C]
        nearest_holder = jnp.min(jnp.where(holder, dist_dc, jnp.inf), axis=1)
        # Without a holder: norm of the mean offset to the nearest collectors.
        n_near = min(self.n_visible, c)
        order = core.rank_by_distance(dist_dc)[:, :n_near]  # [D, n_near, C]
        near = jnp.sum(order, axis=1)  # [D, C] 1 for the n_near nearest
        offsets = geo["rel_agents"][c:, :c]  # [D, C, 2] = p_c - p_d
        mean_offset = jnp.sum(near[..., None] * offsets, axis=1) / n_near
        spread = jnp.sqrt(jnp.sum(mean_offset * mean_offset, axis=-1))
        deposit_shaping = jnp.where(jnp.any(holder, axis=1), nearest_holder, spread)
        deposit_rew = global_rew - 0.1 * deposit_shaping
        return jnp.concatenate([collector_rew, deposit_rew])

    def _post_step(self, key: jax.Array, state: CTCState, geo: dict) -> CTCState:
        """Pick-ups, respawns and drops, in the reference's order."""
        c, a = self.n_collectors, self.n_agents
        k_pos, k_colour = jax.random.split(key)
        hit_aa, hit_ct = self._collisions(geo)
        dtype = state.p_pos.dtype
        holding = state.holding[:c]
        alive = state.treasure_alive
        pos_t = state.p_pos[a:]
        colour = state.treasure_colour
        respawn_pos = core.uniform(k_pos, pos_t.shape, -TREASURE_BOUND, TREASURE_BOUND, dtype)
        respawn_colour = jax.random.randint(k_colour, colour.shape, 0, self.n_colours, jnp.int32)
        new_alive, new_pos, new_colour = [], [], []
        for t in range(self.n_treasures):
            cand = hit_ct[:, t] & (holding < 0)
            picked = alive[t] & jnp.any(cand)
            first = jnp.argmax(cand)  # lowest index among candidates
            holding = jnp.where(picked & (np.arange(c) == first), colour[t], holding)
            new_alive.append(jnp.where(alive[t], ~picked, True))
            new_pos.append(jnp.where(alive[t], jnp.where(picked, jnp.full((2,), PARKED, dtype), pos_t[t]),
                                     respawn_pos[t]))
            new_colour.append(jnp.where(alive[t], colour[t], respawn_colour[t]))
        # Drops use the same (pre-hook) distances, including fresh pick-ups.
        at_deposit = jnp.take_along_axis(hit_aa[:c, c:], jnp.maximum(holding, 0)[:, None], axis=1)[:, 0]
        holding = jnp.where((holding >= 0) & at_deposit, -1, holding)
        return state.replace(
            p_pos=state.p_pos.at[a:].set(jnp.stack(new_pos)),
            holding=state.holding.at[:c].set(holding),
            treasure_colour=jnp.stack(new_colour),
            treasure_alive=jnp.stack(new_alive),
        )


def make_ctc(n_agents: int | None = None, **kwargs) -> CooperativeTreasureCollection:
    """CTC from a preset agent count (4, 8 or 12) or explicit sizes."""
    if n_agents is not None:
        if "n_collectors" in kwargs or "n_deposits" in kwargs:
            raise ValueError("give either n_agents (a preset) or n_collectors/n_deposits, not both")
        n_agents = check_count("n_agents", n_agents)  # 8.0 == 8 would pass the preset lookup
        if n_agents not in PRESETS:
            raise ValueError(f"n_agents must be one of the CTC presets {sorted(PRESETS)}, got {n_agents!r}")
        kwargs["n_collectors"], kwargs["n_deposits"] = PRESETS[n_agents]
    return CooperativeTreasureCollection(**kwargs)
