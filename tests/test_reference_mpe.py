"""Our particle environments against the authors' fork, run side by side (opt-in).

The scenario tests (``test_ctc.py``, ``test_rover_tower.py``,
``test_coop_nav.py``, ``test_continuous_env.py``) hold our environments
against hand-worked numbers; this file runs the code that produced the
paper's numbers, `shariqiqbal2810/multiagent-particle-envs` (the fork:
``multiagent/core.py``, ``multiagent/environment.py``) with the scenarios of
`shariqiqbal2810/MAAC` (``envs/mpe_scenarios/``), next to ours and compares
every observation, reward, position and velocity, in both of the fork's
action modes::

    pip install gymnasium seaborn   # the fork needs gym (a gymnasium shim stands in) and seaborn
    git clone https://github.com/shariqiqbal2810/multiagent-particle-envs /path/to/mpe
    git clone https://github.com/shariqiqbal2810/MAAC /path/to/MAAC
    export MPE_REFERENCE_DIR=/path/to/mpe MAAC_REFERENCE_DIR=/path/to/MAAC
    python -m pytest -m reference tests/test_reference_mpe.py

Without both variables (or with a checkout that lacks the files) every test
fails with a message naming what is missing, as the other reference tests
do: selected explicitly, they never skip.  Nothing of the reference code is in this
repository: it is imported from those directories at run time.

Per task (``coop_nav`` = ``simple_spread``, ``ctc`` =
``fullobs_collect_treasure``, ``rover_tower`` = ``multi_speaker_listener``)
and mode (``discrete_action=True``: one-hot 5-vectors for the fork, integers
for us; ``discrete_action=False``: our ``continuous=True``, float vectors),
10,000 steps in episodes of our ``default_max_steps``:

- the fork's environment is built as MAAC's ``utils/make_env.py`` builds it
  (scenario ``make_world``, ``MultiAgentEnv(world, reset_world, reward,
  observation, post_step_callback=scenario.post_step if it has one,
  discrete_action=...)``), seeded through numpy's global generator;
- at every episode start the fork is reset and its world copied into our
  state (our reset draws differently, so only the dynamics are compared) and
  our observation function must give the fork's reset observation;
- both are stepped with the same random actions (continuous: uniform in
  [-1, 1], a quarter of the steps in [-2, 2] since neither side clips; Rover-
  Tower's towers send random real 5-vectors and a rover's action entries
  beyond its 2 are random junk that must be ignored);
- every observation (the first ``obs_dims[i]`` entries; our padding must be
  zero), reward, position and velocity (and Rover-Tower's communication
  state) must agree to 1e-5 (absolute, plus 1e-5 relative);
- CTC's post-step hook is random where a treasure respawns: after each step
  the deterministic part must agree (which treasures are alive, i.e. were
  collected or respawned, who holds what, where the treasures that did not
  respawn are, parked at (-999, -999) included, and their colours), ours
  must have respawned the same treasures inside [-0.95, 0.95]^2, and then
  the fork's respawned positions and colours are copied into our state so
  the two runs stay in step.

Our side runs in float64 (``jax.enable_x64`` scoped to each test), each
episode one jitted ``lax.scan`` of the plain (single-environment) ``step``.
"""
from __future__ import annotations

import importlib.util
import os
import sys
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_jax
from envs_jax import CoopNavState, CTCState, RoverTowerState

pytestmark = pytest.mark.reference

N_STEPS = 10_000  # per task and mode
ATOL = RTOL = 1e-5
LARGE_FRACTION = 0.25  # of the continuous steps draw their entries in [-2, 2] instead of [-1, 1]

# Where make_env finds each scenario: simple_spread in the fork's own
# multiagent/scenarios, the other two in MAAC's envs/mpe_scenarios.
SCENARIOS = {
    "coop_nav": ("MPE_REFERENCE_DIR", os.path.join("multiagent", "scenarios", "simple_spread.py")),
    "ctc": ("MAAC_REFERENCE_DIR", os.path.join("envs", "mpe_scenarios", "fullobs_collect_treasure.py")),
    "rover_tower": ("MAAC_REFERENCE_DIR", os.path.join("envs", "mpe_scenarios", "multi_speaker_listener.py")),
}
SEEDS = {"coop_nav": 11, "ctc": 12, "rover_tower": 13}


# ------------------------------------------------------------------ the fork
def _gym_shim() -> dict:
    """``gym`` modules backed by gymnasium's (the fork only uses ``gym.Env``, ``gym.spaces`` and ``register``)."""
    import gymnasium
    import gymnasium.envs.registration
    import gymnasium.spaces

    gym = types.ModuleType("gym")
    gym.Env, gym.spaces, gym.envs = gymnasium.Env, gymnasium.spaces, gymnasium.envs
    return {"gym": gym, "gym.spaces": gymnasium.spaces, "gym.envs": gymnasium.envs,
            "gym.envs.registration": gymnasium.envs.registration}


@pytest.fixture(scope="module")
def fork():
    """``(MultiAgentEnv, {task: scenario file})`` from the checkouts, or a failure naming what is missing."""
    dirs = {var: os.environ.get(var) for var in ("MPE_REFERENCE_DIR", "MAAC_REFERENCE_DIR")}
    unset = [var for var, path in dirs.items() if not path]
    if unset:
        pytest.fail(f"set {' and '.join(unset)} (MPE_REFERENCE_DIR: a checkout of "
                    "https://github.com/shariqiqbal2810/multiagent-particle-envs, MAAC_REFERENCE_DIR: one of "
                    "https://github.com/shariqiqbal2810/MAAC) to run the fork side by side with ours")
    needed = [("MPE_REFERENCE_DIR", os.path.join("multiagent", "environment.py"))] + list(SCENARIOS.values())
    missing = [f"{dirs[var]}/{rel}" for var, rel in needed if not os.path.isfile(os.path.join(dirs[var], rel))]
    if missing:
        pytest.fail(f"not a checkout of the fork / of MAAC: missing {', '.join(missing)}")
    try:
        import seaborn  # noqa: F401  (the fork's core.py imports it, for colours)
    except ImportError:
        pytest.fail("the fork's multiagent/core.py imports seaborn: pip install seaborn")

    shim = {}
    try:
        import gym  # noqa: F401
    except ImportError:
        try:
            shim = _gym_shim()
        except ImportError:
            pytest.fail("the fork needs gym, or gymnasium for a shim: pip install gymnasium")
    saved = {name: sys.modules.get(name) for name in shim}
    sys.modules.update(shim)
    sys.path.insert(0, dirs["MPE_REFERENCE_DIR"])
    try:
        from multiagent.environment import MultiAgentEnv
    except Exception as e:  # noqa: BLE001
        pytest.fail(f"cannot import the fork's multiagent.environment from {dirs['MPE_REFERENCE_DIR']}: "
                    f"{type(e).__name__}: {e}")
    finally:
        sys.path.remove(dirs["MPE_REFERENCE_DIR"])
        for name, module in saved.items():  # the fork keeps its references; nothing else sees the shim
            if module is None:
                sys.modules.pop(name, None)
            else:
                sys.modules[name] = module
    return MultiAgentEnv, {task: os.path.join(dirs[var], rel) for task, (var, rel) in SCENARIOS.items()}


def _make_fork_env(fork, task: str, discrete: bool):
    """The fork's environment as MAAC's ``utils/make_env.py`` builds it (benchmark off)."""
    multi_agent_env, paths = fork
    spec = importlib.util.spec_from_file_location(f"_reference_scenario_{task}", paths[task])
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)  # make_env's scenarios.load(name).Scenario(), without the imp module
    scenario = module.Scenario()
    world = scenario.make_world()
    post_step = scenario.post_step if hasattr(scenario, "post_step") else None
    return multi_agent_env(world, reset_callback=scenario.reset_world, reward_callback=scenario.reward,
                           observation_callback=scenario.observation, post_step_callback=post_step,
                           discrete_action=discrete)


def _fork_actions(task: str, env, actions: np.ndarray, discrete: bool) -> list:
    """Our actions of one step as the fork takes them, fresh arrays (its ``_set_action`` scales ``u`` in place)."""
    if discrete:
        return [np.eye(5)[a] for a in actions]
    n_movers = env.n_pairs if task == "rover_tower" else env.n_agents
    return [np.array(a[:2]) if i < n_movers else np.array(a[:5]) for i, a in enumerate(actions)]


def _world_state(task: str, env, world) -> dict:
    """The fork's world in our state's layout (numpy, float64)."""
    s = dict(p_pos=np.array([e.state.p_pos for e in world.entities], np.float64),
             p_vel=np.array([e.state.p_vel for e in world.entities], np.float64))
    if task == "ctc":
        # entities: collectors 0..C-1, deposits C..A-1 (world.agents), treasures (world.landmarks)
        s["holding"] = np.array([-1 if a.holding is None else a.holding for a in world.agents], np.int32)
        s["treasure_colour"] = np.array([t.type for t in world.landmarks], np.int32)
        s["treasure_alive"] = np.array([t.alive for t in world.landmarks], bool)
    elif task == "rover_tower":
        # agents: listeners (our rovers) 0..P-1, then speakers (our towers); speaker i is our tower i
        s["c"] = np.array([a.state.c for a in world.agents], np.float64)
        s["tower_rover"] = np.array([sp.listen_ind for sp in world.speakers], np.int32)
        s["tower_goal"] = np.array([[l is sp.goal_b for l in world.landmarks].index(True)
                                    for sp in world.speakers], np.int32)
    return s


def _padded(obs_list, width: int) -> np.ndarray:
    out = np.zeros((len(obs_list), width))
    for i, o in enumerate(obs_list):
        out[i, :len(o)] = o
    return out


def _draw_actions(rng, task: str, env, n_steps: int, discrete: bool) -> np.ndarray:
    a = env.n_agents
    if discrete:
        return rng.integers(0, 5, (n_steps, a)).astype(np.int32)
    width = max(env.action_dims)
    scale = np.where(rng.random(n_steps) < LARGE_FRACTION, 2.0, 1.0)[:, None, None]
    acts = rng.uniform(-1.0, 1.0, (n_steps, a, width)) * scale
    if task == "rover_tower":  # a rover's entries beyond its 2 are ignored: fill them with junk
        acts[:, :env.n_pairs, 2:] = rng.uniform(-50.0, 50.0, (n_steps, env.n_pairs, width - 2))
    return acts


def run_fork(fork, task: str, discrete: bool, n_steps: int = N_STEPS, seed: int | None = None) -> dict:
    """Runs the fork for ``n_steps`` steps in episodes of our ``default_max_steps``; everything recorded."""
    env = envs_jax.make(task, continuous=not discrete)
    seed = SEEDS[task] if seed is None else seed
    length = env.default_max_steps
    n_episodes = -(-n_steps // length)
    saved = np.random.get_state()
    np.random.seed(seed)  # the fork's (and its scenarios') only source of randomness
    try:
        ref = _make_fork_env(fork, task, discrete)
        rng = np.random.default_rng(seed)  # the actions, a stream of their own
        rec = dict(init=[], obs0=[], actions=[], obs=[], reward=[], post=[])
        for _ in range(n_episodes):
            obs0 = ref._reset()
            rec["init"].append(_world_state(task, env, ref.world))
            rec["obs0"].append(_padded(obs0, env.max_obs_dim))
            actions = _draw_actions(rng, task, env, length, discrete)
            rec["actions"].append(actions)
            obs, reward, post = [], [], []
            for t in range(length):
                o, r, _, _ = ref._step(_fork_actions(task, env, actions[t], discrete))
                obs.append(_padded(o, env.max_obs_dim))
                reward.append(np.asarray(r, np.float64))
                post.append(_world_state(task, env, ref.world))
            rec["obs"].append(obs)
            rec["reward"].append(reward)
            rec["post"].append({k: np.stack([p[k] for p in post]) for k in post[0]})
    finally:
        np.random.set_state(saved)
    out = {k: np.stack(v) for k, v in rec.items() if k not in ("init", "post")}
    out["init"] = {k: np.stack([s[k] for s in rec["init"]]) for k in rec["init"][0]}
    out["post"] = {k: np.stack([s[k] for s in rec["post"]]) for k in rec["post"][0]}
    out["obs_dims"] = [len(o) for o in obs0]
    return out


# ------------------------------------------------------------------ our side
STATES = {"coop_nav": CoopNavState, "ctc": CTCState, "rover_tower": RoverTowerState}


def _our_state(task: str, init: dict, dtype):
    fields = {k: jnp.asarray(v, dtype) if v.dtype == np.float64 else jnp.asarray(v) for k, v in init.items()}
    return STATES[task](t=jnp.zeros((), jnp.int32), **fields)


def _observe(env, state):
    if env.name == "ctc":
        return env._observe(state, env._geometry(state))  # what reset and step observe
    return env._observe(state)


def our_episodes(task: str, rec: dict, discrete: bool, dtype=np.float64) -> dict:
    """Our environment over the fork's episodes, from the fork's initial states and with its actions.

    One jitted ``lax.scan`` of the plain ``step`` per episode.  CTC: after
    each step the treasures that respawned (dead before the step) take the
    fork's respawned position and colour; everything recorded is before
    that copy.
    """
    env = envs_jax.make(task, continuous=not discrete)
    a = env.n_agents

    def episode(state, keys, actions, fork_pos, fork_colour):
        obs0 = _observe(env, state)

        def body(s, x):
            key, act, pos, colour = x
            obs, s2, reward, done, _ = env.step(key, s, act)
            out = dict(obs=obs, reward=reward, done=done, t=s2.t, p_pos=s2.p_pos, p_vel=s2.p_vel)
            if task == "ctc":
                out.update(holding=s2.holding, treasure_alive=s2.treasure_alive,
                           treasure_colour=s2.treasure_colour)
                respawned = ~s.treasure_alive
                treasure_pos = jnp.where(respawned[:, None], pos[a:].astype(s2.p_pos.dtype), s2.p_pos[a:])
                s2 = s2.replace(p_pos=jnp.concatenate([s2.p_pos[:a], treasure_pos]),
                                treasure_colour=jnp.where(respawned, colour, s2.treasure_colour))
            elif task == "rover_tower":
                out.update(c=s2.c)
            return s2, out

        _, outs = jax.lax.scan(body, state, (keys, actions, fork_pos, fork_colour))
        return obs0, outs

    run = jax.jit(episode)
    n_episodes, length = rec["actions"].shape[:2]
    keys = jax.random.split(jax.random.PRNGKey(0), n_episodes * length).reshape(n_episodes, length, -1)
    fork_colour = rec["post"].get("treasure_colour", np.zeros((n_episodes, length, 1), np.int32))
    results = []
    for e in range(n_episodes):
        init = {k: v[e] for k, v in rec["init"].items()}
        actions = rec["actions"][e] if discrete else rec["actions"][e].astype(dtype)
        results.append(jax.device_get(run(_our_state(task, init, dtype), keys[e], actions,
                                          rec["post"]["p_pos"][e].astype(dtype), fork_colour[e])))
    obs0 = np.stack([r[0] for r in results])
    outs = {k: np.stack([r[1][k] for r in results]) for k in results[0][1]}
    return dict(obs0=obs0, **outs)


# ------------------------------------------------------------------ checks
def _first_mismatch(what: str, ours, ref, axes: str, exact: bool = False) -> str | None:
    ours, ref = np.asarray(ours), np.asarray(ref)
    if ours.shape != ref.shape:
        return f"{what}: shape {ours.shape}, the fork's {ref.shape}"
    bad = (ours != ref) if exact else ~np.isclose(ours, ref, rtol=RTOL, atol=ATOL)
    if not bad.any():
        return None
    idx = tuple(int(i) for i in np.argwhere(bad)[0])
    diff = "" if exact else f", max |diff| {np.nanmax(np.abs(ours.astype(float) - ref.astype(float))):.3g}"
    return (f"{what}: {int(bad.sum())} of {bad.size} entries differ{diff}; first at {axes} = {idx}: "
            f"ours {ours[idx]!r}, the fork's {ref[idx]!r}")


def compare(task: str, rec: dict, ours: dict, discrete: bool) -> tuple[list[str], dict]:
    """Every disagreement (a message per quantity), and the largest absolute differences."""
    env = envs_jax.make(task, continuous=not discrete)
    a = env.n_agents
    dims = list(env.obs_dims)
    problems = []

    def check(what, o, r, axes="(episode, step, agent, entry)", exact=False):
        msg = _first_mismatch(what, o, r, axes, exact)
        if msg:
            problems.append(msg)

    if rec["obs_dims"] != dims:
        problems.append(f"obs_dims: ours {dims}, the fork's {rec['obs_dims']}")
    width = np.arange(env.max_obs_dim)
    valid = width[None, :] < np.array(dims)[:, None]  # [A, D]
    for name, o, r, axes in (("reset observation", ours["obs0"], rec["obs0"], "(episode, agent, entry)"),
                             ("observation", ours["obs"], rec["obs"], "(episode, step, agent, entry)")):
        check(name, np.where(valid, o, 0.0), r, axes)
        check(f"{name} padding", np.where(valid, 0.0, o), np.zeros_like(o), axes, exact=True)
    check("reward", ours["reward"], rec["reward"], "(episode, step, agent)")
    check("done", ours["done"], np.zeros_like(ours["done"]), "(episode, step, agent)", exact=True)
    length = rec["actions"].shape[1]
    check("t", ours["t"], np.broadcast_to(np.arange(1, length + 1), ours["t"].shape), "(episode, step)",
          exact=True)
    post = rec["post"]
    if task == "ctc":
        c = env.n_collectors
        check("agent positions", ours["p_pos"][:, :, :a], post["p_pos"][:, :, :a])
        check("velocities", ours["p_vel"], post["p_vel"])
        check("holding (after the hook)", ours["holding"], post["holding"], "(episode, step, agent)", exact=True)
        check("treasure alive (after the hook)", ours["treasure_alive"], post["treasure_alive"],
              "(episode, step, treasure)", exact=True)
        # Respawned at this step: the treasures dead before it (none at an episode's first step).
        alive_before = np.concatenate([rec["init"]["treasure_alive"][:, None], post["treasure_alive"][:, :-1]],
                                      axis=1)
        kept = alive_before[..., None]  # [E, T, n_treasures, 1]
        check("positions of the treasures that did not respawn (parked ones included)",
              np.where(kept, ours["p_pos"][:, :, a:], 0.0), np.where(kept, post["p_pos"][:, :, a:], 0.0),
              "(episode, step, treasure, xy)")
        check("colours of the treasures that did not respawn",
              np.where(kept[..., 0], ours["treasure_colour"], 0), np.where(kept[..., 0], post["treasure_colour"], 0),
              "(episode, step, treasure)", exact=True)
        inside = (np.abs(ours["p_pos"][:, :, a:]) <= 0.95).all(-1) & (ours["treasure_colour"] >= 0) & (
            ours["treasure_colour"] < env.n_colours)
        check("respawned treasures inside [-0.95, 0.95]^2 with a valid colour",
              np.where(kept[..., 0], True, inside), np.ones_like(inside), "(episode, step, treasure)", exact=True)
        problems += [] if (post["holding"][..., c:] == -1).all() else ["the fork's deposits hold something"]
    else:
        check("positions", ours["p_pos"], post["p_pos"], "(episode, step, entity, xy)")
        check("velocities", ours["p_vel"], post["p_vel"], "(episode, step, entity, xy)")
    if task == "rover_tower":
        check("communication state c", ours["c"], post["c"], "(episode, step, agent, symbol)")

    def err(o, r, mask=None):
        d = np.abs(np.asarray(o, float) - np.asarray(r, float))
        return float(np.max(np.where(mask, d, 0.0) if mask is not None else d))

    stats = dict(obs=err(ours["obs"], rec["obs"], valid), reward=err(ours["reward"], rec["reward"]),
                 p_vel=err(ours["p_vel"], post["p_vel"]),
                 p_pos=err(ours["p_pos"][:, :, :a], post["p_pos"][:, :, :a]))
    return problems, stats


def _check_counts(task: str, rec: dict, discrete: bool) -> None:
    """The run is what the brief asks: at least N_STEPS steps, large actions included, events happening."""
    n_episodes, length = rec["actions"].shape[:2]
    assert n_episodes * length >= N_STEPS
    if not discrete:
        assert np.abs(rec["actions"]).max() > 1.5  # some entries beyond the policies' [-1, 1]
    if task == "ctc":  # the hook did things: pick-ups, deposits and respawns all happened
        post = rec["post"]
        assert (~post["treasure_alive"]).sum() > 50, "too few pick-ups to exercise the hook"
        held = post["holding"] >= 0
        assert (held[:, :-1] & ~held[:, 1:]).sum() > 5, "too few deposits to exercise the hook"
    if task == "rover_tower":
        assert (rec["reward"] > 0).sum() > 50, "the goal bonus was never paid"


@pytest.mark.parametrize("discrete", [False, True], ids=["continuous", "discrete"])
@pytest.mark.parametrize("task", ["coop_nav", "ctc", "rover_tower"])
def test_matches_the_fork_step_for_step(fork, task, discrete):
    rec = run_fork(fork, task, discrete)
    _check_counts(task, rec, discrete)
    with jax.enable_x64(True):
        ours = our_episodes(task, rec, discrete, np.float64)
    problems, stats = compare(task, rec, ours, discrete)
    mode = "discrete" if discrete else "continuous"
    print(f"{task} {mode}: max |ours - fork| " + ", ".join(f"{k} {v:.2e}" for k, v in stats.items()))
    assert not problems, f"{task}, {mode} mode, against the fork:\n" + "\n".join(problems)
