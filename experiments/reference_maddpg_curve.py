"""The MADDPG authors' own PyTorch code on Cooperative Navigation: its learning curve beside ours.

Runs ``main.run(config)`` of `shariqiqbal2810/maddpg-pytorch` (``main.py``,
``algorithms/maddpg.py``, ``utils/``) in its continuous mode (no
``--discrete_action``) on ``simple_spread`` of the authors' particle-env fork
`shariqiqbal2810/multiagent-particle-envs` (package ``multiagent``), with the
schedule of our ``results/continuous_coop_nav_compare`` run::

    MADDPG_REFERENCE_DIR=/path/to/maddpg-pytorch MPE_REFERENCE_DIR=/path/to/multiagent-particle-envs \\
        python -m experiments.reference_maddpg_curve --seeds 1 2 3 --n-episodes 1200 --out runs/reference_maddpg

Nothing of the reference is in this repository: ``main.py`` is imported from
``MADDPG_REFERENCE_DIR`` (default ``/tmp/ref/maddpg``) and the fork from
``MPE_REFERENCE_DIR`` (default ``/tmp/ref/mpe``) at run time; only their
missing third-party dependencies are stood in for, by shims defined here and
put into ``sys.modules`` before the import:

- ``gym``: the reference code only uses ``gym.spaces`` (``Box``,
  ``Discrete``; these are gymnasium's), ``gym.envs.registration``
  (``register``, ``EnvSpec``: gymnasium's; the fork's ``__init__`` registers
  two unused ids) and ``gym.Env``.  ``gym.Env`` is *not* gymnasium's: the fork
  is written against the old gym API (it defines ``_step``, ``_reset``,
  ``_seed``, ``_render``) and ``main.py`` / the vec-envs call ``env.step``,
  ``env.reset``, ``env.seed``, so the shim's ``Env`` dispatches those to the
  underscore methods exactly as gym <= 0.9 did.
- ``baselines.common.vec_env``: ``VecEnv`` (the abstract base:
  ``step(actions) = step_async(actions); step_wait()``) and
  ``CloudpickleWrapper`` (pickles its function with cloudpickle), the two
  names ``utils/env_wrappers.py`` imports.
- ``tensorboardX``: a ``SummaryWriter`` that records in memory what
  ``main.py`` logs (``agent%i/mean_episode_rewards`` per ``ep_i``; the
  losses) and writes tensorboardX's ``export_scalars_to_json`` layout; the
  curve is read from the recorder, no event files are written.

``main.py``'s ``SubprocVecEnv`` is used as is (12 worker processes), with the
``fork`` start method set explicitly so that the shims and the fork's modules
need no pickling to reach the workers, and each worker seeds numpy's global
generator itself (``seed + rank * 1000``) as in the original.  The config is
an ``argparse.Namespace`` with every argument of ``main.py``'s parser: its
defaults are read from ``main.py``'s source (its ``add_argument`` calls) and
only ``n_rollout_threads``, ``n_episodes``, ``seed``, ``model_name`` and
``n_training_threads`` (1 instead of 6: torch's CPU threads, speed only) are
changed; any other difference between ``main.py``'s defaults and our
schedule is printed and recorded.  Each seed runs with its working directory
in ``OUT/work/seed<S>`` (``main.py`` writes ``./models/...`` there).

Written into ``--out``:

- ``curve.csv``: ``seed, episode_batch, episodes, reward`` per 12-episode
  batch; ``reward`` = the mean over agents of ``main.py``'s logged
  ``agent%i/mean_episode_rewards`` (``ReplayBuffer.get_average_rewards(
  episode_length * n_rollout_threads)``: the agent's per-step reward averaged
  over the batch's ``25 x 12`` transitions just pushed) times
  ``episode_length``, i.e. per agent the episode return averaged over the
  batch's rollouts, averaged over agents (our metric);
- ``final.md`` (and ``run.json``): per seed and mean +- standard error over
  seeds of each seed's mean reward over the last 10 % of its batches, wall
  time per seed, and the comparison with our MADDPG (``--ours``) over equal
  episode windows.
"""
from __future__ import annotations

import argparse
import ast
import csv
import importlib.util
import json
import math
import multiprocessing
import os
import pickle
import sys
import time
import types
from pathlib import Path

import numpy as np

from experiments._analysis import Curves, mean_and_se, plot_curves, tail_length

ENV_ID = "simple_spread"
# Our schedule (results/continuous_coop_nav_compare, method maddpg) in main.py's argument names.
SCHEDULE = dict(env_id=ENV_ID, n_rollout_threads=12, episode_length=25, n_episodes=1200, steps_per_update=100,
                batch_size=1024, buffer_length=int(1e6), n_exploration_eps=25000, init_noise_scale=0.3,
                final_noise_scale=0.0, lr=0.01, tau=0.01, hidden_dim=64, agent_alg="MADDPG",
                discrete_action=False)
WINDOWS = ((1, 120), (121, 600), (601, 1080), (1081, 1200))  # episodes, inclusive
DEFAULT_OURS = Path(__file__).resolve().parent.parent / "results" / "continuous_coop_nav_compare" / "curves.csv"


# ------------------------------------------------------------------ shims
class _OldGymEnv:
    """``gym.Env`` of gym <= 0.9: the public methods call the underscore ones the fork defines."""

    metadata = {"render.modes": []}
    reward_range = (-np.inf, np.inf)
    spec = None
    action_space = None
    observation_space = None

    def step(self, action):
        return self._step(action)

    def reset(self):
        return self._reset()

    def render(self, mode="human", close=False):
        return self._render(mode=mode, close=close)

    def seed(self, seed=None):
        return self._seed(seed)

    def close(self):
        pass

    def _seed(self, seed=None):
        return []


class _VecEnv:
    """``baselines.common.vec_env.VecEnv`` (the part ``utils/env_wrappers.py`` uses)."""

    def __init__(self, num_envs, observation_space, action_space):
        self.num_envs = num_envs
        self.observation_space = observation_space
        self.action_space = action_space

    def reset(self):
        raise NotImplementedError

    def step_async(self, actions):
        raise NotImplementedError

    def step_wait(self):
        raise NotImplementedError

    def close(self):
        pass

    def step(self, actions):
        self.step_async(actions)
        return self.step_wait()


class _CloudpickleWrapper:
    """``baselines.common.vec_env.CloudpickleWrapper``: ``x`` pickled with cloudpickle."""

    def __init__(self, x):
        self.x = x

    def __getstate__(self):
        import cloudpickle

        return cloudpickle.dumps(self.x)

    def __setstate__(self, ob):
        self.x = pickle.loads(ob)


RECORDERS: list = []  # every SummaryWriter made, in order


class _SummaryWriter:
    """``tensorboardX.SummaryWriter`` as ``main.py`` uses it: scalars kept in memory."""

    def __init__(self, logdir=None, *args, **kwargs):
        self.logdir = logdir
        self.scalars: dict[str, list] = {}  # tag -> [(wall time, step, value)]
        RECORDERS.append(self)

    def add_scalar(self, tag, value, global_step=None, walltime=None):
        value = value.detach() if hasattr(value, "detach") else value  # main.py passes the loss tensors
        self.scalars.setdefault(tag, []).append((time.time(), global_step, float(value)))

    def add_scalars(self, main_tag, tag_scalar_dict, global_step=None, walltime=None):
        for tag, value in tag_scalar_dict.items():
            self.add_scalar(f"{main_tag}/{tag}", value, global_step)

    def export_scalars_to_json(self, path):
        with open(path, "w") as f:
            json.dump({tag: [list(r) for r in rows] for tag, rows in self.scalars.items()}, f)

    def close(self):
        pass


def install_shims() -> list[str]:
    """Puts the ``gym``, ``baselines`` and ``tensorboardX`` shims into ``sys.modules``; their names."""
    import gymnasium
    import gymnasium.envs.registration
    import gymnasium.error
    import gymnasium.spaces

    gym = types.ModuleType("gym")
    gym.Env, gym.spaces, gym.envs, gym.error = _OldGymEnv, gymnasium.spaces, gymnasium.envs, gymnasium.error
    vec_env = types.ModuleType("baselines.common.vec_env")
    vec_env.VecEnv, vec_env.CloudpickleWrapper = _VecEnv, _CloudpickleWrapper
    common = types.ModuleType("baselines.common")
    common.vec_env = vec_env
    baselines = types.ModuleType("baselines")
    baselines.common = common
    tbx = types.ModuleType("tensorboardX")
    tbx.SummaryWriter = _SummaryWriter
    shims = {"gym": gym, "gym.spaces": gymnasium.spaces, "gym.envs": gymnasium.envs,
             "gym.envs.registration": gymnasium.envs.registration, "gym.error": gymnasium.error,
             "baselines": baselines, "baselines.common": common, "baselines.common.vec_env": vec_env,
             "tensorboardX": tbx}
    sys.modules.update(shims)
    return sorted(shims)


# ------------------------------------------------------------------ the reference
def main_py_defaults(main_py: Path) -> dict:
    """``main.py``'s parser: ``{dest: default}`` read from its ``add_argument`` calls (positionals: None)."""
    tree = ast.parse(main_py.read_text())
    out = {}
    for node in ast.walk(tree):
        if not (isinstance(node, ast.Call) and getattr(node.func, "attr", None) == "add_argument"):
            continue
        name = node.args[0].value.lstrip("-")
        kw = {k.arg: k.value for k in node.keywords}
        if "default" in kw:
            out[name] = eval(compile(ast.Expression(kw["default"]), "main.py", "eval"), {"int": int})  # noqa: S307
        elif isinstance(kw.get("action"), ast.Constant) and kw["action"].value == "store_true":
            out[name] = False
        else:
            out[name] = None
    return out


def load_reference(maddpg_dir: Path, mpe_dir: Path):
    """``main.py`` as a module (its ``utils``/``algorithms`` and the fork's ``multiagent`` on ``sys.path``)."""
    for d, rel in ((maddpg_dir, "main.py"), (maddpg_dir, "utils/buffer.py"), (mpe_dir, "multiagent/environment.py")):
        if not (d / rel).is_file():
            raise SystemExit(f"not a checkout of the reference: {d / rel} is missing")
    install_shims()
    for d in (str(mpe_dir), str(maddpg_dir)):
        if d not in sys.path:
            sys.path.insert(0, d)
    spec = importlib.util.spec_from_file_location("_reference_maddpg_main", maddpg_dir / "main.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def check_env(main) -> dict:
    """The fork's ``simple_spread`` in continuous mode: 3 agents, 18-d observations, 2-d Box actions."""
    state = np.random.get_state()
    env = main.make_env(ENV_ID, discrete_action=False)
    obs = env.reset()
    np.random.set_state(state)
    info = dict(n_agents=env.n, obs_shapes=[list(s.shape) for s in env.observation_space],
                reset_obs_shapes=[list(np.shape(o)) for o in obs],
                action_spaces=[f"{type(s).__name__}{tuple(s.shape)} [{float(np.min(s.low))}, {float(np.max(s.high))}]"
                               for s in env.action_space])
    ok = (env.n == 3 and all(isinstance(s, main.Box) and s.shape == (2,) for s in env.action_space)
          and all(s.shape == (18,) for s in env.observation_space) and all(np.shape(o) == (18,) for o in obs))
    if not ok:
        raise SystemExit(f"the fork's {ENV_ID} is not 3 agents / 18-d observations / 2-d Box actions: {info}")
    return info


def make_config(defaults: dict, seed: int, n_episodes: int, n_rollout_threads: int, n_training_threads: int):
    cfg = dict(defaults)
    cfg.update(env_id=ENV_ID, model_name=f"seed{seed}", seed=seed, n_episodes=n_episodes,
               n_rollout_threads=n_rollout_threads, n_training_threads=n_training_threads)
    return argparse.Namespace(**cfg)


def run_seed(main, config, workdir: Path) -> tuple[list[dict], float]:
    """``main.run(config)`` with the cwd in ``workdir``: the logged batches and the wall time."""
    workdir.mkdir(parents=True, exist_ok=True)
    cwd = os.getcwd()
    n_before = len(RECORDERS)
    t0 = time.perf_counter()
    os.chdir(workdir)
    try:
        main.run(config)
    finally:
        os.chdir(cwd)
    wall = time.perf_counter() - t0
    assert len(RECORDERS) == n_before + 1, "main.run made no (or more than one) SummaryWriter"
    rec = RECORDERS[-1]
    tags = sorted((t for t in rec.scalars if t.endswith("/mean_episode_rewards")),
                  key=lambda t: int(t.split("/")[0][len("agent"):]))
    per_agent = [np.array([v for _, _, v in rec.scalars[t]]) for t in tags]
    steps = [s for _, s, _ in rec.scalars[tags[0]]]
    rows = []
    for b, ep_i in enumerate(steps):
        step_mean = float(np.mean([r[b] for r in per_agent]))
        rows.append(dict(seed=config.seed, episode_batch=b + 1, episodes=ep_i + config.n_rollout_threads,
                         reward=step_mean * config.episode_length))
    return rows, wall


# ------------------------------------------------------------------ statistics
def _fmt(mean, se):
    return f"{mean:.3f} ± {se:.3f}" if not math.isnan(se) else f"{mean:.3f}"


def window_stats(curves: dict[int, dict[int, float]], lo: int, hi: int):
    """Per seed the mean reward of its batches ending in episodes ``lo..hi``; mean and s.e. over seeds."""
    per_seed = {s: float(np.mean([r for e, r in c.items() if lo <= e <= hi])) for s, c in curves.items()}
    return per_seed, mean_and_se(list(per_seed.values()))


def read_ours(path: Path, method: str) -> dict[int, dict[int, float]]:
    """``method``'s curves in an ``experiments.compare`` ``curves.csv``: ``{seed: {episode: reward}}``."""
    try:
        curves = Curves.read(path)
    except ValueError as e:  # wrong columns or no rows
        raise SystemExit(str(e)) from None
    if method not in curves.labels:
        raise SystemExit(f"{path}: no rows of method {method!r}")
    episodes, seeds, rewards = curves.matrix(method)
    return {s: dict(zip(episodes.tolist(), r.tolist())) for s, r in zip(seeds, rewards)}


def _our_settings(ours_path: Path, method: str, ref_config: dict) -> list[str]:
    """A line on where our method's settings (``comparison.json`` beside ``curves.csv``) differ in kind."""
    path = ours_path.parent / "comparison.json"
    if not path.is_file():
        return []
    entries = [e for e in json.loads(path.read_text()).get("entries", []) if e.get("label") == method]
    if not entries:
        return []
    m = entries[0]["config"]["method"]
    sizes = (m.get("pol_hidden_dim"), m.get("critic_hidden_dim"))
    verdict = "equal" if sizes == (ref_config["hidden_dim"],) * 2 else "differ"
    critic = f"{sizes[1]}" + (" (0: sized to match MAAC's parameter count)" if sizes[1] == 0 else "")
    return [f"Network sizes {verdict}: ours (comparison.json) pol_hidden_dim {sizes[0]}, critic_hidden_dim "
            f"{critic}; the reference's hidden_dim {ref_config['hidden_dim']} for policies and critics.", ""]


def write_final(out: Path, rows: list[dict], walls: dict, meta: dict, ours_runs: list, ours_method: str):
    """``final.md`` (and, with ``ours_runs`` ``[(label, curves.csv)]``, ``curves.csv`` / ``curves.png``)."""
    curves: dict[int, dict[int, float]] = {}
    for r in rows:
        curves.setdefault(r["seed"], {})[r["episodes"]] = r["reward"]
    n_batches = min(len(c) for c in curves.values())
    n_tail = tail_length(n_batches)
    n_rollouts = meta["config"]["n_rollout_threads"]
    last_ep = n_batches * n_rollouts
    first_tail_ep = (n_batches - n_tail) * n_rollouts + 1
    tail_seed, (tail_mean, tail_se) = window_stats(curves, first_tail_ep, last_ep)
    lines = [
        f"# Reference MADDPG (shariqiqbal2810/maddpg-pytorch, continuous) on the fork's {ENV_ID}",
        "",
        f"{len(curves)} seed(s) ({', '.join(map(str, sorted(curves)))}), {last_ep} episodes in "
        f"{n_batches} batches of {n_rollouts}. Reward: the mean over agents of main.py's logged "
        "`agent%i/mean_episode_rewards` (the agent's per-step reward averaged over the batch's "
        f"{meta['config']['episode_length']} x {n_rollouts} transitions) times episode_length "
        f"({meta['config']['episode_length']}), i.e. per agent the episode return averaged over the batch's "
        "rollouts, averaged over agents. Final: per seed the mean over the last 10 % of its batches "
        f"({n_tail} of {n_batches}, episodes {first_tail_ep}-{last_ep}); mean ± standard error "
        "(sd with ddof=1 / sqrt(seeds)) over seeds.",
        "",
        "| seed | final reward | first batch (episodes 1-12) | wall time |",
        "|---|---|---|---|",
    ]
    for s in sorted(curves):
        lines.append(f"| {s} | {tail_seed[s]:.3f} | {curves[s][min(curves[s])]:.3f} | "
                     f"{walls[s]:.0f} s ({walls[s] / 60:.1f} min) |")
    lines += [f"| mean ± s.e. | {_fmt(tail_mean, tail_se)} | "
              f"{_fmt(*mean_and_se([c[min(c)] for c in curves.values()]))} | |", ""]
    lines += ["Config (main.py's argparse names): " + ", ".join(f"{k}={v}" for k, v in meta["config"].items()
                                                              if k not in ("seed", "model_name")), "",
              "Differences from main.py's defaults: " + (", ".join(meta["changed_defaults"]) or "none"),
              "", f"Vec-env: {meta['vec_env']}.", ""]
    comparison = None
    if ours_runs:
        comparison = {}
        figure = {"maddpg-pytorch": curves}
        ref_eps = sorted(set.intersection(*(set(c) for c in curves.values())))
        windows = [w for w in WINDOWS if w[1] <= last_ep] + [(first_tail_ep, last_ep)]
        windows = list(dict.fromkeys(windows))
        for name, ours_path in ours_runs:
            ours = read_ours(ours_path, ours_method)
            figure[name] = ours
            our_eps = sorted(set.intersection(*(set(c) for c in ours.values())))
            if ref_eps != our_eps[:len(ref_eps)]:
                raise SystemExit(f"episode grids differ: ours {our_eps[:5]}..., the reference's {ref_eps[:5]}...")
            lines += [f"## Against {name} ({ours_path}, method {ours_method}, seeds "
                      f"{', '.join(map(str, sorted(ours)))})", "",
                      "Window means: per seed the mean reward of the batches ending in the window, then mean ± "
                      "s.e. over seeds. Both at equal episodes (batches of 12; `episodes` = episodes completed).",
                      "", f"| episodes | reference (maddpg-pytorch) | {name} | difference (ref - ours) |",
                      "|---|---|---|---|"]
            table = {}
            rows_cmp = [("first batch (1-12, no update yet)", mean_and_se([c[min(c)] for c in curves.values()]),
                         mean_and_se([c[min(c)] for c in ours.values()]))]
            for lo, hi in windows:
                rows_cmp.append((f"{lo}-{hi}", window_stats(curves, lo, hi)[1], window_stats(ours, lo, hi)[1]))
            for label, (rm, rs), (om, os_) in rows_cmp:
                lines.append(f"| {label} | {_fmt(rm, rs)} | {_fmt(om, os_)} | {rm - om:+.3f} |")
                table[label] = dict(reference=[rm, rs], ours=[om, os_])
            comparison[name] = table
            lines += ["", f"Final (episodes {first_tail_ep}-{last_ep}): reference {_fmt(tail_mean, tail_se)}, "
                      f"{name} {_fmt(*window_stats(ours, first_tail_ep, last_ep)[1])}.", ""]
            lines += _our_settings(ours_path, ours_method, meta["config"])
        both = Curves.from_rows([dict(method=label, seed=s, episode=e, reward=r) for label, by_seed in figure.items()
                                 for s, c in by_seed.items() for e, r in c.items()])
        both.write(out / "curves.csv")
        fig = plot_curves(both, out / "curves.png", "MADDPG on continuous Cooperative Navigation: "
                          "maddpg-pytorch and maac_jax", rollouts=n_rollouts)
        fig.clf()
        lines += ["`curves.csv` / `curves.png`: every curve above (the reference's and ours), mean over seeds with "
                  "95 % t-bands.", ""]
    (out / "final.md").write_text("\n".join(lines) + "\n")
    return dict(final_per_seed=tail_seed, final=[tail_mean, tail_se], comparison=comparison)


# ------------------------------------------------------------------ main
def ours_runs(specs) -> list[tuple[str, Path]]:
    out = []
    for spec in specs:
        label, sep, path = spec.partition("=")
        if not sep or not label or not path:
            raise SystemExit(f"--ours takes LABEL=CURVES_CSV, got {spec!r}")
        out.append((label, Path(path)))
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    p.add_argument("--n-episodes", type=int, default=SCHEDULE["n_episodes"])
    p.add_argument("--n-rollout-threads", type=int, default=SCHEDULE["n_rollout_threads"])
    p.add_argument("--n-training-threads", type=int, default=1,
                   help="torch CPU threads (main.py's default is 6; speed only)")
    p.add_argument("--out", type=Path, default=Path("runs/reference_maddpg"))
    p.add_argument("--maddpg-dir", type=Path, default=Path(os.environ.get("MADDPG_REFERENCE_DIR", "/tmp/ref/maddpg")))
    p.add_argument("--mpe-dir", type=Path, default=Path(os.environ.get("MPE_REFERENCE_DIR", "/tmp/ref/mpe")))
    p.add_argument("--ours", nargs="+", default=[f"ours={DEFAULT_OURS}"], metavar="LABEL=CURVES_CSV",
                   help="our comparison curves (experiments.compare's curves.csv) to hold against the reference")
    p.add_argument("--ours-method", default="maddpg")
    p.add_argument("--no-compare", action="store_true")
    p.add_argument("--report-only", action="store_true",
                   help="rewrite final.md / run.json from --out's curve.csv and run.json, training nothing")
    args = p.parse_args(argv)
    if args.report_only:
        out = args.out.resolve()
        with open(out / "curve.csv") as f:
            rows = [dict(seed=int(r["seed"]), episode_batch=int(r["episode_batch"]), episodes=int(r["episodes"]),
                         reward=float(r["reward"])) for r in csv.DictReader(f)]
        old = json.loads((out / "run.json").read_text())
        meta = {k: old[k] for k in ("config", "changed_defaults", "vec_env", "env", "shims", "maddpg_dir",
                                    "mpe_dir", "wall_s", "seeds")}
        walls = {int(k): v for k, v in meta["wall_s"].items()}
        ours = [] if args.no_compare else ours_runs(args.ours)
        stats = write_final(out, rows, walls, meta, ours, args.ours_method)
        (out / "run.json").write_text(json.dumps(dict(meta, **stats), indent=2, default=str) + "\n")
        print((out / "final.md").read_text())
        return

    multiprocessing.set_start_method("fork", force=True)
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    maddpg_dir, mpe_dir = args.maddpg_dir.resolve(), args.mpe_dir.resolve()
    defaults = main_py_defaults(maddpg_dir / "main.py")
    changed = [f"{k}: main.py {defaults.get(k)!r}, ours {v!r}" for k, v in SCHEDULE.items()
               if k != "env_id" and defaults.get(k) != v]
    changed.append(f"n_training_threads: main.py {defaults.get('n_training_threads')!r}, "
                   f"here {args.n_training_threads!r} (torch CPU threads)")
    for line in changed:
        print("differs from main.py's default:", line, flush=True)
    if defaults.get("adversary_alg") != "MADDPG":
        print("note: adversary_alg default", defaults.get("adversary_alg"), "(simple_spread has no adversaries)")
    ref = load_reference(maddpg_dir, mpe_dir)
    env_info = check_env(ref)
    print("environment:", env_info, flush=True)
    vec_env = ("SubprocVecEnv of main.py (multiprocessing start method 'fork')" if args.n_rollout_threads > 1
               else "DummyVecEnv of main.py (n_rollout_threads == 1)")

    rows, walls = [], {}
    meta = None
    for seed in args.seeds:
        config = make_config(defaults, seed, args.n_episodes, args.n_rollout_threads, args.n_training_threads)
        for k, v in SCHEDULE.items():
            if k not in ("n_episodes", "n_rollout_threads") and getattr(config, k) != v:
                print(f"note: {k} = {getattr(config, k)!r} (main.py's default) where our schedule has {v!r}")
        print(f"seed {seed}: main.run({config})", flush=True)
        seed_rows, wall = run_seed(ref, config, out / "work" / f"seed{seed}")
        rows += seed_rows
        walls[seed] = wall
        print(f"seed {seed}: {len(seed_rows)} batches in {wall:.0f} s; last batch reward "
              f"{seed_rows[-1]['reward']:.3f}", flush=True)
        with open(out / "curve.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=["seed", "episode_batch", "episodes", "reward"])
            w.writeheader()
            w.writerows(rows)
        meta = dict(config={k: v for k, v in vars(config).items()}, changed_defaults=changed, vec_env=vec_env,
                    env=env_info, shims=["gym (old-API Env; gymnasium spaces/registration)",
                                         "baselines.common.vec_env (VecEnv, CloudpickleWrapper)",
                                         "tensorboardX (in-memory SummaryWriter)"],
                    maddpg_dir=str(maddpg_dir), mpe_dir=str(mpe_dir), wall_s=walls, seeds=list(walls))
        ours = [] if args.no_compare else ours_runs(args.ours)
        stats = write_final(out, rows, walls, meta, ours, args.ours_method)
        (out / "run.json").write_text(json.dumps(dict(meta, **stats), indent=2, default=str) + "\n")
    print((out / "final.md").read_text())


if __name__ == "__main__":
    main()
