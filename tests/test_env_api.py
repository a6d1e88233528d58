"""The public API of envs_jax: make(), shapes and dtypes of every entry point,
jit / vmap / scan against plain Python stepping, determinism, TimeLimit."""
from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_jax
from conftest import N_ROLLOUTS, N_STEPS, rollout_inputs, to_numpy
from envs_jax import CoopNavState, CTCState, RoverTowerState, TimeLimit, TimeLimitState, WorldParams

# -- make() -------------------------------------------------------------------------


def test_make_names_and_aliases():
    assert set(envs_jax.ENV_NAMES) == {"ctc", "rover_tower", "coop_nav"}
    assert isinstance(envs_jax.make("ctc"), envs_jax.CooperativeTreasureCollection)
    assert isinstance(envs_jax.make("rover_tower"), envs_jax.RoverTower)
    assert isinstance(envs_jax.make("coop_nav"), envs_jax.CooperativeNavigation)
    # The reference scenario names are aliases.
    assert envs_jax.make("fullobs_collect_treasure") == envs_jax.make("ctc")
    assert envs_jax.make("multi_speaker_listener") == envs_jax.make("rover_tower")
    assert envs_jax.make("simple_spread") == envs_jax.make("coop_nav")


def test_make_unknown_name_lists_valid_names():
    with pytest.raises(ValueError) as err:
        envs_jax.make("simple_tag")
    msg = str(err.value)
    assert "simple_tag" in msg
    for name in ("ctc", "rover_tower", "coop_nav"):
        assert name in msg


@pytest.mark.parametrize("n_agents, collectors, deposits", [(4, 3, 1), (8, 6, 2), (12, 9, 3)])
def test_make_ctc_presets(n_agents, collectors, deposits):
    env = envs_jax.make("ctc", n_agents=n_agents)
    assert (env.n_agents, env.n_collectors, env.n_deposits, env.n_treasures) == (
        n_agents, collectors, deposits, collectors)
    assert env.n_actions == (5,) * n_agents
    assert envs_jax.make("ctc", n_agents=np.int64(n_agents)) == env


@pytest.mark.parametrize("name, sizes, field", [
    ("ctc", {"n_collectors": 0}, "n_collectors"),
    ("ctc", {"n_collectors": -2}, "n_collectors"),
    ("ctc", {"n_deposits": 0}, "n_deposits"),
    ("ctc", {"n_visible": 0}, "n_visible"),
    ("ctc", {"n_collectors": 2.5}, "n_collectors"),
    ("ctc", {"n_visible": 7.0}, "n_visible"),
    ("ctc", {"n_deposits": True}, "n_deposits"),
    ("ctc", {"n_agents": 0}, "n_agents"),
    ("ctc", {"n_agents": 5}, "n_agents"),
    ("ctc", {"n_agents": -8}, "n_agents"),
    ("ctc", {"n_agents": 8.0}, "n_agents"),
    ("ctc", {"n_agents": "8"}, "n_agents"),
    ("ctc", {"collector_size": -0.05}, "collector_size"),
    ("ctc", {"deposit_size": 0.0}, "deposit_size"),
    ("ctc", {"treasure_size": -1}, "treasure_size"),
    ("rover_tower", {"n_pairs": 0}, "n_pairs"),
    ("rover_tower", {"n_pairs": -1}, "n_pairs"),
    ("rover_tower", {"n_pairs": 2.0}, "n_pairs"),
    ("rover_tower", {"n_landmarks": 0}, "n_landmarks"),
    ("rover_tower", {"agent_size": -0.075}, "agent_size"),
    ("rover_tower", {"landmark_size": 0}, "landmark_size"),
    ("coop_nav", {"n_agents": 0}, "n_agents"),
    ("coop_nav", {"n_agents": -3}, "n_agents"),
    ("coop_nav", {"n_agents": 3.5}, "n_agents"),
    ("coop_nav", {"n_agents": "3"}, "n_agents"),
    ("coop_nav", {"n_landmarks": 0}, "n_landmarks"),
    ("coop_nav", {"agent_size": -0.15}, "agent_size"),
])
def test_make_bad_sizes_raise_value_error_naming_the_field(name, sizes, field):
    with pytest.raises(ValueError, match=field):
        envs_jax.make(name, **sizes)


def test_make_unknown_keyword_and_conflicting_sizes():
    with pytest.raises(ValueError, match="n_treasures"):
        envs_jax.make("ctc", n_treasures=3)
    with pytest.raises(ValueError, match="n_pairs"):
        envs_jax.make("coop_nav", n_pairs=2)
    with pytest.raises(ValueError, match="n_agents"):
        envs_jax.make("ctc", n_agents=8, n_collectors=6)


def test_n_visible_larger_than_what_exists_shows_everything(jitted):
    key = jax.random.PRNGKey(0)
    default = jitted("ctc")
    wide = jitted("ctc", n_visible=100)
    # 7 others * (2 + 2 + 4) + 6 treasures * (2 + 2) = 56 + 24, plus 6 / 4 own entries.
    assert wide.env.obs_dims == (86,) * 6 + (84,) * 2
    obs_wide, _ = to_numpy(wide.reset(key))
    obs_default, _ = to_numpy(default.env.reset(key))
    chex.assert_shape(obs_wide, (8, 86))
    np.testing.assert_array_equal(obs_wide, obs_default)  # 7 >= 7 others and 6 treasures already
    # With 4 agents (3 collectors, 1 colour): 3 others * (2 + 2 + 2) + 3 * (2 + 1).
    assert envs_jax.make("ctc", n_agents=4, n_visible=100).obs_dims == (5 + 18 + 9,) * 3 + (4 + 18 + 9,)
    # Fewer visible than exist: 3 nearest agents and treasures, the obs shrinks
    # and is the prefix of the nearest-first blocks.
    narrow = jitted("ctc", n_visible=3)
    assert narrow.env.obs_dims == (6 + 24 + 12,) * 6 + (4 + 24 + 12,) * 2
    obs_narrow, _ = to_numpy(narrow.reset(key))
    chex.assert_shape(obs_narrow, (8, 42))
    for a in range(8):
        own = 6 if a < 6 else 4
        expected = np.concatenate([obs_default[a, :own + 24], obs_default[a, own + 56:own + 56 + 12]])
        np.testing.assert_array_equal(obs_narrow[a, :own + 36], expected)


# -- shapes and dtypes of every entry point ----------------------------------------

# (name, sizes, n_agents, n_entities, true observation sizes)
CONFIGS = [
    ("ctc", {}, 8, 14, (86,) * 6 + (84,) * 2),
    ("ctc", {"n_agents": 4}, 4, 7, (32,) * 3 + (31,)),
    ("ctc", {"n_agents": 8}, 8, 14, (86,) * 6 + (84,) * 2),
    ("ctc", {"n_agents": 12}, 12, 21, (7 + 70 + 35,) * 9 + (4 + 70 + 35,) * 3),
    ("rover_tower", {}, 8, 14, (13,) * 4 + (8,) * 4),
    ("rover_tower", {"n_pairs": 2}, 4, 10, (11,) * 2 + (6,) * 2),
    ("rover_tower", {"n_pairs": 6}, 12, 18, (15,) * 6 + (10,) * 6),
    ("coop_nav", {}, 3, 6, (18,) * 3),
    ("coop_nav", {"n_agents": 5}, 5, 10, (30,) * 5),
]


def _ids(cfg):
    return cfg[0] + "".join(f"-{k}={v}" for k, v in cfg[1].items())


def check_state(name, s, n_agents, n_entities, batch=()):
    b = tuple(batch)
    chex.assert_shape([s.p_pos, s.p_vel], b + (n_entities, 2))
    chex.assert_type([s.p_pos, s.p_vel], jnp.float32)
    chex.assert_shape(s.t, b)
    chex.assert_type(s.t, jnp.int32)
    if name == "ctc":
        assert isinstance(s, CTCState)
        n_t = n_entities - n_agents
        chex.assert_shape(s.holding, b + (n_agents,))
        chex.assert_shape([s.treasure_colour, s.treasure_alive], b + (n_t,))
        chex.assert_type([s.holding, s.treasure_colour], jnp.int32)
        chex.assert_type(s.treasure_alive, bool)
    elif name == "rover_tower":
        assert isinstance(s, RoverTowerState)
        chex.assert_shape(s.c, b + (n_agents, 5))
        chex.assert_type(s.c, jnp.float32)
        chex.assert_shape([s.tower_rover, s.tower_goal], b + (n_agents // 2,))
        chex.assert_type([s.tower_rover, s.tower_goal], jnp.int32)
    else:
        assert isinstance(s, CoopNavState)


DEFAULTS = {"ctc": {}, "rover_tower": {}, "coop_nav": {}}


@pytest.mark.parametrize("cfg", CONFIGS, ids=_ids)
def test_shapes_and_dtypes_of_every_entry_point(jitted, cfg):
    name, sizes, n_agents, n_entities, obs_dims = cfg
    J = jitted(name, **sizes)
    env, tl = J.env, J.tl
    # make()
    assert env == envs_jax.make(name, **sizes)
    assert env.n_agents == n_agents
    assert tuple(env.obs_dims) == obs_dims
    assert env.max_obs_dim == max(obs_dims)
    assert env.n_actions == (5,) * n_agents
    assert tl.n_agents == n_agents and tl.obs_dims == env.obs_dims  # TimeLimit passes attributes through
    width = max(obs_dims)
    k_reset, k_act, k_step = jax.random.split(jax.random.PRNGKey(1), 3)
    actions = jax.random.randint(k_act, (n_agents,), 0, 5, jnp.int32)
    params = env.default_params
    if env == envs_jax.make(name):
        # Default sizes: the plain functions (their operations are compiled
        # for the unjitted-loop test anyway).
        obs, s = env.reset(k_reset, params)
        stepped = env.step(k_step, s, actions, params)
        tobs, ts = tl.reset(k_reset, params)
        tstepped = tl.step(k_step, ts, actions, params)
    else:
        # Scaled sizes: the same four calls, compiled as one program.
        (obs, s), stepped, (tobs, ts), tstepped = J.all_entry_points(params, k_reset, k_step, actions)

    # reset
    chex.assert_shape(obs, (n_agents, width))
    chex.assert_type(obs, jnp.float32)
    check_state(name, s, n_agents, n_entities)
    obs = np.asarray(obs)
    for a, d in enumerate(obs_dims):  # zero padding beyond each agent's true size
        np.testing.assert_array_equal(obs[a, d:], 0.0)
    assert np.all(np.isfinite(obs))
    assert int(s.t) == 0

    # step
    obs2, s2, r, done, info = stepped
    chex.assert_shape(obs2, (n_agents, width))
    chex.assert_type(obs2, jnp.float32)
    check_state(name, s2, n_agents, n_entities)
    chex.assert_shape([r, done], (n_agents,))
    chex.assert_type(r, jnp.float32)
    chex.assert_type(done, bool)
    assert info == {}
    assert int(s2.t) == 1
    assert np.all(np.isfinite(obs2)) and np.all(np.isfinite(r))
    np.testing.assert_array_equal(done, False)

    # TimeLimit reset / step
    np.testing.assert_array_equal(tobs, obs)
    assert isinstance(ts, TimeLimitState)
    check_state(name, ts.env_state, n_agents, n_entities)
    chex.assert_shape(ts.episode_return, (n_agents,))
    chex.assert_type(ts.episode_return, jnp.float32)
    np.testing.assert_array_equal(ts.episode_return, 0.0)
    tobs2, ts2, tr, tdone, tinfo = tstepped
    chex.assert_shape([tobs2, tinfo["next_obs"]], (n_agents, width))
    chex.assert_type([tobs2, tinfo["next_obs"]], jnp.float32)
    assert isinstance(ts2, TimeLimitState)
    check_state(name, ts2.env_state, n_agents, n_entities)
    chex.assert_shape([tr, tdone, tinfo["episode_return"], ts2.episode_return], (n_agents,))
    chex.assert_type([tr, tinfo["episode_return"], ts2.episode_return], jnp.float32)
    chex.assert_type(tdone, bool)
    chex.assert_shape(tinfo["truncated"], ())
    chex.assert_type(tinfo["truncated"], bool)
    assert set(tinfo) == {"next_obs", "truncated", "episode_return"}
    assert not bool(tinfo["truncated"])
    # The wrapper's transition is the unwrapped one (the observation is taken
    # before CTC's random hook, the other scenarios ignore the key).
    np.testing.assert_allclose(tinfo["next_obs"], obs2, atol=1e-6)
    np.testing.assert_allclose(tobs2, obs2, atol=1e-6)
    np.testing.assert_allclose(tr, r, atol=1e-6)
    np.testing.assert_allclose(tinfo["episode_return"], r, atol=1e-6)


# -- jit / vmap / scan / plain Python --------------------------------------------

EQUIV_PARAMS = WorldParams(max_steps=4)  # 10 steps cross two episode boundaries


def python_loop(reset, step, reset_key, step_keys, actions):
    obs0, s = reset(reset_key, EQUIV_PARAMS)
    out = []
    for t in range(N_STEPS):
        obs, s, r, d, info = step(step_keys[t], s, actions[t], EQUIV_PARAMS)
        out.append(to_numpy((obs, r, d, info["next_obs"], info["truncated"], info["episode_return"], s)))
    return np.asarray(obs0), out


def assert_step_matches(batched, b, t, single):
    """``batched``: the scan's per-step outputs [B, T, ...] as numpy; ``single``: one step's."""
    leaves_b, leaves_s = jax.tree.leaves(batched), jax.tree.leaves(single)
    assert len(leaves_b) == len(leaves_s)
    for got, want in zip(leaves_s, leaves_b):
        want = want[b, t]
        if np.issubdtype(got.dtype, np.floating):
            np.testing.assert_allclose(got, want, atol=1e-5, rtol=0)
        else:  # ints and bools: exact
            np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("name", ["ctc", "rover_tower", "coop_nav"])
def test_jit_vmap_scan_match_unjitted_python_loop(jitted, name):
    J = jitted(name)
    reset_keys, step_keys, actions = rollout_inputs(J.env.n_agents, seed=3)
    # jit(vmap(lax.scan)) over 12 rollouts of 10 steps (2.5 episodes of 4 steps).
    obs0, out = to_numpy(J.rollout(EQUIV_PARAMS, reset_keys, step_keys, actions))
    chex.assert_shape(obs0, (N_ROLLOUTS, J.env.n_agents, J.env.max_obs_dim))
    truncated = out[4]
    chex.assert_shape(truncated, (N_ROLLOUTS, N_STEPS))
    np.testing.assert_array_equal(truncated, np.tile(np.arange(1, N_STEPS + 1) % 4 == 0, (N_ROLLOUTS, 1)))
    # jitted single steps in a Python loop, every rollout (the reset is the plain one)
    for b in range(N_ROLLOUTS):
        o0, steps = python_loop(J.tl.reset, J.tl_step, reset_keys[b], step_keys[b], actions[b])
        np.testing.assert_allclose(o0, obs0[b], atol=1e-6)
        for t, single in enumerate(steps):
            assert_step_matches(out, b, t, single)
    # plain, unjitted single steps in a Python loop, a few rollouts
    for b in (0, N_ROLLOUTS - 1):
        o0, steps = python_loop(J.tl.reset, J.tl.step, reset_keys[b], step_keys[b], actions[b])
        np.testing.assert_allclose(o0, obs0[b], atol=1e-6)
        for t, single in enumerate(steps):
            assert_step_matches(out, b, t, single)


@pytest.mark.parametrize("name", ["ctc", "rover_tower", "coop_nav"])
def test_vmap_rule_nested_unbatched_and_batched_params(name):
    """The batch-last vmap rule: seeds x rollouts, unbatched arguments, per-env params."""
    env = TimeLimit(envs_jax.make(name))
    p = env.default_params.replace(max_steps=2)
    n = env.n_agents
    keys = jax.random.split(jax.random.PRNGKey(0), 6).reshape(2, 3, 2)
    _, st = jax.vmap(jax.vmap(lambda k: env.reset(k, p)))(keys)
    acts = jax.random.randint(jax.random.PRNGKey(1), (2, 3, n), 0, 5)
    step = lambda k, s, a: env.step(k, s, a, p)  # noqa: E731
    nested, one = jax.jit(jax.vmap(jax.vmap(step))), jax.jit(step)
    for _ in range(3):  # crosses an episode boundary
        out = nested(keys, st, acts)
        for a in range(2):
            for b in range(3):
                single = one(keys[a, b], jax.tree.map(lambda x: x[a, b], st), acts[a, b])
                for got, want in zip(jax.tree.leaves(single), jax.tree.leaves(out)):
                    np.testing.assert_allclose(got, np.asarray(want)[a, b], atol=1e-5)
        st = out[1]
        keys = jax.vmap(jax.vmap(lambda k: jax.random.split(k)[0]))(keys)
    # One unbatched state stepped with 4 keys and 4 different dt.
    _, s = env.reset(jax.random.PRNGKey(3), p)
    ks = jax.random.split(jax.random.PRNGKey(4), 4)
    dts = jnp.array([0.1, 0.2, 0.05, 0.3])
    move = jnp.ones(n, jnp.int32)
    step_dt = lambda k, dt: env.step(k, s, move, p.replace(dt=dt))  # noqa: E731
    obs, s4, *_ = jax.jit(jax.vmap(step_dt))(ks, dts)
    chex.assert_shape(obs, (4, n, env.max_obs_dim))
    chex.assert_shape(s4.env_state.t, (4,))
    one_dt = jax.jit(step_dt)
    for i in range(4):
        np.testing.assert_allclose(one_dt(ks[i], dts[i])[0], obs[i], atol=1e-6)
    assert not np.allclose(obs[0], obs[1])  # dt really differs per environment


@pytest.mark.parametrize("wrap", [False, True])
def test_vmap_of_a_scanned_episode_with_params_closed_over(wrap):
    """``vmap(episode)`` with ``lax.scan`` inside (the PureJaxRL pattern): inside the
    batched scan body the closed-over params reach the vmap rule as literals."""
    env = envs_jax.make("rover_tower")
    env = TimeLimit(env) if wrap else env
    p = env.default_params.replace(max_steps=3)
    n = env.n_agents

    def episode(key):
        k0, k1 = jax.random.split(key)
        _, s = env.reset(k0, p)

        def body(s, k):
            ka, ks = jax.random.split(k)
            obs, s, r, *_ = env.step(ks, s, jax.random.randint(ka, (n,), 0, 5), p)
            return s, (obs, r)

        return jax.lax.scan(body, s, jax.random.split(k1, 4))[1]  # crosses an episode end when wrapped

    keys = jax.random.split(jax.random.PRNGKey(2), 3)
    obs, rew = jax.jit(jax.vmap(episode))(keys)
    chex.assert_shape(obs, (3, 4, n, env.max_obs_dim))
    one = jax.jit(episode)
    for i in range(3):
        o, r = one(keys[i])
        np.testing.assert_allclose(obs[i], o, atol=1e-6)
        np.testing.assert_allclose(rew[i], r, atol=1e-6)


@pytest.mark.parametrize("name", ["ctc", "rover_tower", "coop_nav"])
def test_same_key_same_trajectory_different_keys_different_resets(jitted, name):
    J = jitted(name)
    inputs = rollout_inputs(J.env.n_agents, seed=5)
    a = to_numpy(J.rollout(EQUIV_PARAMS, *inputs))
    b = to_numpy(J.rollout(EQUIV_PARAMS, *inputs))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)
    # Different keys: every rollout starts differently.
    obs0 = a[0].reshape(N_ROLLOUTS, -1)
    for i in range(N_ROLLOUTS):
        for j in range(i):
            assert not np.allclose(obs0[i], obs0[j])
    # A single reset with rollout 0's key reproduces its start exactly.
    np.testing.assert_array_equal(J.tl.reset(inputs[0][0], EQUIV_PARAMS)[0], a[0][0])


# -- TimeLimit --------------------------------------------------------------------

def own_positions(name, obs, n_agents):
    """Where each scenario's observation holds the observer's own position."""
    if name == "ctc":
        return obs[:, 0:2]
    if name == "coop_nav":
        return obs[:, 2:4]
    p = n_agents // 2
    return obs[:p, p + 5:p + 7]  # rovers only


@pytest.mark.parametrize("name, default_max_steps", [("ctc", 100), ("rover_tower", 25), ("coop_nav", 25)])
@pytest.mark.parametrize("max_steps", [None, 7])
def test_time_limit_auto_reset(jitted, name, default_max_steps, max_steps):
    J = jitted(name)
    env = J.env
    assert env.default_params.max_steps == default_max_steps
    params = env.default_params if max_steps is None else WorldParams(max_steps=max_steps)
    m = params.max_steps
    n = env.n_agents
    keys = np.asarray(jax.random.split(jax.random.PRNGKey(11), 2 * m + 3))
    actions = np.asarray(jax.random.randint(keys[0], (2 * m + 1, n), 0, 5, jnp.int32))
    obs, s = J.tl.reset(keys[1], params)
    np.testing.assert_array_equal(s.episode_return, 0.0)
    running = np.zeros(n)
    truncated_at = []
    for i in range(2 * m + 1):
        prev = s
        obs, s, r, done, info = J.tl_step(keys[i + 2], prev, actions[i], params)
        obs, r, done, info, s_np = to_numpy((obs, r, done, info, s))
        np.testing.assert_array_equal(done, False)  # never terminal
        running += r
        np.testing.assert_allclose(info["episode_return"], running, rtol=1e-5, atol=1e-4)
        if info["truncated"]:
            truncated_at.append(i)
            # info['next_obs'] is the true next observation of the final transition ...
            raw_obs, raw_state, raw_r, _, _ = env.step(keys[i + 2], prev.env_state, actions[i])
            np.testing.assert_allclose(info["next_obs"], raw_obs, atol=1e-6)
            np.testing.assert_allclose(r, raw_r, atol=1e-6)
            assert int(raw_state.t) == m
            # ... while the returned obs is the first of a new episode.
            assert int(s_np.env_state.t) == 0
            assert not np.allclose(obs, info["next_obs"])
            own = own_positions(name, obs, n)
            np.testing.assert_array_equal(own, s_np.env_state.p_pos[: own.shape[0]])
            np.testing.assert_array_equal(s_np.env_state.p_vel, 0.0)
            np.testing.assert_array_equal(s_np.episode_return, 0.0)
            running[:] = 0.0
        else:
            np.testing.assert_array_equal(obs, info["next_obs"])
            assert int(s_np.env_state.t) == i + 1 - len(truncated_at) * m
            np.testing.assert_allclose(s_np.episode_return, running, rtol=1e-5, atol=1e-4)
    assert truncated_at == [m - 1, 2 * m - 1]


def test_time_limit_episode_return_is_the_sum_of_rewards(jitted):
    J = jitted("coop_nav")
    params = WorldParams(max_steps=7)
    keys = np.asarray(jax.random.split(jax.random.PRNGKey(2), 9))
    _, s = J.tl.reset(keys[0], params)
    rewards = []
    for i in range(7):
        _, s, r, _, info = J.tl_step(keys[i + 1], s, np.full((3,), i % 5, np.int32), params)
        rewards.append(np.asarray(r))
    assert bool(info["truncated"])
    np.testing.assert_allclose(info["episode_return"], np.sum(rewards, axis=0), rtol=1e-6)
    # Every Cooperative Navigation reward is at most -1 (the self-collision).
    assert np.all(np.asarray(info["episode_return"]) <= -7.0)
