"""JaxMARL's own baselines, run unmodified, as reference curves beside ours.

Imports ``make_train`` from one of JaxMARL's baseline scripts in a checkout
of `FLAIROx/JaxMARL` given by ``JAXMARL_DIR`` (default ``/tmp/ref/JaxMARL``;
only its ``baselines/`` folder is read, the ``jaxmarl`` package is the
installed one), builds the script's config from its own yaml file, changes
only the budget (``TOTAL_TIMESTEPS``), the seed and, for SMAX, the map, and
runs the script's ``train`` under ``jit`` one seed at a time::

    JAXMARL_DIR=/path/to/JaxMARL python -m experiments.reference_jaxmarl_curve ippo_ff_mpe \\
        --seeds 0 1 2 --total-timesteps 150000 --out runs/reference_jaxmarl/ippo_ff_mpe

Scripts (:data:`SCRIPTS`): ``ippo_ff_mpe`` (``baselines/IPPO/ippo_ff_mpe.py``
on ``MPE_simple_spread_v3``), ``ippo_rnn_smax`` and ``mappo_rnn_smax``
(``HeuristicEnemySMAX``, ``--map-name``, default ``3m``), ``ippo_ff_mabrax``
(``ant_4x2``; needs the ``mabrax`` extra).  Needs ``distrax`` (the ``baselines``
extra: ``pip install -e '.[jaxmarl,baselines]'``).  Nothing of JaxMARL's
baselines is in this repository.  The scripts' other imports are stood in
for by shims put into ``sys.modules`` before the import: ``wandb`` (a
recorder: the scripts hand their per-update metrics to ``wandb.log`` from a
``jax.experimental.io_callback``; the shim keeps each call with its wall
time), ``hydra`` (``hydra.main`` leaves the function as it is: the scripts'
``main`` is not run) and ``omegaconf`` (unused outside ``main``).  The yaml is
read with PyYAML, with YAML 1.2's floats (``1e-3``, which PyYAML's YAML 1.1
reads as a string, is the float hydra reads).

Seeds: seed ``s`` gets the key the script's own ``main`` derives with
``SEED = s`` (``ippo_ff_mpe``, ``ippo_rnn_smax``: ``split(PRNGKey(s),
NUM_SEEDS=1)[0]``; ``mappo_rnn_smax``: ``PRNGKey(s)``; ``ippo_ff_mabrax``:
``make_train(config, split(PRNGKey(s))[1])`` trained from the first half).

Units (:func:`our_units`): one environment step is one step of all agents in
one of the script's ``NUM_ENVS`` environments, ours in one rollout (the same
count).  JaxMARL's MPE log wrapper multiplies each agent's reward by the
number of agents and its episodes last ``max_steps + 1`` steps (26 on
spread; the logged ``returned_episode_lengths``); ``return`` in our units is
the logged return divided by the agents, per logged step, times our
episode length (25).  SMAX's returns and win rate are the episodes' that
ended, as ours.  The IPPO/MA-brax log is the mean over the update's steps of
the return of each environment's last finished episode.

Written into ``--out``: ``curve.csv`` (``seed, update, env_steps, wall_s,
return, raw_return`` and ``win_rate`` on SMAX; ``wall_s`` from the start of
the compiled program's run, compilation excluded), ``run.json`` (the script,
its config after the changes, the changes, compile and run seconds per seed,
this machine).
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import importlib.util
import json
import os
import platform
import re
import sys
import time
import types
from pathlib import Path

import jax
import numpy as np
import yaml

DEFAULT_DIR = "/tmp/ref/JaxMARL"
OUR_MPE_EPISODE = 25  # our MPE episodes (JaxMARL's max_steps): the unit of `return` on MPE


@dataclasses.dataclass(frozen=True)
class Script:
    """One of JaxMARL's baseline scripts.

    Attributes:
      path, config: the script and its yaml config, relative to the checkout.
      keys: how its ``main`` derives the key from ``SEED`` (see the module docstring).
      family: ``mpe``, ``smax`` or ``mabrax`` (what its log holds, :func:`our_units`).
    """

    path: str
    config: str
    keys: str
    family: str


SCRIPTS = {
    "ippo_ff_mpe": Script("baselines/IPPO/ippo_ff_mpe.py", "baselines/IPPO/config/ippo_ff_mpe.yaml", "split", "mpe"),
    "ippo_rnn_smax": Script("baselines/IPPO/ippo_rnn_smax.py", "baselines/IPPO/config/ippo_rnn_smax.yaml", "split",
                            "smax"),
    "mappo_rnn_smax": Script("baselines/MAPPO/mappo_rnn_smax.py",
                             "baselines/MAPPO/config/mappo_homogenous_rnn_smax.yaml", "key", "smax"),
    "ippo_ff_mabrax": Script("baselines/IPPO/ippo_ff_mabrax.py", "baselines/IPPO/config/ippo_ff_mabrax.yaml", "mabrax",
                             "mabrax"),
}


# ------------------------------------------------------------------ shims
class Recorder:
    """``wandb``'s stand-in: ``log`` keeps each call's metrics (as floats) with its time."""

    def __init__(self):
        self.rows: list[tuple[float, dict]] = []

    def log(self, metric, step=None, **_):
        self.rows.append((time.perf_counter(), {k: _scalar(v) for k, v in metric.items()}))

    def init(self, *args, **kwargs):
        return self


def _scalar(v):
    a = np.asarray(v)
    return float(a.mean()) if a.size else float("nan")


def install_shims(recorder: Recorder) -> None:
    wandb = types.ModuleType("wandb")
    wandb.log, wandb.init = recorder.log, recorder.init
    hydra = types.ModuleType("hydra")
    hydra.main = lambda *a, **k: (lambda f: f)
    omegaconf = types.ModuleType("omegaconf")
    omegaconf.OmegaConf = types.SimpleNamespace(to_container=lambda c, **k: c)
    sys.modules.update(wandb=wandb, hydra=hydra, omegaconf=omegaconf)


_FLOAT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")  # what YAML 1.1 leaves a string


def read_config(path: Path) -> dict:
    """The yaml config as hydra reads it (YAML 1.2 floats such as ``1e-3``)."""
    def fix(v):
        if isinstance(v, dict):
            return {k: fix(x) for k, x in v.items()}
        if isinstance(v, str) and _FLOAT.fullmatch(v):
            return float(v)
        return v

    return fix(yaml.safe_load(path.read_text()))


def load_script(checkout: Path, script: Script):
    path = checkout / script.path
    if not path.exists():
        raise FileNotFoundError(f"{path} not found: set JAXMARL_DIR to a checkout of FLAIROx/JaxMARL")
    spec = importlib.util.spec_from_file_location(f"jaxmarl_baseline_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def config_for(checkout: Path, script: Script, seed: int, total_timesteps: int, map_name: str | None) -> tuple[dict, dict]:
    """The script's yaml config with the changes; returns ``(config, changes)``."""
    config = read_config(checkout / script.config)
    changes = dict(TOTAL_TIMESTEPS=float(total_timesteps), SEED=seed)
    if script.family == "smax":
        changes["MAP_NAME"] = map_name or "3m"
    elif map_name:
        raise ValueError(f"--map-name is for the SMAX scripts, not {script.path}")
    if script.keys == "split":
        changes["NUM_SEEDS"] = 1
    unknown = [k for k in changes if k not in config]
    if unknown:
        raise ValueError(f"{script.config} has no {', '.join(unknown)}: another JaxMARL version?")
    return {**config, **changes}, changes


def train_for(module, script: Script, config: dict):
    """``(train, key)``: the script's ``train`` and the key its ``main`` gives it for ``config['SEED']``."""
    key = jax.random.PRNGKey(int(config["SEED"]))
    if script.keys == "split":
        return module.make_train(config), jax.random.split(key, 1)[0]
    if script.keys == "key":
        return module.make_train(config), key
    key, init = jax.random.split(key)
    return module.make_train(config, init), key


def our_units(script: Script, metric: dict, n_agents: int) -> dict:
    """One update's logged metrics in our units: ``return`` (and ``win_rate`` on SMAX), ``raw_return``."""
    if script.family == "smax":
        return dict(raw_return=metric["returns"], **{"return": metric["returns"]}, win_rate=metric["win_rate"])
    raw = metric["returned_episode_returns"]
    if script.family == "mpe":
        length = metric["returned_episode_lengths"]
        value = raw / n_agents / length * OUR_MPE_EPISODE if length > 0 else float("nan")
        return dict(raw_return=raw, episode_length=length, **{"return": value})
    return dict(raw_return=raw, **{"return": raw})


def run_seed(module, script: Script, config: dict, recorder: Recorder) -> tuple[list[dict], float, float]:
    """Trains one seed; returns its rows, compile seconds and run seconds."""
    train, key = train_for(module, script, config)
    t0 = time.perf_counter()
    compiled = jax.jit(train).lower(key).compile()
    compile_s = time.perf_counter() - t0
    recorder.rows.clear()
    start = time.perf_counter()
    jax.block_until_ready(compiled(key))
    run_s = time.perf_counter() - start
    steps_per_update = int(config["NUM_ENVS"]) * int(config["NUM_STEPS"])
    n_agents = int(config["NUM_ACTORS"]) // int(config["NUM_ENVS"])
    rows = []
    for i, (t, metric) in enumerate(recorder.rows):
        rows.append(dict(seed=int(config["SEED"]), update=i + 1, env_steps=(i + 1) * steps_per_update,
                         wall_s=t - start, **our_units(script, metric, n_agents)))
    return rows, compile_s, run_s


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.reference_jaxmarl_curve", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("script", choices=sorted(SCRIPTS))
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--total-timesteps", type=int, required=True, help="the script's TOTAL_TIMESTEPS (per seed)")
    p.add_argument("--map-name", default=None, help="SMAX map (default 3m)")
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    script = SCRIPTS[args.script]
    checkout = Path(os.environ.get("JAXMARL_DIR", DEFAULT_DIR))
    out = Path(args.out)
    try:
        recorder = Recorder()
        install_shims(recorder)
        module = load_script(checkout, script)
        configs = [config_for(checkout, script, s, args.total_timesteps, args.map_name) for s in args.seeds]
    except (FileNotFoundError, ValueError, ImportError) as e:
        p.exit(2, f"error: {e}\n")
    out.mkdir(parents=True, exist_ok=True)
    rows, seeds = [], {}
    for config, changes in configs:
        seed_rows, compile_s, run_s = run_seed(module, script, dict(config), recorder)
        rows += seed_rows
        seeds[str(config["SEED"])] = dict(compile_s=compile_s, run_s=run_s, updates=len(seed_rows))
        last = seed_rows[-1]
        print(f"seed {config['SEED']}: {len(seed_rows)} updates, {last['env_steps']:,} steps, compile {compile_s:.1f} s, "
              f"run {run_s:.1f} s, last return {last['return']:.3f}", flush=True)
        _write(out, rows, dict(script=script.path, yaml=script.config, config=config, changes=changes, seeds=seeds,
                               checkout=str(checkout), machine=platform.processor() or platform.machine(),
                               python=sys.version.split()[0]))
    print(f"done: {out}")
    return 0


def _write(out: Path, rows: list[dict], meta: dict) -> None:
    fields = list(dict.fromkeys(k for r in rows for k in r))
    with open(out / "curve.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)
    (out / "run.json").write_text(json.dumps(meta, indent=1, default=str))


if __name__ == "__main__":
    sys.exit(main())
