"""Rendering of scenario states to RGB frames and GIFs (outside ``jit``).

Colours follow the reference: CTC collectors grey (tinted 0.85 x the held
treasure's colour), deposits 0.35 x their colour, treasures by colour;
Rover-Tower towers dark grey, rovers their goal's colour + 0.25, landmarks by
colour; Cooperative Navigation agents blue, landmarks grey.  The palette is
seaborn's default ("deep"), which the reference uses.
"""
from __future__ import annotations


from pathlib import Path

import jax
import numpy as np

from envs_jax.coop_nav import CooperativeNavigation
from envs_jax.ctc import CooperativeTreasureCollection
from envs_jax.rover_tower import RoverTower

PALETTE = np.array([
    (0.298, 0.447, 0.690), (0.867, 0.518, 0.322), (0.333, 0.659, 0.408),
    (0.769, 0.306, 0.322), (0.506, 0.447, 0.702), (0.576, 0.471, 0.376),
    (0.855, 0.545, 0.765), (0.549, 0.549, 0.549), (0.800, 0.725, 0.455),
    (0.392, 0.710, 0.804),
])


def palette(n: int) -> np.ndarray:
    return PALETTE[np.arange(n) % len(PALETTE)]


def _circles(env, state):
    """``(positions, sizes, colours)`` of the entities to draw, in draw order."""
    pos = np.asarray(state.p_pos, dtype=np.float64)
    if isinstance(env, CooperativeTreasureCollection):
        c, d, a = env.n_collectors, env.n_deposits, env.n_agents
        colours = palette(env.n_colours)
        holding = np.asarray(state.holding)
        agent_col = [colours[h] * 0.85 if h >= 0 else np.full(3, 0.85) for h in holding[:c]]
        agent_col += [colours[i] * 0.35 for i in range(d)]
        alive = np.asarray(state.treasure_alive)
        tcol = colours[np.asarray(state.treasure_colour)]
        sizes = [env.collector_size] * c + [env.deposit_size] * d
        items = [(pos[a + t], env.treasure_size, tcol[t]) for t in range(env.n_treasures) if alive[t]]
        items += [(pos[i], sizes[i], agent_col[i]) for i in range(a)]
        return items
    if isinstance(env, RoverTower):
        p, n = env.n_pairs, env.n_agents
        lcol = palette(env.n_landmarks)
        rover_col = [np.full(3, 0.25)] * p
        for tower, (rover, goal) in enumerate(zip(np.asarray(state.tower_rover), np.asarray(state.tower_goal))):
            rover_col[rover] = np.clip(lcol[goal] + 0.25, 0, 1)
        items = [(pos[n + l], env.landmark_size, lcol[l]) for l in range(env.n_landmarks)]
        items += [(pos[n - p + i], env.agent_size, np.full(3, 0.25)) for i in range(p)]
        items += [(pos[i], env.agent_size, rover_col[i]) for i in range(p)]
        return items
    if isinstance(env, CooperativeNavigation):
        n = env.n_agents
        items = [(pos[n + l], 0.05, np.full(3, 0.25)) for l in range(env.n_landmarks)]
        items += [(pos[i], env.agent_size, np.array([0.35, 0.35, 0.85])) for i in range(n)]
        return items
    raise TypeError(f"cannot render environment of type {type(env).__name__}")


def render(env, state, size: int = 256, extent: float = 1.2) -> np.ndarray:
    """Draws one (un-batched) state as a ``[size, size, 3]`` uint8 image.

    The view spans ``[-extent, extent]^2`` with +y up, on a white background.
    """
    env = getattr(env, "env", env)  # unwrap TimeLimit
    state = getattr(state, "env_state", state)  # and its state
    img = np.ones((size, size, 3))
    coords = (np.arange(size) + 0.5) / size * 2 * extent - extent
    xs, ys = np.meshgrid(coords, coords[::-1])
    for centre, radius, colour in _circles(env, state):
        inside = (xs - centre[0]) ** 2 + (ys - centre[1]) ** 2 <= radius ** 2
        img[inside] = colour
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def write_gif(frames, path, fps: int = 10) -> Path:
    """Writes ``[T, H, W, 3]`` uint8 frames as an animated GIF; returns the path."""
    from PIL import Image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    images = [Image.fromarray(np.asarray(f)) for f in frames]
    if not images:
        raise ValueError("write_gif needs at least one frame")
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    return path


def unstack(states, i: int | None = None):
    """Splits a state stacked over time into a list of states.

    ``states`` has time as its leading axis (what ``lax.scan`` of a step
    returns); with ``i`` given, the second axis is the rollout (``scan`` over
    ``vmap``-ped steps) and rollout ``i`` is taken.
    """
    leaves = jax.tree.leaves(states)
    n = leaves[0].shape[0]
    return [jax.tree.map(lambda x: x[t] if i is None else x[t, i], states) for t in range(n)]
