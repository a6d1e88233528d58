"""Particle-world physics as pure functions over arrays with a leading entity axis.

Semantics follow the authors' fork of the multi-agent particle environments
(see ``docs/semantics.md``): discrete one-hot actions or, in the fork's
continuous mode, a 2-d force vector, the double ``accel`` factor, soft pairwise contact forces, damping, speed caps and Euler
integration.

Layout: every array has its *leading* axes explicit (entity, coordinate,
feature) and may carry any number of *trailing* batch axes, written ``*b``
below: ``p_pos`` is ``[E, 2, *b]``.  A single environment has ``b = ()``
(the documented shapes, e.g. ``[E, 2]``).  The scenarios' ``vmap`` rule (see
:func:`envs_jax.base.vectorised`) runs the very same functions once with
the rollout axis trailing, so that the minor (contiguous) axis of every
array is the batch: on CPU that is what lets XLA fill the vector lanes
instead of working on rows of length 2.  For the same reason reductions over
the small entity axes are unrolled into elementwise operations
(:func:`sum_axis` and friends): XLA's CPU reduce over a non-minor axis runs
an order of magnitude slower.  These are static reductions over an array
axis, not per-agent code: every agent is still computed by the same array
operation.

Static entity properties (size, mass, ...) are plain numpy arrays held by the
scenario; they enter ``jit`` as constants.  The dtype of the computation is
that of the positions passed in, so enabling ``jax_enable_x64`` runs the
physics in float64.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.extend.random  # noqa: F401  (jax.extend.random.threefry_2x32)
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


# ------------------------------------------------------------ layout helpers
def trail(x, nb: int) -> np.ndarray:
    """A static array with ``nb`` trailing singleton axes, to broadcast against ``*b``."""
    x = np.asarray(x)
    return x.reshape(x.shape + (1,) * nb)


def sum_axis(x: jax.Array, axis: int) -> jax.Array:
    """``sum`` over a small static axis, unrolled (exact left-to-right order)."""
    parts = [jax.lax.index_in_dim(x, i, axis, keepdims=False) for i in range(x.shape[axis])]
    out = parts[0]
    for p in parts[1:]:
        out = out + p
    return out


def min_axis(x: jax.Array, axis: int) -> jax.Array:
    parts = [jax.lax.index_in_dim(x, i, axis, keepdims=False) for i in range(x.shape[axis])]
    out = parts[0]
    for p in parts[1:]:
        out = jnp.minimum(out, p)
    return out


def any_axis(x: jax.Array, axis: int) -> jax.Array:
    parts = [jax.lax.index_in_dim(x, i, axis, keepdims=False) for i in range(x.shape[axis])]
    out = parts[0]
    for p in parts[1:]:
        out = out | p
    return out


def norm(v: jax.Array, axis: int) -> jax.Array:
    """Euclidean norm over a coordinate axis of length 2."""
    x = jax.lax.index_in_dim(v, 0, axis, keepdims=False)
    y = jax.lax.index_in_dim(v, 1, axis, keepdims=False)
    return jnp.sqrt(x * x + y * y)


def one_hot(idx: jax.Array, n: int, dtype) -> jax.Array:
    """``[N, *b]`` integers -> ``[N, n, *b]`` one-hot (out of range, e.g. ``-1``: zeros)."""
    return (idx[:, None] == trail(np.arange(n), idx.ndim - 1)).astype(dtype)


def take_rows(x: jax.Array, idx: jax.Array) -> jax.Array:
    """``x[idx]`` along the leading axis with per-batch indices, by exact selection.

    Args:
      x: ``[N, *f, *b]``.
      idx: ``[M, *b]`` integers in ``0..N-1``.
    Returns:
      ``[M, *f, *b]``.
    """
    n_feat = x.ndim - idx.ndim
    m = idx.reshape(idx.shape[:1] + (1,) * n_feat + idx.shape[1:])
    out = jnp.zeros(idx.shape[:1] + x.shape[1:], x.dtype)
    for j in range(x.shape[0]):
        out = jnp.where(m == j, x[j][None], out)
    return out


def take_index(x: jax.Array, idx: jax.Array, axis: int = 1) -> jax.Array:
    """Entry ``idx`` of a small static ``axis`` (``idx`` has ``x``'s shape without it).

    An index out of range (e.g. ``-1``) gives entry 0, as a clamped gather would.
    """
    out = jax.lax.index_in_dim(x, 0, axis, keepdims=False)
    for j in range(1, x.shape[axis]):
        out = jnp.where(idx == j, jax.lax.index_in_dim(x, j, axis, keepdims=False), out)
    return out


# ------------------------------------------------------------------- physics
def move_direction(actions: jax.Array, dtype) -> jax.Array:
    """Movement direction ``u = (a[1] - a[2], a[3] - a[4])`` of integer actions.

    Args:
      actions: ``[A, *b]`` integers in ``0..4``.
    Returns:
      ``[A, 2, *b]`` direction with entries in ``{-1, 0, 1}``.
    """
    def is_(k):
        return (actions == k).astype(dtype)

    return jnp.stack([is_(1) - is_(2), is_(3) - is_(4)], axis=1)


def movement(actions: jax.Array, dtype) -> jax.Array:
    """Movement vector ``u`` ``[A, 2, *b]`` of the agents' actions, before the sensitivity.

    Integer actions ``[A, *b]`` in ``0..4`` (the fork's discrete mode) give
    :func:`move_direction`; float actions ``[A, D, *b]`` (its continuous
    mode, ``discrete_action=False``: ``u = a``, not clipped) give their first
    two entries.  The dtype is static, so the choice is made when tracing.
    """
    if jnp.issubdtype(actions.dtype, jnp.floating):
        return actions[:, :2].astype(dtype)
    return move_direction(actions, dtype)


def action_force(actions: jax.Array, table: EntityTable, n_agents: int, dtype) -> jax.Array:
    """Force of the agents' movement actions, ``[E, 2, *b]`` (zero for non-agents).

    The reference multiplies the movement vector ``u`` (:func:`movement`) by
    a sensitivity (the agent's accel, or 5 without one) and then the force by
    ``mass * accel`` (or ``mass``): with accel 1.5 the force is ``2.25 * mass
    * u``.
    """
    u = movement(actions, dtype)
    nb = u.ndim - 2
    accel = table.accel[:n_agents]
    has_accel = ~np.isnan(accel)
    sensitivity = np.where(has_accel, accel, DEFAULT_SENSITIVITY)
    gain = table.mass[:n_agents] * np.where(has_accel, accel, 1.0) * sensitivity
    gain = np.where(table.movable[:n_agents], gain, 0.0)
    force = u * jnp.asarray(trail(gain, nb)[:, None], dtype)
    pad = table.n - n_agents
    if not pad:
        return force
    return jnp.concatenate([force, jnp.zeros((pad,) + force.shape[1:], dtype)], axis=0)


def pairwise_offsets(p_pos: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Offset and distance tables of ``p_pos`` ``[E, 2, *b]``.

    Returns:
      ``delta[i, j] = p_i - p_j`` of shape ``[E, E, 2, *b]`` and its norm ``[E, E, *b]``.
    """
    delta = p_pos[:, None] - p_pos[None, :]
    return delta, norm(delta, axis=2)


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
    """Soft contact forces on every entity, ``[E, 2, *b]``.

    ``pen = k * logaddexp(0, -(dist - (s_i + s_j)) / k)`` and
    ``f_ij = contact_force * (p_i - p_j) / dist * pen``.  Only entities listed
    in ``collide_idx`` (default: those that collide) take part, which keeps the
    pairwise table small when most entities are ghosts.

    As in the reference, every interacting pair ``i < j`` is computed once
    (``f_ji = -f_ij``, exactly: the distance is symmetric) and each entity
    adds its pairs' forces in the order of the other entity's index.
    """
    if collide_idx is None:
        collide_idx = np.nonzero(table.collide)[0]
    collide_idx = np.asarray(collide_idx)
    dtype = p_pos.dtype
    nb = p_pos.ndim - 2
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
    gain = _contact_pairs(sub)  # [n, n]: on i from j
    n = len(collide_idx)
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n) if gain[i, j] or gain[j, i]]
    if not pairs:
        return out
    everyone = np.array_equal(collide_idx, np.arange(table.n))
    pos = p_pos if everyone else p_pos[collide_idx]
    first = jnp.stack([pos[i] for i, _ in pairs])  # [P, 2, *b]
    second = jnp.stack([pos[j] for _, j in pairs])
    delta = first - second
    dist = norm(delta, axis=1)  # [P, *b]
    min_dist = trail(np.array([sub.size[i] + sub.size[j] for i, j in pairs]), nb)
    k = params.contact_margin
    pen = jnp.logaddexp(0.0, -(dist - jnp.asarray(min_dist, dtype)) / k) * k
    f = params.contact_force * delta / dist[:, None] * pen[:, None]  # on the first of each pair
    rows = []
    for e in range(n):
        total = None
        for p_idx, (i, j) in enumerate(pairs):  # pairs are in (i, j) order: others ascend
            if e == i and gain[i, j]:
                term = f[p_idx] if gain[i, j] == 1.0 else f[p_idx] * jnp.asarray(gain[i, j], dtype)
            elif e == j and gain[j, i]:
                term = -f[p_idx] if gain[j, i] == 1.0 else f[p_idx] * jnp.asarray(-gain[j, i], dtype)
            else:
                continue
            total = term if total is None else total + term
        rows.append(jnp.zeros_like(pos[e]) if total is None else total)
    force = jnp.stack(rows)
    return force if everyone else out.at[collide_idx].set(force)


def integrate(
    p_pos: jax.Array, p_vel: jax.Array, force: jax.Array, table: EntityTable, params: WorldParams
) -> tuple[jax.Array, jax.Array]:
    """Damping, force, speed cap and position update for movable entities.

    ``v *= 1 - damping; v += F / m * dt``; a speed above ``max_speed`` is
    rescaled to it; ``p += v * dt``.  Immovable entities are left unchanged.
    Arrays are ``[E, 2, *b]``.
    """
    dtype = p_pos.dtype
    nb = p_pos.ndim - 2
    mass = jnp.asarray(trail(table.mass, nb)[:, None], dtype)
    vel = p_vel * (1 - params.damping)
    vel = vel + (force / mass) * params.dt
    if np.isfinite(table.max_speed[table.movable]).any():
        finite = np.isfinite(table.max_speed)
        max_speed = jnp.asarray(trail(np.where(finite, table.max_speed, 0.0), nb), dtype)
        speed = jnp.sqrt(jnp.square(vel[:, 0]) + jnp.square(vel[:, 1]))
        capped = trail(finite, nb) & (speed > max_speed)
        safe_speed = jnp.where(capped, speed, 1.0)
        vel = jnp.where(capped[:, None], vel / safe_speed[:, None] * max_speed[:, None], vel)
    movable = trail(table.movable, nb)[:, None]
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
      p_pos, p_vel: ``[E, 2, *b]``.
      actions: ``[n_agents, *b]`` integer movement actions, or ``[n_agents, D,
        *b]`` float ones (continuous mode; see :func:`movement`).
      move_mask: optional static ``[n_agents]`` bool, agents whose action is
        a movement (others, e.g. speaking towers, exert no force).
    Returns:
      New ``(p_pos, p_vel)``.
    """
    dtype = p_pos.dtype
    nb = p_pos.ndim - 2
    force = action_force(actions, table, n_agents, dtype)
    if move_mask is not None:
        mask = np.concatenate([np.asarray(move_mask, bool), np.zeros(table.n - n_agents, bool)])
        force = jnp.where(trail(mask, nb)[:, None], force, 0.0)
    force = force + contact_force(p_pos, table, params)
    return integrate(p_pos, p_vel, force, table, params)


def uniform(key: jax.Array, shape, low: float, high: float, dtype=None) -> jax.Array:
    """Uniform samples in ``[low, high)`` in the default float dtype."""
    dtype = dtype or jnp.zeros(()).dtype
    return jax.random.uniform(key, shape, dtype=dtype, minval=low, maxval=high)


def random_words(key: jax.Array, n: int) -> jax.Array:
    """``n`` random ``uint32`` words from one key.

    For a threefry key (raw ``uint32[2]`` or typed) these are the Threefry-2x32
    hash of the counters ``0..n-1``, two words per block: the construction of
    ``jax.random.bits`` without ``jax_threefry_partitionable``, at half the
    cost of the partitionable one (one block per word).  Other key types go
    through ``jax.random.bits``.
    """
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        if "threefry" not in str(jax.random.key_impl(key)):
            return jax.random.bits(key, (n,), jnp.uint32)
        data = jax.random.key_data(key)
    elif key.shape == (2,) and key.dtype == jnp.uint32:
        data = key
    else:
        return jax.random.bits(key, (n,), jnp.uint32)
    return jax.extend.random.threefry_2x32((data[0], data[1]), jnp.arange(n, dtype=jnp.uint32))


def uniform_from_bits(bits: jax.Array, low: float, high: float, dtype=None) -> jax.Array:
    """Uniform floats in ``[low, high)`` from ``uint32`` random bits (23-bit resolution).

    Lets one ``jax.random.bits`` call feed several draws (positions and
    colours), which costs a third of separate split/uniform/randint calls.
    """
    dtype = dtype or jnp.zeros(()).dtype
    mantissa = jax.lax.shift_right_logical(bits, np.uint32(9)) | np.uint32(0x3F800000)
    unit = jax.lax.bitcast_convert_type(mantissa, jnp.float32) - 1.0  # [0, 1)
    return (low + (high - low) * unit.astype(dtype)).astype(dtype)


def off_diagonal(x: jax.Array) -> jax.Array:
    """``[n, n, ...] -> [n, n - 1, ...]``: row ``i`` without its entry ``i``, order kept.

    Pure slicing and reshapes (no gather), which vectorises better than
    indexing with a table of "other" indices.
    """
    n = x.shape[0]
    rest = x.shape[2:]
    flat = x.reshape((n * n,) + rest)[1:]
    return flat.reshape((n - 1, n + 1) + rest)[:, :n].reshape((n, n - 1) + rest)


def distance_ranks(dist: jax.Array) -> jax.Array:
    """Nearest-first rank of every entity in its row, ties broken by index.

    Computed by pairwise comparison (no sort), which vectorises well for the
    handful of entities an agent sees.

    Args:
      dist: ``[N, K, *b]`` distances (row ``n`` ranks its ``K`` entities).
    Returns:
      ``[N, K, *b]`` int32: 0 for the nearest, ``K - 1`` for the farthest.
    """
    k = dist.shape[1]
    nb = dist.ndim - 2
    di = dist[:, :, None]  # [N, i, 1]
    dj = dist[:, None, :]  # [N, 1, j]
    # j comes before i when closer, or equally close with a lower index.
    lower = trail(np.arange(k)[None, :] < np.arange(k)[:, None], nb)
    before = (dj < di) | ((dj == di) & lower)
    # A real reduce, not an unrolled sum: XLA then materialises the ranks
    # instead of fusing (and so recomputing) them into every consumer.
    return jnp.sum(before.astype(jnp.int32), axis=2)


def rank_owner(ranks: jax.Array, n_keep: int) -> jax.Array:
    """Which entity of every row holds ranks ``0..n_keep-1``: ``[N, n_keep, *b]`` int32.

    ``ranks`` is ``[N, K, *b]`` from :func:`distance_ranks` (a permutation of
    ``0..K-1`` in every row).  Computed as a real reduce, so XLA materialises
    it once instead of fusing (and redoing) it in every selection.
    """
    nb = ranks.ndim - 2
    slots = trail(np.arange(n_keep), nb)  # [R, 1...]
    entity = trail(np.arange(ranks.shape[1]), nb + 1)  # [K, 1, 1...]
    return jnp.sum(jnp.where(ranks[:, :, None] == slots, entity, 0), axis=1)


def gather_by_rank(ranks: jax.Array, feats: jax.Array, n_keep: int) -> jax.Array:
    """The features of the ``n_keep`` nearest entities of every row, nearest first.

    Args:
      ranks: ``[N, K, *b]`` from :func:`distance_ranks`.
      feats: ``[N, K, F, *b]`` per-entity features.
    Returns:
      ``[N, n_keep, F, *b]``: row ``r`` holds the features of the entity of rank
      ``r`` (exact copies, selected, not multiplied).
    """
    owner = rank_owner(ranks, n_keep)[:, :, None]  # [N, R, 1, *b]
    out = jnp.zeros(feats.shape[:1] + (n_keep,) + feats.shape[2:], feats.dtype)
    for j in range(ranks.shape[1]):  # unrolled over the K entities of the row
        out = jnp.where(owner == j, feats[:, j][:, None], out)
    return out
