"""Particle-world physics as pure functions over arrays with a leading entity axis.

Semantics follow the authors' fork of the multi-agent particle environments
(see ``shared/SPEC.md``): discrete one-hot actions, the double ``accel``
factor, soft pairwise contact forces, damping, speed caps and Euler
integration.  Every function is shape-polymorphic in the number of entities
and is meant to be ``vmap``ped over rollouts.

Static entity properties (size, mass, ...) are plain numpy arrays held by the
scenario; they enter ``jit`` as constants.  The dtype of the computation is
that of the positions passed in, so enabling ``jax_enable_x64`` runs the
physics in float64.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

N_MOVE_ACTIONS = 5  # no-op, +x, -x, +y, -y (u = (a[1] - a[2], a[3] - a[4]))
DEFAULT_SENSITIVITY = 5.0  # used when an agent has no accel


@struct.dataclass
class WorldParams:
    """Dynamic physical constants of the particle world (reference defaults).

    Attributes:
      dt: integration step.
      damping: fraction of velocity removed each step.
      contact_force: stiffness of the soft contact.
      contact_margin: softness ``k`` of the contact penetration.
      max_steps: episode length used by the time-limit wrapper.
    """

    dt: float = 0.1
    damping: float = 0.25
    contact_force: float = 100.0
    contact_margin: float = 1e-3
    max_steps: int = 25


@dataclasses.dataclass(frozen=True)
class EntityTable:
    """Static properties of every entity, agents first (numpy, shape ``[E]``).

    ``accel`` is NaN for an entity without accel; ``max_speed`` is ``inf``
    for an entity without a speed cap.
    """

    size: np.ndarray
    mass: np.ndarray
    movable: np.ndarray
    collide: np.ndarray
    accel: np.ndarray
    max_speed: np.ndarray

    @property
    def n(self) -> int:
        return int(self.size.shape[0])

    def __hash__(self):  # numpy fields: hash by identity, scenarios are immutable
        return id(self)

    def __eq__(self, other):
        return self is other


def make_entities(
    size, mass, movable, collide, accel=None, max_speed=None
) -> EntityTable:
    """Builds an :class:`EntityTable` from per-entity sequences."""
    n = len(size)
    accel = np.full(n, np.nan) if accel is None else np.asarray(accel, dtype=np.float64)
    max_speed = (
        np.full(n, np.inf) if max_speed is None else np.asarray(max_speed, dtype=np.float64)
    )
    table = EntityTable(
        size=np.asarray(size, dtype=np.float64),
        mass=np.asarray(mass, dtype=np.float64),
        movable=np.asarray(movable, dtype=bool),
        collide=np.asarray(collide, dtype=bool),
        accel=accel,
        max_speed=max_speed,
    )
    for field in dataclasses.fields(table):
        arr = getattr(table, field.name)
        if arr.shape != (n,):
            raise ValueError(f"entity property {field.name!r} has shape {arr.shape}, expected ({n},)")
    return table


def move_direction(actions: jax.Array, dtype) -> jax.Array:
    """Movement direction ``u = (a[1] - a[2], a[3] - a[4])`` of integer actions.

    Args:
      actions: ``[A]`` integers in ``0..4``.
    Returns:
      ``[A, 2]`` direction with entries in ``{-1, 0, 1}``.
    """
    onehot = jax.nn.one_hot(actions, N_MOVE_ACTIONS, dtype=dtype)
    return jnp.stack([onehot[:, 1] - onehot[:, 2], onehot[:, 3] - onehot[:, 4]], axis=-1)


def action_force(actions: jax.Array, table: EntityTable, n_agents: int, dtype) -> jax.Array:
    """Force of the agents' movement actions, ``[E, 2]`` (zero for non-agents).

    The reference multiplies the direction by a sensitivity (the agent's accel,
    or 5 without one) and then the force by ``mass * accel`` (or ``mass``):
    with accel 1.5 the force is ``2.25 * mass * direction``.
    """
    accel = table.accel[:n_agents]
    has_accel = ~np.isnan(accel)
    sensitivity = np.where(has_accel, accel, DEFAULT_SENSITIVITY)
    gain = table.mass[:n_agents] * np.where(has_accel, accel, 1.0) * sensitivity
    gain = np.where(table.movable[:n_agents], gain, 0.0)
    force = move_direction(actions, dtype) * jnp.asarray(gain, dtype)[:, None]
    pad = table.n - n_agents
    return jnp.concatenate([force, jnp.zeros((pad, 2), dtype)], axis=0) if pad else force


def pairwise_offsets(p_pos: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Offset and distance tables.

    Returns:
      ``delta[i, j] = p_i - p_j`` of shape ``[E, E, 2]`` and its norm ``[E, E]``.
    """
    delta = p_pos[:, None, :] - p_pos[None, :, :]
    return delta, jnp.sqrt(jnp.sum(delta * delta, axis=-1))


def _contact_pairs(table: EntityTable) -> np.ndarray:
    """``[E, E]`` gain of the force exerted on ``i`` by ``j`` (0 when none).

    A pair interacts when both collide and at least one is movable.  When both
    are movable ``i`` gets ``(m_j / m_i) f_ij``; when only ``i`` is, ``f_ij``.
    """
    c, m, mv = table.collide, table.mass, table.movable
    pair = c[:, None] & c[None, :] & (mv[:, None] | mv[None, :])
    np.fill_diagonal(pair, False)
    both = mv[:, None] & mv[None, :]
    ratio = np.where(both, m[None, :] / m[:, None], 1.0)
    return np.where(pair & mv[:, None], ratio, 0.0)


def contact_force(
    p_pos: jax.Array, table: EntityTable, params: WorldParams, collide_idx: np.ndarray | None = None
) -> jax.Array:
    """Soft contact forces on every entity, ``[E, 2]``.

    ``pen = k * logaddexp(0, -(dist - (s_i + s_j)) / k)`` and
    ``f_ij = contact_force * (p_i - p_j) / dist * pen``.  Only entities listed
    in ``collide_idx`` (default: those that collide) take part, which keeps the
    pairwise table small when most entities are ghosts.
    """
    if collide_idx is None:
        collide_idx = np.nonzero(table.collide)[0]
    collide_idx = np.asarray(collide_idx)
    dtype = p_pos.dtype
    out = jnp.zeros_like(p_pos)
    if collide_idx.size < 2:
        return out
    sub = EntityTable(
        size=table.size[collide_idx],
        mass=table.mass[collide_idx],
        movable=table.movable[collide_idx],
        collide=table.collide[collide_idx],
        accel=table.accel[collide_idx],
        max_speed=table.max_speed[collide_idx],
    )
    gain = _contact_pairs(sub)
    if not gain.any():
        return out
    pos = p_pos[collide_idx]
    delta, dist = pairwise_offsets(pos)
    min_dist = sub.size[:, None] + sub.size[None, :]
    k = params.contact_margin
    # Self pairs have dist 0: give them a harmless distance, their gain is 0.
    eye = np.eye(len(collide_idx), dtype=bool)
    safe_dist = jnp.where(eye, jnp.ones_like(dist), dist)
    pen = jnp.logaddexp(0.0, -(safe_dist - jnp.asarray(min_dist, dtype)) / k) * k
    f = params.contact_force * delta / safe_dist[..., None] * pen[..., None]
    force = jnp.sum(jnp.asarray(gain, dtype)[..., None] * f, axis=1)
    return out.at[collide_idx].set(force)


def integrate(
    p_pos: jax.Array, p_vel: jax.Array, force: jax.Array, table: EntityTable, params: WorldParams
) -> tuple[jax.Array, jax.Array]:
    """Damping, force, speed cap and position update for movable entities.

    ``v *= 1 - damping; v += F / m * dt``; a speed above ``max_speed`` is
    rescaled to it; ``p += v * dt``.  Immovable entities are left unchanged.
    """
    dtype = p_pos.dtype
    mass = jnp.asarray(table.mass, dtype)[:, None]
    vel = p_vel * (1 - params.damping)
    vel = vel + (force / mass) * params.dt
    if np.isfinite(table.max_speed[table.movable]).any():
        max_speed = jnp.asarray(np.where(np.isfinite(table.max_speed), table.max_speed, 0.0), dtype)
        speed = jnp.sqrt(jnp.square(vel[:, 0]) + jnp.square(vel[:, 1]))
        capped = jnp.isfinite(jnp.asarray(table.max_speed)) & (speed > max_speed)
        safe_speed = jnp.where(capped, speed, 1.0)
        vel = jnp.where(capped[:, None], vel / safe_speed[:, None] * max_speed[:, None], vel)
    movable = jnp.asarray(table.movable)[:, None]
    vel = jnp.where(movable, vel, p_vel)
    pos = jnp.where(movable, p_pos + vel * params.dt, p_pos)
    return pos, vel


def physics_step(
    p_pos: jax.Array,
    p_vel: jax.Array,
    actions: jax.Array,
    table: EntityTable,
    n_agents: int,
    params: WorldParams,
    move_mask: np.ndarray | None = None,
) -> tuple[jax.Array, jax.Array]:
    """One world step: action forces, contact forces, integration.

    Args:
      p_pos, p_vel: ``[E, 2]``.
      actions: ``[n_agents]`` integer movement actions.
      move_mask: optional static ``[n_agents]`` bool, agents whose action is
        a movement (others, e.g. speaking towers, exert no force).
    Returns:
      New ``(p_pos, p_vel)``.
    """
    dtype = p_pos.dtype
    force = action_force(actions, table, n_agents, dtype)
    if move_mask is not None:
        mask = np.concatenate([np.asarray(move_mask, bool), np.zeros(table.n - n_agents, bool)])
        force = jnp.where(jnp.asarray(mask)[:, None], force, 0.0)
    force = force + contact_force(p_pos, table, params)
    return integrate(p_pos, p_vel, force, table, params)


def uniform(key: jax.Array, shape, low: float, high: float, dtype=None) -> jax.Array:
    """Uniform samples in ``[low, high)`` in the default float dtype."""
    dtype = dtype or jnp.zeros(()).dtype
    return jax.random.uniform(key, shape, dtype=dtype, minval=low, maxval=high)


def off_diagonal(x: jax.Array) -> jax.Array:
    """``[n, n, ...] -> [n, n - 1, ...]``: row ``i`` without its entry ``i``, order kept.

    Pure slicing and reshapes (no gather), which vectorises better than
    indexing with a table of "other" indices.
    """
    n = x.shape[0]
    rest = x.shape[2:]
    flat = x.reshape((n * n,) + rest)[1:]
    return flat.reshape((n - 1, n + 1) + rest)[:, :n].reshape((n, n - 1) + rest)


def rank_by_distance(dist: jax.Array) -> jax.Array:
    """Nearest-first order along the last axis, ties broken by index.

    Computed by pairwise comparison (no sort), which vectorises well for the
    handful of entities an agent sees.

    Args:
      dist: ``[..., K]`` distances.
    Returns:
      ``[..., K, K]`` permutation matrix ``P`` with ``P[..., r, j] = 1`` when
      entity ``j`` is the ``r``-th nearest; ``P @ x`` sorts ``x``.
    """
    k = dist.shape[-1]
    idx = np.arange(k)
    di = dist[..., :, None]
    dj = dist[..., None, :]
    # j comes before i when closer, or equally close with a lower index.
    before = (dj < di) | ((dj == di) & (idx[None, :] < idx[:, None]))
    rank = jnp.sum(before, axis=-1)  # [..., K] rank of entity i
    return (rank[..., None, :] == idx[:, None]).astype(dist.dtype)
