"""Cooperative Treasure Collection (``fullobs_collect_treasure`` of the reference).

Collectors pick up treasures and bring them to the deposit of the treasure's
colour.  Agents ``0..C-1`` are collectors, ``C..C+D-1`` deposits (deposit
``d`` has colour ``d``); there is one treasure per collector and one colour
per deposit.  See ``docs/semantics.md`` for the rules this file implements.

Scaling (:data:`PRESETS`, ``make_ctc(n_agents)``): ``n`` agents are ``3n/4``
collectors and ``n/4`` deposits, the paper's ratio at 4, 8 and 12 agents
continued to 16 (12 + 4), 32 (24 + 8) and 64 (48 + 16); treasures = collectors,
colours = deposits.  Each agent observes its ``n_visible = 7`` nearest other
agents and treasures (the reference's 7), so the number of observed entities
stays bounded; the colour one-hots grow with the colours, which makes a
collector's observation ``46 + 22 n_colours`` wide once there are 7
treasures (134 at 16 agents, 222 at 32, 398 at 64): an agent's observation
grows linearly with the deposits, a transition's (all agents) about
quadratically with the agent count.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs_jax import core
from envs_jax.base import ParticleEnv, check_count, check_flag, check_positive, per_env

PARKED = -999.0  # where a picked-up treasure waits for one step
TREASURE_BOUND = 0.95
# Up to this many treasures the post-step hook's loop over treasures is
# unrolled (the presets up to 12 agents); above it the same
# operations run under ``lax.scan``.  The results are bit-identical either way
# (integer and select operations only); 48 unrolled treasures cost minutes of
# compile time.
UNROLL_TREASURES = 9

# n_agents -> (n_collectors, n_deposits): the paper's 3 collectors per deposit
# (4, 8, 12 agents) continued to the many-agent sizes 16, 32 and 64.
PRESETS = {n: (3 * n // 4, n // 4) for n in (4, 8, 12, 16, 32, 64)}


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
    continuous: bool = False  # the fork's discrete_action=False: actions are 2-d forces
    name = "ctc"
    default_max_steps = 100
    materialise_outputs = True  # see ParticleEnv: 1.2x faster at batch 8192

    def __post_init__(self):
        check_count("n_collectors", self.n_collectors)
        check_count("n_deposits", self.n_deposits)
        check_count("n_visible", self.n_visible)
        for f in ("collector_size", "deposit_size", "treasure_size"):
            check_positive(f, getattr(self, f))
        check_flag("continuous", self.continuous)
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
                     self.collector_size, self.deposit_size, self.treasure_size, self.continuous))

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
    # Arrays carry ``nb`` trailing batch axes (``*b``); see envs_jax.core.
    def _reset_draws(self, key: jax.Array):
        k_agent, k_treasure, k_colour = jax.random.split(key, 3)
        a, t = self.n_agents, self.n_treasures
        agent_pos = core.uniform(k_agent, (a, 2), -1.0, 1.0)
        treasure_pos = core.uniform(k_treasure, (t, 2), -TREASURE_BOUND, TREASURE_BOUND, agent_pos.dtype)
        colour = jax.random.randint(k_colour, (t,), 0, self.n_colours, jnp.int32)
        return agent_pos, treasure_pos, colour

    def _respawn_draws(self, key: jax.Array):
        """Fresh position and colour of every treasure (used where one respawns)."""
        # Two words per treasure: the coordinates take the top 23 bits of each
        # (core.uniform_from_bits), the colour the 18 low bits left over (bias
        # below 2**-18 relative for a handful of colours).
        bits = core.random_words(key, 2 * self.n_treasures).reshape(self.n_treasures, 2)
        pos = core.uniform_from_bits(bits, -TREASURE_BOUND, TREASURE_BOUND)
        low = bits & np.uint32(0x1FF)
        colour = ((low[:, 0] << np.uint32(9)) | low[:, 1]) % np.uint32(self.n_colours)
        return pos, colour.astype(jnp.int32)

    def _reset_impl(self, key: jax.Array, params: core.WorldParams, nb: int):
        agent_pos, treasure_pos, colour = per_env(self._reset_draws, nb)(key)
        batch = agent_pos.shape[2:]
        a, t = self.n_agents, self.n_treasures
        pos = jnp.concatenate([agent_pos, treasure_pos], axis=0)
        state = CTCState(
            p_pos=pos,
            p_vel=jnp.zeros_like(pos),
            t=jnp.zeros(batch, jnp.int32),
            holding=jnp.full((a,) + batch, -1, jnp.int32),
            treasure_colour=colour,
            treasure_alive=jnp.ones((t,) + batch, bool),
        )
        return self._observe(state, self._geometry(state)), state

    def _step_impl(self, key: jax.Array, state: CTCState, actions: jax.Array, params: core.WorldParams, nb: int):
        self._check_actions(actions, nb)
        a = self.n_agents
        pos, vel = core.physics_step(
            state.p_pos[:a], state.p_vel[:a], actions, self.agent_table, a, params
        )
        state = state.replace(
            p_pos=jnp.concatenate([pos, state.p_pos[a:]], axis=0),
            p_vel=jnp.concatenate([vel, state.p_vel[a:]], axis=0),
            t=state.t + 1,
        )
        geo = self._geometry(state)
        obs = self._observe(state, geo)
        reward = self._reward(state, geo)
        state = self._post_step(key, state, geo, nb)
        return obs, state, reward, jnp.zeros(reward.shape, bool), {}

    def _geometry(self, state: CTCState) -> dict:
        """Distance tables of the current positions (the reference's cache)."""
        a = self.n_agents
        pa, pt = state.p_pos[:a], state.p_pos[a:]
        rel_agents = pa[None] - pa[:, None]  # [i, j, 2] = p_j - p_i
        rel_treasures = pt[None] - pa[:, None]  # [i, t, 2] = p_t - p_i
        geo = dict(rel_agents=rel_agents, dist_agents=core.norm(rel_agents, axis=2),
                   rel_treasures=rel_treasures, dist_treasures=core.norm(rel_treasures, axis=2))
        geo["hit_aa"], geo["hit_ct"] = self._collisions(geo)
        return geo

    def _observe(self, state: CTCState, geo: dict) -> jax.Array:
        c, d, nc = self.n_collectors, self.n_deposits, self.n_colours
        a = self.n_agents
        dtype = state.p_pos.dtype
        nb = state.p_pos.ndim - 2
        batch = state.p_pos.shape[2:]
        pa, va = state.p_pos[:a], state.p_vel[:a]
        held = core.one_hot(state.holding[:c], nc, dtype)  # [C, nc]; -1 -> zeros
        # 4-vector shown to others: collector [0, held], deposit [own colour, 0].
        deposit_code = np.concatenate([np.eye(nc)[np.arange(d) % nc], np.zeros((d, nc))], axis=1)
        encoding = jnp.concatenate([
            jnp.concatenate([jnp.zeros_like(held), held], axis=1),
            jnp.broadcast_to(jnp.asarray(core.trail(deposit_code, nb), dtype), (d, 2 * nc) + batch),
        ], axis=0)
        # Every other agent j as seen by i: offset p_j - p_i, velocity and
        # encoding.  The rank owners are turned into agent indices and the rows
        # of j selected from the [A, F] table (no [A, A, F] table is built); the
        # offset is formed after the selection (p_j - p_i, as in the geometry).
        n_o, n_t = self.n_visible_agents, self.n_visible_treasures

        def seen(table, owner):  # [K, F, *b], [A, R, *b] -> [A, R * F, *b], offsets from p_i
            n_keep, width = owner.shape[1], table.shape[1]
            rows = core.take_rows(table, owner.reshape((a * n_keep,) + batch)).reshape((a, n_keep, width) + batch)
            origin = jnp.concatenate([pa, jnp.zeros((a, width - 2) + batch, dtype)], axis=1)  # x - 0 == x
            return (rows - origin[:, None]).reshape((a, -1) + batch)

        ranks = core.distance_ranks(core.off_diagonal(geo["dist_agents"]))
        owner = core.rank_owner(ranks, n_o)  # [A, R] among the others, index order
        owner = owner + (owner >= core.trail(np.arange(a), nb + 1)).astype(owner.dtype)  # agent index
        seen_o = seen(jnp.concatenate([pa, va, encoding], axis=1), owner)

        colour = core.one_hot(state.treasure_colour, nc, dtype)  # [T, nc]
        owner_t = core.rank_owner(core.distance_ranks(geo["dist_treasures"]), n_t)  # [A, R_t]
        seen_t = seen(jnp.concatenate([state.p_pos[a:], colour], axis=1), owner_t)

        collector_obs = jnp.concatenate([pa[:c], va[:c], held, seen_o[:c], seen_t[:c]], axis=1)
        deposit_obs = jnp.concatenate([pa[c:], va[c:], seen_o[c:], seen_t[c:]], axis=1)
        return self._pad_obs([collector_obs, deposit_obs])

    def _collisions(self, geo: dict):
        c = self.n_collectors
        nb = geo["dist_agents"].ndim - 2
        size = self.agent_table.size
        min_aa = core.trail(size[:, None] + size[None, :], nb)
        hit_aa = geo["dist_agents"] < jnp.asarray(min_aa, geo["dist_agents"].dtype)
        hit_ct = geo["dist_treasures"][:c] < (self.collector_size + self.treasure_size)
        return hit_aa, hit_ct

    def _reward(self, state: CTCState, geo: dict) -> jax.Array:
        c, d = self.n_collectors, self.n_deposits
        dtype = state.p_pos.dtype
        nb = state.p_pos.ndim - 2
        hit_aa, hit_ct = geo["hit_aa"], geo["hit_ct"]
        holding = state.holding[:c]
        empty = holding < 0
        holds = holding[:, None] == core.trail(np.arange(d), nb)  # [C, D]
        hit_cd = hit_aa[:c, c:]  # collector-deposit

        def count(x):  # [C, K, *b] bool -> [*b]
            return core.sum_axis(core.sum_axis(x.astype(jnp.int32), 1), 0)

        global_rew = 5.0 * count(hit_ct & empty[:, None]) + 5.0 * count(hit_cd & holds)
        global_rew = global_rew.astype(dtype)

        hit_cc = hit_aa[:c, :c] & core.trail(~np.eye(c, dtype=bool), nb)
        dist_ct = geo["dist_treasures"][:c]
        dist_cd = geo["dist_agents"][:c, c:]
        to_treasure = core.min_axis(dist_ct, axis=1)
        to_deposit = core.take_index(dist_cd, holding, axis=1)
        shaping = jnp.where(empty, to_treasure, to_deposit)
        n_hits = core.sum_axis(hit_cc.astype(jnp.int32), 1).astype(dtype)
        collector_rew = global_rew - 5.0 * n_hits - 0.1 * shaping

        dist_dc = jnp.swapaxes(dist_cd, 0, 1)  # [D, C]
        holder = jnp.swapaxes(holds, 0, 1)  # [D, C]
        nearest_holder = core.min_axis(jnp.where(holder, dist_dc, jnp.inf), axis=1)
        # Without a holder: norm of the mean offset to the nearest collectors.
        n_near = min(self.n_visible, c)
        near = core.distance_ranks(dist_dc) < n_near  # [D, C]
        offsets = geo["rel_agents"][c:, :c]
        mean_offset = core.sum_axis(jnp.where(near[:, :, None], offsets, 0.0), axis=1) / n_near
        spread = core.norm(mean_offset, axis=1)
        deposit_shaping = jnp.where(core.any_axis(holder, axis=1), nearest_holder, spread)
        deposit_rew = global_rew - 0.1 * deposit_shaping
        return jnp.concatenate([collector_rew, deposit_rew])

    def _post_step(self, key: jax.Array, state: CTCState, geo: dict, nb: int) -> CTCState:
        """Pick-ups, respawns and drops, in the reference's order."""
        c, a = self.n_collectors, self.n_agents
        hit_aa, hit_ct = geo["hit_aa"], geo["hit_ct"]
        dtype = state.p_pos.dtype
        holding = state.holding[:c]
        alive = state.treasure_alive
        pos_t = state.p_pos[a:]
        colour = state.treasure_colour
        respawn_pos, respawn_colour = per_env(self._respawn_draws, nb)(key)
        respawn_pos = respawn_pos.astype(dtype)
        earlier = core.trail(np.tri(c, k=-1, dtype=bool), nb)  # [i, j]: j < i

        def visit(holding, t_in):  # one treasure, in the reference's sequential order
            hit_t, alive_t, colour_t, pos_tt, respawn_pos_t, respawn_colour_t = t_in
            cand = hit_t & (holding < 0)  # [C]
            # (real reduces: they make XLA materialise each treasure's result
            # instead of re-deriving the whole chain inside every consumer)
            picked = alive_t & jnp.any(cand, axis=0)
            # the lowest-index candidate: no candidate before it
            first = cand & ~jnp.any(earlier & cand[None], axis=1)
            holding = jnp.where(picked & first, colour_t, holding)
            parked = jnp.where(picked[None], jnp.asarray(PARKED, dtype), pos_tt)
            return holding, (jnp.where(alive_t, ~picked, True), jnp.where(alive_t[None], parked, respawn_pos_t),
                             jnp.where(alive_t, colour_t, respawn_colour_t))

        per_treasure = (alive, colour, pos_t, respawn_pos, respawn_colour)
        if self.n_treasures <= UNROLL_TREASURES:  # unrolled: what XLA schedules best at the paper's sizes
            outs = []
            for t in range(self.n_treasures):
                holding, out = visit(holding, [hit_ct[:, t]] + [x[t] for x in per_treasure])
                outs.append(out)
            new_alive, new_pos, new_colour = (jnp.stack(o) for o in zip(*outs))
        else:  # the same operations under a scan: compile time stays flat in the treasure count
            holding, (new_alive, new_pos, new_colour) = jax.lax.scan(
                visit, holding, (jnp.moveaxis(hit_ct, 1, 0),) + per_treasure)
        # Drops use the same (pre-hook) distances, including fresh pick-ups.
        at_deposit = core.take_index(hit_aa[:c, c:], holding, axis=1)
        holding = jnp.where((holding >= 0) & at_deposit, -1, holding)
        return state.replace(
            p_pos=jnp.concatenate([state.p_pos[:a], new_pos], axis=0),
            holding=jnp.concatenate([holding, state.holding[c:]], axis=0),
            treasure_colour=new_colour,
            treasure_alive=new_alive,
        )


def make_ctc(n_agents: int | None = None, **kwargs) -> CooperativeTreasureCollection:
    """CTC from a preset agent count (4, 8, 12, 16, 32 or 64; see :data:`PRESETS`) or explicit sizes."""
    if n_agents is not None:
        if "n_collectors" in kwargs or "n_deposits" in kwargs:
            raise ValueError("give either n_agents (a preset) or n_collectors/n_deposits, not both")
        n_agents = check_count("n_agents", n_agents)  # 8.0 == 8 would pass the preset lookup
        if n_agents not in PRESETS:
            raise ValueError(f"n_agents must be one of the CTC presets {sorted(PRESETS)}, got {n_agents!r}")
        kwargs["n_collectors"], kwargs["n_deposits"] = PRESETS[n_agents]
    return CooperativeTreasureCollection(**kwargs)
