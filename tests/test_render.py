"""Rendering: RGB frames of hand-built states and GIFs of rollouts."""
from __future__ import annotations

import chex
import numpy as np
import pytest
from PIL import Image

import envs_jax
from conftest import rollout_inputs, to_numpy
from envs_jax import CoopNavState, CTCState, RoverTowerState, TimeLimit, WorldParams
from envs_jax.render import render, unstack, write_gif

SIZE, EXTENT = 64, 1.2
# seaborn's default ("deep") palette, which the reference colours come from.
DEEP = np.array([(0.298, 0.447, 0.690), (0.867, 0.518, 0.322), (0.333, 0.659, 0.408),
                 (0.769, 0.306, 0.322), (0.506, 0.447, 0.702), (0.576, 0.471, 0.376)])
WHITE = [255, 255, 255]


def rgb(colour):
    return (np.clip(np.asarray(colour, np.float64), 0, 1) * 255).astype(np.uint8)


def pixel(img, x, y):
    """The pixel whose cell contains world point (x, y): +x right, +y up, [-1.2, 1.2]^2 in view."""
    size = img.shape[0]
    row = int((EXTENT - y) / (2 * EXTENT) * size)
    col = int((x + EXTENT) / (2 * EXTENT) * size)
    return img[row, col]


def random_state(env, seed=0):
    """A numpy state of the right shapes (render needs no device arrays)."""
    rng = np.random.default_rng(seed)
    if isinstance(env, envs_jax.CooperativeTreasureCollection):
        a, t = env.n_agents, env.n_treasures
        holding = np.full(a, -1)
        holding[0] = env.n_colours - 1
        return CTCState(p_pos=rng.uniform(-1, 1, (a + t, 2)), p_vel=np.zeros((a + t, 2)), t=np.int32(0),
                        holding=holding, treasure_colour=rng.integers(0, env.n_colours, t),
                        treasure_alive=np.arange(t) % 2 == 0)
    if isinstance(env, envs_jax.RoverTower):
        n = env.n_agents + env.n_landmarks
        return RoverTowerState(p_pos=rng.uniform(-1, 1, (n, 2)), p_vel=np.zeros((n, 2)), t=np.int32(0),
                               c=np.zeros((env.n_agents, 5)), tower_rover=rng.permutation(env.n_pairs),
                               tower_goal=rng.integers(0, env.n_landmarks, env.n_pairs))
    n = env.n_agents + env.n_landmarks
    return CoopNavState(p_pos=rng.uniform(-1, 1, (n, 2)), p_vel=np.zeros((n, 2)), t=np.int32(0))


@pytest.mark.parametrize("name, sizes", [
    ("ctc", {}), ("ctc", {"n_agents": 4}), ("ctc", {"n_agents": 8}), ("ctc", {"n_agents": 12}),
    ("rover_tower", {}), ("rover_tower", {"n_pairs": 2}), ("rover_tower", {"n_pairs": 6}),
    ("coop_nav", {}), ("coop_nav", {"n_agents": 5}),
])
def test_render_shape_and_dtype(name, sizes):
    env = envs_jax.make(name, **sizes)
    state = random_state(env)
    img = render(env, state)
    chex.assert_shape(img, (256, 256, 3))
    chex.assert_type(img, np.uint8)
    small = render(env, state, size=SIZE)
    chex.assert_shape(small, (SIZE, SIZE, 3))
    chex.assert_type(small, np.uint8)
    assert (img == 255).all(axis=-1).mean() > 0.5  # mostly white background
    assert not (img == 255).all()  # something is drawn
    # A TimeLimit-wrapped environment renders its inner state the same way.
    np.testing.assert_array_equal(render(TimeLimit(env), state, size=SIZE), small)


def test_render_coop_nav_positions_and_colours():
    env = envs_jax.make("coop_nav")
    pos = np.array([[0.0, 0.0], [0.6, 0.6], [-0.6, -0.6],      # agents (radius 0.15)
                    [0.6, -0.6], [-0.6, 0.6], [0.9, 0.0]])     # landmarks (radius 0.05)
    img = render(env, CoopNavState(p_pos=pos, p_vel=np.zeros((6, 2)), t=np.int32(0)), size=SIZE)
    agent, landmark = rgb([0.35, 0.35, 0.85]), rgb([0.25, 0.25, 0.25])
    for x, y in pos[:3]:
        np.testing.assert_array_equal(pixel(img, x, y), agent)
        np.testing.assert_array_equal(pixel(img, x + 0.07, y - 0.07), agent)  # inside the 0.15 radius
    for x, y in pos[3:]:
        np.testing.assert_array_equal(pixel(img, x, y), landmark)
    for x, y in [(-1.15, -1.15), (1.15, 1.15), (0.3, -0.3), (0.0, 1.0)]:
        np.testing.assert_array_equal(pixel(img, x, y), WHITE)


def test_render_ctc_colours_and_dead_treasures():
    env = envs_jax.make("ctc")
    agents = [[-0.8, 0.6], [-0.4, 0.6], [0.0, 0.6], [0.4, 0.6], [0.8, 0.6], [-0.8, 0.0], [-0.4, -0.6], [0.4, -0.6]]
    treasures = [[0.0, 0.0], [0.5, 0.0], [0.0, -0.3], [0.8, -0.9], [0.8, -0.3], [-0.999e3, -0.999e3]]
    state = CTCState(
        p_pos=np.array(agents + treasures), p_vel=np.zeros((14, 2)), t=np.int32(3),
        holding=np.array([1, -1, 0, -1, -1, -1, -1, -1]), treasure_colour=np.array([0, 1, 1, 0, 0, 1]),
        treasure_alive=np.array([True, True, False, True, True, False]),
    )
    img = render(env, state, size=128)  # pixels of 0.01875: the 0.025 treasures cover their centre pixel
    grey = rgb([0.85] * 3)
    np.testing.assert_array_equal(pixel(img, -0.8, 0.6), rgb(0.85 * DEEP[1]))  # holding colour 1
    np.testing.assert_array_equal(pixel(img, -0.4, 0.6), grey)                 # empty
    np.testing.assert_array_equal(pixel(img, 0.0, 0.6), rgb(0.85 * DEEP[0]))   # holding colour 0
    np.testing.assert_array_equal(pixel(img, -0.4, -0.6), rgb(0.35 * DEEP[0]))  # deposit of colour 0
    np.testing.assert_array_equal(pixel(img, 0.4, -0.6), rgb(0.35 * DEEP[1]))   # deposit of colour 1
    np.testing.assert_array_equal(pixel(img, 0.0, 0.0), rgb(DEEP[0]))            # treasure, colour 0
    np.testing.assert_array_equal(pixel(img, 0.5, 0.0), rgb(DEEP[1]))            # treasure, colour 1
    np.testing.assert_array_equal(pixel(img, 0.0, -0.3), WHITE)                  # dead: not drawn
    np.testing.assert_array_equal(pixel(img, 0.8, -0.3), rgb(DEEP[0]))


def test_render_rover_tower_colours():
    env = envs_jax.make("rover_tower")
    rovers = [[-0.6, 0.6], [0.0, 0.6], [0.6, 0.6], [0.0, 0.0]]
    towers = [[-0.6, -0.6], [0.0, -0.6], [0.6, -0.6], [-0.9, 0.0]]
    landmarks = [[-0.9, -0.9], [-0.3, -0.9], [0.3, -0.9], [0.9, -0.9], [0.6, 0.0], [0.9, 0.3]]
    state = RoverTowerState(
        p_pos=np.array(rovers + towers + landmarks), p_vel=np.zeros((14, 2)), t=np.int32(0), c=np.zeros((8, 5)),
        tower_rover=np.array([2, 0, 3, 1]), tower_goal=np.array([5, 1, 1, 4]),
    )
    img = render(env, state, size=SIZE)
    # A rover takes its goal landmark's colour + 0.25 (clipped).
    goal_of_rover = {2: 5, 0: 1, 3: 1, 1: 4}
    for r, (x, y) in enumerate(rovers):
        np.testing.assert_array_equal(pixel(img, x, y), rgb(DEEP[goal_of_rover[r]] + 0.25))
    for x, y in towers:
        np.testing.assert_array_equal(pixel(img, x, y), rgb([0.25] * 3))
    for l, (x, y) in enumerate(landmarks):
        np.testing.assert_array_equal(pixel(img, x, y), rgb(DEEP[l]))


def test_render_rejects_other_objects():
    state = random_state(envs_jax.make("coop_nav"))
    with pytest.raises(TypeError, match="object"):
        render(object(), state)


def test_unstack_and_write_gif_of_a_rollout(jitted, tmp_path):
    J = jitted("coop_nav")
    reset_keys, step_keys, actions = rollout_inputs(J.env.n_agents, seed=0)
    _, out = to_numpy(J.rollout(WorldParams(max_steps=25), reset_keys, step_keys, actions))
    states = out[6].env_state  # stacked [rollout, time] by vmap(scan)
    # unstack splits the leading (time) axis; `i` picks a rollout of a
    # time-major [time, rollout] stack (what scan(vmap(step)) gives).
    time_major = jax_tree_map(lambda x: np.swapaxes(x, 0, 1), states)
    frames_states = unstack(time_major, 3)
    assert len(frames_states) == 10
    chex.assert_shape(frames_states[0].p_pos, (6, 2))
    np.testing.assert_array_equal(frames_states[4].p_pos, states.p_pos[3, 4])
    frames = np.stack([render(J.env, s, size=48) for s in frames_states])
    chex.assert_shape(frames, (10, 48, 48, 3))
    chex.assert_type(frames, np.uint8)
    assert len({f.tobytes() for f in frames}) > 1  # the agents move
    single = unstack(jax_tree_map(lambda x: x[0], states))  # time-stacked, un-batched
    assert len(single) == 10
    np.testing.assert_array_equal(single[7].p_pos, states.p_pos[0, 7])

    path = write_gif(frames, tmp_path / "sub" / "episode.gif", fps=5)
    assert path == tmp_path / "sub" / "episode.gif" and path.is_file()
    with Image.open(path) as gif:
        assert gif.format == "GIF"
        assert gif.size == (48, 48)
        assert gif.n_frames == 10
        assert gif.is_animated
        gif.seek(9)
        np.asarray(gif.convert("RGB"))  # the last frame decodes
    with pytest.raises(ValueError):
        write_gif([], tmp_path / "empty.gif")


def jax_tree_map(f, tree):
    import jax

    return jax.tree.map(f, tree)
