"""The continuous action mode (``make(name, continuous=True)``, the fork's ``discrete_action=False``).

Hand-worked numbers (rules: the fork's ``_set_action`` sets ``u = a[:2]``,
scales it by the sensitivity, ``accel`` or 5, and ``core.py`` makes the
force ``mass * accel * u``, or ``mass * u`` without an accel; nothing is
clipped; a speaking tower's message is copied into its communication state
as sent); the sizes and errors of the mode; the protocol check; and jit /
vmap of the step against a loop of jitted single-environment steps
(``TimeLimit(env).step`` with staggered auto-resets for Cooperative
Navigation, the plain step for Rover-Tower).
The same mode is run side by side with the fork itself in the opt-in
``test_reference_mpe.py``.

From rest one step gives ``v = 0.75 * 0 + F / m * dt`` and ``p += v * dt``
(dt 0.1): a CTC agent (accel 1.5) has ``F = 2.25 m u``, so ``v = 0.225 u``
whatever its mass; a Cooperative Navigation agent (no accel) has
``F = 5 u``, ``v = 0.5 u``.
"""
from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_jax
from conftest import f32, i32, to_numpy
from envs_jax import CoopNavState, CTCState, RoverTowerState, TimeLimit, TimeLimitState, WorldParams, core
from envs_jax.protocol import check_env

KEY = jax.random.PRNGKey(0)
NAMES = ["coop_nav", "ctc", "rover_tower"]


# ------------------------------------------------------------------ sizes, flags, errors
def test_action_dims_per_task_and_n_actions_only_in_discrete_mode():
    assert envs_jax.make("coop_nav", continuous=True).action_dims == (2,) * 3
    assert envs_jax.make("ctc", continuous=True).action_dims == (2,) * 8
    assert envs_jax.make("rover_tower", continuous=True).action_dims == (2,) * 4 + (5,) * 4
    assert envs_jax.make("ctc", n_agents=4, continuous=True).action_dims == (2,) * 4
    assert envs_jax.make("rover_tower", n_pairs=2, continuous=True).action_dims == (2, 2, 5, 5)
    assert envs_jax.make("coop_nav", n_agents=5, continuous=True).action_dims == (2,) * 5
    for name in NAMES:
        cont, disc = envs_jax.make(name, continuous=True), envs_jax.make(name)
        assert cont.continuous_actions and not disc.continuous_actions
        with pytest.raises(AttributeError, match="action_dims"):
            cont.n_actions
        with pytest.raises(AttributeError, match="n_actions"):
            disc.action_dims
        assert not hasattr(cont, "n_actions") and not hasattr(disc, "action_dims")
        assert disc.n_actions == (5,) * disc.n_agents
        # TimeLimit passes both through, errors included
        assert TimeLimit(cont).action_dims == cont.action_dims
        assert not hasattr(TimeLimit(cont), "n_actions")
        # the two modes are different environments (jit caches keyed by the env keep them apart)
        assert cont != disc and hash(cont) != hash(disc)
        assert cont == envs_jax.make(name, continuous=True)
        assert cont.obs_dims == disc.obs_dims


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("bad", [1, 0, "True", None, 1.0])
def test_continuous_must_be_a_bool(name, bad):
    with pytest.raises(ValueError, match="continuous"):
        envs_jax.make(name, continuous=bad)


@pytest.mark.parametrize("continuous", [False, True], ids=["discrete", "continuous"])
@pytest.mark.parametrize("name", NAMES)
def test_check_env_passes_in_both_modes(name, continuous):
    check_env(envs_jax.make(name, continuous=continuous), label=name)


# ------------------------------------------------------------------ hand-worked steps
CTC_AGENTS = [[x, 0.5] for x in (-0.625, -0.375, -0.125, 0.125, 0.375, 0.625)] + [[-0.25, -0.5], [0.25, -0.5]]
CTC_TREASURES = [[x, 0.25] for x in (-0.625, -0.375, -0.125, 0.125, 0.375, 0.625)]


def ctc_state(agent_vel=None) -> CTCState:
    """Collectors 0.25 apart on y = 0.5, deposits on y = -0.5, treasures 0.25 below the collectors: nothing
    touches, so only the action force acts."""
    vel = np.zeros((14, 2))
    if agent_vel is not None:
        vel[:8] = agent_vel
    return CTCState(p_pos=f32(CTC_AGENTS + CTC_TREASURES), p_vel=f32(vel), t=jnp.asarray(0, jnp.int32),
                    holding=i32([-1] * 8), treasure_colour=i32([0, 1, 0, 1, 0, 1]), treasure_alive=jnp.ones(6, bool))


def test_ctc_force_is_mass_times_2_25_u_for_collectors_and_deposits(jitted):
    J = jitted("ctc", continuous=True)
    env = J.env
    u = np.array([
        [1.0, 0.0],    # c0
        [0.0, -1.0],   # c1
        [0.5, -0.25],  # c2, moving already: v0 = (0, 0.4)
        [3.0, 0.0],    # c3: not clipped, 3x the force of c0
        [-3.0, 2.0],   # c4: |v| = 0.225 * sqrt(13) = 0.81 < 1, not capped either
        [10.0, 0.0],   # c5: v = 2.25 > max_speed 1: capped to (1, 0)
        [1.0, 1.0],    # d6 (mass 2.25)
        [-3.0, 0.5],   # d7 (mass 2.25)
    ], np.float32)
    actions = f32(u)
    chex.assert_shape(actions, (env.n_agents, max(env.action_dims)))
    # The force itself: mass * accel (1.5) * sensitivity (accel, 1.5) * u
    mass = np.array([1.0] * 6 + [2.25] * 2)
    force = np.asarray(core.action_force(actions, env.agent_table, env.n_agents, jnp.float32))
    chex.assert_shape(force, (8, 2))
    np.testing.assert_allclose(force, mass[:, None] * 2.25 * u, rtol=1e-6)
    np.testing.assert_allclose(force[6], [5.0625, 5.0625], rtol=1e-6)  # 2.25 * 2.25

    v0 = np.zeros((8, 2))
    v0[2] = [0.0, 0.4]
    obs, s, r, done, _ = to_numpy(J.step(KEY, ctc_state(v0), actions, env.default_params))
    v = 0.75 * v0 + 0.225 * u  # damping first (of a zero velocity but for c2), then F / m * dt
    v[5] = [1.0, 0.0]
    np.testing.assert_allclose(v[[0, 3, 6]], [[0.225, 0.0], [0.675, 0.0], [0.225, 0.225]], rtol=1e-6)
    np.testing.assert_allclose(s.p_vel[:8], v, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(s.p_pos[:8], np.array(CTC_AGENTS) + 0.1 * v, rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(s.p_pos[8:], np.float32(CTC_TREASURES))  # treasures do not move
    np.testing.assert_array_equal(s.p_vel[8:], 0.0)
    chex.assert_shape(obs, (8, env.max_obs_dim))
    np.testing.assert_allclose(obs[:, 0:2], s.p_pos[:8], atol=1e-7)  # own position, then own velocity
    np.testing.assert_allclose(obs[:, 2:4], s.p_vel[:8], atol=1e-7)
    np.testing.assert_array_equal(done, False)


CN_POS = [[-0.8, 0.0], [0.0, 0.8], [0.7, -0.7], [0.5, 0.5], [-0.5, -0.5], [0.9, 0.9]]  # 3 agents, 3 landmarks


def coop_nav_state() -> CoopNavState:
    return CoopNavState(p_pos=f32(CN_POS), p_vel=f32(np.zeros((6, 2))), t=jnp.asarray(0, jnp.int32))


def test_coop_nav_force_is_five_u_and_not_clipped(jitted):
    J = jitted("coop_nav", continuous=True)
    pos, state = np.array(CN_POS), coop_nav_state()
    u = np.array([[1.0, 0.0], [-0.5, 2.0], [3.0, -3.0]], np.float32)  # agent 2: 3x, |v| = 2.1 (no speed cap)
    obs, s, _, _, _ = to_numpy(J.step(KEY, state, f32(u), J.env.default_params))
    force = np.asarray(core.action_force(f32(u), J.env.agent_table, 3, jnp.float32))
    np.testing.assert_allclose(force, 5.0 * u, rtol=1e-6)
    v = 0.5 * u
    np.testing.assert_allclose(s.p_vel[:3], v, rtol=1e-6)
    np.testing.assert_allclose(s.p_pos[:3], pos[:3] + 0.1 * v, rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(s.p_pos[3:], np.float32(pos[3:]))  # landmarks
    np.testing.assert_allclose(obs[:, 0:2], v, rtol=1e-6)  # own velocity, then own position
    np.testing.assert_allclose(obs[:, 2:4], s.p_pos[:3], atol=1e-7)
    np.testing.assert_array_equal(obs[:, -4:], 0.0)  # the others' messages: silent agents


ROVERS = [[-0.5, -0.1], [0.5, 0.5], [0.4, -0.75], [-0.2, -0.9]]
TOWERS = [[-0.9, 0.9], [-0.3, 0.9], [0.3, 0.9], [0.9, 0.9]]
LANDMARKS = [[-0.5, -0.5], [0.5, -0.5], [-0.5, 0.5], [0.5, 0.5], [0.0, 0.75], [0.0, -0.75]]
TOWER_ROVER = [2, 0, 3, 1]  # tower i guides rover TOWER_ROVER[i]
TOWER_GOAL = [5, 0, 0, 3]


def rt_state() -> RoverTowerState:
    c = np.zeros((8, 5))
    c[4:] = np.eye(5)[[3, 3, 3, 3]]  # a stale symbol from an earlier step
    return RoverTowerState(p_pos=f32(ROVERS + TOWERS + LANDMARKS), p_vel=f32(np.zeros((14, 2))),
                           t=jnp.asarray(0, jnp.int32), c=f32(c), tower_rover=i32(TOWER_ROVER),
                           tower_goal=i32(TOWER_GOAL))


def test_rover_tower_messages_are_heard_at_once_and_rovers_ignore_their_extra_entries(jitted):
    J = jitted("rover_tower", continuous=True)
    env = J.env
    u = np.array([[1.0, 0.0], [0.0, -2.0], [0.5, 0.5], [-3.0, 1.0]])  # rover 3: 0.225 * |u| = 0.71 < 1
    messages = np.array([[0.3, -1.2, 2.5, 0.0, 7.0],   # tower 4 (pair 0, rover 2)
                         [1.0, 0.0, 0.0, 0.0, 0.0],    # tower 5 (rover 0)
                         [-4.0, 4.0, 0.25, -0.5, 1.5],  # tower 6 (rover 3)
                         [0.0, 0.0, 0.0, 0.0, 0.0]])   # tower 7 (rover 1): silence
    junk = np.array([[9.0, -9.0, 5.0], [-1.0, 2.0, 3.0], [100.0, 0.0, -100.0], [0.5, 0.5, 0.5]])
    actions = np.concatenate([np.concatenate([u, junk], axis=1), messages]).astype(np.float32)
    chex.assert_shape(actions, (8, 5))
    obs, s, r, _, _ = to_numpy(J.step(KEY, rt_state(), f32(actions), env.default_params))
    chex.assert_shape(obs, (8, 13))
    chex.assert_shape(s.c, (8, 5))
    # The message is copied as sent, into the tower's communication state and its rover's observation
    np.testing.assert_allclose(s.c[4:], messages, rtol=1e-6)
    np.testing.assert_array_equal(s.c[:4], 0.0)
    tower_of_rover = [1, 3, 0, 2]
    for rover in range(4):
        np.testing.assert_array_equal(obs[rover, :4], np.eye(4)[tower_of_rover[rover]])
        np.testing.assert_allclose(obs[rover, 4:9], messages[tower_of_rover[rover]], rtol=1e-6)
    # Rovers: accel 1.5, mass 1: v = 0.225 u; towers (their first two message entries aside) never move
    v = 0.225 * u
    np.testing.assert_allclose(s.p_vel[:4], v, rtol=1e-6)
    np.testing.assert_allclose(s.p_pos[:4], np.array(ROVERS) + 0.1 * v, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(obs[:4, 9:11], s.p_pos[:4], atol=1e-7)
    np.testing.assert_allclose(obs[:4, 11:13], v, rtol=1e-6)
    np.testing.assert_array_equal(s.p_pos[4:], np.float32(TOWERS + LANDMARKS))
    np.testing.assert_array_equal(s.p_vel[4:], 0.0)
    # A rover's entries beyond its 2 are ignored: the same step without them is the same step
    plain = actions.copy()
    plain[:4, 2:] = 0.0
    again = to_numpy(J.step(KEY, rt_state(), f32(plain), env.default_params))
    for got, want in zip(jax.tree.leaves(again), jax.tree.leaves((obs, s, r))):
        np.testing.assert_array_equal(got, want)


# ------------------------------------------------------------------ jit / vmap against single environments
N_ENVS, N_LOOP_STEPS, MAX_STEPS = 3, 7, 3


def start_states(name, env):
    """``N_ENVS`` different hand-built states (shifted positions), environment ``e`` at step ``MAX_STEPS - 1 - e``:
    with ``TimeLimit`` every environment is reset automatically, each at other steps (1, 4, 7 / 2, 5 / 3, 6)."""
    base = {"rover_tower": rt_state, "coop_nav": coop_nav_state}[name]()
    shifted = []
    for e in range(N_ENVS):
        pos = np.asarray(base.p_pos).copy()
        pos[:env.n_agents] += 0.05 * e * np.array([1.0, -1.0])
        shifted.append(base.replace(p_pos=f32(pos), t=jnp.asarray(MAX_STEPS - 1 - e, jnp.int32)))
    return shifted


def wrapped(state, env):
    return TimeLimitState(env_state=state, episode_return=jnp.zeros(env.n_agents, jnp.float32))


# TimeLimit with its auto-resets for Cooperative Navigation; the plain step for Rover-Tower (a rover's 2 entries
# and a tower's 5 in one action array), whose single step the hand test above compiled already.  CTC's movers
# take the same path as Cooperative Navigation's (core.physics_step), and the time limit does not look at the
# actions (its wrapper, vmap rule and reset are those of the discrete mode, which test_env_api.py covers for
# every task); each of them would cost seconds more of compile time (CTC's batched step, a time-limited step).
@pytest.mark.parametrize("name, time_limit", [("coop_nav", True), ("rover_tower", False)])
def test_jit_vmap_of_the_continuous_step_match_a_loop_over_single_environments(jitted, name, time_limit):
    J = jitted(name, continuous=True)
    env = J.env
    params = WorldParams(max_steps=MAX_STEPS)
    k_step, k_act = jax.random.split(jax.random.PRNGKey(5))
    step_keys = jax.random.split(k_step, N_ENVS * N_LOOP_STEPS).reshape(N_ENVS, N_LOOP_STEPS, -1)
    shape = (N_ENVS, N_LOOP_STEPS, env.n_agents, max(env.action_dims))
    actions = jax.random.uniform(k_act, shape, jnp.float32, -2.0, 2.0)  # beyond [-1, 1]: not clipped
    # numpy before indexing (indexing a jax array eagerly compiles a slice per index)
    step_keys, actions = to_numpy((step_keys, actions))
    singles = start_states(name, env)
    if time_limit:
        singles = [wrapped(s, env) for s in singles]
        step_1, step_b = J.tl_step, jax.jit(jax.vmap(J.tl.step, in_axes=(0, 0, 0, None)))
    else:
        step_1, step_b = J.step, jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None)))
    batch = jax.tree.map(lambda *x: np.stack(x), *to_numpy(singles))

    resets = np.zeros((N_ENVS, N_LOOP_STEPS), bool)
    running = np.zeros((N_ENVS, env.n_agents))
    for t in range(N_LOOP_STEPS):
        out_b = to_numpy(step_b(step_keys[:, t], batch, actions[:, t], params))
        batch = out_b[1]
        obs, _, reward, done, info = out_b
        chex.assert_shape(obs, (N_ENVS, env.n_agents, env.max_obs_dim))
        chex.assert_shape([reward, done], (N_ENVS, env.n_agents))
        for e in range(N_ENVS):
            single = to_numpy(step_1(step_keys[e, t], singles[e], actions[e, t], params))
            singles[e] = single[1]
            leaves_b, leaves_s = jax.tree.leaves(jax.tree.map(lambda x: x[e], out_b)), jax.tree.leaves(single)
            assert len(leaves_b) == len(leaves_s)
            for got, want in zip(leaves_b, leaves_s):
                if np.issubdtype(np.asarray(want).dtype, np.floating):
                    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)
                else:
                    np.testing.assert_array_equal(got, want)
            if not time_limit:
                assert int(single[1].t) == MAX_STEPS - e + t
                continue
            s, info = single[1], single[4]
            resets[e, t] = info["truncated"]
            running[e] += single[2]
            np.testing.assert_allclose(info["episode_return"], running[e], rtol=1e-6, atol=1e-6)
            if info["truncated"]:  # the auto-reset: a fresh episode, the final transition kept in next_obs
                assert int(s.env_state.t) == 0
                np.testing.assert_array_equal(s.env_state.p_vel, 0.0)
                np.testing.assert_array_equal(s.episode_return, 0.0)
                assert not np.allclose(single[0], info["next_obs"])
                running[e] = 0.0
            else:
                np.testing.assert_array_equal(single[0], info["next_obs"])
                np.testing.assert_allclose(s.episode_return, running[e], rtol=1e-6, atol=1e-6)
    if time_limit:  # environment e started at step MAX_STEPS - 1 - e: reset after steps e + 1, e + 4, ...
        expected = (np.arange(1, N_LOOP_STEPS + 1)[None, :] - np.arange(1, N_ENVS + 1)[:, None]) % MAX_STEPS == 0
        np.testing.assert_array_equal(resets, expected)
