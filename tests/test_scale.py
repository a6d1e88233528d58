"""Many agents: the scaled sizes build, train a few batches and checkpoint; 2-byte buffer observations;
the memory check says what to lower; the scaling benchmark reports sizes it cannot run."""
from __future__ import annotations

import csv
import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_jax
from envs_jax import ctc
from maac_jax import MAACConfig, TrainConfig, default_config, get_method, make_train
from maac_jax.buffer import ReplayBuffer, available_memory_bytes, check_buffer_fits
from maac_jax.metrics import metric_rows
from maac_jax.runner import Run, RunOptions

CTC_SIZES = (16, 32, 64)
RT_PAIRS = (8, 16, 32)


# -- sizes -------------------------------------------------------------------------------------
@pytest.mark.parametrize("n", CTC_SIZES)
def test_ctc_presets_keep_three_collectors_per_deposit(n):
    env = envs_jax.make("ctc", n_agents=n)
    c, d = 3 * n // 4, n // 4
    assert (env.n_collectors, env.n_deposits, env.n_treasures, env.n_colours) == (c, d, c, d)
    # 7 nearest others (4 + 2 colours each) and 7 nearest treasures (2 + colours): bounded entities.
    assert env.obs_dims == (46 + 22 * d,) * c + (46 + 21 * d,) * d


@pytest.mark.parametrize("p", RT_PAIRS)
def test_rover_tower_pairs_keep_the_papers_six_landmarks(p):
    env = envs_jax.make("rover_tower", n_pairs=p)
    assert (env.n_agents, env.n_landmarks) == (2 * p, 6)
    assert env.obs_dims == (p + 9,) * p + (p + 4,) * p


@pytest.mark.parametrize("name, sizes", [("ctc", {"n_agents": n}) for n in CTC_SIZES]
                         + [("rover_tower", {"n_pairs": p}) for p in RT_PAIRS])
def test_many_agent_sizes_build(name, sizes):
    """reset and step of two vmapped rollouts (traced, not compiled: shapes and dtypes)."""
    tl = envs_jax.TimeLimit(envs_jax.make(name, **sizes))
    a, d = tl.n_agents, tl.max_obs_dim
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    obs, state = jax.eval_shape(jax.vmap(tl.reset), keys)
    assert obs.shape == (2, a, d) and obs.dtype == jnp.float32
    obs, state, reward, done, info = jax.eval_shape(jax.vmap(tl.step), keys, state, jnp.zeros((2, a), jnp.int32))
    assert obs.shape == info["next_obs"].shape == (2, a, d)
    assert reward.shape == done.shape == (2, a)


def test_post_step_scan_equals_the_unrolled_loop(monkeypatch):
    """Above UNROLL_TREASURES the treasures are visited under lax.scan: same numbers, bit for bit."""
    env = ctc.CooperativeTreasureCollection(  # big treasures and deposits: many pick-ups, drops, ties
        n_collectors=6, n_deposits=2, treasure_size=0.6, deposit_size=0.5)
    tl = envs_jax.TimeLimit(env)
    rng = np.random.default_rng(0)
    actions = jnp.asarray(rng.integers(0, 5, (12, 6, env.n_agents)), jnp.int32)

    def make_rollout():
        def rollout():
            def body(s, xs):
                k, a = xs
                obs, s, r, _, info = jax.vmap(tl.step)(jax.random.split(k, 6), s, a)
                return s, (obs, r, s.env_state.holding, s.env_state.treasure_colour, s.env_state.treasure_alive)

            _, s = jax.vmap(tl.reset)(jax.random.split(jax.random.PRNGKey(1), 6))
            return jax.lax.scan(body, s, (jax.random.split(jax.random.PRNGKey(2), 12), actions))[1]

        return rollout  # a new function each time: jit traces it again and reads UNROLL_TREASURES

    unrolled = jax.jit(make_rollout())()
    monkeypatch.setattr(ctc, "UNROLL_TREASURES", 0)
    scanned = jax.jit(make_rollout())()
    assert int(np.sum(np.asarray(unrolled[2]) >= 0)) > 20  # collectors did pick treasures up
    for x, y in zip(unrolled, scanned):
        np.testing.assert_array_equal(x, y)


# -- short runs and checkpoints ----------------------------------------------------------------
def tiny(env: str, sizes: dict, **kw) -> TrainConfig:
    return get_method("maac").make_config(**{**dict(
        env=env, env_kwargs=sizes, n_rollouts=2, episode_length=4, buffer_size=2 * 16,
        batch_size=8, steps_per_update=4, num_updates=1, pol_hidden_dim=8, critic_hidden_dim=8, attend_heads=2),
        **kw})


def train_and_resume(config: TrainConfig, tmp_path, n_episodes: int = 2 * 2):
    options = RunOptions(n_episodes=n_episodes, n_seeds=1, chunk_batches=1, checkpoint_every=1, progress=False,
                         plot=False)
    n_batches = options.n_batches(config)
    run = Run.create(config, options, tmp_path / "run")
    run.train()
    rows = (tmp_path / "run" / "metrics.csv").read_text().splitlines()
    assert len(rows) == 1 + n_batches
    resumed = Run.resume(tmp_path / "run")
    assert resumed.batches_done == n_batches
    for x, y in zip(jax.tree.leaves(run.state), jax.tree.leaves(resumed.state)):
        assert x.dtype == y.dtype
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    return run


def test_many_agents_train_checkpoint_and_bfloat16_stays_close(tmp_path):
    """Rover-Tower with 8 pairs (16 agents) trains two tiny batches and checkpoints, with bfloat16 buffer
    observations; the same run with float32 ones has the same schedule and returns before the first
    update, and losses within 5 % (atol 1e-3) after it (the rollouts act on float32 observations
    either way; only the sampled batches are rounded)."""
    config, n_episodes = tiny("rover_tower", {"n_pairs": 8}, batch_size=10, buffer_dtype="bfloat16"), 2 * 3
    run = train_and_resume(config, tmp_path, n_episodes=n_episodes)
    assert run.state.buffer.obs.dtype == jnp.bfloat16
    with open(tmp_path / "run" / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    trainer = make_train(config.replace(buffer_dtype="float32"))
    n_batches = n_episodes // config.n_rollouts
    _, m32 = jax.jit(functools.partial(trainer.train, n_batches=n_batches))(jax.random.PRNGKey(config.seed))
    rows32 = metric_rows(jax.tree.map(lambda x: np.asarray(x)[None], m32), 0, config, [config.seed], 0.0,
                         trainer.metric_names)
    updates = [int(r["updates_in_batch"]) for r in rows]
    assert updates == [r["updates_in_batch"] for r in rows32] and updates[0] == 0 and sum(updates) > 0
    losses = [c for c in rows[0] if c.split("_agent")[0] in ("critic_loss", "policy_loss", "entropy")]
    assert len(losses) == 1 + 2 * 16
    for c in rows[0]:
        if c == "wall_time":
            continue
        x = np.array([float(r[c]) for r in rows32])
        y = np.array([float(r[c]) for r in rows])
        if c in losses:
            assert not np.array_equal(x[1:], y[1:]), c  # the dtype is really used
            np.testing.assert_allclose(y[1:], x[1:], rtol=5e-2, atol=1e-3, err_msg=c)
        elif c.startswith("return"):  # the same until the first update
            np.testing.assert_array_equal(y[:1], x[:1], err_msg=c)


@pytest.mark.slow
@pytest.mark.parametrize("env, sizes", [("ctc", {"n_agents": 16}), ("ctc", {"n_agents": 32}),
                                        ("ctc", {"n_agents": 64}), ("rover_tower", {"n_pairs": 16}),
                                        ("rover_tower", {"n_pairs": 32})])
def test_larger_sizes_train_and_checkpoint(tmp_path, env, sizes):
    run = train_and_resume(tiny(env, sizes, buffer_dtype="bfloat16"), tmp_path)
    assert int(run.state.n_updates[0]) > 0


# -- 2-byte observations -----------------------------------------------------------------------
def filled(dtype: str):
    buf = ReplayBuffer(capacity_steps=12, n_rollouts=3, n_agents=4, obs_dim=5, episode_length=4, obs_dtype=dtype)
    rng = np.random.default_rng(0)
    state = buf.init()
    add = jax.jit(buf.add)
    for k in range(15):
        obs, nxt = (jnp.asarray(rng.normal(0, 3, (3, 4, 5)), jnp.float32) for _ in range(2))
        state = add(state, k, obs, jnp.zeros((3, 4), jnp.int32), jnp.asarray(rng.normal(size=(3, 4)), jnp.float32),
                    nxt)
    return buf, state


@pytest.mark.parametrize("dtype, eps", [("bfloat16", 2.0**-8), ("float16", 2.0**-11)])
def test_two_byte_observations_halve_the_buffer_within_their_precision(dtype, eps):
    (b32, s32), (b16, s16) = filled("float32"), filled(dtype)
    assert s16.obs.dtype == s16.final_obs.dtype == jnp.dtype(dtype)
    key = jax.random.PRNGKey(3)
    x, y = b32.sample(s32, key, 14, 256), b16.sample(s16, key, 14, 256)
    for field in ("obs", "next_obs"):
        a, b = np.asarray(getattr(x, field)), np.asarray(getattr(y, field))
        assert b.dtype == np.float32
        np.testing.assert_array_less(np.abs(b - a), eps * np.abs(a) + 1e-30)  # round to nearest: within eps
        assert not np.array_equal(a, b)
    np.testing.assert_array_equal(x.reward, y.reward)  # rewards (and their statistics) stay float32
    np.testing.assert_array_equal(x.action, y.action)
    # Memory: 2 instead of 4 bytes per observation value; at 64-agent CTC (D = 398), 0.504 of float32.
    assert b16.nbytes() == b32.nbytes() - 2 * (b32.slots + b32.n_final) * 3 * 4 * 5
    big = [ReplayBuffer(10**6 // 12, 12, 64, 398, 100, d).nbytes() for d in ("float32", dtype)]
    assert big[1] / big[0] < 0.51


def test_bad_buffer_dtype_names_the_field():
    with pytest.raises(ValueError, match="buffer_dtype"):
        TrainConfig(method=MAACConfig(), buffer_dtype="float64")
    with pytest.raises(ValueError, match="obs_dtype"):
        ReplayBuffer(4, 2, 2, 3, 2, obs_dtype="int8")


# -- the memory check --------------------------------------------------------------------------
def test_memory_check_names_the_largest_buffer_size_that_fits():
    buf = ReplayBuffer(10**6 // 12, 12, 64, 398, 100)  # 64-agent CTC at the paper's buffer: ~102 GB
    free = 20 * 2**30
    with pytest.raises(ValueError) as err:
        check_buffer_fits(buf, 2, free=free)
    msg = str(err.value)
    assert "lower buffer_size to at most" in msg and "--buffer-dtype bfloat16" in msg and "for 2 buffers" in msg
    limit = int(msg.split("at most ")[1].split(" ")[0].replace(",", ""))
    assert limit % 12 == 0

    def fits(transitions, dtype="float32"):
        b = ReplayBuffer(transitions // 12, 12, 64, 398, 100, dtype)
        return 2 * b.nbytes() <= 0.8 * free

    assert fits(limit) and not fits(limit + 12)
    check_buffer_fits(ReplayBuffer(limit // 12, 12, 64, 398, 100), 2, free=free)  # the advice works
    with pytest.raises(ValueError) as err:  # a bfloat16 buffer is not told to use bfloat16
        check_buffer_fits(ReplayBuffer(10**6 // 12, 12, 64, 398, 100, "bfloat16"), 1, free=free)
    assert "lower buffer_size to at most" in str(err.value) and "--buffer-dtype" not in str(err.value)
    with pytest.raises(ValueError, match="lower n_rollouts"):
        check_buffer_fits(buf, 1, free=1000)


def test_the_papers_buffer_at_64_agents_is_refused_with_the_advice():
    config = default_config("ctc", env_kwargs={"n_agents": 64})
    if 102e9 <= 0.8 * (available_memory_bytes() or float("inf")):
        pytest.skip("this machine holds a 102 GB buffer")
    with pytest.raises(ValueError, match=r"needs .* GiB.*lower buffer_size to at most [0-9,]+ .*bfloat16"):
        make_train(config)


# -- the scaling benchmark ---------------------------------------------------------------------
def test_scaling_benchmark_reports_what_it_cannot_run(tmp_path, capsys):
    """A size past the time limit is reported, the larger ones not tried; an unregistered method is a note."""
    from benchmarks import scaling

    assert scaling.main(["--env", "rover_tower", "--rover-tower-sizes", "2", "4", "--methods", "maac", "no_such",
                         "--timeout", "0.5", "--quick", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "'no_such' is not registered" in out
    rows = json.loads((tmp_path / "scaling.json").read_text())["rows"]
    assert [(r["size"], r["status"]) for r in rows] == [(2, "timeout (> 0.5 s)"), (4, "not tried (size 2 timeout)")]
    assert rows[1]["bytes_per_transition_bfloat16"] < 0.6 * rows[1]["bytes_per_transition_float32"]
    assert [r["critic_hidden"] for r in rows] == [128, 128]
    assert (tmp_path / "scaling.png").exists()


def test_the_matched_concatenating_critic_narrows_as_agents_grow():
    """At MAAC's parameter count, MADDPG+SAC's critic (one input of every agent's observation and action)
    gets narrower with every agent; MAAC's per-agent encoders keep their width."""
    from benchmarks import scaling

    widths = [scaling.critic_hidden("maddpg_sac", "ctc", n) for n in (4, 8, 16)]
    assert widths[0] > widths[1] > widths[2] > 0
    assert {scaling.critic_hidden("maac", "ctc", n) for n in (4, 16)} == {128}
