"""The JaxMARL adapter (envs_jax/jaxmarl.py) against the JaxMARL environments it wraps.

``TimeLimit(JaxMARLEnv(...)).step(key, ...)`` must be JaxMARL's own
auto-resetting ``env.step(key, ...)`` key for key: 64 environments x 160
random steps (uniform among the available actions) per environment, both in
the same jitted scan, compared step by step (observations in agent order and
padded, rewards, ends, resets, states, available actions), and the
``next_obs`` of every step is JaxMARL's ``step_env`` observation (the true
final one at an end).
"""
from __future__ import annotations

import os
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

jaxmarl = pytest.importorskip("jaxmarl", reason="jaxmarl is not installed (pip install -e '.[jaxmarl]')")

import envs_jax  # noqa: E402
from envs_jax.base import TimeLimit  # noqa: E402
from envs_jax.jaxmarl import JaxMARLEnv  # noqa: E402
from envs_jax.protocol import action_mask, check_env  # noqa: E402

N_ENVS, N_STEPS = 64, 160  # 10,240 steps per environment


def _stack(env, values: dict, width: int) -> jax.Array:
    """JaxMARL's per-agent dict ``[B, d_i]`` as ``[B, A, width]``, zero-padded."""
    rows = [jnp.asarray(values[a], jnp.float32).reshape(values[a].shape[0], -1) for a in env.agents]
    return jnp.stack([jnp.pad(r, ((0, 0), (0, width - r.shape[1]))) for r in rows], axis=1)


def _rollout(env: JaxMARLEnv, seed: int = 0):
    """Ours and JaxMARL's side by side, same keys and actions; per-step arrays (numpy) ``[T, B, ...]``."""
    tl, raw = TimeLimit(env), env.jaxmarl_env
    params = env.default_params
    width, u = env.max_obs_dim, max(env.n_actions)
    static_mask = jnp.asarray(action_mask(env.n_actions))

    def raw_avail(rst):
        if not env.has_avail_actions:
            return jnp.broadcast_to(static_mask, (N_ENVS,) + static_mask.shape)
        avail = jax.vmap(raw.get_avail_actions)(rst)
        return _stack(env, avail, u) > 0

    def run(key):
        key, k_reset = jax.random.split(key)
        reset_keys = jax.random.split(k_reset, N_ENVS)
        obs, st = jax.vmap(lambda k: tl.reset(k, params))(reset_keys)
        obs_r, rst = jax.vmap(raw.reset)(reset_keys)
        first = (obs, _stack(env, obs_r, width))

        def body(carry, _):
            key, st, rst = carry
            key, k_act, k_step = jax.random.split(key, 3)
            ours_avail = st.avail if env.has_avail_actions else jnp.broadcast_to(static_mask, (N_ENVS,) + static_mask.shape)
            theirs_avail = raw_avail(rst)
            actions = jax.random.categorical(k_act, jnp.where(ours_avail, 0.0, -jnp.inf), axis=-1).astype(jnp.int32)
            keys = jax.random.split(k_step, N_ENVS)
            act_dict = {a: actions[:, i] for i, a in enumerate(env.agents)}

            obs, st2, reward, done, info = jax.vmap(lambda k, s, a: tl.step(k, s, a, params))(keys, st, actions)
            obs_r, rst2, reward_r, dones_r, _ = jax.vmap(raw.step)(keys, rst, act_dict)
            # JaxMARL's step runs step_env on the first half of the key: its true final observation.
            final_r, final_state, _, _, _ = jax.vmap(raw.step_env)(jax.vmap(lambda k: jax.random.split(k)[0])(keys), rst, act_dict)
            state_diff = jax.tree.map(lambda x, y: jnp.max(jnp.abs(jnp.asarray(x, jnp.float32) - jnp.asarray(y, jnp.float32)),
                                                         axis=tuple(range(1, x.ndim))) if x.ndim > 1
                                      else jnp.abs(jnp.asarray(x, jnp.float32) - jnp.asarray(y, jnp.float32)),
                                      st2.env_state.inner, rst2)
            out = dict(
                ours_avail=ours_avail, theirs_avail=theirs_avail,
                obs=obs, obs_r=_stack(env, obs_r, width),
                next_obs=info["next_obs"], final_r=_stack(env, final_r, width),
                reward=reward, reward_r=jnp.stack([reward_r[a] for a in env.agents], axis=1),
                done=done, ended=info["ended"], terminal=info["terminal"], truncated=info["truncated"],
                done_r=dones_r["__all__"], length=info["episode_length"], t=st2.env_state.t,
                state_diff=jnp.max(jnp.stack(jax.tree.leaves(state_diff)), axis=0),
            )
            if env.reports_win:  # SMAX: the units alive after the step, from JaxMARL's own step_env
                out["won"] = info["won"]
                out["final_alive"] = final_state.state.unit_alive
            return (key, st2, rst2), out

        _, outs = jax.lax.scan(body, (key, st, rst), None, length=N_STEPS)
        return first, outs

    first, outs = jax.jit(run)(jax.random.PRNGKey(seed))
    return jax.tree.map(np.asarray, first), {k: np.asarray(v) for k, v in outs.items()}


# The project's parity bar.  Ours and JaxMARL's steps are separate fusions of one program; under the suite's
# XLA flags (tests/xla_flags.py: the older CPU fusion emitters) their float32 rounding drifts apart by up to
# 3e-6 over 100+ steps of MPE physics (measured on spread; within 1e-6 with the MLIR fusion emitters).
PARITY_TOL = 1e-5


def _check_parity(env: JaxMARLEnv, first, outs):
    np.testing.assert_array_equal(first[0], first[1], err_msg="reset observations")
    np.testing.assert_array_equal(outs["ours_avail"], outs["theirs_avail"], err_msg="available actions")
    np.testing.assert_allclose(outs["obs"], outs["obs_r"], rtol=PARITY_TOL, atol=PARITY_TOL,
                               err_msg="observations (resets included)")
    np.testing.assert_allclose(outs["reward"], outs["reward_r"], rtol=PARITY_TOL, atol=PARITY_TOL, err_msg="rewards")
    np.testing.assert_array_equal(outs["ended"], outs["done_r"], err_msg="ends (terminal | time limit) "
                                                                          "vs JaxMARL's dones['__all__']")
    assert outs["state_diff"].max() <= PARITY_TOL, "the wrapped state is not JaxMARL's"
    np.testing.assert_allclose(outs["next_obs"], outs["final_r"], rtol=PARITY_TOL, atol=PARITY_TOL,
                               err_msg="info['next_obs'] vs JaxMARL's step_env observation")
    ended = outs["ended"]
    # At an end the next observation is the true final one, not the reset one (the test can tell them apart).
    assert np.any(np.abs(outs["next_obs"][ended] - outs["obs"][ended]) > 1e-3)
    # Padding stays zero.
    for i, d in enumerate(env.obs_dims):
        assert not np.any(outs["obs"][:, :, i, d:]) and not np.any(outs["next_obs"][:, :, i, d:])
    # done is one flag for all agents; t restarts at 0 after every end.
    assert np.all(outs["done"] == outs["done"][..., :1])
    np.testing.assert_array_equal(outs["t"], np.where(ended, 0, outs["length"]))
    max_steps = env.default_params.max_steps
    assert outs["length"].max() <= max_steps
    np.testing.assert_array_equal(outs["truncated"], ended & (outs["length"] == max_steps) & ~outs["terminal"])


# name, kwargs; MPE with JaxMARL's default 25 steps (6 time limits in 160 steps).  SMAX 3m with 20 steps:
# random allies lose most battles in 11-20 steps, so terminal ends, time-limit ends and both at once all
# happen (with 100 none of 543 random episodes reached the limit, the longest lasted 69 steps).
PARITY_ENVS = {
    "spread": ("MPE_simple_spread_v3", dict(max_steps=25)),
    "tag": ("MPE_simple_tag_v3", dict(max_steps=25)),
    "reference": ("MPE_simple_reference_v3", {}),
    "smax_3m": ("HeuristicEnemySMAX", dict(scenario="3m", max_steps=20)),
}


@pytest.mark.parametrize("label", ["spread", "tag", "reference"])
def test_mpe_parity(label):
    name, kwargs = PARITY_ENVS[label]
    env = envs_jax.make("jaxmarl:" + name, **kwargs)
    check_env(env, name)
    assert not env.ends_early and not env.has_avail_actions and not env.reports_win
    assert env.default_params.max_steps == 25
    first, outs = _rollout(env)
    _check_parity(env, first, outs)
    assert not outs["done"].any(), "MPE reported a terminal step"
    # Episodes end exactly at the time limit, every 25 steps.
    ended = outs["ended"]
    assert ended.sum() == N_ENVS * (N_STEPS // 25)
    assert np.all(outs["length"][ended] == 25) and np.all(outs["truncated"] == ended)


def test_smax_parity():
    name, kwargs = PARITY_ENVS["smax_3m"]
    env = envs_jax.make("jaxmarl:" + name, **kwargs)
    check_env(env, name)
    assert env.ends_early and env.has_avail_actions and env.reports_win
    assert env.n_actions == (8, 8, 8) and env.obs_dims == (75, 75, 75)
    first, outs = _rollout(env)
    _check_parity(env, first, outs)
    ended, done, length = outs["ended"], outs["done"][..., 0], outs["length"]
    early = ended & (length < env.default_params.max_steps)
    assert early.sum() > 100, "too few SMAX episodes ended inside the run"
    # Ends before the time limit are terminal (done), and done only ever comes with an end.
    assert np.all(done[early]) and np.all(ended[done])
    np.testing.assert_array_equal(done[ended], outs["terminal"][ended])
    # A time-limit end without a battle decided is a truncation, not done; a battle decided at the
    # time-limit step is terminal.
    timed_out = ended & ~done
    assert timed_out.sum() > 20 and np.all(length[timed_out] == env.default_params.max_steps)
    assert np.all(outs["truncated"] == timed_out)
    assert np.any(done & (length == env.default_params.max_steps))
    # won: all enemies dead and an ally alive, after the step (random allies hardly ever win: see below).
    n = env.n_agents
    alive = outs["final_alive"]
    np.testing.assert_array_equal(outs["won"], ~alive[..., n:].any(-1) & alive[..., :n].any(-1))
    np.testing.assert_array_equal(done, ~alive[..., n:].any(-1) | ~alive[..., :n].any(-1))
    # Every agent always has an action (a dead ally only "stop").
    assert outs["ours_avail"].any(axis=-1).all()


def test_smax_win_and_truncation():
    """Enemies that do not shoot: allies that attack win (done, won, the bonus); allies that stop time out."""
    env = JaxMARLEnv("HeuristicEnemySMAX", scenario="3m", enemy_shoots=False)
    tl = TimeLimit(env)
    assert env.default_params.max_steps == 100 and env.jaxmarl_env.max_steps == 99  # JaxMARL ends at max_steps + 1

    @jax.jit
    def run(key, params, attack):
        def body(c, _):
            key, st = c
            key, k = jax.random.split(key)
            targets = st.avail[:, 5:]  # actions 5.. attack enemy 0..; 1 moves east, towards the enemies
            greedy = jnp.where(targets.any(-1), 5 + jnp.argmax(targets, -1), 1)
            actions = jnp.where(attack, greedy, 4).astype(jnp.int32)  # 4: stop
            obs, st, reward, done, info = tl.step(k, st, actions, params)
            return (key, st), (reward[0], done[0], info["won"], info["ended"], info["truncated"])

        _, st = tl.reset(jax.random.PRNGKey(1), params)
        return jax.lax.scan(body, (key, st), None, length=100)[1]

    params = env.default_params
    reward, done, won, ended, truncated = map(np.asarray, run(jax.random.PRNGKey(2), params, True))
    assert won.any(), "attacking allies never won against enemies that do not shoot"
    first = int(np.argmax(won))
    assert done[first] and ended[first] and not truncated[first] and reward[first] > 1.0  # won_battle_bonus 1
    np.testing.assert_array_equal(won, done)  # nobody dies but the enemies
    reward, done, won, ended, truncated = map(np.asarray, run(jax.random.PRNGKey(2), params.replace(max_steps=6), False))
    assert not done.any() and not won.any() and not reward.any()
    np.testing.assert_array_equal(ended, np.arange(100) % 6 == 5)
    np.testing.assert_array_equal(truncated, ended)


def test_vmap_jit_and_make():
    env = envs_jax.make("jaxmarl:MPE_simple_tag_v3", max_steps=10)
    assert isinstance(env, JaxMARLEnv) and env.name == "MPE_simple_tag_v3"
    assert env.agents == ("adversary_0", "adversary_1", "adversary_2", "agent_0")
    assert env.obs_dims == (16, 16, 16, 14) and env.max_obs_dim == 16 and env.n_actions == (5,) * 4
    assert env.default_params.max_steps == 10 and env.jaxmarl_env.max_steps == 9
    tl = TimeLimit(env)
    keys = jax.random.split(jax.random.PRNGKey(0), 5)
    obs, st = jax.jit(jax.vmap(tl.reset))(keys)
    assert obs.shape == (5, 4, 16) and obs.dtype == jnp.float32 and st.env_state.t.dtype == jnp.int32
    step = jax.jit(jax.vmap(tl.step))
    actions = jnp.zeros((5, 4), jnp.int32)
    for _ in range(10):
        obs, st, reward, done, info = step(keys, st, actions)
    assert reward.shape == (5, 4) and reward.dtype == jnp.float32 and done.dtype == jnp.bool_
    assert info["truncated"].all() and (st.env_state.t == 0).all()
    # A changed time limit through the params, as the trainer does.
    params = env.default_params.replace(max_steps=3)
    obs, st = jax.vmap(lambda k: tl.reset(k, params))(keys)
    step3 = jax.jit(jax.vmap(lambda k, s, a: tl.step(k, s, a, params)))
    for _ in range(3):
        obs, st, reward, done, info = step3(keys, st, actions)
    assert info["truncated"].all()


def test_different_action_counts():
    env = envs_jax.make("jaxmarl:MPE_simple_speaker_listener_v4")
    check_env(env, "speaker_listener")
    assert env.agents == ("speaker_0", "listener_0")
    assert env.n_actions == (3, 5) and env.obs_dims == (3, 11) and env.max_obs_dim == 11
    assert not env.has_avail_actions and not hasattr(env, "avail_actions")
    assert not hasattr(TimeLimit(env), "avail_actions")
    obs, st = env.reset(jax.random.PRNGKey(0))
    assert obs.shape == (2, 11) and not obs[0, 3:].any()
    obs, st, reward, done, info = jax.jit(env.step)(jax.random.PRNGKey(1), st, jnp.array([2, 4]))
    assert not obs[0, 3:].any() and int(st.t) == 1 and not done.any()


def test_smax_both_teams_and_avail_padding():
    env = JaxMARLEnv("SMAX", scenario="2s3z")  # 2 stalkers + 3 zealots a side: 10 agents
    check_env(env, "SMAX 2s3z")
    assert env.n_agents == 10 and env.default_params.max_steps == 100 and env.jaxmarl_env.max_steps == 99
    _, st = env.reset(jax.random.PRNGKey(0))
    avail = env.avail_actions(st)
    theirs = env.jaxmarl_env.get_avail_actions(st.inner)
    assert avail.shape == (10, max(env.n_actions)) and avail.dtype == jnp.bool_
    for i, a in enumerate(env.agents):
        np.testing.assert_array_equal(avail[i, :env.n_actions[i]], np.asarray(theirs[a]) > 0)
        assert not avail[i, env.n_actions[i]:].any()


@pytest.mark.parametrize("name, kwargs, words", [
    ("MPE_nope_v0", {}, ["unknown JaxMARL environment 'MPE_nope_v0'", "MPE_simple_spread_v3", "HeuristicEnemySMAX"]),
    ("SMAX", dict(scenario="3m", not_a_keyword=1), ["bad keyword arguments for JaxMARL environment SMAX",
                                                    "not_a_keyword"]),
    ("MPE_simple_spread_v3", dict(num_agent=4), ["bad keyword arguments for JaxMARL environment "
                                                 "MPE_simple_spread_v3", "'num_agent'"]),
    ("HeuristicEnemySMAX", dict(scenario="4m"), ["unknown SMAX map '4m'", "3m", "5m_vs_6m"]),
    ("MPE_simple_spread_v3", dict(action_type="Continuous"), [
        "MPE_simple_spread_v3 has continuous actions outside [-1, 1] (agent agent_0: Box(low=0.0, high=1.0",
        "emit action vectors in [-1, 1]"]),
    ("SMAX", dict(scenario="3m", action_type="continuous"), [
        "SMAX has continuous actions outside [-1, 1] (agent ally_0: Box("]),
    ("MPE_simple_spread_v3", dict(max_steps=0), ["MPE_simple_spread_v3", "max_steps must be >= 1"]),
])
def test_bad_inputs(name, kwargs, words):
    with pytest.raises(ValueError) as e:
        envs_jax.make("jaxmarl:" + name, **kwargs)
    msg = str(e.value)
    assert "\n" not in msg
    for w in words:
        assert w in msg, (w, msg)


def test_known_mpe_keywords_pass():
    """Keywords JaxMARL's MPE reads from its **kwargs are accepted (the unknown-keyword check knows them)."""
    env = JaxMARLEnv("MPE_simple_spread_v3", num_agents=4, damping=0.3, max_steps=7)
    assert env.n_agents == 4 and env.jaxmarl_env.damping == 0.3 and env.default_params.max_steps == 7


def test_import_without_jaxmarl():
    """Without jaxmarl, ``import envs_jax`` works and the adapter says how to install it."""
    code = (
        "import sys; sys.modules['jaxmarl'] = None\n"  # import jaxmarl now raises ImportError
        "import envs_jax\n"
        "assert envs_jax.make('coop_nav').n_agents == 3\n"
        "try:\n"
        "    envs_jax.make('jaxmarl:MPE_simple_spread_v3')\n"
        "except ValueError as e:\n"
        "    print(e)\n"
    )
    root = pathlib.Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, timeout=120,
                         env={**os.environ, "PYTHONPATH": str(root), "JAX_PLATFORMS": "cpu"})
    assert out.returncode == 0, out.stderr
    assert "pip install -e '.[jaxmarl]'" in out.stdout and "jaxmarl" in out.stdout



# ---------------------------------------------------------------- multi-agent brax
def _mujoco_major() -> int:
    import mujoco

    return int(str(mujoco.__version__).split(".")[0])


MUJOCO_4 = pytest.mark.skipif("_mujoco_major() < 4", reason="mujoco 3 installed: MA-brax tasks are built, "
                                                              "not refused (test_mabrax_follows_the_protocol runs)")
MUJOCO_3 = pytest.mark.skipif("_mujoco_major() >= 4", reason="mujoco 4 installed: MA-brax tasks need mujoco 3 "
                                                             "(pip install -e '.[mabrax]'); the refusal is tested")


@MUJOCO_4
def test_mabrax_is_refused_in_one_line_under_mujoco_4():
    """On mujoco 4 (what ``brax>=0.14.2`` installs by default) an MA-brax task is refused in one line
    naming the pin."""
    with pytest.raises(ValueError) as e:
        envs_jax.make("jaxmarl:ant_4x2")
    msg = str(e.value)
    assert "\n" not in msg and "needs mujoco 3.x" in msg and "geom_solmix" in msg and "[mabrax]" in msg


@MUJOCO_3
def test_mabrax_follows_the_protocol():
    """On mujoco 3 (``pip install -e '.[mabrax]'``) ``ant_4x2`` follows the protocol with continuous actions,
    and one step is JaxMARL's ``step_env`` on the same key and the per-agent actions."""
    env = envs_jax.make("jaxmarl:ant_4x2", max_steps=30)
    check_env(env)
    assert env.continuous_actions and env.action_dims == (2,) * 4 and env.obs_dims == (18,) * 4
    assert env.ends_early and not env.has_avail_actions and env.default_params.max_steps == 30
    assert not hasattr(env, "n_actions")
    assert env.jaxmarl_env.auto_reset is False and env.jaxmarl_env.episode_length is None
    assert envs_jax.make("jaxmarl:halfcheetah_6x1").ends_early is False
    assert envs_jax.make("jaxmarl:walker2d_2x3").default_params.max_steps == 1000
    key = jax.random.PRNGKey(0)
    obs, state = env.reset(key)
    actions = jax.random.uniform(jax.random.PRNGKey(1), (4, 2), minval=-1, maxval=1)
    obs2, state2, reward, done, _ = jax.jit(env.step)(key, state, actions)
    their_obs, _, their_reward, their_done, _ = jax.jit(env.jaxmarl_env.step_env)(
        key, state.inner, {a: actions[i] for i, a in enumerate(env.agents)})
    for i, a in enumerate(env.agents):
        np.testing.assert_allclose(obs2[i], their_obs[a], rtol=1e-6)
        np.testing.assert_allclose(reward[i], their_reward[a], rtol=1e-6)
    assert bool(done[0]) == bool(their_done["__all__"]) and int(state2.t) == 1
    with pytest.raises(ValueError, match=r"ant_4x2 takes float action vectors \[4, 2\], got int32\[4\]"):
        jax.jit(env.step)(key, state, jnp.zeros((4,), jnp.int32))  # discrete actions for a continuous task


@pytest.mark.parametrize("kwargs, words", [
    (dict(auto_reset=True), "auto_reset cannot be given"),
    (dict(episode_length=100), "give the time limit as max_steps"),
])
def test_mabrax_refuses_its_own_reset_and_time_limit(kwargs, words):
    with pytest.raises(ValueError) as e:
        envs_jax.make("jaxmarl:ant_4x2", **kwargs)
    msg = str(e.value)
    assert "\n" not in msg
    assert words in msg  # checked before the mujoco version: on mujoco 4 too
