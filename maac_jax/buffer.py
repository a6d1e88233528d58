"""Replay buffer in pure JAX, part of the training state.

Layout.  Rollouts are synchronous with a fixed episode length ``T``, so the
buffer is a ring over *environment steps*, each holding ``R`` rollouts.  Every
observation is stored once: the next observation of step ``t`` is the
observation of step ``t + 1``, except at the last step of an episode (the
following observation belongs to the new episode), whose true next
observation goes to a small ring of final observations, one per episode.
With ``S`` steps of capacity the step ring has ``S + 1`` slots (the newest
step's successor slot holds its next observation).

Bytes per transition, ``A`` agents, padded observation size ``D``, float32:
``4 A D`` (observation, once) + ``4 A`` (reward) + ``A`` (int8 action; ``4 A U``
for continuous action vectors of size ``U``), plus ``4 A D / T`` for final
observations: 2,800 bytes for 8-agent CTC
(``D = 86``), i.e. 2.8 GB at 1e6 transitions, against 5.5 GB for the
reference's separate obs/next-obs arrays.

Observation dtype.  ``obs_dtype`` ``bfloat16`` or ``float16`` stores the
observations (and final observations) in 2 bytes instead of 4 and casts them
back to float32 when sampled: ``2 A D + 5 A`` bytes per transition, about
half.  The sampled observations then differ from the acted-on ones by the
dtype's rounding (relative ``2**-8`` for bfloat16, ``2**-11`` for float16;
float16 also overflows above 65504, which the environments' observations,
positions and one-hots, stay far from).  Rewards and statistics stay float32.

Indexing uses the global step counter ``t`` passed in by the caller, which is
the same for every seed, so under ``vmap`` over seeds the writes are plain
dynamic slices rather than scatters.

brax's ``UniformSamplingQueue`` stores whole transition pytrees (so both obs
and next obs) and keeps no reward statistics; this layout halves the memory
and maintains the statistics incrementally, hence a buffer of our own.

Reward standardisation uses the mean and (population) standard deviation of
all rewards in the buffer, per agent, maintained as running sums that add the
new step and subtract the step falling out of the window; the sums are
shifted by the first step's mean and Kahan-compensated so float32 keeps them
accurate over millions of updates.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct


class Batch(NamedTuple):
    """A sample of transitions.

    Attributes:
      obs: ``[B, A, D]``.
      action: ``[B, A]`` int, or ``[B, A, U]`` float32 action vectors (continuous actions).
      reward: ``[B, A]`` (already standardised when the config says so).
      next_obs: ``[B, A, D]``.
      terminal: ``[B]`` float, 1 where the episode ended in a terminal state at
        this step (no bootstrap); ``None`` for an environment that never ends
        early.
      avail / next_avail: ``[B, A, U]`` bool, the actions available on ``obs``
        and on ``next_obs``; ``None`` for an environment without availability.
      ended: ``[B]`` float, 1 where the episode ended at this step, terminal or
        by the time limit (with ``terminal``; what an on-policy return that
        must not run across episodes reads).
    """

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    terminal: jax.Array | None = None
    avail: jax.Array | None = None
    next_avail: jax.Array | None = None
    ended: jax.Array | None = None


OBS_DTYPES = ("float32", "bfloat16", "float16")
FIT_FRACTION = 0.8  # of the free memory a buffer may take


@struct.dataclass
class RewardStats:
    """Running per-agent sums of ``reward - shift`` (Kahan pairs)."""

    shift: jax.Array  # [A]
    s1: jax.Array
    s1_c: jax.Array
    s2: jax.Array
    s2_c: jax.Array


@struct.dataclass
class BufferState:
    """Ring buffer contents.

    Attributes:
      obs: ``[S + 1, R, A, D]`` observation acted on at each step slot.
      action: ``[S + 1, R, A]`` int8 actions, or ``[S + 1, R, A, U]`` float32
        action vectors (continuous actions, ``action_size = U``).
      reward: ``[S + 1, R, A]`` raw rewards.
      final_obs: ``[E, R, A, D]`` true next observation of each episode's
        last step, by episode number modulo ``E`` (``None`` with ``next_obs``).
      stats: running reward sums over the valid window.
      next_obs: ``[S + 1, R, A, D]`` the true next observation of every step,
        for an environment that ends early (episodes of any length); else
        ``None``.
      terminal / ended: ``[S + 1, R]`` bool, a terminal end, any end (terminal
        or time limit) at the step (with ``next_obs``).
      avail / next_avail: ``[S + 1, R, A, U]`` bool, available actions on the
        observation and on the next one (environments with availability).
    """

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    final_obs: jax.Array | None
    stats: RewardStats
    next_obs: jax.Array | None = None
    terminal: jax.Array | None = None
    avail: jax.Array | None = None
    next_avail: jax.Array | None = None
    ended: jax.Array | None = None


def _kahan_add(s, c, x):
    y = x - c
    t = s + y
    c = (t - s) - y
    return t, c


class ReplayBuffer:
    """Static description of a buffer; the contents are a :class:`BufferState`.

    Args:
      capacity_steps: environment steps held (``S``); transitions ``S * R``.
      n_rollouts, n_agents, obs_dim: sizes ``R``, ``A``, ``D``.
      episode_length: ``T``.
      obs_dtype: storage dtype of the observations (one of
        :data:`OBS_DTYPES`); sampled observations stored in two bytes come
        back as float32, wider ones as stored.
      ends_early: episodes may end before ``T`` (terminal steps), so rollouts
        reset at any step: every step stores its true next observation and a
        terminal flag (the reference's two-array layout) instead of the
        final-observation ring.
      n_avail: ``U`` when the environment reports available actions (each
        step stores the masks of its observation and of the next), else 0.
      action_size: ``U`` for continuous actions (each step stores float32
        action vectors ``[R, A, U]``, sampled as they are), else 0 (int8
        discrete actions, sampled as int32).
    """

    def __init__(self, capacity_steps: int, n_rollouts: int, n_agents: int, obs_dim: int, episode_length: int,
                 obs_dtype: str = "float32", ends_early: bool = False, n_avail: int = 0, action_size: int = 0):
        if capacity_steps < 2:
            raise ValueError(f"capacity_steps must be >= 2, got {capacity_steps}")
        if str(obs_dtype) not in OBS_DTYPES:
            raise ValueError(f"buffer obs_dtype must be one of {', '.join(OBS_DTYPES)}, got {obs_dtype!r}")
        self.obs_dtype = jnp.dtype(str(obs_dtype))
        self.steps = int(capacity_steps)
        self.slots = self.steps + 1
        self.n_rollouts = int(n_rollouts)
        self.n_agents = int(n_agents)
        self.obs_dim = int(obs_dim)
        self.episode_length = int(episode_length)
        self.ends_early = bool(ends_early)
        self.n_avail = int(n_avail)
        self.action_size = int(action_size)
        if self.action_size and self.n_avail:
            raise ValueError("ReplayBuffer: continuous actions (action_size) have no available-action masks")
        self.n_final = 0 if self.ends_early else self.steps // self.episode_length + 2

    @property
    def capacity(self) -> int:
        return self.steps * self.n_rollouts

    def nbytes(self) -> int:
        """Memory of one buffer state, in bytes."""
        r, a, d = self.n_rollouts, self.n_agents, self.obs_dim
        w = self.obs_dtype.itemsize
        per_slot = r * a * (w * d + 4 + (4 * self.action_size if self.action_size else 1))
        if self.ends_early:
            per_slot += r * a * w * d + 2 * r
        per_slot += 2 * r * a * self.n_avail
        return self.slots * per_slot + self.n_final * r * a * d * w

    def bytes_per_transition(self) -> float:
        return self.nbytes() / self.capacity

    def max_capacity_steps(self, nbytes: float) -> int:
        """The largest ``capacity_steps`` whose buffer takes at most ``nbytes`` (0 if not even 2 steps fit)."""
        def size(steps):
            return self.resized(steps).nbytes()

        if size(2) > nbytes:
            return 0
        lo, hi = 2, 4
        while size(hi) <= nbytes:  # nbytes grows with the steps
            lo, hi = hi, 2 * hi
        while hi - lo > 1:  # size(lo) <= nbytes < size(hi)
            mid = (lo + hi) // 2
            lo, hi = (mid, hi) if size(mid) <= nbytes else (lo, mid)
        return lo

    def resized(self, capacity_steps: int, obs_dtype: str | None = None) -> "ReplayBuffer":
        """The same layout with another capacity (and observation dtype)."""
        return ReplayBuffer(capacity_steps, self.n_rollouts, self.n_agents, self.obs_dim, self.episode_length,
                            obs_dtype or self.obs_dtype.name, self.ends_early, self.n_avail, self.action_size)

    def init(self, dtype=None) -> BufferState:
        """Empty contents; observations in ``dtype`` (default: the buffer's ``obs_dtype``)."""
        dtype = self.obs_dtype if dtype is None else dtype
        m, r, a, d = self.slots, self.n_rollouts, self.n_agents, self.obs_dim
        zeros_a = jnp.zeros((a,), jnp.float32)
        early, u = self.ends_early, self.n_avail
        return BufferState(
            obs=jnp.zeros((m, r, a, d), dtype),
            action=(jnp.zeros((m, r, a, self.action_size), jnp.float32) if self.action_size
                    else jnp.zeros((m, r, a), jnp.int8)),
            reward=jnp.zeros((m, r, a), jnp.float32),
            final_obs=None if early else jnp.zeros((self.n_final, r, a, d), dtype),
            stats=RewardStats(shift=zeros_a, s1=zeros_a, s1_c=zeros_a, s2=zeros_a, s2_c=zeros_a),
            next_obs=jnp.zeros((m, r, a, d), dtype) if early else None,
            terminal=jnp.zeros((m, r), bool) if early else None,
            avail=jnp.zeros((m, r, a, u), bool) if u else None,
            next_avail=jnp.zeros((m, r, a, u), bool) if u else None,
            ended=jnp.zeros((m, r), bool) if early else None,
        )

    def size(self, t, start=0) -> jax.Array:
        """Transitions held after step ``t`` (0-based) was added.

        ``start`` is the first step this buffer holds (0 for a buffer filled
        from the beginning of the run; the resume step for a run resumed
        without its saved buffer).
        """
        return jnp.minimum(t + 1 - start, self.steps) * self.n_rollouts

    def add(self, state: BufferState, t, obs, action, reward, next_obs, start=0, terminal=None, avail=None,
            next_avail=None, ended=None) -> BufferState:
        """Adds step ``t``: ``obs``/``next_obs [R, A, D]``, ``action``/``reward [R, A]`` (continuous:
        ``action [R, A, U]``).

        ``next_obs`` must be the true next observation (not the reset one).
        ``terminal``/``ended [R]`` (an early-ending layout) and ``avail``/``next_avail
        [R, A, U]`` (a layout with availability) are required exactly when
        the layout stores them.
        """
        if self.ends_early != (terminal is not None) or self.ends_early != (ended is not None) \
                or bool(self.n_avail) != (avail is not None):
            raise ValueError("ReplayBuffer.add: terminal flags go with ends_early, avail masks with n_avail")
        t = jnp.asarray(t, jnp.int32)
        slot = t % self.slots
        nxt = (t + 1) % self.slots
        reward = reward.astype(jnp.float32)
        # Statistics: the step t - S leaves the window (its data sits in slot
        # t + 1, which step t + 1 overwrites).
        st = state.stats
        shift = jnp.where(t == start, jnp.mean(reward, axis=0), st.shift)
        leaving = jax.lax.dynamic_index_in_dim(state.reward, nxt, axis=0, keepdims=False)
        has_leaving = t - self.steps >= start
        x1 = jnp.sum(reward - shift, axis=0) - jnp.where(has_leaving, jnp.sum(leaving - shift, axis=0), 0.0)
        x2 = jnp.sum(jnp.square(reward - shift), axis=0) - jnp.where(
            has_leaving, jnp.sum(jnp.square(leaving - shift), axis=0), 0.0
        )
        s1, s1_c = _kahan_add(st.s1, st.s1_c, x1)
        s2, s2_c = _kahan_add(st.s2, st.s2_c, x2)

        def put(buf, x, i):
            return jax.lax.dynamic_update_index_in_dim(buf, x.astype(buf.dtype), i, axis=0)

        common = dict(action=put(state.action, action, slot), reward=put(state.reward, reward, slot),
                      stats=RewardStats(shift=shift, s1=s1, s1_c=s1_c, s2=s2, s2_c=s2_c))
        if self.n_avail:
            common.update(avail=put(state.avail, avail, slot), next_avail=put(state.next_avail, next_avail, slot))
        if self.ends_early:
            return BufferState(obs=put(state.obs, obs, slot), final_obs=None, next_obs=put(state.next_obs, next_obs, slot),
                               terminal=put(state.terminal, terminal, slot), ended=put(state.ended, ended, slot),
                               **common)
        obs_buf = put(state.obs, obs, slot)
        obs_buf = put(obs_buf, next_obs, nxt)  # overwritten by step t + 1's obs, equal unless an episode ended
        last = (t % self.episode_length) == self.episode_length - 1
        episode = (t // self.episode_length) % self.n_final
        final_now = jax.lax.dynamic_index_in_dim(state.final_obs, episode, axis=0, keepdims=False)
        final = put(state.final_obs, jnp.where(last, next_obs.astype(final_now.dtype), final_now), episode)
        return BufferState(obs=obs_buf, final_obs=final, **common)

    def _next_obs(self, state: BufferState, step, row=None):
        """The true next observation of ``step`` (of rollout ``row``, or of every rollout), as stored."""
        slot = step % self.slots
        if self.ends_early:
            return state.next_obs[slot] if row is None else state.next_obs[slot, row]
        nxt = (step + 1) % self.slots
        last = (step % self.episode_length) == self.episode_length - 1
        episode = (step // self.episode_length) % self.n_final
        final, following = ((state.final_obs[episode], state.obs[nxt]) if row is None
                            else (state.final_obs[episode, row], state.obs[nxt, row]))
        return jnp.where(last.reshape(last.shape + (1,) * (final.ndim - last.ndim)), final, following)

    def _actions(self, stored):
        """Sampled actions: int32 indices, or the stored float32 vectors."""
        return stored if self.action_size else stored.astype(jnp.int32)

    def _extras(self, state: BufferState, index):
        """The optional fields of a :class:`Batch` at ``index`` (a tuple of slot/row index arrays)."""
        out = {}
        if self.ends_early:
            out["terminal"] = state.terminal[index].astype(jnp.float32)
            out["ended"] = state.ended[index].astype(jnp.float32)
        if self.n_avail:
            out.update(avail=state.avail[index], next_avail=state.next_avail[index])
        return out

    def reward_mean_std(self, state: BufferState, t, start=0) -> tuple[jax.Array, jax.Array]:
        """Per-agent mean and population std of all rewards held after step ``t``."""
        n = self.size(t, start).astype(jnp.float32)
        st = state.stats
        m1 = st.s1 / n
        var = jnp.maximum(st.s2 / n - jnp.square(m1), 0.0)
        return st.shift + m1, jnp.sqrt(var)

    def sample(self, state: BufferState, key: jax.Array, t, batch_size: int, normalize: bool = True, start=0,
               shift: bool = True):
        """Uniform sample with replacement of ``batch_size`` transitions; with ``normalize`` the rewards are
        ``(r - mean) / std`` over the buffer's rewards per agent, or ``r / std`` without ``shift``.

        Returns a :class:`~maac_jax.losses.Batch` with leading axis ``B``.
        """
        t = jnp.asarray(t, jnp.int32)
        n_steps = jnp.minimum(t + 1 - start, self.steps)
        k_age, k_row = jax.random.split(key)
        age = jax.random.randint(k_age, (batch_size,), 0, n_steps)
        row = jax.random.randint(k_row, (batch_size,), 0, self.n_rollouts)
        step = t - age
        slot = step % self.slots
        obs = _widened(state.obs[slot, row])
        next_obs = _widened(self._next_obs(state, step, row))
        reward = state.reward[slot, row]
        if normalize:
            mean, std = self.reward_mean_std(state, t, start)
            reward = ((reward - mean) if shift else reward) / jnp.where(std > 0, std, 1.0)
        return Batch(obs=obs, action=self._actions(state.action[slot, row]), reward=reward, next_obs=next_obs,
                     **self._extras(state, (slot, row)))


    def last_steps(self, state: BufferState, t, n: int):
        """Steps ``t - n + 1 .. t`` of all rollouts in time order: a Batch with leading axes ``[n, R]``.

        Rewards are raw.  The caller must make sure the buffer holds them
        (``n`` at most the capacity in steps and the steps written).
        """
        if n > self.steps:
            raise ValueError(f"last_steps: {n} steps requested, the buffer holds {self.steps}")
        t = jnp.asarray(t, jnp.int32)
        step = t - n + 1 + jnp.arange(n, dtype=jnp.int32)
        slot = step % self.slots
        return Batch(obs=_widened(state.obs[slot]), action=self._actions(state.action[slot]),
                     reward=state.reward[slot], next_obs=_widened(self._next_obs(state, step)),
                     **self._extras(state, (slot,)))


def _widened(obs: jax.Array) -> jax.Array:
    """Observations stored in two bytes (bfloat16, float16) as float32; float32 (or, under x64, float64) as they are."""
    return obs.astype(jnp.float32) if obs.dtype.itemsize < 4 else obs


def available_memory_bytes() -> int | None:
    """Free memory of the default device (host RAM on CPU), or ``None`` if unknown."""
    dev = jax.local_devices()[0]
    if dev.platform != "cpu":
        try:
            stats = dev.memory_stats() or {}
            limit = stats.get("bytes_limit")
            if limit:
                return int(limit - stats.get("bytes_in_use", 0))
        except Exception:  # pragma: no cover - backend specific
            return None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:  # pragma: no cover
        return None
    return None


def check_fits(nbytes: int, what: str = "replay buffer", advice: str | None = None, free: int | None = None) -> None:
    """Raises ``ValueError`` when ``nbytes`` exceed 80 % of the free memory.

    ``advice`` ends the message (what to lower, by how much); ``free``
    overrides the measured free memory (tests).
    """
    free = available_memory_bytes() if free is None else free
    if free is not None and nbytes > FIT_FRACTION * free:
        raise ValueError(
            f"the {what} needs {nbytes / 2**30:.2f} GiB, more than {FIT_FRACTION:.0%} of the "
            f"{free / 2**30:.2f} GiB available; "
            + (advice or "lower buffer_size (or the number of seeds)")
        )


def check_buffer_fits(buffer: ReplayBuffer, n_seeds: int = 1, free: int | None = None) -> None:
    """:func:`check_fits` for ``n_seeds`` copies of ``buffer`` (a sweep's settings x seeds), the message
    saying how far to lower what.

    It names the largest ``buffer_size`` that fits with these rollouts and
    seeds, and the bfloat16 option when the buffer stores float32.
    """
    free = available_memory_bytes() if free is None else free
    nbytes = buffer.nbytes() * n_seeds
    if free is None or nbytes <= FIT_FRACTION * free:
        return
    steps = buffer.max_capacity_steps(FIT_FRACTION * free / n_seeds)
    r = buffer.n_rollouts
    if steps:
        advice = (f"lower buffer_size to at most {steps * r:,} ({steps} steps x {r} rollouts"
                  + (f", for {n_seeds} buffers" if n_seeds > 1 else "") + ")")
    else:
        advice = "even the smallest buffer does not fit: lower n_rollouts" + (" or the seeds" if n_seeds > 1 else "")
    advice += f"; {buffer.bytes_per_transition():,.0f} bytes per transition ({buffer.n_agents} agents x " \
              f"{buffer.obs_dim} observation values in {buffer.obs_dtype.name})"
    if buffer.obs_dtype.itemsize == 4:
        half = buffer.resized(buffer.steps, "bfloat16")
        fits = half.nbytes() * n_seeds <= FIT_FRACTION * free
        half_steps = half.max_capacity_steps(FIT_FRACTION * free / n_seeds)
        advice += f", or use --buffer-dtype bfloat16 ({half.nbytes() * n_seeds / 2**30:.2f} GiB" \
                  + (", fits)" if fits else f"; with it at most {half_steps * r:,} transitions)")
    check_fits(nbytes, f"replay buffer ({copies(n_seeds)} x {buffer.capacity:,} transitions)", advice, free)


def copies(n: int) -> str:
    """How many replay buffers a run holds, in words: one per seed, and in a sweep one per setting and seed."""
    return "1 buffer" if n == 1 else f"{n} buffers (one per seed, or per setting and seed in a sweep)"

